"""The service with real processes on loopback: uploads, reasons, bad input, crashes, two workers.

Every test runs `drarl serve` subprocesses on free ports (multicast scouting is off by default)
and talks to them over zenoh as a client would. The reasoning runs with fewer predicted
positions than the default (`FAST_TOML`) so the suite stays fast.
"""

from __future__ import annotations

import hashlib
import json
import re
import sqlite3
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from service_proc import DRARL, FAST_TOML, REPO, Serve, case_variants, endpoint, free_port, sample_case

from drarl_sumo.mcap_io import case_to_bytes
from drarl_sumo.service import bus, client


def _toml(tmp_path: Path) -> Path:
    path = tmp_path / "fast.toml"
    path.write_text(FAST_TOML)
    return path


def _session(port: int):
    return bus.client([endpoint(port)]).open()


@pytest.fixture
def service(tmp_path):
    """One `drarl serve` (role all) on a free port; yields (port, data dir, Serve)."""
    port = free_port()
    data = tmp_path / "data"
    proc = Serve(
        ["--listen", endpoint(port), "--data", str(data), "--config", str(_toml(tmp_path))],
        tmp_path / "serve.log",
    )
    proc.wait_ready()
    yield port, data, proc
    assert proc.stop() == 0, proc.text()


def _upload_all(session, cases, vehicle: str = "av-1", workers: int = 8):
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(lambda c: client.upload_bytes(session, c[1], c[0], vehicle), cases))


def test_100_uploads_are_stored_once_reasoned_and_queryable(service) -> None:
    port, data, _proc = service
    cases = case_variants(100, prefix="u")
    s = _session(port)
    try:
        first = _upload_all(s, cases)
        assert [r.status for r in first] == ["stored"] * 100
        again = _upload_all(s, cases[:10])
        assert [r.status for r in again] == ["duplicate"] * 10
        done = client.wait_for_reasons(s, [c for c, _ in cases], timeout=240)
        assert len(done) == 100
        assert {d["case_id"] for d in done.values()} == {c for c, _ in cases}
        assert all(d.get("verdict") in ("policy_failure", "casual") for d in done.values())
        listed = client.reasons(s)
        assert sorted(r["case_id"] for r in listed) == sorted(c for c, _ in cases)
        # selector parameters and key patterns filter the listing on the service side
        by_verdict = {v: client.reasons(s, verdict=v) for v in ("policy_failure", "casual")}
        for verdict, rows in by_verdict.items():
            assert all(r["verdict"] == verdict for r in rows)
        assert sum(len(rows) for rows in by_verdict.values()) == 100
        replies = s.get("drarl/reasons/av-1/u-00$*")  # a key pattern: the ids that start with u-00
        some_ids = sorted(json.loads(r.ok.payload.to_bytes())["case_id"] for r in replies)
        assert some_ids == [f"u-00{i}" for i in range(10)]
        assert client.reasons(s, state="pending") == []
        some = done["u-007"]
        assert set(some) == {"case_id", "file", "verdict", "d_time", "objects", "reactions"}
        status = client.status(s)
        assert status["counts"]["reasoned"] == 100
        assert status["queue_length"] == 0
    finally:
        s.close()
    files = list((data / "cases").glob("*/*.mcap"))
    assert len(files) == 100  # the duplicates were not written again


