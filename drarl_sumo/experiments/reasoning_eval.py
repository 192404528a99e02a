"""How right the reasons are: the reasoning checked against the ground truth of ``labels.jsonl``.

The paper reports one figure per family: the *identification rate* of casual and non-policy
disengagements (the share the method calls ``casual``: no object of the case went OOD), with
and without the 20 m radius filter. Our cases carry the true reason objects and onsets, so on
the policy-failure families (pedestrian_rush, cut_in) we also measure, per case:

* recall: the true reason object is among the flagged objects;
* precision: the share of flagged objects that are true reason objects (pooled over cases);
* onset error ``|b - onset_time|`` of each found object, and the share within 1 s.

Every pair of a case is scored once (no radius); each radius then filters the scored pairs
before the trace-back, so the rows of one run differ only in the filter. With the default
persistence rule (2 consecutive OOD frames) the paper's rule (any OOD frame) is reported too,
on the same scores (rows ``"<radius> paper-rule"``).
"""

from __future__ import annotations

import itertools
import json
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from drarl_sumo.errors import ConfigError
from drarl_sumo.progress import bar_disable
from drarl_sumo.reasoning.cvae import TrajectoryCVAE
from drarl_sumo.reasoning.ood import REASON_E_O
from drarl_sumo.reasoning.reason import ReasonConfig, filter_radius, score_pairs, split_reactions, trace_back

POLICY_FAMILIES = ("pedestrian_rush", "cut_in", "pedestrian_rush_mild", "cut_in_mild")
#: The families with a reason object (recall and precision) on the operating curve.
REASON_FAMILIES = ("pedestrian_rush", "cut_in")
#: The operating curve's thresholds and persistence rules (``--sweep``).
SWEEP_E_O = (1e-8, 1e-7, 1e-6, 1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2)
SWEEP_PERSISTENCE = (1, 2, 3)
#: The paper's identification rates of casual disengagements (Table II): with the 20 m filter,
#: and without it; and issue 15's reason recall / precision target.
PAPER_CASUAL = {"20m": 0.997, "all": 0.925}
TARGET_RECALL = 0.95
NOT_POLICY_FAMILIES = ("casual", "non_policy")
#: Issue 15's targets on the 20 m rows, the operating point is chosen against (:func:`closest_to_targets`)
TARGETS = {
    "casual_casual": 0.997,
    "non_policy_casual": 0.97,
    "pedestrian_rush_recall": 0.95,
    "cut_in_recall": 0.95,
    "pedestrian_rush_precision": 0.95,
    "cut_in_precision": 0.95,
}
ONSET_TOLERANCE_S = 1.0


def _radius_key(radius_m: float | None) -> str:
    return "all" if radius_m is None else f"{radius_m:g}m"


def case_outcome(label, flagged: Sequence) -> dict[str, Any]:
    """Per-case comparison of the flagged objects with the label's reason objects."""
    truth = {r.id: r.onset_time for r in label.reason_objects}
    ids = [o.id for o in flagged]
    found = [o for o in flagged if o.id in truth]
    return {
        "case_id": label.case_id,
        "family": label.family,
        "verdict": "policy_failure" if flagged else "casual",
        "flagged": ids,
        "truth": sorted(truth),
        "found": bool(found) if truth else None,
        "true_flags": len(found),
        "false_flags": len(ids) - len(found),
        "onset_error_s": [abs(o.b_time - truth[o.id]) for o in found],
    }


def summarise(outcomes: list[dict[str, Any]]) -> dict[str, Any]:
    """Per family: identification rate (casual verdicts), recall, precision and onset errors."""
    by: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for o in outcomes:
        by[o["family"]].append(o)
    out: dict[str, Any] = {}
    for family, rows in sorted(by.items()):
        n = len(rows)
        s: dict[str, Any] = {
            "cases": n,
            "casual_verdicts": sum(r["verdict"] == "casual" for r in rows),
        }
        s["casual_rate"] = s["casual_verdicts"] / n
        with_truth = [r for r in rows if r["truth"]]
        if with_truth:
            flags = sum(r["true_flags"] + r["false_flags"] for r in with_truth)
            errors = [e for r in with_truth for e in r["onset_error_s"]]
            s["recall"] = sum(bool(r["found"]) for r in with_truth) / len(with_truth)
            s["precision"] = sum(r["true_flags"] for r in with_truth) / flags if flags else None
            s["only_truth_flagged"] = sum(r["found"] and r["false_flags"] == 0 for r in with_truth) / len(
                with_truth
            )
            s["mean_false_flags"] = float(np.mean([r["false_flags"] for r in with_truth]))
            s["onset_within_1s"] = (
                float(np.mean([e <= ONSET_TOLERANCE_S + 1e-9 for e in errors])) if errors else None
            )
            s["onset_error_median_s"] = float(np.median(errors)) if errors else None
        out[family] = s
    return out


