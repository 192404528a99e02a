"""The service's roles: ingest (store owner), reasoner, router; ``drarl serve`` runs them.

* **ingest** owns the :class:`~drarl_sumo.service.store.CaseStore` (only this role touches the
  SQLite file, so reasoners may run anywhere). It answers ``drarl/ingest/*/*`` (validate with
  the same code as ``drarl case validate``, store, reply, then put ``drarl/events/cases/{id}``),
  ``drarl/reasons/*``, ``drarl/status`` and the reasoners' ``drarl/work/**`` queries. It watches
  the reasoners' liveliness tokens: the claims of a reasoner whose token goes away go back to
  the queue at once (and a claim whose lease runs out, too).
* **reasoner** keeps one reasoning subprocess (:mod:`~drarl_sumo.service.worker`, which loads
  the predictor once) and loops: claim a case over zenoh, reason it in the subprocess, hand the
  result in. A case that crashes the subprocess or exhausts its memory or time limit is handed
  in as failed with the cause (it counts against that case only); the reasoner itself stays up.
  The store decides who gets which case in one SQLite transaction, so two reasoners never get
  the same case; a result from a reasoner that lost its claim is dropped.
* **router**: a zenoh router and nothing else (a Python process can be one; ``zenohd`` is not
  needed).

Queries are answered on zenoh's threads; the work they do (a SQLite transaction, an fsync,
MCAP validation) takes milliseconds, and ingest runs on its own small thread pool so a burst of
uploads never blocks the other queryables. Every handler answers every query: an error reply
names the problem, and the service keeps serving.

Memory of the ingest role is bounded: an upload is validated within the case limits' bound
(``mcap_io``; ``tests/test_bombs.py`` asserts 100 MB of peak RSS for any bomb, 300 MB for the
largest valid case), at most two at once, and the uploads waiting for them hold at most
:data:`MAX_BACKLOG_BYTES` of payload (more get a ``busy, retry`` reply at once, which frees
zenoh's buffer). README ("Bounded memory") adds the parts up.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drarl_sumo.cases import DEFAULT_LIMITS, CaseLimits
from drarl_sumo.errors import CaseFormatError, ConfigError, DrarlError, ReasonFormatError
from drarl_sumo.reasons import ReasonRecord
from drarl_sumo.service import bus
from drarl_sumo.service.store import STATUSES, CaseMeta, CaseStore, meta_from_bytes
from drarl_sumo.service.worker import ReasoningWorker, WorkerLimits

#: Largest upload accepted by default [bytes].
DEFAULT_MAX_UPLOAD = 64 * 2**20
#: Uploads validated or waiting at once; more get a "busy, retry" error reply (bounded memory).
MAX_INGEST_BACKLOG = 32
#: Payload bytes of the uploads validated or waiting at once (one upload is always admitted).
MAX_BACKLOG_BYTES = 4 * DEFAULT_MAX_UPLOAD
#: How long a reasoner may hold a case before it goes back to the queue [s].
DEFAULT_LEASE_S = 600.0
log = logging.getLogger("drarl.service")


def _json_bytes(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


def _reply_json(query, key: str, obj: Any) -> None:
    import zenoh

    query.reply(key, _json_bytes(obj), encoding=zenoh.Encoding.APPLICATION_JSON)


def _reply_error(query, message: str, **extra: Any) -> None:
    import zenoh

    query.reply_err(_json_bytes({"error": message, **extra}), encoding=zenoh.Encoding.APPLICATION_JSON)


def _reply_failure(query, exc: BaseException, key: str = "") -> None:
    """The error reply of a handler that failed: a DrarlError names the problem; anything else
    is logged with its traceback and answered as an internal error (the service keeps serving)."""
    if not isinstance(exc, DrarlError):
        log.error("%s: internal error", key or query.key_expr, exc_info=exc)
    message = str(exc) if isinstance(exc, DrarlError) else f"internal error: {type(exc).__name__}: {exc}"
    with contextlib.suppress(Exception):  # the query may be gone already
        _reply_error(query, message, **({"key": key} if key else {}))


def _state(status: str) -> str:
    """The state a client sees: ``pending`` while queued or claimed, else the store's status."""
    return "pending" if status in ("queued", "claimed") else status


def worker_name() -> str:
    """A name for this process that is unique on the network: ``host-pid``."""
    host = "".join(c if c.isalnum() or c in "-_." else "-" for c in socket.gethostname())[:60] or "host"
    return f"{host}-{os.getpid()}"