def test_bad_uploads_get_an_error_reply_and_the_service_keeps_serving(service, tmp_path) -> None:
    port, _, _ = service
    good = case_to_bytes(sample_case())
    case_id = sample_case().case_id
    vehicle = sample_case().vehicle_id
    s = _session(port)
    try:
        corrupt = bytearray(good)
        corrupt[len(corrupt) // 2 : len(corrupt) // 2 + 64] = b"\xff" * 64
        truncated = good[: len(good) * 3 // 5]
        answers = {
            "corrupt": client.upload_bytes(s, bytes(corrupt), case_id, vehicle),
            "truncated": client.upload_bytes(s, truncated, case_id, vehicle),
            "empty": client.upload_bytes(s, b"", case_id, vehicle),
            "wrong id": client.upload_bytes(s, good, "not-this-case", vehicle),
            "wrong vehicle": client.upload_bytes(s, good, case_id, "av-other"),
        }
        for name, answer in answers.items():
            assert answer.status == "error", name
        assert "case_id" in answers["wrong id"].detail
        assert "empty upload" in answers["empty"].detail
        assert "vehicle_id" in answers["wrong vehicle"].detail
        # a bad id never reaches the service: the key would not be valid
        assert client.upload_bytes(s, good, "../etc", vehicle).status == "error"
        # and the service checks ids itself (a raw client can put anything in a key)
        raw = list(s.get(f"drarl/ingest/{vehicle}/.hidden", payload=good, timeout=10.0))
        assert [r.ok for r in raw] == [None]
        assert "case_id" in raw[0].err.payload.to_string()
        # the service still answers, and takes the good upload
        assert client.upload_bytes(s, good, case_id, vehicle).status == "stored"
        assert sum(client.status(s)["counts"].values()) == 1
    finally:
        s.close()


def test_an_oversized_upload_is_refused(tmp_path) -> None:
    port = free_port()
    args = ["--role", "ingest", "--mode", "router", "--listen", endpoint(port), "--data", str(tmp_path / "d")]
    proc = Serve([*args, "--max-upload-mb", "1"], tmp_path / "serve.log")
    proc.wait_ready()
    s = _session(port)
    try:
        big = client.upload_bytes(s, b"\x89MCAP0\r\n" + b"\x00" * (2 * 2**20), "big-1", "av-1")
        assert big.status == "error"
        assert "too large" in big.detail
        small = client.upload_bytes(
            s, case_to_bytes(sample_case()), sample_case().case_id, sample_case().vehicle_id
        )
        assert small.status == "stored"
    finally:
        s.close()
        assert proc.stop() == 0, proc.text()


def _peak_rss_mb(pid: int) -> float:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"VmHWM:\s+(\d+) kB", status).group(1)) / 1024


def test_the_embedded_router_drops_a_message_over_its_cap(tmp_path) -> None:
    # without a zenoh config, `drarl serve` used to take zenoh's 1 GiB message limit: a 300 MB
    # upload was held whole before the size check saw it. Now the cap is the upload limit + 16 MiB
    port = free_port()
    args = ["--role", "ingest", "--mode", "router", "--listen", endpoint(port), "--data", str(tmp_path / "d")]
    proc = Serve([*args, "--max-upload-mb", "1"], tmp_path / "serve.log")  # a cap of 17 MiB
    proc.wait_ready()
    s = _session(port)
    try:
        before = _peak_rss_mb(proc.proc.pid)
        huge = client.upload_bytes(s, b"\x89MCAP0\r\n" + b"\0" * (40 * 2**20), "huge-1", "av-1", timeout=5.0)
        assert huge.status == "error"
        assert "may be over the router's zenoh message limit" in huge.detail
        assert _peak_rss_mb(proc.proc.pid) - before < 40  # never held whole
        assert proc.proc.poll() is None
        small = client.upload_bytes(  # the same session goes on
            s, case_to_bytes(sample_case()), sample_case().case_id, sample_case().vehicle_id
        )
        assert small.status == "stored"
    finally:
        s.close()
        assert proc.stop() == 0, proc.text()


def test_a_fleet_without_crcs_is_stored_and_reasoned_with_allow_no_crc(tmp_path) -> None:
    # before, --allow-no-crc reached the upload's validation only: the reasoning subprocess and
    # `drarl upload` read with the defaults, so such a case was stored and then failed 3 times
    # (that it is refused without the flag: test_mcap_io, test_cli)
    from badcases import raw_from_case, raw_mcap_bytes

    no_crc = tmp_path / "no-crc.mcap"
    no_crc.write_bytes(raw_mcap_bytes(raw_from_case(sample_case()), data_crcs=False))
    port = free_port()
    args = ["--listen", endpoint(port), "--data", str(tmp_path / "d"), "--config", str(_toml(tmp_path))]
    proc = Serve([*args, "--allow-no-crc"], tmp_path / "serve.log")
    proc.wait_ready()
    s = _session(port)
    try:
        assert client.upload_file(s, no_crc).status == "stored"  # its ids read without a CRC
        done = client.wait_for_reasons(s, [sample_case().case_id], timeout=120)
        assert "verdict" in done[sample_case().case_id], done
    finally:
        s.close()
        assert proc.stop() == 0, proc.text()


