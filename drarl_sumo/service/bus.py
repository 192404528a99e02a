"""The zenoh side of the service: every key expression, and sessions opened from config files.

Key space (``DESIGN.md``; the ``drarl/work/**``, ``drarl/admin/**`` and ``drarl/alive/**`` keys
are the service's own). A case is named by its vehicle and its id (ids are unique per vehicle),
so every per-case key ends in ``{vehicle_id}/{case_id}``, like the upload's:

* ``drarl/ingest/{vehicle_id}/{case_id}``: queryable (store role); payload = MCAP bytes;
  reply JSON ``{"case_id", "vehicle_id", "status": "stored"|"duplicate", "sha256"}`` (a
  duplicate of a failed case adds ``"state": "failed"`` and its ``"error"``) or an error reply.
* ``drarl/events/cases/{vehicle_id}/{case_id}``, ``drarl/events/reasons/{vehicle_id}/{case_id}``:
  puts after a step lands.
* ``drarl/reasons/{vehicle_id}/{case_id}``: queryable, the reason JSON or ``{"case_id", "state":
  "pending"}`` or an error reply ``unknown case``; a wildcard lists (``drarl/reasons/**`` all,
  ``drarl/reasons/{vehicle_id}/*`` one vehicle's, ``drarl/reasons/*/{case_id}`` that id from any
  vehicle; selector parameters filter: ``verdict``, ``vehicle``, ``state``, ``limit``).
* ``drarl/status``: queryable, counts by state, queue length, versions, uptime.
* ``drarl/admin/retry/{vehicle_id}/{case_id}``: queryable (store role): an operator queues a
  failed case again.
* ``drarl/work/claim``: queryable (store role): a reasoner asks for a case (parameter
  ``worker``); the reply is the MCAP bytes with the claim as JSON attachment, or no reply.
* ``drarl/work/done/{vehicle_id}/{case_id}``: queryable (store role): a reasoner hands in a
  reason (payload JSON, checked as a :class:`drarl_sumo.reasons.ReasonRecord` of that case and
  stored as sent) or an error pinned on the case (parameter ``error``).
* ``drarl/alive/{role}/{name}``: liveliness tokens of every running role.

Retrain jobs and policy versions (:mod:`drarl_sumo.service.jobs`; the store role answers):

* ``drarl/jobs/submit``: queryable; payload = a job's JSON (:class:`~drarl_sumo.service.jobs.JobSpec`);
  reply ``{"job_id", ...}`` (the queued job) or an error reply naming the problem.
* ``drarl/jobs/{job_id}``: queryable, the job (state, progress, cases and reasons, gate);
  ``drarl/jobs/*`` lists them (selector parameters ``state``, ``limit``).
* ``drarl/events/jobs/{job_id}``: a put on every state change of a job.
* ``drarl/policies/current/{net}``: the net's published policy: payload = its archive (a tar of
  the policy folder), attachment = its metadata JSON; ``drarl/policies/{version}`` any version,
  ``drarl/policies/*`` the list (metadata only; parameters ``net``, ``state``).
* ``drarl/admin/publish/{version}``: queryable; an operator publishes a version (parameter
  ``force`` to override a rejecting gate, ``note``).
* ``drarl/work/jobs/claim`` (parameter ``worker``): a trainer asks for a job; the reply is an
  archive of the reasons and the base policy, the job JSON (with the names of its inputs) as
  attachment, or no job.
* ``drarl/work/jobs/progress/{job_id}`` (parameters ``worker``, ``frames``, ``state``; a
  checkpoint archive travels in parts: parameters ``part``, ``parts``, ``sha256``, payload = the
  part), ``drarl/work/jobs/input/{job_id}`` (parameters ``worker``, ``name``, ``part``: the
  trainer holding the job fetches its cases one by one and a resumed job's last checkpoint
  part by part) and ``drarl/work/jobs/done/{job_id}``
  (parameter ``worker``; payload: the candidate's archive, attachment: the gate JSON; or
  parameter ``error``).

Every key expression of the project is built here. Ids are checked (:func:`check_id`) before
they go into a key, so a key can never hold ``/``, ``*`` or ``..``.

Sessions come from a zenoh JSON5 config file (``services/*.json5``) or zenoh's defaults, with
overrides on top (mode, listen and connect endpoints, credentials); multicast scouting is off
unless asked for, so a service only talks to the endpoints it is given.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drarl_sumo.errors import ConfigError
from drarl_sumo.service.store import check_id

PREFIX = "drarl"
INGEST_ALL = f"{PREFIX}/ingest/*/*"
CASE_EVENTS = f"{PREFIX}/events/cases/*/*"
REASON_EVENTS = f"{PREFIX}/events/reasons/*/*"
REASONS_ALL = f"{PREFIX}/reasons/*/*"
STATUS = f"{PREFIX}/status"
RETRY_ALL = f"{PREFIX}/admin/retry/*/*"
WORK_CLAIM = f"{PREFIX}/work/claim"
WORK_DONE_ALL = f"{PREFIX}/work/done/*/*"
ALIVE_ALL = f"{PREFIX}/alive/**"
JOBS_SUBMIT = f"{PREFIX}/jobs/submit"
JOBS_ALL = f"{PREFIX}/jobs/*"
JOB_EVENTS = f"{PREFIX}/events/jobs/*"
POLICIES_ALL = f"{PREFIX}/policies/**"
PUBLISH_ALL = f"{PREFIX}/admin/publish/*"
JOB_CLAIM = f"{PREFIX}/work/jobs/claim"
JOB_PROGRESS_ALL = f"{PREFIX}/work/jobs/progress/*"
JOB_DONE_ALL = f"{PREFIX}/work/jobs/done/*"
JOB_INPUT_ALL = f"{PREFIX}/work/jobs/input/*"
ROLES = ("router", "ingest", "reasoner", "trainer", "client")
MODES = ("peer", "client", "router")
#: The embedded default: ``drarl serve`` with no config listens here (loopback only).
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: Environment variables holding the zenoh credentials (never in a committed file).
USER_ENV, PASSWORD_ENV = "DRARL_ZENOH_USER", "DRARL_ZENOH_PASSWORD"


def ingest_key(vehicle_id: str, case_id: str) -> str:
    """``drarl/ingest/{vehicle_id}/{case_id}``."""
    return f"{PREFIX}/ingest/{check_id('vehicle_id', vehicle_id)}/{check_id('case_id', case_id)}"


def _case_key(prefix: str, vehicle_id: str, case_id: str) -> str:
    return f"{PREFIX}/{prefix}/{check_id('vehicle_id', vehicle_id)}/{check_id('case_id', case_id)}"


def case_event_key(vehicle_id: str, case_id: str) -> str:
    """``drarl/events/cases/{vehicle_id}/{case_id}``."""
    return _case_key("events/cases", vehicle_id, case_id)


def reason_event_key(vehicle_id: str, case_id: str) -> str:
    """``drarl/events/reasons/{vehicle_id}/{case_id}``."""
    return _case_key("events/reasons", vehicle_id, case_id)


def reason_key(vehicle_id: str, case_id: str) -> str:
    """``drarl/reasons/{vehicle_id}/{case_id}``."""
    return _case_key("reasons", vehicle_id, case_id)


def reasons_of_case_id(case_id: str) -> str:
    """``drarl/reasons/*/{case_id}``: the case of that id from any vehicle."""
    return f"{PREFIX}/reasons/*/{check_id('case_id', case_id)}"


