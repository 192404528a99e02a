"""The service commands of ``drarl``: ``serve``, ``upload``, ``query reasons|status``.

Part of the CLI layer (hung on :mod:`drarl_sumo.cli` by :func:`add_parsers`). ``serve`` reads
``services/drarl.toml``-style settings (see :func:`serve_config`); the command line overrides
them. Zenoh credentials come from ``DRARL_ZENOH_USER`` / ``DRARL_ZENOH_PASSWORD``, never from
a file in the repository.
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path
from typing import Any

from drarl_sumo.cli_args import existing_file, output_file
from drarl_sumo.errors import ConfigError

#: Default zenoh mode of each ``serve`` role: ``all`` and ``router`` are the router; the others
#: join one as clients.
ROLE_MODES = {
    "all": "router",
    "router": "router",
    "ingest": "client",
    "reasoner": "client",
    "trainer": "client",
}
_SERVE_KEYS = {"role", "data", "max_upload_mb", "lease_s", "allow_no_crc", "validate_workers"}
#: [reasoner] keys of the reasoning subprocess's limits -> WorkerLimits fields
_WORKER_KEYS = {"worker_memory_mb": "memory_mb", "worker_timeout_s": "timeout_s"}
_REASONER_KEYS = {"predictor", "reason", *_WORKER_KEYS}
_ZENOH_KEYS = {"config", "mode", "listen", "connect", "multicast_scouting", "fleet"}
_JOBS_KEYS = {"lease_s", "retrain_every", "auto", "gate"}
_TRAINER_KEYS = {"workdir", "in_all"}


def _table(data: dict[str, Any], name: str, allowed: set[str], where: str) -> dict[str, Any]:
    table = data.get(name, {})
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: [{name}] must be a table")
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown keys in [{name}]: {unknown} (known: {sorted(allowed)})")
    return table


def _flag(table: dict[str, Any], key: str, given: bool, where: str) -> bool:
    """A true/false setting: on if given on the command line, else the table's (default off)."""
    value = given or table.get(key, False)
    if not isinstance(value, bool):
        raise ConfigError(f"{where}: {key} = {value!r} (must be true or false)")
    return value


def _validate_workers(args: argparse.Namespace, serve: dict[str, Any], where: str) -> int:
    from drarl_sumo.service.server import DEFAULT_VALIDATE_WORKERS

    value = getattr(args, "validate_workers", None)
    if value is None:
        value = serve.get("validate_workers", DEFAULT_VALIDATE_WORKERS)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ConfigError(f"{where}: validate_workers = {value!r} (must be an integer >= 0)")
    return value


