"""The fleet: which vehicles may upload, each only under its own id.

A vehicle's zenoh username IS its vehicle id. The router's access control gets, per vehicle
(:func:`acl_entries`), a subject matching that one username, a rule allowing its ``query``
ingress on ``drarl/ingest/{vehicle_id}/*`` and one allowing the ``reply`` egress on the same keys,
and a policy binding them. So a vehicle's credential can upload only under its own id: a query
on another vehicle's key (or a wildcard over vehicles) is dropped by the router and never
reaches the ingest role.

The vehicles are listed in a registry file (JSON, :data:`DEFAULT_REGISTRY`)::

    {"vehicles": ["vehicle-0001", "vehicle-0002"]}

``drarl fleet add`` / ``remove`` keep it and the router's users file (zenoh's ``user:password``
dictionary, :data:`DEFAULT_USERS`) in step; ``drarl serve`` (roles ``router`` and ``all``)
merges the registry into its router's access control at start (:func:`apply_fleet`), and
``drarl fleet render`` writes a router config with the fleet merged in for a router that cannot
run the merge itself (``zenohd`` in docker compose).

Every write is atomic (a temporary file, fsynced, renamed); the users file keeps its owner and
gets mode ``0640`` (the router reads it as group ``drarl``); ``add`` and ``remove`` hold an
exclusive lock on the registry's folder, so two at once cannot lose one's change.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import secrets
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from drarl_sumo.durable import write_text_atomic
from drarl_sumo.errors import CaseFormatError, ConfigError

DEFAULT_REGISTRY = Path("/etc/drarl/fleet.json")
DEFAULT_USERS = Path("/etc/drarl/users.txt")
#: The ACL ids of a vehicle start with this. Vehicle ids cannot hold ``:`` (:func:`check_id`) and
#: the committed subjects, rules and policies have none, so a vehicle's ids never clash with them.
ACL_PREFIX = "vehicle:"
USERS_MODE, REGISTRY_MODE, CREDENTIALS_MODE, RENDERED_MODE = 0o640, 0o644, 0o600, 0o644
_ACL_LISTS = ("subjects", "rules", "policies")


def _vehicle_ids(vehicle_ids: Iterable[str]) -> list[str]:
    """The ids, checked (:func:`check_id`) and without repeats.

    Raises:
        ConfigError: naming the bad or repeated id.
    """
    from drarl_sumo.service.store import check_id  # the service's id rule (imported on use: the
    # CLI builds its parser from this module's defaults on every command)

    out: list[str] = []
    for vehicle_id in vehicle_ids:
        try:
            check_id("vehicle_id", vehicle_id)
        except CaseFormatError as exc:
            raise ConfigError(str(exc)) from None  # it names the id
        if vehicle_id in out:
            raise ConfigError(f"vehicle {vehicle_id!r} is given twice")
        out.append(vehicle_id)
    return out


# ------------------------------------------------------------------------------ the registry


def load_registry(path: Path, *, missing_ok: bool = False) -> list[str]:
    """The vehicle ids of a registry file.

    Args:
        path: the registry (JSON ``{"vehicles": [...]}``).
        missing_ok: a missing file is an empty fleet (``drarl fleet add`` starts one); otherwise
            it is an error (a router must not start without the fleet it was told to load).

    Raises:
        ConfigError: the file is missing (unless ``missing_ok``), not JSON, not of that shape, or
            holds a bad or repeated id (named).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        if missing_ok:
            return []
        raise ConfigError(
            f"fleet registry {path}: no such file (`drarl fleet add VEHICLE_ID --registry {path}` makes it)"
        ) from None
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise ConfigError(f"fleet registry {path}: not JSON ({exc})") from None
    if not isinstance(data, dict) or set(data) != {"vehicles"} or not isinstance(data["vehicles"], list):
        raise ConfigError(f'fleet registry {path}: must be {{"vehicles": [VEHICLE_ID, ...]}}')
    try:
        return _vehicle_ids(data["vehicles"])
    except ConfigError as exc:
        raise ConfigError(f"fleet registry {path}: {exc}") from None


