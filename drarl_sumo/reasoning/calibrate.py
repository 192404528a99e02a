"""Calibration of the OOD test on normal history: measure the false-alarm rate, fit a calibrated tail.

Normal driving the predictor never trained on is what a false alarm is measured on: every
(object, frame) pair flagged there is one. Two sources of such pairs:

* ``split="val"``: the validation episodes of the predictor's own split (same seed as
  ``drarl predictor fit``) of the histories it trained on;
* ``split="all"``: every episode of a history generated with a seed of its own (``drarl
  history --seed 10000``), which the predictor never saw.

:func:`calibrate` scores a seeded subset of the pairs exactly as the reasoning does and
tabulates the share flagged per ``e_o``, per kind and prediction step, raw and (when the
predictor has one) calibrated. :func:`fit_calibration` fits the tail calibration
(:mod:`~drarl_sumo.reasoning.tail`) on such pairs; measure it on *other* pairs (fit on a
seed of its own, measure on the predictor's validation split), never on the pairs it was
fitted on, and never on an evaluation set.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drarl_sumo.errors import ConfigError
from drarl_sumo.reasoning.cvae import TrajectoryCVAE, load_predictor
from drarl_sumo.reasoning.features import KINDS, build_history_dataset
from drarl_sumo.reasoning.ood import DEFAULT_THRESHOLDS, flag_rates
from drarl_sumo.reasoning.reason import ReasonConfig, calibrated_scores, score_samples
from drarl_sumo.reasoning.tail import TailCalibration, fit_tail

SPLITS = ("val", "all")


def _history_pairs(
    histories: Sequence[Path | str], model: TrajectoryCVAE, step: int, split: str, progress: bool
) -> dict[str, np.ndarray]:
    """The samples of ``histories`` with their real displacement ``step`` reasoning frames ahead."""
    if split not in SPLITS:
        raise ConfigError(f"split = {split!r} (expected one of {', '.join(SPLITS)})")
    if not 1 <= step <= model.config.gamma:
        raise ConfigError(f"prediction step {step} outside 1..{model.config.gamma}")
    features = dataclasses.replace(model.features, gamma=step)
    parts = []
    for folder in histories:
        if split == "val":
            parts.append(
                build_history_dataset(folder, features, seed=model.config.seed, progress=progress).val
            )
        else:
            parts.append(build_history_dataset(folder, features, val_fraction=0.0, progress=progress).train)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _subsample(pairs: dict[str, np.ndarray], keep: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[keep] for k, v in pairs.items()}


def _score(
    model: TrajectoryCVAE, pairs: dict[str, np.ndarray], step: int, config: ReasonConfig, progress: bool
) -> np.ndarray:
    steps = np.full(pairs["object"].size, step, dtype=np.int64)
    e, _ = score_samples(model, pairs, steps, pairs["target"].astype(np.float64), config, progress=progress)
    return e


def _config(samples: int, seed: int, vehicle_min_kernel_std_m: float | None) -> ReasonConfig:
    extra = {} if vehicle_min_kernel_std_m is None else {"vehicle_min_kernel_std_m": vehicle_min_kernel_std_m}
    return ReasonConfig(samples=samples, seed=seed, radius_m=None, calibrated=True, **extra)


def _rates(e: np.ndarray, kind: np.ndarray, thresholds: Sequence[float]) -> dict[str, Any]:
    return {
        "all": flag_rates(e, thresholds),
        "per_kind": {KINDS[k]: flag_rates(e[kind == k], thresholds) for k in np.unique(kind).tolist()},
    }


def calibrate(
    histories: Sequence[Path | str],
    predictor: Path | str,
    *,
    samples: int = 1000,
    max_pairs: int = 20000,
    seed: int = 0,
    thresholds: Sequence[float] = DEFAULT_THRESHOLDS,
    vehicle_min_kernel_std_m: float | None = None,
    split: str = "val",
    steps: Sequence[int] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Flag rates of the predictor on normal pairs of ``histories``.

    ``vehicle_min_kernel_std_m`` is the :class:`ReasonConfig` setting (None: its default);
    ``steps`` the prediction steps measured (None: ``gamma`` only, the paper's test; the
    reasoning also tests step 1 in the last second before ``d``).

    Returns:
        ``{"predictor", "pairs", "pairs_available", "samples", ..., "all": flag_rates table,
        "per_kind": {kind: table}}`` of the first step (raw scores), plus ``"steps": {step:
        {"pairs", "pairs_available", "raw": {"all", "per_kind"}, "calibrated": ... or None}}``.
    """
    model = load_predictor(predictor)
    config = _config(samples, seed, vehicle_min_kernel_std_m)
    by_step: dict[str, Any] = {}
    for step in steps or (model.config.gamma,):
        pairs = _history_pairs(histories, model, step, split, progress)
        size = pairs["object"].size
        if size > max_pairs:
            pairs = _subsample(
                pairs, np.sort(np.random.default_rng(seed).choice(size, size=max_pairs, replace=False))
            )
        e = _score(model, pairs, step, config, progress)
        kind = pairs["kind_index"]
        steps_arr = np.full(e.size, step, dtype=np.int64)
        calibrated = None
        if model.calibration is not None:
            calibrated = _rates(calibrated_scores(model, config, e, kind, steps_arr), kind, thresholds)
        by_step[str(step)] = {
            "pairs": int(e.size),
            "pairs_available": int(size),
            "raw": _rates(e, kind, thresholds),
            "calibrated": calibrated,
        }
    first = next(iter(by_step.values()))
    return {
        "predictor": str(predictor),
        "split": split,
        "pairs": first["pairs"],
        "pairs_available": first["pairs_available"],
        "samples": samples,
        "min_kernel_std_m": config.min_kernel_std_m,
        "vehicle_min_kernel_std_m": config.vehicle_min_kernel_std_m,
        "all": first["raw"]["all"],
        "per_kind": first["raw"]["per_kind"],
        "steps": by_step,
    }