def retry_key(vehicle_id: str, case_id: str) -> str:
    """``drarl/admin/retry/{vehicle_id}/{case_id}``."""
    return _case_key("admin/retry", vehicle_id, case_id)


def retry_any_vehicle(case_id: str) -> str:
    """``drarl/admin/retry/*/{case_id}``: the service finds the vehicle (if only one has the id)."""
    return f"{PREFIX}/admin/retry/*/{check_id('case_id', case_id)}"


def work_done_key(vehicle_id: str, case_id: str) -> str:
    """``drarl/work/done/{vehicle_id}/{case_id}``."""
    return _case_key("work/done", vehicle_id, case_id)


def alive_key(role: str, name: str) -> str:
    """``drarl/alive/{role}/{name}``: the liveliness token of one running role."""
    if role not in ROLES:
        raise ConfigError(f"role = {role!r} (one of {', '.join(ROLES)})")
    return f"{PREFIX}/alive/{role}/{check_id('name', name)}"


def _id_key(prefix: str, field: str, value: str) -> str:
    """``drarl/{prefix}/{value}``, the value checked as an id."""
    return f"{PREFIX}/{prefix}/{check_id(field, value)}"


def job_key(job_id: str) -> str:
    """``drarl/jobs/{job_id}``."""
    return _id_key("jobs", "job_id", job_id)


