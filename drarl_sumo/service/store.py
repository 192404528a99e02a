"""The durable case store: content-addressed MCAP files plus a SQLite index and work queue.

Layout under ``root``:

* ``cases/<sha[:2]>/<sha256>.mcap``: every uploaded case, named by the sha256 of its bytes, so
  identical uploads are stored once and a file's name proves its content;
* ``tmp/``: temporary files of writes in progress (removed by :meth:`CaseStore.reconcile`);
* ``quarantine/``: files :meth:`CaseStore.reconcile` found corrupt or unreadable (kept for a
  human to look at, never deleted);
* ``index.sqlite``: tables ``cases`` (one row per case: metadata, queue status, lease),
  ``reasons`` (one row per reasoned case) and ``meta`` (the schema version), in WAL mode with
  ``synchronous=FULL`` so that a committed transaction survives a power cut.

A case is named by its vehicle and its id, ``(vehicle_id, case_id)``: case ids are unique per
vehicle, so one vehicle can neither overwrite nor block (by taking the id first) another's case.

Durability (DESIGN.md: nothing stored is ever lost or half-written): :meth:`CaseStore.put`
writes the bytes to a temp file, fsyncs it, renames it into place, fsyncs the folder, and only
then commits the index row; it returns only after the commit, so a ``"stored"`` reply means the
case survives a crash. A crash between the rename and the commit leaves a good file without a
row, which the next :meth:`~CaseStore.put` of the same bytes or :meth:`~CaseStore.reconcile`
indexes.

Queue: a case is ``queued`` when stored; :meth:`CaseStore.claim` hands the oldest queued case to
one worker under a lease (one ``BEGIN IMMEDIATE`` transaction, so two processes never claim the
same case); the worker then calls :meth:`~CaseStore.complete` (``reasoned``) or
:meth:`~CaseStore.fail`. Only a failure the evidence pins on the case counts against it: the
reasoning raised, or its worker subprocess died, ran out of memory or time while the rest of the
service stayed up (``failures``; ``failed`` after :data:`MAX_FAILURES`). A claim given back
without a result (its reasoner process died, the whole service was killed or lost power, a lease
lapsed) counts nothing: the case is queued again, up to :data:`MAX_CLAIMS` claims in all (a case
that takes the whole host down each time must not loop for ever). An operator can
:meth:`~CaseStore.retry` a failed case.

Several :class:`CaseStore` objects (threads or processes) may share one ``root``; each holds one
SQLite connection guarded by a lock, because the service calls it from zenoh callback threads.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import secrets
import shutil
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from drarl_sumo.cases import ID_PATTERN
from drarl_sumo.durable import fsync_dir, write_bytes_atomic
from drarl_sumo.errors import CaseFormatError, ConfigError, DrarlError

if TYPE_CHECKING:
    from drarl_sumo.cases import Case

#: Version of the SQLite schema; a store of version 1 is migrated, a newer one is refused.
SCHEMA_VERSION = 2
#: Every queue status of a case, in the order of its life.
STATUSES = ("queued", "claimed", "reasoned", "failed")
#: Error recorded on a row whose file has disappeared.
FILE_MISSING = "file missing"

_SHA256_HEX = re.compile(r"[0-9a-f]{64}")
_SUFFIX = ".mcap"
#: Failures pinned on a case (it raised, or killed / exhausted its worker) before it is failed.
MAX_FAILURES = 3
#: Claims of a case in all (results never handed in: dead reasoners, service crashes, lapsed
#: leases) before it is failed: far above what crashes of an innocent case's service cause.
MAX_CLAIMS = 10
_REQUEUE = (
    "UPDATE cases SET "
    f"status = CASE WHEN attempts < {MAX_CLAIMS} THEN 'queued' ELSE 'failed' END, "
    f"error = CASE WHEN attempts < {MAX_CLAIMS} THEN error "
    "ELSE 'claimed ' || attempts || ' times and never reasoned (its workers died or lost the "
    "lease each time)' END, "
    "worker = NULL, claimed_at = NULL, lease_until = NULL"
)
#: The error the version-1 rule wrote on a case whose claims were given back three times (by any
#: crash, the service's own included); the migration to version 2 queues such cases again.
_V1_DEATH_ERROR = "its worker died or lost the lease on each of "

_CASES_TABLE = """CREATE TABLE IF NOT EXISTS cases (
        vehicle_id TEXT NOT NULL,
        case_id TEXT NOT NULL,
        sha256 TEXT NOT NULL UNIQUE,
        net TEXT NOT NULL,
        t_start REAL NOT NULL,
        t_end REAL NOT NULL,
        d_time REAL NOT NULL,
        created_at TEXT NOT NULL,
        size_bytes INTEGER NOT NULL,
        received_at REAL NOT NULL,
        queued_at REAL NOT NULL,
        status TEXT NOT NULL DEFAULT 'queued'
            CHECK (status IN ('queued', 'claimed', 'reasoned', 'failed')),
        worker TEXT,
        claimed_at REAL,
        lease_until REAL,
        attempts INTEGER NOT NULL DEFAULT 0,
        failures INTEGER NOT NULL DEFAULT 0,
        retries INTEGER NOT NULL DEFAULT 0,
        error TEXT,
        PRIMARY KEY (vehicle_id, case_id)
    )"""
_REASONS_TABLE = """CREATE TABLE IF NOT EXISTS reasons (
        vehicle_id TEXT NOT NULL,
        case_id TEXT NOT NULL,
        verdict TEXT NOT NULL,
        reason_json TEXT NOT NULL,
        worker TEXT NOT NULL,
        reasoned_at REAL NOT NULL,
        predictor TEXT NOT NULL,
        PRIMARY KEY (vehicle_id, case_id),
        FOREIGN KEY (vehicle_id, case_id) REFERENCES cases (vehicle_id, case_id)
    )"""
_SCHEMA = (
    "CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
    _CASES_TABLE,
    "CREATE INDEX IF NOT EXISTS cases_by_status ON cases (status, queued_at)",
    "CREATE INDEX IF NOT EXISTS cases_by_case_id ON cases (case_id)",
    _REASONS_TABLE,
    "CREATE INDEX IF NOT EXISTS reasons_by_verdict ON reasons (verdict)",
)
#: Version 1 -> 2: cases keyed by (vehicle_id, case_id) instead of case_id, and the failure /
#: retry counters; cases failed by the version-1 death rule go back to the queue.
_MIGRATE_V1 = (
    "DROP INDEX IF EXISTS cases_by_status",
    "DROP INDEX IF EXISTS cases_by_vehicle",
    "DROP INDEX IF EXISTS reasons_by_verdict",
    "ALTER TABLE reasons RENAME TO reasons_v1",
    "ALTER TABLE cases RENAME TO cases_v1",
    *_SCHEMA[1:],
    """INSERT INTO cases (vehicle_id, case_id, sha256, net, t_start, t_end, d_time, created_at,
        size_bytes, received_at, queued_at, status, worker, claimed_at, lease_until, attempts, error)
    SELECT vehicle_id, case_id, sha256, net, t_start, t_end, d_time, created_at, size_bytes,
        received_at, received_at, status, worker, claimed_at, lease_until, attempts, error
    FROM cases_v1 ORDER BY rowid""",
    """INSERT INTO reasons (vehicle_id, case_id, verdict, reason_json, worker, reasoned_at, predictor)
    SELECT c.vehicle_id, r.case_id, r.verdict, r.reason_json, r.worker, r.reasoned_at, r.predictor
    FROM reasons_v1 AS r JOIN cases_v1 AS c ON c.case_id = r.case_id""",
    f"""UPDATE cases SET status = 'queued', error = NULL, attempts = 0
    WHERE status = 'failed' AND error LIKE '{_V1_DEATH_ERROR}%'""",
    "DROP TABLE reasons_v1",
    "DROP TABLE cases_v1",
    "UPDATE meta SET value = '2' WHERE key = 'schema_version'",
)

_RECORD_SELECT = """SELECT c.case_id, c.sha256, c.vehicle_id, c.net, c.t_start, c.t_end, c.d_time,
    c.created_at, c.size_bytes, c.received_at, c.status, c.worker, c.claimed_at, c.lease_until,
    c.attempts, c.failures, c.retries, c.error,
    r.verdict, r.reason_json, r.worker, r.reasoned_at, r.predictor
    FROM cases AS c LEFT JOIN reasons AS r ON r.vehicle_id = c.vehicle_id AND r.case_id = c.case_id"""


class StoreError(DrarlError):
    """The case store cannot do what was asked (unknown case, bad hash, closed or foreign store)."""


class StoreConflict(StoreError):  # noqa: N818 (the service's name for it)
    """A vehicle's case id is already stored with different bytes (ids are immutable once stored)."""