def fit_calibration(
    histories: Sequence[Path | str],
    predictor: Path | str,
    *,
    samples: int = 1000,
    max_pairs_per_kind: int = 150_000,
    min_pairs: int = 1000,
    seed: int = 0,
    vehicle_min_kernel_std_m: float | None = None,
    split: str = "all",
    progress: bool = True,
) -> TailCalibration:
    """The tail calibration of ``predictor`` on every prediction step the reasoning tests.

    Per step, at most ``max_pairs_per_kind`` pairs of each kind are scored (a seeded subset; a
    kind with fewer pairs is scored whole), so the rarer kinds keep all their pairs.
    """
    model = load_predictor(predictor)
    config = _config(samples, seed, vehicle_min_kernel_std_m)
    es, kinds, steps, counts = [], [], [], {}
    rng = np.random.default_rng(seed)
    for step in range(1, model.config.gamma + 1):
        pairs = _history_pairs(histories, model, step, split, progress)
        kind = pairs["kind_index"]
        keep = []
        for k in np.unique(kind).tolist():
            idx = np.flatnonzero(kind == k)
            if idx.size > max_pairs_per_kind:
                idx = rng.choice(idx, size=max_pairs_per_kind, replace=False)
            keep.append(idx)
            counts[f"{KINDS[k]}@{step}"] = {"available": int((kind == k).sum()), "scored": int(idx.size)}
        pairs = _subsample(pairs, np.sort(np.concatenate(keep)))
        es.append(_score(model, pairs, step, config, progress))
        kinds.append(pairs["kind_index"])
        steps.append(np.full(es[-1].size, step, dtype=np.int64))
    source = {
        "histories": [str(h) for h in histories],
        "split": split,
        "predictor": str(predictor),
        "seed": seed,
        "pairs": counts,
    }
    return fit_tail(
        np.concatenate(es),
        np.concatenate(kinds),
        np.concatenate(steps),
        KINDS,
        config.test_settings(),
        min_pairs=min_pairs,
        source=source,
    )


def format_calibration(result: dict[str, Any]) -> str:
    """Plain-text tables: e_o, then the share of normal pairs flagged, overall and per kind,
    for every measured step, raw and calibrated."""
    lines = []
    for step, part in result["steps"].items():
        for name in ("raw", "calibrated"):
            rates = part[name]
            if rates is None:
                continue
            kinds = list(rates["per_kind"])
            lines += [
                f"{part['pairs']} held-out normal pairs (of {part['pairs_available']}), prediction step "
                f"{step}, {name} e, "
                "share flagged:",
                f"{'e_o':>8} {'all':>10} " + " ".join(f"{k:>10}" for k in kinds),
            ]
            for i, row in enumerate(rates["all"]["table"]):
                cells = " ".join(f"{rates['per_kind'][k]['table'][i]['rate']:>10.2e}" for k in kinds)
                lines.append(f"{row['e_o']:>8.0e} {row['rate']:>10.2e} {cells}")
    return "\n".join(lines)
