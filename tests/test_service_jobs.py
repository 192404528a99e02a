"""Retrain jobs through the running service: real `drarl serve` processes (router, ingest,
reasoner, trainers), real zenoh sessions on loopback, real SQLite, real SUMO in the trainer.

One cluster for the module (a router, the ingest, one reasoner that reasons three cases); each
test starts its own trainer processes. The jobs are tiny (a few hundred frames, a gate of a few
episodes): what is tested is the job's life, not learning.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from service_proc import REPO, Serve, case_variants, endpoint, free_port

from drarl_sumo.service import bus, client

GATE_TOML = """
[trainer]
in_all = false
[jobs.gate]
heldout_cases = 2
episodes_per_mode = 1
mild_cases = 1
traffic_episodes = 2
bootstrap = 200
"""
#: A job small enough for a test: 3 checkpoints, little normal driving.
SMALL = {"offline_frames": 100, "checkpoint_every": 100, "metrics_every": 100}


def _session(port: int):
    return bus.client((endpoint(port),)).open()


def _wait(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.3)
    raise AssertionError(f"not within {timeout} s: {what}")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """The module's router, ingest and (for the set-up) reasoner; every process a test starts
    through :func:`_trainer` or by replacing ``cluster["ingest"]`` is stopped at the end, also when
    a set-up step or a test fails (no `drarl serve` outlives the module)."""
    tmp = tmp_path_factory.mktemp("jobs")
    port = free_port()
    config = tmp / "serve.toml"
    config.write_text(GATE_TOML.replace("in_all = false", f'in_all = false\nworkdir = "{tmp / "trainer"}"'))
    data = tmp / "data"
    procs: list[Serve] = []
    state = {"port": port, "config": config, "data": data, "tmp": tmp, "procs": procs}
    try:
        router = Serve(["--role", "router", "--listen", endpoint(port)], tmp / "router.log")
        procs.append(router)
        router.wait_ready()
        common = ["--connect", endpoint(port), "--config", str(config), "--data", str(data)]
        ingest = Serve(["--role", "ingest", *common], tmp / "ingest.log")
        reasoner = Serve(["--role", "reasoner", *common], tmp / "reasoner.log")
        procs.extend([ingest, reasoner])
        ingest.wait_ready()
        reasoner.wait_ready()
        s = _session(port)
        state.update(ingest=ingest, session=s)
        # the sample the shipped predictor flags on the intersection (its rush sample it calls casual)
        cases = case_variants(3, family="pedestrian_rush_mild", prefix="j")
        for case_id, data_bytes in cases:
            assert client.upload_bytes(s, data_bytes, case_id, "av-1").status == "stored"
        done = client.wait_for_reasons(s, [c for c, _ in cases], "av-1", timeout=120)
        assert all(d.get("verdict") == "policy_failure" for d in done.values()), done
        reasoner.stop()
        yield state
    finally:
        if "session" in state:
            state["session"].close()
        for proc in [*procs, state.get("ingest")]:
            if proc is not None and proc.proc.poll() is None:
                try:
                    proc.stop(timeout=20.0)
                except subprocess.TimeoutExpired:
                    proc.kill()


def _trainer(cluster, name: str) -> Serve:
    t = Serve(
        ["--role", "trainer", "--connect", endpoint(cluster["port"]), "--config", str(cluster["config"])],
        cluster["tmp"] / f"{name}.log",
    )
    cluster["procs"].append(t)
    t.wait_ready()
    return t


def test_a_plain_zenoh_client_submits_a_job_follows_it_and_fetches_the_current_policy(
    cluster, tmp_path
) -> None:
    """zenoh and json only, from the key space in README."""
    trainer = _trainer(cluster, "plain-trainer")
    script = tmp_path / "plain.py"
    job = {"net": "intersection", "limit": 1, "frames": 200, "retrain": SMALL}
    script.write_text(
        f"""
import io, json, tarfile, time, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", '["{endpoint(cluster["port"])}"]')
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
r = list(s.get("drarl/jobs/submit", payload=json.dumps({job!r}).encode(), timeout=30.0))[0]
job_id = json.loads(r.ok.payload.to_bytes())["job_id"]
states = []
for _ in range(600):
    body = json.loads(list(s.get("drarl/jobs/" + job_id, timeout=10.0))[0].ok.payload.to_bytes())
    if not states or states[-1] != body["state"]:
        states.append(body["state"])
    if body["state"] in ("published", "rejected", "failed"):
        break
    time.sleep(0.5)
