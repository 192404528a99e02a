"""Crash cycles: ``kill -9`` of ``drarl serve`` during uploads, again and again; nothing acknowledged is lost.

``--cycles`` times: start ``drarl serve --role all`` on the same data folder (fast reasoning
settings, a free loopback port), let ``--threads`` client threads upload distinct valid cases
(a real sample case under new case ids, ``dataclasses.replace``) for a random 2-6 s, then
SIGKILL the service in the middle of whatever it is doing (validating, fsyncing, committing,
reasoning). After the last cycle it is started once more and every case that got a ``stored``
reply is waited for until it is reasoned (or failed).

Counted: ``acknowledged`` (``stored`` replies), ``lost`` (acknowledged, but the service does
not know the case or its file ``cases/<sha[:2]>/<sha256>.mcap`` is missing: must be 0),
``reasoned``, ``failed``, ``pending`` (neither within ``--reason-timeout``),
``unacknowledged_stored`` (uploads cut off by a kill that were stored anyway: fine, the
client would have retried), ``max_attempts`` (and ``max_failures`` where the store keeps that
column) over every case, read from ``index.sqlite`` read-only after the final clean stop,
``exit_status`` of that stop (0 expected), ``elapsed_s``. One JSON line on stdout, progress on
stderr. Run::

    .venv/bin/python benchmarks/crash_cycles.py [--cycles 10] [--seed 1] [--threads 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import random
import sqlite3
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from fuzz_ingest import Service, start_logging, workdir  # also puts tests/ on sys.path

from drarl_sumo.mcap_io import case_to_bytes, read_case
from drarl_sumo.service import client

log = logging.getLogger("crash_cycles")
SAMPLES = Path(__file__).resolve().parent.parent / "scenarios" / "samples"


class Uploader:
    """Client threads uploading distinct valid cases until told to stop.

    Args:
        bases: the sample cases the uploads are copies of.
        threads: uploads in flight at once.
    """

    def __init__(self, bases: list[Any], threads: int) -> None:
        self.bases = bases
        self.threads = threads
        self.acknowledged: dict[str, str] = {}  # case id -> sha256 of the bytes that got "stored"
        self.sent: set[str] = set()
        self.errors = 0
        self._count = 0
        self._lock = threading.Lock()

    def _next(self, cycle: int) -> tuple[str, str, bytes]:
        with self._lock:
            k = self._count
            self._count += 1
        base = self.bases[k % len(self.bases)]
        case_id = f"cc-{cycle:02d}-{k:05d}"
        return case_id, base.vehicle_id, case_to_bytes(dataclasses.replace(base, case_id=case_id))

    def _loop(self, session, cycle: int, stop: threading.Event) -> None:
        while not stop.is_set():
            case_id, vehicle, data = self._next(cycle)
            with self._lock:
                self.sent.add(case_id)
            try:
                result = client.upload_bytes(session, data, case_id, vehicle, timeout=10.0)
            except Exception as exc:  # the session of a killed router may raise rather than time out
                log.debug("upload %s: %s", case_id, exc)
                result = client.UploadResult(case_id, "error", str(exc))
            with self._lock:
                if result.status == "stored":
                    self.acknowledged[case_id] = hashlib.sha256(data).hexdigest()
                else:
                    self.errors += 1

    def start(self, session, cycle: int) -> tuple[threading.Event, list[threading.Thread]]:
        stop = threading.Event()
        threads = [
            threading.Thread(target=self._loop, args=(session, cycle, stop), name=f"upload-{i}")
            for i in range(self.threads)
        ]
        for thread in threads:
            thread.start()
        return stop, threads


def store_figures(data: Path) -> dict[str, Any]:
    """Case ids, max attempts (and failures, if the store has that column) from the SQLite index,
    opened read-only."""
    db = sqlite3.connect(f"file:{data / 'index.sqlite'}?mode=ro", uri=True)
    try:
        columns = {row[1] for row in db.execute("PRAGMA table_info(cases)")}
        ids = {row[0] for row in db.execute("SELECT case_id FROM cases")}
        max_attempts = db.execute("SELECT MAX(attempts) FROM cases").fetchone()[0]
        max_failures = (
            db.execute("SELECT MAX(failures) FROM cases").fetchone()[0] if "failures" in columns else None
        )
    finally:
        db.close()
    return {"case_ids": ids, "max_attempts": max_attempts, "max_failures": max_failures}


def run(args: argparse.Namespace, workdir: Path) -> dict[str, Any]:
    rng = random.Random(args.seed)
    bases = [read_case(path) for path in sorted(SAMPLES.glob("*/cases/*.mcap"))]
    uploader = Uploader(bases, args.threads)
    service = Service(workdir)
    t0 = time.monotonic()
    for cycle in range(args.cycles):
        service.start()
        session = service.session()
        stop, threads = uploader.start(session, cycle)
        time.sleep(rng.uniform(args.min_s, args.max_s))
        service.kill()
        stop.set()
        for thread in threads:
            thread.join()
        session.close()
        log.info(
            "cycle %d/%d: killed; %d acknowledged of %d sent so far",
            cycle + 1,
            args.cycles,
            len(uploader.acknowledged),
            len(uploader.sent),
        )

    service.start()
    session = service.session()
    try:
        answers = client.wait_for_reasons(session, list(uploader.acknowledged), timeout=args.reason_timeout)
        status = client.status(session)
    finally:
        session.close()
        exit_status = service.stop()
    elapsed = time.monotonic() - t0

    states: Counter = Counter()
    missing_files = 0
    for case_id, sha in uploader.acknowledged.items():
        answer = answers.get(case_id, {"state": "pending"})
        states["reasoned" if "verdict" in answer else answer.get("state", "pending")] += 1
        if not (service.data / "cases" / sha[:2] / f"{sha}.mcap").is_file():
            missing_files += 1
    figures = store_figures(service.data)
    unacknowledged = (uploader.sent - set(uploader.acknowledged)) & figures["case_ids"]
    return {
        "bench": "crash_cycles",
        "cycles": args.cycles,
        "acknowledged": len(uploader.acknowledged),
        "lost": states["unknown"] + missing_files,
        "reasoned": states["reasoned"],
        "failed": states["failed"],
        "pending": states["pending"],
        "sent": len(uploader.sent),
        "upload_errors": uploader.errors,
        "unacknowledged_stored": len(unacknowledged),
        "max_attempts": figures["max_attempts"],
        "max_failures": figures["max_failures"],
        "reconciled_at_last_start": status.get("reconciled_at_start"),
        "exit_status": exit_status,
        "elapsed_s": round(elapsed, 1),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cycles", type=int, default=10, help="start / upload / kill -9 cycles")
    p.add_argument("--seed", type=int, default=1, help="seed of the cycle lengths")
    p.add_argument("--threads", type=int, default=2, help="upload threads")
    p.add_argument("--min-s", type=float, default=2.0, help="shortest upload burst before the kill [s]")
    p.add_argument("--max-s", type=float, default=6.0, help="longest upload burst before the kill [s]")
    p.add_argument("--reason-timeout", type=float, default=900.0, help="wait for the reasons this long [s]")
    p.add_argument("--keep", action="store_true", help="keep the data folder and the service logs")
    args = p.parse_args()
    start_logging()
    with workdir("crash_cycles_", args.keep) as tmp:
        result = run(args, tmp)
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