def serve_config(args: argparse.Namespace):
    """The :class:`~drarl_sumo.service.server.ServeConfig` of ``drarl serve``'s arguments.

    TOML layout (every key optional)::

        [serve]     role, data, max_upload_mb, lease_s, allow_no_crc, validate_workers
        [zenoh]     config (a zenoh JSON5 file), mode, listen, connect, multicast_scouting,
                    fleet (the fleet registry; only the roles that are the router use it)
        [zenoh.ROLE]  the same keys, for one role (router, ingest, reasoner, all)
        [reasoner]  predictor, worker_memory_mb, worker_timeout_s, and a [reasoner.reason]
                    table of ReasonConfig fields
        [jobs]      lease_s (trainer lease), retrain_every (automatic jobs; 0: off), a
                    [jobs.auto] table (the automatic job's JobSpec fields) and a [jobs.gate]
                    table (GateConfig fields)
        [trainer]   workdir (where jobs run; default: the data folder's ``trainer/``), in_all
                    (whether role ``all`` runs a trainer; default true)

    Without a zenoh config file the router (role ``all`` or ``router``) caps the size of one
    message at the upload limit plus 16 MiB, as the committed configs do: zenoh's own default
    (1 GiB) would let one upload hold a GiB before the size check sees it.

    Relative paths in the file are relative to the folder the command runs in.
    """
    from drarl_sumo.service.bus import DEFAULT_ENDPOINT, BusConfig
    from drarl_sumo.service.server import DEFAULT_LEASE_S, ServeConfig
    from drarl_sumo.service.worker import WorkerLimits

    data: dict[str, Any] = {}
    where = "no config"
    if args.config is not None:
        where = str(args.config)
        try:
            data = tomllib.loads(Path(args.config).read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"--config {args.config}: not TOML ({exc})") from None
        unknown = sorted(set(data) - {"serve", "zenoh", "reasoner", "jobs", "trainer"})
        if unknown:
            raise ConfigError(f"{where}: unknown tables {unknown} (serve, zenoh, reasoner, jobs, trainer)")
    serve = _table(data, "serve", _SERVE_KEYS, where)
    role = args.role or serve.get("role", "all")
    if role not in ROLE_MODES:
        raise ConfigError(f"role = {role!r} (one of {', '.join(ROLE_MODES)})")
    zenoh_all = _table(data, "zenoh", _ZENOH_KEYS | set(ROLE_MODES), where)
    zenoh = {k: v for k, v in zenoh_all.items() if k in _ZENOH_KEYS}
    zenoh.update(_table(zenoh_all, role, _ZENOH_KEYS, f"{where} [zenoh]"))
    given = {"config": args.zenoh_config, "mode": args.mode, "listen": args.listen, "connect": args.connect}
    given["fleet"] = getattr(args, "fleet", None)
    zenoh.update({k: v for k, v in given.items() if v})
    # without a zenoh file: the role's own mode and the embedded endpoint; with one, the file's
    if "config" not in zenoh:
        zenoh.setdefault("mode", ROLE_MODES[role])
        if zenoh["mode"] == "router" and "listen" not in zenoh:
            zenoh["listen"] = [DEFAULT_ENDPOINT]
        if zenoh["mode"] == "client" and "connect" not in zenoh:
            zenoh["connect"] = [DEFAULT_ENDPOINT]
    max_mb = serve.get("max_upload_mb", 64) if args.max_upload_mb is None else args.max_upload_mb
    if not isinstance(max_mb, (int, float)) or isinstance(max_mb, bool) or max_mb <= 0:
        raise ConfigError(f"{where}: max_upload_mb = {max_mb!r} (must be a number > 0)")
    extra = {}
    if "config" not in zenoh and zenoh["mode"] == "router":
        extra["transport/link/rx/max_message_size"] = int(max_mb * 2**20) + 16 * 2**20
    bus = BusConfig(
        config_file=zenoh.get("config"),
        mode=zenoh.get("mode"),
        listen=zenoh.get("listen"),
        connect=zenoh.get("connect"),
        multicast_scouting=bool(zenoh.get("multicast_scouting", False)),
        extra=extra,
        # the router (role all or router) merges the fleet into its ACL; its clients have none
        fleet=Path(zenoh["fleet"]) if zenoh.get("fleet") and ROLE_MODES[role] == "router" else None,
    )
    reasoner = _table(data, "reasoner", _REASONER_KEYS, where)
    trainer = _table(data, "trainer", _TRAINER_KEYS, where)
    return ServeConfig(
        role=role,
        data=Path(args.data or serve.get("data", "data/service")),
        bus=bus,
        max_upload_bytes=int(max_mb * 2**20),
        predictor=args.predictor or reasoner.get("predictor"),
        reason=dict(reasoner.get("reason", {})),
        lease_s=float(serve.get("lease_s", DEFAULT_LEASE_S)),
        allow_no_crc=_flag(serve, "allow_no_crc", args.allow_no_crc, where),
        validate_workers=_validate_workers(args, serve, where),
        worker=WorkerLimits(**{k: reasoner[key] for key, k in _WORKER_KEYS.items() if key in reasoner}),
        jobs=_jobs_config(_table(data, "jobs", _JOBS_KEYS, where), where),
        trainer_dir=Path(
            getattr(args, "trainer_dir", None)
            or trainer.get("workdir")
            or Path(args.data or serve.get("data", "data/service")) / "trainer"
        ),
        trainer_in_all=_flag(trainer, "in_all", False, where) if "in_all" in trainer else True,
    )


