"""Crashes must not fail a good case for ever (issue 12, item 2), with real `drarl serve` processes.

* The same valid, heavy case (about 7 s of reasoning) is in its reasoning subprocess when the
  whole service is killed with SIGKILL, three times; after the fourth start it is reasoned, with
  no failure counted against it, and no reasoning subprocess outlives its killed service.
* A case whose reasoning really kills its subprocess (it grows past the subprocess's memory
  limit) fails after three such deaths with that reason, while the service goes on reasoning
  the other cases; a re-upload says it failed and why, and an operator's retry queues it again.
"""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path

import pytest
from badcases import make_case
from service_proc import FAST_TOML, Serve, case_variants, endpoint, free_port

from drarl_sumo.mcap_io import case_to_bytes
from drarl_sumo.service import bus, client


def _children(pid: int) -> list[int]:
    """The child processes of ``pid`` (Linux /proc)."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        out += [int(c) for c in text]
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split()[2]
    except OSError:
        return False
    return state != "Z"


def _wait(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


@pytest.fixture(scope="module")
def heavy() -> tuple[str, str, bytes]:
    """(vehicle, case id, bytes) of a valid case that takes its subprocess ~8 s (with
    ``HEAVY_TOML``: every pair tested, not only those within 20 m of the ego; 39 000 pairs)."""
    case = make_case(num_objects=300, num_frames=1200)
    return case.vehicle_id, case.case_id, case_to_bytes(case)


#: appended to FAST_TOML's [reasoner.reason]: the heavy case's reasoning long enough to be killed
#: in the middle on any machine (at the 20 m default it took ~2 s once its case decoded faster)
HEAVY_TOML = "radius_m = 1000.0\n"


def _config(tmp_path: Path, extra: str = "") -> Path:
    path = tmp_path / "serve.toml"
    path.write_text(FAST_TOML + extra)
    return path


def _row(data: Path, vehicle: str, case_id: str) -> tuple[int, int, str]:
    db = sqlite3.connect(f"file:{data / 'index.sqlite'}?mode=ro", uri=True)
    try:
        return db.execute(
            "SELECT attempts, failures, status FROM cases WHERE vehicle_id = ? AND case_id = ?",
            (vehicle, case_id),
        ).fetchone()
    finally:
        db.close()


def test_a_heavy_case_survives_three_service_kills(tmp_path: Path, heavy) -> None:
    port, data = free_port(), tmp_path / "data"
    args = ["--listen", endpoint(port), "--data", str(data), "--config", str(_config(tmp_path, HEAVY_TOML))]
    vehicle, case_id, heavy = heavy
    proc = None
    try:
        for kill in range(4):
            proc = Serve(args, tmp_path / f"serve{kill}.log")
            proc.wait_ready()
            s = bus.client([endpoint(port)]).open()
            try:
                if kill == 0:
                    assert client.upload_bytes(s, heavy, case_id, vehicle).status == "stored"
                if kill == 3:
                    done = client.wait_for_reasons(s, [case_id], vehicle, timeout=120)
                    assert "verdict" in done[case_id], done
                    break
                _wait(lambda s=s: client.status(s)["counts"]["claimed"] == 1, 60, "the claim")
                time.sleep(1.5)  # well inside its ~8 s of reasoning
            finally:
                s.close()
            workers = _children(proc.proc.pid)
            assert workers, "the reasoning runs in a subprocess"
            proc.kill()  # kill -9 of the whole service while the case is being reasoned
            _wait(lambda ws=workers: not any(_alive(w) for w in ws), 10, "the orphaned reasoning to end")
    except BaseException:  # a failed wait must not leave the service running
        if proc is not None and proc.proc.poll() is None:
            proc.kill()
        raise
    assert proc.stop() == 0, proc.text()
    attempts, failures, status = _row(data, vehicle, case_id)
    assert (status, failures) == ("reasoned", 0)  # the kills were not the case's fault
    assert attempts == 4


def test_a_case_that_kills_its_worker_fails_and_the_service_serves_the_others(tmp_path: Path, heavy) -> None:
    port, data = free_port(), tmp_path / "data"
    # a memory limit that the sample cases fit in (~270 MB) and the heavy one does not (~1.3 GB)
    toml = _config(tmp_path, "\n[reasoner]\nworker_memory_mb = 400\n")
    proc = Serve(["--listen", endpoint(port), "--data", str(data), "--config", str(toml)], tmp_path / "s.log")
    proc.wait_ready()
    vehicle, case_id, heavy = heavy
    others = case_variants(6, prefix="ok")
    s = bus.client([endpoint(port)]).open()
    try:
        assert client.upload_bytes(s, heavy, case_id, vehicle).status == "stored"
        first = others[:3]
        assert [client.upload_bytes(s, b, c, "av-1").status for c, b in first] == ["stored"] * 3
        # uploads while the heavy case is killing its workers are taken and reasoned too
        _wait(lambda: _row(data, vehicle, case_id)[1] >= 1, 60, "the first death")
        assert [client.upload_bytes(s, b, c, "av-1").status for c, b in others[3:]] == ["stored"] * 3
        failed = client.wait_for_reasons(s, [case_id], vehicle, timeout=120)[case_id]
        assert failed["state"] == "failed", failed
        assert failed["error"].startswith("worker out of memory: the reasoning subprocess grew to")
        assert "> its limit of 400 MB on this case (killed)" in failed["error"]
        done = client.wait_for_reasons(s, [c for c, _ in others], "av-1", timeout=120)
        assert all("verdict" in done[c] for c, _ in others), done
        assert _row(data, vehicle, case_id)[1:] == (3, "failed")
        # a re-upload says the case failed, and why; an operator queues it again
        again = client.upload_bytes(s, heavy, case_id, vehicle)
        assert (again.status, again.state) == ("duplicate", "failed")
        assert "worker out of memory" in again.detail
        assert f"drarl case retry {case_id} --vehicle {vehicle}" in again.detail
        answer = client.retry(s, case_id)  # the vehicle found by the service
        assert (answer["vehicle_id"], answer["state"], answer["retries"]) == (vehicle, "pending", 1)
        assert client.reason(s, case_id, vehicle)["state"] in ("pending", "failed")
    finally:
        s.close()
    assert proc.stop() == 0, proc.text()
    assert "queued again by an operator" in proc.text()
