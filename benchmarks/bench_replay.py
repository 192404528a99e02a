"""Replay speed: libsumo vs traci on the same recorded case (>= 20 objects), in one run.

Prints one JSON line: median replayed frames per second of each backend over REPEATS runs and
their ratio. Run: ``make bench`` or ``.venv/bin/python benchmarks/bench_replay.py``.
"""

from __future__ import annotations

import json
import platform
import statistics
import sys
import tempfile
from pathlib import Path

from drarl_sumo.mcap_io import read_case, write_case
from drarl_sumo.sim.record import RecordConfig, record_random_traffic
from drarl_sumo.sim.replay import replay_case
from drarl_sumo.sim.traffic import TrafficConfig

REPEATS = 3
NET = "intersection"
SECONDS = 30.0
SEED = 11


def main() -> int:
    traffic = TrafficConfig(vehicles=14, cyclists=3, pedestrians=10)
    case = record_random_traffic(RecordConfig(net=NET, seconds=SECONDS, seed=SEED, traffic=traffic))
    with tempfile.TemporaryDirectory() as tmp:
        path = write_case(case, Path(tmp) / "bench.mcap")
        case = read_case(path)
    if case.objects.num_objects < 20:
        print(f"benchmark case has only {case.objects.num_objects} objects (< 20)", file=sys.stderr)
        return 1
    rates: dict[str, list[float]] = {"libsumo": [], "traci": []}
    errors: dict[str, float] = {}
    for _ in range(REPEATS):
        for backend in ("libsumo", "traci"):
            result = replay_case(case, backend=backend)  # type: ignore[arg-type]
            rates[backend].append(result.steps_per_s)
            errors[backend] = max(errors.get(backend, 0.0), result.max_position_error_m)
    med = {b: statistics.median(v) for b, v in rates.items()}
    print(
        json.dumps(
            {
                "benchmark": "replay",
                "net": NET,
                "frames": case.num_frames,
                "objects": case.objects.num_objects,
                "repeats": REPEATS,
                "libsumo_steps_per_s": round(med["libsumo"], 1),
                "traci_steps_per_s": round(med["traci"], 1),
                "ratio_libsumo_over_traci": round(med["libsumo"] / med["traci"], 2),
                "max_position_error_m": max(errors.values()),
                "python": platform.python_version(),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