def _jobs_config(table: dict[str, Any], where: str) -> dict[str, Any]:
    """The ingest's JobService settings of a [jobs] table (checked now, not at the first job)."""
    from drarl_sumo.service.jobs import GateConfig, JobSpec

    out: dict[str, Any] = {"gate": GateConfig.from_json(table.get("gate"))}
    if "lease_s" in table:
        lease = table["lease_s"]
        if isinstance(lease, bool) or not isinstance(lease, (int, float)) or lease <= 0:
            raise ConfigError(f"{where}: [jobs] lease_s = {lease!r} (must be a number > 0)")
        out["lease_s"] = float(lease)
    every = table.get("retrain_every", 0)
    if isinstance(every, bool) or not isinstance(every, int) or every < 0:
        raise ConfigError(f"{where}: [jobs] retrain_every = {every!r} (an integer >= 0; 0: off)")
    out["retrain_every"] = every
    auto = table.get("auto", {})
    if every:
        try:
            JobSpec.from_json(auto)
        except ConfigError as exc:
            raise ConfigError(f"{where}: [jobs.auto]: {exc}") from None
    out["auto_job"] = dict(auto)
    return out


def cmd_serve(args: argparse.Namespace) -> int:
    from drarl_sumo.service.server import serve

    config = serve_config(args)
    return serve(config, ready=lambda line: print(line, flush=True))


def _client_session(args: argparse.Namespace):
    from drarl_sumo.service.bus import DEFAULT_ENDPOINT, BusConfig

    connect = args.connect or ([] if args.zenoh_config else [DEFAULT_ENDPOINT])
    return BusConfig(
        config_file=args.zenoh_config, mode="client", connect=tuple(connect) if connect else None
    ).open()


def cmd_upload(args: argparse.Namespace) -> int:
    from drarl_sumo.service.client import upload_file

    session = _client_session(args)
    failed = 0
    try:
        for path in args.files:
            result = upload_file(session, path, args.vehicle, timeout=args.timeout)
            failed += result.status == "error"
            if args.json:
                print(json.dumps({"file": str(path), **vars(result)}), flush=True)
            elif result.status == "error":
                print(f"{path}: error: {result.detail}", flush=True)
            elif result.state == "failed":  # stored before, and given up on: say so, and why
                print(f"{path}: {result.status} {result.case_id}, {result.detail}", flush=True)
            else:
                print(f"{path}: {result.status} {result.case_id}", flush=True)
    finally:
        session.close()
    if failed:
        print(f"drarl upload: {failed} of {len(args.files)} uploads failed", file=sys.stderr)
    return 2 if failed else 0


def _reason_row(answer: dict[str, Any]) -> str:
    if "verdict" not in answer:
        return f"{answer.get('case_id', '?'):<28} {answer.get('state', '?')}"
    objects = answer.get("objects") or []
    first = objects[0] if objects else None
    flagged = "-" if first is None else f"{first['id']} ({first['kind']}) b={first['b_time']:.1f}s"
    more = f" +{len(objects) - 1}" if len(objects) > 1 else ""
    return f"{answer['case_id']:<28} {answer['verdict']:<15} {flagged}{more}"


def cmd_query_reasons(args: argparse.Namespace) -> int:
    from drarl_sumo.service import client

    session = _client_session(args)
    try:
        if args.case_id is not None:
            answers = [client.reason(session, args.case_id, args.vehicle)]
        else:
            answers = client.reasons(session, verdict=args.verdict, vehicle=args.vehicle, state=args.state)
    finally:
        session.close()
    if args.json:
        for answer in answers:
            print(json.dumps(answer))
        return 0
    print(f"{'case':<28} {'verdict':<15} flagged object, b")
    for answer in answers:
        print(_reason_row(answer))
    if args.case_id is None:
        print(f"({len(answers)} cases)")
    return 0


def cmd_case_retry(args: argparse.Namespace) -> int:
    from drarl_sumo.service import client

    session = _client_session(args)
    try:
        answer = client.retry(session, args.case_id, args.vehicle)
    finally:
        session.close()
    print(f"{answer['vehicle_id']}/{answer['case_id']}: queued again (retry {answer['retries']})")
    return 0


def add_case_retry(case_sub: argparse._SubParsersAction) -> None:
    """``drarl case retry``, hung on the ``case`` group of :mod:`drarl_sumo.cli`."""
    p = case_sub.add_parser("retry", help="queue a failed case of the service again (operator)")
    p.add_argument("case_id")
    p.add_argument("--vehicle", default=None, help="its vehicle (needed if several have the id)")
    _add_client_args(p)
    p.set_defaults(func=cmd_case_retry)


