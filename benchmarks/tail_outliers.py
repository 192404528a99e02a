"""The normal pedestrian and cyclist pairs with the lowest OOD scores, and what their tracks do.

    .venv/bin/python benchmarks/tail_outliers.py [PAIRS] [--history DIR]

Scores PAIRS (default 20 000) seeded pedestrian and cyclist pairs of a history the predictor
never trained on, exactly as the reasoning does (raw ``e``, 1 s ahead), and prints the 40
lowest with the fastest 0.1 s step of the object before and after ``t`` (a step far above
walking speed is SUMO moving the person, not the person walking) and its 1 s displacement.
README "The calibrated tail" quotes it.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from drarl_sumo.history import HistoryReader
from drarl_sumo.reasoning.cvae import load_predictor
from drarl_sumo.reasoning.features import KINDS, build_history_dataset
from drarl_sumo.reasoning.reason import ReasonConfig, score_samples
from drarl_sumo.reasoning.shipped import resolve_predictor


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pairs", type=int, nargs="?", default=20_000)
    ap.add_argument("--history", default="data/history_cal/intersection")
    ap.add_argument("--show", type=int, default=40)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = load_predictor(resolve_predictor(None))
    data = build_history_dataset(args.history, model.features, val_fraction=0.0, progress=False).train
    people = np.flatnonzero(np.isin(data["kind_index"], [KINDS.index("pedestrian"), KINDS.index("cyclist")]))
    pick = np.sort(np.random.default_rng(0).choice(people, size=min(args.pairs, people.size), replace=False))
    pairs = {k: v[pick] for k, v in data.items()}
    step = np.full(pick.size, model.config.gamma)
    e, _ = score_samples(model, pairs, step, pairs["target"].astype(np.float64), ReasonConfig(radius_m=None))
    print(
        f"{e.size} pairs; share with e < 1e-50: {(e < 1e-50).mean():.4%}, e < 1e-8: {(e < 1e-8).mean():.4%}"
    )
    reader = HistoryReader(args.history)
    row_of = {entry["episode"]: i for i, entry in enumerate(reader.index)}
    episodes: dict[int, object] = {}
    fs, dt = model.features.frame_step, model.features.dt
    for j in np.argsort(e)[: args.show]:
        ep_no, obj, f = (int(pairs[k][j]) for k in ("episode", "object", "frame"))
        if ep_no not in episodes:
            episodes[ep_no] = reader.load(row_of[ep_no])
        tracks = episodes[ep_no].objects
        xy = np.stack([tracks.x[obj], tracks.y[obj]], axis=-1)
        lo, hi = max(f - 4 * fs, 0), min(f + model.config.gamma * fs + 1, xy.shape[0])
        steps = np.hypot(*np.diff(xy[lo:hi], axis=0).T) / dt
        before, after = steps[: f - lo], steps[f - lo :]
        print(
            f"e={e[j]:.1e} {KINDS[pairs['kind_index'][j]]:<10} fastest 0.1 s step after t "
            f"{after.max():5.1f} m/s, before {before.max() if before.size else 0.0:5.1f} m/s, "
            f"1 s displacement {np.hypot(*pairs['target'][j]):.2f} m"
        )


if __name__ == "__main__":
    main()