def versions() -> dict[str, str]:
    """Versions of the project and the libraries the service speaks through."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for dist in ("drarl-sumo", "eclipse-zenoh", "torch"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = "unknown"
    return out


# ====================================================================================== ingest
#: Processes that validate uploads (decoding a case holds the GIL: in the ingest's own process
#: it would take one core and delay the reason queries answered there).
DEFAULT_VALIDATE_WORKERS = 2


def _validator_start(parent: int) -> None:
    """A validating process ends when the service does, however it ends (a kill -9 would leave
    ProcessPoolExecutor workers on: each holds the others' queue pipe open, so none reads an end
    of file). A thread checks the parent every 0.5 s. Pitfall: not PR_SET_PDEATHSIG, which the
    reasoning worker uses: it fires when the *thread* that spawned the process ends, and the
    pool spawns its workers from whichever thread submits (measured: a worker killed when an
    uploading thread finished, failing the uploads of the others)."""
    if os.getppid() != parent:  # the service died before this process got going
        os._exit(0)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


#: Longest a validation may take [s] (the limits bound a case's work to a few seconds).
VALIDATE_TIMEOUT_S = 120.0


class Validators:
    """Upload validation (:func:`~drarl_sumo.service.store.meta_from_bytes`, every check of
    ``drarl case validate``) in ``workers`` spawned processes; 0: in the calling thread.

    The pool starts with the first upload. Pitfall: when one worker dies (killed for memory, say)
    ``ProcessPoolExecutor`` breaks the whole pool and fails every upload in flight, not only
    the one that worker held. Validation has no side effects, so each of them is tried once more
    on a fresh pool: a case that kills its worker again gets an error reply, the others go on.
    A validation that takes longer than ``timeout_s`` ends the pool's processes (an error reply).
    """

    def __init__(self, workers: int, limits: CaseLimits, timeout_s: float = VALIDATE_TIMEOUT_S) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
            raise ConfigError(f"validate_workers = {workers!r} (must be an integer >= 0)")
        self.workers = workers
        self.limits = limits
        self.timeout_s = timeout_s
        self._lock = threading.Lock()
        self._pool: Any = None

    def __call__(self, data: bytes) -> CaseMeta:
        if self.workers == 0:
            return meta_from_bytes(data, limits=self.limits)
        from concurrent.futures import TimeoutError as FutureTimeout
        from concurrent.futures.process import BrokenProcessPool

        for attempt in range(2):
            pool = self._get_pool()
            try:
                return pool.submit(meta_from_bytes, data, limits=self.limits).result(timeout=self.timeout_s)
            except BrokenProcessPool:
                self._drop(pool, kill=False)
                if attempt:
                    raise CaseFormatError(
                        "validation failed: the process validating this upload ended before it was "
                        "done, twice (out of memory?); the case was not stored"
                    ) from None
            except FutureTimeout:
                self._drop(pool, kill=True)
                raise CaseFormatError(
                    f"validation failed: it took longer than {self.timeout_s:g} s; the case was not stored"
                ) from None
        raise AssertionError("unreachable")

    def _drop(self, pool, *, kill: bool) -> None:
        with self._lock:
            if self._pool is pool:
                self._pool = None
        if kill:
            for proc in list(getattr(pool, "_processes", {}).values()):
                proc.kill()
        pool.shutdown(wait=False, cancel_futures=True)

    def _get_pool(self):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with self._lock:
            if self._pool is None:  # spawn: a fork of a process running zenoh's threads is unsafe
                self._pool = ProcessPoolExecutor(
                    self.workers,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=_validator_start,
                    initargs=(os.getpid(),),
                )
            return self._pool

    def close(self, grace_s: float = 5.0) -> None:
        """End the pool: validations in flight get ``grace_s`` to finish, then the workers are
        killed. Pitfall: not ``shutdown(wait=True)``: a worker that died while idle may have held
        the pool's call-queue lock, and then the others never read their stop sentinel, and the
        shutdown waits forever (seen: the service's stop hung; ``tests/test_validators.py``)."""
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is None:
            return
        workers = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        deadline = time.monotonic() + grace_s
        for proc in workers:
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.kill()
                proc.join(5.0)


@dataclass
class IngestRole:
    """The store owner: ingest, reason queries, status and the reasoners' work queue.

    Args:
        session: an open zenoh session.
        data_dir: the case store's folder.
        max_upload_bytes: uploads over this size are refused.
        limits: the case limits of the validation.
        lease_s: reasoner claim lease.
        name: this process's name (liveliness token).
        max_backlog_bytes: payload bytes of the uploads in flight (validated or waiting).
        validate_workers: processes validating uploads (0: the ingest's own threads).
    """

    session: Any
    data_dir: Path
    max_upload_bytes: int = DEFAULT_MAX_UPLOAD
    limits: CaseLimits = DEFAULT_LIMITS
    lease_s: float = DEFAULT_LEASE_S
    name: str = field(default_factory=worker_name)
    max_backlog_bytes: int = MAX_BACKLOG_BYTES
    validate_workers: int = DEFAULT_VALIDATE_WORKERS
    jobs_config: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from drarl_sumo.service.job_service import JobService

        self.started = time.time()
        self.versions = versions()  # read once: installed packages do not change under a process
        self.store = CaseStore(self.data_dir, exclusive=True)
        roles = self._alive()
        alive = {name for role, name in roles if role == "reasoner"}
        self.reconciled = self.store.reconcile(
            lambda data: meta_from_bytes(data, limits=self.limits), alive_workers=alive
        )
        self._validate = Validators(self.validate_workers, self.limits)
        # threads that wait on the validators, store the file and reply (the backlog bounds them)
        self._pool = ThreadPoolExecutor(
            max_workers=max(2, 2 * self.validate_workers), thread_name_prefix="ingest"
        )
        self._backlog_lock = threading.Lock()
        self._backlog = [0, 0]  # uploads in flight, their payload bytes
        self._stop = threading.Event()
        s = self.session
        self._handles = [
            s.declare_queryable(bus.INGEST_ALL, self._on_ingest),
            s.declare_queryable(bus.REASONS_ALL, self._on_reasons),
            s.declare_queryable(bus.STATUS, self._on_status),
            s.declare_queryable(bus.WORK_CLAIM, self._on_claim),
            s.declare_queryable(bus.WORK_DONE_ALL, self._on_done),
            s.declare_queryable(bus.RETRY_ALL, self._on_retry),
            s.liveliness().declare_subscriber(f"{bus.PREFIX}/alive/reasoner/*", self._on_liveliness),
            s.liveliness().declare_token(bus.alive_key("ingest", self.name)),
        ]
        try:
            self.jobs = JobService(s, self.store, **self.jobs_config)
            self.jobs.sweep({name for role, name in roles if role == "trainer"})
        except BaseException:
            for handle in self._handles:
                handle.undeclare()
            self.store.close()
            raise
        self._sweeper = threading.Thread(target=self._sweep, name="lease-sweeper", daemon=True)
        self._sweeper.start()

    # --------------------------------------------------------------------------- helpers
    def _alive(self) -> list[tuple[str, str]]:
        out = []
        for reply in self.session.liveliness().get(bus.ALIVE_ALL, timeout=1.0):
            if reply.ok is not None:
                parsed = bus.parse_alive_key(str(reply.ok.key_expr))
                if parsed is not None:
                    out.append(parsed)
        return out

    def _sweep(self) -> None:
        while not self._stop.wait(5.0):
            try:
                self.store.requeue_expired()
                self.jobs.sweep()
            except Exception:  # never let the sweeper die: log, and try again in 5 s
                if not self._stop.is_set():
                    log.exception("lease sweeper")

    def close(self) -> None:
        """Stop answering, finish the uploads in flight, close the store."""
        self._stop.set()
        self.jobs.close()
        for handle in self._handles:
            handle.undeclare()
        self._pool.shutdown(wait=True)
        self._validate.close()
        self.store.close()

    # ---------------------------------------------------------------------------- ingest
    def _admit(self, size: int) -> bool:
        """Take a backlog slot for an upload of ``size`` payload bytes (False: busy)."""
        with self._backlog_lock:
            count, held = self._backlog
            if count >= MAX_INGEST_BACKLOG or (count and held + size > self.max_backlog_bytes):
                return False
            self._backlog[:] = [count + 1, held + size]
            return True

    def _release(self, size: int) -> None:
        with self._backlog_lock:
            self._backlog[0] -= 1
            self._backlog[1] -= size

    def _on_ingest(self, query) -> None:
        size = 0 if query.payload is None else len(query.payload)
        if not self._admit(size):
            with query:  # answered at once: zenoh frees the payload
                _reply_error(query, "busy: too many uploads in progress, retry shortly")
            return
        try:
            self._pool.submit(self._ingest_one, query, size)
        except RuntimeError:  # shutting down
            self._release(size)
            with query:
                _reply_error(query, "service is shutting down")

    def _ingest_one(self, query, size: int) -> None:
        try:
            self._ingest(query)
        finally:
            self._release(size)

    def _ingest(self, query) -> None:
        with query:
            key = str(query.key_expr)
            try:
                vehicle_id, case_id = bus.parse_ingest_key(key)
                size = 0 if query.payload is None else len(query.payload)
                if size > self.max_upload_bytes:  # before copying it out of zenoh's buffer
                    raise ConfigError(
                        f"upload too large: {size} bytes > the limit of {self.max_upload_bytes} bytes"
                    )
                data = b"" if query.payload is None else query.payload.to_bytes()
                if not data:
                    raise ConfigError("empty upload: the payload must be the case's MCAP bytes")
                meta = self._validate(data)
                if meta.case_id != case_id:
                    raise ConfigError(
                        f"case_id in the key is {case_id!r} but the MCAP's metadata says {meta.case_id!r}"
                    )
                if meta.vehicle_id != vehicle_id:
                    raise ConfigError(
                        f"vehicle_id in the key is {vehicle_id!r} but the MCAP's metadata says "
                        f"{meta.vehicle_id!r}"
                    )
                result = self.store.put(data, meta)
            except DrarlError as exc:
                log.info("ingest refused %s: %s", key, exc)
                _reply_error(query, str(exc), key=key)
                return
            except Exception as exc:  # never let one upload take the service down
                log.exception("ingest %s: internal error", key)
                _reply_error(query, f"internal error: {type(exc).__name__}: {exc}", key=key)
                return
            answer = {
                "case_id": result.case_id,
                "vehicle_id": result.vehicle_id,
                "status": result.status,
                "sha256": result.sha256,
            }
            if result.status == "duplicate" and result.state == "failed":
                answer.update(state="failed", error=result.error)  # it will not be reasoned by itself
            _reply_json(query, key, answer)
        log.info("ingest %s from %s: %s", result.case_id, vehicle_id, result.status)
        if result.status == "stored":
            event = {"case_id": result.case_id, "vehicle_id": result.vehicle_id}
            self.session.put(bus.case_event_key(result.vehicle_id, result.case_id), _json_bytes(event))

    # --------------------------------------------------------------------------- reasons
    def _on_reasons(self, query) -> None:
        with query:
            key = str(query.key_expr)
            try:
                vehicle_id, case_id = bus.parse_case_key(key, "reasons")
                if vehicle_id is not None and case_id is not None:
                    record = self.store.get(vehicle_id, case_id)
                    records = [] if record is None else [record]
                elif case_id is not None:  # drarl/reasons/*/{case_id}: that id, any vehicle
                    records = self.store.find(case_id)
                else:
                    self._list(query, bus.parse_parameters(str(query.parameters)), vehicle_id)
                    return
                if not records:
                    _reply_error(query, "unknown case", case_id=case_id, vehicle_id=vehicle_id)
                for record in records:
                    self._reply_record(query, record)
            except Exception as exc:
                _reply_failure(query, exc, key)

    @staticmethod
    def _reply_record(query, record) -> None:
        rkey = bus.reason_key(record.vehicle_id, record.case_id)
        if record.reason_json is not None:
            query.reply(rkey, record.reason_json.encode())
        else:
            _reply_json(
                query,
                rkey,
                {
                    "case_id": record.case_id,
                    "vehicle_id": record.vehicle_id,
                    "state": _state(record.status),
                    "error": record.error,
                },
            )

    def _list(self, query, params: dict[str, str], vehicle_id: str | None = None) -> None:
        import zenoh

        asked = zenoh.KeyExpr(str(query.key_expr))
        unknown = sorted(set(params) - {"verdict", "vehicle", "state", "limit"})
        if unknown:
            raise ConfigError(f"unknown selector parameters {unknown} (verdict, vehicle, state, limit)")
        try:
            limit = int(params.get("limit", "1000"))
        except ValueError:
            raise ConfigError(f"limit = {params['limit']!r} (expected an integer)") from None
        state = params.get("state", "reasoned")
        statuses = {"pending": ("queued", "claimed"), "all": (None,)}.get(state, (state,))
        for status in statuses:
            if status is not None and status not in STATUSES:
                raise ConfigError(f"state = {state!r} (one of pending, all, {', '.join(STATUSES)})")
            records = self.store.list_cases(
                status=status,
                verdict=params.get("verdict"),
                vehicle_id=vehicle_id or params.get("vehicle"),
                limit=limit,
            )
            for record in records:
                rkey = bus.reason_key(record.vehicle_id, record.case_id)
                if asked.intersects(zenoh.KeyExpr(rkey)):  # e.g. drarl/reasons/av-1/case-1*
                    self._reply_record(query, record)

    def _on_status(self, query) -> None:
        with query:
            try:
                alive = self._alive()
                _reply_json(
                    query,
                    bus.STATUS,
                    {
                        "counts": self.store.counts(),
                        "queue_length": self.store.queue_length(),
                        "jobs": self.jobs.registry.counts(),
                        "versions": self.versions,
                        "uptime_s": round(time.time() - self.started, 3),
                        "roles": sorted({f"{r}/{n}" for r, n in alive}),
                        "reconciled_at_start": vars(self.reconciled),
                    },
                )
            except Exception as exc:
                _reply_failure(query, exc)

    # ------------------------------------------------------------------------------ work
    def _on_claim(self, query) -> None:
        claim = None
        worker = ""
        with query:
            try:
                worker = bus.parse_parameters(str(query.parameters)).get("worker", "")
                claim = self.store.claim(worker, lease_s=self.lease_s)
                if claim is None:
                    query.reply(bus.WORK_CLAIM, b"", attachment=_json_bytes({"case_id": None}))
                    return
                try:
                    data = self.store.read_bytes(claim.vehicle_id, claim.case_id)
                except (DrarlError, OSError) as exc:  # its file is gone or unreadable: no reasoner can help
                    self.store.fail(claim.vehicle_id, claim.case_id, worker, str(exc), max_failures=1)
                    log.error("case %s/%s failed: %s", claim.vehicle_id, claim.case_id, exc)
                    claim = None
                    query.reply(bus.WORK_CLAIM, b"", attachment=_json_bytes({"case_id": None}))
                    return
                head = {
                    "case_id": claim.case_id,
                    "vehicle_id": claim.vehicle_id,
                    "attempts": claim.attempts,
                    "failures": claim.failures,
                    "lease_s": self.lease_s,
                }
                query.reply(bus.WORK_CLAIM, data, attachment=_json_bytes(head))
            except Exception as exc:
                if claim is not None:  # the worker never got it: back to the queue at once
                    with contextlib.suppress(Exception):
                        self.store.requeue_worker(worker)
                _reply_failure(query, exc)

    def _on_done(self, query) -> None:
        with query:
            key = str(query.key_expr)
            try:
                vehicle_id, case_id = bus.parse_case_key(key, "work/done")
                if vehicle_id is None or case_id is None:
                    raise ConfigError(f"key {key!r}: a vehicle id and a case id, not a wildcard")
                params = bus.parse_parameters(str(query.parameters))
                worker = params.get("worker", "")
                if "release" in params:  # the reasoner could not reason anything: not the case's fault
                    note = query.payload.to_string() if query.payload is not None else "released"
                    released = self.store.release(vehicle_id, case_id, worker, note)
                    log.warning("case %s/%s given back by %s: %s", vehicle_id, case_id, worker, note)
                    _reply_json(query, key, {"accepted": released, "status": "queued"})
                    return
                if "error" in params:
                    body = query.payload.to_string() if query.payload is not None else params["error"]
                    status = self.store.fail(vehicle_id, case_id, worker, body or "reasoning failed")
                    if status == "failed":
                        log.error("case %s/%s failed: %s", vehicle_id, case_id, body)
                    _reply_json(query, key, {"accepted": status is not None, "status": status})
                    return
                reason_json = query.payload.to_string() if query.payload is not None else ""
                reason = ReasonRecord.from_json(json.loads(reason_json))  # stored as sent, once checked
                if reason.case_id != case_id:
                    raise ReasonFormatError(f"case_id = {reason.case_id!r} but the key names {case_id!r}")
                predictor = params.get("predictor", "unknown")
                ok = self.store.complete(vehicle_id, case_id, worker, reason.verdict, reason_json, predictor)
                _reply_json(query, key, {"accepted": ok})
            except (ValueError, KeyError, TypeError, ReasonFormatError) as exc:  # a malformed reason
                _reply_error(query, f"bad reason: {type(exc).__name__}: {exc}", key=key)
                return
            except Exception as exc:
                _reply_failure(query, exc, key)
                return
        if ok:
            self.session.put(bus.reason_event_key(vehicle_id, case_id), reason_json.encode())
            try:  # after the reply and the event: an automatic job's trouble is the job's, not the reason's
                self.jobs.on_reasoned(reason.verdict)
            except Exception:
                log.exception("automatic retrain job after %s/%s", vehicle_id, case_id)

    def _on_retry(self, query) -> None:
        """An operator queues a failed case again (``drarl case retry``); the ACL decides who may."""
        with query:
            key = str(query.key_expr)
            try:
                vehicle_id, case_id = bus.parse_case_key(key, "admin/retry")
                if case_id is None:
                    raise ConfigError(f"key {key!r}: name the case (the vehicle may be *)")
                if vehicle_id is None:
                    found = self.store.find(case_id)
                    if len(found) != 1:
                        vehicles = ", ".join(r.vehicle_id for r in found) or "none"
                        raise ConfigError(
                            f"case {case_id!r} is stored for {len(found)} vehicles ({vehicles}): "
                            "name the vehicle"
                        )
                    vehicle_id = found[0].vehicle_id
                record = self.store.retry(vehicle_id, case_id)
                log.warning(
                    "case %s/%s queued again by an operator (retry %d)", vehicle_id, case_id, record.retries
                )
                rkey = bus.retry_key(vehicle_id, case_id)
                answer = {
                    "case_id": case_id,
                    "vehicle_id": vehicle_id,
                    "state": "pending",
                    "retries": record.retries,
                }
                _reply_json(query, rkey, answer)
            except Exception as exc:
                _reply_failure(query, exc, key)
                return
        self.session.put(bus.case_event_key(vehicle_id, case_id), _json_bytes(answer))

    def _on_liveliness(self, sample) -> None:
        import zenoh

        if sample.kind != zenoh.SampleKind.DELETE:
            return
        parsed = bus.parse_alive_key(str(sample.key_expr))
        if parsed is not None and parsed[0] == "reasoner":
            try:
                self.store.requeue_worker(parsed[1])
            except Exception:  # closing: reconcile requeues it at the next start
                log.exception("requeue of %s", parsed[1])


# ==================================================================================== reasoner


@dataclass
class ReasonerRole:
    """A reasoning worker: claims cases over zenoh, reasons them in its subprocess
    (:class:`~drarl_sumo.service.worker.ReasoningWorker`) and hands in their reasons.

    Args:
        session: an open zenoh session (reaching an ingest role).
        predictor: predictor.pt path; loaded once by the subprocess.
        config: ``ReasonConfig`` fields (default: the calibrated defaults).
        name: this worker's name (unique on the network).
        idle_s: longest pause between claims when the queue is empty.
        limits: memory and time limits of one case in the subprocess.
    """

    session: Any
    predictor: Path
    config: dict[str, Any] = field(default_factory=dict)
    name: str = field(default_factory=worker_name)
    idle_s: float = 1.0
    limits: WorkerLimits = field(default_factory=WorkerLimits)

    def __post_init__(self) -> None:
        self.predictor_id = hashlib.sha256(Path(self.predictor).read_bytes()).hexdigest()[:16]
        self.worker = ReasoningWorker(Path(self.predictor), dict(self.config or {}), self.limits)
        self.worker.start()  # a predictor that cannot load stops the role here, not on a case
        self.reasoned = 0
        self.failed = 0
        self._warned_lease = False
        self._wake = threading.Event()
        self._stop = threading.Event()
        try:
            self._handles = [
                self.session.declare_subscriber(bus.CASE_EVENTS, lambda _s: self._wake.set()),
                self.session.liveliness().declare_token(bus.alive_key("reasoner", self.name)),
            ]
        except BaseException:
            self.worker.close()  # no subprocess outlives a role that did not start
            raise

    def stop(self) -> None:
        """Ask :meth:`run` to return after the case in hand."""
        self._stop.set()
        self._wake.set()

    def close(self) -> None:
        for handle in self._handles:
            handle.undeclare()
        self.worker.close()

    def _claim(self) -> tuple[dict[str, Any], bytes] | None:
        for reply in self.session.get(f"{bus.WORK_CLAIM}?worker={self.name}", timeout=10.0):
            if reply.ok is None:
                continue
            head = json.loads(reply.ok.attachment.to_bytes()) if reply.ok.attachment is not None else {}
            if head.get("case_id"):
                return head, reply.ok.payload.to_bytes()
        return None

    def _hand_in(
        self, vehicle_id: str, case_id: str, body: bytes, error: bool, lease_s: float, kind: str = ""
    ) -> None:
        """Hand a result in (``kind`` ``release``: give the claim back, no result); while the
        ingest role is away (restarting), retry until the claim's lease runs out (after that the
        case is someone else's: the result would be dropped)."""
        kind = kind or ("error" if error else "")
        params = f"worker={self.name};predictor={self.predictor_id}" + (f";{kind}" if kind else "")
        deadline = time.monotonic() + lease_s
        while time.monotonic() < deadline:
            for reply in self.session.get(
                f"{bus.work_done_key(vehicle_id, case_id)}?{params}", payload=body, timeout=10.0
            ):
                if reply.ok is not None:
                    return
                if reply.err is not None and "Timeout" not in reply.err.payload.to_string():
                    log.error(
                        "reasoner %s: %s refused: %s", self.name, case_id, reply.err.payload.to_string()
                    )
                    return  # an answer, if a refusal: retrying would not change it
            if self._stop.wait(1.0):
                return
        log.warning("reasoner %s: the result of %s was not taken within its lease", self.name, case_id)

    def work_one(self) -> bool:
        """Claim, reason and hand in one case; False when the queue was empty."""
        got = self._claim()
        if got is None:
            return False
        head, data = got
        case_id, vehicle_id = str(head["case_id"]), str(head["vehicle_id"])
        lease_s = float(head.get("lease_s", DEFAULT_LEASE_S))
        if self.limits.timeout_s >= lease_s and not self._warned_lease:
            log.warning(
                "reasoner %s: worker_timeout_s %g >= the claim lease %g s: a slow case is claimed again "
                "before its verdict",
                self.name,
                self.limits.timeout_s,
                lease_s,
            )
            self._warned_lease = True
        try:
            ok, text = self.worker.reason_case(data)
        except (RuntimeError, OSError, ValueError) as exc:
            # the subprocess would not start or spoke garbage: this reasoner is broken, not the case
            log.error("reasoner %s: cannot reason %s/%s: %s", self.name, vehicle_id, case_id, exc)
            self._hand_in(vehicle_id, case_id, str(exc).encode(), False, lease_s, kind="release")
            self._stop.wait(5.0)  # back off: a worker that cannot start now may start later
            return True
        if not ok and self._stop.is_set():
            # stopping (SIGTERM to the process group, say): whatever ended the subprocess is not
            # the case's fault; the claim goes back to the queue when this role's token goes
            log.warning("reasoner %s: stopped while reasoning %s/%s", self.name, vehicle_id, case_id)
            return True
        self._hand_in(vehicle_id, case_id, text.encode(), not ok, lease_s)
        if ok:
            self.reasoned += 1
            log.info("reasoned %s/%s by %s: %s", vehicle_id, case_id, self.name, json.loads(text)["verdict"])
        else:
            self.failed += 1
            log.warning("reasoner %s: case %s/%s failed: %s", self.name, vehicle_id, case_id, text)
        return True

    def run(self, until: Callable[[], bool] | None = None) -> None:
        """Work until :meth:`stop` (or ``until()`` is true)."""
        while not self._stop.is_set() and not (until is not None and until()):
            if not self.work_one():
                self._wake.wait(self.idle_s)
                self._wake.clear()


# ====================================================================================== serve


@dataclass(frozen=True)
class ServeConfig:
    """``drarl serve`` settings (``services/drarl.toml`` plus command-line overrides).

    Attributes:
        role: ``all`` (router + ingest + one reasoner, the embedded default), ``router``,
            ``ingest`` or ``reasoner``.
        data: the case store's folder (ingest).
        bus: how to join zenoh.
        max_upload_bytes: ingest size limit.
        predictor: reasoner predictor (None: the shipped one).
        reason: ``ReasonConfig`` fields for the reasoner.
        lease_s: reasoner claim lease.
        allow_no_crc: accept uploads written without MCAP CRCs (ingest).
        worker: memory and time limits of the reasoner's subprocess.
        jobs: the ingest's :class:`~drarl_sumo.service.job_service.JobService` settings
            (``gate``: a GateConfig, ``lease_s``, ``retrain_every``, ``auto_job``).
        trainer_dir: where the trainer unpacks and runs its jobs.
        trainer_in_all: whether role ``all`` runs a trainer (role ``trainer`` always does).
        validate_workers: processes validating uploads (ingest; 0: in the ingest process).
    """

    role: str = "all"
    data: Path = Path("data/service")
    bus: bus.BusConfig = field(default_factory=bus.embedded)
    max_upload_bytes: int = DEFAULT_MAX_UPLOAD
    predictor: Path | None = None
    reason: dict[str, Any] = field(default_factory=dict)
    lease_s: float = DEFAULT_LEASE_S
    allow_no_crc: bool = False
    worker: WorkerLimits = field(default_factory=WorkerLimits)
    jobs: dict[str, Any] = field(default_factory=dict)
    trainer_dir: Path = Path("data/trainer")
    trainer_in_all: bool = True
    validate_workers: int = DEFAULT_VALIDATE_WORKERS


SERVE_ROLES = ("all", "router", "ingest", "reasoner", "trainer")


def _log_to_stdout() -> None:
    if not log.handlers:
        handler = logging.StreamHandler(sys.stdout)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)


