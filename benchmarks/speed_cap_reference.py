"""What a plain hand-written rule on top of the original policy buys on a suite: the reachable
pass rate and its cost in time, a reference for Table III.

Two rules, each over the shipped original policy (no learning):

- ``cap`` (pedestrian_rush): while a pedestrian or cyclist is observed ahead (0-25 m along,
  within 6 m across) and the ego is faster than the cap, it brakes towards the cap (at most the
  env's full braking): a plain "approach the crossing at V m/s".
- ``yield`` (cut_in): while a vehicle faster than the ego is observed alongside in the opposite
  lane (from 8 m behind the ego's centre to 10 m ahead, 1.5-5 m to its left), the ego brakes at
  the given deceleration, so that an overtaker can get past and back into the lane with a gap.

For each collision it also records the ego's speed at the moment of contact: a collision of an
ego at (near) standstill is one the rusher ran into, which no braking avoids.

Prints one JSON line per (suite, rule, value):
    ``{"suite", "rule", "value", "cases", "pass_rate", "collision_rate", "stuck_rate",
    "timeout_rate", "mean_pass_time_s", "collisions_ego_stopped", "median_collision_speed_mps",
    "wall_s"}`` (``value``: the cap [m/s] or the deceleration [m/s^2]; None: no rule).

Run: ``.venv/bin/python benchmarks/speed_cap_reference.py --suite data/datasets/pedestrian_rush
--suite data/datasets/pedestrian_rush_mild --caps none,6,4,3,2 [--cases 40]``, or for cut_in
``--suite data/datasets/cut_in --suite data/datasets/cut_in_mild --yield-decels none,2,4``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import Counter

import numpy as np

#: (column, outcome) of the rates printed.
RATES = (("pass", "passed"), ("collision", "collision"), ("stuck", "stuck"), ("timeout", "timeout"))
#: The ego counts as stopped at contact below this speed [m/s].
STOPPED_MPS = 0.5


#: Where an overtaker alongside is looked for, in the ego frame [m]: along, to the left.
ALONGSIDE_M = (-8.0, 10.0)
LEFT_M = (1.5, 5.0)
#: ... and how much faster than the ego it must be [m/s].
OVERTAKING_MPS = 0.5


class RuleDriver:
    """The original policy of ``net`` plus one rule (``cap`` or ``yield``, see the module docstring)
    with its value (inf: no rule)."""

    def __init__(self, net: str, rule: str, value: float) -> None:
        from drarl_sumo.envs.common import ActionConfig, ObservationConfig
        from drarl_sumo.rl.policy import load_policy

        if rule not in ("cap", "yield"):
            raise ValueError(f"unknown rule {rule!r}")
        self.base = load_policy("original", net)
        self.env_overrides = self.base.env_overrides
        self.rule, self.value = rule, value
        self.obs_cfg, self.act_cfg = ObservationConfig(), ActionConfig()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        action = np.array(self.base(obs), dtype=np.float32)
        if not math.isfinite(self.value):
            return action
        brake = self._cap(obs) if self.rule == "cap" else self._yield(obs)
        if brake is not None:
            action[0] = min(action[0], -min(brake, self.act_cfg.max_decel_mps2) / self.act_cfg.max_decel_mps2)
        return action

    def _cap(self, obs: np.ndarray) -> float | None:
        """The deceleration that reaches the cap in about 1 s, near a pedestrian or cyclist [m/s^2]."""
        from drarl_sumo.envs.common import vulnerable_ahead

        v = float(obs[0]) * self.obs_cfg.speed_ref_mps
        if v > self.value and vulnerable_ahead(obs, self.obs_cfg):
            return v - self.value
        return None

    def _yield(self, obs: np.ndarray) -> float | None:
        """The rule's deceleration while an overtaker is alongside [m/s^2]."""
        from drarl_sumo.envs.common import observed_objects

        seen = observed_objects(obs, self.obs_cfg)
        vehicle = np.array([k == "vehicle" for k in seen.kinds], dtype=bool)
        alongside = (seen.rx > ALONGSIDE_M[0]) & (seen.rx < ALONGSIDE_M[1])
        left = (seen.ry > LEFT_M[0]) & (seen.ry < LEFT_M[1])
        if (vehicle & alongside & left & (seen.rvx > OVERTAKING_MPS)).any():
            return self.value
        return None


def run(suite: str, rule: str, value: float, cases: int | None) -> dict:
    from drarl_sumo.scenarios.generate import read_specs
    from drarl_sumo.scenarios.runner import ScenarioEnv

    specs = read_specs(suite)[:cases] if cases else read_specs(suite)
    t0 = time.perf_counter()
    outcomes: list[str] = []
    pass_times: list[float] = []
    contact_speeds: list[float] = []
    env = None
    driver = None
    try:
        for spec in specs:
            if driver is None:
                driver = RuleDriver(spec.net, rule, value)
            if env is None:
                env = ScenarioEnv(spec, driver.env_overrides, "evaluate")
            else:
                env.load(spec, driver.env_overrides, "evaluate")
            obs, _ = env.reset_scenario()
            steps, info = 0, {}
            while True:
                obs, _, terminated, truncated, info = env.step(driver(obs))
                steps += 1
                if terminated or truncated:
                    break
            outcome = str(info["outcome"])
            outcomes.append(outcome)
            if outcome == "passed":
                pass_times.append(steps * env.config.decision_steps * 0.1)
            elif outcome == "collision":
                contact_speeds.append(float(info["speed"]))
    finally:
        if env is not None:
            env.close()
    return {
        "suite": suite,
        "rule": rule,
        "value": value if math.isfinite(value) else None,
        **summarise(outcomes, pass_times, contact_speeds),
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def summarise(outcomes: list[str], pass_times: list[float], contact_speeds: list[float]) -> dict:
    """The row's numbers from the runs' outcomes, times to pass [s] and speeds at contact [m/s]."""
    n = max(len(outcomes), 1)
    counts = Counter(outcomes)
    return {
        "cases": len(outcomes),
        **{f"{name}_rate": counts.get(outcome, 0) / n for name, outcome in RATES},
        "mean_pass_time_s": float(np.mean(pass_times)) if pass_times else None,
        "collisions_ego_stopped": int(sum(v < STOPPED_MPS for v in contact_speeds)),
        "median_collision_speed_mps": float(np.median(contact_speeds)) if contact_speeds else None,
    }


def _values(text: str) -> list[float]:
    return [math.inf if c.strip() == "none" else float(c) for c in text.split(",") if c.strip()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suite", action="append", required=True, help="a `drarl generate` folder")
    parser.add_argument(
        "--caps", default=None, help="comma-separated caps [m/s] of the cap rule; none: no rule"
    )
    parser.add_argument(
        "--yield-decels", default=None, help="comma-separated decelerations [m/s^2] of the yield rule"
    )
    parser.add_argument("--cases", type=int, default=None, help="only the first N cases of each suite")
    args = parser.parse_args(argv)
    rows = [("cap", v) for v in _values(args.caps or "")]
    rows += [("yield", v) for v in _values(args.yield_decels or "")]
    if not rows:
        rows = [("cap", v) for v in _values("none,6,4,3,2")]
    for suite in args.suite:
        for rule, value in rows:
            print(json.dumps(run(suite, rule, value, args.cases)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
