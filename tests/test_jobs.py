"""Retrain jobs, policy versions and the publish gate (service/jobs.py), on a real SQLite store."""

from __future__ import annotations

import io
import json
import random
import tarfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from drarl_sumo.errors import ConfigError
from drarl_sumo.service.jobs import (
    MAX_JOB_CLAIMS,
    GateConfig,
    JobError,
    JobRegistry,
    JobSpec,
    failing_lines,
    gate_lines,
    gate_passed,
    pack_folder,
    paired_bootstrap,
    unpack_archive,
)
from drarl_sumo.service.store import CaseMeta, CaseStore

GATE = GateConfig(heldout_cases=3, bootstrap=500)


def _meta(case_id: str, net: str = "intersection", vehicle: str = "av-1") -> CaseMeta:
    return CaseMeta(case_id, vehicle, net, 0.0, 10.0, 9.0, "2025-03-01T12:00:00+00:00")


def _reasoned(store: CaseStore, case_id: str, verdict: str = "policy_failure", **kw) -> None:
    meta = _meta(case_id, **kw)
    assert store.put(random.Random(f"{meta.vehicle_id}/{case_id}").randbytes(300), meta).status == "stored"
    claim = store.claim("w")
    assert claim is not None
    assert claim.case_id == case_id
    reason = {"case_id": case_id, "verdict": verdict, "objects": [], "d_time": 9.0}
    assert store.complete(meta.vehicle_id, case_id, "w", verdict, json.dumps(reason), "p")


@pytest.fixture
def registry(tmp_path: Path) -> Iterator[JobRegistry]:
    with CaseStore(tmp_path / "store") as store:
        yield JobRegistry(store)


# ------------------------------------------------------------------------------- the spec
@pytest.mark.parametrize(
    ("data", "named"),
    [
        ({"frames": 0}, "frames"),
        ({"method": "ppo"}, "ppo"),
        ({"verdict": "maybe"}, "verdict"),
        ({"colour": 1}, "colour"),
        ({"retrain": {"frames": 5}}, "frames"),
        ({"retrain": {"no_such_field": 1}}, "no_such_field"),
        ({"vehicle": "../x"}, "vehicle"),
        ([1, 2], "JSON object"),
    ],
)
def test_a_bad_job_is_refused_naming_the_problem(data, named: str) -> None:
    with pytest.raises(ConfigError, match=named):
        JobSpec.from_json(data)


def test_gate_settings_are_checked() -> None:
    with pytest.raises(ConfigError, match="colour"):
        GateConfig.from_json({"colour": 1})
    with pytest.raises(ConfigError, match="mild_pass_min"):
        GateConfig(mild_pass_min=2.0)


# --------------------------------------------------------------------------------- the gate
def test_the_paired_bootstrap_bound_separates_a_real_gain_from_none() -> None:
    better = paired_bootstrap(
        [1] * 18 + [0] * 2, [0] * 10 + [1] * 10, resamples=2000, confidence=0.95, seed=0
    )
    assert better["mean"] == pytest.approx(0.4)
    assert better["lower"] > 0.1
    same = paired_bootstrap([1, 0] * 10, [1, 0] * 10, resamples=2000, confidence=0.95, seed=0)
    assert same["mean"] == 0
    assert same["lower"] == 0
    noisy = paired_bootstrap([1, 0, 1], [0, 1, 0], resamples=2000, confidence=0.95, seed=0)
    assert noisy["mean"] > 0
    assert noisy["lower"] < 0


def _results(cand_pass, par_pass, mild_pass=1.0, mild_stuck=0.0, traffic_pass=1.0):
    n = len(cand_pass)
    return {
        "heldout": {
            "candidate": {"passed": cand_pass, "collided": [1 - p for p in cand_pass]},
            "parent": {"passed": par_pass, "collided": [1 - p for p in par_pass]},
        },
        "mild": {
            "candidate": {"pass_rate": mild_pass, "stuck_rate": mild_stuck},
            "parent": {"pass_rate": 1.0, "stuck_rate": 0.0},
        },
        "traffic": {"candidate": {"pass_rate": traffic_pass}, "parent": {"pass_rate": 1.0}},
        "n": n,
    }


