"""The policy-improvement commands of ``drarl``: ``retrain`` and ``reproduce policy-improvement``.

Part of the CLI layer (hung on the main parser by :func:`add_parsers`); errors follow the main
CLI's rule: a :class:`~drarl_sumo.errors.DrarlError` with one line naming the problem (exit 2).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from drarl_sumo.cli_args import output_dir


def cmd_retrain(args: argparse.Namespace) -> int:
    from drarl_sumo.rl.retrain import RetrainConfig, load_cases, retrain, switch_of

    switch_of(args.method)  # a bad method fails before any case is read
    cfg = RetrainConfig(
        method=args.method,
        frames=args.frames,
        seed=args.seed,
        out=args.out,
        policy=args.policy,
        num_envs=args.envs,
        **settings(args.set),
    )
    if args.policy != "original" and not Path(args.policy).exists():
        raise FileNotFoundError(2, "no such policy file or folder", args.policy)
    cases = load_cases(
        args.cases, args.method, args.reasons, predictor=args.predictor, progress=not args.quiet
    )
    for case_id, why in cases.skipped:
        print(f"skipped case {case_id}: {why}")
    out = retrain(cfg, cases, resume=args.resume, progress=not args.quiet)
    print(
        f"retrained ({args.method}, {len(cases.training)} cases on {cases.net}): {out / 'policy.pt'} "
        f"(metrics {out / 'metrics.jsonl'})"
    )
    return 0


#: RetrainConfig fields the command line sets with its own options (not with --set).
_OWN_OPTIONS = ("method", "frames", "seed", "out", "policy", "num_envs")


def settings(pairs: list[str]) -> dict[str, Any]:
    """``--set KEY=VALUE`` pairs as RetrainConfig fields (VALUE is JSON, else a string).

    Raises:
        ConfigError: no ``=``, an unknown field, or one of the command's own options.
    """
    from drarl_sumo.errors import ConfigError
    from drarl_sumo.rl.retrain import RetrainConfig

    known = set(RetrainConfig.__dataclass_fields__) - set(_OWN_OPTIONS)
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep:
            raise ConfigError(f"--set {pair!r}: expected KEY=VALUE")
        if key not in known:
            raise ConfigError(f"--set {key}: not a retrain setting (known: {', '.join(sorted(known))})")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def cmd_fit_critics(args: argparse.Namespace) -> int:
    from drarl_sumo.rl.sac import fit_critics

    out = fit_critics(
        args.policy,
        args.net,
        frames=args.frames,
        updates=args.updates,
        seed=args.seed,
        out=Path(args.out),
        progress=not args.quiet,
    )
    print(f"critics fitted for {args.policy} on {args.net}: {out}")
    return 0


def cmd_reproduce_policy_improvement(args: argparse.Namespace) -> int:
    from drarl_sumo.experiments.policy_improvement import ExperimentConfig, run_all

    cfg = ExperimentConfig(
        out=args.out,
        families=tuple(args.families),
        seeds=args.seeds,
        first_seed=args.first_seed,
        frames=args.frames,
        datasets=args.datasets,
        traffic_episodes=args.traffic_episodes,
        train_cases=args.train_cases,
        retrain=settings(args.set),
        only=tuple(r for item in args.only for r in item.split(",") if r),
        train=not args.no_train,
    )
    run_all(cfg, progress=not args.quiet)
    print(f"policy improvement: {Path(args.out) / 'table3.md'} (results {Path(args.out) / 'results.json'})")
    if args.ship:
        from drarl_sumo.experiments.policy_improvement import ship_policies

        for fam, seed in ship_policies(cfg, args.ship).items():
            print(f"shipped the median DRARL policy of {fam} (seed {seed}) to {Path(args.ship) / fam}")
    return 0


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Add ``retrain`` and ``fit-critics`` to the main parser's subcommands."""
    from drarl_sumo.cli import _nonneg_int as nonneg_int
    from drarl_sumo.cli import _positive_int as positive_int

    p = sub.add_parser(
        "retrain",
        help="fine-tune a policy with SAC in the imagination env of its cases (DRARL, baselines)",
    )
    p.add_argument("--cases", nargs="+", required=True, help="case files or folders of .mcap cases")
    p.add_argument(
        "--reasons",
        default=None,
        help="a `drarl reason --json` file for the cases (default: reason them with the shipped predictor)",
    )
    p.add_argument(
        "--method",
        required=True,
        help="drarl | sac-replay | random-reason | frarl:SECONDS (released SECONDS before d)",
    )
    p.add_argument(
        "--policy", default="original", help="'original' or a policy.pt / run folder to start from"
    )
    p.add_argument("--frames", type=positive_int, default=15_000, help="env frames (decisions)")
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument("--out", required=True, type=output_dir, help="output folder")
    p.add_argument("--envs", type=positive_int, default=1, help="SUMO worker processes")
    p.add_argument("--predictor", default=None, help="predictor to reason with when --reasons is not given")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a retrain setting (RetrainConfig field, VALUE as JSON), e.g. residual_l2=1.0 or "
        "env='{\"appearance_radius_m\": null}'; recorded in config.json",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_retrain)

    from drarl_sumo.nets import known_nets

    p = sub.add_parser(
        "fit-critics",
        help="fit SAC critics and temperature for a trained actor (so that it can be fine-tuned)",
    )
    p.add_argument("--policy", required=True, help="'original' or a policy.pt / run folder")
    p.add_argument("--net", required=True, choices=known_nets())
    p.add_argument("--frames", type=positive_int, default=20_000, help="transitions of the actor in traffic")
    p.add_argument("--updates", type=positive_int, default=20_000, help="critic and temperature steps")
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument(
        "--out", required=True, type=output_dir, help="output folder (policy.pt with the SAC state)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_fit_critics)

    from drarl_sumo import cli as main_cli
    from drarl_sumo.experiments.policy_improvement import FAMILIES

    rep = sub.add_parser("reproduce", help="re-run one of the paper's experiments").add_subparsers(
        dest="reproduce_command", required=True, parser_class=main_cli._Parser
    )
    p = rep.add_parser(
        "policy-improvement",
        help="Table III and the FRARL figure: retrain on 5 cases per family, test closed loop (resumable)",
    )
    p.add_argument("--families", nargs="+", default=list(FAMILIES), choices=list(FAMILIES))
    p.add_argument("--seeds", type=positive_int, default=3, help="training seeds per Table III method")
    p.add_argument(
        "--first-seed", type=nonneg_int, default=0, help="seeds FIRST .. FIRST+SEEDS-1 (FRARL: FIRST)"
    )
    p.add_argument("--frames", type=positive_int, default=15_000, help="env frames per run")
    p.add_argument("--datasets", default="data/datasets", help="folder of the suites (see README)")
    p.add_argument("--train-cases", type=positive_int, default=5, help="training cases drawn from each suite")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a retrain setting for every run, as for `drarl retrain --set` (e.g. n_step=1 for a "
        "tuning run); recorded in each run's config.json",
    )
    p.add_argument(
        "--traffic-episodes", type=positive_int, default=200, help="normal-traffic episodes per policy"
    )
    p.add_argument(
        "--out", required=True, type=output_dir, help="output folder (a finished part is never redone)"
    )
    p.add_argument(
        "--only",
        action="append",
        default=[],
        metavar="METHOD:SEED[,...]",
        help="train only these runs (e.g. drarl:101,sac-replay:101): a second process can take others",
    )
    p.add_argument(
        "--no-train", action="store_true", help="train nothing: evaluate and report the finished runs"
    )
    p.add_argument(
        "--ship",
        default=None,
        metavar="DIR",
        help="then copy each family's median DRARL run to DIR/<family> (e.g. drarl_sumo/assets/drarl)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_reproduce_policy_improvement)
