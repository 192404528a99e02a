"""benchmarks/speed_cap_reference.py: its summary counts every outcome under its env name."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from drarl_sumo.envs.common import OUTCOMES

_PATH = Path(__file__).resolve().parent.parent / "benchmarks" / "speed_cap_reference.py"


def _module():
    spec = importlib.util.spec_from_file_location("speed_cap_reference", _PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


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
