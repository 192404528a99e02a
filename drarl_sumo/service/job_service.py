"""The store role's side of retrain jobs: submissions, job and policy queries, the trainers' queue.

:class:`JobService` runs inside the ingest role (the only process that opens the store) and
answers the keys of :mod:`drarl_sumo.service.bus` under ``drarl/jobs/**``,
``drarl/policies/**``, ``drarl/admin/publish/*`` and ``drarl/work/jobs/**``. Trainers
(:mod:`drarl_sumo.service.trainer`) claim jobs the way reasoners claim cases: one SQLite
transaction per claim, a lease that every progress report renews, and a liveliness token whose
loss gives the job back at once (the next trainer resumes it from its last checkpoint).

What a trainer gets with its claim: an archive of the cases' reasons (``reasons.jsonl``,
``heldout.jsonl``) and the base policy's files (``base/``), and the job JSON as attachment with
the names of its inputs. It then fetches each input from ``drarl/work/jobs/input/{job_id}``: the
training cases (``cases/...``) and the held-out ones (``heldout/...``) one message each (a case
is at most the upload limit, below the router's message size), and a resumed job's last
checkpoint (``checkpoint``) in parts of :data:`~drarl_sumo.service.jobs.CHUNK_BYTES`. Only the
trainer that holds the job gets them.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import tarfile
import threading
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import unquote

from drarl_sumo.errors import ConfigError, DrarlError
from drarl_sumo.service import bus
from drarl_sumo.service.jobs import (
    CHUNK_BYTES,
    JOB_STATES,
    MAX_ARCHIVE_BYTES,
    POLICY_STATES,
    GateConfig,
    JobRecord,
    JobRegistry,
    JobSpec,
)
from drarl_sumo.service.server import _json_bytes, _reply_error, _reply_failure, _reply_json

log = logging.getLogger("drarl.service")
#: How long a trainer may go without a progress report before its job goes back to the queue [s].
DEFAULT_JOB_LEASE_S = 900.0


def _reply_payload(query, key: str, meta: Any, payload: bytes) -> None:
    """A reply whose payload is bytes (an archive, a case) and whose attachment is ``meta``'s JSON."""
    query.reply(key, payload, attachment=_json_bytes(meta))


def _selector(query, allowed: tuple[str, ...], states: tuple[str, ...]) -> tuple[dict[str, str], str | None]:
    """A listing's selector parameters (only ``allowed`` ones) and its ``state`` (checked), if any."""
    params = bus.parse_parameters(str(query.parameters))
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise ConfigError(f"unknown selector parameters {unknown} ({', '.join(allowed)})")
    state = params.get("state") or None
    if state is not None and state not in states:
        raise ConfigError(f"state = {state!r} (one of {', '.join(states)})")
    return params, state


def _named(key: str, prefix: str) -> str:
    """The job id of ``drarl/{prefix}/{job_id}`` (a wildcard is refused: name the job)."""
    job_id = bus.parse_one(key, prefix)
    if job_id is None:
        raise ConfigError(f"key {key!r}: name the job")
    return job_id


