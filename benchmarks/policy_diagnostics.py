"""How a fine-tuned policy drives differently from the original: two closed-loop diagnostics.

``approach``: on the first N cases of a rush suite, for each policy, the ego's speed near a
pedestrian or cyclist (observed 0-25 m ahead, within 6 m across: ``envs.common.vulnerable_ahead``,
the region of ``speed_cap_reference.py``): when one first comes into that region, the lowest
and the highest speed while one is there, and the outcome. It tells a policy that approaches slower (what the
speed-cap rule does) from one that approaches as fast and brakes harder once the rush starts.
Prints one JSON line per case and policy, then one summary line per policy (passes, medians, and
the cases whose outcome differs from the first policy's).

``traffic``: normal-traffic episodes of the evaluation (episode i with seed S + i, as
``drarl evaluate-policy --net`` and the experiment's traffic column run them), and for every
collision the nearest observed object at the last decision (kind, ego-frame position), the ego's
speeds and longitudinal actions over the last 3 s. Prints one JSON line per collision, then a
summary (collisions by kind, how many came after full throttle: a longitudinal action above 0.9
in the last 3 s).

Run:
``.venv/bin/python benchmarks/policy_diagnostics.py approach --suite data/datasets/pedestrian_rush
--policy original --policy RUN_DIR [--cases 40]``
``.venv/bin/python benchmarks/policy_diagnostics.py traffic --policy RUN_DIR --net intersection
[--episodes 200] [--seed 777]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections import Counter
from typing import Any

import numpy as np

#: Decisions looked back from a traffic collision (3 s at 0.3 s per decision).
LOOKBACK = 10
#: A longitudinal action above this counts as full throttle.
FULL_THROTTLE = 0.9


def _observed(obs: np.ndarray) -> Any:
    from drarl_sumo.envs.common import ObservationConfig, observed_objects

    return observed_objects(obs, ObservationConfig())


def ego_speed(obs: np.ndarray) -> float:
    """The ego's longitudinal speed [m/s] from an observation."""
    from drarl_sumo.envs.common import ObservationConfig

    return float(obs[0]) * ObservationConfig().speed_ref_mps


def vulnerable_near(obs: np.ndarray) -> bool:
    """Whether a pedestrian or cyclist is observed in the region ahead (``envs.common.vulnerable_ahead``)."""
    from drarl_sumo.envs.common import ObservationConfig, vulnerable_ahead

    return vulnerable_ahead(obs, ObservationConfig())


def nearest_object(obs: np.ndarray) -> dict[str, Any] | None:
    """Kind and ego-frame position [m] of the nearest observed object (the first slot), or None."""
    seen = _observed(obs)
    if not seen.kinds:
        return None
    return {"kind": seen.kinds[0], "x_m": round(float(seen.rx[0]), 1), "y_m": round(float(seen.ry[0]), 1)}


def _median(values: list[float]) -> float | None:
    return round(statistics.median(values), 2) if values else None