def _show(value: object) -> str:
    """``value`` as it should appear in an error message: its repr, shortened when long."""
    if isinstance(value, str) and len(value) > 40:
        return f"{value[:32]!r}... ({len(value)} chars)"
    return repr(value)


def check_id(field: str, value: object) -> str:
    """Check that ``value`` is a safe id (a case id, a vehicle id) and return it.

    Ids become parts of zenoh key expressions and may be used in file names, so they must match
    :data:`ID_PATTERN`: 1 to 128 characters of ``A-Z a-z 0-9 _ . -`` starting with a letter or a
    digit (no slashes, no ``..`` path, no hidden files, no wildcards).

    Raises:
        CaseFormatError: naming ``field`` and the value.
    """
    if not isinstance(value, str):
        raise CaseFormatError(f"bad id: {field} = {_show(value)} is not a string")
    if not ID_PATTERN.fullmatch(value):
        raise CaseFormatError(
            f"bad id: {field} = {_show(value)} must be 1-128 characters of A-Z a-z 0-9 _ . - "
            "starting with a letter or digit"
        )
    return value


def _check_float(field: str, value: object) -> float:
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise CaseFormatError(f"bad field: {field} = {_show(value)} is not a number") from None
    if not math.isfinite(number):
        raise CaseFormatError(f"bad field: {field} = {number!r} is not finite")
    return number