RAW_PREFIX = "raw "  # rows on the predictor's own scores, next to the calibrated ones


def sweep_key(radius_m: float | None, e_o: float, persistence: int) -> str:
    """The row of one operating point: ``"20m e_o=0.0001 p=2"``."""
    return f"{_radius_key(radius_m)} e_o={e_o:g} p={persistence}"


def _case_rows(
    folder: Path,
    label,
    model: TrajectoryCVAE,
    config: ReasonConfig,
    radii: Sequence[float | None],
    sweep: Sequence[tuple[float, int]] = (),
) -> tuple[dict[str, dict[str, Any]], int]:
    from drarl_sumo.mcap_io import read_case

    case = read_case(folder / label.file)
    if case.case_id != label.case_id:
        raise ConfigError(f"{label.file}: case id {case.case_id!r} but labelled {label.case_id!r}")
    scores = score_pairs(case, model, config)
    rows = {}
    # calibrated scores: every row again on the predictor's own scores ("raw ..."), same pairs
    variants = [("", scores)] + ([(RAW_PREFIX, scores.raw())] if scores.e_raw is not None else [])
    for prefix, scored in variants:
        for r in radii:
            near = filter_radius(scored, r)
            flagged = trace_back(case, near, config.e_o, config.persistence)
            reasons, _ = split_reactions(case, flagged, config.reaction_radius_m)
            key = prefix + _radius_key(r)
            rows[key] = case_outcome(label, reasons)
            if config.reaction_radius_m is not None:  # every flagged object counted as a reason
                rows[f"{key} with-reactions"] = case_outcome(label, flagged)
            if config.persistence != 1 or config.reaction_radius_m is not None:  # the paper's rule
                rows[f"{key} paper-rule"] = case_outcome(label, trace_back(case, near, config.e_o, 1))
            for e_o, persistence in sweep:  # the operating curve: same scores, other rules (e is e_o-free)
                found, _ = split_reactions(
                    case, trace_back(case, near, e_o, persistence), config.reaction_radius_m
                )
                rows[prefix + sweep_key(r, e_o, persistence)] = case_outcome(label, found)
    return rows, int(scores.e.size)


_WORKER: dict[str, Any] = {}


def _worker_init(predictor_path: str, threads: int) -> None:
    import torch

    from drarl_sumo.reasoning.cvae import load_predictor

    torch.set_num_threads(threads)
    _WORKER["model"] = load_predictor(predictor_path)


def _worker_case(job: tuple) -> tuple[dict[str, dict[str, Any]], int]:
    folder, label, config, radii, sweep = job
    return _case_rows(folder, label, _WORKER["model"], config, radii, sweep)


def eval_reasoning(
    folder: Path | str,
    model: TrajectoryCVAE,
    config: ReasonConfig | None = None,
    *,
    radii: Sequence[float | None] = (None, 20.0),
    limit: int | None = None,
    progress: bool = True,
    workers: int = 1,
    predictor_path: Path | str | None = None,
    sweep: Sequence[tuple[float, int]] = (),
) -> dict[str, Any]:
    """Reason every labelled case of a ``drarl generate`` folder; compare with its labels.

    Args:
        folder: a folder holding ``labels.jsonl`` (case paths relative to it).
        model: the predictor.
        config: reasoning settings; its ``radius_m`` is ignored (``radii`` are evaluated).
        radii: the radius filters to report (None: no filter).
        limit: use only the first ``limit`` labelled cases.
        progress: show a tqdm bar.
        workers: processes (each loads ``predictor_path``, one torch thread); 1 runs here.
        predictor_path: the file ``model`` was loaded from (needed when ``workers > 1``).
        sweep: ``(e_o, persistence)`` operating points also reported, per radius, on the same
            scores (rows :func:`sweep_key`).

    Returns:
        ``{"folder", "settings", "by_radius": {"all"|"20m": {family: summary}}, "cases":
        {"all"|"20m": [per-case outcomes]}, "pairs_tested", "seconds_per_case"}``.
    """
    import time

    from tqdm import tqdm

    from drarl_sumo.scenarios.labels import LABELS_FILE, read_labels

    folder = Path(folder)
    labels_path = folder / LABELS_FILE
    if not labels_path.is_file():
        raise ConfigError(f"{folder}: no {LABELS_FILE} (expected a `drarl generate` folder)")
    labels = read_labels(labels_path)
    if limit is not None:
        labels = labels[:limit]
    if not labels:
        raise ConfigError(f"{labels_path}: no labelled cases")
    config = replace(ReasonConfig() if config is None else config, radius_m=None)
    outcomes: dict[str, list[dict[str, Any]]] = defaultdict(list)
    pairs = 0
    start = time.perf_counter()
    bar = tqdm(total=len(labels), desc=f"reasoning {folder.name}", unit="case", disable=bar_disable(progress))
    if workers > 1:
        if predictor_path is None:
            raise ConfigError("eval_reasoning: workers > 1 needs predictor_path")
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        jobs = [(folder, label, config, tuple(radii), tuple(sweep)) for label in labels]
        with ctx.Pool(workers, initializer=_worker_init, initargs=(str(predictor_path), 1)) as pool:
            results = []
            for res in pool.imap(_worker_case, jobs, chunksize=4):
                results.append(res)
                bar.update()
            pool.close()  # let the workers exit on their own (terminate() leaks their semaphores)
            pool.join()
    else:
        results = []
        for label in labels:
            results.append(_case_rows(folder, label, model, config, radii, sweep))
            bar.update()
    bar.close()
    for rows, n in results:
        pairs += n
        for key, row in rows.items():
            outcomes[key].append(row)
    seconds = time.perf_counter() - start
    return {
        "folder": str(folder),
        "settings": {
            "samples": config.samples,
            "e_o": config.e_o,
            "n_draws": config.n_draws,
            "seed": config.seed,
            "radii": [_radius_key(r) for r in radii],
            "persistence": config.persistence,
            "short_horizon": config.short_horizon,
            "min_kernel_std_m": config.min_kernel_std_m,
            "vehicle_min_kernel_std_m": config.vehicle_min_kernel_std_m,
            "reaction_radius_m": config.reaction_radius_m,
            # scored calibrated (with workers, ``model`` may be None): the raw rows are there too
            "calibrated": any(key.startswith(RAW_PREFIX) for key in outcomes),
        },
        "by_radius": {k: summarise(v) for k, v in outcomes.items()},
        "cases": dict(outcomes),
        "pairs_tested": int(pairs),
        "seconds_per_case": seconds / len(labels),
        "workers": workers,
    }