def test_a_better_and_not_more_timid_candidate_passes_every_line() -> None:
    lines = gate_lines(_results([1] * 20, [1] * 5 + [0] * 15), GATE)
    assert gate_passed(lines)
    assert failing_lines(lines) == []
    assert len(lines) == 5


@pytest.mark.parametrize(
    ("kw", "failing"),
    [
        ({"mild_pass": 0.9}, "mild-variant pass"),
        ({"mild_stuck": 0.05}, "mild-variant stuck"),
        ({"traffic_pass": 0.97}, "normal-traffic pass"),
    ],
)
def test_a_timid_or_forgetful_candidate_is_rejected_naming_the_line(kw, failing: str) -> None:
    lines = gate_lines(_results([1] * 20, [0] * 20, **kw), GATE)
    assert not gate_passed(lines)
    assert [f.split(":")[0] for f in failing_lines(lines)] == [
        ln["line"] for ln in lines if failing in ln["line"]
    ]


def test_no_gain_or_no_held_out_case_rejects() -> None:
    lines = gate_lines(_results([1, 0] * 10, [1, 0] * 10), GATE)
    assert not gate_passed(lines)
    assert "held-out pass" in failing_lines(lines)[0]
    only_traffic = gate_lines({"traffic": _results([1], [1])["traffic"]}, GATE)
    assert not gate_passed(only_traffic)
    assert failing_lines(only_traffic) == ["no held-out case: the gate has nothing to compare on"]


# ------------------------------------------------------------------------------- archives
def test_a_packed_folder_has_the_same_bytes_every_time_and_unpacks_whole(tmp_path: Path) -> None:
    src = tmp_path / "p"
    (src / "sub").mkdir(parents=True)
    (src / "policy.pt").write_bytes(b"weights")
    (src / "sub" / "x.json").write_text("{}")
    first = pack_folder(src)
    (src / "policy.pt").touch()  # a new mtime does not change the archive
    assert pack_folder(src) == first
    assert sorted(unpack_archive(first, tmp_path / "out")) == ["policy.pt", "sub/x.json"]
    assert (tmp_path / "out" / "policy.pt").read_bytes() == b"weights"


@pytest.mark.parametrize("name", ["../escape.txt", "/abs.txt"])
def test_an_archive_cannot_write_outside_its_folder(tmp_path: Path, name: str) -> None:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        info = tarfile.TarInfo(name)
        info.size = 1
        tar.addfile(info, io.BytesIO(b"x"))
    with pytest.raises(ConfigError, match="bad archive"):
        unpack_archive(buf.getvalue(), tmp_path / "out")
    assert not (tmp_path / "escape.txt").exists()


def test_a_symlink_in_an_archive_is_refused(tmp_path: Path) -> None:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        info = tarfile.TarInfo("link")
        info.type, info.linkname = tarfile.SYMTYPE, "/etc/passwd"
        tar.addfile(info)
    with pytest.raises(ConfigError, match="not a regular file"):
        unpack_archive(buf.getvalue(), tmp_path / "out")


# ------------------------------------------------------------------------------ registry
def test_the_shipped_policies_are_every_nets_first_published_version(registry: JobRegistry) -> None:
    for net in ("intersection", "two_lane_road"):
        cur = registry.current(net)
        assert cur is not None
        assert cur.version == f"{net}-v1"
        assert cur.method == "shipped"
        with tarfile.open(fileobj=io.BytesIO(registry.policy_bytes(cur.version))) as tar:
            assert "policy.pt" in tar.getnames()
    again = JobRegistry(registry.store)  # a restart registers nothing twice
    assert len(again.policies()) == len(registry.policies())