print("states", json.dumps(states))
print("job", json.dumps(body))
r = list(s.get("drarl/policies/current/intersection", timeout=30.0))[0]
meta = json.loads(r.ok.attachment.to_bytes())
names = tarfile.open(fileobj=io.BytesIO(r.ok.payload.to_bytes())).getnames()
print("policy", json.dumps({{"meta": meta, "names": names}}))
s.close()
"""
    )
    try:
        out = subprocess.run(
            [sys.executable, str(script)], check=False, capture_output=True, text=True, timeout=300, cwd=REPO
        )
    finally:
        assert trainer.stop() == 0, trainer.text()
    assert out.returncode == 0, out.stderr
    lines = dict(line.split(" ", 1) for line in out.stdout.strip().splitlines())
    states, job_final, policy = (json.loads(lines[k]) for k in ("states", "job", "policy"))
    assert states[-1] in ("published", "rejected"), job_final.get("error")
    assert states[0] in ("queued", "running")
    assert len(states) >= 2
    gate = job_final["gate"]
    assert [ln["line"].split(" ")[0] for ln in gate["lines"]] == ["held-out"] * 2 + ["mild-variant"] * 2 + [
        "normal-traffic"
    ]
    assert gate["passed"] == (job_final["state"] == "published")
    expected = job_final["candidate_version"] if job_final["state"] == "published" else "intersection-v1"
    assert policy["meta"]["version"] == expected
    assert "policy.pt" in policy["names"]


def test_a_trainer_killed_mid_job_hands_it_to_the_next_which_resumes_from_the_checkpoint(cluster) -> None:
    s = cluster["session"]
    first = _trainer(cluster, "t1")
    job = client.submit_job(
        s, {"net": "intersection", "limit": 1, "frames": 600, "seed": 1, "retrain": SMALL}
    )
    job_id = job["job_id"]
    _wait(lambda: client.job(s, job_id)["checkpoint_frames"] >= 100, 240, "a checkpoint in the store")
    first.kill()
    back = _wait(
        lambda: (j := client.job(s, job_id))["state"] == "queued" and j, 30, "the job back in the queue"
    )
    resumed_at = back["checkpoint_frames"]
    assert resumed_at >= 100
    assert back["attempts"] == 1
    orphans = subprocess.run(
        ["pgrep", "-f", f"drarl_sumo.service.trainer .*{job_id}"], capture_output=True, check=False
    )
    assert orphans.returncode == 1, "the killed trainer's job process died with it"
    second = _trainer(cluster, "t2")
    try:
        final = client.wait_for_job(s, job_id, timeout=300)
    finally:
        assert second.stop() == 0, second.text()
    assert final["state"] in ("published", "rejected"), final.get("error")
    assert final["attempts"] == 2
    assert final["gate"]["timing"]["resumed"] is True
    run_metrics = Path(cluster["tmp"] / "trainer" / "jobs" / job_id / "run" / "metrics.jsonl").read_text()
    frames = [json.loads(line)["frames"] for line in run_metrics.splitlines()]
    assert frames == sorted(set(frames))
    assert frames[-1] == 600
    mine = [p for p in client.policies(s) if p.get("job_id") == job_id]
    assert len(mine) == 1
    assert mine[0]["version"] == final["candidate_version"]


def test_a_kill_9_of_the_ingest_during_a_job_loses_and_doubles_nothing(cluster) -> None:
    s = cluster["session"]
    trainer = _trainer(cluster, "t3")
    job = client.submit_job(
        s, {"net": "intersection", "limit": 1, "frames": 500, "seed": 2, "retrain": SMALL}
    )
    job_id = job["job_id"]
    _wait(lambda: client.job(s, job_id)["frames_done"] >= 100, 240, "the job running")
    cluster["ingest"].kill()
    time.sleep(2.0)
    common = ["--connect", endpoint(cluster["port"]), "--config", str(cluster["config"])]
    cluster["ingest"] = Serve(
        ["--role", "ingest", *common, "--data", str(cluster["data"])], cluster["tmp"] / "ingest2.log"
    )
    cluster["ingest"].wait_ready()
    try:
        final = client.wait_for_job(s, job_id, timeout=300)
    finally:
        assert trainer.stop() == 0, trainer.text()
    assert final["state"] in ("published", "rejected"), final.get("error")
    assert final["attempts"] == 1  # the trainer stayed alive: its job was never taken from it
    mine = [p for p in client.policies(s) if p.get("job_id") == job_id]
    assert len(mine) == 1
    listed = [j["job_id"] for j in client.jobs(s)]
    assert listed.count(job_id) == 1


def test_bad_jobs_get_an_error_reply_naming_the_problem(cluster) -> None:
    s = cluster["session"]
    with pytest.raises(client.ServiceError, match="no_such_field"):
        client.submit_job(s, {"net": "intersection", "retrain": {"no_such_field": 1}})
    with pytest.raises(client.ServiceError, match="no reasoned case"):
        client.submit_job(s, {"net": "two_lane_road"})
    with pytest.raises(client.ServiceError, match="unknown job"):
        client.job(s, "job-20000101-000000-abcdef")
    reply = next(iter(s.get(bus.JOBS_SUBMIT, payload=b"{not json", timeout=10.0)))
    assert reply.ok is None
    assert "not JSON" in reply.err.payload.to_string()


def test_two_trainers_take_one_job_each(cluster) -> None:
    s = cluster["session"]
    jobs = [
        client.submit_job(
            s, {"net": "intersection", "limit": 1, "frames": 200, "seed": 10 + i, "retrain": SMALL}
        )
        for i in range(2)
    ]
    trainers = [_trainer(cluster, f"pair-{i}") for i in range(2)]
    try:
        finals = [client.wait_for_job(s, j["job_id"], timeout=300) for j in jobs]
    finally:
        for t in trainers:
            assert t.stop() == 0, t.text()
    assert all(f["state"] in ("published", "rejected") for f in finals), [f.get("error") for f in finals]
    assert all(f["attempts"] == 1 for f in finals)
    ran = [[j["job_id"] for j in jobs if j["job_id"] in t.text()] for t in trainers]
    assert sorted(len(r) for r in ran) == [1, 1], ran  # one job each, at the same time
