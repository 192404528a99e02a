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


def test_a_dead_worker_fails_its_upload_and_the_next_one_gets_a_fresh_pool(pool):
    data = SAMPLE.read_bytes()
    pool(data)  # the worker is up
    # a case takes ~10 ms: the worker is killed while it validates a stream of them
    errors: list[BaseException] = []

    def validate_many() -> None:
        try:
            for _ in range(200):
                pool(data)
        except CaseFormatError as err:
            errors.append(err)

    runner = threading.Thread(target=validate_many)
    runner.start()
    time.sleep(0.3)
    for proc in list(pool._pool._processes.values()):
        proc.kill()
    runner.join(timeout=60)
    assert len(errors) == 1
    assert "ended before it was done" in str(errors[0])
    assert pool(data).case_id == meta_from_bytes(data).case_id  # a fresh pool


def test_a_bad_worker_count_is_refused():
    with pytest.raises(ConfigError, match="validate_workers"):
        Validators(-1, DEFAULT_LIMITS)
