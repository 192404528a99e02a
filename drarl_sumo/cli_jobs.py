"""``drarl job submit|status|show|list|publish`` and ``drarl policy list|fetch``: the service's
retrain jobs and policy versions, from any machine that reaches the router.

Part of the CLI layer (hung on :mod:`drarl_sumo.cli` by :func:`add_parsers`); every command
talks to a running ``drarl serve`` over zenoh (:mod:`drarl_sumo.service.client`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from drarl_sumo.cli_args import output_dir
from drarl_sumo.errors import ConfigError


def _session(args: argparse.Namespace):
    from drarl_sumo.cli_service import _client_session

    return _client_session(args)


def gate_table(gate: dict[str, Any] | None) -> str:
    """The gate's lines as a text table (what ``drarl job show`` and ``make run`` print)."""
    from drarl_sumo.service.jobs import show_rate

    if not gate or not gate.get("lines"):
        return "gate: not run"
    rows = [f"{'gate line':<72} {'candidate':>10} {'parent':>8}  ok"]
    for ln in gate["lines"]:
        rows.append(
            f"{ln['line']:<72} {show_rate(ln['candidate']):>10} {show_rate(ln['parent']):>8}  "
            f"{'yes' if ln['ok'] else 'NO'}"
        )
        if "lower_bound" in ln:
            rows.append(
                f"{'':<4}gain {ln['gain']:+.1%}, lower bound {ln['lower_bound']:+.1%} "
                f"over {ln['episodes']} paired episodes"
            )
    verdict = "passed" if gate.get("passed") else "failed: " + "; ".join(gate.get("failing", []))
    rows.append(f"gate {verdict}")
    return "\n".join(rows)


def _job_line(job: dict[str, Any]) -> str:
    spec = job["spec"]
    return (
        f"{job['job_id']:<30} {job['state']:<10} {job['net']:<14} {spec['method']:<13} "
        f"{job['frames_done']:>6}/{job['frames_total']:<6} from {job['base_version']:<18} "
        f"-> {job.get('candidate_version') or '-'}"
    )


def _spec_of(args: argparse.Namespace) -> dict[str, Any]:
    from drarl_sumo.cli_retrain import settings
    from drarl_sumo.service.jobs import JobSpec

    spec: dict[str, Any] = {
        "method": args.method,
        "frames": args.frames,
        "seed": args.seed,
        "limit": args.limit,
    }
    for name in ("net", "vehicle", "since", "base_version"):
        value = getattr(args, name)
        if value is not None:
            spec[name] = value
    if args.verdict:
        spec["verdict"] = args.verdict
    if args.set:
        spec["retrain"] = settings(args.set)
    JobSpec.from_json(spec)  # a bad job is named here, before any zenoh session opens
    return spec


def cmd_job_submit(args: argparse.Namespace) -> int:
    from drarl_sumo.service import client

    spec = _spec_of(args)
    session = _session(args)
    try:
        job = client.submit_job(session, spec)
        print(  # with --json on stderr: stdout is the job's JSON alone
            f"{job['job_id']}: queued ({len(job['cases'])} training cases, {len(job['heldout'])} held out, "
            f"from {job['base_version']})",
            file=sys.stderr if args.json else sys.stdout,
            flush=True,
        )
        if args.wait:
            bar = None
            if not args.json:
                from tqdm import tqdm

                bar = tqdm(total=job["frames_total"], unit="frame", desc=job["job_id"])

            def show(j: dict[str, Any]) -> None:
                if bar is not None:
                    bar.n = j["frames_done"]
                    bar.set_postfix(state=j["state"])
                    bar.refresh()

            job = client.wait_for_job(session, job["job_id"], timeout=args.timeout, on_change=show)
            if bar is not None:
                bar.close()
    finally:
        session.close()
    if args.json:
        print(json.dumps(job))
    elif args.wait:
        print(_job_line(job))
        print(gate_table(job.get("gate")))
    return 0 if not args.wait or job["state"] in ("published", "rejected") else 1


def cmd_job_show(args: argparse.Namespace) -> int:
    from drarl_sumo.service import client

    session = _session(args)
    try:
        job = client.job(session, args.job_id)
    finally:
        session.close()
    if args.json:
        print(json.dumps(job))
        return 0
    print(_job_line(job))
    if args.command_name == "show":
        print("training cases: " + ", ".join(f"{c['vehicle_id']}/{c['case_id']}" for c in job["cases"]))
        print(
            "held-out cases: "
            + (", ".join(f"{c['vehicle_id']}/{c['case_id']}" for c in job["heldout"]) or "none")
        )
        if job.get("error"):
            print(f"error: {job['error']}")
        print(gate_table(job.get("gate")))
    return 0


def cmd_job_list(args: argparse.Namespace) -> int:
    from drarl_sumo.service import client

    session = _session(args)
    try:
        found = client.jobs(session, state=args.state)
    finally:
        session.close()
    for job in found:
        print(json.dumps(job) if args.json else _job_line(job))
    if not args.json:
        print(f"({len(found)} jobs)")
    return 0


def cmd_job_publish(args: argparse.Namespace) -> int:
    from drarl_sumo.service import client

    session = _session(args)
    try:
        rec = client.publish(session, args.version, force=args.force, note=args.note)
    finally:
        session.close()
    print(
        json.dumps(rec)
        if args.json
        else f"{rec['version']}: published{' (gate overridden)' if rec['forced'] else ''}"
    )
    return 0


