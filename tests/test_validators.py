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
    executor's way), and each is validated again on a fresh pool."""
    data = SAMPLE.read_bytes()
    validators = Validators(2, DEFAULT_LIMITS)
    try:
        validators(data)  # the pool is up
        errors: list[BaseException] = []
        done = []

        def validate_many() -> None:
            try:
                for _ in range(40):
                    done.append(validators(data).case_id)
            except CaseFormatError as err:
                errors.append(err)

        runners = [threading.Thread(target=validate_many) for _ in range(4)]
        for r in runners:
            r.start()
        time.sleep(0.5)
        killed = list(validators._pool._processes.values())[:1]
        for proc in killed:
            proc.kill()
        for r in runners:
            r.join(timeout=120)
        assert killed
        assert errors == []
        assert len(done) == 160
        assert validators._pool is not None
        assert all(p.pid != killed[0].pid for p in validators._pool._processes.values())
    finally:
        validators.close()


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
