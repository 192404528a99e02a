"""drarl_sumo.sim.geometry: the SUMO pose convention and oriented-box overlap / distance.

Pure numpy: no SUMO runs here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drarl_sumo.sim.geometry import (
    box_corners,
    box_distance,
    boxes_overlap,
    polyline_arclength,
    pose_from_sumo,
    sumo_angle_from_yaw,
    sumo_from_pose,
    wrap_angle,
    yaw_from_sumo_angle,
)

coords = st.floats(-1000.0, 1000.0, allow_nan=False)
sumo_angles = st.floats(0.0, 360.0, exclude_max=True, allow_nan=False)
yaws = st.floats(-math.pi, math.pi, allow_nan=False)
lengths = st.floats(0.1, 20.0, allow_nan=False)
widths = st.floats(0.1, 5.0, allow_nan=False)
boxes = st.tuples(st.floats(-20.0, 20.0), st.floats(-20.0, 20.0), yaws, lengths, widths)


def _angle_gap_deg(a: float, b: float) -> float:
    """Smallest difference between two headings [deg]."""
    return abs((a - b + 180.0) % 360.0 - 180.0)


def _perimeter_points(box: tuple[float, ...], n: int = 200) -> np.ndarray:
    """``(4 n, 2)`` points spaced along the outline of a box."""
    corners = box_corners(*box)
    t = np.linspace(0.0, 1.0, n, endpoint=False)[:, None]
    return np.concatenate([corners[i] + t * (corners[(i + 1) % 4] - corners[i]) for i in range(4)])


# --- angles -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("angle_deg", "yaw_rad"),
    [(0.0, math.pi / 2), (90.0, 0.0), (180.0, -math.pi / 2), (270.0, math.pi), (45.0, math.pi / 4)],
)
def test_sumo_angle_known_values(angle_deg: float, yaw_rad: float) -> None:
    # SUMO: degrees clockwise from north; project: radians counter-clockwise from east
    assert float(yaw_from_sumo_angle(angle_deg)) == pytest.approx(yaw_rad, abs=1e-12)
    assert float(sumo_angle_from_yaw(yaw_rad)) == pytest.approx(angle_deg, abs=1e-9)


def test_yaw_range_is_half_open() -> None:
    yaw = yaw_from_sumo_angle(np.linspace(0.0, 720.0, 1441))
    assert np.all(yaw > -math.pi)
    assert np.all(yaw <= math.pi)
    assert float(wrap_angle(-math.pi)) == pytest.approx(math.pi)
    angle = sumo_angle_from_yaw(np.linspace(-10.0, 10.0, 1001))
    assert np.all((angle >= 0.0) & (angle < 360.0))


@given(sumo_angles)
def test_sumo_angle_round_trip(angle_deg: float) -> None:
    back = float(sumo_angle_from_yaw(yaw_from_sumo_angle(angle_deg)))
    assert _angle_gap_deg(back, angle_deg) < 1e-9


@given(yaws)
def test_yaw_round_trip(yaw_rad: float) -> None:
    back = float(yaw_from_sumo_angle(sumo_angle_from_yaw(yaw_rad)))
    assert abs(float(wrap_angle(back - yaw_rad))) < 1e-9


# --- front bumper <-> centre --------------------------------------------------------------------


def test_pose_from_sumo_known_values() -> None:
    # heading east (90 deg): the centre is half a length west of the front bumper
    x, y, yaw = pose_from_sumo(10.0, -1.6, 90.0, 4.0)
    assert (float(x), float(y), float(yaw)) == pytest.approx((8.0, -1.6, 0.0), abs=1e-12)
    # heading north (0 deg): the centre is half a length south of it
    x, y, yaw = pose_from_sumo(1.6, 20.0, 0.0, 5.0)
    assert (float(x), float(y), float(yaw)) == pytest.approx((1.6, 17.5, math.pi / 2), abs=1e-12)
    # heading south-west (225 deg)
    x, y, _ = pose_from_sumo(0.0, 0.0, 225.0, 2.0 * math.sqrt(2.0))
    assert (float(x), float(y)) == pytest.approx((1.0, 1.0), abs=1e-12)


@given(coords, coords, yaws, lengths)
def test_centre_front_bumper_round_trip(x: float, y: float, yaw: float, length: float) -> None:
    xf, yf, angle = sumo_from_pose(x, y, yaw, length)
    # the bumper is half a length ahead of the centre
    assert math.hypot(float(xf) - x, float(yf) - y) == pytest.approx(0.5 * length, rel=1e-9, abs=1e-9)
    x2, y2, yaw2 = pose_from_sumo(xf, yf, angle, length)
    assert float(x2) == pytest.approx(x, abs=1e-9)
    assert float(y2) == pytest.approx(y, abs=1e-9)
    assert abs(float(wrap_angle(yaw2 - yaw))) < 1e-9


@given(coords, coords, sumo_angles, lengths)
def test_front_bumper_centre_round_trip(xf: float, yf: float, angle: float, length: float) -> None:
    x, y, yaw = pose_from_sumo(xf, yf, angle, length)
    xf2, yf2, angle2 = sumo_from_pose(x, y, yaw, length)
    assert float(xf2) == pytest.approx(xf, abs=1e-9)
    assert float(yf2) == pytest.approx(yf, abs=1e-9)
    assert _angle_gap_deg(float(angle2), angle) < 1e-9


def test_pose_conversion_broadcasts() -> None:
    xf = np.array([10.0, 0.0, -5.0])
    yf = np.array([0.0, 10.0, 3.0])
    angle = np.array([90.0, 0.0, 270.0])
    x, y, yaw = pose_from_sumo(xf, yf, angle, 4.0)
    assert x.shape == y.shape == yaw.shape == (3,)
    np.testing.assert_allclose(x, [8.0, 0.0, -3.0], atol=1e-12)
    np.testing.assert_allclose(y, [0.0, 8.0, 3.0], atol=1e-12)


# --- overlap ------------------------------------------------------------------------------------


def test_box_corners_order_and_size() -> None:
    c = box_corners(0.0, 0.0, 0.0, 4.0, 2.0)
    np.testing.assert_allclose(c, [[2.0, 1.0], [-2.0, 1.0], [-2.0, -1.0], [2.0, -1.0]], atol=1e-12)
    c = box_corners(1.0, 2.0, math.pi / 2, 4.0, 2.0)  # pointing north: the front is at y + 2
    np.testing.assert_allclose(c[0], [0.0, 4.0], atol=1e-12)


def test_touching_boxes_overlap() -> None:
    a = (0.0, 0.0, 0.0, 4.0, 2.0)
    assert bool(boxes_overlap(a, (4.0, 0.0, 0.0, 4.0, 2.0)))  # rear bumper on front bumper
    assert bool(boxes_overlap(a, (0.0, 2.0, 0.0, 4.0, 2.0)))  # side by side, sharing an edge
    assert bool(boxes_overlap(a, (4.0, 2.0, 0.0, 4.0, 2.0)))  # sharing one corner


def test_separated_boxes_do_not_overlap() -> None:
    a = (0.0, 0.0, 0.0, 4.0, 2.0)
    assert not bool(boxes_overlap(a, (4.01, 0.0, 0.0, 4.0, 2.0)))
    assert not bool(boxes_overlap(a, (0.0, -2.01, 0.0, 4.0, 2.0)))
    assert not bool(boxes_overlap(a, (100.0, 100.0, 1.0, 4.0, 2.0)))


def test_rotated_box_overlap() -> None:
    a = (0.0, 0.0, 0.0, 2.0, 2.0)
    reach = math.sqrt(2.0)  # centre-to-corner of a 2 m square turned by 45 deg
    assert bool(boxes_overlap(a, (1.0 + reach - 0.01, 0.0, math.pi / 4, 2.0, 2.0)))
    assert not bool(boxes_overlap(a, (1.0 + reach + 0.01, 0.0, math.pi / 4, 2.0, 2.0)))
    # bounding boxes overlap, the boxes themselves do not: only a separating axis at 45 deg shows it
    b = (1.9, 1.9, math.pi / 4, 2.0, 2.0)
    assert not bool(boxes_overlap(a, b))
    assert bool(boxes_overlap(a, (1.6, 1.6, math.pi / 4, 2.0, 2.0)))


def test_contained_box_overlaps() -> None:
    big = (0.0, 0.0, 0.3, 10.0, 6.0)
    small = (0.5, -0.2, 1.2, 1.0, 0.5)
    assert bool(boxes_overlap(big, small))
    assert bool(boxes_overlap(small, big))
    assert float(box_distance(big, small)) == 0.0


@given(boxes, boxes)
def test_overlap_is_symmetric(a: tuple[float, ...], b: tuple[float, ...]) -> None:
    assert bool(boxes_overlap(a, b)) == bool(boxes_overlap(b, a))


# --- distance -----------------------------------------------------------------------------------


def test_distance_between_parallel_boxes() -> None:
    # two cars side by side, their long sides 3 m apart
    a = (0.0, 0.0, 0.0, 4.0, 2.0)
    b = (1.0, 5.0, 0.0, 4.0, 2.0)
    assert float(box_distance(a, b)) == pytest.approx(3.0, abs=1e-12)
    # the same, turned by 30 deg as a whole
    yaw = math.radians(30.0)
    bx, by = 1.0 * math.cos(yaw) - 5.0 * math.sin(yaw), 1.0 * math.sin(yaw) + 5.0 * math.cos(yaw)
    assert float(box_distance((0.0, 0.0, yaw, 4.0, 2.0), (bx, by, yaw, 4.0, 2.0))) == pytest.approx(3.0)
    # one behind the other: bumper-to-bumper gap 3 m
    assert float(box_distance(a, (7.0, 0.0, 0.0, 4.0, 2.0))) == pytest.approx(3.0, abs=1e-12)


def test_distance_corner_to_corner() -> None:
    a = (0.0, 0.0, 0.0, 2.0, 2.0)
    b = (5.0, 6.0, 0.0, 2.0, 2.0)  # nearest corners (1, 1) and (4, 5)
    assert float(box_distance(a, b)) == pytest.approx(5.0, abs=1e-12)
    # a 45-deg box pointing its corner at the side of an axis-aligned one
    reach = math.sqrt(2.0)
    assert float(box_distance(a, (1.0 + reach + 0.5, 0.0, math.pi / 4, 2.0, 2.0))) == pytest.approx(0.5)
    # the diagonal case where only the 45-deg axis separates them
    gap = (1.9 + 1.9 - reach - 2.0) / math.sqrt(2.0)
    assert float(box_distance(a, (1.9, 1.9, math.pi / 4, 2.0, 2.0))) == pytest.approx(gap, abs=1e-9)


def test_distance_zero_when_overlapping() -> None:
    a = (0.0, 0.0, 0.0, 4.0, 2.0)
    assert float(box_distance(a, (1.0, 0.5, 0.7, 4.0, 2.0))) == 0.0
    assert float(box_distance(a, (4.0, 0.0, 0.0, 4.0, 2.0))) == 0.0  # touching
    assert float(box_distance(a, a)) == 0.0


@settings(max_examples=60, deadline=None)
@given(boxes, boxes)
def test_distance_matches_brute_force(a: tuple[float, ...], b: tuple[float, ...]) -> None:
    d = float(box_distance(a, b))
    assert d >= 0.0
    assert d == pytest.approx(float(box_distance(b, a)), abs=1e-9)
    assert (d == 0.0) == bool(boxes_overlap(a, b))
    if d > 0.0:
        pa, pb = _perimeter_points(a), _perimeter_points(b)
        brute = float(np.min(np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=-1)))
        # outlines sampled every <= 0.1 m: the sampled minimum is at most a step too large
        spacing = max(a[3], a[4], b[3], b[4]) / 200.0
        assert d <= brute + 1e-9
        assert brute - d <= 2.0 * spacing


def test_overlap_and_distance_broadcast() -> None:
    # one ego box against a row of obstacles along +x, bumper gaps -1, 0, 1, 2 m
    ego = (0.0, 0.0, 0.0, 4.0, 2.0)
    xs = np.array([3.0, 4.0, 5.0, 6.0])
    row = (xs, 0.0, 0.0, 4.0, 2.0)
    assert boxes_overlap(ego, row).tolist() == [True, True, False, False]
    np.testing.assert_allclose(box_distance(ego, row), [0.0, 0.0, 1.0, 2.0], atol=1e-12)
    # (3, 1) against (4,) gives every pair, equal to the one-by-one results
    ax = np.array([[0.0], [10.0], [20.0]])
    ay = np.zeros((3, 1))
    bx = np.array([1.0, 5.0, 12.0, 30.0])
    byaw = np.array([0.0, 0.5, 1.0, 1.5])
    pair = box_distance((ax, ay, 0.2, 4.0, 2.0), (bx, 1.0, byaw, 3.0, 1.5))
    over = boxes_overlap((ax, ay, 0.2, 4.0, 2.0), (bx, 1.0, byaw, 3.0, 1.5))
    assert pair.shape == over.shape == (3, 4)
    for i in range(3):
        for j in range(4):
            one_a = (float(ax[i, 0]), 0.0, 0.2, 4.0, 2.0)
            one_b = (float(bx[j]), 1.0, float(byaw[j]), 3.0, 1.5)
            assert pair[i, j] == pytest.approx(float(box_distance(one_a, one_b)), abs=1e-12)
            assert over[i, j] == bool(boxes_overlap(one_a, one_b))


def test_polyline_arclength() -> None:
    s = polyline_arclength([[0.0, 0.0], [3.0, 4.0], [3.0, 10.0]])
    np.testing.assert_allclose(s, [0.0, 5.0, 11.0])


def test_sumo_angle_just_past_north_is_below_360() -> None:
    just_past_north = np.nextafter(math.pi / 2, 4.0)  # the smallest yaw a hair left of north
    angle = float(sumo_angle_from_yaw(just_past_north))
    assert 0.0 <= angle < 360.0
