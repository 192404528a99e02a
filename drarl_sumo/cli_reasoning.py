"""The reasoning commands of ``drarl``: ``predictor fit|calibrate|ethucy``, ``reason``,
``eval-reasoning``.

Part of the CLI layer (next to :mod:`drarl_sumo.cli`, which hangs them on the main parser with
:func:`add_parsers`), so the imports still flow one way: reasoning and experiments never import
the CLI. Errors follow the main CLI's rule: a :class:`~drarl_sumo.errors.DrarlError` with one
line naming the problem.
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from drarl_sumo.cli_args import output_dir, output_file
from drarl_sumo.errors import ConfigError
from drarl_sumo.reasoning.shipped import resolve_predictor

#: ``predictor fit --map``: side of the map patch [cells of 2 m] and size of its encoding.
MAP_CELLS = 12
MAP_HIDDEN = 32


def _subsample(arrays: dict[str, np.ndarray], n: int, seed: int) -> dict[str, np.ndarray]:
    size = arrays["object"].size
    if size <= n:
        return arrays
    idx = np.sort(np.random.default_rng(seed).choice(size, size=n, replace=False))
    return {k: v[idx] for k, v in arrays.items()}


def _join(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _cvae_config(args: argparse.Namespace):
    from drarl_sumo.reasoning.cvae import CVAEConfig

    table: dict[str, Any] = {}
    if args.config is not None:
        try:
            table = tomllib.loads(Path(args.config).read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"--config {args.config}: not TOML ({exc})") from None
        table = table.get("cvae", table)
    overrides = {"epochs": args.epochs, "seed": args.seed, "torch_threads": args.threads}
    table.update({k: v for k, v in overrides.items() if v is not None})
    return CVAEConfig.from_json(table)


def cmd_predictor_fit(args: argparse.Namespace) -> int:
    from drarl_sumo.durable import write_text_atomic
    from drarl_sumo.reasoning.cvae import fit, future_from_samples
    from drarl_sumo.reasoning.features import FeatureConfig, build_history_dataset

    config = _cvae_config(args)
    features = FeatureConfig(gamma=config.gamma)
    if args.map:
        features = replace(features, map_cells=MAP_CELLS)
        if not config.map_hidden:
            config = replace(config, map_hidden=MAP_HIDDEN)
    trains, vals, sources = [], [], []
    for folder in args.history:
        ds = build_history_dataset(folder, features, seed=args.seed, progress=not args.quiet)
        for side in (ds.train, ds.val):
            # The intermediate future steps are looked up by (episode, worker, object), which
            # repeat across histories: find them per history, before any subsampling drops them.
            side["future_steps"] = future_from_samples(side, features.frame_step, config.gamma)
        trains.append(ds.train)
        vals.append(ds.val)
        sources.append({"history": str(folder), **ds.summary()})
    train, val = _join(trains), _join(vals)
    n_train, n_val = train["object"].size, val["object"].size
    if args.max_samples is not None:
        train = _subsample(train, args.max_samples, args.seed)
        val = _subsample(val, max(args.max_samples // 4, 1), args.seed + 1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = {
        "sources": sources,
        "train_samples": int(train["object"].size),
        "train_samples_available": int(n_train),
        "val_samples": int(val["object"].size),
        "val_samples_available": int(n_val),
    }
    write_text_atomic(out / "data.json", json.dumps(data, indent=2))
    print(
        f"training on {data['train_samples']} samples (of {n_train}), "
        f"validating on {data['val_samples']} (of {n_val}) from {len(sources)} histor"
        f"{'y' if len(sources) == 1 else 'ies'}"
    )
    metrics = fit(train, val, config, out, features=features, progress=not args.quiet, resume=args.resume)
    n = config.eval_best_of

    def fmt(key: str) -> str:
        value = metrics.get(key)
        return "n/a" if value is None else f"{value:.3f}"

    print(
        f"held-out: ADE/FDE best-of-{n} {fmt(f'ade_best_of_{n}')}/{fmt(f'fde_best_of_{n}')} m, "
        f"most-likely {fmt('ade_most_likely')}/{fmt('fde_most_likely')} m, "
        f"NLL@gamma {fmt('nll_gamma')} (KDE {fmt('kde_nll_gamma')}), "
        f"trained in {metrics['train_seconds']:.0f} s -> {out / 'predictor.pt'}"
    )
    return 0


def _radius(text: str) -> float | None:
    if text.lower() in ("none", "off", "0"):
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected metres or 'none', got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a radius > 0 m or 'none', got {text!r}")
    return value


def _float_between(what: str, lo: float, hi: float):
    """An argparse type: a number strictly between ``lo`` and ``hi``."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not lo < value < hi:
            raise argparse.ArgumentTypeError(f"expected {what} in ({lo:g}, {hi:g}), got {text!r}")
        return value

    return parse


