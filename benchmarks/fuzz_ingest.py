"""Hostile uploads against a real ``drarl serve``: N mutated cases over zenoh on loopback.

One ``drarl serve --role all`` (fast reasoning settings, fresh data folder, free loopback port)
and ``--threads`` client threads sending ``--n`` uploads to ``drarl/ingest/{vehicle}/{case}``,
until the count or ``--max-seconds`` is reached:

* most inputs are ``tests/fuzzcases.py`` mutations of the real sample cases (byte-level damage,
  and structure-level damage re-encoded with valid CRCs), uploaded with
  :func:`drarl_sumo.service.client.upload_bytes` under the ids of the case they came from;
  their ``empty`` kind is the empty payload (or a few bytes);
* 1 in 10 goes to a hostile key with a raw ``session.get`` (path traversal, 60 000-character
  ids, wildcards, extra chunks, characters the id pattern refuses) carrying a valid case;
* 1 in 50 is a valid case under a new id (it must be ``stored``), 1 in 50 a sample case as
  it is (``stored`` once, then ``duplicate``), 1 in 50 a query with no payload at all;
* a few are 70 MB payloads (over the 64 MB limit): inputs 1, n/2 and every 25 000th.

Counted: ``error_replies``, ``stored``, ``duplicates``, ``stored_but_invalid`` (answered
``stored``/``duplicate`` but its bytes fail ``case_from_bytes`` here, or a hostile key that was
accepted: must be 0), ``no_replies`` (nothing or zenoh's ``Timeout`` within
``--upload-timeout``), ``unmatched`` (a hostile key no ingest queryable matches: no reply is
right), ``key_refused`` (zenoh refused the key expression before sending),
``internal_errors`` (error replies that are not a named problem), ``crashes`` (the service
died: it is restarted on the same data folder), the service's ``peak_rss_mb`` (``VmHWM`` of
the ``drarl serve`` process, polled every second; ``peak_tree_rss_mb`` adds the processes it
started, ``peak_worker_rss_mb`` is their own peak), ``elapsed_s``, ``inputs_per_s``, the CPU
time of the service and of this client (which of the two bounds the rate), counts per kind and
the most common error labels. At the end the service gets SIGTERM and its ``exit_status`` is
reported (0 expected).

Progress goes to stderr every 10 s; one JSON line goes to stdout at the end. Run::

    .venv/bin/python benchmarks/fuzz_ingest.py [--n 100000] [--max-seconds 1200] [--seed 7] [--threads 2]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import random
import resource
import shutil
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))  # the fuzz inputs and the `drarl serve` subprocess helper

import fuzzcases  # noqa: E402
from service_proc import FAST_TOML, Serve, endpoint, free_port  # noqa: E402

from drarl_sumo.errors import DrarlError  # noqa: E402
from drarl_sumo.service import bus, client  # noqa: E402

log = logging.getLogger("fuzz_ingest")
#: Size of the oversized payloads (over the service's 64 MB default limit) [bytes].
OVERSIZED_BYTES = 70 * 2**20
PROGRESS_EVERY_S = 10.0


# ==================================================================================== service


def memory_mb(pid: int) -> tuple[float, float] | None:
    """``(VmRSS, VmHWM)`` of process ``pid`` [MiB], or None once it is gone."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    values = {}
    for line in text.splitlines():
        name, _, rest = line.partition(":")
        if name in ("VmRSS", "VmHWM"):
            values[name] = int(rest.split()[0]) / 1024  # kB
    if len(values) < 2:  # a zombie has no memory lines
        return None
    return values["VmRSS"], values["VmHWM"]


def descendants(pid: int) -> list[int]:
    """The processes under ``pid`` (children, their children...), from ``/proc/*/stat``."""
    parents: dict[int, list[int]] = defaultdict(list)
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # gone meanwhile
        parents[int(fields[1])].append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        children = parents.get(todo.pop(), [])
        out.extend(children)
        todo.extend(children)
    return out


@dataclass(frozen=True)
class Memory:
    """One look at the service's memory [MiB].

    Attributes:
        rss_mb: the ``drarl serve`` process's resident set.
        tree_rss_mb: the resident sets of it and every process under it (the reasoning worker).
        hwm_mb: the ``drarl serve`` process's peak resident set so far (``VmHWM``).
        child_hwm_mb: the highest peak of any process under it.
    """

    rss_mb: float
    tree_rss_mb: float
    hwm_mb: float
    child_hwm_mb: float


