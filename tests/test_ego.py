"""drarl_sumo.sim.ego: the reference line, the ego's Frenet kinematics and the IDM law.

Pure functions only; the SUMO adapter :class:`~drarl_sumo.sim.ego.Ego` runs inside the recorder
(tests/test_record.py).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from drarl_sumo.errors import SimError
from drarl_sumo.sim.ego import EgoLimits, EgoState, ReferenceLine, ego_yaw, idm_accel, step_ego

DT = 0.1
LIMITS = EgoLimits()
#: An L: 10 m east, then 10 m north (a left turn at (10, 0)).
L_SHAPE = [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]


# --- reference line -----------------------------------------------------------------------------


def test_reference_line_known_poses() -> None:
    ref = ReferenceLine(L_SHAPE)
    assert ref.length_m == pytest.approx(20.0)
    assert ref.pose_at(5.0) == pytest.approx((5.0, 0.0, 0.0))
    assert ref.pose_at(5.0, 1.0) == pytest.approx((5.0, 1.0, 0.0))  # d > 0 is to the left
    assert ref.pose_at(15.0, -2.0) == pytest.approx((12.0, 5.0, math.pi / 2))
    assert ref.pose_at(25.0) == pytest.approx((10.0, 15.0, math.pi / 2))  # extrapolated past the end
    assert ref.pose_at(-3.0) == pytest.approx((-3.0, 0.0, 0.0))
    assert ref.project(12.0, 5.0) == pytest.approx((15.0, -2.0))
    assert ref.project(5.0, 1.0) == pytest.approx((5.0, 1.0))


def test_reference_line_drops_repeated_points() -> None:
    ref = ReferenceLine([[0.0, 0.0], [0.0, 0.0], [4.0, 3.0], [4.0, 3.0]])
    assert ref.length_m == pytest.approx(5.0)
    assert len(ref.points) == 2


def test_reference_line_needs_two_distinct_points() -> None:
    with pytest.raises(SimError, match="two distinct points"):
        ReferenceLine([[1.0, 1.0], [1.0, 1.0]])


@given(st.floats(0.0, 20.0), st.floats(-3.0, 3.0))
def test_pose_at_project_round_trip_on_an_l(s: float, d: float) -> None:
    # inside the corner (d > 0) a point is only unambiguous while it is nearer its own leg
    assume(d <= 0.0 or d < abs(s - 10.0) - 1e-6)
    ref = ReferenceLine(L_SHAPE)
    x, y, _ = ref.pose_at(s, d)
    s2, d2 = ref.project(x, y)
    assert s2 == pytest.approx(s, abs=1e-9)
    assert d2 == pytest.approx(d, abs=1e-9)


@given(st.floats(0.0, 20.0))
def test_centre_line_points_project_onto_the_line(s: float) -> None:
    ref = ReferenceLine(L_SHAPE)
    x, y, yaw = ref.pose_at(s)
    assert ref.project(x, y) == pytest.approx((s, 0.0), abs=1e-9)
    assert yaw == pytest.approx(0.0 if s < 10.0 else math.pi / 2)


# --- kinematics ---------------------------------------------------------------------------------

states = st.builds(
    EgoState,
    s=st.floats(0.0, 100.0),
    d=st.floats(LIMITS.d_min_m, LIMITS.d_max_m),
    v_s=st.floats(0.0, LIMITS.max_speed_mps),
    v_d=st.floats(-LIMITS.max_lat_speed_mps, LIMITS.max_lat_speed_mps),
)
accels = st.floats(-50.0, 50.0)


@given(states, accels, accels)
def test_step_ego_respects_every_limit(state: EgoState, a_lon: float, a_lat: float) -> None:
    nxt = step_ego(state, a_lon, a_lat, LIMITS, DT)
    eps = 1e-9
    assert 0.0 <= nxt.v_s <= LIMITS.max_speed_mps
    assert abs(nxt.v_d) <= LIMITS.max_lat_speed_mps
    assert LIMITS.d_min_m <= nxt.d <= LIMITS.d_max_m
    # the speed changes by at most the clipped acceleration
    assert -LIMITS.max_decel_mps2 * DT - eps <= nxt.v_s - state.v_s <= LIMITS.max_accel_mps2 * DT + eps
    # lateral speed too, except where a bound zeroes it
    if nxt.d not in (LIMITS.d_min_m, LIMITS.d_max_m):
        assert abs(nxt.v_d - state.v_d) <= LIMITS.max_lat_accel_mps2 * DT + eps
    else:
        assert nxt.v_d == 0.0
    # the ego never reverses
    assert nxt.s >= state.s


def test_step_ego_clips_d_and_zeroes_lateral_speed() -> None:
    nxt = step_ego(EgoState(s=0.0, d=1.45, v_s=5.0, v_d=1.0), 0.0, 2.0, LIMITS, DT)
    assert nxt.d == LIMITS.d_max_m
    assert nxt.v_d == 0.0
    nxt = step_ego(EgoState(s=0.0, d=-1.45, v_s=5.0, v_d=-1.5), 0.0, -100.0, LIMITS, DT)
    assert nxt.d == LIMITS.d_min_m
    assert nxt.v_d == 0.0


def test_step_ego_clips_accelerations() -> None:
    fast = step_ego(EgoState(s=0.0, d=0.0, v_s=5.0, v_d=0.0), 100.0, 100.0, LIMITS, DT)
    assert fast.v_s == pytest.approx(5.0 + LIMITS.max_accel_mps2 * DT)
    assert fast.v_d == pytest.approx(LIMITS.max_lat_accel_mps2 * DT)
    hard = step_ego(EgoState(s=0.0, d=0.0, v_s=5.0, v_d=0.0), -100.0, 0.0, LIMITS, DT)
    assert hard.v_s == pytest.approx(5.0 - LIMITS.max_decel_mps2 * DT)
    top = step_ego(EgoState(s=0.0, d=0.0, v_s=LIMITS.max_speed_mps, v_d=0.0), 3.0, 0.0, LIMITS, DT)
    assert top.v_s == LIMITS.max_speed_mps


@pytest.mark.parametrize(("v0", "a"), [(5.0, 1.0), (0.0, 3.0), (12.0, -2.0)])
def test_constant_acceleration_gives_the_kinematic_distance(v0: float, a: float) -> None:
    state = EgoState(s=0.0, d=0.0, v_s=v0, v_d=0.0)
    steps = 40
    for _ in range(steps):
        state = step_ego(state, a, 0.0, LIMITS, DT)
    t = steps * DT
    assert state.v_s == pytest.approx(v0 + a * t, abs=1e-9)
    assert state.s == pytest.approx(v0 * t + 0.5 * a * t * t, abs=1e-9)
    assert state.d == 0.0


def test_full_braking_stops_within_the_stopping_distance() -> None:
    v0 = 10.0
    state = EgoState(s=0.0, d=0.0, v_s=v0, v_d=0.0)
    speeds = []
    for _ in range(50):
        state = step_ego(state, -100.0, 0.0, LIMITS, DT)
        speeds.append(state.v_s)
    assert state.v_s == 0.0
    assert min(speeds) >= 0.0
    # v^2 / (2 a), up to the part of a step in which the car comes to rest
    assert state.s == pytest.approx(v0**2 / (2.0 * LIMITS.max_decel_mps2), abs=LIMITS.max_decel_mps2 * DT**2)


def test_ego_yaw_follows_lateral_motion() -> None:
    assert ego_yaw(0.3, EgoState(s=0.0, d=0.0, v_s=10.0, v_d=0.0)) == pytest.approx(0.3)
    assert ego_yaw(0.0, EgoState(s=0.0, d=0.0, v_s=10.0, v_d=1.0)) == pytest.approx(math.atan2(1.0, 10.0))
    assert ego_yaw(math.pi, EgoState(s=0.0, d=0.0, v_s=10.0, v_d=1.0)) < 0.0  # wrapped into (-pi, pi]


# --- IDM ----------------------------------------------------------------------------------------


def test_idm_free_road() -> None:
    assert idm_accel(0.0, 10.0, None, 0.0) == pytest.approx(1.5)  # the maximum acceleration
    assert idm_accel(5.0, 10.0, None, 0.0) > 0.0
    assert idm_accel(10.0, 10.0, None, 0.0) == pytest.approx(0.0, abs=1e-12)
    assert idm_accel(12.0, 10.0, None, 0.0) < 0.0
    # a leader far ahead is (almost) a free road
    assert idm_accel(10.0, 10.0, 1000.0, 10.0) == pytest.approx(0.0, abs=0.01)


def test_idm_brakes_hard_for_a_stopped_leader_close_ahead() -> None:
    a = idm_accel(10.0, 13.0, 5.0, 0.0, comfort_decel_mps2=2.0)
    assert a < -3.0 * 2.0
    # more gap, less braking
    assert idm_accel(10.0, 13.0, 20.0, 0.0) > a
    # at rest at the jam distance behind a stopped leader: equilibrium
    assert idm_accel(0.0, 13.0, 2.0, 0.0, jam_distance_m=2.0) == pytest.approx(0.0, abs=1e-12)


def test_idm_ego_stops_behind_a_stopped_leader() -> None:
    """Closing in at 10 m/s on a car standing 60 m ahead: the ego stops short of it, never reverses."""
    leader_rear_s = 60.0
    state = EgoState(s=0.0, d=0.0, v_s=10.0, v_d=0.0)
    gaps = []
    for _ in range(600):
        gap = leader_rear_s - state.s
        gaps.append(gap)
        state = step_ego(state, idm_accel(state.v_s, 10.0, gap, 0.0), 0.0, LIMITS, DT)
    assert state.v_s < 0.05
    assert min(gaps) > 0.5
    assert leader_rear_s - state.s == pytest.approx(2.0, abs=0.5)  # settles near the jam distance
    assert np.all(np.diff(gaps) <= 1e-12)