def test_kill_9_during_a_burst_loses_no_stored_case(tmp_path) -> None:
    port = free_port()
    data = tmp_path / "data"
    args = ["--listen", endpoint(port), "--data", str(data), "--config", str(_toml(tmp_path))]
    proc = Serve(args, tmp_path / "serve1.log")
    proc.wait_ready()
    cases = case_variants(60, prefix="k")
    replies: dict[str, str] = {}
    s = _session(port)
    try:

        def up(c):
            r = client.upload_bytes(s, c[1], c[0], "av-1", timeout=5.0)
            replies[c[0]] = r.status

        with ThreadPoolExecutor(4) as pool:
            futures = [pool.submit(up, c) for c in cases]
            deadline = time.monotonic() + 60
            while sum(v == "stored" for v in replies.values()) < 15 and time.monotonic() < deadline:
                time.sleep(0.01)
            proc.kill()  # kill -9 in the middle of the burst
            for f in futures:
                f.result()
    finally:
        s.close()
    stored = {c for c, v in replies.items() if v == "stored"}
    assert 15 <= len(stored) < 60  # the kill really came during the burst
    # restart: every case that got a `stored` reply is there, whole; the queue resumes
    proc = Serve(args, tmp_path / "serve2.log")
    proc.wait_ready()
    s = _session(port)
    try:
        done = client.wait_for_reasons(s, sorted(stored), timeout=240)
        assert set(done) == stored
        # the rest can be uploaded again (stored now, or duplicate if it landed before the kill)
        rest = [c for c in cases if c[0] not in stored]
        again = _upload_all(s, rest)
        assert {r.status for r in again} <= {"stored", "duplicate"}
    finally:
        s.close()
        assert proc.stop() == 0, proc.text()
    assert not list((data / "tmp").iterdir())  # no half-written file left
    db = sqlite3.connect(data / "index.sqlite")
    rows = db.execute("SELECT case_id, sha256, size_bytes FROM cases").fetchall()
    db.close()
    for case_id, sha, size in rows:
        path = data / "cases" / sha[:2] / f"{sha}.mcap"
        assert path.stat().st_size == size, case_id
        assert hashlib.sha256(path.read_bytes()).hexdigest() == sha, case_id  # whole, not half-written
    assert not (data / "quarantine").exists()  # nothing was found broken at the restart


def test_two_reasoners_never_duplicate_work(tmp_path) -> None:
    port = free_port()
    data = tmp_path / "data"
    fast = str(_toml(tmp_path))
    ingest = Serve(
        ["--role", "ingest", "--mode", "router", "--listen", endpoint(port), "--data", str(data)],
        tmp_path / "ingest.log",
    )
    ingest.wait_ready()
    workers = [
        Serve(
            ["--role", "reasoner", "--connect", endpoint(port), "--config", fast],
            tmp_path / f"reasoner{i}.log",
        )
        for i in range(2)
    ]
    for w in workers:
        w.wait_ready()
    cases = case_variants(40, prefix="w")
    s = _session(port)
    try:
        assert [r.status for r in _upload_all(s, cases)] == ["stored"] * 40
        done = client.wait_for_reasons(s, [c for c, _ in cases], timeout=240)
        assert len(done) == 40
    finally:
        s.close()
    for w in workers:
        assert w.stop() == 0, w.text()
    assert ingest.stop() == 0, ingest.text()
    per_worker = [re.findall(r"reasoned av-1/(w-\d+) by", w.text()) for w in workers]
    assert all(per_worker), "both workers took part"
    flat = [c for ids in per_worker for c in ids]
    assert len(flat) == len(set(flat)) == 40  # each case reasoned exactly once


