"""benchmarks/speed_cap_reference.py: its summary counts every outcome under its env name."""

from __future__ import annotations

import math

import numpy as np
from benchmark_scripts import load_benchmark

from drarl_sumo.envs.common import OUTCOMES


def _module():
    return load_benchmark("speed_cap_reference")


def test_the_rates_count_the_env_outcomes_and_sum_to_one() -> None:
    """The first version looked for an outcome "pass" (the env says "passed") and printed a pass
    rate of 0 for every cap."""
    mod = _module()
    assert {outcome for _, outcome in mod.RATES} == set(OUTCOMES)
    row = mod.summarise(["passed", "passed", "collision", "stuck"], [40.0, 50.0], [0.2, 3.0])
    assert row["pass_rate"] == 0.5
    assert row["collision_rate"] == 0.25
    assert row["stuck_rate"] == 0.25
    assert sum(row[f"{name}_rate"] for name, _ in mod.RATES) == 1.0
    assert row["mean_pass_time_s"] == 45.0
    assert row["collisions_ego_stopped"] == 1


def _obs(v_mps: float, objects: list[tuple[str, float, float, float]]) -> np.ndarray:
    """An observation of an east-bound ego at ``v_mps`` and objects ``(kind, ahead, left, speed)``."""
    from drarl_sumo.envs.common import EgoView, ObservationConfig, build_observation

    ego = EgoView(0.0, 0.0, 0.0, v_mps, 0.0, v_mps, 0.0, 0.0, 50.0, 300.0, None, 0.0, (0.0, 0.0))
    kinds = tuple(k for k, *_ in objects)
    x, y, vx = (np.array([o[i] for o in objects], dtype=np.float64) for i in (1, 2, 3))
    return build_observation(ego, kinds, x, y, vx, np.zeros(len(objects)), ObservationConfig())


def test_the_yield_rule_brakes_only_for_a_faster_vehicle_alongside_on_the_left() -> None:
    mod = _module()
    driver = mod.RuleDriver("two_lane_road", "yield", 3.0)
    full = driver.act_cfg.max_decel_mps2
    overtaker = _obs(10.0, [("vehicle", -2.0, 3.2, 14.0)])
    assert driver(overtaker)[0] <= -3.0 / full + 1e-6
    for calm in (
        _obs(10.0, [("vehicle", -2.0, 3.2, 6.0)]),  # oncoming or slower: not overtaking
        _obs(10.0, [("vehicle", 20.0, 3.2, 14.0)]),  # far ahead
        _obs(10.0, [("vehicle", -2.0, -3.2, 14.0)]),  # on the right
        _obs(10.0, [("pedestrian", -2.0, 3.2, 14.0)]),
    ):
        assert driver(calm)[0] == driver.base(calm)[0]
    assert mod.RuleDriver("two_lane_road", "yield", math.inf)(overtaker)[0] == driver.base(overtaker)[0]


def test_the_cap_rule_brakes_towards_the_cap_near_a_pedestrian_ahead() -> None:
    mod = _module()
    driver = mod.RuleDriver("intersection", "cap", 5.0)
    near = _obs(9.0, [("pedestrian", 15.0, -3.0, 0.0)])
    assert driver(near)[0] <= -4.0 / driver.act_cfg.max_decel_mps2 + 1e-6  # 9 -> 5 m/s in about 1 s
    slow = _obs(4.0, [("pedestrian", 15.0, -3.0, 0.0)])
    assert driver(slow)[0] == driver.base(slow)[0]