def save_registry(path: Path, vehicle_ids: Iterable[str]) -> Path:
    """Write the registry atomically (ids sorted); an existing file keeps its owner and mode."""
    path = Path(path)
    ids = sorted(_vehicle_ids(vehicle_ids))
    mode, owner = _keep(path, REGISTRY_MODE)
    return write_text_atomic(path, json.dumps({"vehicles": ids}, indent=2) + "\n", mode=mode, owner=owner)


def _keep(path: Path, default_mode: int) -> tuple[int, tuple[int, int] | None]:
    """``(mode, owner)`` of an existing file (so a rewrite changes neither), or the default."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return default_mode, None
    return st.st_mode & 0o7777, (st.st_uid, st.st_gid)


@contextlib.contextmanager
def _locked(registry: Path) -> Iterator[None]:
    """An exclusive lock on the registry's folder (a folder is never replaced, unlike the files)."""
    folder = Path(registry).parent
    if not folder.is_dir():
        raise ConfigError(f"fleet registry {registry}: folder {folder} does not exist")
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


# ------------------------------------------------------------------------------ the users file


def _users_lines(path: Path) -> list[str]:
    """The lines of zenoh's users file (none if it does not exist).

    Raises:
        ConfigError: a non-blank line without ``:``, which zenoh refuses (the file has no
            comment syntax), so no change is written on top of it.
    """
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        return []
    for number, line in enumerate(lines, 1):
        if line.strip() and ":" not in line:
            raise ConfigError(
                f"users file {path}:{number}: not a user:password line (zenoh reads every line "
                "as one: it has no comments)"
            )
    return lines


def _user(line: str) -> str:
    return line.split(":", 1)[0]


def _write_users(path: Path, lines: list[str]) -> None:
    _mode, owner = _keep(Path(path), USERS_MODE)
    text = "".join(f"{line}\n" for line in lines)
    try:
        write_text_atomic(Path(path), text, mode=USERS_MODE, owner=owner)
    except PermissionError as exc:
        raise ConfigError(f"users file {path}: {exc.strerror} (run as its owner, e.g. root)") from None


def users(path: Path) -> list[str]:
    """The usernames of zenoh's users file, in file order."""
    return [_user(line) for line in _users_lines(path) if line.strip()]


# ------------------------------------------------------------------------------ add / remove


def add_vehicles(
    vehicle_ids: Iterable[str],
    *,
    registry: Path = DEFAULT_REGISTRY,
    users_file: Path = DEFAULT_USERS,
    credentials_dir: Path | None = None,
) -> dict[str, str]:
    """Add vehicles: a fresh password each in the users file, and the id in the registry.

    All or nothing: every id is checked before anything is written. The files are written in the
    order that is safe if a step fails: the credential files, the users file (a user without an
    ACL entry may connect but do nothing: default deny), then the registry.

    Args:
        vehicle_ids: the new vehicles (their zenoh usernames).
        registry, users_file: the two files (created if missing; their folders must exist).
        credentials_dir: write ``{dir}/{vehicle_id}.env`` (mode 0600, ``DRARL_ZENOH_USER`` /
            ``DRARL_ZENOH_PASSWORD`` lines, what the vehicle's ``drarl upload`` reads); an existing
            one is never overwritten.

    Returns:
        ``{vehicle_id: password}`` (``secrets.token_urlsafe(32)``: 256 random bits, no ``:``).

    Raises:
        ConfigError: a bad or repeated id, one already in the fleet or already a user of the
            users file (e.g. ``analyst``), a malformed users file, an existing credential file.
    """
    from drarl_sumo.service.bus import PASSWORD_ENV, USER_ENV

    ids = _vehicle_ids(vehicle_ids)
    if not ids:
        raise ConfigError("fleet add: no vehicle ids given")
    registry, users_file = Path(registry), Path(users_file)
    with _locked(registry):
        fleet = load_registry(registry, missing_ok=True)
        lines = _users_lines(users_file)
        taken = {_user(line) for line in lines if line.strip()}
        for vehicle_id in ids:
            if vehicle_id in fleet:
                raise ConfigError(f"vehicle {vehicle_id!r} is already in the fleet ({registry})")
            if vehicle_id in taken:
                raise ConfigError(
                    f"vehicle {vehicle_id!r}: {users_file} already has a user {vehicle_id!r} (another "
                    "subject's user, or a line left by hand: a vehicle needs a username of its own)"
                )
        env_files = {}
        if credentials_dir is not None:
            if not Path(credentials_dir).is_dir():
                raise ConfigError(f"--credentials-dir {credentials_dir}: no such folder")
            env_files = {v: Path(credentials_dir) / f"{v}.env" for v in ids}
            for vehicle_id, env_file in env_files.items():
                if env_file.exists():
                    raise ConfigError(f"vehicle {vehicle_id!r}: {env_file} exists (not overwritten)")
        passwords = {vehicle_id: secrets.token_urlsafe(32) for vehicle_id in ids}
        for vehicle_id, env_file in env_files.items():
            text = f"{USER_ENV}={vehicle_id}\n{PASSWORD_ENV}={passwords[vehicle_id]}\n"
            write_text_atomic(env_file, text, mode=CREDENTIALS_MODE)
        _write_users(users_file, [*lines, *(f"{v}:{passwords[v]}" for v in ids)])
        save_registry(registry, [*fleet, *ids])
    return passwords


