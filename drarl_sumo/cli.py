"""The ``drarl`` command.

Every bad input ends the command with exit status 2 and ONE line on stderr naming the problem
(never a traceback); ``DRARL_DEBUG=1`` shows the traceback of unexpected errors.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

from drarl_sumo.cli_args import existing_dir as _existing_dir
from drarl_sumo.cli_args import existing_file as _existing_file
from drarl_sumo.cli_args import output_dir, output_file
from drarl_sumo.errors import ConfigError, DrarlError

if TYPE_CHECKING:
    from drarl_sumo.scenarios.labels import CaseLabel

EXIT_BAD_INPUT = 2
EXIT_INTERNAL = 1


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line (argparse prints the usage block too)."""

    def error(self, message: str) -> NoReturn:
        raise ConfigError(f"{message} (see `{self.prog} --help`)")


def _int_at_least(minimum: int) -> Callable[[str], int]:
    """argparse type: an integer >= ``minimum``."""
    what = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    return parse


_positive_int = _int_at_least(1)
_nonneg_int = _int_at_least(0)


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not 0.5 <= value <= 3600:
        raise argparse.ArgumentTypeError(f"seconds must be in [0.5, 3600], got {text!r}")
    return value


def _limits(args: argparse.Namespace):
    from drarl_sumo.cases import CaseLimits

    base = CaseLimits()
    return CaseLimits(
        max_objects=args.max_objects or base.max_objects,
        max_frames=args.max_frames or base.max_frames,
        max_bytes=args.max_bytes or base.max_bytes,
        require_crcs=not args.allow_no_crc,
    )


def _add_limit_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--max-objects", type=_positive_int, default=None, help="reject cases with more objects")
    p.add_argument("--max-frames", type=_positive_int, default=None, help="reject cases with more frames")
    p.add_argument("--max-bytes", type=_positive_int, default=None, help="reject files larger than this")
    p.add_argument(
        "--allow-no-crc", action="store_true", help="accept files written without MCAP data/chunk CRCs"
    )


def _print_json(obj: object) -> None:
    print(json.dumps(obj, indent=None, sort_keys=False))


# ----------------------------------------------------------------------------- commands
def _contents(case) -> str:
    """``"184 frames, 23 objects (12 vehicle, 9 pedestrian, ...)"``."""
    s = case.summary()
    kinds = ", ".join(f"{n} {k}" for k, n in s["objects_per_kind"].items() if n)
    return f"{s['frames']} frames, {s['objects']} objects ({kinds})"