@dataclass
class _Running:
    """The roles one ``serve`` process runs (None where the role is not run)."""

    ingest: IngestRole | None = None
    reasoner: ReasonerRole | None = None
    trainer: Any = None
    token: Any = None

    def stop(self) -> None:
        for part in (self.reasoner, self.trainer):
            if part is not None:
                part.stop()

    def close(self) -> None:
        for part in (self.trainer, self.reasoner, self.ingest):
            if part is not None:
                part.close()
        if self.token is not None:
            self.token.undeclare()


def _start(config: ServeConfig, session, running: _Running) -> None:
    from drarl_sumo.reasoning.shipped import resolve_predictor

    if config.role == "router":
        running.token = session.liveliness().declare_token(bus.alive_key("router", worker_name()))
    if config.role in ("all", "ingest"):
        limits = dataclasses.replace(
            DEFAULT_LIMITS, max_bytes=config.max_upload_bytes, require_crcs=not config.allow_no_crc
        )
        running.ingest = IngestRole(
            session,
            Path(config.data),
            config.max_upload_bytes,
            limits=limits,
            lease_s=config.lease_s,
            jobs_config=dict(config.jobs),
            validate_workers=config.validate_workers,
        )
        log.info(
            "store %s: %s at start; %s",
            config.data,
            vars(running.ingest.reconciled),
            running.ingest.store.counts(),
        )
    if config.role in ("all", "reasoner"):
        running.reasoner = ReasonerRole(
            session, resolve_predictor(config.predictor), dict(config.reason), limits=config.worker
        )
    if config.role == "trainer" or (config.role == "all" and config.trainer_in_all):
        from drarl_sumo.service.trainer import TrainerRole

        running.trainer = TrainerRole(session, Path(config.trainer_dir))