def remove_vehicles(
    vehicle_ids: Iterable[str], *, registry: Path = DEFAULT_REGISTRY, users_file: Path = DEFAULT_USERS
) -> None:
    """Remove vehicles from the registry, then their lines from the users file (that order: a
    failure in between leaves a credential with no rights, never rights without a revocation).

    Raises:
        ConfigError: a bad or repeated id, or one that is not in the fleet (nothing is written).
    """
    ids = _vehicle_ids(vehicle_ids)
    if not ids:
        raise ConfigError("fleet remove: no vehicle ids given")
    registry, users_file = Path(registry), Path(users_file)
    with _locked(registry):
        fleet = load_registry(registry)
        missing = [v for v in ids if v not in fleet]
        if missing:
            raise ConfigError(f"vehicle {missing[0]!r} is not in the fleet ({registry})")
        lines = _users_lines(users_file)
        save_registry(registry, [v for v in fleet if v not in ids])
        kept = [line for line in lines if not (line.strip() and _user(line) in ids)]
        if kept != lines:
            _write_users(users_file, kept)


# ------------------------------------------------------------------------------ the ACL


def acl_entries(vehicle_ids: Iterable[str]) -> tuple[list[dict], list[dict], list[dict]]:
    """``(subjects, rules, policies)`` of zenoh's ``access_control`` for these vehicles.

    Per vehicle ``V``: subject ``vehicle:V`` (username ``V``), rules ``vehicle:V:upload-query``
    (``query`` ingress) and ``vehicle:V:upload-reply`` (``reply`` egress), both on
    ``drarl/ingest/V/*`` (exactly the upload keys: one case id chunk), rules
    ``vehicle:V:policy-query`` / ``vehicle:V:policy-reply`` on ``drarl/policies/current/**``
    (a vehicle fetches its net's published policy, nothing else), and policy ``vehicle:V``.

    Raises:
        ConfigError: a bad or repeated id.
    """
    from drarl_sumo.service.bus import PREFIX

    subjects: list[dict] = []
    rules: list[dict] = []
    policies: list[dict] = []
    for vehicle_id in _vehicle_ids(vehicle_ids):
        subject = f"{ACL_PREFIX}{vehicle_id}"
        keys = [f"{PREFIX}/ingest/{vehicle_id}/*"]
        query = {"id": f"{subject}:upload-query", "permission": "allow", "flows": ["ingress"]}
        reply = {"id": f"{subject}:upload-reply", "permission": "allow", "flows": ["egress"]}
        subjects.append({"id": subject, "usernames": [vehicle_id]})
        rules.append({**query, "messages": ["query"], "key_exprs": keys})
        rules.append({**reply, "messages": ["reply"], "key_exprs": keys})
        fetch = [f"{PREFIX}/policies/current/**"]
        pquery = {"id": f"{subject}:policy-query", "permission": "allow", "flows": ["ingress"]}
        preply = {"id": f"{subject}:policy-reply", "permission": "allow", "flows": ["egress"]}
        rules.append({**pquery, "messages": ["query"], "key_exprs": fetch})
        rules.append({**preply, "messages": ["reply"], "key_exprs": fetch})
        policies.append(
            {
                "id": subject,
                "subjects": [subject],
                "rules": [query["id"], reply["id"], pquery["id"], preply["id"]],
            }
        )
    return subjects, rules, policies