def cmd_record(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from drarl_sumo.mcap_io import write_case
    from drarl_sumo.progress import bar_disable
    from drarl_sumo.sim.record import RecordConfig, record_random_traffic

    cfg = RecordConfig(net=args.net, seconds=args.seconds, seed=args.seed, ego_route=args.route)
    with tqdm(
        total=round(args.seconds / 0.1),
        desc=f"record {args.net}",
        unit="step",
        leave=False,
        disable=bar_disable(not args.quiet),
    ) as bar:

        def progress(done: int, total: int) -> None:
            bar.n = done
            bar.refresh()

        case = record_random_traffic(cfg, progress=progress)
    out = write_case(case, args.out)
    print(f"recorded {out}: {_contents(case)}, disengagement at t={case.disengagement_time:.1f}s")
    return 0


def _read_versioned(args: argparse.Namespace):
    """(the case of ``args.file``, the format version its file is written in)."""
    from drarl_sumo.mcap_io import case_metadata, read_case

    case = read_case(args.file, limits=_limits(args))
    return case, case_metadata(Path(args.file).read_bytes(), limits=_limits(args))["schema_version"]


def cmd_case_show(args: argparse.Namespace) -> int:
    case, version = _read_versioned(args)
    s = {"schema_version": version, **case.summary()}
    if args.json:
        _print_json(s)
        return 0
    width = max(len(k) for k in s)
    for key, value in s.items():
        if isinstance(value, float):
            text = f"{value:.3f}"
        elif isinstance(value, dict):
            text = ", ".join(f"{k}={v}" for k, v in value.items())
        elif isinstance(value, list | tuple):
            text = " ".join(map(str, value))
        else:
            text = str(value)
        print(f"{key:<{width}}  {text}")
    return 0


def cmd_case_export(args: argparse.Namespace) -> int:
    from drarl_sumo.foxglove import export_foxglove, read_export, render_export
    from drarl_sumo.mcap_io import read_case
    from drarl_sumo.reasons import read_reasons

    case = read_case(args.file, limits=_limits(args))
    reason = None
    if args.reasons is not None:
        reason = read_reasons(args.reasons).get(case.case_id)
        if reason is None:
            raise ConfigError(f"--reasons {args.reasons}: no reason for case {case.case_id}")
    out = export_foxglove(case, args.foxglove, reason)
    counts = read_export(out)["counts"]
    what = ", ".join(f"{topic} {n}" for topic, n in counts.items())
    print(f"wrote {out}: {what}")
    if args.png is not None:
        print(f"drew {render_export(out, args.png)} from the exported messages")
    return 0


def cmd_import_tracks(args: argparse.Namespace) -> int:
    from drarl_sumo.fleetlogs.tracks_csv import import_tracks_csv
    from drarl_sumo.mcap_io import write_case

    case = import_tracks_csv(
        args.file,
        net=args.net,
        takeover_s=args.takeover,
        vehicle_id=args.vehicle,
        case_id=args.case_id,
        created_at=args.created_at,
    )
    out = write_case(case, args.out)
    print(
        f"imported {out}: case {case.case_id} on {case.net}, {_contents(case)}, takeover at "
        f"t = {case.disengagement_time:.1f} s, ego route {' '.join(case.ego_route)}"
    )
    return 0


def cmd_import_dcarl(args: argparse.Namespace) -> int:
    from drarl_sumo.fleetlogs.dcarl import import_dcarl
    from drarl_sumo.mcap_io import write_case
    from drarl_sumo.nets import get_net

    case = import_dcarl(args.dir, vehicle_id=args.vehicle, case_id=args.case_id)
    out = write_case(case, args.out)
    print(
        f"imported {out}: case {case.case_id}, {_contents(case)}, takeover at t = "
        f"{case.disengagement_time:.1f} s; net {case.net} synthesised along the ego's path in "
        f"{get_net(case.net).folder} (reason it with --predictor nomap)"
    )
    return 0


def _add_import_parsers(sub: argparse._SubParsersAction, nets: Sequence[str]) -> None:
    helps = {
        "import": "bring logs this project did not generate in as cases",
        "tracks": "a CSV of tracks (t,id,kind,x,y,yaw,vx,vy,length,width; the ego's rows id 'ego')",
        "net": "the shipped net whose coordinates the CSV uses",
        "takeover": "the takeover time, on the CSV's clock [s]",
        "created_at": "ISO-8601 UTC (default: the first time if Unix seconds, else now)",
    }
    imp = sub.add_parser("import", help=helps["import"]).add_subparsers(
        dest="import_command", required=True, parser_class=_Parser
    )
    p = imp.add_parser("tracks", help=helps["tracks"])
    p.add_argument("file", type=_existing_file)
    p.add_argument("--net", required=True, choices=nets, help=helps["net"])
    p.add_argument("--takeover", required=True, type=float, help=helps["takeover"])
    p.add_argument("--out", required=True, type=output_file, help="output .mcap case")
    p.add_argument("--vehicle", default="imported", help="the case's vehicle id (default: imported)")
    p.add_argument("--case-id", default=None, help="default: imp-<sha256 of the file>")
    p.add_argument("--created-at", default=None, help=helps["created_at"])
    p.set_defaults(func=cmd_import_tracks)
    p = imp.add_parser(
        "dcarl", help="a DCARL field-test folder (automode.txt, traffic.txt, surrounding_obj.txt)"
    )
    p.add_argument("dir", type=_existing_dir)
    p.add_argument("--out", required=True, type=output_file, help="output .mcap case")
    p.add_argument("--vehicle", default="dcarl", help="the case's vehicle id (default: dcarl)")
    p.add_argument("--case-id", default=None, help="default: dcarl-<folder>-<takeover second>")
    p.set_defaults(func=cmd_import_dcarl)


def cmd_case_validate(args: argparse.Namespace) -> int:
    from drarl_sumo.errors import CaseFormatError

    try:
        case, version = _read_versioned(args)
    except CaseFormatError as err:
        if not args.json:
            raise
        _print_json({"file": str(args.file), "valid": False, "error": _one_line(str(err))})
        return EXIT_BAD_INPUT
    if args.json:
        _print_json(
            {
                "file": str(args.file),
                "valid": True,
                "schema_version": version,
                "case_id": case.case_id,
                "net": case.net,
                "frames": case.num_frames,
                "objects": case.objects.num_objects,
            }
        )
        return 0
    print(
        f"{args.file}: valid {version} case {case.case_id!r} on {case.net}, "
        f"{case.num_frames} frames, {case.objects.num_objects} objects"
    )
    return 0


def cmd_case_convert(args: argparse.Namespace) -> int:
    from drarl_sumo.mcap_io import write_case

    case, version = _read_versioned(args)
    out = write_case(case, args.out, limits=_limits(args), version=args.format)
    before = Path(args.file).stat().st_size
    print(f"wrote {out}: {args.format} (was {version}), {out.stat().st_size} bytes (was {before})")
    return 0


def _label_title(case_id: str, label: CaseLabel) -> str:
    """Panel / plot title naming the case, its family and its ground-truth reason objects."""
    reasons = ", ".join(r.id for r in label.reason_objects) or "no reason objects (casual / non-policy)"
    return f"{label.family}: {case_id}\n{reasons}"


def cmd_case_plot(args: argparse.Namespace) -> int:
    from drarl_sumo.errors import CaseFormatError
    from drarl_sumo.mcap_io import read_case
    from drarl_sumo.scenarios.labels import label_for, read_labels
    from drarl_sumo.viz import plot_case

    case = read_case(args.file, limits=_limits(args))
    if args.labels is None:
        out = plot_case(case, args.output)
    else:
        label = label_for(read_labels(args.labels), case.case_id)
        if label is None:
            raise CaseFormatError(f"case {case.case_id!r} of {args.file} has no label in {args.labels}")
        out = plot_case(
            case, args.output, highlight=label.highlight(), title=_label_title(case.case_id, label)
        )
    print(f"wrote {out}")
    return 0


def cmd_gallery(args: argparse.Namespace) -> int:
    from drarl_sumo.errors import CaseFormatError, ConfigError
    from drarl_sumo.mcap_io import read_case
    from drarl_sumo.scenarios.labels import LABELS_FILE, read_labels
    from drarl_sumo.viz import plot_gallery

    folder = Path(args.dir)
    if not folder.is_dir():
        raise ConfigError(f"not a folder: {folder}")
    labels = read_labels(folder / LABELS_FILE)
    chosen = [lab for lab in labels if args.family is None or lab.family == args.family]
    if not chosen:
        families = ", ".join(sorted({lab.family for lab in labels})) or "none"
        what = f"of family {args.family!r} " if args.family is not None else ""
        raise ConfigError(f"no cases {what}in {folder / LABELS_FILE} (families: {families})")
    entries = []
    for label in chosen[: args.max]:
        case = read_case(folder / label.file, limits=_limits(args))
        if case.case_id != label.case_id:
            raise CaseFormatError(
                f"{folder / label.file}: holds case {case.case_id!r}, its label says {label.case_id!r}"
            )
        entries.append((case, label.highlight(), _label_title(case.case_id, label)))
    out = plot_gallery(entries, args.output, cols=args.cols)
    print(f"wrote {out}: {len(entries)} of {len(chosen)} cases")
    return 0


def cmd_sim_replay(args: argparse.Namespace) -> int:
    from drarl_sumo.mcap_io import read_case
    from drarl_sumo.sim.replay import replay_case

    case = read_case(args.file, limits=_limits(args))
    release: dict[str, int] = {}
    for item in args.release or []:
        oid, _, frame = item.rpartition("@")
        if not oid or not frame.isdigit():
            raise ConfigError(f"--release expects ID@FRAME, got {item!r}")
        if oid not in case.objects.ids:
            raise ConfigError(f"--release: object {oid!r} is not in case {case.case_id!r}")
        if int(frame) >= case.num_frames:
            raise ConfigError(f"--release: frame {frame} is past the last frame {case.num_frames - 1}")
        release[oid] = int(frame)
    result = replay_case(case, seed=args.seed, backend=args.backend, release_at=release)
    if args.json:
        _print_json(result.to_json())
        return 0
    print(
        f"replayed {case.case_id}: {result.frames} frames, {result.objects} objects, "
        f"max position error {result.max_position_error_m:.2e} m "
        f"(ego {result.ego_max_position_error_m:.2e} m), "
        f"{result.steps_per_s:.0f} steps/s, {len(result.collisions)} collisions, "
        f"{len(result.teleports)} teleports"
    )
    return 0


def cmd_nets_build(args: argparse.Namespace) -> int:
    from drarl_sumo.nets import known_nets, net_sha256
    from drarl_sumo.sim.netbuild import build_nets

    names = args.names or None
    for name in names or ():
        if name not in known_nets():
            raise ConfigError(f"unknown net {name!r}; known nets: {', '.join(known_nets())}")
    out_dir = Path(args.out) if args.out else None
    for path in build_nets(names, out_dir):
        print(f"built {path}  sha256 {net_sha256(path)[:16]}")
    return 0


def cmd_nets_list(args: argparse.Namespace) -> int:
    from drarl_sumo.nets import get_net, known_nets
    from drarl_sumo.sim.netbuild import get_layout

    rows = []
    for name in known_nets():
        layout = get_layout(name)
        net = get_net(name)
        rows.append(
            {
                "name": name,
                "sha256": net.sha256,
                "net_file": str(net.net_file),
                "ego_routes": {k: list(v) for k, v in layout.ego_routes.items()},
            }
        )
    if args.json:
        _print_json(rows)
        return 0
    for row in rows:
        routes = ", ".join(f"{k}={'>'.join(v)}" for k, v in row["ego_routes"].items())
        print(f"{row['name']}  sha256 {row['sha256'][:16]}  ego routes: {routes}")
    return 0


def cmd_pretrain(args: argparse.Namespace) -> int:
    from drarl_sumo.nets import known_nets
    from drarl_sumo.rl.sac import SACConfig
    from drarl_sumo.rl.sac import main as sac_main

    nets = known_nets() if args.net == "all" else (args.net,)
    for net in nets:
        out = Path(args.out) / net if args.net == "all" else Path(args.out)
        overrides = {"ego_routes": args.routes.split(",")} if args.routes else {}
        cfg = SACConfig(
            net=net,
            frames=args.frames,
            seed=args.seed,
            out=str(out),
            num_envs=args.envs,
            env_overrides=overrides,
            residual_l2=args.residual_l2,
        )
        sac_main(cfg, resume=args.resume, progress=not args.quiet)
        print(f"pretrained {net}: {out / 'policy.pt'} (metrics {out / 'metrics.jsonl'})")
    return 0


def cmd_evaluate_policy(args: argparse.Namespace) -> int:
    from drarl_sumo.rl.evaluate import evaluate_policy
    from drarl_sumo.rl.policy import load_policy

    if (args.net is None) == (args.suite is None):
        raise ConfigError("give exactly one of --net NET (random traffic) or --suite DIR (generated cases)")
    if args.suite is not None:
        return _evaluate_suite(args)
    policy = load_policy(args.policy, args.net)
    result = evaluate_policy(
        policy, args.net, args.episodes, args.seed, env_overrides=policy.env_overrides, progress=not args.json
    )
    if args.json:
        _print_json(result)
        return 0
    print(
        f"{args.policy} on {args.net}: {result['episodes']} episodes (seed {args.seed}), "
        f"mean reward {result['mean_reward']:.3f}, pass {result['pass_rate']:.1%}, "
        f"collision {result['collision_rate']:.1%}, stuck {result['stuck_rate']:.1%}, "
        f"timeout {result['timeout_rate']:.1%}"
    )
    for route, r in result["per_route"].items():
        print(
            f"  route {route}: {r['episodes']} episodes, pass {r['pass_rate']:.1%}, "
            f"collision {r['collision_rate']:.1%}, stuck {r['stuck_rate']:.1%}"
        )
    return 0


def _evaluate_suite(args: argparse.Namespace) -> int:
    from drarl_sumo.scenarios.generate import evaluate_suite

    result = evaluate_suite(args.policy, args.suite, progress=not args.json)
    if args.json:
        _print_json(result)
        return 0
    print(
        f"{args.policy} on suite {args.suite}: {result['episodes']} cases, "
        f"mean reward {result['mean_reward']:.3f}, pass {result['pass_rate']:.1%}, "
        f"collision {result['collision_rate']:.1%}, stuck {result['stuck_rate']:.1%}, "
        f"timeout {result['timeout_rate']:.1%}, would-be takeovers {result['takeover_rate']:.1%}, "
        f"failures (collision or takeover) {result['failure_rate']:.1%}"
    )
    return 0


def cmd_generate(args: argparse.Namespace) -> int:
    from drarl_sumo.scenarios.generate import PAPER_SIZES, generate

    n = args.n if args.n is not None else PAPER_SIZES.get(args.family, 100)
    report = generate(
        args.family,
        n,
        args.seed,
        args.out,
        policy=args.policy,
        progress=not args.quiet,
        force=args.force,
        driver=args.driver,
    )
    r = report.to_json()
    print(
        f"wrote {r['accepted']} {args.family} case{'' if r['accepted'] == 1 else 's'} to {args.out} "
        f"({r['attempts']} scenario draws, acceptance {r['acceptance_rate']:.0%})"
    )
    return 0


def cmd_history(args: argparse.Namespace) -> int:
    from drarl_sumo.history import HistoryReader
    from drarl_sumo.rl.evaluate import evaluate_policy
    from drarl_sumo.rl.policy import load_policy

    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"--out {out} is not empty: the history is regenerated into a fresh folder")
    policy = load_policy(args.policy, args.net)
    result = evaluate_policy(
        policy,
        args.net,
        args.episodes,
        args.seed,
        env_overrides=policy.env_overrides,
        progress=not args.quiet,
        history_dir=out,
    )
    summary = HistoryReader(out).summary()
    print(
        f"history of {args.policy} on {args.net}: {summary['episodes']} episodes, "
        f"{summary['frames']} frames, "
        f"{summary['objects']} object tracks, {summary['bytes'] / 2**20:.1f} MiB in {out} "
        f"(pass {result['pass_rate']:.1%}, collision {result['collision_rate']:.1%})"
    )
    return 0


