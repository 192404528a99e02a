"""The trainer role: claims retrain jobs, fine-tunes in a subprocess, gates, hands the candidate in.

:class:`TrainerRole` loops like a reasoner: claim a job over zenoh (``drarl/work/jobs/claim``),
unpack its inputs into ``workdir/jobs/<job_id>/`` (the cases, their reasons, the base policy and,
on a resumed job, the last checkpoint), run the job in a child process
(``python -m drarl_sumo.service.trainer DIR``), report progress, hand every checkpoint in
(``drarl/work/jobs/progress/<job_id>``: it lives in the store, so any trainer can resume the job)
and finally the candidate with its gate (``drarl/work/jobs/done/<job_id>``).

The child (:func:`run_job`) is ``drarl retrain``'s code (:func:`drarl_sumo.rl.retrain.retrain`)
with the job's method, frames and seed, started from ``base/policy.pt`` with its critics, then
the publish gate (:func:`run_gate`). It runs in the job folder with relative paths only, so the
run's ``config.json`` is the same on every machine and a checkpoint made by one trainer resumes
on another. It speaks JSON lines on its stdout (``metrics``, ``checkpoint``, ``evaluating``,
``heartbeat``, ``done``); whatever a library prints goes to ``job.log``.

Pitfalls handled here:

* the child asks Linux to kill it when the trainer dies (``PR_SET_PDEATHSIG``, as the reasoning
  worker does), so a ``kill -9`` of a trainer leaves no training running that nobody reports;
* the child ignores SIGTERM / SIGINT: a stop of the service (signals reach the whole process
  group) stops the trainer, whose token goes away, and the job goes back to the queue with its
  last checkpoint; the child then dies with its parent;
* a job's env runs in the child's own process (``inline_env``): libsumo runs one simulation per
  process and nothing is left behind when the child is killed.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drarl_sumo.service import bus
from drarl_sumo.service.jobs import (
    CHUNK_BYTES,
    POLICY_FILES,
    GateConfig,
    gate_lines,
    pack_folder,
    unpack_archive,
)

log = logging.getLogger("drarl.service")
#: Shortest pause between two progress reports without a checkpoint [s].
REPORT_EVERY_S = 5.0
#: Why a job's child was stopped when the store gave the job to another trainer.
LOST = "lost the job"


def _json_line(out: Any, obj: dict[str, Any]) -> None:
    out.write((json.dumps(obj, separators=(",", ":")) + "\n").encode())
    out.flush()


# ================================================================================ the role
def _verdict(answer: dict | None) -> str:
    """A report's fate from the store's answer (None: an error reply or none at all)."""
    if answer is None:
        return "failed"
    return "ok" if answer.get("accepted") else "lost"


@dataclass
class TrainerRole:
    """A trainer: one job at a time (see the module doc).

    Args:
        session: an open zenoh session reaching the ingest role.
        workdir: where jobs are unpacked and run (``workdir/jobs/<job_id>``; ``workdir/mild``
            caches the gate's generated mild cases).
        name: this trainer's name (unique on the network).
        idle_s: longest pause between claims when no job is queued.
        keep_jobs: keep a finished job's folder (for a look at its run); else it is removed.
    """

    session: Any
    workdir: Path
    name: str = ""
    idle_s: float = 2.0
    keep_jobs: bool = True
    jobs_done: int = 0
    _proc: Any = field(default=None, repr=False)

    def __post_init__(self) -> None:
        from drarl_sumo.service.server import worker_name

        self.name = self.name or worker_name()
        # absolute: the job's child runs in its job folder, where a relative path means nothing
        self.workdir = Path(self.workdir).resolve()
        (self.workdir / "jobs").mkdir(parents=True, exist_ok=True)
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._handles = [
            self.session.declare_subscriber(bus.JOB_EVENTS, lambda _s: self._wake.set()),
            self.session.liveliness().declare_token(bus.alive_key("trainer", self.name)),
        ]

    def stop(self) -> None:
        """Ask :meth:`run` to return; a job in hand goes back to the queue (its token goes away)."""
        self._stop.set()
        self._wake.set()
        proc = self._proc
        if proc is not None:
            with contextlib.suppress(OSError):
                proc.kill()

    def close(self) -> None:
        self.stop()
        for handle in self._handles:
            with contextlib.suppress(Exception):
                handle.undeclare()

    def run(self, until: Callable[[], bool] | None = None) -> None:
        while not self._stop.is_set() and not (until is not None and until()):
            try:
                worked = self.work_one()
            except Exception:  # the bus or the disk failed us: log, wait, try again
                log.exception("trainer %s", self.name)
                worked = False
                self._stop.wait(self.idle_s)
            if not worked:
                self._wake.wait(self.idle_s)
                self._wake.clear()

    # -------------------------------------------------------------------------- the bus
    def _claim(self) -> tuple[dict[str, Any], bytes] | None:
        for reply in self.session.get(f"{bus.JOB_CLAIM}?worker={self.name}", timeout=60.0):
            if reply.ok is None:
                log.warning("trainer %s: claim refused: %s", self.name, reply.err.payload.to_string())
                continue
            head = json.loads(reply.ok.attachment.to_bytes()) if reply.ok.attachment is not None else {}
            if head.get("job_id"):
                return head, reply.ok.payload.to_bytes()
        return None

    def _send(
        self, key: str, params: str, payload: bytes | None = None, attachment: bytes | None = None
    ) -> dict | None:
        """One query to the ingest role, retried while it is away (until stopped); its JSON answer."""
        deadline = time.monotonic() + 600.0
        while time.monotonic() < deadline and not self._stop.is_set():
            for reply in self.session.get(
                f"{key}?{params}", payload=payload, attachment=attachment, timeout=60.0
            ):
                if reply.ok is not None:
                    return json.loads(reply.ok.payload.to_bytes())
                text = reply.err.payload.to_string()
                if "Timeout" not in text:
                    log.error("trainer %s: %s refused: %s", self.name, key, text)
                    return None
            self._stop.wait(2.0)
        return None

    def _progress(
        self, job_id: str, frames: int, *, state: str | None = None, checkpoint: bytes | None = None
    ) -> str:
        """Report to the store: ``"ok"``, ``"lost"`` (the job is no longer this trainer's: stop
        it) or ``"failed"`` (an error reply, or no answer for 10 min: the job goes on, and a
        checkpoint is tried again at the next one)."""
        params = f"worker={self.name};frames={int(frames)}" + (f";state={state}" if state else "")
        if checkpoint is None:
            return _verdict(self._send(bus.job_progress_key(job_id), params))
        sha = hashlib.sha256(checkpoint).hexdigest()
        parts = max(1, -(-len(checkpoint) // CHUNK_BYTES))
        verdict = "failed"
        for _attempt in range(2):  # a part refused (a gap after an ingest restart): start over once
            for i in range(parts):
                chunk = checkpoint[i * CHUNK_BYTES : (i + 1) * CHUNK_BYTES]
                answer = self._send(
                    bus.job_progress_key(job_id), f"{params};part={i};parts={parts};sha256={sha}", chunk
                )
                verdict = _verdict(answer)
                if verdict != "ok":
                    break
            if verdict != "failed":
                return verdict
        return verdict

    def _fetch(self, job_id: str, name: str, part: int = 0) -> bytes | None:
        """One input of the job held (a case, or a part of its checkpoint); None if refused."""
        for reply in self.session.get(
            f"{bus.job_input_key(job_id)}?worker={self.name};name={name};part={part}", timeout=60.0
        ):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            log.warning(
                "trainer %s: input %s of %s: %s", self.name, name, job_id, reply.err.payload.to_string()
            )
        return None

    def _fetch_checkpoint(self, job_id: str, info: dict[str, Any]) -> bytes | None:
        """The job's last checkpoint from the store, part by part, checked against its hash."""
        size, step = int(info["size"]), int(info["part_bytes"])
        buf = bytearray()
        for i in range(max(1, -(-size // step))):
            got = self._fetch(job_id, "checkpoint", i)
            if got is None:
                return None
            buf.extend(got)
        data = bytes(buf)
        return data if hashlib.sha256(data).hexdigest() == info["sha256"] else None

    # -------------------------------------------------------------------------- one job
    def work_one(self) -> bool:
        """Claim and run one job; False when none was queued."""
        got = self._claim()
        if got is None:
            return False
        head, bundle = got
        job_id = str(head["job_id"])
        folder = self.workdir / "jobs" / job_id
        if folder.exists():
            shutil.rmtree(folder)  # whatever an earlier attempt left: the store's checkpoint wins
        unpack_archive(bundle, folder)
        for name in head.get("inputs", []):
            data = self._fetch(job_id, name)
            if data is None:
                log.warning("trainer %s: job %s: input %s could not be fetched", self.name, job_id, name)
                return self._give_back(job_id)
            (folder / name).parent.mkdir(parents=True, exist_ok=True)
            (folder / name).write_bytes(data)
        if head.get("checkpoint"):
            data = self._fetch_checkpoint(job_id, head["checkpoint"])
            if data is None:
                log.warning("trainer %s: job %s: its checkpoint could not be fetched", self.name, job_id)
                return self._give_back(job_id)
            unpack_archive(data, folder / "run")
        (folder / "job.json").write_text(json.dumps(head, indent=1))
        log.info(
            "trainer %s: job %s (%s, %d frames%s)",
            self.name,
            job_id,
            head["spec"]["method"],
            head["frames_total"],
            f", resumed at {head['checkpoint_frames']}" if head.get("checkpoint_frames") else "",
        )
        ok, detail = self._run_child(job_id, folder)
        if self._stop.is_set():
            log.warning("trainer %s: stopped during job %s (it goes back to the queue)", self.name, job_id)
            return True
        if detail == LOST:  # another trainer has it now: hand nothing in
            log.warning("trainer %s: job %s is no longer ours; dropped", self.name, job_id)
            return True
        if ok:
            params = f"worker={self.name}"
            answer = self._send(
                bus.job_done_key(job_id),
                params,
                (folder / "candidate.tar").read_bytes(),
                (folder / "gate.json").read_bytes(),
            )
            job = (answer or {}).get("job") or {}
            log.info(
                "trainer %s: job %s %s (%s)",
                self.name,
                job_id,
                job.get("state"),
                job.get("candidate_version"),
            )
        else:
            log.error("trainer %s: job %s failed: %s", self.name, job_id, detail)
            self._send(bus.job_done_key(job_id), f"worker={self.name};error", detail.encode())
        self.jobs_done += 1
        if not self.keep_jobs:
            shutil.rmtree(folder, ignore_errors=True)
        return True

    def _give_back(self, job_id: str) -> bool:
        """Release a job this trainer could not start (it goes back to the queue at once)."""
        self._send(bus.job_done_key(job_id), f"worker={self.name};release")
        self._stop.wait(self.idle_s)
        return True

    def _run_child(self, job_id: str, folder: Path) -> tuple[bool, str]:
        """Run the job's child, relaying its events; ``(finished, why not)``."""
        cmd = [sys.executable, "-m", "drarl_sumo.service.trainer", str(folder), "--parent", str(os.getpid())]
        mild = self.workdir / "mild"
        cmd += ["--mild-cache", str(mild)]
        with (folder / "job.log").open("ab") as errlog:
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=errlog, cwd=folder)
        self._proc = proc
        last_report = 0.0
        done = False
        try:
            assert proc.stdout is not None
            for raw in proc.stdout:
                try:
                    event = json.loads(raw)
                except ValueError:
                    continue
                kind = event.get("event")
                now = time.monotonic()
                report = None
                if kind == "checkpoint":
                    path = folder / str(event["file"])
                    report = self._progress(job_id, int(event["frames"]), checkpoint=path.read_bytes())
                    if report == "failed":
                        log.warning(
                            "trainer %s: job %s: checkpoint not handed in (next one)", self.name, job_id
                        )
                    path.unlink(missing_ok=True)
                elif kind == "evaluating":
                    report = self._progress(job_id, int(event.get("frames", 0)), state="evaluating")
                elif kind in ("metrics", "heartbeat") and now - last_report >= REPORT_EVERY_S:
                    report = self._progress(job_id, int(event.get("frames", 0)))
                if report is not None:
                    last_report = now
                if report == "lost":
                    proc.kill()
                    return False, LOST
                elif kind == "done":
                    done = True
            proc.wait()
        finally:
            self._proc = None
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        if done and proc.returncode == 0:
            return True, ""
        tail = (folder / "job.log").read_text(errors="replace").strip().splitlines()[-1:] or ["no output"]
        return False, f"the job's process ended with status {proc.returncode}: {tail[0][:500]}"


# ================================================================================ the child
def _pack_checkpoint(run: Path, dest: Path) -> None:
    """The run folder's resumable state (checkpoint, its buffer, the normal-driving buffer,
    metrics, config, current policy) as one archive, written atomically."""
    from drarl_sumo.durable import write_bytes_atomic

    names = [p.relative_to(run) for p in sorted(run.rglob("*")) if p.is_file() and "policies" not in p.parts]
    write_bytes_atomic(dest, pack_folder(run, [str(n) for n in names]))


def mild_family_of(net: str) -> str | None:
    """The shipped mild-variant family on ``net`` (None: none)."""
    from drarl_sumo.scenarios.spec import family_names, load_family

    for name in family_names():
        fam = load_family(name)
        nets = fam.params.get("net")
        nets = [nets] if isinstance(nets, str) else list(nets or [])
        if fam.mild and net in nets:
            return name
    return None


def _imagination_outcomes(
    policy: Any,
    net: str,
    cases: list[Any],
    modes: tuple[str, ...],
    episodes: int,
    seed: int,
    beat: Callable[[], None],
) -> dict[str, list[int]]:
    """0/1 passed / collided per (case, mode, episode), in a fixed order (paired across policies)."""
    from drarl_sumo.envs.imagination import ImaginationEnv, ImaginationEnvConfig

    passed, collided = [], []
    for i, tc in enumerate(cases):
        for mode in modes:
            env = ImaginationEnv(
                ImaginationEnvConfig.from_policy(net, policy.env_overrides, switch=mode), [tc]
            )
            try:
                for e in range(episodes):
                    obs, _ = env.reset(seed=seed + 1000 * i + e)
                    done, info = False, {}
                    while not done:
                        obs, _r, terminated, truncated, info = env.step(policy(obs))
                        done = terminated or truncated
                    passed.append(int(info["outcome"] == "passed"))
                    collided.append(int(info["outcome"] == "collision"))
                    beat()
            finally:
                env.close()
    return {"passed": passed, "collided": collided}


def run_gate(
    job: dict[str, Any], gate: GateConfig, mild_cache: Path, beat: Callable[[], None]
) -> dict[str, Any]:
    """The publish gate of ``run/policy.pt`` against ``base/policy.pt`` (paired, same seeds)."""
    from drarl_sumo.envs.imagination import TrainingCase
    from drarl_sumo.mcap_io import read_case
    from drarl_sumo.reasons import read_reasons
    from drarl_sumo.rl.evaluate import evaluate_policy
    from drarl_sumo.rl.policy import load_policy
    from drarl_sumo.scenarios.generate import evaluate_suite, generate

    net = job["net"]
    policies = {"candidate": "run/policy.pt", "parent": "base/policy.pt"}
    loaded = {k: load_policy(v, net) for k, v in policies.items()}
    results: dict[str, Any] = {}
    timing: dict[str, float] = {}
    heldout = sorted(Path("heldout").glob("*.mcap")) if Path("heldout").is_dir() else []
    if heldout:
        t0 = time.perf_counter()
        reasons = read_reasons("heldout.jsonl")
        cases = []
        for path in heldout:
            case = read_case(path)
            cases.append(TrainingCase(case, reasons.get(case.case_id)))
        results["heldout"] = {
            k: _imagination_outcomes(p, net, cases, ("b", "d"), gate.episodes_per_mode, gate.seed, beat)
            for k, p in loaded.items()
        }
        timing["heldout_s"] = time.perf_counter() - t0
    family = mild_family_of(net)
    if gate.mild_cases > 0 and family is not None:
        t0 = time.perf_counter()
        folder = mild_cache / f"{family}-n{gate.mild_cases}-seed{gate.seed}"
        if (
            not (folder / "generate.json").is_file()
            or json.loads((folder / "generate.json").read_text()).get("accepted", 0) < gate.mild_cases
        ):
            generate(family, gate.mild_cases, gate.seed, folder, progress=False, force=True)
        beat()
        results["mild"] = {
            k: evaluate_suite(v, folder, progress=False, on_case=lambda _r: beat())
            for k, v in policies.items()
        }
        results["mild_family"] = family
        timing["mild_s"] = time.perf_counter() - t0
    if gate.traffic_episodes > 0:
        t0 = time.perf_counter()
        results["traffic"] = {
            k: evaluate_policy(
                p,
                net,
                gate.traffic_episodes,
                gate.seed,
                env_overrides=p.env_overrides,
                on_episode=lambda _r: beat(),
            )
            for k, p in loaded.items()
        }
        timing["traffic_s"] = time.perf_counter() - t0
    summary = {
        part: {
            k: {m: v for m, v in r.items() if m in ("pass_rate", "collision_rate", "stuck_rate", "episodes")}
            for k, r in results[part].items()
        }
        for part in ("mild", "traffic")
        if part in results
    }
    if "heldout" in results:
        summary["heldout"] = {
            k: {
                "pass_rate": sum(r["passed"]) / max(len(r["passed"]), 1),
                "collision_rate": sum(r["collided"]) / max(len(r["collided"]), 1),
                "episodes": len(r["passed"]),
            }
            for k, r in results["heldout"].items()
        }
    # what the store decides on (it computes the lines itself, with its gate settings): the
    # held-out episodes one by one (paired), the rates of the rest
    measured = {k: v for k, v in summary.items() if k != "heldout"}
    if "heldout" in results:
        measured["heldout"] = results["heldout"]
    return {
        "results": measured,
        "lines": gate_lines(measured, gate),  # the trainer's own view, replaced by the store's
        "summary": summary,
        "config": gate.__dict__,
        "timing": timing,
        "heldout_cases": len(heldout),
    }


def run_job(folder: Path, out: Any, mild_cache: Path) -> int:
    """The child: the job's fine-tuning (resumed when ``run/ckpt.pt`` is there), then its gate."""
    import torch

    from drarl_sumo.durable import write_text_atomic
    from drarl_sumo.rl.retrain import RetrainConfig, load_cases, retrain

    torch.set_num_threads(1)
    os.chdir(folder)
    job = json.loads(Path("job.json").read_text())
    spec = job["spec"]
    gate = GateConfig.from_json(job.get("gate_config"))
    settings = {"inline_env": True, **spec.get("retrain", {})}
    cfg = RetrainConfig(
        method=spec["method"],
        frames=int(spec["frames"]),
        seed=int(spec["seed"]),
        out="run",
        policy="base/policy.pt",
        **settings,
    )
    cases = load_cases(["cases"], cfg.method, "reasons.jsonl")
    resume = Path("run/ckpt.pt").is_file()
    t0 = time.perf_counter()
    Path("upload").mkdir(exist_ok=True)

    def on_checkpoint(frames: int) -> None:
        name = f"upload/checkpoint-{frames:09d}.tar"
        _pack_checkpoint(Path("run"), Path(name))
        _json_line(out, {"event": "checkpoint", "frames": frames, "file": name})

    retrain(
        cfg,
        cases,
        resume=resume,
        progress=False,
        on_metrics=lambda row: _json_line(
            out, {"event": "metrics", "frames": int(row["frames"]), "pass_rate": row["pass_rate"]}
        ),
        on_checkpoint=on_checkpoint,
    )
    train_s = time.perf_counter() - t0
    last = Path("run/metrics.jsonl").read_text().strip().splitlines()[-1:]
    phases = json.loads(last[0]) if last else {}
    _json_line(out, {"event": "evaluating", "frames": cfg.frames})
    t1 = time.perf_counter()
    result = run_gate(
        job, gate, mild_cache, lambda: _json_line(out, {"event": "heartbeat", "frames": cfg.frames})
    )
    result["timing"] = {
        "train_s": train_s,  # this attempt's: normal driving, set-up, collection, updates, checkpoints
        "collect_s": phases.get("collect_s"),  # the whole run's (a resumed run carries them on)
        "update_s": phases.get("update_s"),
        "gate_s": time.perf_counter() - t1,
        **result["timing"],
        "resumed": resume,
    }
    write_text_atomic(Path("gate.json"), json.dumps(result, indent=1))
    Path("candidate.tar").write_bytes(pack_folder(Path("run"), POLICY_FILES))
    _json_line(out, {"event": "done"})
    return 0


def main(argv: list[str] | None = None) -> int:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parser = argparse.ArgumentParser(prog="python -m drarl_sumo.service.trainer")
    parser.add_argument("folder", type=Path)
    parser.add_argument("--parent", type=int, default=os.getppid())
    parser.add_argument("--mild-cache", type=Path, required=True)
    args = parser.parse_args(argv)
    from drarl_sumo.service.worker import die_with_parent  # the reasoning worker's, the same need

    die_with_parent(args.parent)
    out = os.fdopen(os.dup(1), "wb")  # the events' own descriptor; library prints go to job.log
    os.dup2(2, 1)
    logging.basicConfig(level=logging.WARNING)
    return run_job(args.folder.resolve(), out, args.mild_cache.resolve())


if __name__ == "__main__":
    sys.exit(main())