_probability = _float_between("a probability", 0.0, 1.0)
_metres = _float_between("metres", 0.0, 100.0)


def _reason_config(args: argparse.Namespace, radius: float | None):
    import torch

    from drarl_sumo.reasoning.reason import ReasonConfig

    torch.set_num_threads(args.threads)  # the batches are small: more threads mostly contend
    extra: dict[str, Any] = {}
    if args.vehicle_kernel_std is not None:
        extra["vehicle_min_kernel_std_m"] = args.vehicle_kernel_std
    if hasattr(args, "reaction_radius"):  # absent: the ReasonConfig default
        extra["reaction_radius_m"] = args.reaction_radius
    return ReasonConfig(
        samples=args.samples,
        e_o=args.e_o,
        radius_m=radius,
        seed=args.seed,
        calibrated=args.calibration,
        **extra,
    )


def _plot_path(base: Path, case_id: str, many: bool) -> Path:
    return base.with_name(f"{base.stem}-{case_id}{base.suffix or '.png'}") if many else base


def _check_calibrated(config, model, path: Path) -> None:
    """``--calibration`` with a predictor that has none (or another's) stops before any case."""
    from drarl_sumo.reasoning.reason import check_calibration

    try:
        check_calibration(model, config)
    except ConfigError as exc:
        raise ConfigError(f"--predictor {path}: {exc}") from None


def cmd_reason(args: argparse.Namespace) -> int:
    from drarl_sumo.cli import _limits
    from drarl_sumo.reasoning.cvae import load_predictor
    from drarl_sumo.reasoning.reason import reason_files

    path = resolve_predictor(args.predictor)
    model = load_predictor(path)
    config = _reason_config(args, args.radius)
    _check_calibrated(config, model, path)
    failed = 0
    many = len(args.files) > 1
    for path, result, case in reason_files(
        args.files,
        model,
        config,
        limits=_limits(args),
        keep_samples=args.plot is not None or args.foxglove is not None,
    ):
        if case is None:
            failed += 1
            message = " ".join(str(result).split())
            if args.json:  # the JSON stream keeps one line per file; the error also goes to stderr
                print(json.dumps({"file": str(path), "error": message}), flush=True)
            print(f"{path}: error: {message}", file=sys.stderr, flush=True)
            continue
        if args.plot is not None:
            from drarl_sumo.reasoning.plot import plot_reason

            plot_reason(case, result, _plot_path(Path(args.plot), case.case_id, many))
        if args.foxglove is not None:
            from drarl_sumo.foxglove import Clouds, export_foxglove

            Path(args.foxglove).mkdir(parents=True, exist_ok=True)
            out = Path(args.foxglove) / f"{case.case_id}.foxglove.mcap"
            export_foxglove(case, out, result, clouds=Clouds.of(result))
        if args.json:
            print(json.dumps(result.to_json()), flush=True)
            continue
        what = ", ".join(
            f"{o.id} ({o.kind}, b = {o.b_time:.1f} s, min e = {o.min_e:.1e}, {o.distance_m:.1f} m)"
            for o in result.objects
        )
        print(
            f"{path}: {result.case_id}: {result.verdict} (d = {result.d_time:.1f} s, "
            f"{result.pairs_tested} pairs tested){': ' + what if what else ''}",
            flush=True,
        )
    return 2 if failed else 0


def cmd_eval_reasoning(args: argparse.Namespace) -> int:
    from drarl_sumo.experiments.reasoning_eval import eval_reasoning, format_table, write_result
    from drarl_sumo.reasoning.cvae import load_predictor

    if len(args.dir) > 1 and not args.sweep:
        raise ConfigError("eval-reasoning: several folders only with --sweep (one folder's table otherwise)")
    if args.out is not None:  # a folder with --sweep, else a JSON file: checked before the work
        try:
            (output_dir if args.sweep else output_file)(args.out)
        except argparse.ArgumentTypeError as err:
            raise ConfigError(f"eval-reasoning --out: {err}") from None
    path = resolve_predictor(args.predictor)
    model = load_predictor(path)
    _check_calibrated(_reason_config(args, None), model, path)
    radii = [None] + [r for r in args.radius if r is not None]
    sweep = _sweep_points(args) if args.sweep else ()
    results = []
    for folder in args.dir:
        results.append(
            eval_reasoning(
                folder,
                model,
                _reason_config(args, None),
                radii=radii,
                limit=args.limit,
                progress=not args.quiet,
                workers=args.workers,
                predictor_path=path,
                sweep=sweep,
            )
        )
        if args.sweep and args.out is not None:  # each folder's result as soon as it is done
            _write_folder_result(Path(args.out), len(results) - 1, results[-1], args.dir)
    if args.sweep:
        return _write_sweep(args, results, radii, sweep)
    result = results[0]
    if args.out is not None:
        write_result(result, args.out)
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "cases"}))
    else:
        print(format_table(result))
    return 0


