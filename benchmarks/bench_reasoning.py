"""Reasoning speed: one 10 s, 20-object case at 1000 samples, batched vs a per-object scipy loop.

The case is a real generated one (``scenarios/samples/casual``, committed): its last 10 s and
the 20 objects seen longest in them. Every (object, frame) pair whose position ``gamma`` frames
later is logged is scored (no radius filter, no short-horizon frames: the pairs the scipy loop
scores too).

* ``reason_batched``: :func:`~drarl_sumo.reasoning.reason.reason_case` (pairs batched through
  the predictor, the KDE and the tail-probability estimator), seconds per case and cases/s,
  median of ``--repeats`` runs, one torch thread.
* ``reason_scipy_loop``: the straightforward way: for each pair, one predictor call for its
  1000 samples, ``scipy.stats.gaussian_kde`` fitted to them, and ``e`` estimated by plain Monte
  Carlo (1000 draws from the KDE, the share whose density is below the real point's; this
  resolves ``e`` only down to 1e-3). Timed once on the same pairs.
* ``reason_speedup``: the ratio, and whether the batched case is under the 1 s target.

One JSON line each on stdout. Run: ``.venv/bin/python benchmarks/bench_reasoning.py
[--predictor CKPT] [--repeats N]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
SAMPLE_DIR = ROOT / "scenarios" / "samples" / "casual" / "cases"


def bench_case(objects: int = 20, seconds: float = 10.0):
    """The last ``seconds`` of the first sample casual case, with its ``objects`` longest-seen objects."""
    from drarl_sumo.mcap_io import read_case

    path = sorted(SAMPLE_DIR.glob("*.mcap"))[0]
    case = read_case(path)
    frames = round(seconds / case.dt) + 1
    case = case.window(case.num_frames - frames, case.num_frames)
    seen = case.objects.valid.sum(axis=1)
    keep = np.sort(np.argsort(-seen, kind="stable")[:objects])
    import dataclasses

    case = dataclasses.replace(case, objects=case.objects.take(keep))
    return path, case


def scipy_loop(case, model, samples: int, seed: int) -> tuple[float, int]:
    """Seconds for the per-pair scipy loop over the same pairs as the batched reasoning."""
    from scipy.stats import gaussian_kde

    from drarl_sumo.reasoning.cvae import batch_from_samples, sample_future
    from drarl_sumo.reasoning.features import case_features

    feats = case_features(case, model.features)
    idx = np.nonzero(feats["target_valid"])[0]
    gen = torch.Generator().manual_seed(seed)
    start = time.perf_counter()
    for i in idx:
        one = {k: v[i : i + 1] for k, v in feats.items()}
        pts = sample_future(model, batch_from_samples(one), samples, gen)[0].double().numpy()
        kde = gaussian_kde(pts.T)
        draws = kde.resample(samples, seed=seed)
        level = kde(one["target"][0].astype(np.float64))[0]
        _ = float(np.mean(kde(draws) < level))
    return time.perf_counter() - start, int(idx.size)


def main() -> int:
    from drarl_sumo.reasoning.cvae import load_predictor
    from drarl_sumo.reasoning.reason import ReasonConfig, reason_case
    from drarl_sumo.reasoning.shipped import resolve_predictor

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--predictor", default=None, help="predictor.pt (default: the shipped one)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--samples", type=int, default=1000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = load_predictor(resolve_predictor(args.predictor))
    path, case = bench_case()
    # the paper's pairs (t + gamma logged), the same ones the scipy loop scores
    config = ReasonConfig(samples=args.samples, radius_m=None, short_horizon=False)
    reason_case(case, model, config)  # warm-up
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        reason = reason_case(case, model, config)
        times.append(time.perf_counter() - t0)
    batched = statistics.median(times)
    common = {
        "case": path.name,
        "seconds": round(float(case.t[-1] - case.t[0]), 2),
        "objects": case.objects.num_objects,
        "pairs": reason.pairs_tested,
        "samples": args.samples,
        "torch_threads": 1,
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    rows = [
        {
            "benchmark": "reason_batched",
            **common,
            "seconds_per_case": round(batched, 4),
            "cases_per_s": round(1.0 / batched, 3),
            "repeats": args.repeats,
        }
    ]
    loop_s, loop_pairs = scipy_loop(case, model, args.samples, 0)
    rows.append(
        {
            "benchmark": "reason_scipy_loop",
            **common,
            "pairs": loop_pairs,
            "seconds_per_case": round(loop_s, 4),
            "cases_per_s": round(1.0 / loop_s, 4),
        }
    )
    rows.append(
        {
            "benchmark": "reason_speedup",
            "ratio_scipy_loop_over_batched": round(loop_s / batched, 2),
            "batched_under_1s": batched < 1.0,
        }
    )
    for r in rows:
        print(json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