def cmd_query_status(args: argparse.Namespace) -> int:
    from drarl_sumo.service import client

    session = _client_session(args)
    try:
        answer = client.status(session)
    finally:
        session.close()
    print(json.dumps(answer, indent=None if args.json else 2))
    return 0


_RESTART_NOTE = (
    "restart the router to apply it (systemd: systemctl restart drarl-router; compose: drarl fleet "
    "render --zenoh-config services/zenoh/router.json5 -o /etc/drarl/router.json5, then docker "
    "compose restart router)"
)


def cmd_fleet_add(args: argparse.Namespace) -> int:
    from drarl_sumo.service import fleet

    passwords = fleet.add_vehicles(
        args.vehicle_ids, registry=args.registry, users_file=args.users, credentials_dir=args.credentials_dir
    )
    for vehicle_id, password in passwords.items():
        if args.credentials_dir is None:
            print(f"DRARL_ZENOH_USER={vehicle_id} DRARL_ZENOH_PASSWORD={password}", flush=True)
        else:
            env_file = Path(args.credentials_dir) / f"{vehicle_id}.env"
            print(f"{vehicle_id}: credentials in {env_file}", flush=True)
    shown = "" if args.credentials_dir else "; each password is shown only here: hand it to its vehicle"
    print(f"drarl fleet: added {len(passwords)} to {args.registry} and {args.users}{shown}", file=sys.stderr)
    print(f"drarl fleet: {_RESTART_NOTE}", file=sys.stderr)
    return 0


def cmd_fleet_remove(args: argparse.Namespace) -> int:
    from drarl_sumo.service import fleet

    fleet.remove_vehicles(args.vehicle_ids, registry=args.registry, users_file=args.users)
    for vehicle_id in args.vehicle_ids:
        print(f"{vehicle_id}: removed", flush=True)
    print(f"drarl fleet: {_RESTART_NOTE}", file=sys.stderr)
    return 0


def cmd_fleet_list(args: argparse.Namespace) -> int:
    from drarl_sumo.service import fleet

    vehicles = fleet.load_registry(args.registry)
    if args.json:
        print(json.dumps({"vehicles": vehicles}))
    else:
        for vehicle_id in vehicles:
            print(vehicle_id)
    return 0


def cmd_fleet_render(args: argparse.Namespace) -> int:
    from drarl_sumo.service import fleet

    out = fleet.write_rendered(args.output, fleet.render(args.zenoh_config, args.registry))
    print(f"{out}: {args.zenoh_config} with the fleet of {args.registry}; restart the router", flush=True)
    return 0


def _add_fleet_parsers(fleet_p: argparse.ArgumentParser) -> None:
    """``drarl fleet add|remove|list|render`` (:mod:`drarl_sumo.service.fleet`)."""
    from drarl_sumo.cli import _Parser
    from drarl_sumo.service.fleet import DEFAULT_REGISTRY, DEFAULT_USERS

    f = fleet_p.add_subparsers(dest="fleet_command", required=True, parser_class=_Parser)
    registry_help = f"fleet registry (default {DEFAULT_REGISTRY})"
    users_help = f"the router's zenoh users file (default {DEFAULT_USERS})"
    p = f.add_parser("add", help="new vehicles: a password each, and upload rights under their own ids")
    p.add_argument("vehicle_ids", nargs="+", metavar="VEHICLE_ID", help="= the vehicle's zenoh username")
    p.add_argument("--registry", type=Path, default=DEFAULT_REGISTRY, help=registry_help)
    p.add_argument("--users", type=Path, default=DEFAULT_USERS, help=users_help)
    p.add_argument(
        "--credentials-dir",
        type=Path,
        default=None,
        help="write DIR/VEHICLE_ID.env (mode 0600) instead of printing the passwords",
    )
    p.set_defaults(func=cmd_fleet_add)
    p = f.add_parser("remove", help="revoke vehicles (registry entry and users-file line)")
    p.add_argument("vehicle_ids", nargs="+", metavar="VEHICLE_ID")
    p.add_argument("--registry", type=Path, default=DEFAULT_REGISTRY, help=registry_help)
    p.add_argument("--users", type=Path, default=DEFAULT_USERS, help=users_help)
    p.set_defaults(func=cmd_fleet_remove)
    p = f.add_parser("list", help="the vehicles of the registry")
    p.add_argument("--registry", type=Path, default=DEFAULT_REGISTRY, help=registry_help)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_fleet_list)
    p = f.add_parser("render", help="a zenoh router config with the fleet merged in (for zenohd)")
    p.add_argument("--zenoh-config", type=Path, required=True, help="the template (router.json5)")
    p.add_argument("--registry", type=Path, default=DEFAULT_REGISTRY, help=registry_help)
    p.add_argument("-o", "--output", type=output_file, required=True, help="the rendered JSON5 file")
    p.set_defaults(func=cmd_fleet_render)