# ----------------------------------------------------------------------------- parser
def _add_policy_parsers(sub: argparse._SubParsersAction, nets: tuple[str, ...]) -> None:
    """``pretrain`` and ``evaluate-policy``."""
    p = sub.add_parser("pretrain", help="pretrain the SAC driving policy in random traffic (TorchRL)")
    p.add_argument("--net", required=True, choices=(*nets, "all"))
    p.add_argument("--frames", type=_positive_int, default=100_000, help="env frames (decisions) per net")
    p.add_argument("--seed", type=_nonneg_int, default=0)
    p.add_argument(
        "--out", required=True, type=output_dir, help="output folder (one sub-folder per net with --net all)"
    )
    p.add_argument("--envs", type=_positive_int, default=1, help="SUMO worker processes")
    p.add_argument(
        "--routes", default=None, help="comma-separated ego routes to train on (default: all of the net)"
    )
    p.add_argument(
        "--residual-l2",
        type=float,
        default=10.0,
        help="penalty on the actor's correction of its IDM prior (default 10)",
    )
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_pretrain)

    p = sub.add_parser("evaluate-policy", help="closed-loop pass / collision / stuck rates of a policy")
    p.add_argument(
        "--policy", required=True, help="'original' (the shipped policy) or a policy.pt / run folder"
    )
    p.add_argument("--net", choices=nets, help="random traffic on this net")
    p.add_argument("--suite", type=_existing_dir, help="re-run every case of a `drarl generate` folder")
    p.add_argument("--episodes", type=_positive_int, default=100)
    p.add_argument("--seed", type=_nonneg_int, default=777)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_evaluate_policy)

    from drarl_sumo.scenarios.spec import family_names

    p = sub.add_parser("generate", help="generate disengagement cases of a scenario family (+ labels.jsonl)")
    p.add_argument("family", choices=family_names())
    p.add_argument("--n", type=_positive_int, default=None, help="cases (default: the paper's size)")
    p.add_argument("--seed", type=_nonneg_int, default=0)
    p.add_argument("--out", required=True, type=output_dir, help="output folder")
    p.add_argument("--policy", default="original", help="the ego: 'original' or a policy.pt / run folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true", help="replace the dataset in a non-empty --out")
    p.add_argument(
        "--driver",
        choices=("instant", "human"),
        default=None,
        help="the safety driver: instant (the family's default) or human (a perception-reaction time)",
    )
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser(
        "history", help="regenerate the policy's history (data D) by rolling it out in random traffic"
    )
    p.add_argument("--policy", required=True, help="'original' or a policy.pt / run folder")
    p.add_argument("--net", required=True, choices=nets)
    p.add_argument("--episodes", type=_positive_int, default=200)
    p.add_argument("--seed", type=_nonneg_int, default=0)
    p.add_argument("--out", required=True, type=output_dir, help="empty output folder")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_history)


