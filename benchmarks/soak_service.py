"""Soak of one ``drarl serve``: steady uploads and reason queries for minutes; does its memory grow?

One ``drarl serve --role all`` on loopback (fast reasoning settings, fresh data folder) and, for
``--minutes``, ``--uploads-per-s`` uploads of distinct valid cases (a real sample case under new
case ids, ``dataclasses.replace``; the reasoner of the same process reasons them meanwhile) and
``--queries-per-s`` reason queries (``drarl/reasons/...`` of a random case uploaded before; an
``unknown case`` reply counts as an error). Both run at a fixed rate, each on its own thread;
the service's RSS (and its reasoning worker's) is sampled every ``--sample-s``.

Reported: ``uploads``, ``upload_errors``, ``queries``, ``query_errors``, ``rss_mb_start`` /
``rss_mb_end`` / ``rss_mb_max``, ``rss_slope_mb_per_min`` (least squares over the samples after
the warm-up: ``--warmup-minutes``, at most half the run; None with fewer than 3 such samples)
of the ``drarl serve`` process, the same (``tree_rss_*``) for it plus the processes it started
(its reasoning worker), the query latency median and p99 [ms], ``late_ticks`` (ticks a thread
started behind its schedule: the client could not keep the rate), ``exit_status`` of the final
SIGTERM (0 expected). One JSON line on stdout, progress on stderr. Run::

    .venv/bin/python benchmarks/soak_service.py [--minutes 5] [--uploads-per-s 2] [--queries-per-s 20]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import random
import statistics
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from fuzz_ingest import Memory, Service, start_logging, workdir  # also puts tests/ on sys.path

from drarl_sumo.mcap_io import case_to_bytes, read_case
from drarl_sumo.service import client

log = logging.getLogger("soak_service")
SAMPLES = Path(__file__).resolve().parent.parent / "scenarios" / "samples"


def every(period_s: float, stop: threading.Event, tick: Callable[[], None]) -> int:
    """Call ``tick`` every ``period_s`` until ``stop``; a late tick is not made up for by a burst.

    Returns:
        The number of ticks that started more than one period late.
    """
    late = 0
    due = time.monotonic()
    while not stop.is_set():
        tick()
        due += period_s
        now = time.monotonic()
        if now > due + period_s:
            late += 1
            due = now
        stop.wait(max(0.0, due - now))
    return late


class Soak:
    """The upload, query and sampling threads of one soak run."""

    def __init__(self, args: argparse.Namespace, service: Service, session) -> None:
        self.args = args
        self.service = service
        self.session = session
        self.bases = [read_case(path) for path in sorted(SAMPLES.glob("*/cases/*.mcap"))]
        self.rng = random.Random(args.seed)
        self.uploaded: list[str] = []
        self.counts = {"uploads": 0, "upload_errors": 0, "queries": 0, "query_errors": 0}
        self.latencies_ms: list[float] = []
        self.samples: list[tuple[float, Memory]] = []  # (minutes since start, memory)
        self.late = {"uploads": 0, "queries": 0}
        self.t0 = time.monotonic()
        self._lock = threading.Lock()

    def upload(self) -> None:
        k = self.counts["uploads"]
        base = self.bases[k % len(self.bases)]
        case_id = f"soak-{k:06d}"
        data = case_to_bytes(dataclasses.replace(base, case_id=case_id))
        result = client.upload_bytes(self.session, data, case_id, base.vehicle_id)
        with self._lock:
            self.counts["uploads"] += 1
            if result.status == "stored":
                self.uploaded.append(case_id)
            else:
                self.counts["upload_errors"] += 1
                log.warning("upload %s: %s %s", case_id, result.status, result.detail)

    def query(self) -> None:
        with self._lock:
            if not self.uploaded:
                return
            case_id = self.rng.choice(self.uploaded)
        t = time.perf_counter()
        try:
            client.reason(self.session, case_id)
            error = False
        except client.ServiceError as exc:
            error = True
            log.warning("query %s: %s", case_id, exc)
        ms = (time.perf_counter() - t) * 1e3
        with self._lock:
            self.counts["queries"] += 1
            self.counts["query_errors"] += error
            self.latencies_ms.append(ms)

    def sample(self) -> None:
        mem = self.service.sample()
        if mem is not None:
            self.samples.append(((time.monotonic() - self.t0) / 60.0, mem))
            c = self.counts
            log.info(
                "%.1f min: RSS %.1f MB (%.1f MB with the reasoning worker); "
                "%d uploads (%d errors), %d queries (%d errors)",
                self.samples[-1][0],
                mem.rss_mb,
                mem.tree_rss_mb,
                c["uploads"],
                c["upload_errors"],
                c["queries"],
                c["query_errors"],
            )

    def run(self) -> dict[str, Any]:
        stop = threading.Event()
        a = self.args

        def loop(name: str, period_s: float, tick: Callable[[], None]) -> threading.Thread:
            def body() -> None:
                late = every(period_s, stop, tick)
                if name in self.late:
                    self.late[name] = late

            thread = threading.Thread(target=body, name=name)
            thread.start()
            return thread

        threads = [
            loop("sampler", a.sample_s, self.sample),
            loop("uploads", 1.0 / a.uploads_per_s, self.upload),
            loop("queries", 1.0 / a.queries_per_s, self.query),
        ]
        stop.wait(a.minutes * 60.0)
        stop.set()
        for thread in threads:
            thread.join()
        self.sample()
        return self.summary()

    def _figures(self, prefix: str, field: str, warmup: float) -> dict[str, float | None]:
        """Start, end and max [MiB] of one :class:`Memory` field, and its least-squares slope
        [MiB/min] over the samples after ``warmup`` [min]."""
        series = [(t, getattr(mem, field)) for t, mem in self.samples]
        steady = [(t, mb) for t, mb in series if t >= warmup]
        slope = None
        if len(steady) >= 3:
            slope = round(float(np.polyfit(*np.array(steady).T, 1)[0]), 3)
        mbs = [mb for _, mb in series]
        return {
            f"{prefix}_mb_start": round(mbs[0], 1) if mbs else None,
            f"{prefix}_mb_end": round(mbs[-1], 1) if mbs else None,
            f"{prefix}_mb_max": round(max(mbs), 1) if mbs else None,
            f"{prefix}_slope_mb_per_min": slope,
        }

    def summary(self) -> dict[str, Any]:
        a = self.args
        warmup = min(a.warmup_minutes, a.minutes / 2)
        lat = self.latencies_ms
        return {
            "bench": "soak_service",
            "minutes": a.minutes,
            **self.counts,
            **self._figures("rss", "rss_mb", warmup),
            **self._figures("tree_rss", "tree_rss_mb", warmup),
            "slope_from_minute": warmup,
            "rss_samples": len(self.samples),
            "query_median_ms": round(statistics.median(lat), 3) if lat else None,
            "query_p99_ms": round(float(np.percentile(lat, 99)), 3) if lat else None,
            "late_ticks": dict(self.late),
        }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=5.0, help="length of the soak")
    p.add_argument("--uploads-per-s", type=float, default=2.0, help="uploads of distinct valid cases")
    p.add_argument("--queries-per-s", type=float, default=20.0, help="reason queries")
    p.add_argument("--sample-s", type=float, default=5.0, help="RSS sampling period [s]")
    p.add_argument("--warmup-minutes", type=float, default=1.0, help="samples left out of the slope")
    p.add_argument("--seed", type=int, default=3, help="seed of the queried ids")
    p.add_argument("--keep", action="store_true", help="keep the data folder and the service log")
    args = p.parse_args()
    start_logging()
    with workdir("soak_service_", args.keep) as tmp:
        service = Service(tmp)
        try:
            service.start()
            session = service.session()
            try:
                result = Soak(args, service, session).run()
            finally:
                session.close()
            result["exit_status"] = service.stop()
            result["peak_rss_mb"] = round(service.peak_rss_mb, 1)
        finally:
            if service.alive():
                service.kill()
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