def _sweep_points(args: argparse.Namespace) -> tuple[tuple[float, int], ...]:
    from drarl_sumo.experiments.reasoning_eval import SWEEP_E_O, SWEEP_PERSISTENCE

    e_os = args.sweep_e_o or SWEEP_E_O
    return tuple((e, p) for p in (args.sweep_persistence or SWEEP_PERSISTENCE) for e in sorted(e_os))


def _write_folder_result(out: Path, index: int, result: dict, folders: list) -> None:
    """Folder ``index``'s whole result (each rule's summaries, per case) as ``out/NAME.json``
    (numbered when two folders share a name), so a long sweep keeps what it has done."""
    from drarl_sumo.experiments.reasoning_eval import write_result

    out.mkdir(parents=True, exist_ok=True)
    names = [Path(f).name for f in folders]
    name = names[index]
    write_result(result, out / f"{name if names.count(name) == 1 else f'{index}-{name}'}.json")


def _write_sweep(args: argparse.Namespace, results: list, radii: list, sweep: tuple) -> int:
    """The operating curve of ``--sweep``: a table on stdout; with ``--out DIR``, ``curve.json``,
    ``curve.md`` and ``curve.png`` there."""
    from drarl_sumo.durable import write_text_atomic
    from drarl_sumo.experiments.reasoning_eval import (
        closest_to_targets,
        format_curve,
        operating_curve,
        plot_curve,
        target_score,
    )

    rows = operating_curve(results, radii, sweep)
    table = format_curve(rows)
    best = closest_to_targets(rows)
    if best is not None:
        table += (
            f"\n\nclosest to every target at once (20 m; the smallest measured / target): {best['scores']} "
            f"scores, e_o {best['e_o']:g}, persistence {best['persistence']} ({target_score(best):.3f})"
        )
    if args.json:
        print(json.dumps(rows))
    else:
        print(table)
    if args.out is not None:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        folders = [r["folder"] for r in results]
        write_text_atomic(out / "curve.json", json.dumps({"folders": folders, "rows": rows}, indent=1))
        write_text_atomic(out / "curve.md", table + "\n")
        plot_curve(rows, out / "curve.png")
        print(f"operating curve: {out / 'curve.md'}, {out / 'curve.png'}")
    return 0


def cmd_predictor_calibrate(args: argparse.Namespace) -> int:
    import torch

    from drarl_sumo.reasoning.calibrate import calibrate, format_calibration

    torch.set_num_threads(1)
    common = {
        "samples": args.samples,
        "seed": args.seed,
        "vehicle_min_kernel_std_m": args.vehicle_kernel_std,
        "progress": not args.quiet,
    }
    predictor = resolve_predictor(args.predictor)
    if args.fit is not None:
        from drarl_sumo.reasoning.calibrate import fit_calibration

        fitted = fit_calibration(
            args.history,
            predictor,
            max_pairs_per_kind=args.max_pairs,
            min_pairs=args.min_pairs,
            split=args.split or "all",
            **common,
        )
        fitted.save(args.fit)
        groups = ", ".join(f"{k} {g.pairs}" for k, g in sorted(fitted.groups.items()))
        print(f"tail calibration ({groups} normal pairs) written to {args.fit}")
        return 0
    result = calibrate(
        args.history,
        predictor,
        max_pairs=args.max_pairs,
        split=args.split or "val",
        steps=args.steps,
        **common,
    )
    if args.json:
        print(json.dumps(result))
    else:
        print(format_calibration(result))
    return 0