def test_a_job_draws_its_training_and_held_out_cases_from_the_matching_ones(registry: JobRegistry) -> None:
    store = registry.store
    for i in range(6):
        _reasoned(store, f"pf-{i}")
    _reasoned(store, "calm", verdict="casual")
    _reasoned(store, "road", net="two_lane_road")
    job = registry.submit(JobSpec(net="intersection", limit=2, seed=3, frames=100), GATE)
    train = {c["case_id"] for c in job.cases}
    held = {c["case_id"] for c in job.heldout}
    assert len(train) == 2
    assert len(held) == 3
    assert not train & held
    assert train | held <= {f"pf-{i}" for i in range(6)}
    assert job.base_version == "intersection-v1"
    assert job.state == "queued"
    same = registry.submit(JobSpec(net="intersection", limit=2, seed=3, frames=100), GATE)
    assert {c["case_id"] for c in same.cases} == train  # the seed decides the draw
    with pytest.raises(ConfigError, match="2 nets"):
        registry.submit(JobSpec(limit=1, frames=100), GATE)
    with pytest.raises(ConfigError, match="no reasoned case"):
        registry.submit(JobSpec(net="intersection", vehicle="av-9", frames=100), GATE)
    with pytest.raises(ConfigError, match="policy of net 'two_lane_road'"):
        registry.submit(JobSpec(net="intersection", base_version="two_lane_road-v1", frames=100), GATE)


def _policy_archive(tmp_path: Path, text: str) -> bytes:
    folder = tmp_path / text
    folder.mkdir()
    (folder / "policy.pt").write_text(text)
    return pack_folder(folder)


def test_a_job_whose_trainer_dies_resumes_from_its_checkpoint_and_ends_with_one_candidate(
    registry: JobRegistry, tmp_path: Path
) -> None:
    _reasoned(registry.store, "pf-0")
    _reasoned(registry.store, "pf-1")
    job = registry.submit(JobSpec(net="intersection", limit=1, frames=100), GATE)
    first = registry.claim("t1", lease_s=60)
    assert first is not None
    assert first.job_id == job.job_id
    assert registry.claim("t2", 60) is None
    ckpt = tmp_path / "upload.tar"
    ckpt.write_bytes(b"checkpoint at 50")
    assert registry.progress(job.job_id, "t1", 50, 60, checkpoint=ckpt)
    assert registry.requeue_worker("t1") == [job.job_id]  # t1's token went away
    second = registry.claim("t2", 60)
    assert second is not None
    assert second.attempts == 2
    assert second.checkpoint_frames == 50
    assert registry.checkpoint_file(second).read_bytes() == b"checkpoint at 50"
    assert not registry.progress(job.job_id, "t1", 60, 60)  # a report of the dead trainer is dropped
    assert registry.finish(job.job_id, "t1", policy=_policy_archive(tmp_path, "stale")) is None
    gate = {"results": _results([1] * 20, [0] * 20)}
    done = registry.finish(
        job.job_id, "t2", policy=_policy_archive(tmp_path, "new"), gate=gate, gate_config=GATE
    )
    assert done is not None
    assert done.state == "published"
    assert done.candidate_version == "intersection-v2"
    assert [p.version for p in registry.policies("intersection") if p.job_id == job.job_id] == [
        "intersection-v2"
    ]
    assert registry.current("intersection").version == "intersection-v2"
    assert registry.finish(job.job_id, "t2", policy=_policy_archive(tmp_path, "again")) is None


def test_a_rejected_candidate_is_published_only_by_force_and_that_is_recorded(
    registry: JobRegistry, tmp_path: Path
) -> None:
    _reasoned(registry.store, "pf-0")
    job = registry.submit(JobSpec(net="intersection", limit=1, frames=100), GATE)
    registry.claim("t", 60)
    done = registry.finish(job.job_id, "t", policy=_policy_archive(tmp_path, "c"), gate={"results": {}})
    assert done.state == "rejected"
    assert registry.current("intersection").version == "intersection-v1"
    with pytest.raises(JobError, match="--force"):
        registry.publish(done.candidate_version)
    rec = registry.publish(done.candidate_version, forced=True, note="field test")
    assert rec.forced
    assert rec.note == "field test"
    assert rec.state == "published"
    assert registry.current("intersection").version == done.candidate_version
    assert registry.job(job.job_id).state == "published"