def job_event_key(job_id: str) -> str:
    """``drarl/events/jobs/{job_id}``."""
    return _id_key("events/jobs", "job_id", job_id)


def job_progress_key(job_id: str) -> str:
    """``drarl/work/jobs/progress/{job_id}``."""
    return _id_key("work/jobs/progress", "job_id", job_id)


def job_input_key(job_id: str) -> str:
    """``drarl/work/jobs/input/{job_id}``."""
    return _id_key("work/jobs/input", "job_id", job_id)


def job_done_key(job_id: str) -> str:
    """``drarl/work/jobs/done/{job_id}``."""
    return _id_key("work/jobs/done", "job_id", job_id)


def current_policy_key(net: str) -> str:
    """``drarl/policies/current/{net}``."""
    return _id_key("policies/current", "net", net)


def policy_key(version: str) -> str:
    """``drarl/policies/{version}``."""
    return _id_key("policies", "version", version)


def publish_key(version: str) -> str:
    """``drarl/admin/publish/{version}``."""
    return _id_key("admin/publish", "version", version)


def parse_one(key: str, prefix: str) -> str | None:
    """The last chunk of ``drarl/{prefix}/{x}`` (checked as an id), None where it is a wildcard.

    Raises:
        ConfigError: the key is not of that form.
        CaseFormatError: the chunk is not an id.
    """
    parts = _parts(key, prefix, 1)
    if parts is None:
        raise ConfigError(f"key {key!r} is not drarl/{prefix}/{{id}}")
    if "*" in parts[0] or "$" in parts[0]:
        return None
    return check_id("id", parts[0])


def _parts(key: str, prefix: str, n: int) -> list[str] | None:
    head = f"{PREFIX}/{prefix}/"
    if not key.startswith(head):
        return None
    rest = key[len(head) :].split("/")
    return rest if len(rest) == n else None


def parse_ingest_key(key: str) -> tuple[str, str]:
    """``(vehicle_id, case_id)`` of an ingest key.

    Raises:
        CaseFormatError: an id is malformed (too long, a path, a wildcard).
        ConfigError: the key is not an ingest key.
    """
    parts = _parts(key, "ingest", 2)
    if parts is None:
        raise ConfigError(f"key {key!r} is not drarl/ingest/{{vehicle_id}}/{{case_id}}")
    return check_id("vehicle_id", parts[0]), check_id("case_id", parts[1])


def parse_case_key(key: str, prefix: str) -> tuple[str | None, str | None]:
    """``(vehicle_id, case_id)`` of ``drarl/{prefix}/{vehicle_id}/{case_id}`` (e.g. ``reasons``,
    ``work/done``), each None where that chunk is a wildcard (a listing). Raises as
    :func:`parse_ingest_key`."""
    if key.startswith(f"{PREFIX}/{prefix}/") and "**" in key[len(prefix) + len(PREFIX) + 2 :]:
        return None, None  # e.g. drarl/reasons/**: a listing (the caller filters by the key)
    parts = _parts(key, prefix, 2)
    if parts is None:
        raise ConfigError(f"key {key!r} is not drarl/{prefix}/{{vehicle_id}}/{{case_id}}")
    vehicle_id, case_id = (None if "*" in p or "$" in p else p for p in parts)
    return (
        None if vehicle_id is None else check_id("vehicle_id", vehicle_id),
        None if case_id is None else check_id("case_id", case_id),
    )


def parse_alive_key(key: str) -> tuple[str, str] | None:
    """``(role, name)`` of a liveliness key, None if it is not one."""
    parts = _parts(key, "alive", 2)
    return None if parts is None else (parts[0], parts[1])


def parse_parameters(text: str) -> dict[str, str]:
    """Selector parameters ``a=1;b=x`` as a dict (a bare ``a`` is ``a=""``)."""
    out: dict[str, str] = {}
    for item in str(text).split(";"):
        if not item:
            continue
        name, _, value = item.partition("=")
        out[name] = value
    return out