def approach(suite: str, policy_specs: list[str], cases: int) -> list[dict[str, Any]]:
    """Per-case approach speeds and outcomes of each policy; returns the summary rows."""
    from drarl_sumo.rl.policy import load_policy
    from drarl_sumo.scenarios.generate import read_specs
    from drarl_sumo.scenarios.runner import ScenarioEnv

    specs = read_specs(suite)[:cases]
    outcomes: dict[str, list[str]] = {}
    summaries = []
    for spec_name in policy_specs:
        policy = load_policy(spec_name, specs[0].net)
        rows = []
        env = None
        try:
            for spec in specs:
                if env is None:
                    env = ScenarioEnv(spec, policy.env_overrides, "evaluate")
                else:
                    env.load(spec, policy.env_overrides, "evaluate")
                obs, _ = env.reset_scenario()
                near: list[float] = []
                while True:
                    if vulnerable_near(obs):
                        near.append(ego_speed(obs))
                    obs, _, terminated, truncated, info = env.step(policy(obs))
                    if terminated or truncated:
                        break
                row = {
                    "policy": spec_name,
                    "case": spec.case_id,
                    "outcome": str(info["outcome"]),
                    "v_first_mps": round(near[0], 2) if near else None,
                    "v_min_mps": round(min(near), 2) if near else None,
                    "v_max_mps": round(max(near), 2) if near else None,
                }
                rows.append(row)
                print(json.dumps(row), flush=True)
        finally:
            if env is not None:
                env.close()
        outcomes[spec_name] = [r["outcome"] for r in rows]
        first = outcomes[policy_specs[0]]
        summary = {
            "policy": spec_name,
            "cases": len(rows),
            "passed": sum(o == "passed" for o in outcomes[spec_name]),
            "median_v_first_mps": _median([r["v_first_mps"] for r in rows if r["v_first_mps"] is not None]),
            "median_v_min_mps": _median([r["v_min_mps"] for r in rows if r["v_min_mps"] is not None]),
            "median_v_max_mps": _median([r["v_max_mps"] for r in rows if r["v_max_mps"] is not None]),
            "passed_where_first_did_not": sum(
                a != "passed" and b == "passed" for a, b in zip(first, outcomes[spec_name], strict=True)
            ),
            "failed_where_first_passed": sum(
                a == "passed" and b != "passed" for a, b in zip(first, outcomes[spec_name], strict=True)
            ),
        }
        summaries.append(summary)
        print(json.dumps({"summary": summary}), flush=True)
    return summaries


def traffic(policy_spec: str, net: str, episodes: int, seed: int) -> dict[str, Any]:
    """Every collision of ``episodes`` normal-traffic episodes; returns the summary."""
    from drarl_sumo.envs.traffic import TrafficEnv, TrafficEnvConfig
    from drarl_sumo.rl.policy import load_policy

    policy = load_policy(policy_spec, net)
    env = TrafficEnv(TrafficEnvConfig.from_overrides(net, policy.env_overrides))
    collisions = []
    try:
        for i in range(episodes):
            obs, info = env.reset(seed=seed + i)
            recent: list[tuple[float, float]] = []
            last_obs = obs
            while True:
                action = np.asarray(policy(obs))
                recent = [*recent[-(LOOKBACK - 1) :], (ego_speed(obs), float(action[0]))]
                last_obs = obs
                obs, _, terminated, truncated, step_info = env.step(action)
                if terminated or truncated:
                    break
            if step_info["outcome"] == "collision":
                row = {
                    "episode": i,
                    "route": info.get("route"),
                    "nearest": nearest_object(last_obs),
                    "v_ego_mps": [round(v, 1) for v, _ in recent],
                    "a_lon": [round(a, 2) for _, a in recent],
                }
                collisions.append(row)
                print(json.dumps(row), flush=True)
    finally:
        env.close()
    summary = summarise_collisions(collisions, episodes)
    print(json.dumps({"summary": {"policy": policy_spec, **summary}}), flush=True)
    return summary


def summarise_collisions(collisions: list[dict[str, Any]], episodes: int) -> dict[str, Any]:
    """Collisions by the nearest object's kind, and how many followed full throttle."""
    kinds = Counter((c["nearest"] or {}).get("kind", "none") for c in collisions)
    return {
        "episodes": episodes,
        "collisions": len(collisions),
        "by_kind": dict(sorted(kinds.items())),
        "after_full_throttle": sum(max(c["a_lon"], default=0.0) > FULL_THROTTLE for c in collisions),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("approach", help="approach speeds near pedestrians and cyclists on a suite")
    p.add_argument("--suite", required=True, help="a `drarl generate` folder")
    p.add_argument("--policy", action="append", required=True, help="'original' or a run folder (repeat)")
    p.add_argument("--cases", type=int, default=40, help="the first N cases")
    p = sub.add_parser("traffic", help="what a policy collides with in normal traffic")
    p.add_argument("--policy", required=True, help="'original' or a run folder")
    p.add_argument("--net", default="intersection")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seed", type=int, default=777, help="the experiment's traffic seed")
    args = parser.parse_args(argv)
    if args.what == "approach":
        approach(args.suite, args.policy, args.cases)
    else:
        traffic(args.policy, args.net, args.episodes, args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