def test_a_job_that_kills_every_trainer_fails_after_the_claim_limit(registry: JobRegistry) -> None:
    _reasoned(registry.store, "pf-0")
    job = registry.submit(JobSpec(net="intersection", limit=1, frames=100), GATE)
    for i in range(MAX_JOB_CLAIMS):
        assert registry.claim(f"t{i}", 60) is not None
        registry.requeue_worker(f"t{i}")
    final = registry.job(job.job_id)
    assert final.state == "failed"
    assert "never finished" in final.error
    assert registry.claim("t-last", 60) is None


def test_an_expired_lease_and_a_trainer_not_alive_give_the_job_back(registry: JobRegistry) -> None:
    _reasoned(registry.store, "pf-0")
    job = registry.submit(JobSpec(net="intersection", limit=1, frames=100), GATE)
    registry.claim("t", lease_s=60)
    assert registry.requeue_expired(alive={"t"}) == []
    assert registry.requeue_expired(alive={"other"}) == [job.job_id]
    registry.claim("t", lease_s=0.001)
    assert registry.requeue_expired(now=10**12) == [job.job_id]


class _FakeSession:
    """Just what TrainerRole declares at start (no zenoh)."""

    def __init__(self) -> None:
        self.puts: list[str] = []
        self.undeclared = 0

    def declare_subscriber(self, *_a):
        return self

    def declare_queryable(self, *_a):
        return self

    def put(self, key, _payload) -> None:
        self.puts.append(str(key))

    def liveliness(self):
        return self

    def declare_token(self, *_a):
        return self

    def undeclare(self):
        self.undeclared += 1


def test_a_trainer_given_a_relative_workdir_runs_its_jobs_where_it_was_started(tmp_path, monkeypatch) -> None:
    """make run gives `data/.../trainer`: the job's child, run in its job folder, must not
    look for that path inside the job folder (the first make run with jobs failed so)."""
    from drarl_sumo.service.trainer import TrainerRole

    monkeypatch.chdir(tmp_path)
    role = TrainerRole(_FakeSession(), Path("runs/trainer"), name="t")
    assert role.workdir == tmp_path / "runs" / "trainer"
    assert (tmp_path / "runs" / "trainer" / "jobs").is_dir()