def _add(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = len(data), 0, 0o644
    tar.addfile(info, io.BytesIO(data))


@dataclass
class JobService:
    """Jobs and policies on the bus (see the module doc).

    Args:
        session: the ingest role's zenoh session.
        store: its open :class:`~drarl_sumo.service.store.CaseStore`.
        gate: how candidates are gated (sent to the trainer with every job).
        lease_s: trainer lease (renewed by every progress report).
        retrain_every: queue an automatic job after this many new policy-failure reasons (0: off).
        auto_job: the JSON of those automatic jobs (a :class:`JobSpec`).
    """

    session: Any
    store: Any
    gate: GateConfig = field(default_factory=GateConfig)
    lease_s: float = DEFAULT_JOB_LEASE_S
    retrain_every: int = 0
    auto_job: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if (
            isinstance(self.retrain_every, bool)
            or not isinstance(self.retrain_every, int)
            or self.retrain_every < 0
        ):
            raise ConfigError(f"retrain_every = {self.retrain_every!r} (must be an integer >= 0; 0: off)")
        if self.retrain_every:
            JobSpec.from_json(self.auto_job)  # a bad automatic job stops the start, not the 50th reason
        self.registry = JobRegistry(self.store)
        if self.retrain_every:
            self.registry.policy_failures_since_auto_job()  # counting starts now (kept in the store)
        self._count_lock = threading.Lock()
        s = self.session
        self._handles = [
            s.declare_queryable(bus.JOBS_ALL, self._on_jobs),
            s.declare_queryable(bus.POLICIES_ALL, self._on_policies),
            s.declare_queryable(bus.PUBLISH_ALL, self._on_publish),
            s.declare_queryable(bus.JOB_CLAIM, self._on_claim),
            s.declare_queryable(bus.JOB_PROGRESS_ALL, self._on_progress),
            s.declare_queryable(bus.JOB_DONE_ALL, self._on_done),
            s.declare_queryable(bus.JOB_INPUT_ALL, self._on_input),
            s.liveliness().declare_subscriber(f"{bus.PREFIX}/alive/trainer/*", self._on_liveliness),
        ]

    def close(self) -> None:
        for handle in self._handles:
            handle.undeclare()

    # ------------------------------------------------------------------------- events
    def _event(self, job: JobRecord | None) -> None:
        if job is None:
            return
        event = {
            "job_id": job.job_id,
            "state": job.state,
            "frames": job.frames_done,
            "total": job.frames_total,
            "candidate_version": job.candidate_version,
            "error": job.error,
        }
        with contextlib.suppress(Exception):
            self.session.put(bus.job_event_key(job.job_id), _json_bytes(event))

    def submit(self, spec: JobSpec, *, auto: bool = False) -> JobRecord:
        job = self.registry.submit(spec, self.gate, auto=auto)
        log.info(
            "job %s queued%s: %s on %s from %s, %d training and %d held-out cases",
            job.job_id,
            " (automatic)" if auto else "",
            spec.method,
            job.net,
            job.base_version,
            len(job.cases),
            len(job.heldout),
        )
        self._event(job)
        return job

    def on_reasoned(self, verdict: str) -> None:
        """After a new reason: once ``retrain_every`` policy-failure reasons have landed since the
        last automatic job (or since automatic jobs were first on), queue one. Counted from the
        store, so an ingest restart loses no count."""
        if not self.retrain_every or verdict != "policy_failure":
            return
        with self._count_lock:
            if self.registry.policy_failures_since_auto_job() < self.retrain_every:
                return
            try:
                self.submit(JobSpec.from_json(self.auto_job), auto=True)
            except DrarlError as exc:
                log.warning("automatic retrain job not queued: %s", exc)

    def sweep(self, alive_trainers: set[str] | None = None) -> None:
        """Give back the jobs of trainers whose lease ran out (called by the ingest's sweeper)."""
        for job_id in self.registry.requeue_expired(alive_trainers):
            log.warning("job %s: its trainer is gone, back in the queue", job_id)
            self._event(self.registry.job(job_id))

    # ---------------------------------------------------------------------- jobs keys
    def _on_jobs(self, query) -> None:
        with query:
            key = str(query.key_expr)
            try:
                if key == bus.JOBS_SUBMIT:
                    raw = query.payload.to_bytes() if query.payload is not None else b""
                    if not raw:
                        raise ConfigError("empty job: the payload must be the job's JSON")
                    try:
                        data = json.loads(raw)
                    except (ValueError, UnicodeDecodeError) as exc:
                        raise ConfigError(f"the job is not JSON: {exc}") from None
                    job = self.submit(JobSpec.from_json(data))
                    _reply_json(query, bus.JOBS_SUBMIT, job.to_json())  # a reply must match the query's key
                    return
                job_id = bus.parse_one(key, "jobs")
                if job_id is not None:
                    job = self.registry.job(job_id)
                    if job is None:
                        _reply_error(query, "unknown job", job_id=job_id)
                        return
                    _reply_json(query, bus.job_key(job_id), job.to_json())
                    return
                params, state = _selector(query, ("state", "limit"), JOB_STATES)
                try:
                    limit = int(params.get("limit", "1000"))
                except ValueError:
                    raise ConfigError(f"limit = {params['limit']!r} (expected an integer)") from None
                for job in self.registry.jobs(state=state, limit=max(1, limit)):
                    _reply_json(query, bus.job_key(job.job_id), job.to_json())
            except Exception as exc:
                _reply_failure(query, exc, key)

    # ------------------------------------------------------------------ policies keys
    def _on_policies(self, query) -> None:
        with query:
            key = str(query.key_expr)
            try:
                rest = key[len(f"{bus.PREFIX}/policies/") :]
                if rest.startswith("current/"):
                    net = bus.parse_one(key, "policies/current")
                    if net is None:  # drarl/policies/current/*: each net's current version
                        for each in sorted({p.net for p in self.registry.policies(state="published")}):
                            cur = self.registry.current(each)
                            if cur is not None:
                                _reply_json(query, bus.current_policy_key(each), cur.to_json())
                        return
                    rec = self.registry.current(net)
                    if rec is None:
                        _reply_error(query, f"net {net!r} has no published policy", net=net)
                        return
                    _reply_payload(
                        query,
                        bus.current_policy_key(net),
                        rec.to_json(),
                        self.registry.policy_bytes(rec.version),
                    )
                    return
                version = bus.parse_one(key, "policies") if "/" not in rest else None
                if version is not None:
                    rec = self.registry.policy(version)
                    if rec is None:
                        _reply_error(query, "unknown policy version", version=version)
                        return
                    _reply_payload(
                        query, bus.policy_key(version), rec.to_json(), self.registry.policy_bytes(version)
                    )
                    return
                params, state = _selector(query, ("net", "state"), POLICY_STATES)
                for rec in self.registry.policies(net=params.get("net") or None, state=state):
                    _reply_json(query, bus.policy_key(rec.version), rec.to_json())
            except Exception as exc:
                _reply_failure(query, exc, key)

    def _on_publish(self, query) -> None:
        with query:
            key = str(query.key_expr)
            try:
                version = bus.parse_one(key, "admin/publish")
                if version is None:
                    raise ConfigError(f"key {key!r}: name the version")
                params = bus.parse_parameters(str(query.parameters))
                forced = params.get("force") == "1"
                note = unquote(params["note"]) if params.get("note") else None
                rec = self.registry.publish(version, forced=forced, note=note)
                log.warning(
                    "policy %s published by an operator%s", version, " (gate overridden)" if forced else ""
                )
                _reply_json(query, bus.publish_key(version), rec.to_json())
            except Exception as exc:
                _reply_failure(query, exc, key)
                return
        if rec.job_id:
            self._event(self.registry.job(rec.job_id))

    # ---------------------------------------------------------------------- trainers
    @staticmethod
    def _inputs(job: JobRecord) -> dict[str, dict[str, Any]]:
        """Input name (``cases/...``, ``heldout/...``) -> its case entry."""
        out = {}
        for folder, cases in (("cases", job.cases), ("heldout", job.heldout)):
            for c in cases:
                out[f"{folder}/{c['vehicle_id']}__{c['case_id']}.mcap"] = c
        return out

    def _bundle(self, job: JobRecord) -> bytes:
        """The claim's archive: the reasons and the base policy (see the module doc)."""
        buf = io.BytesIO()
        names = self._inputs(job)
        with tarfile.open(fileobj=buf, mode="w") as tar:
            for folder, listing in (("cases", "reasons.jsonl"), ("heldout", "heldout.jsonl")):
                lines = [
                    json.dumps({**c["reason"], "file": name})
                    for name, c in names.items()
                    if name.startswith(folder + "/")
                ]
                _add(tar, listing, "".join(line + "\n" for line in lines).encode())
            with tarfile.open(
                fileobj=io.BytesIO(self.registry.policy_bytes(job.base_version)), mode="r:"
            ) as base:
                for m in base.getmembers():
                    f = base.extractfile(m)
                    if m.isfile() and f is not None:
                        _add(tar, f"base/{m.name}", f.read())
        return buf.getvalue()

    def _on_claim(self, query) -> None:
        job = None
        worker = ""
        with query:
            try:
                worker = bus.parse_parameters(str(query.parameters)).get("worker", "")
                if not worker:
                    raise ConfigError("a claim names its worker (parameter worker)")
                job = self.registry.claim(worker, self.lease_s)
                if job is None:
                    query.reply(bus.JOB_CLAIM, b"", attachment=_json_bytes({"job_id": None}))
                    return
                head = {
                    **job.to_json(),
                    "gate_config": self.gate.__dict__,
                    "lease_s": self.lease_s,
                    "inputs": sorted(self._inputs(job)),
                }
                ckpt = self.registry.checkpoint_file(job)
                if ckpt is not None:
                    head["checkpoint"] = {
                        "sha256": job.checkpoint_sha,
                        "size": ckpt.stat().st_size,
                        "frames": job.checkpoint_frames,
                        "part_bytes": CHUNK_BYTES,
                    }
                query.reply(bus.JOB_CLAIM, self._bundle(job), attachment=_json_bytes(head))
            except Exception as exc:
                if job is not None:  # the trainer never got it: back to the queue at once
                    with contextlib.suppress(Exception):
                        self.registry.requeue_worker(worker, job.job_id)
                        self._event(self.registry.job(job.job_id))
                    job = None
                _reply_failure(query, exc, bus.JOB_CLAIM)
                return
        log.info("job %s claimed by %s (attempt %d)", job.job_id, worker, job.attempts)
        self._event(job)

    def _on_input(self, query) -> None:
        """A case of a job, or one part of its last checkpoint, for the trainer that holds it."""
        with query:
            key = str(query.key_expr)
            try:
                job_id = _named(key, "work/jobs/input")
                params = bus.parse_parameters(str(query.parameters))
                if not self.registry.holds(job_id, params.get("worker", "")):
                    raise ConfigError(f"job {job_id} is not held by {params.get('worker', '')!r}")
                job = self.registry.job(job_id)
                assert job is not None
                name = params.get("name", "")
                if name != "checkpoint":
                    entry = self._inputs(job).get(name)
                    if entry is None:
                        raise ConfigError(f"job {job_id} has no input {name!r}")
                    query.reply(key, self.store.read_bytes(entry["vehicle_id"], entry["case_id"]))
                    return
                path = self.registry.checkpoint_file(job)
                if path is None:
                    raise ConfigError(f"job {job_id} has no checkpoint")
                part = int(params.get("part", "0"))
                with path.open("rb") as f:
                    f.seek(part * CHUNK_BYTES)
                    query.reply(key, f.read(CHUNK_BYTES))
            except Exception as exc:
                _reply_failure(query, exc, key)

    def _upload_part(self, job_id: str, worker: str, params: dict[str, str], data: bytes):
        """Write one part of a checkpoint upload at its offset; the whole file (checked) after
        the last part. A part sent again (its reply was lost, the ingest restarted) is written
        again in place; a part after a gap is refused (the trainer starts the upload over). The
        file lives in ``checkpoints/uploads/`` (not ``tmp/``, which a restart clears), so an
        upload goes on across an ingest restart."""
        if not self.registry.holds(job_id, worker):
            return None, False
        part, parts = int(params["part"]), int(params["parts"])
        if not 0 <= part < parts:
            raise ConfigError(f"checkpoint part {part} of {parts}")
        uploads = self.registry.checkpoints_dir / "uploads"
        uploads.mkdir(exist_ok=True)
        path = uploads / f"{job_id}.upload"
        size = path.stat().st_size if path.exists() else 0
        offset = part * CHUNK_BYTES
        if offset > size:
            raise ConfigError(f"checkpoint part {part} after a gap ({size} bytes received): start at part 0")
        if offset + len(data) > MAX_ARCHIVE_BYTES:
            raise ConfigError(f"checkpoint over {MAX_ARCHIVE_BYTES} bytes")
        with path.open("r+b" if path.exists() else "wb") as f:
            f.seek(offset)
            f.truncate()
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if part < parts - 1:
            return None, True
        with path.open("rb") as f:
            digest = hashlib.file_digest(f, "sha256").hexdigest()
        if digest != params.get("sha256"):
            path.unlink(missing_ok=True)
            raise ConfigError(
                f"checkpoint of job {job_id}: sha256 {digest} != the announced {params.get('sha256')}"
            )
        return path, True

    def _on_progress(self, query) -> None:
        changed = None
        with query:
            key = str(query.key_expr)
            try:
                job_id = _named(key, "work/jobs/progress")
                params = bus.parse_parameters(str(query.parameters))
                worker = params.get("worker", "")
                state = params.get("state") or None
                checkpoint = None
                if "part" in params:
                    data = query.payload.to_bytes() if query.payload is not None else b""
                    checkpoint, ok = self._upload_part(job_id, worker, params, data)
                    if checkpoint is None:
                        _reply_json(query, key, {"accepted": ok})
                        return
                before = self.registry.job(job_id)
                ok = self.registry.progress(
                    job_id,
                    worker,
                    int(params.get("frames", "0")),
                    self.lease_s,
                    checkpoint=checkpoint,
                    state=state,
                )
                _reply_json(query, key, {"accepted": ok})
                if ok and before is not None and state is not None and state != before.state:
                    changed = self.registry.job(job_id)
            except Exception as exc:
                _reply_failure(query, exc, key)
        self._event(changed)

    def _on_done(self, query) -> None:
        job = None
        with query:
            key = str(query.key_expr)
            try:
                job_id = _named(key, "work/jobs/done")
                params = bus.parse_parameters(str(query.parameters))
                worker = params.get("worker", "")
                if "release" in params:  # the trainer could not start it: not the job's fault
                    released = self.registry.release(job_id, worker)
                    log.warning("job %s given back by %s", job_id, worker)
                    job = self.registry.job(job_id) if released else None
                elif "error" in params:
                    body = query.payload.to_string() if query.payload is not None else ""
                    job = self.registry.finish(
                        job_id, worker, error=body or params["error"] or "training failed"
                    )
                else:
                    policy = query.payload.to_bytes() if query.payload is not None else b""
                    if not policy:
                        raise ConfigError("a finished job hands in its candidate's archive as the payload")
                    gate = json.loads(query.attachment.to_bytes()) if query.attachment is not None else {}
                    job = self.registry.finish(
                        job_id, worker, policy=policy, gate=gate, gate_config=self.gate
                    )
                _reply_json(
                    query, key, {"accepted": job is not None, **({"job": job.to_json()} if job else {})}
                )
            except Exception as exc:
                _reply_failure(query, exc, key)
                return
        if job is not None:
            log.info("job %s %s (candidate %s)", job.job_id, job.state, job.candidate_version)
            self._event(job)

    def _on_liveliness(self, sample) -> None:
        import zenoh

        if sample.kind != zenoh.SampleKind.DELETE:
            return
        parsed = bus.parse_alive_key(str(sample.key_expr))
        if parsed is None or parsed[0] != "trainer":
            return
        try:
            for job_id in self.registry.requeue_worker(parsed[1]):
                log.warning("job %s: trainer %s is gone, back in the queue", job_id, parsed[1])
                self._event(self.registry.job(job_id))
        except Exception:  # closing: the lease sweeper requeues it later
            log.exception("requeue of trainer %s", parsed[1])
