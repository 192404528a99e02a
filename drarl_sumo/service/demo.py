"""``make run``: the service on its embedded default, fed by ``drarl upload``, asked for reasons.

``python -m drarl_sumo.service.demo FOLDER...`` starts ``drarl serve`` (role all, loopback),
uploads every case of the ``drarl generate`` folders with ``drarl upload``, waits for their
reasons, prints one row per case (case, family, verdict, flagged object, b, d), then closes the
loop: a small retrain job on the intersection's policy-failure cases (:data:`DEMO_JOB`), followed
to its end, with its gate table and the version it made (published or rejected, and why), and
stops the service with SIGTERM. The family comes from each folder's ``generate.json``; the
reasoning itself never sees it.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from drarl_sumo.service import bus, client

DRARL = [sys.executable, "-m", "drarl_sumo.cli"]
#: The demo's job: DRARL on one of the intersection's policy-failure cases, the others held out
#: for the gate; small enough for ``make run`` (about a minute of training and gating).
DEMO_JOB = {
    "net": "intersection",
    "limit": 1,
    "frames": 1000,
    "seed": 0,
    "retrain": {"offline_frames": 500, "checkpoint_every": 500, "metrics_every": 250},
}
#: The demo service's gate: the held-out cases in both switch modes, a few mild cases, a little
#: normal traffic (the production gate in services/drarl.toml is larger).
DEMO_TOML = """
[jobs.gate]
heldout_cases = 5
episodes_per_mode = 3
mild_cases = 4
traffic_episodes = 10
"""


def _wait_ready(proc: subprocess.Popen, log: Path, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if "drarl serve: role" in log.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise SystemExit(f"drarl serve exited ({proc.returncode}):\n{log.read_text(errors='replace')}")
        time.sleep(0.2)
    raise SystemExit(f"drarl serve not ready after {timeout:.0f} s (log: {log})")


def _truth(folders: list[Path]) -> dict[str, str]:
    """The generated ground truth per case (``labels.jsonl``), for the table only."""
    out = {}
    for folder in folders:
        labels = folder / "labels.jsonl"
        if not labels.is_file():
            continue
        for line in labels.read_text().splitlines():
            row = json.loads(line)
            objs = row.get("reason_objects") or []
            out[row["case_id"]] = ", ".join(f"{o['id']}@{o['onset_time']:.1f}" for o in objs) or "-"
    return out


def _families(folders: list[Path]) -> dict[str, str]:
    out = {}
    for folder in folders:
        family = json.loads((folder / "generate.json").read_text()).get("family", folder.name)
        for path in (folder / "cases").glob("*.mcap"):
            out[path.stem] = family
    return out


def _row(case_id: str, family: str, answer: dict, truth: str) -> str:
    objects = answer.get("objects") or []
    d = answer.get("d_time")
    flagged = ", ".join(f"{o['id']} ({o['kind']})" for o in objects) or "-"
    b = ", ".join(f"{o['b_time']:.1f}" for o in objects) or "-"
    verdict = answer.get("verdict", answer.get("state", "?"))
    d_text = "-" if d is None else f"{d:.1f}"
    return f"{case_id:<24} {family:<16} {verdict:<15} {flagged:<44} {b:<12} {d_text:<7} {truth}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="+", type=Path, help="drarl generate output folders")
    p.add_argument("--data", type=Path, default=Path("runs/demo/service"), help="the service's case store")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for all reasons")
    p.add_argument("--no-job", action="store_true", help="stop after the reasons (no retrain job)")
    args = p.parse_args(argv)
    families = _families(args.folders)
    files = sorted(str(f) for folder in args.folders for f in (folder / "cases").glob("*.mcap"))
    args.data.mkdir(parents=True, exist_ok=True)
    log = args.data / "serve.log"
    config = args.data / "demo.toml"
    config.write_text(DEMO_TOML)
    job: dict | None = None
    job_s = 0.0
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [*DRARL, "serve", "--data", str(args.data), "--config", str(config)],
            stdout=out,
            stderr=subprocess.STDOUT,
        )
        try:
            _wait_ready(proc, log)
            print(
                f"drarl serve is up (embedded default, {bus.DEFAULT_ENDPOINT}); uploading {len(files)} cases"
            )
            subprocess.run([*DRARL, "upload", *files], check=False)
            session = bus.client().open()
            try:
                t0 = time.monotonic()
                done = client.wait_for_reasons(session, sorted(families), timeout=args.timeout)
                took = time.monotonic() - t0
                _print_reasons(args.folders, families, done)
                if not args.no_job:
                    t1 = time.monotonic()
                    job = _run_job(session)
                    job_s = time.monotonic() - t1
                status = client.status(session)
            finally:
                session.close()
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                rc = proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                rc = proc.wait()
    print(
        f"\n{len(done)} of {len(families)} cases reasoned ({took:.1f} s after the upload)"
        + (f"; the job took {job_s:.0f} s" if job is not None else "")
        + f"; store counts {status['counts']}, jobs {status.get('jobs')}; service stopped with exit status "
        f"{rc} (log: {log})"
    )
    job_ok = args.no_job or (job is not None and job["state"] in ("published", "rejected"))
    return 0 if len(done) == len(families) and rc == 0 and job_ok else 1


def _print_reasons(folders: list[Path], families: dict[str, str], done: dict) -> None:
    truth = _truth(folders)
    head = f"{'case':<24} {'family':<16} {'verdict':<15} {'flagged object':<44} {'b [s]':<12} {'d [s]':<7}"
    print(f"\n{head} truth (generated: object@onset)")
    for case_id in sorted(families, key=lambda c: (families[c], c)):
        answer = done.get(case_id, {"state": "not reasoned"})
        print(_row(case_id, families[case_id], answer, truth.get(case_id, "?")), flush=True)


def _run_job(session) -> dict:
    """Submit :data:`DEMO_JOB`, print its state changes, then its gate and the versions."""
    from drarl_sumo.cli_jobs import gate_table

    job = client.submit_job(session, DEMO_JOB)
    print(
        f"\nretrain job {job['job_id']}: {DEMO_JOB['frames']} frames of drarl on {job['net']} from "
        f"{job['base_version']}, training on {', '.join(c['case_id'] for c in job['cases'])}, "
        f"{len(job['heldout'])} held out for the gate",
        flush=True,
    )
    t0 = time.monotonic()

    def show(j: dict) -> None:
        print(
            f"  {time.monotonic() - t0:5.0f} s  {j['state']:<10} "
            f"{j['frames_done']}/{j['frames_total']} frames",
            flush=True,
        )

    job = client.wait_for_job(session, job["job_id"], timeout=900, on_change=show)
    print(gate_table(job.get("gate")))
    if job["state"] == "failed":
        print(f"job failed: {job.get('error')}")
    else:
        current = client.fetch_policy(session, net=job["net"])[0]["version"]
        print(
            f"candidate {job['candidate_version']}: {job['state']}; "
            f"the current {job['net']} policy is {current}"
        )
    return job


if __name__ == "__main__":
    sys.exit(main())