def test_every_nth_new_policy_failure_queues_an_automatic_job_across_restarts(tmp_path: Path) -> None:
    import time

    from drarl_sumo.service.job_service import JobService

    with CaseStore(tmp_path / "store") as store:
        _reasoned(store, "before")  # reasoned before automatic jobs were on: not counted
        session = _FakeSession()
        auto = {"net": "intersection", "limit": 1, "frames": 100}
        time.sleep(0.01)
        svc = JobService(session, store, gate=GATE, retrain_every=2, auto_job=auto)
        _reasoned(store, "pf-0")
        svc.on_reasoned("policy_failure")
        _reasoned(store, "calm", verdict="casual")
        svc.on_reasoned("casual")  # the filter's casual cases are not what retraining is for
        assert svc.registry.jobs() == []
        restarted = JobService(session, store, gate=GATE, retrain_every=2, auto_job=auto)  # the count is kept
        _reasoned(store, "pf-1")
        restarted.on_reasoned("policy_failure")
        (job,) = restarted.registry.jobs()
        assert job.auto
        assert job.spec["frames"] == 100
        assert session.puts == [f"drarl/events/jobs/{job.job_id}"]
        _reasoned(store, "pf-2")
        restarted.on_reasoned("policy_failure")
        assert len(restarted.registry.jobs()) == 1  # the count starts again after the job
        with pytest.raises(ConfigError, match="frames"):
            JobService(session, store, retrain_every=1, auto_job={"frames": 0})


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["job", "submit", "--set", "no_such_field=1"], "no_such_field"),
        (["job", "submit", "--method", "ppo"], "ppo"),
        (["job", "submit", "--vehicle", "../x"], "vehicle"),
        (["policy", "fetch", "--out", "x"], "--net"),
    ],
)
def test_bad_job_and_policy_commands_exit_2_with_one_line_before_any_session(argv, named, capsys) -> None:
    """Checked before zenoh is touched: no service runs here, and the line names the input."""
    from drarl_sumo.cli import main

    assert main([*argv, "--connect", "tcp/127.0.0.1:9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert named in err[0]


def test_a_job_command_without_a_service_says_so(capsys) -> None:
    from drarl_sumo.cli import main

    assert main(["job", "list", "--connect", "tcp/127.0.0.1:9"]) == 2
    assert "cannot open a session" in capsys.readouterr().err


def test_the_store_decides_the_gate_from_the_episodes_not_from_the_trainers_verdict(
    registry: JobRegistry, tmp_path: Path
) -> None:
    _reasoned(registry.store, "pf-0")
    job = registry.submit(JobSpec(net="intersection", limit=1, frames=100), GATE)
    registry.claim("t", 60)
    claimed_ok = [{"line": "held-out pass better", "candidate": 1, "parent": 0, "ok": True}]
    gate = {"lines": claimed_ok, "results": _results([0] * 20, [1] * 20)}  # a worse candidate
    done = registry.finish(
        job.job_id, "t", policy=_policy_archive(tmp_path, "c"), gate=gate, gate_config=GATE
    )
    assert done.state == "rejected"
    assert not done.gate["passed"]
    assert "held-out pass" in done.gate["failing"][0]


def test_a_candidate_whose_parent_was_replaced_meanwhile_is_not_published(
    registry: JobRegistry, tmp_path: Path
) -> None:
    """Two trainers, two jobs from v1: the second to finish was never compared with the first's
    version, so it stays a candidate (publishable by hand) and v2 stays current."""
    for i in range(3):
        _reasoned(registry.store, f"pf-{i}")
    a = registry.submit(JobSpec(net="intersection", limit=1, frames=100, seed=1), GATE)
    b = registry.submit(JobSpec(net="intersection", limit=1, frames=100, seed=2), GATE)
    registry.claim("ta", 60)
    registry.claim("tb", 60)
    good = {"results": _results([1] * 20, [0] * 20)}
    first = registry.finish(
        a.job_id, "ta", policy=_policy_archive(tmp_path, "a"), gate=good, gate_config=GATE
    )
    second = registry.finish(
        b.job_id, "tb", policy=_policy_archive(tmp_path, "b"), gate=good, gate_config=GATE
    )
    assert first.state == "published"
    assert second.state == "rejected"
    assert "no longer the current policy (intersection-v2 is)" in second.gate["failing"][0]
    assert registry.policy(second.candidate_version).state == "candidate"
    assert registry.current("intersection").version == "intersection-v2"
    assert registry.publish(second.candidate_version).state == "published"  # a candidate needs no --force


@pytest.mark.parametrize(
    ("names", "why"), [(("policy.pt", "run.sh"), "run.sh"), (("config.json",), "no policy.pt")]
)
def test_a_candidate_archive_must_be_a_policy_folder(
    registry: JobRegistry, tmp_path: Path, names, why: str
) -> None:
    _reasoned(registry.store, "pf-0")
    job = registry.submit(JobSpec(net="intersection", limit=1, frames=100), GATE)
    registry.claim("t", 60)
    folder = tmp_path / "odd"
    folder.mkdir()
    for n in names:
        (folder / n).write_text("x")
    with pytest.raises(ConfigError, match=why):
        registry.finish(job.job_id, "t", policy=pack_folder(folder), gate={})
    assert registry.job(job.job_id).state == "running"  # nothing recorded


def test_one_job_per_trainer_a_repeated_claim_gets_the_same_job_and_a_release_requeues_it(
    registry: JobRegistry, tmp_path: Path
) -> None:
    for i in range(2):
        _reasoned(registry.store, f"pf-{i}")
    a = registry.submit(JobSpec(net="intersection", limit=1, frames=100), GATE)
    registry.submit(JobSpec(net="intersection", limit=1, frames=100, seed=1), GATE)
    first = registry.claim("t", 60)
    again = registry.claim("t", 60)  # the first reply was lost
    assert first.job_id == again.job_id == a.job_id
    assert again.attempts == 1
    assert registry.release(a.job_id, "t")
    assert registry.job(a.job_id).state == "queued"
    ckpt = tmp_path / "c.tar"
    ckpt.write_bytes(b"ckpt")
    assert registry.claim("t", 60).job_id == a.job_id
    registry.progress(a.job_id, "t", 10, 60, checkpoint=ckpt)
    assert list(registry.checkpoints_dir.glob(f"{a.job_id}.*.tar"))
    registry.finish(a.job_id, "t", error="boom")
    assert not list(registry.checkpoints_dir.glob(f"{a.job_id}.*.tar"))  # an ended job keeps no checkpoint


def test_held_out_cases_come_from_the_whole_store_and_one_case_per_id(registry: JobRegistry) -> None:
    _reasoned(registry.store, "mine-0", vehicle="av-1")
    for i in range(3):
        _reasoned(registry.store, f"other-{i}", vehicle="av-2")
    _reasoned(registry.store, "other-0", vehicle="av-3")  # the same id on another vehicle
    job = registry.submit(JobSpec(net="intersection", vehicle="av-1", limit=1, frames=100), GATE)
    assert [c["case_id"] for c in job.cases] == ["mine-0"]
    held = [(c["vehicle_id"], c["case_id"]) for c in job.heldout]
    assert sorted(held) == [("av-2", "other-0"), ("av-2", "other-1"), ("av-2", "other-2")]


def test_a_checkpoint_upload_takes_a_part_sent_again_and_refuses_a_gap(tmp_path: Path, monkeypatch) -> None:
    """Parts come one by one; a part whose reply was lost is sent again (written in place), a
    part after a gap is refused (the trainer starts over), and the whole file must match."""
    import hashlib

    from drarl_sumo.service import job_service

    monkeypatch.setattr(job_service, "CHUNK_BYTES", 4)
    with CaseStore(tmp_path / "store") as store:
        _reasoned(store, "pf-0")
        svc = job_service.JobService(_FakeSession(), store, gate=GATE)
        job = svc.registry.submit(JobSpec(net="intersection", limit=1, frames=100), GATE)
        svc.registry.claim("t", 60)
        data = b"0123456789"  # 3 parts of 4, 4, 2 bytes
        sha = hashlib.sha256(data).hexdigest()

        def part(i: int, worker: str = "t"):
            params = {"part": str(i), "parts": "3", "sha256": sha}
            return svc._upload_part(job.job_id, worker, params, data[i * 4 : (i + 1) * 4])

        assert part(0) == (None, True)
        assert part(1) == (None, True)
        assert part(1) == (None, True)  # again: its reply was lost
        with pytest.raises(ConfigError, match="after a gap"):
            svc._upload_part(job.job_id, "t", {"part": "5", "parts": "6", "sha256": sha}, b"x")
        assert part(0, worker="stranger") == (None, False)  # only the job's trainer may upload
        path, ok = part(2)
        assert ok
        assert path.read_bytes() == data
        assert svc.registry.progress(job.job_id, "t", 50, 60, checkpoint=path)
        assert svc.registry.checkpoint_file(svc.registry.job(job.job_id)).read_bytes() == data