# ------------------------------------------------------------------------------ sessions


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the zenoh network.

    Attributes:
        config_file: a zenoh JSON5 config (``services/*.json5``); None: zenoh's defaults.
        mode: ``peer``, ``client`` or ``router``; None keeps the file's (zenoh's default: peer).
        listen, connect: endpoints (``tcp/host:port``, ``tls/host:port``); None keeps the file's.
        multicast_scouting: find peers by multicast (off unless asked for).
        user, password: zenoh user/password authentication; None reads ``DRARL_ZENOH_USER`` /
            ``DRARL_ZENOH_PASSWORD`` when set (credentials never sit in committed files).
        extra: more zenoh config ``{path: value}`` (JSON values), applied last.
        fleet: a fleet registry (``/etc/drarl/fleet.json``, :mod:`~drarl_sumo.service.fleet`):
            its vehicles' ACL entries are merged into the config's access control, when that is
            enabled (with it off there is nothing to restrict). None: no fleet.
    """

    config_file: Path | None = None
    mode: str | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    multicast_scouting: bool = False
    user: str | None = None
    password: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    fleet: Path | None = None

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ConfigError(f"zenoh mode = {self.mode!r} (one of {', '.join(MODES)})")
        for name in ("listen", "connect"):
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, str):
                value = (value,)
            value = tuple(value)
            for endpoint in value:
                if not isinstance(endpoint, str) or "/" not in endpoint:
                    raise ConfigError(
                        f"zenoh {name} endpoint = {endpoint!r} (expected e.g. {DEFAULT_ENDPOINT})"
                    )
            object.__setattr__(self, name, value)
        if self.config_file is not None:
            object.__setattr__(self, "config_file", Path(self.config_file))
        if (self.user is None) != (self.password is None):
            raise ConfigError("zenoh credentials: give both user and password, or neither")

    def credentials(self) -> tuple[str, str] | None:
        """``(user, password)`` from the config or the environment, or None."""
        if self.user is not None:
            return self.user, str(self.password)
        user, password = os.environ.get(USER_ENV), os.environ.get(PASSWORD_ENV)
        if user and password:
            return user, password
        return None

    def zenoh_config(self):
        """The ``zenoh.Config`` of this process (with the fleet's ACL entries, see ``fleet``).

        Raises:
            ConfigError: the file is missing or zenoh refuses a setting (named); the fleet
                registry is missing or bad, or clashes with the config's access control.
        """
        import zenoh

        if self.config_file is not None:
            if not self.config_file.is_file():
                raise ConfigError(f"zenoh config {self.config_file}: no such file")
            try:
                conf = zenoh.Config.from_file(str(self.config_file))
            except Exception as exc:  # zenoh raises its own ZError
                raise ConfigError(f"zenoh config {self.config_file}: {exc}") from None
        else:
            conf = zenoh.Config()
        settings: list[tuple[str, Any]] = [("scouting/multicast/enabled", bool(self.multicast_scouting))]
        if self.mode is not None:
            settings.append(("mode", self.mode))
        if self.listen is not None:
            settings.append(("listen/endpoints", list(self.listen)))
        if self.connect is not None:
            settings.append(("connect/endpoints", list(self.connect)))
        creds = self.credentials()
        if creds is not None:
            settings.append(("transport/auth/usrpwd/user", creds[0]))
            settings.append(("transport/auth/usrpwd/password", creds[1]))
        settings.extend(self.extra.items())
        for path, value in settings:
            try:
                conf.insert_json5(path, json.dumps(value))
            except Exception as exc:
                raise ConfigError(f"zenoh config: {path} = {value!r}: {exc}") from None
        if self.fleet is not None:
            from drarl_sumo.service import fleet

            if fleet.acl_enabled(conf):  # a missing or bad registry is a ConfigError naming it
                fleet.apply_fleet(conf, fleet.load_registry(Path(self.fleet)))
        return conf

    def open(self):
        """A zenoh session.

        Raises:
            ConfigError: the config is bad, or no endpoint could be reached / authenticated.
        """
        import zenoh

        conf = self.zenoh_config()
        try:
            return zenoh.open(conf)
        except Exception as exc:
            where = ", ".join(self.connect or self.listen or ()) or "the configured endpoints"
            raise ConfigError(f"zenoh: cannot open a session on {where}: {exc}") from None


def embedded(listen: Sequence[str] = (DEFAULT_ENDPOINT,)) -> BusConfig:
    """The embedded default of ``drarl serve``: a router on loopback, no credentials."""
    return BusConfig(mode="router", listen=tuple(listen))


def client(connect: Sequence[str] = (DEFAULT_ENDPOINT,), config_file: Path | None = None) -> BusConfig:
    """A client of the service (``drarl upload``, ``drarl query``, remote reasoners)."""
    return BusConfig(config_file=config_file, mode="client", connect=tuple(connect))