def _policy_line(p: dict[str, Any]) -> str:
    gate = p.get("gate") or {}
    why = "; ".join(gate.get("failing", [])) if p["state"] == "rejected" else ""
    return (
        f"{p['version']:<22} {p['state']:<10} {p['method']:<13} parent {p.get('parent') or '-':<20} "
        f"job {p.get('job_id') or '-':<30}{' forced' if p['forced'] else ''}{'  ' + why if why else ''}"
    )


def cmd_policy_list(args: argparse.Namespace) -> int:
    from drarl_sumo.service import client

    session = _session(args)
    try:
        found = client.policies(session, net=args.net, state=args.state)
    finally:
        session.close()
    for p in found:
        print(json.dumps(p) if args.json else _policy_line(p))
    return 0


def cmd_policy_fetch(args: argparse.Namespace) -> int:
    from drarl_sumo.service import client
    from drarl_sumo.service.jobs import unpack_archive

    if args.net is None and args.version is None:
        raise ConfigError("policy fetch: give --net (its current policy) or --version")
    session = _session(args)
    try:
        meta, data = client.fetch_policy(session, net=args.net, version=args.version)
    finally:
        session.close()
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.force:
        raise ConfigError(f"--out {out} is not empty (use --force to write over it)")
    names = unpack_archive(data, out)
    (out / "version.json").write_text(json.dumps(meta, indent=1))
    if args.json:
        print(json.dumps({**meta, "out": str(out), "files": names}))
    else:
        print(f"{meta['version']} ({meta['net']}, {meta['state']}) -> {out}: {', '.join(names)}")
    return 0


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Add ``job`` and ``policy`` to the main parser's subcommands."""
    from drarl_sumo.cli import _nonneg_int as nonneg_int
    from drarl_sumo.cli import _Parser
    from drarl_sumo.cli import _positive_int as positive_int
    from drarl_sumo.cli_service import _add_client_args
    from drarl_sumo.service.jobs import JOB_STATES

    job_p = sub.add_parser("job", help="the service's retrain jobs: submit, follow, list, publish")
    jobs = job_p.add_subparsers(dest="job_command", required=True, parser_class=_Parser)
    p = jobs.add_parser("submit", help="queue a retrain job on the service's stored cases")
    p.add_argument("--net", default=None, help="the net whose policy is retrained (default: the cases')")
    p.add_argument(
        "--verdict", default=None, choices=("policy_failure", "casual"), help="default policy_failure"
    )
    p.add_argument("--vehicle", default=None, help="only this vehicle's cases")
    p.add_argument("--since", type=float, default=None, help="only cases received since this Unix time [s]")
    p.add_argument("--limit", type=positive_int, default=5, help="training cases (default 5)")
    p.add_argument("--method", default="drarl", help="drarl (default), sac-replay, random-reason, frarl:S")
    p.add_argument("--frames", type=positive_int, default=15_000, help="fine-tuning frames (default 15000)")
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument(
        "--base-version", default=None, help="the version to start from (default: the net's current)"
    )
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="a RetrainConfig field (repeatable)"
    )
    p.add_argument(
        "--wait", action="store_true", help="follow the job to its end (a progress bar, then the gate)"
    )
    p.add_argument("--timeout", type=float, default=24 * 3600.0, help="--wait at most this long [s]")
    p.add_argument("--json", action="store_true")
    _add_client_args(p)
    p.set_defaults(func=cmd_job_submit)
    for name, what in (("status", "a job's state and progress"), ("show", "a job: cases, gate, candidate")):
        p = jobs.add_parser(name, help=what)
        p.add_argument("job_id")
        p.add_argument("--json", action="store_true")
        _add_client_args(p)
        p.set_defaults(func=cmd_job_show, command_name=name)
    p = jobs.add_parser("list", help="every job, oldest first")
    p.add_argument("--state", default=None, choices=JOB_STATES)
    p.add_argument("--json", action="store_true")
    _add_client_args(p)
    p.set_defaults(func=cmd_job_list)
    p = jobs.add_parser("publish", help="publish a policy version (operator; --force over a rejecting gate)")
    p.add_argument("version")
    p.add_argument("--force", action="store_true", help="override the gate (recorded with the version)")
    p.add_argument("--note", default=None, help="why (recorded)")
    p.add_argument("--json", action="store_true")
    _add_client_args(p)
    p.set_defaults(func=cmd_job_publish)

    _add_policy_parsers(sub)


def _add_policy_parsers(sub: argparse._SubParsersAction) -> None:
    from drarl_sumo.cli import _Parser
    from drarl_sumo.cli_service import _add_client_args
    from drarl_sumo.service.jobs import POLICY_STATES

    pol_p = sub.add_parser("policy", help="the service's policy versions: list, fetch")
    pols = pol_p.add_subparsers(dest="policy_command", required=True, parser_class=_Parser)
    p = pols.add_parser("list", help="every policy version (state, parent, job, why rejected)")
    p.add_argument("--net", default=None)
    p.add_argument("--state", default=None, choices=POLICY_STATES)
    p.add_argument("--json", action="store_true")
    _add_client_args(p)
    p.set_defaults(func=cmd_policy_list)
    p = pols.add_parser(
        "fetch", help="download a policy (what a vehicle does): the net's current or --version"
    )
    p.add_argument("--net", default=None)
    p.add_argument("--version", default=None)
    p.add_argument("--out", required=True, type=output_dir, help="folder to write the policy into")
    p.add_argument("--force", action="store_true", help="write into a non-empty folder")
    p.add_argument("--json", action="store_true")
    _add_client_args(p)
    p.set_defaults(func=cmd_policy_fetch)
