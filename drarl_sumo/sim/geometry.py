"""Planar geometry: SUMO pose conversion, oriented boxes, overlap and distance.

Internal convention (DESIGN.md): positions are box CENTRES in SUMO network coordinates [m],
``yaw`` is CCW from +x [rad] in (-pi, pi]. SUMO reports a vehicle's *front bumper* position
and a heading in degrees clockwise from north; :func:`pose_from_sumo` and
:func:`sumo_from_pose` are the only two places where that convention is converted.

Box arrays broadcast: every function takes ``(..., )`` arrays for x, y, yaw, length, width.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def wrap_angle(angle_rad: ArrayLike) -> FloatArray:
    """Wrap angles to (-pi, pi] [rad]."""
    a = np.asarray(angle_rad, dtype=np.float64)
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def yaw_from_sumo_angle(angle_deg: ArrayLike) -> FloatArray:
    """SUMO heading (degrees, clockwise from north) -> yaw (rad, CCW from +x, in (-pi, pi])."""
    return wrap_angle(np.deg2rad(90.0 - np.asarray(angle_deg, dtype=np.float64)))


def sumo_angle_from_yaw(yaw_rad: ArrayLike) -> FloatArray:
    """Yaw (rad, CCW from +x) -> SUMO heading in degrees clockwise from north, in [0, 360)."""
    a = np.mod(90.0 - np.rad2deg(np.asarray(yaw_rad, dtype=np.float64)), 360.0)
    return np.where(a >= 360.0, 0.0, a)  # mod of a tiny negative number rounds up to 360


def pose_from_sumo(
    x_front: ArrayLike, y_front: ArrayLike, angle_deg: ArrayLike, length_m: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """SUMO front-bumper position and heading -> box centre and yaw.

    Args:
        x_front, y_front: SUMO position (front bumper) [m].
        angle_deg: SUMO heading [deg, clockwise from north].
        length_m: object length [m].

    Returns:
        ``(x, y, yaw)``: box centre [m] and yaw [rad].
    """
    yaw = yaw_from_sumo_angle(angle_deg)
    half = 0.5 * np.asarray(length_m, dtype=np.float64)
    x = np.asarray(x_front, dtype=np.float64) - half * np.cos(yaw)
    y = np.asarray(y_front, dtype=np.float64) - half * np.sin(yaw)
    return x, y, yaw


def sumo_from_pose(
    x: ArrayLike, y: ArrayLike, yaw_rad: ArrayLike, length_m: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Box centre and yaw -> SUMO front-bumper position and heading (inverse of :func:`pose_from_sumo`).

    Returns:
        ``(x_front, y_front, angle_deg)``.
    """
    yaw = np.asarray(yaw_rad, dtype=np.float64)
    half = 0.5 * np.asarray(length_m, dtype=np.float64)
    xf = np.asarray(x, dtype=np.float64) + half * np.cos(yaw)
    yf = np.asarray(y, dtype=np.float64) + half * np.sin(yaw)
    return xf, yf, sumo_angle_from_yaw(yaw)


def box_corners(
    x: ArrayLike, y: ArrayLike, yaw: ArrayLike, length_m: ArrayLike, width_m: ArrayLike
) -> FloatArray:
    """Corners ``(..., 4, 2)`` [m] of oriented boxes: front-left, rear-left, rear-right, front-right (CCW)."""
    x, y, yaw, length, width = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (x, y, yaw, length_m, width_m))
    )
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    lon = np.array([0.5, -0.5, -0.5, 0.5]) * length[..., None]
    lat = np.array([0.5, 0.5, -0.5, -0.5]) * width[..., None]
    cx = x[..., None] + lon * c - lat * s
    cy = y[..., None] + lon * s + lat * c
    return np.stack([cx, cy], axis=-1)


def _axes(corners: FloatArray) -> FloatArray:
    """The two edge normals of each box, ``(..., 2, 2)``."""
    e0 = corners[..., 1, :] - corners[..., 0, :]
    e1 = corners[..., 2, :] - corners[..., 1, :]
    edges = np.stack([e0, e1], axis=-2)
    norm = np.linalg.norm(edges, axis=-1, keepdims=True)
    return edges / np.where(norm > 0.0, norm, 1.0)


def boxes_overlap(box_a: tuple[ArrayLike, ...], box_b: tuple[ArrayLike, ...]) -> NDArray[np.bool_]:
    """Whether oriented boxes overlap (separating-axis test; touching counts as overlap).

    Args:
        box_a, box_b: ``(x, y, yaw, length, width)`` tuples of broadcastable arrays.

    Returns:
        Boolean array of the broadcast shape.
    """
    ca, cb = box_corners(*box_a), box_corners(*box_b)
    ca, cb = np.broadcast_arrays(ca, cb)
    axes = np.concatenate([_axes(ca), _axes(cb)], axis=-2)  # (..., 4, 2)
    pa = np.einsum("...kd,...cd->...kc", axes, ca)  # (..., 4 axes, 4 corners)
    pb = np.einsum("...kd,...cd->...kc", axes, cb)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~separated.any(-1)


def _point_segment_distance(p: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    ab = b - a
    denom = np.maximum(np.sum(ab * ab, axis=-1), 1e-18)
    t = np.clip(np.sum((p - a) * ab, axis=-1) / denom, 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def box_distance(box_a: tuple[ArrayLike, ...], box_b: tuple[ArrayLike, ...]) -> FloatArray:
    """Smallest distance between the outlines of two oriented boxes [m]; 0 where they overlap."""
    ca, cb = box_corners(*box_a), box_corners(*box_b)
    ca, cb = np.broadcast_arrays(ca, cb)

    def corner_to_edges(p: FloatArray, q: FloatArray) -> FloatArray:
        # p: (..., 4, 2) corners; q: (..., 4, 2) polygon -> min over (corner, edge) pairs
        a = q[..., None, :, :]
        b = np.roll(q, -1, axis=-2)[..., None, :, :]
        return _point_segment_distance(p[..., :, None, :], a, b).min(axis=(-1, -2))

    d = np.minimum(corner_to_edges(ca, cb), corner_to_edges(cb, ca))
    return np.where(boxes_overlap(box_a, box_b), 0.0, d)


def polyline_arclength(points: ArrayLike) -> FloatArray:
    """Cumulative arc length ``(P,)`` of a polyline ``(P, 2)`` [m], starting at 0."""
    pts = np.asarray(points, dtype=np.float64)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])