def _add_gallery_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gallery", help="one PNG grid of bird's-eye plots of the labelled cases of a folder")
    p.add_argument("dir", help="folder holding labels.jsonl (case paths are relative to it)")
    p.add_argument("-o", "--output", required=True, type=output_file, help="output .png")
    p.add_argument("--family", default=None, help="only the cases of this family")
    p.add_argument("--max", type=_positive_int, default=12, help="at most this many cases (default 12)")
    p.add_argument("--cols", type=_positive_int, default=4, help="panels per row (default 4)")
    _add_limit_args(p)
    p.set_defaults(func=cmd_gallery)


def _add_case_parsers(sub: argparse._SubParsersAction) -> argparse._SubParsersAction:
    """``drarl case show|validate|plot``; returns the ``case`` subcommands (more are added)."""
    from drarl_sumo.cases import SCHEMA_VERSION, SCHEMA_VERSIONS

    case = sub.add_parser("case", help="inspect case files").add_subparsers(
        dest="case_command", required=True, parser_class=_Parser
    )
    p = case.add_parser("show", help="print a case's summary")
    p.add_argument("file", type=_existing_file)
    p.add_argument("--json", action="store_true")
    _add_limit_args(p)
    p.set_defaults(func=cmd_case_show)
    p = case.add_parser("validate", help="exit 0 if a case file is valid, else exit 2 with the problem")
    p.add_argument("file", type=_existing_file)
    p.add_argument("--json", action="store_true", help="one JSON object: valid, and the error or the summary")
    _add_limit_args(p)
    p.set_defaults(func=cmd_case_validate)
    p = case.add_parser("plot", help="bird's-eye PNG of a case")
    p.add_argument("file", type=_existing_file)
    p.add_argument("-o", "--output", required=True, type=output_file, help="output .png")
    p.add_argument(
        "--labels",
        type=_existing_file,
        default=None,
        help="labels.jsonl: highlight the case's ground-truth reason objects",
    )
    _add_limit_args(p)
    p.set_defaults(func=cmd_case_plot)
    p = case.add_parser("export", help="a copy of a case for other tools (Foxglove: a 3D scene)")
    p.add_argument("file", type=_existing_file)
    p.add_argument(
        "--foxglove",
        required=True,
        type=output_file,
        metavar="OUT.mcap",
        help="the case with foxglove.SceneUpdate / FrameTransform topics, on its real clock",
    )
    p.add_argument(
        "--reasons",
        type=_existing_file,
        default=None,
        help="`drarl reason --json` output: highlight the reason",
    )
    p.add_argument(
        "--png", type=output_file, default=None, help="also draw the export's scene at the takeover"
    )
    _add_limit_args(p)
    p.set_defaults(func=cmd_case_export)
    p = case.add_parser("convert", help="the case again in another format version (e.g. for an old reader)")
    p.add_argument("file", type=_existing_file)
    p.add_argument("--out", required=True, type=output_file, help="output .mcap case")
    p.add_argument(
        "--format",
        choices=SCHEMA_VERSIONS,
        default=SCHEMA_VERSION,
        help=f"the version to write (default {SCHEMA_VERSION}, what every command writes)",
    )
    _add_limit_args(p)
    p.set_defaults(func=cmd_case_convert)
    return case