def _add_reason_args(p: argparse.ArgumentParser, nonneg_int, positive_int) -> None:
    from drarl_sumo.reasoning.ood import REASON_E_O  # numpy only

    p.add_argument(
        "--predictor",
        default=None,
        help="original (the shipped one, default), nomap, or a predictor.pt or its folder",
    )
    p.add_argument("--samples", type=positive_int, default=1000, help="predicted positions per pair")
    p.add_argument(
        "--e-o",
        dest="e_o",
        type=_probability,
        default=REASON_E_O,
        help=f"OOD threshold (default {REASON_E_O:g}; the paper's 1e-4)",
    )
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1)")
    _add_kernel_arg(p)
    p.add_argument(
        "--calibration",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="use the predictor's tail calibration (calibration.json next to it): e_o becomes the "
        "per-pair false-alarm rate on normal driving (default off)",
    )
    p.add_argument(
        "--reaction-radius",
        dest="reaction_radius",
        type=_radius,
        default=argparse.SUPPRESS,
        help="metres within which a later flagged object counts as a reaction, or 'none' (default 20)",
    )


def _add_kernel_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--vehicle-kernel-std",
        dest="vehicle_kernel_std",
        type=_metres,
        default=None,
        help="smallest KDE kernel std for vehicles [m] (default: the ReasonConfig default)",
    )


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Add ``predictor``, ``reason`` and ``eval-reasoning`` to the main parser's subcommands."""
    from drarl_sumo.cli import _existing_dir as existing_dir
    from drarl_sumo.cli import _nonneg_int as nonneg_int
    from drarl_sumo.cli import _Parser
    from drarl_sumo.cli import _positive_int as positive_int

    pred = sub.add_parser(
        "predictor", help="train and inspect the trajectory predictor (CVAE)"
    ).add_subparsers(dest="predictor_command", required=True, parser_class=_Parser)
    p = pred.add_parser("fit", help="train the CVAE on the policy's history (data D)")
    p.add_argument(
        "--history", action="append", required=True, type=existing_dir, help="history folder (repeatable)"
    )
    p.add_argument(
        "--out",
        required=True,
        type=output_dir,
        help="output folder (predictor.pt, loss_curve.png, eval.json)",
    )
    p.add_argument("--epochs", type=positive_int, default=None, help="passes over the samples (default 20)")
    p.add_argument("--max-samples", type=positive_int, default=None, help="subsample the training set")
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument("--threads", type=positive_int, default=None, help="torch threads (default 1)")
    p.add_argument("--config", default=None, help="TOML with CVAEConfig fields (top level or [cvae])")
    p.add_argument("--resume", action="store_true", help="continue from --out's checkpoint.pt (or extend it)")
    p.add_argument(
        "--map",
        action=argparse.BooleanOptionalAction,
        default=True,
        help=f"the map around each object as input ({MAP_CELLS}x{MAP_CELLS} cells of 2 m; default on)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_predictor_fit)

    add_ethucy_parser(pred)

    p = pred.add_parser("calibrate", help="share of normal (object, frame) pairs flagged, per e_o")
    p.add_argument(
        "--history", action="append", required=True, type=existing_dir, help="history (repeatable)"
    )
    p.add_argument(
        "--predictor",
        default=None,
        help="original (the shipped one, default), nomap, or a predictor.pt or its folder",
    )
    p.add_argument("--samples", type=positive_int, default=1000)
    p.add_argument(
        "--max-pairs",
        type=positive_int,
        default=20000,
        help="pairs scored per step (with --fit: per kind and step)",
    )
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument(
        "--split",
        choices=("val", "all"),
        default=None,
        help="the predictor's validation episodes (default) or every episode (default with --fit): "
        "for histories of a seed the predictor never trained on",
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        nargs="+",
        default=None,
        help="prediction steps measured (default: gamma; the reasoning also tests 1 before d)",
    )
    p.add_argument(
        "--fit",
        default=None,
        type=output_file,
        metavar="FILE",
        help="fit the tail calibration on these pairs and write it (calibration.json next to the "
        "predictor makes it the predictor's)",
    )
    p.add_argument(
        "--min-pairs",
        type=positive_int,
        default=1000,
        help="with --fit: a kind and step with fewer pairs keeps the raw score (default 1000)",
    )
    _add_kernel_arg(p)
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_predictor_calibrate)

    from drarl_sumo.cli import _add_limit_args

    p = sub.add_parser("reason", help="the disengagement reason of case files (OOD trace-back)")
    p.add_argument("files", nargs="+", help="case .mcap files")
    _add_reason_args(p, nonneg_int, positive_int)
    p.add_argument(
        "--radius", type=_radius, default=20.0, help="only objects within R m of the ego (default 20; 'none')"
    )
    p.add_argument("--json", action="store_true", help="one JSON line per case")
    p.add_argument(
        "--plot",
        default=None,
        type=output_file,
        help="PNG of the reason (with many files: one per case, suffixed)",
    )
    p.add_argument(
        "--foxglove",
        default=None,
        type=output_dir,
        metavar="DIR",
        help="also write each case as a Foxglove scene with its reason and the predicted clouds: "
        "DIR/<case_id>.foxglove.mcap",
    )
    _add_limit_args(p)
    p.set_defaults(func=cmd_reason)

    _add_eval_parser(sub, existing_dir, nonneg_int, positive_int)


