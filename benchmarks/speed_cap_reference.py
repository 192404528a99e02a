"""What slowing down near pedestrians and cyclists can buy on a suite: a reference for Table III.

The driver is the shipped original policy with one hand-written rule on top: while a pedestrian
or cyclist is observed ahead (0-25 m along, within 6 m across) and the ego is faster than the cap,
it brakes towards the cap (at most the env's full braking). No learning: this measures how far a
plain "approach the crossing at V m/s" behaviour gets on the suite (pass, collision, time to
pass), so that a fine-tuned policy's row can be read against what is reachable at which cost.

For each collision it also records the ego's speed at the moment of contact: a collision of an
ego at (near) standstill is one the rusher ran into, which no braking avoids.

Prints one JSON line per (suite, cap):
    ``{"suite", "cap_mps", "cases", "pass_rate", "collision_rate", "stuck_rate", "timeout_rate",
    "mean_pass_time_s", "collisions_ego_stopped", "median_collision_speed_mps", "wall_s"}``.

Run: ``.venv/bin/python benchmarks/speed_cap_reference.py --suite data/datasets/pedestrian_rush
--suite data/datasets/pedestrian_rush_mild --caps none,6,4,3,2 [--cases 40]``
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


class SpeedCapDriver:
    """The original policy of ``net`` plus the speed cap near pedestrians and cyclists."""

    def __init__(self, net: str, cap_mps: float) -> None:
        from drarl_sumo.envs.common import ActionConfig, ObservationConfig
        from drarl_sumo.rl.policy import load_policy

        self.base = load_policy("original", net)
        self.env_overrides = self.base.env_overrides
        self.cap = cap_mps
        self.obs_cfg, self.act_cfg = ObservationConfig(), ActionConfig()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        from drarl_sumo.envs.common import vulnerable_ahead

        action = np.array(self.base(obs), dtype=np.float32)
        if not math.isfinite(self.cap):
            return action
        v = float(obs[0]) * self.obs_cfg.speed_ref_mps
        if v > self.cap and vulnerable_ahead(obs, self.obs_cfg):
            decel = min(v - self.cap, self.act_cfg.max_decel_mps2)  # reach the cap in about 1 s
            action[0] = min(action[0], -decel / self.act_cfg.max_decel_mps2)
        return action


def run(suite: str, cap_mps: float, cases: int | None) -> dict:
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
                driver = SpeedCapDriver(spec.net, cap_mps)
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
        "cap_mps": cap_mps if math.isfinite(cap_mps) else None,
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suite", action="append", required=True, help="a `drarl generate` folder")
    parser.add_argument("--caps", default="none,6,4,3,2", help="comma-separated caps [m/s]; none: no cap")
    parser.add_argument("--cases", type=int, default=None, help="only the first N cases of each suite")
    args = parser.parse_args(argv)
    caps = [math.inf if c.strip() == "none" else float(c) for c in args.caps.split(",")]
    for suite in args.suite:
        for cap in caps:
            print(json.dumps(run(suite, cap, args.cases)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