def tree_memory(pid: int) -> Memory | None:
    """The memory of ``pid`` and its descendants, or None once ``pid`` is gone."""
    main = memory_mb(pid)
    if main is None:
        return None
    children = [m for m in map(memory_mb, descendants(pid)) if m is not None]
    return Memory(
        rss_mb=main[0],
        tree_rss_mb=main[0] + sum(m[0] for m in children),
        hwm_mb=main[1],
        child_hwm_mb=max((m[1] for m in children), default=0.0),
    )


def cpu_s(pid: int) -> float | None:
    """User + system CPU time of process ``pid`` so far [s], or None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


class Service:
    """One ``drarl serve --role all`` on loopback, restartable on the same data folder.

    Every start takes a fresh free port (a killed process's port may not be free again at
    once) and writes its own log file in ``workdir``.

    Args:
        workdir: folder for the data folder (``data/``), the config and the logs.
        config: reasoning settings (TOML text) for ``--config``.
        extra_args: more ``drarl serve`` arguments.
    """

    def __init__(self, workdir: Path, config: str = FAST_TOML, extra_args: tuple[str, ...] = ()) -> None:
        self.workdir = workdir
        self.data = workdir / "data"
        self.config_path = workdir / "serve.toml"
        self.config_path.write_text(config)
        self.extra_args = extra_args
        self.starts = 0
        self.port = 0
        self.peak_rss_mb = 0.0  # VmHWM of the drarl serve process
        self.peak_tree_rss_mb = 0.0  # highest sum of the RSS of it and its children seen
        self.peak_child_rss_mb = 0.0  # VmHWM of its children (the reasoning worker)
        self.cpu_s = 0.0  # CPU time of the starts stopped or killed so far (not of crashed ones) [s]
        self.proc: Serve | None = None

    @property
    def endpoint(self) -> str:
        return endpoint(self.port)

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.proc.pid

    def start(self, timeout_s: float = 120.0) -> None:
        """Start it and wait for its ready line."""
        self.starts += 1
        self.port = free_port()
        args = ["--listen", self.endpoint, "--data", str(self.data), "--config", str(self.config_path)]
        self.proc = Serve([*args, *self.extra_args], self.workdir / f"serve-{self.starts}.log")
        self.proc.wait_ready(timeout_s)
        log.info("drarl serve started (pid %d, %s, start %d)", self.pid, self.endpoint, self.starts)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.proc.poll() is None

    def sample(self) -> Memory | None:
        """The service's memory now (None if it is not running); keeps the peaks up to date."""
        if self.proc is None:
            return None
        mem = tree_memory(self.pid)
        if mem is None:
            return None
        self.peak_rss_mb = max(self.peak_rss_mb, mem.hwm_mb)
        self.peak_tree_rss_mb = max(self.peak_tree_rss_mb, mem.tree_rss_mb)
        self.peak_child_rss_mb = max(self.peak_child_rss_mb, mem.child_hwm_mb)
        return mem

    def _account(self) -> None:
        self.sample()
        self.cpu_s += cpu_s(self.pid) or 0.0

    def log_tail(self, lines: int = 20) -> str:
        return "" if self.proc is None else "\n".join(self.proc.text().splitlines()[-lines:])

    def stop(self) -> int:
        """SIGTERM and wait; the exit status."""
        assert self.proc is not None
        self._account()
        return self.proc.stop(timeout=60.0)

    def kill(self) -> None:
        """SIGKILL (no clean-up at all) and wait."""
        assert self.proc is not None
        self._account()
        self.proc.kill()

    def session(self):
        """A zenoh client session on the current endpoint."""
        return bus.client([self.endpoint]).open()


# ===================================================================================== inputs


def hostile_keys(vehicle: str, case_id: str) -> tuple[str, ...]:
    """Ingest keys a hostile client might use (the last ones zenoh itself refuses)."""
    long_id = "c" * 60_000
    return (
        f"drarl/ingest/../{case_id}",
        f"drarl/ingest/{vehicle}/..",
        "drarl/ingest/../../etc/passwd",
        f"drarl/ingest/{vehicle}/..%2F..%2Fetc%2Fpasswd",
        f"drarl/ingest/{vehicle}/{long_id}",
        f"drarl/ingest/{long_id}/{case_id}",
        "drarl/ingest/*/*",
        "drarl/ingest/**",
        f"drarl/ingest/{vehicle}/*",
        f"drarl/ingest/{vehicle}/{case_id}$*",
        f"drarl/ingest/{vehicle}/{case_id}/extra",
        f"drarl/ingest/{vehicle}/.{case_id}",
        f"drarl/ingest/{vehicle}/-{case_id}",
        f"drarl/ingest/{vehicle}/{case_id} ",
        f"drarl/ingest/{vehicle}/caf\u00e9",
        f"drarl/ingest/{vehicle}/{case_id}\x00",
        f"drarl/ingest/{vehicle}/{case_id}?../../x",
        f"drarl/ingest/{vehicle}//{case_id}",
        f"/drarl/ingest/{vehicle}/{case_id}",
    )