def serve(config: ServeConfig, *, ready: Callable[[str], None] | None = None) -> int:
    """Run the roles of ``config`` until SIGTERM or SIGINT, then shut down cleanly.

    ``ready`` is called with a one-line summary once everything is declared.
    """
    if config.role not in SERVE_ROLES:
        raise ConfigError(f"role = {config.role!r} (one of {', '.join(SERVE_ROLES)})")
    if config.role == "all" and config.worker.timeout_s >= config.lease_s:
        raise ConfigError(
            f"worker_timeout_s = {config.worker.timeout_s:g} must be below lease_s = {config.lease_s:g} "
            "(else a slow case is claimed again before its verdict)"
        )
    stop = threading.Event()
    running = _Running()

    def on_signal(signum, _frame) -> None:
        stop.set()
        running.stop()

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    _log_to_stdout()
    session = config.bus.open()
    try:
        _start(config, session, running)
        where = ", ".join(config.bus.listen or config.bus.connect or ())
        if ready is not None:
            ready(f"drarl serve: role {config.role} on {where or 'zenoh defaults'}, data {config.data}")
        loops = [r for r in (running.trainer, running.reasoner) if r is not None]
        threads = [
            threading.Thread(target=r.run, kwargs={"until": stop.is_set}, daemon=True) for r in loops[:-1]
        ]
        for t in threads:  # the trainer beside a reasoner (`all`) runs in a thread of its own
            t.start()
        if loops:
            loops[-1].run(until=stop.is_set)
        else:
            stop.wait()
        running.stop()
        for t in threads:
            t.join(timeout=30.0)
    finally:
        running.close()
        session.close()
        for sig, handler in old.items():
            signal.signal(sig, handler)
        log.info("drarl serve: role %s stopped", config.role)
    return 0
