"""The durable case store: content-addressed files, SQLite index, work queue, crash repair."""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import random
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from drarl_sumo.errors import CaseFormatError, ConfigError, DrarlError
from drarl_sumo.service.store import (
    FILE_MISSING,
    STATUSES,
    CaseMeta,
    CaseRecord,
    CaseStore,
    ReconcileReport,
    StoreConflict,
    StoreError,
    check_id,
    meta_from_bytes,
)

REASON = json.dumps({"reasons": [{"object": "ped1", "b": 12.5, "d": 14.0}]})


def blob(seed: int, size: int = 256) -> bytes:
    """Fake case bytes, different for every seed."""
    return random.Random(seed).randbytes(size)


def meta(case_id: str, vehicle_id: str = "av-1", d_time: float = 14.0) -> CaseMeta:
    return CaseMeta(
        case_id=case_id,
        vehicle_id=vehicle_id,
        net="intersection",
        t_start=10.0,
        t_end=16.0,
        d_time=d_time,
        created_at="2025-03-01T12:00:00+00:00",
    )


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@pytest.fixture
def store(tmp_path: Path) -> Iterator[CaseStore]:
    with CaseStore(tmp_path / "store") as s:
        yield s


def fill(store: CaseStore, n: int) -> list[str]:
    """Store ``n`` fake cases ``case-000``, ``case-001``, ... in that order; returns their ids."""
    ids = [f"case-{i:03d}" for i in range(n)]
    for i, case_id in enumerate(ids):
        assert store.put(blob(10_000 + i), meta(case_id)).status == "stored"
    return ids


# ================================================================================== put


def test_put_stores_the_bytes_under_their_hash(store: CaseStore) -> None:
    data = blob(1)
    result = store.put(data, meta("case-1", vehicle_id="av-7"))
    assert result.status == "stored"
    assert result.case_id == "case-1"
    assert result.sha256 == sha(data)
    path = store.root / "cases" / sha(data)[:2] / f"{sha(data)}.mcap"
    assert store.path_of(sha(data)) == path
    assert path.read_bytes() == data
    assert store.read_bytes("av-7", "case-1") == data
    assert list(store.tmp_dir.iterdir()) == []
    assert store.get("av-1", "case-1") is None  # a case is named by its vehicle and its id
    record = store.get("av-7", "case-1")
    assert isinstance(record, CaseRecord)
    assert (record.vehicle_id, record.net, record.t_start, record.t_end, record.d_time) == (
        "av-7",
        "intersection",
        10.0,
        16.0,
        14.0,
    )
    assert record.size_bytes == len(data)
    assert record.status == "queued"
    assert (record.attempts, record.failures, record.retries) == (0, 0, 0)
    assert record.verdict is None
    assert record.reason_json is None
    assert abs(record.received_at - time.time()) < 60
    assert store.get("av-1", "nope") is None


def test_same_bytes_again_are_a_duplicate_and_nothing_is_written(store: CaseStore) -> None:
    data = blob(2)
    first = store.put(data, meta("case-2"))
    before = store.path_of(first.sha256).stat()
    again = store.put(data, meta("case-2"))
    assert again.status == "duplicate"
    assert again.sha256 == first.sha256
    after = store.path_of(first.sha256).stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)
    # identical bytes under another id are the same case: the reply names the stored id
    other = store.put(data, meta("other-id"))
    assert (other.status, other.case_id) == ("duplicate", "case-2")
    assert store.get("av-1", "other-id") is None
    assert store.counts()["queued"] == 1


def test_a_case_id_with_other_bytes_is_a_conflict(store: CaseStore) -> None:
    old, new = blob(3), blob(4)
    store.put(old, meta("case-3"))
    with pytest.raises(StoreConflict) as info:
        store.put(new, meta("case-3"))
    message = str(info.value)
    assert "case-3" in message
    assert sha(old) in message
    assert sha(new) in message
    assert isinstance(info.value, DrarlError)
    assert not store.path_of(sha(new)).exists()
    assert store.read_bytes("av-1", "case-3") == old
    assert sum(store.counts().values()) == 1


def test_put_after_a_crash_between_rename_and_commit_keeps_the_file(store: CaseStore) -> None:
    data = blob(5)
    path = store.path_of(sha(data))
    path.parent.mkdir(parents=True)
    path.write_bytes(data)  # what a crash after os.replace but before the commit leaves
    inode = path.stat().st_ino
    assert store.put(data, meta("case-5")).status == "stored"
    assert path.stat().st_ino == inode
    assert store.get("av-1", "case-5").status == "queued"


