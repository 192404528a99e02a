"""The ego vehicle: Frenet kinematics along a reference line, pushed into SUMO every step.

The ego is a point-mass in Frenet coordinates ``(s, d)`` along the lane centre line of its route
(``d`` positive to the left). An action is a target longitudinal and lateral acceleration,
clipped to :class:`EgoLimits`. The resulting pose is written into SUMO with ``moveToXY`` (keeping
the ego route; :mod:`drarl_sumo.sim.control`) before each step, so SUMO's vehicles follow it and
its pedestrians see it coming.
:func:`step_ego` is pure; :class:`Ego` is the SUMO adapter.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike

from drarl_sumo.errors import SimError
from drarl_sumo.sim.control import add_controlled_vehicle, place_vehicle
from drarl_sumo.sim.geometry import FloatArray, polyline_arclength, wrap_angle
from drarl_sumo.sim.session import EGO_ID, SumoSim


class ReferenceLine:
    """A polyline with arc length: Frenet <-> Cartesian conversion.

    Args:
        points: ``(P, 2)`` polyline vertices [m], at least two distinct points.
    """

    def __init__(self, points: ArrayLike) -> None:
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])
        pts = pts[keep]
        if len(pts) < 2:
            raise SimError("a reference line needs at least two distinct points")
        self.points: FloatArray = pts
        self.s: FloatArray = polyline_arclength(pts)
        seg = np.diff(pts, axis=0)
        self._seg_yaw = np.arctan2(seg[:, 1], seg[:, 0])
        # plain-Python copies: pose_at runs several times per simulation step
        self._s_list = self.s.tolist()
        self._pts_list = pts.tolist()
        self._yaw_list = self._seg_yaw.tolist()

    @property
    def length_m(self) -> float:
        """Total arc length [m]."""
        return float(self.s[-1])

    def pose_at(self, s: float, d: float = 0.0) -> tuple[float, float, float]:
        """Position at arc length ``s`` and lateral offset ``d`` (left positive), and path yaw.

        ``s`` beyond the ends extrapolates along the first/last segment.
        """
        i = min(max(bisect.bisect_right(self._s_list, s) - 1, 0), len(self._s_list) - 2)
        yaw = self._yaw_list[i]
        ds = s - self._s_list[i]
        c, sn = math.cos(yaw), math.sin(yaw)
        px, py = self._pts_list[i]
        return px + ds * c - d * sn, py + ds * sn + d * c, yaw

    def project(self, x: float, y: float) -> tuple[float, float]:
        """Frenet ``(s, d)`` of a point (nearest segment)."""
        a = self.points[:-1]
        ab = np.diff(self.points, axis=0)
        L2 = np.sum(ab * ab, axis=1)
        p = np.array([x, y])
        t = np.clip(np.sum((p - a) * ab, axis=1) / L2, 0.0, 1.0)
        foot = a + t[:, None] * ab
        dist = np.linalg.norm(p - foot, axis=1)
        i = int(np.argmin(dist))
        cross = ab[i, 0] * (y - a[i, 1]) - ab[i, 1] * (x - a[i, 0])
        s = float(self.s[i] + t[i] * math.sqrt(L2[i]))
        return s, float(math.copysign(dist[i], cross))


@dataclass(frozen=True)
class EgoLimits:
    """Physical limits of the ego.

    Attributes:
        max_accel_mps2: largest longitudinal acceleration [m/s^2].
        max_decel_mps2: largest braking deceleration (positive) [m/s^2].
        max_lat_accel_mps2: largest lateral acceleration magnitude [m/s^2].
        max_speed_mps: top speed [m/s]; the ego never reverses.
        max_lat_speed_mps: largest lateral speed magnitude [m/s].
        d_min_m, d_max_m: lateral offset bounds from the reference line [m] (right, left).
    """

    max_accel_mps2: float = 3.0
    max_decel_mps2: float = 6.0
    max_lat_accel_mps2: float = 2.0
    max_speed_mps: float = 15.0
    max_lat_speed_mps: float = 1.5
    d_min_m: float = -1.5
    d_max_m: float = 1.5


@dataclass(frozen=True)
class EgoState:
    """Frenet state of the ego: arc length ``s`` [m], offset ``d`` [m], their rates [m/s]."""

    s: float
    d: float
    v_s: float
    v_d: float


def _clamp(value: float, lo: float, hi: float) -> float:
    return float(min(max(value, lo), hi))


def step_ego(
    state: EgoState, accel_lon_mps2: float, accel_lat_mps2: float, limits: EgoLimits, dt: float
) -> EgoState:
    """Advance the ego one step (semi-implicit Euler) under clipped accelerations.

    Args:
        state: current state.
        accel_lon_mps2, accel_lat_mps2: requested accelerations [m/s^2].
        limits: physical limits.
        dt: step [s].

    Returns:
        The next state: speeds clipped to ``[0, max_speed]`` and ``|v_d| <= max_lat_speed``,
        ``d`` clipped to its bounds (lateral speed zeroed when a bound is hit).
    """
    a_lon = _clamp(accel_lon_mps2, -limits.max_decel_mps2, limits.max_accel_mps2)
    a_lat = _clamp(accel_lat_mps2, -limits.max_lat_accel_mps2, limits.max_lat_accel_mps2)
    v_s = _clamp(state.v_s + a_lon * dt, 0.0, limits.max_speed_mps)
    v_d = _clamp(state.v_d + a_lat * dt, -limits.max_lat_speed_mps, limits.max_lat_speed_mps)
    s = state.s + 0.5 * (state.v_s + v_s) * dt
    d = state.d + v_d * dt
    if d <= limits.d_min_m or d >= limits.d_max_m:
        d = _clamp(d, limits.d_min_m, limits.d_max_m)
        v_d = 0.0
    return EgoState(s=s, d=d, v_s=v_s, v_d=v_d)


def ego_yaw(path_yaw: float, state: EgoState) -> float:
    """Heading of the ego: path direction plus the slip of its lateral motion [rad], in (-pi, pi]."""
    a = path_yaw + math.atan2(state.v_d, max(state.v_s, 1.0))
    return a if -math.pi < a <= math.pi else float(wrap_angle(a))


def idm_accel(
    speed_mps: float,
    desired_speed_mps: float,
    gap_m: float | None,
    lead_speed_mps: float,
    *,
    max_accel_mps2: float = 1.5,
    comfort_decel_mps2: float = 2.0,
    time_gap_s: float = 1.5,
    jam_distance_m: float = 2.0,
    delta: float = 4.0,
) -> float:
    """Intelligent Driver Model acceleration [m/s^2] (Treiber et al., 2000).

    ``gap_m`` is the bumper-to-bumper gap to the leader, or None for a free road.
    """
    v = max(speed_mps, 0.0)
    free = 1.0 - (v / max(desired_speed_mps, 0.1)) ** delta
    if gap_m is None:
        return max_accel_mps2 * free
    dv = v - lead_speed_mps
    s_star = jam_distance_m + max(
        0.0, v * time_gap_s + v * dv / (2.0 * math.sqrt(max_accel_mps2 * comfort_decel_mps2))
    )
    return max_accel_mps2 * (free - (s_star / max(gap_m, 0.1)) ** 2)


class Ego:
    """The ego in a running simulation.

    Args:
        sim: the running simulation.
        route: ego route (edge ids).
        reference: its reference line (usually :func:`drarl_sumo.sim.netgeom.route_reference_line`).
        limits: physical limits.
        start: initial Frenet state.
        length_m, width_m: ego box size [m].
    """

    def __init__(
        self,
        sim: SumoSim,
        route: tuple[str, ...],
        reference: ReferenceLine,
        limits: EgoLimits | None = None,
        start: EgoState | None = None,
        length_m: float = 4.5,
        width_m: float = 1.8,
    ) -> None:
        self.sim = sim
        self.route = tuple(route)
        self.reference = reference
        self.limits = limits or EgoLimits()
        self.state = start or EgoState(s=0.0, d=0.0, v_s=0.0, v_d=0.0)
        self.length_m = length_m
        self.width_m = width_m
        self._spawned = False
        self._cache_state: EgoState | None = None
        self._cache = (0.0, 0.0, 0.0, 0.0, 0.0)

    def spawn(self) -> None:
        """Add the ego to SUMO at its start state (takes effect with the next step).

        Raises:
            SimError: SUMO refused the ego on its route.
        """
        add_controlled_vehicle(
            self.sim,
            EGO_ID,
            self.route,
            vtype="ego",
            kind=None,  # the snapshot leaves the ego out
            length_m=self.length_m,
            width_m=self.width_m,
            subscribe=False,
        )
        self._spawned = True
        self.push()

    def _kinematics(self) -> tuple[float, float, float, float, float]:
        """``(x, y, yaw, vx, vy)`` of the current state (cached per state)."""
        if self._cache_state is not self.state:
            st = self.state
            x, y, path_yaw = self.reference.pose_at(st.s, st.d)
            c, s = math.cos(path_yaw), math.sin(path_yaw)
            self._cache = (x, y, ego_yaw(path_yaw, st), st.v_s * c - st.v_d * s, st.v_s * s + st.v_d * c)
            self._cache_state = st
        return self._cache

    def pose(self) -> tuple[float, float, float]:
        """Box centre ``(x, y)`` [m] and yaw [rad] of the current state."""
        x, y, yaw, _, _ = self._kinematics()
        return x, y, yaw

    def velocity(self) -> tuple[float, float]:
        """World-frame velocity ``(vx, vy)`` [m/s] of the current state (along the reference line)."""
        _, _, _, vx, vy = self._kinematics()
        return vx, vy

    def push(self) -> None:
        """Write the current pose into SUMO (effective in the next step), keeping the ego's route."""
        if not self._spawned:
            raise SimError("the ego has not been spawned")
        x, y, yaw = self.pose()
        place_vehicle(self.sim, EGO_ID, x, y, yaw, self.length_m, keep_route=3)

    def apply(self, accel_lon_mps2: float, accel_lat_mps2: float) -> EgoState:
        """Advance the kinematics by one simulation step under an action and push the pose."""
        self.state = step_ego(self.state, accel_lon_mps2, accel_lat_mps2, self.limits, self.sim.dt)
        self.push()
        return self.state

    def set_state(self, state: EgoState) -> None:
        """Teleport the kinematic state (e.g. to start a replay at a logged frame)."""
        self.state = replace(state)
        if self._spawned:
            self.push()

    def leader(self, horizon_m: float = 100.0) -> tuple[str, float] | None:
        """SUMO's leader of the ego on its lane: ``(id, gap_m)`` or None."""
        res = self.sim.ts.vehicle.getLeader(EGO_ID, horizon_m)
        if not res or not res[0]:
            return None
        return str(res[0]), float(res[1])