@dataclass(frozen=True)
class Upload:
    """One input: how it is sent and what it carries.

    Attributes:
        index: its place in the run.
        kind: a fuzzcases kind, or ``hostile_key``, ``valid``, ``seed``, ``no_payload``,
            ``oversized``.
        data: the payload (None: a query without payload).
        vehicle_id, case_id: the ids of the key (well-formed keys).
        key: a raw key expression (hostile keys); None: built from the ids.
    """

    index: int
    kind: str
    data: bytes | None
    vehicle_id: str = ""
    case_id: str = ""
    key: str | None = None


class Inputs:
    """The ``n`` inputs of a run, built on demand and the same for the same ``seed``."""

    def __init__(self, seed: int, n: int) -> None:
        self.seed = seed
        self.n = n
        self.oversized_at = {1, n // 2, *range(25_000, n, 25_000)} & set(range(n))
        self._oversized: bytes | None = None
        self._lock = threading.Lock()

    def oversized(self) -> bytes:
        """A sample case followed by random bytes up to :data:`OVERSIZED_BYTES` (built once)."""
        with self._lock:
            if self._oversized is None:
                head = fuzzcases.seed_bytes()[0]
                tail = random.Random(self.seed).randbytes(OVERSIZED_BYTES - len(head))
                self._oversized = head + tail
            return self._oversized

    def get(self, index: int) -> Upload:
        which = fuzzcases.seed_of(self.seed, index)
        vehicle, case_id = fuzzcases.seed_ids(which)
        seed_file = fuzzcases.seed_bytes()[which]
        if index in self.oversized_at:
            return Upload(index, "oversized", self.oversized(), vehicle, case_id)
        slot = index % 50
        if slot in (3, 13, 23, 33, 43):  # the case as it is, under a hostile key made from its ids
            keys = hostile_keys(vehicle, case_id)
            return Upload(index, "hostile_key", seed_file, key=keys[(index // 10) % len(keys)])
        if slot == 11:
            new_id = f"fz-{self.seed}-{index}"
            return Upload(index, "valid", fuzzcases.valid_variant(which, new_id), vehicle, new_id)
        if slot == 37:
            return Upload(index, "seed", seed_file, vehicle, case_id)
        if slot == 29:
            return Upload(index, "no_payload", None, vehicle, case_id)
        kind, data = fuzzcases.mutation(self.seed, index)
        return Upload(index, kind, data, vehicle, case_id)


# ====================================================================================== tally


@dataclass
class Tally:
    """Counts of a run, updated from several threads."""

    counts: Counter = field(default_factory=Counter)
    by_kind: dict[str, Counter] = field(default_factory=lambda: defaultdict(Counter))
    error_labels: Counter = field(default_factory=Counter)
    bad_accepts: list[dict[str, Any]] = field(default_factory=list)
    internal: list[dict[str, Any]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, upload: Upload, outcome: str, detail: str = "") -> None:
        with self.lock:
            self.counts["inputs"] += 1
            self.counts[outcome] += 1
            self.by_kind[upload.kind][outcome] += 1
            if outcome == "error_replies":
                self.error_labels[detail.split(":", 1)[0][:40]] += 1
                if detail.startswith("internal error") and len(self.internal) < 10:
                    self.internal.append({"index": upload.index, "kind": upload.kind, "detail": detail[:300]})

    def bad_accept(self, upload: Upload, why: str) -> None:
        with self.lock:
            self.counts["stored_but_invalid"] += 1
            if len(self.bad_accepts) < 10:
                self.bad_accepts.append({"index": upload.index, "kind": upload.kind, "why": why[:300]})


def _is_timeout(detail: str) -> bool:
    return "Timeout" in detail or "no ingest service answered" in detail


def _check_accepted(upload: Upload, tally: Tally) -> None:
    """An accepted upload must be a valid case under the key's ids."""
    from drarl_sumo.mcap_io import case_from_bytes

    vehicle_id, case_id = upload.vehicle_id, upload.case_id
    if upload.key is not None:  # only acceptable if zenoh made a well-formed key of it (a "?")
        try:
            vehicle_id, case_id = bus.parse_ingest_key(upload.key.split("?", 1)[0])
        except DrarlError:
            tally.bad_accept(upload, f"hostile key accepted: {upload.key[:100]!r}")
            return
    try:
        case = case_from_bytes(upload.data or b"")
    except DrarlError as exc:
        tally.bad_accept(upload, f"stored, but here: {exc}")
        return
    if (case.vehicle_id, case.case_id) != (vehicle_id, case_id):
        tally.bad_accept(upload, f"stored under other ids than its metadata's {case.case_id!r}")


def send(session, upload: Upload, tally: Tally, timeout_s: float) -> None:
    """Send one input and count its answer."""
    import zenoh

    if upload.key is None and upload.data is not None:
        result = client.upload_bytes(
            session, upload.data, upload.case_id, upload.vehicle_id, timeout=timeout_s
        )
        if result.status in ("stored", "duplicate"):
            tally.add(upload, "stored" if result.status == "stored" else "duplicates")
            _check_accepted(upload, tally)
        elif _is_timeout(result.detail):
            tally.add(upload, "no_replies")
        else:
            tally.add(upload, "error_replies", result.detail)
        return
    key = upload.key if upload.key is not None else bus.ingest_key(upload.vehicle_id, upload.case_id)
    try:
        replies = list(session.get(key, payload=upload.data, timeout=timeout_s))
    except zenoh.ZError:
        tally.add(upload, "key_refused")
        return
    for reply in replies:
        if reply.ok is not None:
            status = json.loads(reply.ok.payload.to_bytes()).get("status")
            tally.add(upload, "stored" if status == "stored" else "duplicates")
            _check_accepted(upload, tally)
            return
    errors = [r.err.payload.to_string() for r in replies if r.err is not None]
    if errors and not _is_timeout(errors[0]):
        try:
            detail = str(json.loads(errors[0]).get("error", errors[0]))
        except (ValueError, AttributeError):
            detail = errors[0]
        tally.add(upload, "error_replies", detail)
    elif errors or zenoh.KeyExpr(key.split("?")[0]).intersects(zenoh.KeyExpr(bus.INGEST_ALL)):
        tally.add(upload, "no_replies")
    else:
        tally.add(upload, "unmatched")


# ======================================================================================== run


class Run:
    """The client threads, the service watchdog and the progress line of one fuzz run."""

    def __init__(self, args: argparse.Namespace, service: Service) -> None:
        self.args = args
        self.service = service
        self.inputs = Inputs(args.seed, args.n)
        self.tally = Tally()
        self.next_index = 0
        self.crashes: list[dict[str, Any]] = []
        self.in_flight: dict[int, str] = {}
        self._lock = threading.Lock()
        self._done = threading.Event()
        self.session = service.session()
        self.t0 = time.monotonic()
        self.deadline = self.t0 + args.max_seconds

    def _take(self) -> int | None:
        with self._lock:
            if self.next_index >= self.args.n or time.monotonic() > self.deadline:
                return None
            index = self.next_index
            self.next_index += 1
            return index

    def client_thread(self) -> None:
        while (index := self._take()) is not None:
            upload = Upload(index, "unbuilt", None)
            try:
                upload = self.inputs.get(index)
                with self._lock:
                    self.in_flight[index] = upload.kind
                send(self.session, upload, self.tally, self.args.upload_timeout)
            except Exception as exc:  # a client-side failure (e.g. the session of a dead service)
                self.tally.add(upload, "client_exceptions")
                log.warning("input %d (%s): %s: %s", index, upload.kind, type(exc).__name__, exc)
            finally:
                with self._lock:
                    self.in_flight.pop(index, None)

    def watchdog(self) -> None:
        """Samples the service's memory every second; restarts it when it has died."""
        last_progress = time.monotonic()
        while not self._done.wait(1.0):
            self.service.sample()
            if not self.service.alive():
                self._restart()
            if time.monotonic() - last_progress >= PROGRESS_EVERY_S:
                last_progress = time.monotonic()
                self.progress()

    def _restart(self) -> None:
        assert self.service.proc is not None
        with self._lock:
            suspects = dict(self.in_flight)
        status = self.service.proc.proc.returncode
        log.error(
            "drarl serve died (status %s) with inputs %s in flight:\n%s",
            status,
            suspects,
            self.service.log_tail(),
        )
        self.crashes.append({"status": status, "in_flight": suspects})
        self.service.start()
        old, self.session = self.session, self.service.session()
        try:
            old.close()
        except Exception:  # the old session's router is gone; nothing to close cleanly
            log.debug("closing the old session", exc_info=True)

    def progress(self) -> None:
        c = self.tally.counts
        elapsed = time.monotonic() - self.t0
        log.info(
            "%d/%d inputs (%.1f/s): %d error replies, %d stored, %d duplicates, %d no replies, "
            "%d stored-but-invalid, %d crashes, service peak RSS %.0f MB",
            c["inputs"],
            self.args.n,
            c["inputs"] / max(elapsed, 1e-9),
            c["error_replies"],
            c["stored"],
            c["duplicates"],
            c["no_replies"],
            c["stored_but_invalid"],
            len(self.crashes),
            self.service.peak_rss_mb,
        )

    def run(self) -> dict[str, Any]:
        watchdog = threading.Thread(target=self.watchdog, name="watchdog", daemon=True)
        watchdog.start()
        threads = [
            threading.Thread(target=self.client_thread, name=f"client-{i}") for i in range(self.args.threads)
        ]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        elapsed = time.monotonic() - self.t0
        self._done.set()
        watchdog.join()
        self.progress()
        service_status = self._status()
        self.session.close()
        exit_status = self.service.stop()
        client_cpu = resource.getrusage(resource.RUSAGE_SELF)
        c = self.tally.counts
        return {
            "bench": "fuzz_ingest",
            "seed": self.args.seed,
            "inputs": c["inputs"],
            "error_replies": c["error_replies"],
            "stored": c["stored"],
            "duplicates": c["duplicates"],
            "stored_but_invalid": c["stored_but_invalid"],
            "no_replies": c["no_replies"],
            "unmatched": c["unmatched"],
            "key_refused": c["key_refused"],
            "internal_errors": sum(
                n for label, n in self.tally.error_labels.items() if label == "internal error"
            ),
            "client_exceptions": c["client_exceptions"],
            "crashes": len(self.crashes),
            "peak_rss_mb": round(self.service.peak_rss_mb, 1),
            "peak_tree_rss_mb": round(self.service.peak_tree_rss_mb, 1),
            "peak_worker_rss_mb": round(self.service.peak_child_rss_mb, 1),
            "elapsed_s": round(elapsed, 1),
            "inputs_per_s": round(c["inputs"] / elapsed, 1),
            "service_cpu_s": round(self.service.cpu_s, 1),
            "client_cpu_s": round(client_cpu.ru_utime + client_cpu.ru_stime, 1),
            "exit_status": exit_status,
            "threads": self.args.threads,
            "store_counts": service_status.get("counts"),
            "error_labels": dict(self.tally.error_labels.most_common(12)),
            "by_kind": {k: dict(v) for k, v in sorted(self.tally.by_kind.items())},
            "stored_but_invalid_examples": self.tally.bad_accepts,
            "internal_error_examples": self.tally.internal,
            "crash_details": self.crashes,
        }

    def _status(self) -> dict[str, Any]:
        try:
            return client.status(self.session)
        except DrarlError as exc:
            log.warning("status: %s", exc)
            return {}


def start_logging() -> None:
    """Progress lines on stderr (stdout carries the one JSON line)."""
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(message)s")


@contextlib.contextmanager
def workdir(prefix: str, keep: bool) -> Iterator[Path]:
    """A fresh temporary folder for a run's data and logs, removed afterwards unless ``keep``."""
    tmp = Path(tempfile.mkdtemp(prefix=prefix))
    try:
        yield tmp
    finally:
        if keep:
            log.info("data folder and logs kept in %s", tmp)
        else:
            shutil.rmtree(tmp, ignore_errors=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=100_000, help="inputs sent")
    p.add_argument("--max-seconds", type=float, default=1200.0, help="stop sending after this long")
    p.add_argument("--seed", type=int, default=7, help="stream of inputs (tests/fuzzcases.py)")
    p.add_argument("--threads", type=int, default=2, help="client threads, one upload in flight each")
    p.add_argument("--upload-timeout", type=float, default=30.0, help="wait for a reply this long [s]")
    p.add_argument("--keep", action="store_true", help="keep the data folder and the service logs")
    args = p.parse_args()
    start_logging()
    fuzzcases.seed_raws()  # decode the seeds before the clock starts
    with workdir("fuzz_ingest_", args.keep) as tmp:
        service = Service(tmp)
        try:
            service.start()
            result = Run(args, service).run()
        finally:
            if service.alive():
                service.kill()
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
