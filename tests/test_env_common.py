"""drarl_sumo.envs.common: the pure observation, action, reward and "stuck" functions (no SUMO)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drarl_sumo.cases import OBJECT_KINDS
from drarl_sumo.envs.common import (
    EGO_FEATURES,
    OBJECT_FEATURES,
    OUTCOMES,
    ActionConfig,
    EgoView,
    ObservationConfig,
    RewardConfig,
    StuckClock,
    StuckRule,
    build_observation,
    ego_features,
    object_features,
    observation_size,
    observed_objects,
    outcome_rates,
    reward_terms,
    road_is_free,
    scale_action,
    to_ego_frame,
    to_pose_frame,
    vulnerable_ahead,
)
from drarl_sumo.errors import ConfigError

NORTH = math.pi / 2  # yaw is CCW from +x: heading north is +90 deg
EAST = 0.0


def _ego(
    x: float = 0.0,
    y: float = 0.0,
    yaw: float = EAST,
    vx: float = 0.0,
    vy: float = 0.0,
    **kw: float,
) -> EgoView:
    fields = {
        "v_s": math.hypot(vx, vy),
        "v_d": 0.0,
        "d": 0.0,
        "s": 10.0,
        "route_length_m": 200.0,
        "next_junction_m": None,
        "route_turn": 0.0,
        "prev_action": (0.0, 0.0),
    }
    fields.update(kw)
    return EgoView(x=x, y=y, yaw=yaw, vx=vx, vy=vy, **fields)


def _arr(*values: float) -> np.ndarray:
    return np.asarray(values, dtype=np.float64)


# --- action scaling --------------------------------------------------------------------------------


def test_full_throttle_and_full_brake_scale_to_their_own_limits() -> None:
    cfg = ActionConfig(max_accel_mps2=2.5, max_decel_mps2=6.0, max_lat_accel_mps2=1.5)
    assert scale_action(np.array([1.0, 0.0]), cfg) == (2.5, 0.0)
    assert scale_action(np.array([-1.0, 0.0]), cfg) == (-6.0, 0.0)
    assert scale_action(np.array([0.0, 1.0]), cfg) == (0.0, 1.5)
    assert scale_action(np.array([0.0, -1.0]), cfg) == (0.0, -1.5)


def test_half_action_is_asymmetric_braking_stronger_than_accelerating() -> None:
    cfg = ActionConfig()
    lon_up, lat_left = scale_action(np.array([0.5, 0.5]), cfg)
    lon_down, lat_right = scale_action(np.array([-0.5, -0.5]), cfg)
    assert lon_up == pytest.approx(0.5 * cfg.max_accel_mps2)
    assert lon_down == pytest.approx(-0.5 * cfg.max_decel_mps2)
    assert abs(lon_down) > abs(lon_up)
    assert lat_left == pytest.approx(-lat_right)  # lateral scaling is symmetric


@pytest.mark.parametrize(
    ("action", "expected"),
    [((3.0, -7.0), (2.5, -1.5)), ((-2.0, 2.0), (-6.0, 1.5)), ((1e9, 1e9), (2.5, 1.5))],
)
def test_out_of_range_actions_are_clipped(action: tuple[float, float], expected: tuple[float, float]) -> None:
    assert scale_action(np.array(action), ActionConfig()) == pytest.approx(expected)


def test_scale_action_accepts_any_shape_holding_two_values() -> None:
    assert scale_action(np.array([[0.2], [-0.4]], dtype=np.float32), ActionConfig()) == pytest.approx(
        (0.5, -0.6)
    )


# --- reward ------------------------------------------------------------------------------------------


def test_efficiency_reward_is_proportional_to_speed_and_capped_at_speed_ref() -> None:
    cfg = RewardConfig(efficiency_weight=0.02, speed_ref_mps=12.0)
    r = [reward_terms(v, 0.0, 100.0, False, cfg)["r_e"] for v in (0.0, 3.0, 6.0, 12.0, 20.0)]
    assert r == pytest.approx([0.0, 0.005, 0.01, 0.02, 0.02])
    assert reward_terms(-2.0, 0.0, 100.0, False, cfg)["r_e"] == 0.0  # reversing earns nothing


def test_progress_reward_is_proportional_to_the_route_fraction_covered() -> None:
    cfg = RewardConfig(progress_weight=5.0)
    assert reward_terms(0.0, 10.0, 100.0, False, cfg)["r_p"] == pytest.approx(0.5)
    assert reward_terms(0.0, 20.0, 100.0, False, cfg)["r_p"] == pytest.approx(1.0)
    assert reward_terms(0.0, 20.0, 200.0, False, cfg)["r_p"] == pytest.approx(0.5)
    # covering the whole route in any number of pieces is worth progress_weight
    pieces = [reward_terms(0.0, ds, 150.0, False, cfg)["r_p"] for ds in (40.0, 60.0, 50.0)]
    assert sum(pieces) == pytest.approx(cfg.progress_weight)
    # going backwards costs what going forwards earns
    assert reward_terms(0.0, -10.0, 100.0, False, cfg)["r_p"] == pytest.approx(-0.5)


def test_collision_penalty_only_on_a_collision() -> None:
    cfg = RewardConfig(collision_penalty=-10.0)
    hit = reward_terms(8.0, 2.0, 100.0, True, cfg)
    safe = reward_terms(8.0, 2.0, 100.0, False, cfg)
    assert hit["r_c"] == -10.0
    assert safe["r_c"] == 0.0
    # the other terms do not depend on the collision flag
    assert (hit["r_e"], hit["r_p"]) == (safe["r_e"], safe["r_p"])
    assert set(hit) == {"r_e", "r_p", "r_c"}


# --- stuck -------------------------------------------------------------------------------------------


def _run_clock(clock: StuckClock, n: int, speed: float, free: bool, dt: float) -> list[bool]:
    return [clock.update(speed, free, dt) for _ in range(n)]


def test_stuck_only_after_more_than_duration_of_slow_on_a_free_road() -> None:
    clock = StuckClock(StuckRule(speed_mps=0.5, duration_s=10.0))
    # dt = 0.5 s is exact in binary: 20 updates are exactly 10 s, which is not "more than" 10 s
    assert not any(_run_clock(clock, 20, 0.0, True, 0.5))
    assert clock.update(0.0, True, 0.5)  # 10.5 s
    assert clock.update(0.2, True, 0.5)  # stays stuck while slow


def test_moving_at_the_threshold_speed_is_not_slow() -> None:
    clock = StuckClock(StuckRule(speed_mps=0.5, duration_s=10.0))
    assert not any(_run_clock(clock, 100, 0.5, True, 0.5))
    assert clock.slow_free_s == 0.0


def test_speeding_up_resets_the_stuck_clock() -> None:
    clock = StuckClock(StuckRule(speed_mps=0.5, duration_s=10.0))
    _run_clock(clock, 20, 0.0, True, 0.5)
    assert not clock.update(1.0, True, 0.5)  # moving: the clock restarts
    assert clock.slow_free_s == 0.0
    assert not any(_run_clock(clock, 20, 0.0, True, 0.5))
    assert clock.update(0.0, True, 0.5)


def test_a_blocker_ahead_resets_the_stuck_clock() -> None:
    clock = StuckClock(StuckRule(speed_mps=0.5, duration_s=10.0))
    _run_clock(clock, 20, 0.0, True, 0.5)
    assert not clock.update(0.0, False, 0.5)  # waiting behind something is not being stuck
    assert clock.slow_free_s == 0.0
    assert not any(_run_clock(clock, 20, 0.0, True, 0.5))
    assert clock.update(0.0, True, 0.5)


# --- free road ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("x", "y", "free"),
    [
        (10.0, 0.0, False),  # straight ahead, close
        (19.9, 2.4, False),  # inside the corridor near its corner
        (10.0, -2.4, False),
        (10.0, 2.6, True),  # beside the corridor (left)
        (10.0, -2.6, True),  # beside the corridor (right)
        (20.5, 0.0, True),  # beyond free_distance_m
        (-5.0, 0.0, True),  # behind
    ],
)
def test_road_is_free_checks_a_corridor_ahead_of_an_ego_heading_east(x: float, y: float, free: bool) -> None:
    rule = StuckRule(free_distance_m=20.0, free_half_width_m=2.5)
    assert road_is_free(_ego(yaw=EAST), _arr(x), _arr(y), rule) is free


def test_road_is_free_corridor_turns_with_the_ego() -> None:
    rule = StuckRule(free_distance_m=20.0, free_half_width_m=2.5)
    ego = _ego(x=100.0, y=50.0, yaw=NORTH)
    assert not road_is_free(ego, _arr(100.0), _arr(60.0), rule)  # 10 m north = ahead
    assert road_is_free(ego, _arr(110.0), _arr(50.0), rule)  # 10 m east = to the right
    assert not road_is_free(ego, _arr(110.0, 100.0), _arr(50.0, 60.0), rule)  # any blocker counts
    assert road_is_free(ego, _arr(), _arr(), rule)


def test_road_is_free_ignores_object_velocities_and_ego_speed() -> None:
    rule = StuckRule()
    assert not road_is_free(_ego(vx=10.0), _arr(10.0), _arr(0.0), rule)


# --- observation -------------------------------------------------------------------------------------


def test_object_ahead_of_an_ego_heading_north_is_on_the_forward_axis() -> None:
    ego = _ego(x=3.0, y=-7.0, yaw=NORTH, vx=0.0, vy=5.0)
    rx, ry, rvx, rvy = to_ego_frame(ego, _arr(3.0), _arr(3.0), _arr(0.0), _arr(5.0))
    assert (rx[0], ry[0]) == pytest.approx((10.0, 0.0), abs=1e-9)
    assert (rvx[0], rvy[0]) == pytest.approx((0.0, 0.0), abs=1e-9)  # same velocity: at rest relatively


def test_ego_frame_has_y_to_the_left_and_relative_velocities() -> None:
    ego = _ego(yaw=NORTH, vx=0.0, vy=5.0)
    # 4 m west of a north-bound ego is on its left; an object driving north at 3 m/s closes at -2 m/s
    rx, ry, rvx, rvy = to_ego_frame(ego, _arr(-4.0), _arr(0.0), _arr(0.0), _arr(3.0))
    assert (rx[0], ry[0], rvx[0], rvy[0]) == pytest.approx((0.0, 4.0, -2.0, 0.0), abs=1e-9)
    # an object crossing from west to east (vx > 0) moves to the ego's right (negative y)
    _, _, rvx, rvy = to_ego_frame(ego, _arr(0.0), _arr(10.0), _arr(6.0), _arr(5.0))
    assert (rvx[0], rvy[0]) == pytest.approx((0.0, -6.0), abs=1e-9)


def test_a_pose_frame_matches_the_ego_frame_of_an_ego_at_that_pose() -> None:
    # the imagination env measures gaps in the logged ego's frame with the same rotation
    ego = _ego(x=3.0, y=-7.0, yaw=0.7, vx=0.0, vy=0.0)
    px, py = np.array([10.0, -2.0]), np.array([1.0, 4.0])
    rx, ry, _, _ = to_ego_frame(ego, px, py, np.zeros(2), np.zeros(2))
    qx, qy = to_pose_frame(px, py, 3.0, -7.0, 0.7)
    assert np.allclose(qx, rx)
    assert np.allclose(qy, ry)
    assert to_pose_frame(np.array([0.0]), np.array([2.0]), 0.0, 0.0, NORTH)[0][0] == pytest.approx(2.0)


def test_an_observation_reads_back_the_objects_it_was_built_from() -> None:
    cfg = ObservationConfig(k_nearest=3)
    ego = _ego(yaw=NORTH, vx=0.0, vy=5.0)
    # a pedestrian 20 m ahead and 4 m to the right, a vehicle 5 m behind; one slot left empty
    kinds_in = ("pedestrian", "vehicle")
    xs, ys, zeros = _arr(4.0, 0.0), _arr(20.0, -5.0), _arr(0.0, 0.0)
    obs = build_observation(ego, kinds_in, xs, ys, zeros, _arr(0.0, 5.0), cfg)
    seen = observed_objects(obs, cfg)
    assert seen.kinds == ("vehicle", "pedestrian")  # nearest first
    assert seen.rx.tolist() == pytest.approx([-5.0, 20.0], abs=1e-5)
    assert seen.ry.tolist() == pytest.approx([0.0, -4.0], abs=1e-5)
    # the vehicle drives as the ego does (at rest relatively), the pedestrian stands (-5 m/s ahead)
    assert seen.rvx.tolist() == pytest.approx([0.0, -5.0], abs=1e-5)
    assert seen.rvy.tolist() == pytest.approx([0.0, 0.0], abs=1e-5)
    assert seen.dist.tolist() == pytest.approx([5.0, float(np.hypot(20.0, 4.0))], abs=1e-5)
    assert vulnerable_ahead(obs, cfg)
    assert not vulnerable_ahead(obs, cfg, ahead_m=(0.0, 15.0))
    assert not vulnerable_ahead(obs, cfg, across_m=3.0)
    behind = build_observation(ego, ("cyclist",), _arr(0.0), _arr(-10.0), _arr(0.0), _arr(0.0), cfg)
    assert not vulnerable_ahead(behind, cfg)


def test_ego_frame_preserves_distances_for_any_heading() -> None:
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-50, 50, 20), rng.uniform(-50, 50, 20)
    for yaw in rng.uniform(-math.pi, math.pi, 5):
        ego = _ego(x=1.0, y=2.0, yaw=float(yaw))
        rx, ry, _, _ = to_ego_frame(ego, x, y, np.zeros(20), np.zeros(20))
        np.testing.assert_allclose(np.hypot(rx, ry), np.hypot(x - 1.0, y - 2.0), rtol=1e-12)


def test_object_features_keep_the_k_nearest_within_radius_sorted_by_distance() -> None:
    cfg = ObservationConfig(k_nearest=3, radius_m=50.0, position_scale_m=50.0, speed_scale_mps=15.0)
    ego = _ego(yaw=EAST)
    # distances ahead: 40, 5, 60 (outside the radius), 20, 30
    kinds = ("vehicle", "pedestrian", "vehicle", "cyclist", "static")
    x = _arr(40.0, 5.0, 60.0, 20.0, 30.0)
    zeros = np.zeros(5)
    out = object_features(ego, kinds, x, zeros, zeros, zeros, cfg)
    assert out.shape == (3, OBJECT_FEATURES)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out[:, 0] * 50.0, [5.0, 20.0, 30.0], rtol=1e-6)
    assert out[:, 8].tolist() == [1.0, 1.0, 1.0]
    # one-hot kinds in OBJECT_KINDS order: pedestrian, cyclist, static
    for slot, kind in enumerate(("pedestrian", "cyclist", "static")):
        onehot = out[slot, 4:8]
        assert onehot.sum() == 1.0
        assert onehot[OBJECT_KINDS.index(kind)] == 1.0


def test_object_features_scale_positions_and_velocities_and_pad_with_zeros() -> None:
    cfg = ObservationConfig(k_nearest=4, radius_m=50.0, position_scale_m=50.0, speed_scale_mps=15.0)
    ego = _ego(x=10.0, y=10.0, yaw=NORTH, vx=0.0, vy=3.0)
    kinds = ("vehicle", "static", "vehicle")
    # 10 m ahead driving north at 9 m/s, 25 m to the left (west) parked (closing at -3 m/s), and one
    # 80 m away (not observed)
    out = object_features(
        ego,
        kinds,
        _arr(10.0, -15.0, 90.0),
        _arr(20.0, 10.0, 10.0),
        _arr(0.0, 0.0, 0.0),
        _arr(9.0, 0.0, 0.0),
        cfg,
    )
    np.testing.assert_allclose(out[0], [10 / 50, 0.0, 6 / 15, 0.0, 1, 0, 0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(out[1], [0.0, 25 / 50, -3 / 15, 0.0, 0, 0, 0, 1, 1], atol=1e-6)
    assert not out[2:].any()  # empty slots are all zero, presence flag included


def test_no_objects_give_all_zero_blocks() -> None:
    cfg = ObservationConfig(k_nearest=5)
    out = object_features(_ego(), (), _arr(), _arr(), _arr(), _arr(), cfg)
    assert out.shape == (5, OBJECT_FEATURES)
    assert not out.any()


def test_object_exactly_at_the_radius_is_observed_just_beyond_is_not() -> None:
    cfg = ObservationConfig(k_nearest=2, radius_m=30.0)
    out = object_features(
        _ego(),
        ("vehicle", "vehicle"),
        _arr(30.0, -30.001),
        _arr(0.0, 0.0),
        _arr(0.0, 0.0),
        _arr(0.0, 0.0),
        cfg,
    )
    assert out[:, 8].tolist() == [1.0, 0.0]


@pytest.mark.parametrize("k", [1, 3, 8])
def test_observation_size_matches_build_observation(k: int) -> None:
    cfg = ObservationConfig(k_nearest=k)
    for n in (0, 2, 12):
        rng = np.random.default_rng(n)
        obs = build_observation(
            _ego(),
            ("vehicle",) * n,
            rng.uniform(-20, 20, n),
            rng.uniform(-20, 20, n),
            np.zeros(n),
            np.zeros(n),
            cfg,
        )
        assert obs.shape == (observation_size(cfg),)
        assert observation_size(cfg) == EGO_FEATURES + k * OBJECT_FEATURES
        assert obs.dtype == np.float32


def test_ego_block_layout() -> None:
    cfg = ObservationConfig(speed_ref_mps=12.0)
    ego = _ego(
        vx=6.0,
        v_s=6.0,
        v_d=-1.0,
        d=0.75,
        s=50.0,
        route_length_m=200.0,
        next_junction_m=-10.0,
        route_turn=-1.0,
        prev_action=(0.5, -0.25),
    )
    np.testing.assert_allclose(
        ego_features(ego, cfg), [0.5, -0.5, 0.5, 0.25, 1.0, -0.2, -1.0, 0.5, -0.25], atol=1e-6
    )
    near_end = _ego(s=170.0, route_length_m=200.0, next_junction_m=None)
    feats = ego_features(near_end, cfg)
    assert feats[4] == pytest.approx(0.3)  # 30 m of route left, out of the 100 m cap
    assert feats[5] == 1.0  # no junction ahead
    assert ego_features(_ego(next_junction_m=400.0), cfg)[5] == 1.0  # clipped
    build = build_observation(ego, (), _arr(), _arr(), _arr(), _arr(), cfg)
    np.testing.assert_array_equal(build[:EGO_FEATURES], ego_features(ego, cfg))


def test_observation_config_rejects_no_slots_or_no_radius() -> None:
    with pytest.raises(ConfigError):
        ObservationConfig(k_nearest=0)
    with pytest.raises(ConfigError):
        ObservationConfig(radius_m=0.0)


def test_outcome_rates_count_each_outcome_and_sum_to_one() -> None:
    rates = outcome_rates(["passed", "passed", "collision", "stuck", "timeout", "passed"])
    assert rates == pytest.approx(
        {"pass_rate": 0.5, "collision_rate": 1 / 6, "stuck_rate": 1 / 6, "timeout_rate": 1 / 6}
    )
    assert sum(rates.values()) == pytest.approx(1.0)
    assert set(OUTCOMES) == {"collision", "passed", "stuck", "timeout"}