def _add_eval_parser(sub: argparse._SubParsersAction, existing_dir, nonneg_int, positive_int) -> None:
    p = sub.add_parser("eval-reasoning", help="reasons of a generated folder checked against labels.jsonl")
    p.add_argument(
        "dir",
        type=existing_dir,
        nargs="+",
        help="a `drarl generate` folder (labels.jsonl); several with --sweep",
    )
    _add_reason_args(p, nonneg_int, positive_int)
    p.add_argument(
        "--radius",
        type=_radius,
        action="append",
        default=[20.0],
        help="radius filters reported next to no filter (default 20; repeatable)",
    )
    p.add_argument("--limit", type=positive_int, default=None, help="only the first N cases")
    p.add_argument("--workers", type=positive_int, default=1, help="processes (one torch thread each)")
    p.add_argument(
        "--out",
        default=None,
        help="write the full result (per-case rows too) as JSON; with --sweep: a folder",
    )
    p.add_argument(
        "--sweep",
        action="store_true",
        help="the operating curve: casual identification against reason recall / precision over e_o",
    )
    p.add_argument(
        "--sweep-e-o", type=_probability, action="append", default=None, help="a threshold (repeatable)"
    )
    p.add_argument("--sweep-persistence", type=positive_int, action="append", default=None, help="repeatable")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_eval_reasoning)


# ------------------------------------------------------------------- ETH/UCY benchmark
def _scene_list(text: str) -> tuple[str, ...]:
    from drarl_sumo.reasoning.ethucy import _check_scenes

    scenes = tuple(s.strip() for s in text.split(",") if s.strip())
    try:
        return _check_scenes(scenes)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def cmd_predictor_ethucy(args: argparse.Namespace) -> int:
    """``drarl predictor ethucy``: run the benchmark and print the table."""
    from drarl_sumo.reasoning.ethucy import run_ethucy, table_markdown

    table = run_ethucy(
        args.data,
        args.out,
        scenes=args.scenes,
        epochs=args.epochs,
        max_train_samples=args.max_samples or None,
        seed=args.seed,
        progress=not args.quiet,
        threads=args.threads,
    )
    print(table_markdown(table), end="")
    print(f"-> {Path(args.out) / 'table.json'}")
    return 0


def add_ethucy_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``ethucy`` command to the ``drarl predictor`` subcommands; returns its parser."""
    from drarl_sumo.cli import _nonneg_int as nonneg_int
    from drarl_sumo.cli import _positive_int as positive_int
    from drarl_sumo.reasoning.ethucy import DEFAULT_EPOCHS, DEFAULT_MAX_TRAIN_SAMPLES, SCENES

    p = sub.add_parser(
        "ethucy", help="train and score the CVAE on the ETH/UCY pedestrian benchmark (leave-one-scene-out)"
    )
    p.add_argument("--data", default="../shared/data/ethucy", help="ETH/UCY folder (holding raw/<scene>/...)")
    p.add_argument(
        "--out",
        default="runs/ethucy",
        type=output_dir,
        help="output folder (one sub-folder per scene, table.md)",
    )
    p.add_argument(
        "--scenes",
        type=_scene_list,
        default=SCENES,
        help=f"comma-separated held-out scenes (default {','.join(SCENES)})",
    )
    p.add_argument(
        "--epochs",
        type=positive_int,
        default=DEFAULT_EPOCHS,
        help=f"epochs per fold (default {DEFAULT_EPOCHS})",
    )
    p.add_argument(
        "--max-samples",
        type=nonneg_int,
        default=DEFAULT_MAX_TRAIN_SAMPLES or 0,
        help=f"scored training samples per fold, 0 = all (default {DEFAULT_MAX_TRAIN_SAMPLES or 0})",
    )
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_predictor_ethucy)
    return p
