"""The reasoning subprocess: a case that crashes or exhausts it costs only itself.

Real subprocesses with the shipped predictor: one worker is shared by the module (a start loads
torch and the predictor, ~3 s), and each test that kills it checks that the next case gets a
fresh one.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from badcases import make_case

from drarl_sumo.errors import ConfigError
from drarl_sumo.mcap_io import case_to_bytes, read_case
from drarl_sumo.reasoning.shipped import resolve_predictor
from drarl_sumo.service.worker import ReasoningWorker, WorkerLimits

SAMPLE = next((Path(__file__).resolve().parents[1] / "scenarios/samples/cut_in/cases").glob("*.mcap"))
FAST = {"samples": 200, "n_draws": 32}
#: A sample case peaks near 270 MB in the subprocess, the heavy one near 1 270 MB (measured).
MEMORY_MB = 400


@pytest.fixture(scope="module")
def worker() -> Iterator[ReasoningWorker]:
    w = ReasoningWorker(resolve_predictor(None), FAST, WorkerLimits(memory_mb=MEMORY_MB, timeout_s=60))
    w.start()
    yield w
    w.close()


@pytest.fixture(scope="module")
def sample() -> bytes:
    return case_to_bytes(read_case(SAMPLE))


@pytest.fixture(scope="module")
def heavy() -> bytes:
    """300 objects over 1 200 frames: about 7 s and 1.3 GB of reasoning."""
    return case_to_bytes(make_case(num_objects=300, num_frames=1200))


def test_a_case_is_reasoned_and_an_unreadable_one_reported(worker: ReasoningWorker, sample: bytes) -> None:
    ok, text = worker.reason_case(sample)
    assert ok, text
    assert '"verdict":"policy_failure"' in text
    pid = worker.pid
    ok, text = worker.reason_case(b"not a case")
    assert not ok
    assert text.startswith("CaseFormatError: not an MCAP")
    assert worker.pid == pid  # an exception is reported; the subprocess lives on


def test_a_case_over_the_memory_limit_is_killed_and_the_next_one_works(
    worker: ReasoningWorker, sample: bytes, heavy: bytes
) -> None:
    started = worker.started
    ok, text = worker.reason_case(heavy)
    assert not ok
    assert text.startswith("worker out of memory: the reasoning subprocess grew to")
    assert f"> its limit of {MEMORY_MB} MB on this case (killed)" in text
    assert worker.pid is None
    ok, text = worker.reason_case(sample)
    assert ok, text
    assert worker.started == started + 1


def test_a_subprocess_that_dies_on_a_case_is_reported_with_its_signal(sample: bytes, heavy: bytes) -> None:
    # its own worker, whose memory limit the heavy case stays under: with the shared one's 400 MB
    # the race was the watchdog's to win as soon as the case decoded fast enough (it did, once the
    # fast case decoder landed), and the test saw "out of memory" instead of the signal
    w = ReasoningWorker(resolve_predictor(None), FAST, WorkerLimits(memory_mb=6000, timeout_s=60))
    try:
        w.reason_case(sample)  # make sure one runs
        pid = w.pid
        assert pid is not None
        threading.Timer(1.0, os.kill, (pid, signal.SIGKILL)).start()  # e.g. the kernel's OOM killer
        ok, text = w.reason_case(heavy)
        assert not ok
        assert text.startswith("worker died: the reasoning subprocess died on this case (killed by signal 9")
        ok, _ = w.reason_case(sample)
        assert ok
    finally:
        w.close()


def test_a_case_over_the_time_limit_is_killed(heavy: bytes, sample: bytes) -> None:
    w = ReasoningWorker(resolve_predictor(None), FAST, WorkerLimits(timeout_s=1.0))
    try:
        w.start()
        t0 = time.monotonic()
        ok, text = w.reason_case(heavy)
        assert not ok
        assert text == "worker timeout: the reasoning subprocess took longer than 1 s on this case (killed)"
        assert time.monotonic() - t0 < 5.0
    finally:
        w.close()


def test_the_subprocess_ignores_sigterm_so_a_stop_is_not_a_crash(
    worker: ReasoningWorker, sample: bytes
) -> None:
    worker.reason_case(sample)
    pid = worker.pid
    os.kill(pid, signal.SIGTERM)  # what `systemctl stop` sends to the whole group
    time.sleep(0.3)
    ok, _ = worker.reason_case(sample)
    assert ok
    assert worker.pid == pid


def test_a_predictor_that_cannot_load_stops_the_start_not_a_case(tmp_path: Path) -> None:
    bad = tmp_path / "predictor.pt"
    bad.write_bytes(b"not a checkpoint")
    w = ReasoningWorker(bad, FAST, WorkerLimits(start_timeout_s=60))
    with pytest.raises(RuntimeError, match="the reasoning subprocess did not start"):
        w.start()
    assert w.pid is None


def test_limits_are_checked() -> None:
    with pytest.raises(ConfigError, match="memory_mb = 0"):
        WorkerLimits(memory_mb=0)
    with pytest.raises(ConfigError, match="timeout_s = 'x'"):
        WorkerLimits(timeout_s="x")


def test_a_subprocess_whose_parent_is_gone_exits_at_once() -> None:
    # it compares its parent with the reasoner's pid (not with 1: in a container the reasoner
    # itself is pid 1, and the old check made every subprocess there exit)
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "drarl_sumo.service.worker", "--predictor", "x", "--parent", "1"],
        capture_output=True,
        timeout=60,
        check=False,
    )
    assert (proc.returncode, proc.stdout) == (0, b"")


def test_a_reasoner_that_cannot_reason_gives_the_claim_back_and_keeps_running() -> None:
    """A subprocess that will not (re)start is the reasoner's problem, not the case's: the claim
    is released (no failure counted) and the loop goes on instead of ending ``drarl serve``."""
    import json

    from drarl_sumo.service.server import ReasonerRole

    asked: list[str] = []

    class Reply:
        def __init__(self, attachment: bytes, payload: bytes) -> None:
            self.ok = self
            self.err = None
            self.attachment = self.payload = None
            self._a, self._p = attachment, payload

    class Session:  # just what work_one touches
        def get(self, selector, payload=None, timeout=None):
            asked.append(selector)
            if selector.startswith("drarl/work/claim"):
                head = {"case_id": "c-1", "vehicle_id": "av-1", "lease_s": 600.0}
                reply = Reply(json.dumps(head).encode(), b"mcap")
                reply.attachment = type("B", (), {"to_bytes": lambda _s: reply._a})()
                reply.payload = type("B", (), {"to_bytes": lambda _s: reply._p})()
                return [reply]
            return [Reply(b"", b"")]

    class BrokenWorker:
        def reason_case(self, data):
            raise RuntimeError("the reasoning subprocess did not start: exit status 1")

    role = ReasonerRole.__new__(ReasonerRole)  # no subprocess, no zenoh declarations
    role.session, role.name, role.predictor_id = Session(), "w-1", "p"
    role.worker, role.limits = BrokenWorker(), WorkerLimits(timeout_s=60)
    role._stop, role._warned_lease, role.reasoned, role.failed = threading.Event(), False, 0, 0
    role._stop.set()  # no back-off sleep in the test
    assert role.work_one() is True
    assert asked[-1].startswith("drarl/work/done/av-1/c-1?")
    assert asked[-1].endswith(";release")
    assert role.failed == 0


def test_a_calibrated_predictor_with_other_test_settings_refuses_to_start(
    tmp_path: Path, sample: bytes
) -> None:
    """The predictor's tail calibration was fitted with 1 000 samples: a reasoner configured with
    200 says so at start-up (not once per case); without the calibration it reasons."""
    import shutil

    import numpy as np

    from drarl_sumo.reasoning.features import KINDS
    from drarl_sumo.reasoning.reason import ReasonConfig
    from drarl_sumo.reasoning.tail import CALIBRATION_FILE, fit_tail

    shutil.copy(resolve_predictor(None), tmp_path / "predictor.pt")
    e = np.random.default_rng(0).uniform(size=2000)
    fit_tail(e, np.zeros(2000, int), np.full(2000, 2), KINDS, ReasonConfig().test_settings()).save(
        tmp_path / CALIBRATION_FILE
    )
    w = ReasoningWorker(tmp_path / "predictor.pt", {**FAST, "calibrated": True}, WorkerLimits(timeout_s=60))
    with pytest.raises(RuntimeError, match=r"did not start: .*samples = 1000.*--no-calibration"):
        w.start()
    w = ReasoningWorker(tmp_path / "predictor.pt", {**FAST, "calibrated": False}, WorkerLimits(timeout_s=60))
    try:
        ok, _ = w.reason_case(sample)
        assert ok
    finally:
        w.close()
