"""Service throughput on loopback: uploads/s of 1 MB cases, reason-query latency, reasoned cases/s.

Real processes: ``drarl serve --role ingest`` as the zenoh router on a free port, reasoners as
``drarl serve --role reasoner`` processes, and this process as the client.

* ``service_upload``: uploads/s of distinct ~1 MB cases (a real sample case with its objects
  copied, shifted and jittered until the MCAP holds 1 MB), 4 uploads in flight; each reply
  comes after validation, the fsync'ed file and the SQLite commit.
* ``service_query``: latency of ``drarl/reasons/{vehicle_id}/{case_id}`` gets, median and p99 [ms], one at a
  time.
* ``service_reason_1w`` / ``service_reason_2w``: reasoned cases/s with 1 and 2 reasoner
  processes (default reasoning settings, the shipped predictor), on distinct copies of the real
  sample cases; the clock runs from the first upload to the last reason.
* ``service_job``: one retrain job through the service (a router + ingest, a reasoner, a
  trainer process): ``drarl generate pedestrian_rush`` cases uploaded and reasoned, a ``drarl``
  job of ``--job-frames`` frames on one of them with the others held out, and its wall time by
  phase as the trainer measured it (normal driving + set-up, collection, SAC updates, and the
  gate: held-out imagination episodes, mild cases, normal traffic), the claim-to-candidate time
  from the store, and what that makes per hour for one trainer.

One JSON line each on stdout. Run: ``.venv/bin/python benchmarks/bench_service.py [--uploads N]
[--cases N] [--job-frames N] [--only job]``. On a 2-core machine the 2-worker figure is bounded
by the cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DRARL = [sys.executable, "-m", "drarl_sumo.cli"]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start(args: list[str], log: Path) -> subprocess.Popen:
    out = log.open("wb")
    proc = subprocess.Popen([*DRARL, "serve", *args], stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)
    deadline = time.monotonic() + 120
    while "drarl serve: role" not in log.read_text(errors="replace"):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"drarl serve failed:\n{log.read_text(errors='replace')}")
        time.sleep(0.1)
    return proc


def _stop(*procs: subprocess.Popen) -> None:
    for p in procs:
        p.send_signal(signal.SIGTERM)
    for p in procs:
        p.wait(timeout=60)


def _samples():
    from drarl_sumo.mcap_io import read_case

    return [read_case(p) for p in sorted((ROOT / "scenarios" / "samples").glob("*/cases/*.mcap"))]


def big_case(base, target_bytes: int = 2**20, version: str | None = None):
    """``base`` with its objects copied (shifted 3 m per copy, jittered) until the MCAP (in format
    ``version``, default the writer's) is >= target."""
    from drarl_sumo.cases import ObjectTracks
    from drarl_sumo.mcap_io import case_to_bytes

    rng = np.random.default_rng(0)
    obj = base.objects
    copies = 1
    while True:
        parts = []
        for c in range(copies):
            jitter = rng.normal(scale=0.01, size=obj.x.shape)
            parts.append(
                {
                    "ids": tuple(f"{i}~{c}" for i in obj.ids) if c else obj.ids,
                    "kinds": obj.kinds,
                    "x": obj.x + 3.0 * c + jitter,
                    "y": obj.y + jitter,
                    "yaw": obj.yaw,
                    "vx": obj.vx,
                    "vy": obj.vy,
                    "length_m": obj.length_m,
                    "width_m": obj.width_m,
                    "valid": obj.valid,
                }
            )
        tracks = ObjectTracks(
            ids=tuple(i for p in parts for i in p["ids"]),
            kinds=tuple(k for p in parts for k in p["kinds"]),
            **{
                k: np.concatenate([p[k] for p in parts])
                for k in ("x", "y", "yaw", "vx", "vy", "length_m", "width_m", "valid")
            },
        )
        case = dataclasses.replace(base, objects=tracks)
        if len(case_to_bytes(case, **_version(version))) >= target_bytes:
            return case
        copies += 1


def _latency_ms(lat: list[float]) -> tuple[float, float]:
    """(median, p99) of latencies [ms], rounded for the JSON rows."""
    return round(statistics.median(lat), 3), round(float(np.percentile(lat, 99)), 3)


def _version(version: str | None) -> dict[str, str]:
    return {} if version is None else {"version": version}


def bench_reasoning(n_workers: int, samples, n_cases: int, ingest, tmp: Path) -> None:
    """Reasoned cases/s with ``n_workers`` reasoner processes."""
    import sqlite3

    from drarl_sumo.mcap_io import case_to_bytes
    from drarl_sumo.service import bus, client

    port, proc = ingest(f"reason{n_workers}")
    session = bus.client([f"tcp/127.0.0.1:{port}"]).open()
    workers = []
    try:
        cases = []
        for i in range(n_cases):
            base = samples[i % len(samples)]
            cid = f"r{n_workers}-{i:03d}"
            cases.append((cid, base.vehicle_id, case_to_bytes(dataclasses.replace(base, case_id=cid))))
        for cid, vehicle, data in cases:  # the whole queue first, then the workers
            assert client.upload_bytes(session, data, cid, vehicle).status == "stored"
        workers = [
            _start(
                ["--role", "reasoner", "--connect", f"tcp/127.0.0.1:{port}"], tmp / f"r{n_workers}-{w}.log"
            )
            for w in range(n_workers)
        ]
        done = client.wait_for_reasons(session, [c for c, _, _ in cases], timeout=1800, poll_s=0.1)
    finally:
        session.close()
        _stop(*workers, proc)
    # the clock: the first claim to the last reason, from the store (no upload or start-up time)
    db = sqlite3.connect(tmp / f"reason{n_workers}" / "index.sqlite")
    first_claim, last_reason = db.execute(
        "SELECT MIN(c.claimed_at), MAX(r.reasoned_at) FROM cases c JOIN reasons r USING (vehicle_id, case_id)"
    ).fetchone()
    db.close()
    dt = last_reason - first_claim
    print(
        json.dumps(
            {
                "bench": f"service_reason_{n_workers}w",
                "workers": n_workers,
                "cases": len(done),
                "cases_per_s": round(len(done) / dt, 3),
                "seconds": round(dt, 2),
                "cpus": os.cpu_count(),
            }
        ),
        flush=True,
    )


#: The job bench's gate: the production defaults (services/drarl.toml) but for the held-out cases,
#: which are whatever the generated set leaves.
JOB_TOML = """
[trainer]
in_all = false
"""


def bench_job(frames: int, n_cases: int, ingest, tmp: Path) -> None:
    """One retrain job's wall time by phase (see the module doc)."""
    from drarl_sumo.service import bus, client

    cases_dir = tmp / "job_cases"
    subprocess.run(
        [
            *DRARL,
            "generate",
            "pedestrian_rush",
            "--n",
            str(n_cases),
            "--seed",
            "21",
            "--out",
            str(cases_dir),
            "--quiet",
        ],
        check=True,
        cwd=ROOT,
    )
    port, proc = ingest("job")
    config = tmp / "job.toml"
    config.write_text(JOB_TOML)
    connect = ["--connect", f"tcp/127.0.0.1:{port}", "--config", str(config)]
    reasoner = _start(["--role", "reasoner", *connect], tmp / "job-reasoner.log")
    trainer = _start(
        ["--role", "trainer", *connect, "--trainer-dir", str(tmp / "job-trainer")], tmp / "job-trainer.log"
    )
    session = bus.client([f"tcp/127.0.0.1:{port}"]).open()
    try:
        files = sorted((cases_dir / "cases").glob("*.mcap"))
        subprocess.run(
            [*DRARL, "upload", *map(str, files), "--connect", f"tcp/127.0.0.1:{port}"],
            check=True,
            cwd=ROOT,
            capture_output=True,
        )
        client.wait_for_reasons(session, [f.stem for f in files], timeout=600)
        t0 = time.perf_counter()
        job = client.submit_job(session, {"net": "intersection", "limit": 1, "frames": frames, "seed": 0})
        job = client.wait_for_job(session, job["job_id"], timeout=6 * 3600)
        wall = time.perf_counter() - t0
    finally:
        session.close()
        _stop(trainer, reasoner, proc)
    timing = (job.get("gate") or {}).get("timing", {})
    other = timing.get("train_s", 0.0) - (timing.get("collect_s") or 0.0) - (timing.get("update_s") or 0.0)
    print(
        json.dumps(
            {
                "bench": "service_job",
                "state": job["state"],
                "frames": frames,
                "heldout_cases": len(job["heldout"]),
                "wall_s": round(wall, 1),
                "normal_driving_and_setup_s": round(other, 1),
                "collect_s": round(timing.get("collect_s") or 0.0, 1),
                "update_s": round(timing.get("update_s") or 0.0, 1),
                "gate_s": round(timing.get("gate_s", 0.0), 1),
                "gate_heldout_s": round(timing.get("heldout_s", 0.0), 1),
                "gate_mild_s": round(timing.get("mild_s", 0.0), 1),
                "gate_traffic_s": round(timing.get("traffic_s", 0.0), 1),
                "jobs_per_hour_per_trainer": round(3600.0 / wall, 2),
                "cpus": os.cpu_count(),
            }
        ),
        flush=True,
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--uploads", type=int, default=40, help="1 MB uploads timed")
    p.add_argument("--queries", type=int, default=300, help="reason queries timed")
    p.add_argument("--cases", type=int, default=48, help="cases reasoned per worker count")
    p.add_argument(
        "--job-frames", type=int, default=15_000, help="frames of the job bench (the default job's)"
    )
    p.add_argument("--job-cases", type=int, default=6, help="generated cases of the job bench")
    p.add_argument(
        "--validate-workers", type=int, default=None, help="the ingest's validating processes (upload rows)"
    )
    p.add_argument(
        "--format",
        default=None,
        help="the uploads' case format (default: the writer's, drarl.case/2; drarl.case/1 for the old one)",
    )
    p.add_argument(
        "--only",
        choices=("job", "upload"),
        default=None,
        help="just the job row, or just the upload rows (with queries during the uploads)",
    )
    args = p.parse_args()
    from drarl_sumo.service import bus, client

    tmp = Path(tempfile.mkdtemp(prefix="bench_service_"))
    if args.only == "upload":
        extra = [] if args.validate_workers is None else ["--validate-workers", str(args.validate_workers)]
        bench_upload_with_queries(args.uploads, _ingest_factory(tmp, extra), version=args.format)
        return 0
    if args.only == "job":
        bench_job(args.job_frames, args.job_cases, _ingest_factory(tmp), tmp)
        return 0
    samples = _samples()
    big = big_case(samples[0], version=args.format)
    uploads = _distinct(big, "big", args.uploads, args.format)
    size_mb = statistics.mean(len(b) for _, b in uploads) / 2**20

    ingest = _ingest_factory(tmp)

    # ---------------------------------------------------------------- uploads and queries
    port, proc = ingest("upload")
    session = bus.client([f"tcp/127.0.0.1:{port}"]).open()
    try:
        dt = _upload_all(session, uploads, big.vehicle_id, 4)
        print(
            json.dumps(
                {
                    "bench": "service_upload",
                    "uploads": len(uploads),
                    "mb_per_case": round(size_mb, 2),
                    "uploads_per_s": round(len(uploads) / dt, 2),
                    "mb_per_s": round(len(uploads) * size_mb / dt, 2),
                }
            ),
            flush=True,
        )
        lat = []
        for i in range(args.queries):
            case_id = uploads[i % len(uploads)][0]
            t = time.perf_counter()
            client.reason(session, case_id, big.vehicle_id)  # pending: no reasoner runs here
            lat.append((time.perf_counter() - t) * 1e3)
        print(
            json.dumps(
                {
                    "bench": "service_query",
                    "queries": len(lat),
                    **dict(zip(("median_ms", "p99_ms"), _latency_ms(lat), strict=True)),
                }
            ),
            flush=True,
        )
    finally:
        session.close()
        _stop(proc)

    for n_workers in (1, 2):
        bench_reasoning(n_workers, samples, args.cases, ingest, tmp)
    bench_job(args.job_frames, args.job_cases, ingest, tmp)
    return 0


def _distinct(big, prefix: str, n: int, version: str | None = None) -> list[tuple[str, bytes]]:
    """``n`` copies of ``big`` as MCAP bytes, each its own case id."""
    from drarl_sumo.mcap_io import case_to_bytes

    return [
        (
            f"{prefix}-{i:03d}",
            case_to_bytes(dataclasses.replace(big, case_id=f"{prefix}-{i:03d}"), **_version(version)),
        )
        for i in range(n)
    ]


def _upload_all(session, uploads: list[tuple[str, bytes]], vehicle_id: str, in_flight: int) -> float:
    """Upload them ``in_flight`` at a time; the wall time [s] (every one must be stored)."""
    from drarl_sumo.service import client

    t0 = time.perf_counter()
    with ThreadPoolExecutor(in_flight) as pool:
        results = list(pool.map(lambda c: client.upload_bytes(session, c[1], c[0], vehicle_id), uploads))
    dt = time.perf_counter() - t0
    assert all(r.status == "stored" for r in results), results[:3]
    return dt


def bench_upload_with_queries(n_uploads: int, ingest, in_flight: int = 4, version: str | None = None) -> None:
    """``service_upload_busy``: distinct 1 MB uploads, ``in_flight`` at a time, while another
    client asks ``drarl/reasons/{vehicle}/{case}`` of a stored case as fast as it is answered."""
    import threading

    from drarl_sumo.service import bus, client

    big = big_case(_samples()[0], version=version)
    uploads = _distinct(big, "busy", n_uploads + 1, version)
    port, proc = ingest("upload_busy")
    session = bus.client([f"tcp/127.0.0.1:{port}"]).open()
    asker = bus.client([f"tcp/127.0.0.1:{port}"]).open()
    try:
        first_id, first = uploads[0]
        assert client.upload_bytes(session, first, first_id, big.vehicle_id).status == "stored"
        lat: list[float] = []
        done = threading.Event()

        def ask() -> None:
            while not done.is_set():
                t = time.perf_counter()
                client.reason(asker, first_id, big.vehicle_id)
                lat.append((time.perf_counter() - t) * 1e3)

        asking = threading.Thread(target=ask, daemon=True)
        asking.start()
        dt = _upload_all(session, uploads[1:], big.vehicle_id, in_flight)
        done.set()
        asking.join(timeout=30)
        print(
            json.dumps(
                {
                    "bench": "service_upload_busy",
                    "uploads": n_uploads,
                    "in_flight": in_flight,
                    "mb_per_case": round(statistics.mean(len(b) for _, b in uploads) / 2**20, 2),
                    "object_states_per_case": int(big.objects.valid.sum()),
                    "uploads_per_s": round(n_uploads / dt, 2),
                    "queries": len(lat),
                    **dict(zip(("query_median_ms", "query_p99_ms"), _latency_ms(lat), strict=True)),
                }
            ),
            flush=True,
        )
    finally:
        session.close()
        asker.close()
        _stop(proc)


def _ingest_factory(tmp: Path, extra: list[str] | None = None):
    """``ingest(name) -> (port, process)``: an ingest role that is its own router, store tmp/name
    (``extra``: more ``drarl serve`` arguments)."""

    def ingest(name: str):
        port = _port()
        proc = _start(
            [
                "--role",
                "ingest",
                "--mode",
                "router",
                "--listen",
                f"tcp/127.0.0.1:{port}",
                "--data",
                str(tmp / name),
                *(extra or []),
            ],
            tmp / f"{name}.log",
        )
        return port, proc

    return ingest


if __name__ == "__main__":
    sys.exit(main())