def format_table(result: dict[str, Any]) -> str:
    """A plain-text table of :func:`eval_reasoning`'s summaries."""

    def pct(v: Any) -> str:
        return "-" if v is None else f"{100 * v:.1f}%"

    lines = [
        f"{'radius':<20} {'family':<22} {'cases':>5} {'casual':>8} {'recall':>8} {'precision':>9} "
        f"{'onset<=1s':>9} {'onset med':>9}"
    ]
    for radius, fams in result["by_radius"].items():
        for family, s in fams.items():
            med = s.get("onset_error_median_s")
            lines.append(
                f"{radius:<20} {family:<22} {s['cases']:>5} {pct(s['casual_rate']):>8} "
                f"{pct(s.get('recall')):>8} {pct(s.get('precision')):>9} {pct(s.get('onset_within_1s')):>9} "
                f"{'-' if med is None else f'{med:.2f} s':>9}"
            )
    lines.append(f"{result['seconds_per_case']:.2f} s per case, {result['pairs_tested']} pairs scored")
    return "\n".join(lines)


def write_result(result: dict[str, Any], path: Path | str) -> Path:
    from drarl_sumo.durable import write_text_atomic

    return write_text_atomic(Path(path), json.dumps(result, indent=2))


# ------------------------------------------------------------------------ the operating curve
def operating_curve(
    results: Sequence[dict[str, Any]],
    radii: Sequence[float | None],
    sweep: Sequence[tuple[float, int]],
) -> list[dict[str, Any]]:
    """One row per (scores, radius, e_o, persistence) over the folders of ``results``: the casual
    identification rate of each not-policy family, and recall / precision per reason family and
    pooled over them (cases and flags summed). ``scores`` is ``calibrated`` and ``raw`` (the
    same pairs, the predictor's own scores) when the predictor has a tail calibration, else
    ``raw`` only."""
    calibrated = all(res["settings"].get("calibrated") for res in results)
    variants = [("calibrated", ""), ("raw", RAW_PREFIX)] if calibrated else [("raw", "")]
    rows = []
    for (name, prefix), r, (e_o, persistence) in itertools.product(variants, radii, sweep):
        key = prefix + sweep_key(r, e_o, persistence)
        row: dict[str, Any] = {
            "scores": name,
            "radius": _radius_key(r),
            "e_o": e_o,
            "persistence": persistence,
        }
        found = cases = true_flags = flags = 0
        for res in results:
            for family, s in res["by_radius"].get(key, {}).items():
                if family in NOT_POLICY_FAMILIES:
                    row[f"{family}_casual"] = s["casual_rate"]
                if family in REASON_FAMILIES:
                    row[f"{family}_recall"] = s["recall"]
                    row[f"{family}_precision"] = s["precision"]
                    outcomes = [o for o in res["cases"][key] if o["family"] == family]
                    found += sum(bool(o["found"]) for o in outcomes)
                    cases += len(outcomes)
                    true_flags += sum(o["true_flags"] for o in outcomes)
                    flags += sum(o["true_flags"] + o["false_flags"] for o in outcomes)
        row["recall"] = found / cases if cases else None
        row["precision"] = true_flags / flags if flags else None
        rows.append(row)
    return rows


