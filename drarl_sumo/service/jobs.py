"""Retrain jobs and versioned policies: what a job asks for, how it is gated, and where both live.

A **job** (:class:`JobSpec`, submitted over ``drarl/jobs/submit``) names which stored cases to
learn from (a case selector: verdict, vehicle, since, limit), the method and budget of
``drarl retrain`` (method, frames, seed) and the policy version it starts from (default: the
net's current one). At submission the ingest draws, with the job's seed, ``limit`` training cases
from the reasoned cases that match and keeps up to ``gate.heldout_cases`` of the others for the
gate: the job then always means the same cases, whenever a trainer runs it.

A job's life (:data:`JOB_STATES`): ``queued`` -> ``running`` (a trainer holds it under a lease
that every progress report renews) -> ``evaluating`` (the gate) -> ``published`` or
``rejected``; ``failed`` when a trainer reports an error, or after :data:`MAX_JOB_CLAIMS`
claims that never ended (trainers dying on it). A trainer that dies gives its job back at once
(its liveliness token goes away) and the next trainer resumes it from the last checkpoint the
dead one handed in (``checkpoints/<job_id>.tar`` in the store), not from zero.

A **policy version** is a content-addressed archive of a policy folder (``policy.pt`` with its
critics, ``config.json``) under ``policies/<sha[:2]>/<sha256>.tar``, and a row: version
(``{net}-v{n}``), parent, job, method, state (``candidate``, ``published``, ``rejected``), the
gate's figures, times. The first version of each net is the shipped original policy (registered
when the registry opens). A net's *current* policy is its most recently published version.

The **publish gate** (:func:`gate_lines`): the candidate and its parent are run on the same
seeds (paired) on held-out policy-failure cases in the imagination env (switch at ``b`` and at
``d``), on generated mild-variant cases of the net and in its normal traffic; the candidate is
published only if every line holds (README "Retrain jobs" lists them), else rejected with the
failing lines named. An operator may force-publish a rejected version; that is recorded.

Storage: the tables ``jobs`` and ``policies`` live in the case store's SQLite file (one
transaction can then read the cases and write a job); only the ingest role opens it.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import secrets
import tarfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drarl_sumo.durable import fsync_dir, write_bytes_atomic
from drarl_sumo.errors import ConfigError, DrarlError

#: Every state of a job, in the order of its life.
JOB_STATES = ("queued", "running", "evaluating", "published", "rejected", "failed")
#: States a job no longer leaves.
FINAL_STATES = ("published", "rejected", "failed")
#: States of a policy version.
POLICY_STATES = ("candidate", "published", "rejected")
#: Claims of a job that never ended (its trainers died) before it is failed.
MAX_JOB_CLAIMS = 5
#: The methods a job may use (``frarl:<seconds>`` too, as ``drarl retrain``).
JOB_METHODS = ("drarl", "sac-replay", "random-reason")
#: Largest policy or checkpoint archive accepted from a trainer [bytes].
MAX_ARCHIVE_BYTES = 4 * 2**30
#: Checkpoints travel in parts of this size (below the router's message limit) [bytes].
CHUNK_BYTES = 16 * 2**20
#: The files of a policy folder that a version archives (what ``load_policy`` and a resumed
#: fine-tuning read; the rest of a run folder stays with the run).
POLICY_FILES = ("policy.pt", "config.json", "evaluation.json", "COMMAND.md")


class JobError(DrarlError):
    """A job or policy request that cannot be done (unknown job or version, wrong state)."""


def _positive_int(name: str, value: Any, *, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{name} = {value!r} (must be an integer >= {minimum})")
    return value


def _fraction(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 1:
        raise ConfigError(f"{name} = {value!r} (must be a number in [0, 1])")
    return float(value)


# ============================================================================ the job spec
@dataclass(frozen=True)
class GateConfig:
    """How a candidate is gated (``[trainer.gate]`` in ``services/drarl.toml``).

    Attributes:
        heldout_cases: most held-out policy-failure cases kept at submission for the gate.
        episodes_per_mode: imagination episodes per held-out case and switch mode (``b``, ``d``).
        mild_cases: generated mild-variant cases of the net (the over-conservativeness test).
        traffic_episodes: normal-traffic episodes on the net.
        seed: seed of the gate's episodes and of the mild cases (the same for both policies).
        mild_pass_min: mild-variant pass rate the candidate must reach.
        mild_stuck_margin: stuck rate it may exceed the parent's by on the mild variants.
        traffic_pass_margin: normal-traffic pass rate it may lose against the parent.
        bootstrap: resamples of the paired bootstrap.
        confidence: the level of the bootstrap interval of the held-out gain (its lower end must be
            above 0).
    """

    heldout_cases: int = 20
    episodes_per_mode: int = 2
    mild_cases: int = 20
    traffic_episodes: int = 40
    seed: int = 9_000
    mild_pass_min: float = 0.95
    mild_stuck_margin: float = 0.02
    traffic_pass_margin: float = 0.01
    bootstrap: int = 2_000
    confidence: float = 0.95

    def __post_init__(self) -> None:
        for name in ("heldout_cases", "episodes_per_mode", "bootstrap"):
            _positive_int(f"gate {name}", getattr(self, name))
        for name in ("mild_cases", "traffic_episodes", "seed"):
            _positive_int(f"gate {name}", getattr(self, name), minimum=0)
        for name in ("mild_pass_min", "mild_stuck_margin", "traffic_pass_margin"):
            _fraction(f"gate {name}", getattr(self, name))
        if not 0.5 <= float(self.confidence) < 1:
            raise ConfigError(f"gate confidence = {self.confidence!r} (must be in [0.5, 1))")

    @classmethod
    def from_json(cls, data: Mapping[str, Any] | None) -> GateConfig:
        data = dict(data or {})
        unknown = sorted(set(data) - set(cls.__dataclass_fields__))
        if unknown:
            raise ConfigError(
                f"unknown gate settings {unknown} (known: {', '.join(cls.__dataclass_fields__)})"
            )
        return cls(**data)


@dataclass(frozen=True)
class JobSpec:
    """A retrain job as submitted (``drarl/jobs/submit``'s JSON payload).

    Attributes:
        net: the network whose policy is retrained (None: the one net of the selected cases).
        verdict: the cases' verdict (``policy_failure``: what retraining is for).
        vehicle: only this vehicle's cases (None: every vehicle's).
        since: only cases received at or after this Unix time [s] (None: all).
        limit: training cases drawn from those that match (the paper trains on 5).
        method: ``drarl``, ``sac-replay``, ``random-reason`` or ``frarl:<seconds>``.
        frames: env frames of the fine-tuning.
        seed: seed of the case draw and the fine-tuning.
        base_version: the policy version to start from (None: the net's current one).
        retrain: further ``RetrainConfig`` fields (e.g. ``offline_frames``), as ``--set`` gives.
    """

    net: str | None = None
    verdict: str = "policy_failure"
    vehicle: str | None = None
    since: float | None = None
    limit: int = 5
    method: str = "drarl"
    frames: int = 15_000
    seed: int = 0
    base_version: str | None = None
    retrain: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from drarl_sumo.reasons import VERDICTS
        from drarl_sumo.rl.retrain import RetrainConfig
        from drarl_sumo.service.store import check_id

        if self.net is not None:
            check_id("net", self.net)
        if self.verdict not in VERDICTS:
            raise ConfigError(f"verdict = {self.verdict!r} (one of {', '.join(VERDICTS)})")
        if self.vehicle is not None:
            check_id("vehicle", self.vehicle)
        if self.since is not None:
            if isinstance(self.since, bool) or not isinstance(self.since, (int, float)):
                raise ConfigError(f"since = {self.since!r} (must be a Unix time in seconds)")
            if not math.isfinite(self.since):
                raise ConfigError(f"since = {self.since!r} (must be finite)")
        _positive_int("limit", self.limit)
        _positive_int("frames", self.frames)
        _positive_int("seed", self.seed, minimum=0)
        if self.base_version is not None:
            check_id("base_version", self.base_version)
        if not isinstance(self.retrain, dict):
            raise ConfigError(f"retrain = {self.retrain!r} (must be an object of RetrainConfig fields)")
        reserved = sorted(set(self.retrain) & {"method", "frames", "seed", "out", "policy"})
        if reserved:
            raise ConfigError(f"retrain: {reserved} are the job's own fields, set them at the top level")
        RetrainConfig(method=self.method, frames=self.frames, seed=self.seed, **self.retrain)

    @classmethod
    def from_json(cls, data: Any) -> JobSpec:
        """The spec of a submission (every bad field named).

        Raises:
            ConfigError: not a JSON object, an unknown field, or a bad value.
        """
        if not isinstance(data, Mapping):
            raise ConfigError('a job must be a JSON object (e.g. {"net": "intersection", "frames": 3000})')
        unknown = sorted(set(data) - set(cls.__dataclass_fields__))
        if unknown:
            raise ConfigError(f"unknown job fields {unknown} (known: {', '.join(cls.__dataclass_fields__)})")
        try:
            return cls(**dict(data))
        except TypeError as exc:  # e.g. retrain fields RetrainConfig does not have
            raise ConfigError(f"bad job: {exc}") from None
        except DrarlError as exc:  # a bad id (CaseFormatError): to the submitter, a bad job
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError(f"bad job: {exc}") from None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def new_job_id(now: float | None = None) -> str:
    """``job-YYYYmmdd-HHMMSS-<6 hex>``: sortable by time, unique across ingest restarts."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(time.time() if now is None else now))
    return f"job-{stamp}-{secrets.token_hex(3)}"


def version_name(net: str, seq: int) -> str:
    """``{net}-v{seq}``: the name of a net's ``seq``-th policy version."""
    return f"{net}-v{seq}"


# ============================================================================ archives
def pack_folder(folder: Path, names: Iterable[str] | None = None) -> bytes:
    """A tar of ``folder``'s files (every file under it, or just ``names`` that exist), with
    fixed owners and times, so the same files give the same bytes (and the same sha256)."""
    folder = Path(folder)
    if names is None:
        paths = sorted(p for p in folder.rglob("*") if p.is_file())
    else:
        paths = [folder / n for n in names if (folder / n).is_file()]
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for path in paths:
            info = tarfile.TarInfo(str(path.relative_to(folder)))
            info.size = path.stat().st_size
            info.mtime, info.mode, info.uid, info.gid = 0, 0o644, 0, 0
            with path.open("rb") as f:
                tar.addfile(info, f)
    return buf.getvalue()


def unpack_archive(data: bytes, dest: Path) -> list[str]:
    """Extract an archive of :func:`pack_folder` into ``dest``; returns the file names.

    Only regular files with relative paths inside ``dest`` are accepted (tarfile's ``data``
    filter), so an archive from the network can write nowhere else.

    Raises:
        ConfigError: not a tar archive, or a member that is not a plain relative file.
    """
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    try:
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:") as tar:
            members = tar.getmembers()
            for m in members:
                if not m.isfile():
                    raise ConfigError(f"archive member {m.name!r} is not a regular file")
                parts = Path(m.name).parts
                if not parts or m.name.startswith("/") or ".." in parts:
                    raise ConfigError(f"bad archive: member {m.name!r} is not a path inside the folder")
            tar.extractall(dest, filter="data")
    except (tarfile.TarError, OSError) as exc:
        raise ConfigError(f"bad archive: {type(exc).__name__}: {exc}") from None
    return [m.name for m in members]


def check_policy_archive(data: bytes) -> list[str]:
    """The member names of a policy archive, checked: only regular files of :data:`POLICY_FILES`
    with ``policy.pt`` among them (what a vehicle will unpack and load).

    Raises:
        ConfigError: anything else (named).
    """
    try:
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:") as tar:
            members = tar.getmembers()
    except tarfile.TarError as exc:
        raise ConfigError(f"bad policy archive: {exc}") from None
    names = [m.name for m in members]
    odd = [m.name for m in members if not m.isfile() or m.name not in POLICY_FILES]
    if odd:
        raise ConfigError(f"bad policy archive: {odd[0]!r} is not one of {', '.join(POLICY_FILES)}")
    if "policy.pt" not in names:
        raise ConfigError("bad policy archive: no policy.pt")
    return names


# ============================================================================ the gate
def paired_bootstrap(
    candidate: Sequence[float], parent: Sequence[float], *, resamples: int, confidence: float, seed: int
) -> dict[str, float]:
    """Mean of ``candidate - parent`` over paired episodes, the lower end of its ``confidence``
    bootstrap interval (TorchRL's ``paired_comparison``: percentile bootstrap of the paired
    differences, ``resamples`` resamples) and the probability of improvement (nan without pairs)."""
    import warnings

    import torch

    with warnings.catch_warnings():  # torchrl.collectors' import warns about its own deprecations
        warnings.simplefilter("ignore", DeprecationWarning)
        from torchrl.collectors import paired_comparison

    a = torch.as_tensor(np.asarray(candidate, dtype=np.float64))
    b = torch.as_tensor(np.asarray(parent, dtype=np.float64))
    if a.shape != b.shape:
        raise ValueError(f"paired samples of different sizes: {tuple(a.shape)} vs {tuple(b.shape)}")
    if a.numel() == 0:
        return {"mean": float("nan"), "lower": float("nan"), "improvement": float("nan"), "pairs": 0}
    gen = torch.Generator().manual_seed(seed)
    out = paired_comparison(a, b, confidence=confidence, num_resamples=resamples, generator=gen)
    return {
        "mean": float(out["estimate"]),
        "lower": float(out["ci_low"]),
        "improvement": float(out["probability_of_improvement"]),
        "pairs": int(a.numel()),
    }


def _rate(values: Sequence[float]) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def gate_lines(results: Mapping[str, Any], cfg: GateConfig) -> list[dict[str, Any]]:
    """The gate's lines, each ``{"line", "candidate", "parent", "limit", "ok"}``.

    ``results``: ``heldout`` ``{"candidate": {"passed": [...], "collided": [...]}, "parent": ...}``
    (0/1 per paired episode), ``mild`` and ``traffic`` ``{"candidate": rates, "parent": rates}``
    (``pass_rate``, ``stuck_rate``, ``collision_rate``); a part left out (0 cases asked) has
    no line.
    """
    lines: list[dict[str, Any]] = []
    held = results.get("heldout")
    if held is not None:
        cand, par = held["candidate"], held["parent"]
        boot = paired_bootstrap(
            cand["passed"], par["passed"], resamples=cfg.bootstrap, confidence=cfg.confidence, seed=cfg.seed
        )
        ok = boot["pairs"] > 0 and boot["mean"] > 0 and boot["lower"] > 0
        lines.append(
            {
                "line": (
                    f"held-out pass better than the parent's ({cfg.confidence:.0%} CI of the gain above 0)"
                ),
                "candidate": _rate(cand["passed"]),
                "parent": _rate(par["passed"]),
                "gain": boot["mean"],
                "lower_bound": boot["lower"],
                "probability_of_improvement": boot["improvement"],
                "episodes": boot["pairs"],
                "ok": bool(ok),
            }
        )
        c_col, p_col = _rate(cand["collided"]), _rate(par["collided"])
        lines.append(
            {
                "line": "held-out collision not worse than the parent's",
                "candidate": c_col,
                "parent": p_col,
                "ok": bool(boot["pairs"] > 0 and c_col <= p_col + 1e-9),
            }
        )
    mild = results.get("mild")
    if mild is not None:
        c, p = mild["candidate"], mild["parent"]
        lines.append(
            {
                "line": f"mild-variant pass >= {cfg.mild_pass_min:.0%}",
                "candidate": c["pass_rate"],
                "parent": p["pass_rate"],
                "ok": bool(c["pass_rate"] >= cfg.mild_pass_min - 1e-9),
            }
        )
        lines.append(
            {
                "line": f"mild-variant stuck <= the parent's + {cfg.mild_stuck_margin * 100:g} points",
                "candidate": c["stuck_rate"],
                "parent": p["stuck_rate"],
                "ok": bool(c["stuck_rate"] <= p["stuck_rate"] + cfg.mild_stuck_margin + 1e-9),
            }
        )
    traffic = results.get("traffic")
    if traffic is not None:
        c, p = traffic["candidate"], traffic["parent"]
        lines.append(
            {
                "line": f"normal-traffic pass >= the parent's - {cfg.traffic_pass_margin * 100:g} points",
                "candidate": c["pass_rate"],
                "parent": p["pass_rate"],
                "ok": bool(c["pass_rate"] >= p["pass_rate"] - cfg.traffic_pass_margin - 1e-9),
            }
        )
    return lines


def gate_passed(lines: Sequence[Mapping[str, Any]]) -> bool:
    """Whether every line holds (and there is a held-out line: a gate that saw nothing passes nothing)."""
    return (
        bool(lines)
        and any(ln["line"].startswith("held-out pass") for ln in lines)
        and all(ln["ok"] for ln in lines)
    )


def failing_lines(lines: Sequence[Mapping[str, Any]]) -> list[str]:
    """The lines that do not hold, as one text each (what a rejection names)."""
    out = []
    for ln in lines:
        if not ln["ok"]:
            out.append(
                f"{ln['line']}: candidate {show_rate(ln['candidate'])}, parent {show_rate(ln['parent'])}"
            )
    if not any(ln["line"].startswith("held-out pass") for ln in lines):
        out.append("no held-out case: the gate has nothing to compare on")
    return out


def show_rate(value: Any) -> str:
    """A rate as a percentage (``n/a`` for nan or a non-number)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return "n/a"
    return "n/a" if math.isnan(v) else f"{v:.1%}"


# ============================================================================ the registry
_JOBS_TABLE = """CREATE TABLE IF NOT EXISTS jobs (
        job_id TEXT PRIMARY KEY,
        spec_json TEXT NOT NULL,
        net TEXT NOT NULL,
        base_version TEXT NOT NULL,
        state TEXT NOT NULL DEFAULT 'queued'
            CHECK (state IN ('queued', 'running', 'evaluating', 'published', 'rejected', 'failed')),
        cases_json TEXT NOT NULL,
        heldout_json TEXT NOT NULL,
        worker TEXT,
        lease_until REAL,
        attempts INTEGER NOT NULL DEFAULT 0,
        frames_done INTEGER NOT NULL DEFAULT 0,
        frames_total INTEGER NOT NULL,
        checkpoint_sha TEXT,
        checkpoint_frames INTEGER NOT NULL DEFAULT 0,
        candidate_version TEXT,
        gate_json TEXT,
        error TEXT,
        auto INTEGER NOT NULL DEFAULT 0,
        created_at REAL NOT NULL,
        updated_at REAL NOT NULL
    )"""
_POLICIES_TABLE = """CREATE TABLE IF NOT EXISTS policies (
        version TEXT PRIMARY KEY,
        net TEXT NOT NULL,
        seq INTEGER NOT NULL,
        sha256 TEXT NOT NULL,
        size_bytes INTEGER NOT NULL,
        parent TEXT,
        job_id TEXT,
        method TEXT NOT NULL,
        state TEXT NOT NULL CHECK (state IN ('candidate', 'published', 'rejected')),
        gate_json TEXT,
        forced INTEGER NOT NULL DEFAULT 0,
        note TEXT,
        created_at REAL NOT NULL,
        published_at REAL,
        UNIQUE (net, seq)
    )"""
_REGISTRY_SCHEMA = (
    _JOBS_TABLE,
    "CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs (state, created_at)",
    _POLICIES_TABLE,
    "CREATE INDEX IF NOT EXISTS policies_by_net ON policies (net, state, published_at)",
)
_JOB_COLUMNS = (
    "job_id, spec_json, net, base_version, state, cases_json, heldout_json, worker, lease_until, "
    "attempts, frames_done, frames_total, checkpoint_sha, checkpoint_frames, candidate_version, "
    "gate_json, error, auto, created_at, updated_at"
)
_POLICY_COLUMNS = (
    "version, net, seq, sha256, size_bytes, parent, job_id, method, state, gate_json, forced, note, "
    "created_at, published_at"
)
_REQUEUE_JOB = (
    "UPDATE jobs SET "
    f"state = CASE WHEN attempts < {MAX_JOB_CLAIMS} THEN 'queued' ELSE 'failed' END, "
    f"error = CASE WHEN attempts < {MAX_JOB_CLAIMS} THEN error ELSE 'claimed ' || attempts || "
    "' times and never finished (its trainers died or lost the lease each time)' END, "
    "worker = NULL, lease_until = NULL, updated_at = ?"
)


@dataclass(frozen=True)
class JobRecord:
    """A job as the registry keeps it (the JSON fields decoded)."""

    job_id: str
    spec: dict[str, Any]
    net: str
    base_version: str
    state: str
    cases: list[dict[str, Any]]
    heldout: list[dict[str, Any]]
    worker: str | None
    lease_until: float | None
    attempts: int
    frames_done: int
    frames_total: int
    checkpoint_sha: str | None
    checkpoint_frames: int
    candidate_version: str | None
    gate: dict[str, Any] | None
    error: str | None
    auto: bool
    created_at: float
    updated_at: float

    @classmethod
    def from_row(cls, row: Sequence[Any]) -> JobRecord:
        r = list(row)
        r[1], r[5], r[6] = json.loads(r[1]), json.loads(r[5]), json.loads(r[6])
        r[15] = json.loads(r[15]) if r[15] else None
        r[17] = bool(r[17])
        return cls(*r)

    def to_json(self) -> dict[str, Any]:
        """What ``drarl/jobs/{job_id}`` answers (the cases with their reasons, the gate)."""
        out = asdict(self)
        out["progress"] = {"frames": self.frames_done, "total": self.frames_total}
        return out


@dataclass(frozen=True)
class PolicyRecord:
    """A policy version's row (``gate`` decoded)."""

    version: str
    net: str
    seq: int
    sha256: str
    size_bytes: int
    parent: str | None
    job_id: str | None
    method: str
    state: str
    gate: dict[str, Any] | None
    forced: bool
    note: str | None
    created_at: float
    published_at: float | None

    @classmethod
    def from_row(cls, row: Sequence[Any]) -> PolicyRecord:
        r = list(row)
        r[9] = json.loads(r[9]) if r[9] else None
        r[10] = bool(r[10])
        return cls(*r)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


class JobRegistry:
    """Jobs, policy versions and job checkpoints beside a :class:`~drarl_sumo.service.store.CaseStore`.

    It uses the store's SQLite connection and lock (one write transaction can read cases and
    write a job), its folder for ``policies/`` and ``checkpoints/``, and registers the shipped
    original policy of every net as its version 1 when that is missing.
    """

    def __init__(self, store: Any, nets: Iterable[str] | None = None) -> None:
        self.store = store
        self.policies_dir = store.root / "policies"
        self.checkpoints_dir = store.root / "checkpoints"
        for folder in (self.policies_dir, self.checkpoints_dir):
            if not folder.is_dir():
                folder.mkdir(parents=True, exist_ok=True)
                fsync_dir(folder.parent)
        with store._tx() as conn:
            for statement in _REGISTRY_SCHEMA:
                conn.execute(statement)
        if nets is None:
            from drarl_sumo.nets import known_nets

            nets = known_nets()
        for net in nets:
            self._register_original(net)

    # ------------------------------------------------------------------------ policy files
    def policy_path(self, sha256: str) -> Path:
        return self.policies_dir / sha256[:2] / f"{sha256}.tar"

    def _write_policy_file(self, data: bytes) -> str:
        sha = hashlib.sha256(data).hexdigest()
        path = self.policy_path(sha)
        if not (path.is_file() and hashlib.sha256(path.read_bytes()).hexdigest() == sha):
            if not path.parent.is_dir():
                path.parent.mkdir(exist_ok=True)
                fsync_dir(self.policies_dir)
            write_bytes_atomic(path, data, tmp_dir=self.store.tmp_dir)
        return sha

    def policy_bytes(self, version: str) -> bytes:
        """The archive of a version, checked against its hash.

        Raises:
            JobError: an unknown version, or a file missing or no longer matching its hash.
        """
        rec = self.policy(version)
        if rec is None:
            raise JobError(f"unknown policy version {version!r}")
        path = self.policy_path(rec.sha256)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise JobError(f"policy {version}: its file is missing ({path})") from None
        if hashlib.sha256(data).hexdigest() != rec.sha256:
            raise JobError(f"policy {version}: its file does not match its sha256 ({path})")
        return data

    def _register_original(self, net: str) -> None:
        from drarl_sumo.rl.policy import original_policy_path

        if self._query("SELECT 1 FROM policies WHERE net = ? LIMIT 1", (net,)):
            return
        folder = original_policy_path(net).parent
        if not (folder / "policy.pt").is_file():
            return  # a net without a shipped policy has no versions until one is registered
        data = pack_folder(folder, POLICY_FILES)
        sha = self._write_policy_file(data)
        now = time.time()
        with self.store._tx() as conn:
            if conn.execute("SELECT 1 FROM policies WHERE net = ? LIMIT 1", (net,)).fetchone():
                return
            conn.execute(
                f"INSERT INTO policies ({_POLICY_COLUMNS}) VALUES (?, ?, 1, ?, ?, NULL, NULL, 'shipped', "
                "'published', NULL, 0, 'the shipped original policy', ?, ?)",
                (version_name(net, 1), net, sha, len(data), now, now),
            )

    def _query(self, sql: str, params: Iterable[Any] = ()) -> list[tuple[Any, ...]]:
        return self.store._query(sql, params)

    # ---------------------------------------------------------------------------- policies
    def policy(self, version: str) -> PolicyRecord | None:
        rows = self._query(f"SELECT {_POLICY_COLUMNS} FROM policies WHERE version = ?", (version,))
        return PolicyRecord.from_row(rows[0]) if rows else None

    def current(self, net: str) -> PolicyRecord | None:
        """The net's most recently published version."""
        rows = self._query(
            f"SELECT {_POLICY_COLUMNS} FROM policies WHERE net = ? AND state = 'published' "
            "ORDER BY published_at DESC, seq DESC LIMIT 1",
            (net,),
        )
        return PolicyRecord.from_row(rows[0]) if rows else None

    def policies(self, net: str | None = None, state: str | None = None) -> list[PolicyRecord]:
        where, params = [], []
        if net is not None:
            where.append("net = ?")
            params.append(net)
        if state is not None:
            if state not in POLICY_STATES:
                raise ConfigError(f"state = {state!r} (one of {', '.join(POLICY_STATES)})")
            where.append("state = ?")
            params.append(state)
        sql = f"SELECT {_POLICY_COLUMNS} FROM policies"
        if where:
            sql += " WHERE " + " AND ".join(where)
        return [PolicyRecord.from_row(r) for r in self._query(sql + " ORDER BY net, seq", params)]

    def publish(self, version: str, *, forced: bool = False, note: str | None = None) -> PolicyRecord:
        """Make ``version`` its net's current policy (``forced``: an operator overrode the gate).

        Raises:
            JobError: an unknown version, or a rejected one without ``forced``.
        """
        now = time.time()
        with self.store._tx() as conn:
            row = conn.execute("SELECT state FROM policies WHERE version = ?", (version,)).fetchone()
            if row is None:
                raise JobError(f"unknown policy version {version!r}")
            if row[0] == "rejected" and not forced:
                raise JobError(f"policy {version} was rejected by its gate: publish it with --force")
            conn.execute(
                "UPDATE policies SET state = 'published', published_at = ?, forced = forced OR ?, "
                "note = COALESCE(?, note) WHERE version = ?",
                (now, int(forced), note, version),
            )
            if forced:
                conn.execute(
                    "UPDATE jobs SET state = 'published', updated_at = ? WHERE candidate_version = ?",
                    (now, version),
                )
        rec = self.policy(version)
        assert rec is not None
        return rec

    # -------------------------------------------------------------------------------- jobs
    def submit(
        self, spec: JobSpec, gate: GateConfig, *, auto: bool = False, now: float | None = None
    ) -> JobRecord:
        """Queue a job: resolve its net and base version, draw its training and held-out cases.

        Raises:
            ConfigError: no case matches, the cases are on several nets and the spec names
                none, the base version is unknown or of another net.
        """
        now = time.time() if now is None else float(now)
        matching = self._matching_cases(spec)
        nets = sorted({c["net"] for c in matching})
        net = spec.net
        if net is None:
            if not nets:
                raise ConfigError(f"no reasoned case matches the job's selector ({_selector_text(spec)})")
            if len(nets) > 1:
                raise ConfigError(
                    f"the matching cases are on {len(nets)} nets ({', '.join(nets)}): name the net"
                )
            net = nets[0]
        matching = [c for c in matching if c["net"] == net]
        if not matching:
            raise ConfigError(
                f"no reasoned case of net {net!r} matches the job's selector ({_selector_text(spec)})"
            )
        if spec.base_version is None:
            base = self.current(net)
            if base is None:
                raise ConfigError(f"net {net!r} has no published policy to start from")
        else:
            base = self.policy(spec.base_version)
            if base is None:
                raise ConfigError(f"base_version {spec.base_version!r}: no such policy version")
            if base.net != net:
                raise ConfigError(f"base_version {base.version} is a policy of net {base.net!r}, not {net!r}")
        matching = _one_per_case_id(matching)
        rng = np.random.default_rng(spec.seed)
        order = rng.permutation(len(matching)).tolist()
        train = sorted((matching[i] for i in order[: spec.limit]), key=lambda c: c["received_at"])
        # held out: the store's other policy-failure cases of the net, whatever the selector (a
        # --vehicle or --since job is still gated on everything the fleet has seen)
        taken = {c["case_id"] for c in train}
        pool = _one_per_case_id(self._matching_cases(JobSpec(net=net, frames=1)))
        pool = [c for c in pool if c["net"] == net and c["case_id"] not in taken]
        pick = rng.permutation(len(pool)).tolist()[: gate.heldout_cases]
        heldout = [pool[i] for i in sorted(pick)]
        job_id = new_job_id(now)
        with self.store._tx() as conn:
            conn.execute(
                f"INSERT INTO jobs ({_JOB_COLUMNS}) VALUES (?, ?, ?, ?, 'queued', ?, ?, NULL, NULL, 0, 0, ?, "
                "NULL, 0, NULL, NULL, NULL, ?, ?, ?)",
                (
                    job_id,
                    json.dumps(spec.to_json()),
                    net,
                    base.version,
                    json.dumps(train),
                    json.dumps(heldout),
                    spec.frames,
                    int(auto),
                    now,
                    now,
                ),
            )
        rec = self.job(job_id)
        assert rec is not None
        return rec

    def _matching_cases(self, spec: JobSpec) -> list[dict[str, Any]]:
        sql = (
            "SELECT c.vehicle_id, c.case_id, c.sha256, c.net, c.received_at, r.reason_json FROM cases AS c "
            "JOIN reasons AS r ON r.vehicle_id = c.vehicle_id AND r.case_id = c.case_id "
            "WHERE c.status = 'reasoned' AND r.verdict = ?"
        )
        params: list[Any] = [spec.verdict]
        if spec.vehicle is not None:
            sql += " AND c.vehicle_id = ?"
            params.append(spec.vehicle)
        if spec.since is not None:
            sql += " AND c.received_at >= ?"
            params.append(float(spec.since))
        rows = self._query(sql + " ORDER BY c.received_at, c.rowid", params)
        return [
            {
                "vehicle_id": v,
                "case_id": c,
                "sha256": s,
                "net": n,
                "received_at": t,
                "reason": json.loads(rj),
            }
            for v, c, s, n, t, rj in rows
        ]

    def job(self, job_id: str) -> JobRecord | None:
        rows = self._query(f"SELECT {_JOB_COLUMNS} FROM jobs WHERE job_id = ?", (job_id,))
        return JobRecord.from_row(rows[0]) if rows else None

    def jobs(self, state: str | None = None, limit: int = 1000) -> list[JobRecord]:
        if state is not None and state not in JOB_STATES:
            raise ConfigError(f"state = {state!r} (one of {', '.join(JOB_STATES)})")
        sql = f"SELECT {_JOB_COLUMNS} FROM jobs"
        params: list[Any] = []
        if state is not None:
            sql += " WHERE state = ?"
            params.append(state)
        rows = self._query(sql + " ORDER BY created_at DESC LIMIT ?", (*params, limit))
        return [JobRecord.from_row(r) for r in reversed(rows)]  # the newest ``limit``, oldest first

    def claim(self, worker: str, lease_s: float) -> JobRecord | None:
        """Hand the oldest queued job to ``worker`` (one transaction: two trainers never get one
        job). A worker that already holds a job gets that one again (its claim reply was lost):
        one job per trainer at a time."""
        now = time.time()
        with self.store._tx() as conn:
            held = conn.execute(
                "UPDATE jobs SET lease_until = ?, updated_at = ? WHERE job_id = (SELECT job_id FROM jobs "
                "WHERE worker = ? AND state IN ('running', 'evaluating') LIMIT 1) RETURNING job_id",
                (now + lease_s, now, worker),
            ).fetchone()
            row = (
                held
                or conn.execute(
                    "UPDATE jobs SET state = 'running', worker = ?, lease_until = ?, "
                    "attempts = attempts + 1, "
                    "updated_at = ? WHERE job_id = (SELECT job_id FROM jobs WHERE state = 'queued' "
                    "ORDER BY created_at LIMIT 1) RETURNING job_id",
                    (worker, now + lease_s, now),
                ).fetchone()
            )
        return None if row is None else self.job(row[0])

    def release(self, job_id: str, worker: str) -> bool:
        """``worker`` gives back a job it could not start (its inputs did not arrive): queued again."""
        return bool(self.requeue_worker(worker, job_id))

    def holds(self, job_id: str, worker: str) -> bool:
        """Whether ``worker`` holds the job now (running or evaluating it)."""
        rows = self._query("SELECT state, worker FROM jobs WHERE job_id = ?", (job_id,))
        if not rows:
            raise JobError(f"unknown job {job_id!r}")
        return rows[0][1] == worker and rows[0][0] in ("running", "evaluating")

    def _held(self, conn: Any, job_id: str, worker: str) -> str | None:
        """The state of a job ``worker`` holds (running or evaluating), else None."""
        row = conn.execute("SELECT state, worker FROM jobs WHERE job_id = ?", (job_id,)).fetchone()
        if row is None:
            raise JobError(f"unknown job {job_id!r}")
        if row[1] != worker or row[0] not in ("running", "evaluating"):
            return None
        return row[0]

    def progress(
        self,
        job_id: str,
        worker: str,
        frames: int,
        lease_s: float,
        *,
        checkpoint: Path | None = None,
        state: str | None = None,
    ) -> bool:
        """A trainer's report: frames done, its lease renewed, a new checkpoint kept (the file
        ``checkpoint``, whole and checked, is moved into ``checkpoints/`` before the row names
        it), or the move to ``evaluating``. False: the job is no longer this trainer's (the
        report is dropped)."""
        if state is not None and state not in ("running", "evaluating"):
            raise ConfigError(f"progress state = {state!r} (running or evaluating)")
        sha = None
        if checkpoint is not None:
            with Path(checkpoint).open("rb") as f:
                sha = hashlib.file_digest(f, "sha256").hexdigest()
            final = self._checkpoint_path(job_id, sha)
            Path(checkpoint).replace(final)
            fsync_dir(final.parent)
        now = time.time()
        with self.store._tx() as conn:
            if self._held(conn, job_id, worker) is None:
                if sha is not None:
                    self._checkpoint_path(job_id, sha).unlink(missing_ok=True)
                return False
            old = conn.execute("SELECT checkpoint_sha FROM jobs WHERE job_id = ?", (job_id,)).fetchone()[0]
            conn.execute(
                "UPDATE jobs SET frames_done = MAX(frames_done, ?), lease_until = ?, updated_at = ?, "
                "state = COALESCE(?, state) WHERE job_id = ?",
                (int(frames), now + lease_s, now, state, job_id),
            )
            if sha is not None:
                conn.execute(
                    "UPDATE jobs SET checkpoint_sha = ?, checkpoint_frames = ? WHERE job_id = ?",
                    (sha, int(frames), job_id),
                )
        if sha is not None and old and old != sha:
            self._checkpoint_path(job_id, old).unlink(missing_ok=True)
        return True

    def _checkpoint_path(self, job_id: str, sha: str) -> Path:
        return self.checkpoints_dir / f"{job_id}.{sha[:16]}.tar"

    def checkpoint_file(self, job: JobRecord) -> Path | None:
        """The job's last checkpoint archive (None: none handed in yet)."""
        if not job.checkpoint_sha:
            return None
        return self._checkpoint_path(job.job_id, job.checkpoint_sha)

    def finish(
        self,
        job_id: str,
        worker: str,
        *,
        policy: bytes | None = None,
        gate: dict[str, Any] | None = None,
        gate_config: GateConfig | None = None,
        error: str | None = None,
    ) -> JobRecord | None:
        """A trainer hands a job in: the candidate and its gate, or the error that failed it.

        The gate's lines are computed here, from the episodes' results the trainer measured
        (``gate["results"]``) and the store's own ``gate_config``: a trainer reports outcomes,
        it does not decide. A candidate that passes is published, unless its parent is no longer
        the net's current policy (another job published meanwhile): then it stays a
        ``candidate`` (it was never compared with the current one; `drarl job publish` after a
        look, or submit again). The job's checkpoints are removed. None: the job is not this
        trainer's any more (dropped: a job ends with exactly one candidate).

        Raises:
            ConfigError: the archive is not a policy folder's (a regular ``policy.pt`` and only
                the files of :data:`POLICY_FILES`).
        """
        now = time.time()
        sha = None
        if policy is not None:
            if len(policy) > MAX_ARCHIVE_BYTES:
                raise ConfigError(f"policy archive of {len(policy)} bytes > {MAX_ARCHIVE_BYTES}")
            check_policy_archive(policy)
            sha = self._write_policy_file(policy)
        with self.store._tx() as conn:
            if self._held(conn, job_id, worker) is None:
                return None
            if error is not None or policy is None:
                conn.execute(
                    "UPDATE jobs SET state = 'failed', error = ?, worker = NULL, lease_until = NULL, "
                    "updated_at = ? WHERE job_id = ?",
                    (error or "the trainer handed in no policy", now, job_id),
                )
            else:
                self._register_candidate(conn, job_id, sha, len(policy), gate or {}, gate_config, now)
        for path in [
            *self.checkpoints_dir.glob(f"{job_id}.*.tar"),
            self.checkpoints_dir / "uploads" / f"{job_id}.upload",
        ]:
            path.unlink(missing_ok=True)
        return self.job(job_id)

    def _register_candidate(
        self,
        conn: Any,
        job_id: str,
        sha: str,
        size: int,
        gate: dict[str, Any],
        cfg: GateConfig | None,
        now: float,
    ) -> None:
        job = JobRecord.from_row(
            conn.execute(f"SELECT {_JOB_COLUMNS} FROM jobs WHERE job_id = ?", (job_id,)).fetchone()
        )
        results = gate.get("results")
        lines = gate_lines(results, cfg or GateConfig()) if isinstance(results, dict) else []
        failing = failing_lines(lines)
        ok = gate_passed(lines)
        current = conn.execute(
            "SELECT version FROM policies WHERE net = ? AND state = 'published' "
            "ORDER BY published_at DESC, seq DESC LIMIT 1",
            (job.net,),
        ).fetchone()
        stale = ok and current is not None and current[0] != job.base_version
        if stale:
            failing = [
                f"its parent {job.base_version} is no longer the current policy ({current[0]} is): it was "
                "never compared with that one"
            ]
        version_state = "candidate" if stale else ("published" if ok else "rejected")
        job_state = "published" if version_state == "published" else "rejected"
        seq = conn.execute(
            "SELECT COALESCE(MAX(seq), 0) + 1 FROM policies WHERE net = ?", (job.net,)
        ).fetchone()[0]
        version = version_name(job.net, seq)
        stored = {**gate, "lines": lines, "passed": ok and not stale, "failing": failing}
        conn.execute(
            f"INSERT INTO policies ({_POLICY_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 0, NULL, ?, ?)",
            (
                version,
                job.net,
                seq,
                sha,
                size,
                job.base_version,
                job_id,
                job.spec.get("method", "drarl"),
                version_state,
                json.dumps(stored),
                now,
                now if version_state == "published" else None,
            ),
        )
        conn.execute(
            "UPDATE jobs SET state = ?, candidate_version = ?, gate_json = ?, worker = NULL, "
            "lease_until = NULL, frames_done = frames_total, updated_at = ? WHERE job_id = ?",
            (job_state, version, json.dumps(stored), now, job_id),
        )

    def requeue_worker(self, worker: str, job_id: str | None = None) -> list[str]:
        """Give back every job ``worker`` holds (it died), or just ``job_id``; returns their ids."""
        now = time.time()
        only = "" if job_id is None else " AND job_id = ?"
        with self.store._tx() as conn:
            rows = conn.execute(
                f"{_REQUEUE_JOB} WHERE state IN ('running', 'evaluating') AND worker = ?{only} "
                "RETURNING job_id",
                (now, worker, *([] if job_id is None else [job_id])),
            ).fetchall()
        return [r[0] for r in rows]

    def requeue_expired(self, alive: Iterable[str] | None = None, now: float | None = None) -> list[str]:
        """Give back the jobs whose lease ran out (and, with ``alive``, those of trainers not in it)."""
        now = time.time() if now is None else float(now)
        with self.store._tx() as conn:
            rows = conn.execute(
                f"{_REQUEUE_JOB} WHERE state IN ('running', 'evaluating') AND lease_until < ? "
                "RETURNING job_id",
                (now, now),
            ).fetchall()
            if alive is not None:
                names = sorted(set(alive))
                marks = ",".join("?" * len(names))
                cond = f"worker NOT IN ({marks})" if names else "1"
                rows += conn.execute(
                    f"{_REQUEUE_JOB} WHERE state IN ('running', 'evaluating') AND {cond} RETURNING job_id",
                    (now, *names),
                ).fetchall()
        return [r[0] for r in rows]

    def policy_failures_since_auto_job(self) -> int:
        """Policy-failure reasons stored after the last automatic job was queued, or, before the
        first one, after automatic jobs were first asked for (that moment is kept in ``meta``)."""
        with self.store._tx() as conn:
            conn.execute(
                "INSERT OR IGNORE INTO meta (key, value) VALUES ('auto_jobs_since', ?)", (repr(time.time()),)
            )
            since = float(conn.execute("SELECT value FROM meta WHERE key = 'auto_jobs_since'").fetchone()[0])
            last = conn.execute("SELECT MAX(created_at) FROM jobs WHERE auto = 1").fetchone()[0]
            return int(
                conn.execute(
                    "SELECT COUNT(*) FROM reasons WHERE verdict = 'policy_failure' AND reasoned_at > ?",
                    (max(since, last or 0.0),),
                ).fetchone()[0]
            )

    def counts(self) -> dict[str, int]:
        found = dict(self._query("SELECT state, COUNT(*) FROM jobs GROUP BY state"))
        return {s: int(found.get(s, 0)) for s in JOB_STATES}


def _one_per_case_id(cases: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The first received case of each case id: a job's cases are read by id (``drarl retrain``),
    so two vehicles' cases of one id cannot both be in one job."""
    seen: set[str] = set()
    out = []
    for c in cases:
        if c["case_id"] not in seen:
            seen.add(c["case_id"])
            out.append(c)
    return out


def _selector_text(spec: JobSpec) -> str:
    parts = [f"verdict={spec.verdict}"]
    for name in ("net", "vehicle", "since"):
        value = getattr(spec, name)
        if value is not None:
            parts.append(f"{name}={value}")
    return ", ".join(parts)
