"""Replay accuracy over many recorded cases: how often every frame stays within 0.05 m of the log.

Records SEEDS dense-traffic cases of 40 s on each net, replays each in SUMO and prints one JSON line
per net: cases, objects, the share of cases whose max position error is < 0.05 m, the median and
the worst max error. Run: ``make bench`` or ``.venv/bin/python benchmarks/bench_replay_accuracy.py``.
"""

from __future__ import annotations

import json
import statistics
import sys

from drarl_sumo.sim.record import RecordConfig, record_random_traffic
from drarl_sumo.sim.replay import replay_case
from drarl_sumo.sim.traffic import TrafficConfig

SEEDS = range(12)
TOLERANCE_M = 0.05


def main() -> int:
    traffic = TrafficConfig(vehicles=14, cyclists=3, pedestrians=12)
    for net in ("intersection", "two_lane_road"):
        errors, objects = [], []
        worst_by_kind: dict[str, float] = {}
        over: dict[str, int] = {}
        measured: dict[str, int] = {}
        for seed in SEEDS:
            case = record_random_traffic(RecordConfig(net=net, seconds=40.0, seed=seed, traffic=traffic))
            result = replay_case(case)
            errors.append(result.max_position_error_m)
            objects.append(result.objects)
            for kind, err in result.max_error_by_kind_m.items():
                worst_by_kind[kind] = max(worst_by_kind.get(kind, 0.0), err)
            for kind, n in result.frames_measured_by_kind.items():
                measured[kind] = measured.get(kind, 0) + n
                over[kind] = over.get(kind, 0) + result.frames_over_tolerance_by_kind.get(kind, 0)
        within = sum(e < TOLERANCE_M for e in errors)
        print(
            json.dumps(
                {
                    "benchmark": "replay_accuracy",
                    "net": net,
                    "cases": len(errors),
                    "objects_median": statistics.median(objects),
                    "cases_within_0.05m": within,
                    "share_within_0.05m": round(within / len(errors), 3),
                    "max_error_median_m": statistics.median(errors),
                    "max_error_worst_m": max(errors),
                    "worst_error_by_kind_m": worst_by_kind,
                    "object_frames_by_kind": measured,
                    "object_frames_over_0.05m_by_kind": over,
                }
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
