"""benchmarks/speed_cap_reference.py: its summary counts every outcome under its env name."""

from __future__ import annotations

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
