"""Calibration of the OOD threshold on held-out normal history.

The validation episodes of the predictor's own split (same seed as ``drarl predictor fit``)
are normal driving the predictor never trained on: every (object, frame) pair flagged there
is a false alarm. :func:`calibrate` scores a seeded subset of those pairs exactly as the
reasoning does and tabulates the share flagged per ``e_o``, per kind, so the threshold is
chosen from data, not from the test cases.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drarl_sumo.reasoning.cvae import load_predictor
from drarl_sumo.reasoning.features import KINDS, build_history_dataset
from drarl_sumo.reasoning.ood import DEFAULT_THRESHOLDS, flag_rates
from drarl_sumo.reasoning.reason import ReasonConfig, score_samples


def calibrate(
    histories: Sequence[Path | str],
    predictor: Path | str,
    *,
    samples: int = 1000,
    max_pairs: int = 20000,
    seed: int = 0,
    thresholds: Sequence[float] = DEFAULT_THRESHOLDS,
    vehicle_min_kernel_std_m: float | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Flag rates of the predictor on the validation episodes of ``histories``.

    ``vehicle_min_kernel_std_m`` is the :class:`ReasonConfig` setting (None: its default).

    Returns:
        ``{"predictor", "pairs", "samples", "all": flag_rates table, "per_kind": {kind: table}}``.
    """
    model = load_predictor(predictor)
    vals = []
    for folder in histories:
        ds = build_history_dataset(folder, model.features, seed=model.config.seed, progress=progress)
        vals.append(ds.val)
    val = {k: np.concatenate([v[k] for v in vals]) for k in vals[0]}
    size = val["object"].size
    if size > max_pairs:
        idx = np.sort(np.random.default_rng(seed).choice(size, size=max_pairs, replace=False))
        val = {k: v[idx] for k, v in val.items()}
    gamma = model.config.gamma
    extra = {} if vehicle_min_kernel_std_m is None else {"vehicle_min_kernel_std_m": vehicle_min_kernel_std_m}
    config = ReasonConfig(samples=samples, seed=seed, radius_m=None, **extra)
    step = np.full(val["object"].size, gamma, dtype=np.int64)
    e, _ = score_samples(model, val, step, val["target"].astype(np.float64), config, progress=progress)
    kind = val["kind_index"]
    return {
        "predictor": str(predictor),
        "pairs": int(e.size),
        "pairs_available": int(size),
        "samples": samples,
        "min_kernel_std_m": config.min_kernel_std_m,
        "vehicle_min_kernel_std_m": config.vehicle_min_kernel_std_m,
        "all": flag_rates(e, thresholds),
        "per_kind": {KINDS[k]: flag_rates(e[kind == k], thresholds) for k in np.unique(kind).tolist()},
    }


def format_calibration(result: dict[str, Any]) -> str:
    """Plain-text table: e_o, then the share of normal pairs flagged, overall and per kind."""
    kinds = list(result["per_kind"])
    head = f"{'e_o':>8} {'all':>10} " + " ".join(f"{k:>10}" for k in kinds)
    lines = [
        f"{result['pairs']} held-out normal pairs (of {result['pairs_available']}), share flagged:",
        head,
    ]
    for i, row in enumerate(result["all"]["table"]):
        cells = " ".join(f"{result['per_kind'][k]['table'][i]['rate']:>10.2e}" for k in kinds)
        lines.append(f"{row['e_o']:>8.0e} {row['rate']:>10.2e} {cells}")
    return "\n".join(lines)