def target_score(row: dict[str, Any], targets: dict[str, float] = TARGETS) -> float | None:
    """How close a curve row comes to meeting every target at once: the smallest
    ``measured / target`` over the targets the row has (1.0 or more: all met); None if none."""
    ratios = [row[k] / t for k, t in targets.items() if row.get(k) is not None]
    return min(ratios) if ratios else None


def closest_to_targets(rows: Sequence[dict[str, Any]], radius: str = "20m") -> dict[str, Any] | None:
    """The row of ``radius`` with the best :func:`target_score` (the first of equals), or None.

    The rule the operating point is chosen by, fixed before the tuning curve was looked at:
    no target is traded away for another, the one furthest from its target decides.
    """
    scored = [(target_score(r), i) for i, r in enumerate(rows) if r["radius"] == radius]
    scored = [(sc, i) for sc, i in scored if sc is not None]
    if not scored:
        return None
    return rows[max(scored, key=lambda x: (x[0], -x[1]))[1]]


def format_curve(rows: Sequence[dict[str, Any]]) -> str:
    """The operating curve as a markdown table."""

    def pct(v: Any) -> str:
        return "-" if v is None else f"{100 * v:.1f} %"

    cols = [c for c in ("casual_casual", "non_policy_casual") if any(c in r for r in rows)]
    fams = [f for f in REASON_FAMILIES if any(f"{f}_recall" in r for r in rows)]
    head = ["scores", "radius", "e_o", "persistence", *[c.split("_casual")[0] + " casual" for c in cols]]
    head += [f"{f} recall / precision" for f in fams] + ["pooled recall / precision"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r.get("scores", "raw"), r["radius"], f"{r['e_o']:g}", str(r["persistence"])]
        cells += [pct(r.get(c)) for c in cols]
        cells += [f"{pct(r.get(f + '_recall'))} / {pct(r.get(f + '_precision'))}" for f in fams]
        cells.append(f"{pct(r['recall'])} / {pct(r['precision'])}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_curve(
    rows: Sequence[dict[str, Any]],
    png: Path | str,
    default: tuple[float, int] = (REASON_E_O, 2),
    default_scores: str | None = None,
) -> Path:
    """Casual identification against pooled recall (and precision), one line per radius and
    persistence over ``e_o``; the paper's casual rates and the recall target marked."""
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5), sharex=True)
    groups = sorted({(r.get("scores", "raw"), r["radius"], r["persistence"]) for r in rows})
    for scores, radius, persistence in groups:
        pts = [
            r
            for r in rows
            if (r.get("scores", "raw"), r["radius"], r["persistence"]) == (scores, radius, persistence)
            and "casual_casual" in r
        ]
        if not pts:
            continue
        xs = [p["casual_casual"] for p in pts]
        for ax, metric in zip(axes, ("recall", "precision"), strict=True):
            ys = [p[metric] if p[metric] is not None else float("nan") for p in pts]
            style = "o--" if scores == "raw" and len({g[0] for g in groups}) > 1 else "o-"
            (line,) = ax.plot(xs, ys, style, label=f"{scores}, {radius}, persistence {persistence}", ms=4)
            for p, x, y in zip(pts, xs, ys, strict=True):
                if (p["e_o"], p["persistence"]) == default and scores == (default_scores or groups[0][0]):
                    ax.plot([x], [y], "*", ms=14, color=line.get_color())
                if persistence == groups[0][2] or (p["e_o"], p["persistence"]) == default:
                    ax.annotate(
                        f"{p['e_o']:g}", (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points"
                    )
    for ax, metric in zip(axes, ("reason recall", "reason precision"), strict=True):
        for radius, rate in PAPER_CASUAL.items():
            ax.axvline(rate, color="grey", ls=":", lw=1)
            ax.text(rate, 0.02, f" paper casual ({radius})", rotation=90, fontsize=7, color="grey")
        ax.axhline(TARGET_RECALL, color="tab:red", ls="--", lw=1, label="target 95 %")
        ax.set_xlabel("casual disengagements identified as casual")
        ax.set_ylabel(f"{metric} (pedestrian_rush + cut_in)")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower left")
    which = f"{default_scores} scores, " if default_scores else ""
    axes[0].set_title(
        f"operating curve over e_o (* = the default: {which}{default[0]:g}, persistence {default[1]})"
    )
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return Path(png)