def _add_client_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--connect", action="append", default=None, metavar="ENDPOINT", help="zenoh endpoint (repeatable)"
    )
    p.add_argument(
        "--zenoh-config", default=None, help="zenoh JSON5 config (e.g. services/zenoh/fleet.json5)"
    )


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Add ``serve``, ``upload`` and ``query`` to the main parser's subcommands."""
    from drarl_sumo.cli import _Parser
    from drarl_sumo.cli import _positive_int as positive_int

    p = sub.add_parser("serve", help="run the service (router, ingest, reasoner, trainer) until SIGTERM")
    p.add_argument("--config", default=None, help="service TOML (e.g. services/drarl.toml)")
    p.add_argument("--role", default=None, choices=sorted(ROLE_MODES), help="default: all (embedded)")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT", help="repeatable")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT", help="repeatable")
    p.add_argument("--zenoh-config", default=None, help="zenoh JSON5 config of this role")
    p.add_argument("--mode", default=None, choices=("router", "peer", "client"), help="zenoh mode override")
    p.add_argument("--data", default=None, help="case store folder (default data/service)")
    p.add_argument("--predictor", default=None, help="reasoner predictor (default: the shipped one)")
    p.add_argument(
        "--trainer-dir", default=None, help="where the trainer runs its jobs (default DATA/trainer)"
    )
    p.add_argument("--max-upload-mb", type=positive_int, default=None, help="upload size limit (default 64)")
    p.add_argument(
        "--allow-no-crc", action="store_true", help="accept uploads written without MCAP data/chunk CRCs"
    )
    p.add_argument(
        "--validate-workers",
        type=int,
        default=None,
        help="processes validating uploads (default 2; 0: in the ingest process)",
    )
    p.add_argument(
        "--fleet", default=None, help="fleet registry merged into the router's ACL (default: [zenoh] fleet)"
    )
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("upload", help="upload case files to the service (the fleet client)")
    p.add_argument(
        "files", nargs="+", type=existing_file, help="case .mcap files (checked before connecting)"
    )
    p.add_argument("--vehicle", default=None, help="vehicle id (default: each case's own)")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for each reply")
    p.add_argument("--json", action="store_true", help="one JSON line per file")
    _add_client_args(p)
    p.set_defaults(func=cmd_upload)

    q = sub.add_parser("query", help="ask the service").add_subparsers(
        dest="query_command", required=True, parser_class=_Parser
    )
    p = q.add_parser("reasons", help="reason results (one case, or all, filtered)")
    p.add_argument("case_id", nargs="?", default=None)
    p.add_argument("--verdict", default=None, choices=("policy_failure", "casual"))
    p.add_argument("--vehicle", default=None, help="only this vehicle's cases (or: the case's vehicle)")
    p.add_argument("--state", default=None, help="reasoned (default), pending, failed or all")
    p.add_argument("--json", action="store_true", help="one JSON line per case")
    _add_client_args(p)
    p.set_defaults(func=cmd_query_reasons)
    p = q.add_parser("status", help="counts by state, queue length, versions, uptime, roles")
    p.add_argument("--json", action="store_true")
    _add_client_args(p)
    p.set_defaults(func=cmd_query_status)

    _add_fleet_parsers(sub.add_parser("fleet", help="the vehicles allowed to upload (ACL, users file)"))