def _check_text(field: str, value: object, error: type[DrarlError] = CaseFormatError) -> str:
    if not isinstance(value, str) or not value:
        raise error(f"bad field: {field} = {_show(value)} is not a non-empty string")
    return value


def _check_positive(field: str, value: float) -> float:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"bad argument: {field} = {value!r} must be a positive number")
    return float(value)


def _check_sha(sha256: str) -> str:
    if not isinstance(sha256, str) or not _SHA256_HEX.fullmatch(sha256):
        raise StoreError(f"bad hash: sha256 = {_show(sha256)} is not 64 lowercase hex digits")
    return sha256


def _file_sha256(path: Path) -> str:
    with path.open("rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


@dataclass(frozen=True)
class CaseMeta:
    """What the index keeps about a case, taken from its MCAP metadata (validated on creation).

    Attributes:
        case_id: unique id of the case (:func:`check_id`).
        vehicle_id: the uploading vehicle (:func:`check_id`).
        net: name of the SUMO network.
        t_start: time of the first frame [s].
        t_end: time of the last frame [s].
        d_time: disengagement time [s].
        created_at: creation time, ISO-8601.
    """

    case_id: str
    vehicle_id: str
    net: str
    t_start: float
    t_end: float
    d_time: float
    created_at: str

    def __post_init__(self) -> None:
        check_id("case_id", self.case_id)
        check_id("vehicle_id", self.vehicle_id)
        _check_text("net", self.net)
        _check_text("created_at", self.created_at)
        for name in ("t_start", "t_end", "d_time"):
            object.__setattr__(self, name, _check_float(name, getattr(self, name)))

    @classmethod
    def from_case(cls, case: Case) -> CaseMeta:
        """The metadata of a (validated) :class:`~drarl_sumo.cases.Case`."""
        if case.num_frames == 0:
            raise CaseFormatError("empty case: 0 frames")
        return cls(
            case_id=case.case_id,
            vehicle_id=case.vehicle_id,
            net=case.net,
            t_start=float(case.t[0]),
            t_end=float(case.t[-1]),
            d_time=float(case.disengagement_time),
            created_at=case.created_at,
        )


def meta_from_bytes(data: bytes, *, check_net: bool = True, limits: Any = None) -> CaseMeta:
    """Parse and validate MCAP bytes and return their :class:`CaseMeta` (a ``read_meta`` for reconcile).

    ``limits``: the ``CaseLimits`` the bytes were accepted with (default: the defaults).

    Raises:
        CaseFormatError: the bytes are not a valid case (see :func:`drarl_sumo.mcap_io.case_from_bytes`).
    """
    from drarl_sumo.cases import DEFAULT_LIMITS
    from drarl_sumo.mcap_io import case_from_bytes  # mcap is only needed by callers that parse

    return CaseMeta.from_case(
        case_from_bytes(data, check_net=check_net, limits=DEFAULT_LIMITS if limits is None else limits)
    )


@dataclass(frozen=True)
class PutResult:
    """Outcome of :meth:`CaseStore.put`.

    Attributes:
        case_id: the stored case (for a duplicate: the id the bytes were first stored under).
        status: ``"stored"`` (new and durable) or ``"duplicate"`` (these bytes were already stored).
        sha256: hash of the bytes, the file's name.
        vehicle_id: the case's vehicle.
        state: for a duplicate, the stored case's queue status (``"failed"``: it will not be
            reasoned unless an operator retries it).
        error: for a duplicate, the stored case's last error (why it failed).
    """

    case_id: str
    status: Literal["stored", "duplicate"]
    sha256: str
    vehicle_id: str = ""
    state: str = "queued"
    error: str | None = None


@dataclass(frozen=True)
class Claim:
    """A case handed to one worker by :meth:`CaseStore.claim`.

    Attributes:
        case_id: the case.
        sha256: hash of its bytes.
        path: its MCAP file.
        attempts: how many times it has been claimed, this claim included.
        vehicle_id: its vehicle.
        failures: how many earlier attempts failed by the case's fault.
    """

    case_id: str
    sha256: str
    path: Path
    attempts: int
    vehicle_id: str = ""
    failures: int = 0


@dataclass(frozen=True)
class CaseRecord:
    """Everything the index knows about one case; the ``reason`` fields are None until reasoned.

    Times (``received_at``, ``claimed_at``, ``lease_until``, ``reasoned_at``) are Unix seconds.
    """

    case_id: str
    sha256: str
    vehicle_id: str
    net: str
    t_start: float
    t_end: float
    d_time: float
    created_at: str
    size_bytes: int
    received_at: float
    status: str
    worker: str | None
    claimed_at: float | None
    lease_until: float | None
    attempts: int
    failures: int
    retries: int
    error: str | None
    verdict: str | None
    reason_json: str | None
    reason_worker: str | None
    reasoned_at: float | None
    predictor: str | None

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict of the record (the reason as its JSON text)."""
        return asdict(self)


@dataclass(frozen=True)
class ReconcileReport:
    """What :meth:`CaseStore.reconcile` did (counts of each action).

    Attributes:
        tmp_removed: stray temporary files removed from ``tmp/``.
        indexed: good files without a row that were indexed (status ``queued``).
        quarantined: files moved to ``quarantine/`` (name does not match content, unreadable,
            or their case id is stored with other bytes).
        missing: rows whose file is missing, marked ``failed`` with error ``"file missing"``.
        requeued: claims of workers not alive that went back to ``queued`` (counted against no
            case: a service that was killed or lost power says nothing about its cases).
    """

    tmp_removed: int = 0
    indexed: int = 0
    quarantined: int = 0
    missing: int = 0
    requeued: int = 0


class CaseStore:
    """Durable, content-addressed case files with a SQLite index and a work queue (see the module doc).

    Args:
        root: folder of the store (created if needed).
        busy_timeout_s: how long a SQLite call waits for another process's write lock before
            failing with ``database is locked``.

    Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, root: Path | str, *, busy_timeout_s: float = 30.0, exclusive: bool = False) -> None:
        self.root = Path(root)
        self.cases_dir = self.root / "cases"
        self.tmp_dir = self.root / "tmp"
        self.quarantine_dir = self.root / "quarantine"
        self.db_path = self.root / "index.sqlite"
        for folder in (self.root, self.cases_dir, self.tmp_dir):
            if not folder.is_dir():
                folder.mkdir(parents=True, exist_ok=True)
                fsync_dir(folder.parent)
        self._lock = threading.Lock()
        self._owner = self._own(self.root) if exclusive else None
        timeout = _check_positive("busy_timeout_s", busy_timeout_s)
        # isolation_level=None: no implicit transactions; every write below opens its own
        # BEGIN IMMEDIATE, so a read-then-write never has to upgrade its lock (no SQLITE_BUSY).
        conn = sqlite3.connect(self.db_path, timeout=timeout, isolation_level=None, check_same_thread=False)
        try:
            conn.execute(f"PRAGMA busy_timeout = {int(timeout * 1000)}")
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise StoreError(f"cannot use WAL mode: journal_mode = {mode!r} ({self.db_path})")
            conn.execute("PRAGMA synchronous = FULL")
            conn.execute("PRAGMA foreign_keys = ON")
            self._conn: sqlite3.Connection | None = conn
            self._init_schema()
        except BaseException:
            conn.close()
            if self._owner is not None:
                self._owner.close()
            raise

    # ----------------------------------------------------------------------------- plumbing

    @staticmethod
    def _own(root: Path):
        """An exclusive lock on ``root/owner.lock`` for this object's lifetime: one store owner
        per folder (a second one would delete the first's temp files in :meth:`reconcile`)."""
        import fcntl

        handle = (root / "owner.lock").open("a+")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            raise StoreError(f"store {root} is in use by another process (owner.lock is held)") from None
        return handle

    def __enter__(self) -> CaseStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the SQLite connection (idempotent); committed data is already durable."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None
            if self._owner is not None:
                self._owner.close()  # releases the lock
                self._owner = None

    def _connection(self) -> sqlite3.Connection:
        if self._conn is None:
            raise StoreError(f"store is closed: {self.root}")
        return self._conn

    @contextlib.contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        """One write transaction (``BEGIN IMMEDIATE``) under the lock: commit on success, else roll back."""
        with self._lock:
            conn = self._connection()
            conn.execute("BEGIN IMMEDIATE")
            try:
                yield conn
            except BaseException:
                conn.execute("ROLLBACK")
                raise
            conn.execute("COMMIT")

    def _query(self, sql: str, params: Iterable[Any] = ()) -> list[tuple[Any, ...]]:
        """Run one read statement under the lock."""
        with self._lock:
            return self._connection().execute(sql, tuple(params)).fetchall()

    def _init_schema(self) -> None:
        with self._tx() as conn:
            conn.execute(_SCHEMA[0])
            row = conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
            if row is not None and row[0] == "1":
                # foreign keys are checked per statement: the renamed tables still satisfy them
                for statement in _MIGRATE_V1:
                    conn.execute(statement)
                row = ("2",)
            for statement in _SCHEMA:
                conn.execute(statement)
            if row is None:
                conn.execute(
                    "INSERT INTO meta (key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),)
                )
            elif row[0] != str(SCHEMA_VERSION):
                raise StoreError(
                    f"unsupported store: schema_version = {row[0]!r}, this code reads {SCHEMA_VERSION} "
                    f"({self.db_path})"
                )

    # -------------------------------------------------------------------------------- files

    def path_of(self, sha256: str) -> Path:
        """Where the file with this content hash lives: ``cases/<sha[:2]>/<sha256>.mcap``."""
        _check_sha(sha256)
        return self.cases_dir / sha256[:2] / f"{sha256}{_SUFFIX}"

    def _write_file(self, sha256: str, data: bytes) -> None:
        """Put ``data`` at :meth:`path_of` durably (temp in ``tmp/``, fsync, rename, fsync folder).

        An existing file with the right content (left by a crash before the commit) is kept.
        """
        final = self.path_of(sha256)
        if final.exists() and _file_sha256(final) == sha256:
            fsync_dir(final.parent)  # the rename may not have reached the disk before the crash
            return
        shard = final.parent
        if not shard.is_dir():
            shard.mkdir(exist_ok=True)
            fsync_dir(self.cases_dir)
        write_bytes_atomic(final, data, tmp_dir=self.tmp_dir)  # temp files in tmp/: reconcile clears it

    def _quarantine(self, path: Path) -> None:
        """Move ``path`` to ``quarantine/`` (never overwriting an earlier quarantined file)."""
        if not self.quarantine_dir.is_dir():
            self.quarantine_dir.mkdir(exist_ok=True)
            fsync_dir(self.root)
        target = self.quarantine_dir / path.name
        while target.exists():
            target = self.quarantine_dir / f"{path.name}.{secrets.token_hex(4)}"
        os.replace(path, target)
        fsync_dir(self.quarantine_dir)
        fsync_dir(path.parent)

    # ---------------------------------------------------------------------------------- put

    @staticmethod
    def _existing(conn: sqlite3.Connection, sha256: str, meta: CaseMeta) -> PutResult | None:
        """The answer to a put that the index already decides: duplicate, conflict, or None (new).

        Only the same vehicle's case of the same id conflicts: another vehicle's case of that id
        is another case.
        """
        row = conn.execute(
            "SELECT case_id, vehicle_id, status, error FROM cases WHERE sha256 = ?", (sha256,)
        ).fetchone()
        if row is not None:
            return PutResult(
                case_id=row[0],
                status="duplicate",
                sha256=sha256,
                vehicle_id=row[1],
                state=row[2],
                error=row[3],
            )
        row = conn.execute(
            "SELECT sha256 FROM cases WHERE vehicle_id = ? AND case_id = ?", (meta.vehicle_id, meta.case_id)
        ).fetchone()
        if row is not None:
            raise StoreConflict(
                f"case id conflict: vehicle {meta.vehicle_id!r} already stored case_id = "
                f"{meta.case_id!r} with sha256 {row[0]}, the new bytes have sha256 {sha256}"
            )
        return None

    @staticmethod
    def _insert(conn: sqlite3.Connection, sha256: str, size: int, meta: CaseMeta, received_at: float) -> None:
        conn.execute(
            """INSERT INTO cases (case_id, sha256, vehicle_id, net, t_start, t_end, d_time, created_at,
                size_bytes, received_at, queued_at, status, attempts)
            VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 'queued', 0)""",
            (
                meta.case_id,
                sha256,
                meta.vehicle_id,
                meta.net,
                meta.t_start,
                meta.t_end,
                meta.d_time,
                meta.created_at,
                size,
                received_at,
                received_at,
            ),
        )

    def put(self, data: bytes, meta: CaseMeta) -> PutResult:
        """Store the MCAP bytes of one case and queue it; returns only once the case is durable.

        Identical bytes are stored once (``"duplicate"``, nothing written). The caller parses the
        bytes and passes their metadata (the store does not parse MCAP).

        Raises:
            StoreConflict: the vehicle's ``meta.case_id`` is already stored with other bytes.
        """
        if not isinstance(meta, CaseMeta):
            raise TypeError(f"meta must be a CaseMeta, not {type(meta).__name__}")
        data = bytes(data)
        sha256 = hashlib.sha256(data).hexdigest()
        with self._lock:
            early = self._existing(self._connection(), sha256, meta)
        if early is not None:
            return early
        self._write_file(sha256, data)  # outside the lock: fsyncs must not block other threads
        with self._tx() as conn:
            # Checked again: another thread or process may have stored the same case meanwhile.
            late = self._existing(conn, sha256, meta)
            if late is not None:
                return late
            self._insert(conn, sha256, len(data), meta, time.time())
        return PutResult(case_id=meta.case_id, status="stored", sha256=sha256, vehicle_id=meta.vehicle_id)

    # -------------------------------------------------------------------------------- queue

    def claim(self, worker: str, lease_s: float = 300.0) -> Claim | None:
        """Hand the oldest queued case to ``worker`` for ``lease_s`` seconds; None if none is queued.

        One ``BEGIN IMMEDIATE`` transaction holds the database write lock from the choice of the
        case to its update, so concurrent claimers (threads or processes) never get the same case.
        """
        _check_text("worker", worker, ConfigError)
        lease = _check_positive("lease_s", lease_s)
        now = time.time()
        with self._tx() as conn:
            row = conn.execute(
                """UPDATE cases SET status = 'claimed', worker = ?, claimed_at = ?, lease_until = ?,
                    attempts = attempts + 1
                WHERE rowid = (SELECT rowid FROM cases WHERE status = 'queued'
                               ORDER BY queued_at, rowid LIMIT 1)
                RETURNING case_id, sha256, attempts, vehicle_id, failures""",
                (worker, now, now + lease),
            ).fetchone()
        if row is None:
            return None
        return Claim(
            case_id=row[0],
            sha256=row[1],
            path=self.path_of(row[1]),
            attempts=int(row[2]),
            vehicle_id=row[3],
            failures=int(row[4]),
        )

    def renew(self, vehicle_id: str, case_id: str, worker: str, lease_s: float = 300.0) -> bool:
        """Extend ``worker``'s lease on the case to ``lease_s`` from now; False if it lost the claim."""
        lease = _check_positive("lease_s", lease_s)
        with self._tx() as conn:
            cur = conn.execute(
                """UPDATE cases SET lease_until = ?
                WHERE vehicle_id = ? AND case_id = ? AND status = 'claimed' AND worker = ?""",
                (time.time() + lease, vehicle_id, case_id, worker),
            )
            return cur.rowcount == 1

    def complete(
        self, vehicle_id: str, case_id: str, worker: str, verdict: str, reason_json: str, predictor: str
    ) -> bool:
        """Record the reason of a claimed case and mark it ``reasoned`` (one transaction).

        A result for a case that was requeued (its worker's token went away in a network blip
        or an ingest restart) but not yet claimed again is taken: the work is not thrown away.

        Returns:
            False, changing nothing, if ``case_id`` is claimed by another worker or no longer
            waiting (already reasoned or failed): a stale result is dropped.

        Raises:
            StoreError: ``reason_json`` is not JSON text.
        """
        _check_text("verdict", verdict, ConfigError)
        _check_text("predictor", predictor, ConfigError)
        try:
            json.loads(reason_json)
        except (TypeError, ValueError) as exc:
            raise StoreError(f"bad field: reason_json of case {case_id!r} is not JSON ({exc})") from None
        now = time.time()
        with self._tx() as conn:
            cur = conn.execute(
                """UPDATE cases SET status = 'reasoned', worker = ?, lease_until = NULL, error = NULL
                WHERE vehicle_id = ? AND case_id = ?
                    AND ((status = 'claimed' AND worker = ?) OR status = 'queued')""",
                (worker, vehicle_id, case_id, worker),
            )
            if cur.rowcount != 1:
                return False
            conn.execute(
                """INSERT OR REPLACE INTO reasons
                    (vehicle_id, case_id, verdict, reason_json, worker, reasoned_at, predictor)
                VALUES (?, ?, ?, ?, ?, ?, ?)""",
                (vehicle_id, case_id, verdict, reason_json, worker, now, predictor),
            )
        return True

    def fail(
        self, vehicle_id: str, case_id: str, worker: str, error: str, max_failures: int = MAX_FAILURES
    ) -> str | None:
        """Give up ``worker``'s claim on the case after an error pinned on the case (the reasoning
        raised, or the worker subprocess died or exceeded its limits on it).

        The failure is counted; the case goes back to ``queued`` (at the back of the queue, so a
        case that keeps failing never holds up the others) while it has failed fewer than
        ``max_failures`` times, else to ``failed``; ``error`` is recorded either way.

        Returns:
            The new status, or None (nothing changed) if ``worker`` does not hold the claim.
        """
        if not (isinstance(max_failures, int) and max_failures >= 1):
            raise ConfigError(f"bad argument: max_failures = {max_failures!r} must be an integer >= 1")
        with self._tx() as conn:
            row = conn.execute(
                """UPDATE cases SET failures = failures + 1,
                    status = CASE WHEN failures + 1 < ? THEN 'queued' ELSE 'failed' END,
                    worker = NULL, claimed_at = NULL, lease_until = NULL, error = ?, queued_at = ?
                WHERE vehicle_id = ? AND case_id = ? AND status = 'claimed' AND worker = ?
                RETURNING status""",
                (max_failures, str(error), time.time(), vehicle_id, case_id, worker),
            ).fetchone()
        return None if row is None else str(row[0])

    def retry(self, vehicle_id: str, case_id: str) -> CaseRecord:
        """Queue a ``failed`` case again (an operator's decision), with its counters reset; its
        last error is kept until it is reasoned, and the retry is counted (``retries``).

        Raises:
            StoreError: the case is unknown, or not failed (naming its state).
        """
        with self._tx() as conn:
            row = conn.execute(
                "SELECT status FROM cases WHERE vehicle_id = ? AND case_id = ?", (vehicle_id, case_id)
            ).fetchone()
            if row is None:
                raise StoreError(f"unknown case: {vehicle_id}/{case_id} is not stored")
            if row[0] != "failed":
                raise StoreError(
                    f"not failed: {vehicle_id}/{case_id} is {row[0]} (only a failed case is retried)"
                )
            conn.execute(
                """UPDATE cases SET status = 'queued', attempts = 0, failures = 0, retries = retries + 1,
                    queued_at = ? WHERE vehicle_id = ? AND case_id = ?""",
                (time.time(), vehicle_id, case_id),
            )
        record = self.get(vehicle_id, case_id)
        assert record is not None
        return record

    def release(self, vehicle_id: str, case_id: str, worker: str, note: str) -> bool:
        """Give ``worker``'s claim back without a result and without blaming the case (its
        reasoner could not reason anything: its subprocess would not start, say): queued again
        in its place, ``note`` recorded; the claim still counts towards :data:`MAX_CLAIMS`.

        Returns:
            False (nothing changed) if ``worker`` does not hold the claim.
        """
        key = (vehicle_id, case_id)
        with self._tx() as conn:
            cur = conn.execute(
                f"{_REQUEUE} WHERE vehicle_id = ? AND case_id = ? AND status = 'claimed' AND worker = ?",
                (*key, worker),
            )
            if cur.rowcount != 1:
                return False
            conn.execute(  # the note, unless the claims cap just failed it with its own reason
                "UPDATE cases SET error = ? WHERE vehicle_id = ? AND case_id = ? AND status = 'queued'",
                (str(note), *key),
            )
            return True

    def requeue_worker(self, worker: str) -> int:
        """Put every claim of ``worker`` (e.g. a worker that died) back in the queue; returns how many."""
        with self._tx() as conn:
            return conn.execute(f"{_REQUEUE} WHERE status = 'claimed' AND worker = ?", (worker,)).rowcount

    def requeue_expired(self, now: float | None = None) -> int:
        """Put every claim whose lease ended before ``now`` (default: the current time) back in the queue."""
        now = time.time() if now is None else float(now)
        with self._tx() as conn:
            return conn.execute(f"{_REQUEUE} WHERE status = 'claimed' AND lease_until < ?", (now,)).rowcount

    # ------------------------------------------------------------------------------ queries

    def get(self, vehicle_id: str, case_id: str) -> CaseRecord | None:
        """The record of a vehicle's case (with its reason, if reasoned), or None if not stored."""
        rows = self._query(
            f"{_RECORD_SELECT} WHERE c.vehicle_id = ? AND c.case_id = ?", (vehicle_id, case_id)
        )
        return CaseRecord(*rows[0]) if rows else None

    def find(self, case_id: str) -> list[CaseRecord]:
        """The records of every vehicle's case named ``case_id`` (usually one), oldest first."""
        rows = self._query(
            f"{_RECORD_SELECT} WHERE c.case_id = ? ORDER BY c.received_at, c.rowid", (case_id,)
        )
        return [CaseRecord(*row) for row in rows]

    def reason_json(self, vehicle_id: str, case_id: str) -> str | None:
        """The reason of a vehicle's case as JSON text, or None if it is not (yet) reasoned."""
        rows = self._query(
            "SELECT reason_json FROM reasons WHERE vehicle_id = ? AND case_id = ?", (vehicle_id, case_id)
        )
        return rows[0][0] if rows else None

    def list_cases(
        self,
        status: str | None = None,
        verdict: str | None = None,
        vehicle_id: str | None = None,
        limit: int = 1000,
    ) -> list[CaseRecord]:
        """Records matching every given filter, oldest received first, at most ``limit`` of them."""
        if status is not None and status not in STATUSES:
            raise ConfigError(f"bad argument: status = {status!r} is not one of {', '.join(STATUSES)}")
        if not (isinstance(limit, int) and limit >= 1):
            raise ConfigError(f"bad argument: limit = {limit!r} must be an integer >= 1")
        where, params = [], []
        for column, value in (("c.status", status), ("r.verdict", verdict), ("c.vehicle_id", vehicle_id)):
            if value is not None:
                where.append(f"{column} = ?")
                params.append(value)
        sql = _RECORD_SELECT
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY c.received_at, c.rowid LIMIT ?"
        return [CaseRecord(*row) for row in self._query(sql, (*params, limit))]

    def counts(self) -> dict[str, int]:
        """Number of cases in every status (zeros included), in :data:`STATUSES` order."""
        found = dict(self._query("SELECT status, COUNT(*) FROM cases GROUP BY status"))
        return {status: int(found.get(status, 0)) for status in STATUSES}

    def queue_length(self) -> int:
        """Number of queued cases."""
        return int(self._query("SELECT COUNT(*) FROM cases WHERE status = 'queued'")[0][0])

    def read_bytes(self, vehicle_id: str, case_id: str) -> bytes:
        """The stored bytes of a vehicle's case, checked against their hash.

        Raises:
            StoreError: the case is unknown, its file is missing, or the file's content no longer
                matches its hash.
        """
        rows = self._query(
            "SELECT sha256 FROM cases WHERE vehicle_id = ? AND case_id = ?", (vehicle_id, case_id)
        )
        if not rows:
            raise StoreError(f"unknown case: {vehicle_id}/{case_id} is not stored")
        sha256 = rows[0][0]
        path = self.path_of(sha256)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise StoreError(f"{FILE_MISSING}: case_id = {case_id!r} ({path})") from None
        if hashlib.sha256(data).hexdigest() != sha256:
            raise StoreError(f"corrupt file: case_id = {case_id!r} does not match its sha256 ({path})")
        return data

    # ---------------------------------------------------------------------------- reconcile

    def reconcile(
        self, read_meta: Callable[[bytes], CaseMeta], alive_workers: Iterable[str] = ()
    ) -> ReconcileReport:
        """Repair the store after a crash; run at start-up, before this root takes uploads.

        * every file in ``tmp/`` is removed (writes that never finished);
        * every ``cases/*/*.mcap`` without a row is hashed: if its name does not match its
          content it is moved to ``quarantine/``; else it is indexed (``queued``) with the
          metadata ``read_meta(bytes)`` gives, or quarantined if ``read_meta`` raises a
          :class:`~drarl_sumo.errors.DrarlError` or its case id is stored with other bytes;
        * rows whose file is missing become ``failed`` with error ``"file missing"`` (kept, not
          dropped, so the loss is visible);
        * claims of workers not in ``alive_workers`` go back to ``queued`` (no failure counted).

        Removing ``tmp/`` would break a :meth:`put` running at the same time in another process,
        hence "at start-up".
        """
        alive = set(alive_workers)
        tmp_removed = self._clear_tmp()
        indexed, quarantined = self._index_orphans(read_meta)
        missing = self._mark_missing()
        with self._tx() as conn:
            claims = conn.execute("SELECT rowid, worker FROM cases WHERE status = 'claimed'").fetchall()
            dead = [rowid for rowid, worker in claims if worker not in alive]
            for rowid in dead:
                conn.execute(f"{_REQUEUE} WHERE rowid = ?", (rowid,))
        return ReconcileReport(
            tmp_removed=tmp_removed,
            indexed=indexed,
            quarantined=quarantined,
            missing=missing,
            requeued=len(dead),
        )

    def _clear_tmp(self) -> int:
        removed = 0
        for entry in self.tmp_dir.iterdir():
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
            removed += 1
        if removed:
            fsync_dir(self.tmp_dir)
        return removed

    def _index_orphans(self, read_meta: Callable[[bytes], CaseMeta]) -> tuple[int, int]:
        """Index or quarantine every case file without a row; returns (indexed, quarantined)."""
        known = {row[0] for row in self._query("SELECT sha256 FROM cases")}
        indexed = quarantined = 0
        for path in sorted(self.cases_dir.glob(f"*/*{_SUFFIX}")):
            name = path.name[: -len(_SUFFIX)]
            if name in known and path.parent.name == name[:2]:
                continue
            data = path.read_bytes()
            sha256 = hashlib.sha256(data).hexdigest()
            good = sha256 == name and path.parent.name == sha256[:2]
            if good and self._index_file(path, data, sha256, read_meta):
                indexed += 1
            else:
                self._quarantine(path)
                quarantined += 1
        return indexed, quarantined

    def _index_file(
        self, path: Path, data: bytes, sha256: str, read_meta: Callable[[bytes], CaseMeta]
    ) -> bool:
        """Insert a row for a good unindexed file; False if it cannot be (unreadable, id conflict).

        Its ``received_at`` is the file's mtime, the closest record of when it was uploaded.
        """
        try:
            meta = read_meta(data)
        except DrarlError:
            return False
        try:
            with self._tx() as conn:
                if self._existing(conn, sha256, meta) is None:
                    self._insert(conn, sha256, len(data), meta, path.stat().st_mtime)
        except StoreConflict:
            return False
        return True

    def _mark_missing(self) -> int:
        """Mark every row whose file is gone ``failed`` / ``"file missing"``; returns how many changed."""
        with self._tx() as conn:
            rows = conn.execute("SELECT sha256, status, error FROM cases").fetchall()
            lost = [
                sha256
                for sha256, status, error in rows
                if not (status == "failed" and error == FILE_MISSING) and not self.path_of(sha256).exists()
            ]
            for sha256 in lost:
                conn.execute(
                    """UPDATE cases SET status = 'failed', worker = NULL, claimed_at = NULL,
                        lease_until = NULL, error = ? WHERE sha256 = ?""",
                    (FILE_MISSING, sha256),
                )
        return len(lost)