def _acl_list(conf, name: str) -> list[dict[str, Any]]:
    try:
        value = json.loads(conf.get_json(f"access_control/{name}"))
    except Exception as exc:  # zenoh raises its own ZError
        raise ConfigError(f"zenoh config: access_control/{name}: {exc}") from None
    return list(value or [])


def acl_enabled(conf) -> bool:
    """Whether a ``zenoh.Config``'s access control is on."""
    return bool(json.loads(conf.get_json("access_control/enabled")))


def apply_fleet(conf, vehicle_ids: Iterable[str]):
    """Append the fleet's :func:`acl_entries` to a ``zenoh.Config``'s access control (in place).

    Returns:
        ``conf``.

    Raises:
        ConfigError: a bad or repeated id; a vehicle id that is already a username of one of the
            config's subjects (a vehicle's username must be its own) or whose ACL ids the config
            already has.
    """
    new = dict(zip(_ACL_LISTS, acl_entries(vehicle_ids), strict=True))
    current = {name: _acl_list(conf, name) for name in _ACL_LISTS}
    owner = {user: s["id"] for s in current["subjects"] for user in s.get("usernames") or ()}
    for subject in new["subjects"]:
        (vehicle_id,) = subject["usernames"]
        if vehicle_id in owner:
            raise ConfigError(
                f"vehicle {vehicle_id!r} is already a username of subject {owner[vehicle_id]!r} in the "
                "zenoh config: a vehicle's username must be its own"
            )
    for name in _ACL_LISTS:
        have = {entry.get("id") for entry in current[name]}
        for entry in new[name]:
            if entry["id"] in have:
                raise ConfigError(f"zenoh config: access_control/{name} already has the id {entry['id']!r}")
        try:
            conf.insert_json5(f"access_control/{name}", json.dumps(current[name] + new[name]))
        except Exception as exc:
            raise ConfigError(f"zenoh config: access_control/{name}: {exc}") from None
    return conf


def render(template: Path, registry: Path = DEFAULT_REGISTRY) -> str:
    """The zenoh config ``template`` with the registry's fleet merged in, as JSON5 text.

    For a router that cannot run :func:`apply_fleet` itself (``zenohd`` in docker compose). The
    template is read as it is: no credentials from the environment are added.

    Raises:
        ConfigError: the template is missing or refused by zenoh, its access control is off (the
            fleet's entries would do nothing), or the registry is missing or bad.
    """
    import zenoh

    template, registry = Path(template), Path(registry)
    if not template.is_file():
        raise ConfigError(f"zenoh config {template}: no such file")
    try:
        conf = zenoh.Config.from_file(str(template))
    except Exception as exc:
        raise ConfigError(f"zenoh config {template}: {exc}") from None
    if not acl_enabled(conf):
        raise ConfigError(f"zenoh config {template}: access_control is off, so a fleet would change nothing")
    vehicles = load_registry(registry)
    apply_fleet(conf, vehicles)
    header = (
        f"// Made by `drarl fleet render` from {template} and the fleet registry {registry}\n"
        f"// ({len(vehicles)} vehicles). Do not edit: render it again after `drarl fleet add` or\n"
        "// `drarl fleet remove`, then restart the router.\n"
    )
    return header + str(conf) + "\n"


def write_rendered(out: Path, text: str) -> Path:
    """Write :func:`render`'s text atomically (mode 0644: no secret in it; an existing file
    keeps its owner)."""
    _mode, owner = _keep(Path(out), RENDERED_MODE)
    return write_text_atomic(Path(out), text, mode=RENDERED_MODE, owner=owner)