def test_a_plain_zenoh_client_from_the_design_key_space(service, tmp_path) -> None:
    """Uses only zenoh and the key space of DESIGN.md: no project import."""
    port, _, _ = service
    case_file = next((REPO / "scenarios" / "samples" / "cut_in" / "cases").glob("*.mcap"))
    script = tmp_path / "plain.py"
    script.write_text(
        f"""
import json, sys, time, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", '["{endpoint(port)}"]')
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
data = open({str(case_file)!r}, "rb").read()
case_id = {case_file.stem!r}
vehicle = sys.argv[1]
replies = list(s.get(f"drarl/ingest/{{vehicle}}/{{case_id}}", payload=data, timeout=10.0))
print("ingest", replies[0].ok.payload.to_string())
for _ in range(240):
    r = list(s.get(f"drarl/reasons/{{vehicle}}/{{case_id}}", timeout=5.0))[0]
    body = json.loads(r.ok.payload.to_string())
    if "verdict" in body:
        print("reason", json.dumps(body))
        break
    time.sleep(0.5)
s.close()
"""
    )
    from drarl_sumo.mcap_io import read_case

    vehicle = read_case(case_file).vehicle_id
    out = subprocess.run(
        [sys.executable, str(script), vehicle], check=False, capture_output=True, text=True, timeout=180
    )
    assert out.returncode == 0, out.stderr
    lines = dict(line.split(" ", 1) for line in out.stdout.strip().splitlines())
    assert json.loads(lines["ingest"])["status"] == "stored"
    reason = json.loads(lines["reason"])
    assert reason["case_id"] == case_file.stem


def test_cli_upload_and_query(service, tmp_path) -> None:
    port, _, _ = service
    files = sorted((REPO / "scenarios" / "samples").glob("*/cases/*.mcap"))[:3]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap")
    run = [*DRARL, "upload", *map(str, files), str(bad), "--connect", endpoint(port)]
    out = subprocess.run(run, check=False, capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 2  # one failed
    assert out.stdout.count(": stored ") == 3
    assert f"{bad}: error:" in out.stdout
    s = _session(port)
    try:
        client.wait_for_reasons(s, [f.stem for f in files], timeout=120)
    finally:
        s.close()
    q = subprocess.run(
        [*DRARL, "query", "reasons", "--connect", endpoint(port), "--json"],
        check=False,
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert q.returncode == 0, q.stderr
    rows = [json.loads(line) for line in q.stdout.splitlines()]
    assert sorted(r["case_id"] for r in rows) == sorted(f.stem for f in files)
    one = subprocess.run(
        [*DRARL, "query", "reasons", "no-such-case", "--connect", endpoint(port)],
        check=False,
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert one.returncode == 2
    assert "unknown case" in one.stderr


def test_the_ingest_role_restarts_under_a_running_reasoner(tmp_path) -> None:
    """Split roles: kill -9 the store owner mid-queue, restart it; the reasoner (a client that
    reconnects) finishes the queue and nothing is reasoned into the void."""
    port = free_port()
    data = tmp_path / "data"
    ingest_args = ["--role", "ingest", "--mode", "router", "--listen", endpoint(port), "--data", str(data)]
    ingest = Serve(ingest_args, tmp_path / "ingest1.log")
    ingest.wait_ready()
    worker = Serve(
        ["--role", "reasoner", "--connect", endpoint(port), "--config", str(_toml(tmp_path))],
        tmp_path / "r.log",
    )
    worker.wait_ready()
    cases = case_variants(30, prefix="s")
    s = _session(port)
    try:
        assert [r.status for r in _upload_all(s, cases)] == ["stored"] * 30
        deadline = time.monotonic() + 120
        while client.status(s)["counts"]["reasoned"] < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        s.close()
    ingest.kill()
    ingest = Serve(ingest_args, tmp_path / "ingest2.log")
    ingest.wait_ready()
    s = _session(port)
    try:
        done = client.wait_for_reasons(s, [c for c, _ in cases], timeout=240)
        assert len(done) == 30
        assert client.status(s)["counts"] == {"queued": 0, "claimed": 0, "reasoned": 30, "failed": 0}
    finally:
        s.close()
        assert worker.stop() == 0, worker.text()
        assert ingest.stop() == 0, ingest.text()
