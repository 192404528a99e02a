"""Upload validation in worker processes (issue 16, item 4): the same verdicts as in-process,
and a worker that dies fails only its own upload."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from drarl_sumo.cases import DEFAULT_LIMITS
from drarl_sumo.errors import CaseFormatError, ConfigError
from drarl_sumo.service.server import Validators
from drarl_sumo.service.store import meta_from_bytes

SAMPLE = next(
    (Path(__file__).resolve().parents[1] / "scenarios" / "samples" / "cut_in" / "cases").glob("*.mcap")
)


@pytest.fixture(scope="module")
def pool():
    validators = Validators(1, DEFAULT_LIMITS)
    yield validators
    validators.close()


def test_a_worker_gives_the_in_process_verdicts(pool):
    data = SAMPLE.read_bytes()
    assert pool(data) == meta_from_bytes(data) == Validators(0, DEFAULT_LIMITS)(data)
    bad = data[:-100]
    with pytest.raises(CaseFormatError) as here:
        meta_from_bytes(bad)
    with pytest.raises(CaseFormatError) as there:
        pool(bad)
    assert str(there.value) == str(here.value)


def test_a_dead_worker_costs_no_upload_in_flight():
    """One worker killed under 4 threads of uploads: the pool breaks for all of them (the
    executor's way), and each is validated again on a fresh pool. The threads upload until
    40 uploads are done after the kill (before, 160 uploads could all be done before it)."""
    data = SAMPLE.read_bytes()
    validators = Validators(2, DEFAULT_LIMITS)
    try:
        validators(data)  # the pool is up
        errors: list[BaseException] = []
        done: list[str] = []
        stop = threading.Event()

        def validate_many() -> None:
            try:
                while not stop.is_set():
                    done.append(validators(data).case_id)
            except CaseFormatError as err:
                errors.append(err)

        runners = [threading.Thread(target=validate_many) for _ in range(4)]
        for r in runners:
            r.start()
        while len(done) < 20 and not errors:
            time.sleep(0.01)
        killed = list(validators._pool._processes.values())[:1]
        for proc in killed:
            proc.kill()
        at_kill = len(done)
        deadline = time.monotonic() + 120
        while len(done) < at_kill + 40 and not errors and time.monotonic() < deadline:
            time.sleep(0.01)
        stop.set()
        for r in runners:
            r.join(timeout=120)
        assert killed
        assert errors == []
        assert len(done) >= at_kill + 40
        assert validators._pool is not None
        assert all(p.pid != killed[0].pid for p in validators._pool._processes.values())
    finally:
        validators.close()


def _running(pid: int) -> bool:
    """The process exists and is not a zombie (Linux)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def test_closing_a_pool_whose_idle_worker_died_returns():
    """A worker killed while idle can hold the pool's queue lock: ``shutdown(wait=True)`` then
    waited forever for the other worker (seen: the service's stop hung). ``close`` returns."""
    data = SAMPLE.read_bytes()
    for i in range(6):
        validators = Validators(2, DEFAULT_LIMITS)
        warm = [threading.Thread(target=lambda v=validators: [v(data) for _ in range(4)]) for _ in range(4)]
        for w in warm:
            w.start()
        for w in warm:
            w.join()
        workers = list(validators._pool._processes.values())
        assert len(workers) == 2  # both started (the pool starts them as work comes)

        def kill_and_close(v=validators, w=workers[i % 2]) -> None:  # at once: the race that hung
            w.kill()
            v.close()

        closing = threading.Thread(target=kill_and_close, daemon=True)
        started = time.monotonic()
        closing.start()
        closing.join(timeout=30)
        assert not closing.is_alive(), "close() hung"
        assert time.monotonic() - started < 15
        assert not any(_running(w.pid) for w in workers)  # (is_alive() races the pool's own join)


def test_a_validation_over_its_time_ends_the_pool(pool):
    slow = Validators(1, DEFAULT_LIMITS, timeout_s=0.001)
    try:
        with pytest.raises(CaseFormatError, match=r"took longer than 0\.001 s"):
            slow(SAMPLE.read_bytes())
        assert slow._pool is None
    finally:
        slow.close()


def test_a_bad_worker_count_is_refused():
    with pytest.raises(ConfigError, match="validate_workers"):
        Validators(-1, DEFAULT_LIMITS)