def build_parser() -> argparse.ArgumentParser:
    """The ``drarl`` argument parser."""
    from drarl_sumo import __version__
    from drarl_sumo.nets import known_nets

    nets = known_nets()
    parser = _Parser(prog="drarl", description="DRARL on SUMO: disengagement cases, reasons, retraining.")
    parser.add_argument("--version", action="version", version=f"drarl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("record", help="record a case of random SUMO traffic around a lane-following ego")
    p.add_argument("--net", required=True, choices=nets)
    p.add_argument("--seconds", type=_seconds, default=20.0, help="recording length [s] (default 20)")
    p.add_argument("--seed", type=_nonneg_int, default=0)
    p.add_argument("--route", default=None, help="named ego route of the net (default: the first)")
    p.add_argument("--out", required=True, type=output_file, help="output .mcap file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_record)

    case = _add_case_parsers(sub)
    _add_gallery_parser(sub)

    sim = sub.add_parser("sim", help="run cases in SUMO").add_subparsers(
        dest="sim_command", required=True, parser_class=_Parser
    )
    p = sim.add_parser("replay", help="replay a case in SUMO and measure the position error")
    p.add_argument("file", type=_existing_file)
    p.add_argument("--json", action="store_true")
    p.add_argument("--seed", type=_nonneg_int, default=0)
    p.add_argument("--backend", choices=("libsumo", "traci"), default="libsumo")
    p.add_argument(
        "--release",
        action="append",
        metavar="ID@FRAME",
        help="hand an object to SUMO's models from a frame on (repeatable)",
    )
    _add_limit_args(p)
    p.set_defaults(func=cmd_sim_replay)

    _add_policy_parsers(sub, nets)
    _add_import_parsers(sub, nets)
    from drarl_sumo import cli_jobs, cli_reasoning, cli_retrain, cli_service

    for module in (cli_reasoning, cli_service, cli_retrain, cli_jobs):
        module.add_parsers(sub)
    cli_service.add_case_retry(case)  # `drarl case retry` asks the service

    nets_p = sub.add_parser("nets", help="the shipped SUMO networks").add_subparsers(
        dest="nets_command", required=True, parser_class=_Parser
    )
    p = nets_p.add_parser("build", help="rebuild the .net.xml files from their plain-XML sources")
    p.add_argument("names", nargs="*", help="nets to build (default: all)")
    p.add_argument("--out", default=None, type=output_dir, help="write into this folder instead of in place")
    p.set_defaults(func=cmd_nets_build)
    p = nets_p.add_parser("list", help="list the shipped nets")
    p.add_argument("--json", action="store_true", help="one JSON array of the nets")
    p.set_defaults(func=cmd_nets_list)
    return parser


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``drarl``; returns the exit status."""
    try:
        args = build_parser().parse_args(argv)
        func: Callable[[argparse.Namespace], int] = args.func
        return func(args)
    except DrarlError as err:
        print(f"drarl: error: {_one_line(str(err))}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BrokenPipeError:  # `drarl ... | head`: the reader left; stop quietly, like other tools
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # Python's flush at exit would fail again
        return 141
    except OSError as err:
        where = f": {err.filename}" if err.filename else ""
        print(f"drarl: error: {_one_line(f'{err.strerror or err}{where}')}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("drarl: interrupted", file=sys.stderr)
        return 130
    except Exception as err:
        if os.environ.get("DRARL_DEBUG"):
            traceback.print_exc()
        print(
            f"drarl: internal error: {type(err).__name__}: {_one_line(str(err))} "
            "(set DRARL_DEBUG=1 for the traceback)",
            file=sys.stderr,
        )
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