def test_put_replaces_a_corrupt_file_at_the_final_path(store: CaseStore) -> None:
    data = blob(6)
    path = store.path_of(sha(data))
    path.parent.mkdir(parents=True)
    path.write_bytes(data[:10])
    assert store.put(data, meta("case-6")).status == "stored"
    assert path.read_bytes() == data


def test_a_stored_reply_survives_a_crash_right_after_put(tmp_path: Path) -> None:
    root = tmp_path / "store"
    data = blob(7)
    script = textwrap.dedent(
        """
        import os, sys
        from drarl_sumo.service.store import CaseMeta, CaseStore
        store = CaseStore(sys.argv[1])
        meta = CaseMeta("crash-1", "av-1", "intersection", 10.0, 16.0, 14.0, "2025-03-01T12:00:00+00:00")
        result = store.put(bytes.fromhex(sys.argv[2]), meta)
        sys.stdout.write(f"{result.status} {result.sha256}\\n")
        sys.stdout.flush()
        os._exit(0)  # no close(), no checkpoint, no interpreter shutdown
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", script, str(root), data.hex()],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["stored", sha(data)]
    with CaseStore(root) as store:
        record = store.get("av-1", "crash-1")
        assert record is not None
        assert record.status == "queued"
        assert record.sha256 == sha(data)
        assert store.read_bytes("av-1", "crash-1") == data


def test_reopening_keeps_everything_and_uses_wal(tmp_path: Path) -> None:
    root = tmp_path / "store"
    with CaseStore(root) as store:
        store.put(blob(8), meta("case-8"))
        claim = store.claim("w1")
        assert claim is not None
    with CaseStore(root) as store:
        record = store.get("av-1", "case-8")
        assert (record.status, record.worker, record.attempts) == ("claimed", "w1", 1)
        assert store._query("PRAGMA journal_mode")[0][0] == "wal"
        assert store._query("PRAGMA synchronous")[0][0] == 2  # FULL
        assert store._query("PRAGMA busy_timeout")[0][0] > 0


def test_a_store_of_another_schema_version_is_refused(tmp_path: Path) -> None:
    root = tmp_path / "store"
    with CaseStore(root) as store, store._tx() as conn:
        conn.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    with pytest.raises(StoreError, match="schema_version = '99'"):
        CaseStore(root)


def test_a_closed_store_refuses_calls(tmp_path: Path) -> None:
    store = CaseStore(tmp_path / "store")
    store.close()
    store.close()  # idempotent
    with pytest.raises(StoreError, match="closed"):
        store.queue_length()


# ================================================================================= ids


@pytest.mark.parametrize("bad", ["../x", "a/b", "", "a" * 200, "..", ".hidden", "a b", "a*", "x\n", "-x"])
@pytest.mark.parametrize("field", ["case_id", "vehicle_id"])
def test_bad_ids_are_rejected_naming_the_field(field: str, bad: str) -> None:
    fields = {"case_id": "case-1", "vehicle_id": "av-1", field: bad}
    with pytest.raises(CaseFormatError, match=field):
        CaseMeta(fields["case_id"], fields["vehicle_id"], "intersection", 10.0, 16.0, 14.0, "2025")
    with pytest.raises(CaseFormatError, match=field):
        check_id(field, bad)


def test_bad_id_message_shows_the_value_and_non_strings_are_rejected() -> None:
    with pytest.raises(CaseFormatError, match=r"case_id = '\.\./x'"):
        check_id("case_id", "../x")
    with pytest.raises(CaseFormatError, match="200 chars"):
        check_id("case_id", "a" * 200)
    with pytest.raises(CaseFormatError, match="not a string"):
        check_id("vehicle_id", 7)


@pytest.mark.parametrize("good", ["case-0001", "av_7.x", "A", "9", "a" * 128, "a..b"])
def test_good_ids_are_accepted(good: str) -> None:
    assert check_id("case_id", good) == good


def test_meta_numbers_must_be_finite() -> None:
    with pytest.raises(CaseFormatError, match="d_time"):
        meta("case-1", d_time=float("nan"))


def test_meta_of_a_real_mcap_case() -> None:
    from badcases import make_case

    from drarl_sumo.mcap_io import case_to_bytes

    case = make_case(num_objects=2, num_frames=10)
    got = meta_from_bytes(case_to_bytes(case), check_net=False)
    assert got == CaseMeta.from_case(case)
    assert (got.case_id, got.vehicle_id, got.net) == ("case-0000", "av-7", "intersection")
    assert got.t_start == float(case.t[0])
    assert got.t_end == float(case.t[-1])
    assert got.d_time == case.disengagement_time
    with pytest.raises(CaseFormatError):
        meta_from_bytes(b"not an mcap file", check_net=False)


def test_path_of_refuses_anything_but_a_hash(store: CaseStore) -> None:
    with pytest.raises(StoreError, match="sha256"):
        store.path_of("../../etc/passwd")
    with pytest.raises(StoreError, match="unknown case"):
        store.read_bytes("av-1", "nope")


# =============================================================================== queue


def test_claims_hand_out_the_oldest_queued_case_once(store: CaseStore) -> None:
    ids = fill(store, 3)
    start = time.time()
    claims = [store.claim("w1", lease_s=60.0) for _ in ids]
    assert [c.case_id for c in claims] == ids
    assert store.claim("w1") is None
    first = claims[0]
    assert first.attempts == 1
    assert first.path == store.path_of(first.sha256)
    assert first.path.read_bytes() == store.read_bytes("av-1", first.case_id)
    record = store.get("av-1", first.case_id)
    assert (record.status, record.worker) == ("claimed", "w1")
    assert start - 1 <= record.claimed_at <= time.time() + 1
    assert record.lease_until == pytest.approx(record.claimed_at + 60.0)
    assert store.queue_length() == 0
    with pytest.raises(ConfigError, match="lease_s"):
        store.claim("w1", lease_s=0)


def test_complete_records_the_reason(store: CaseStore) -> None:
    (case_id,) = fill(store, 1)
    store.claim("w1")
    assert store.complete("av-1", case_id, "w1", "ood", REASON, "cvae-v3")
    record = store.get("av-1", case_id)
    assert record.status == "reasoned"
    assert (record.verdict, record.reason_worker, record.predictor) == ("ood", "w1", "cvae-v3")
    assert record.reason_json == REASON
    assert record.lease_until is None
    assert store.reason_json("av-1", case_id) == REASON
    assert json.loads(json.dumps(record.to_dict()))["verdict"] == "ood"
    assert store.complete("av-1", case_id, "w1", "ood", REASON, "cvae-v3") is False  # no longer claimed


def test_complete_by_a_stale_worker_changes_nothing(store: CaseStore) -> None:
    (case_id,) = fill(store, 1)
    store.claim("w1")
    assert store.requeue_worker("w1") == 1
    assert store.claim("w2").case_id == case_id
    assert store.complete("av-1", case_id, "w1", "casual", REASON, "p") is False
    assert store.reason_json("av-1", case_id) is None
    record = store.get("av-1", case_id)
    assert (record.status, record.worker, record.attempts) == ("claimed", "w2", 2)
    assert store.complete("av-1", case_id, "w2", "casual", "{}", "p")
    assert store.get("av-1", case_id).verdict == "casual"


def test_a_result_for_a_requeued_unclaimed_case_is_kept(store: CaseStore) -> None:
    (case_id,) = fill(store, 1)
    store.claim("w1")
    assert store.requeue_worker("w1") == 1  # e.g. its token went away in a network blip
    assert store.complete("av-1", case_id, "w1", "casual", REASON, "p") is True
    record = store.get("av-1", case_id)
    assert (record.status, record.reason_worker) == ("reasoned", "w1")
    assert store.claim("w2") is None  # nothing left to do twice


def test_complete_rejects_a_reason_that_is_not_json(store: CaseStore) -> None:
    (case_id,) = fill(store, 1)
    store.claim("w1")
    with pytest.raises(StoreError, match="reason_json"):
        store.complete("av-1", case_id, "w1", "ood", "{not json", "p")
    assert store.get("av-1", case_id).status == "claimed"
    assert store.reason_json("av-1", case_id) is None


def test_fail_requeues_until_max_failures_then_fails(store: CaseStore) -> None:
    (case_id,) = fill(store, 1)
    for attempt in (1, 2):
        assert store.claim("w1").attempts == attempt
        assert store.fail("av-1", case_id, "w1", f"boom {attempt}", max_failures=3) == "queued"
        record = store.get("av-1", case_id)
        assert (record.status, record.worker, record.error) == ("queued", None, f"boom {attempt}")
        assert record.failures == attempt
    assert store.claim("w1").attempts == 3
    assert store.fail("av-1", case_id, "w2", "not mine") is None
    assert store.get("av-1", case_id).status == "claimed"
    assert store.fail("av-1", case_id, "w1", "boom 3", max_failures=3) == "failed"
    record = store.get("av-1", case_id)
    assert (record.status, record.error, record.attempts, record.failures) == ("failed", "boom 3", 3, 3)
    assert store.claim("w1") is None


def test_a_failed_attempt_goes_to_the_back_of_the_queue(store: CaseStore) -> None:
    # a case that keeps killing its worker must not hold up the cases behind it
    first, second, third = fill(store, 3)
    assert store.claim("w").case_id == first
    assert store.fail("av-1", first, "w", "worker died") == "queued"
    assert [store.claim("w").case_id for _ in range(3)] == [second, third, first]
    # a claim given back without a result (a crash) keeps its place at the front
    store.requeue_worker("w")
    assert store.claim("w").case_id == second


def test_requeue_worker_only_touches_that_workers_claims(store: CaseStore) -> None:
    fill(store, 4)
    a1, a2, b1 = store.claim("a"), store.claim("a"), store.claim("b")
    assert store.requeue_worker("a") == 2
    assert store.requeue_worker("a") == 0
    assert store.get("av-1", a1.case_id).status == "queued"
    assert store.get("av-1", a2.case_id).worker is None
    assert store.get("av-1", b1.case_id).worker == "b"
    assert store.counts() == {"queued": 3, "claimed": 1, "reasoned": 0, "failed": 0}
    # the requeued cases keep their place: the oldest goes out first again
    assert store.claim("c").case_id == a1.case_id


def test_leases_expire_and_renew_extends_them(store: CaseStore) -> None:
    fill(store, 2)
    short, renewed = store.claim("w1", lease_s=5.0), store.claim("w2", lease_s=5.0)
    assert store.renew("av-1", renewed.case_id, "w2", lease_s=100.0)
    assert store.renew("av-1", renewed.case_id, "w1", lease_s=100.0) is False
    assert store.requeue_expired(now=time.time()) == 0
    assert store.requeue_expired(now=time.time() + 50.0) == 1
    assert store.get("av-1", short.case_id).status == "queued"
    assert store.get("av-1", renewed.case_id).status == "claimed"
    assert store.renew("av-1", short.case_id, "w1") is False


def _claim_until_empty(
    root: str, worker: str, barrier: object, mine: object, theirs: object, out: object
) -> None:
    """Child process of the two-process test: claim from its own CaseStore until nothing is left.

    After its first claim it waits for the other process's first claim, so both surely take part
    however the OS schedules them (CI once saw 60 / 0: SQLite's busy handler backs off up to
    100 ms, and a waiter can miss every gap of a claimer that pauses 1 ms between claims).
    """
    got = []
    with CaseStore(root) as store:
        barrier.wait()
        while (claim := store.claim(worker)) is not None:
            got.append(claim.case_id)
            if len(got) == 1:
                mine.set()
                theirs.wait(timeout=30)
            time.sleep(0.005)  # let the other process in between claims
    out.put((worker, got))


def test_two_processes_never_claim_the_same_case(tmp_path: Path) -> None:
    root = tmp_path / "store"
    with CaseStore(root) as store:
        ids = fill(store, 60)
    ctx = multiprocessing.get_context("spawn")
    barrier, out = ctx.Barrier(2), ctx.Queue()
    first_claims = (ctx.Event(), ctx.Event())
    procs = [
        ctx.Process(
            target=_claim_until_empty,
            args=(str(root), f"w{i + 1}", barrier, first_claims[i], first_claims[1 - i], out),
        )
        for i in (0, 1)
    ]
    for p in procs:
        p.start()
    results = dict(out.get(timeout=60) for _ in procs)
    for p in procs:
        p.join(timeout=30)
        assert p.exitcode == 0
    first, second = results["w1"], results["w2"]
    assert set(first).isdisjoint(second)
    assert sorted(first + second) == ids
    assert len(first) + len(second) == 60
    assert min(len(first), len(second)) > 0  # both really competed for the queue
    with CaseStore(root) as store:
        assert store.counts()["claimed"] == 60
        assert {r.worker for r in store.list_cases(status="claimed")} == {"w1", "w2"}


def test_threads_sharing_one_store_never_claim_the_same_case(store: CaseStore) -> None:
    ids = fill(store, 40)
    got: dict[str, list[str]] = {f"t{i}": [] for i in range(4)}

    def run(worker: str) -> None:
        while (claim := store.claim(worker)) is not None:
            got[worker].append(claim.case_id)

    threads = [threading.Thread(target=run, args=(w,)) for w in got]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    claimed = [case_id for ids_ in got.values() for case_id in ids_]
    assert sorted(claimed) == ids


# ============================================================================= queries


def test_list_and_count_filters(store: CaseStore) -> None:
    assert store.counts() == dict.fromkeys(STATUSES, 0)
    for i in range(3):
        store.put(blob(100 + i), meta(f"a-{i}", vehicle_id="av-a"))
    for i in range(2):
        store.put(blob(200 + i), meta(f"b-{i}", vehicle_id="av-b"))
    store.claim("w")  # a-0
    store.complete("av-a", "a-0", "w", "ood", REASON, "p")
    store.claim("w")  # a-1
    store.complete("av-a", "a-1", "w", "casual", "{}", "p")
    store.claim("w")  # a-2
    store.fail("av-a", "a-2", "w", "bad", max_failures=1)
    store.claim("w")  # b-0 stays claimed
    assert store.counts() == {"queued": 1, "claimed": 1, "reasoned": 2, "failed": 1}
    assert store.queue_length() == 1
    assert [r.case_id for r in store.list_cases()] == ["a-0", "a-1", "a-2", "b-0", "b-1"]
    assert [r.case_id for r in store.list_cases(status="reasoned")] == ["a-0", "a-1"]
    assert [r.case_id for r in store.list_cases(verdict="ood")] == ["a-0"]
    assert [r.case_id for r in store.list_cases(vehicle_id="av-b")] == ["b-0", "b-1"]
    assert [r.case_id for r in store.list_cases(status="claimed", vehicle_id="av-b")] == ["b-0"]
    assert store.list_cases(status="queued", vehicle_id="av-a") == []
    assert [r.case_id for r in store.list_cases(limit=2)] == ["a-0", "a-1"]
    assert store.list_cases(verdict="casual")[0].reason_json == "{}"
    with pytest.raises(ConfigError, match="status = 'done'"):
        store.list_cases(status="done")
    with pytest.raises(ConfigError, match="limit"):
        store.list_cases(limit=0)


# =========================================================================== reconcile


def test_reconcile_repairs_what_a_crash_leaves(store: CaseStore) -> None:
    store.put(blob(10), meta("dead-claim"))
    store.put(blob(11), meta("alive-claim"))
    store.put(blob(12), meta("lost-file"))
    assert store.claim("dead-worker").case_id == "dead-claim"
    assert store.claim("alive-worker").case_id == "alive-claim"
    store.path_of(sha(blob(12))).unlink()
    # a temp file of a write that never finished
    (store.tmp_dir / f"{sha(blob(13))}.abc123.tmp").write_bytes(blob(13)[:7])
    # a good file renamed into place, crash before the commit
    orphan = blob(14)
    store.path_of(sha(orphan)).parent.mkdir(parents=True, exist_ok=True)
    store.path_of(sha(orphan)).write_bytes(orphan)
    # a file whose name is not the hash of its content
    misnamed = store.path_of(sha(blob(15)))
    misnamed.parent.mkdir(parents=True, exist_ok=True)
    misnamed.write_bytes(blob(16))
    # a file with the right name that read_meta cannot parse
    unreadable = blob(17)
    store.path_of(sha(unreadable)).parent.mkdir(parents=True, exist_ok=True)
    store.path_of(sha(unreadable)).write_bytes(unreadable)

    def read_meta(data: bytes) -> CaseMeta:
        if data == orphan:
            return meta("orphan", vehicle_id="av-9")
        raise CaseFormatError("truncated MCAP: test")

    report = store.reconcile(read_meta, alive_workers=["alive-worker"])
    assert report == ReconcileReport(tmp_removed=1, indexed=1, quarantined=2, missing=1, requeued=1)
    assert list(store.tmp_dir.iterdir()) == []
    record = store.get("av-9", "orphan")
    assert (record.status, record.vehicle_id, record.sha256) == ("queued", "av-9", sha(orphan))
    assert store.read_bytes("av-9", "orphan") == orphan
    quarantined = sorted(p.name for p in store.quarantine_dir.iterdir())
    assert quarantined == sorted([misnamed.name, f"{sha(unreadable)}.mcap"])
    assert (store.quarantine_dir / misnamed.name).read_bytes() == blob(16)
    assert not misnamed.exists()
    lost = store.get("av-1", "lost-file")
    assert (lost.status, lost.error) == ("failed", FILE_MISSING)
    dead = store.get("av-1", "dead-claim")
    assert (dead.status, dead.worker, dead.failures) == ("queued", None, 0)  # a crash is not the case's
    alive = store.get("av-1", "alive-claim")
    assert (alive.status, alive.worker) == ("claimed", "alive-worker")
    # a second run finds nothing left to do
    assert store.reconcile(read_meta, alive_workers=["alive-worker"]) == ReconcileReport()


def test_reconcile_quarantines_a_file_whose_case_id_is_taken(store: CaseStore) -> None:
    store.put(blob(20), meta("taken"))
    stray = blob(21)
    path = store.path_of(sha(stray))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(stray)
    report = store.reconcile(lambda data: meta("taken"))
    assert (report.indexed, report.quarantined) == (0, 1)
    assert store.get("av-1", "taken").sha256 == sha(blob(20))
    assert not path.exists()


def test_claims_given_back_count_no_failure_but_are_capped(store: CaseStore) -> None:
    # a kill -9 of the whole service, a lost reasoner or a lapsed lease says nothing about the
    # case (before: three of them failed an innocent case for good); a case that takes the whole
    # host down every time still stops after MAX_CLAIMS claims
    from drarl_sumo.service.store import MAX_CLAIMS

    store.put(blob(77), meta("poison"))
    for attempt in range(1, MAX_CLAIMS + 1):
        claim = store.claim(f"w{attempt}")
        assert claim is not None
        assert (claim.attempts, claim.failures) == (attempt, 0)
        assert store.requeue_worker(f"w{attempt}") == 1
        if attempt == 3:
            assert store.get("av-1", "poison").status == "queued"
    record = store.get("av-1", "poison")
    assert (record.status, record.failures) == ("failed", 0)
    assert f"claimed {MAX_CLAIMS} times and never reasoned" in record.error
    assert store.claim("w99") is None


def test_a_failed_case_is_retried_by_an_operator_and_a_reupload_says_why(store: CaseStore) -> None:
    data = blob(78)
    store.put(data, meta("bad-one"))
    store.claim("w")
    assert (
        store.fail("av-1", "bad-one", "w", "MemoryError: worker exceeded 2048 MB", max_failures=1) == "failed"
    )
    again = store.put(data, meta("bad-one"))
    assert (again.status, again.state, again.error) == (
        "duplicate",
        "failed",
        "MemoryError: worker exceeded 2048 MB",
    )
    record = store.retry("av-1", "bad-one")
    assert (record.status, record.attempts, record.failures, record.retries) == ("queued", 0, 0, 1)
    assert store.claim("w").case_id == "bad-one"
    with pytest.raises(StoreError, match="not failed: av-1/bad-one is claimed"):
        store.retry("av-1", "bad-one")
    with pytest.raises(StoreError, match="unknown case: av-1/nope"):
        store.retry("av-1", "nope")


def test_a_released_claim_is_queued_in_place_without_blame(store: CaseStore) -> None:
    # a reasoner whose subprocess cannot start gives its claim back: not the case's fault
    first, _second = fill(store, 2)
    assert store.claim("w").case_id == first
    assert store.release("av-1", first, "other", "not mine") is False
    assert store.release("av-1", first, "w", "the reasoning subprocess did not start")
    record = store.get("av-1", first)
    assert (record.status, record.failures, record.attempts) == ("queued", 0, 1)
    assert record.error == "the reasoning subprocess did not start"
    assert store.claim("w").case_id == first  # its place at the front is kept


def test_case_ids_are_unique_per_vehicle(store: CaseStore) -> None:
    # vehicle A taking B's case id first must neither block nor overwrite B's case
    assert store.put(blob(80), meta("x-1", vehicle_id="av-a")).status == "stored"
    assert store.put(blob(81), meta("x-1", vehicle_id="av-b")).status == "stored"
    with pytest.raises(StoreConflict, match="vehicle 'av-a' already stored case_id = 'x-1'"):
        store.put(blob(82), meta("x-1", vehicle_id="av-a"))
    assert store.read_bytes("av-a", "x-1") == blob(80)
    assert store.read_bytes("av-b", "x-1") == blob(81)
    assert [r.vehicle_id for r in store.find("x-1")] == ["av-a", "av-b"]
    a, b = store.claim("w"), store.claim("w")
    assert {(a.vehicle_id, a.case_id), (b.vehicle_id, b.case_id)} == {("av-a", "x-1"), ("av-b", "x-1")}
    assert store.complete("av-b", "x-1", "w", "casual", "{}", "p")
    assert store.reason_json("av-a", "x-1") is None
    assert store.get("av-b", "x-1").verdict == "casual"


#: The version-1 schema, as the service wrote it before cases were named per vehicle.
_V1 = (
    "CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
    """CREATE TABLE cases (case_id TEXT PRIMARY KEY, sha256 TEXT NOT NULL UNIQUE,
        vehicle_id TEXT NOT NULL, net TEXT NOT NULL, t_start REAL NOT NULL, t_end REAL NOT NULL,
        d_time REAL NOT NULL, created_at TEXT NOT NULL, size_bytes INTEGER NOT NULL,
        received_at REAL NOT NULL, status TEXT NOT NULL DEFAULT 'queued', worker TEXT,
        claimed_at REAL, lease_until REAL, attempts INTEGER NOT NULL DEFAULT 0, error TEXT)""",
    "CREATE INDEX cases_by_status ON cases (status, received_at)",
    "CREATE INDEX cases_by_vehicle ON cases (vehicle_id)",
    """CREATE TABLE reasons (case_id TEXT PRIMARY KEY REFERENCES cases (case_id),
        verdict TEXT NOT NULL, reason_json TEXT NOT NULL, worker TEXT NOT NULL,
        reasoned_at REAL NOT NULL, predictor TEXT NOT NULL)""",
    "CREATE INDEX reasons_by_verdict ON reasons (verdict)",
    "INSERT INTO meta VALUES ('schema_version', '1')",
)


def test_a_version_1_store_is_migrated_and_its_crash_failed_cases_queued(tmp_path: Path) -> None:
    import sqlite3

    root = tmp_path / "old"
    root.mkdir()
    conn = sqlite3.connect(root / "index.sqlite")
    for statement in _V1:
        conn.execute(statement)
    rows = [
        ("c-reasoned", "reasoned", 1, None),
        ("c-crashed", "failed", 3, "its worker died or lost the lease on each of 3 attempts"),
        ("c-raised", "failed", 3, "ValueError: bad"),
        ("c-queued", "queued", 0, None),
    ]
    for i, (case_id, status, attempts, error) in enumerate(rows):
        conn.execute(
            "INSERT INTO cases VALUES "
            "(?, ?, 'av-1', 'intersection', 0, 1, 1, 'x', 10, ?, ?, NULL, NULL, NULL, ?, ?)",
            (case_id, sha(blob(i)), float(i), status, attempts, error),
        )
    conn.execute("INSERT INTO reasons VALUES ('c-reasoned', 'casual', '{}', 'w', 5.0, 'p')")
    conn.commit()
    conn.close()
    with CaseStore(root) as store:
        assert store.get("av-1", "c-reasoned").reason_json == "{}"
        crashed = store.get("av-1", "c-crashed")  # the old rule's victims, with a fresh count
        assert (crashed.status, crashed.attempts, crashed.failures) == ("queued", 0, 0)
        raised = store.get("av-1", "c-raised")
        assert (raised.status, raised.error) == ("failed", "ValueError: bad")
        assert store.counts() == {"queued": 2, "claimed": 0, "reasoned": 1, "failed": 1}
        assert store.claim("w").case_id == "c-crashed"  # oldest first, as before
    with CaseStore(root) as store:  # opening again changes nothing
        assert store.counts() == {"queued": 1, "claimed": 1, "reasoned": 1, "failed": 1}


def test_an_exclusive_store_has_one_owner(tmp_path: Path) -> None:
    from drarl_sumo.service.store import StoreError

    first = CaseStore(tmp_path / "s", exclusive=True)
    with pytest.raises(StoreError, match="in use by another process"):
        CaseStore(tmp_path / "s", exclusive=True)
    first.close()
    CaseStore(tmp_path / "s", exclusive=True).close()  # released on close
