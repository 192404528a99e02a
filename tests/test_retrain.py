"""drarl_sumo.rl.retrain and ``drarl retrain``: bad inputs (no SUMO), a smoke run of a few hundred
frames and its resume (one spawned child, :func:`sumo_isolation.run_isolated`)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest
import torch
from sumo_isolation import run_isolated_within

from drarl_sumo.cli import main as drarl
from drarl_sumo.mcap_io import read_case
from drarl_sumo.reasons import ObjectReason, ReasonRecord
from drarl_sumo.rl.retrain import RetrainConfig, load_cases, switch_of

SAMPLES = Path(__file__).resolve().parent.parent / "scenarios" / "samples"
CUT_IN = SAMPLES / "cut_in" / "cases" / "case-982ac81863b31ccb.mcap"
RUSH = SAMPLES / "pedestrian_rush" / "cases" / "case-c945f616acab46f9.mcap"


def _reason_line(case_file: Path, obj_id: str | None, b_time: float | None = None) -> str:
    case = read_case(case_file)
    d = case.disengagement_time
    objects = ()
    if obj_id is not None:
        kind = case.objects.kinds[case.objects.index_of(obj_id)] if obj_id in case.objects.ids else "vehicle"
        objects = (
            ObjectReason(id=obj_id, kind=kind, b_time=b_time or d, d_time=d, min_e=0.0, distance_m=5.0),
        )
    rec = ReasonRecord(
        case_id=case.case_id,
        file=str(case_file),
        verdict="policy_failure" if objects else "casual",
        d_time=d,
        objects=objects,
    )
    return json.dumps(rec.to_json())


@pytest.fixture
def reasons(tmp_path: Path) -> Path:
    """The cut-in sample's ground-truth reason as a `drarl reason --json` file."""
    label = json.loads((SAMPLES / "cut_in" / "labels.jsonl").read_text().splitlines()[0])
    obj = label["reason_objects"][0]
    path = tmp_path / "reasons.jsonl"
    path.write_text(_reason_line(CUT_IN, obj["id"], obj["onset_time"]) + "\n")
    return path


# --- methods and bad inputs (no SUMO) -------------------------------------------------------------


def test_each_method_has_its_switch() -> None:
    assert switch_of("drarl") == "b|d"
    assert switch_of("sac-replay") == "never"
    assert switch_of("random-reason") == "random"
    assert switch_of("frarl:1.5") == "fixed:1.5"


def test_set_reads_json_values_into_retrain_settings() -> None:
    from drarl_sumo.cli_retrain import settings

    got = settings(["residual_l2=1.5", 'env={"appearance_radius_m": null}', "offline_frames=0"])
    assert got == {"residual_l2": 1.5, "env": {"appearance_radius_m": None}, "offline_frames": 0}
    assert RetrainConfig(method="drarl", **got).residual_l2 == 1.5


def _cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    code = drarl(["retrain", *args])
    err = capsys.readouterr().err.strip()
    return code, err


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--method", "drarl-ish"], "unknown --method"),
        (["--method", "frarl:soon"], "fixed"),
        (["--method", "drarl", "--cases", "nowhere.mcap"], "no such file"),
        (["--method", "drarl", "--set", "residual_l2"], "expected KEY=VALUE"),
        (["--method", "drarl", "--set", "warp=9"], "--set warp: not a retrain setting"),
        (["--method", "drarl", "--set", "seed=3"], "--set seed: not a retrain setting"),
        (["--method", "drarl", "--set", "residual_l2=-"], "residual_l2"),
        (["--method", "drarl", "--set", "explore_drift=[-0.3, 0]"], "explore_drift must be two numbers"),
        (["--method", "drarl", "--set", "explore_drift_rho=1"], "explore_drift_rho must be in [0, 1)"),
        (["--method", "drarl", "--set", "n_step=0"], "n_step must be an integer >= 1"),
        (["--method", "drarl", "--set", "explore_scale=0"], "explore_scale must be > 0"),
        (["--method", "drarl", "--set", "anchor_l2=-1"], "anchor_l2 must be a number >= 0"),
        (["--method", "drarl", "--set", "n_step=2.5"], "n_step must be an integer >= 1"),
    ],
)
def test_cli_bad_method_or_cases_exit_2_with_one_line(
    extra: list[str], expected: str, tmp_path: Path, reasons: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["--cases", str(CUT_IN), "--reasons", str(reasons), "--out", str(tmp_path / "o"), *extra]
    code, err = _cli(args, capsys)
    assert code == 2
    assert len(err.splitlines()) == 1
    assert expected in err


def test_cli_refuses_a_reasons_file_for_other_cases(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    other = tmp_path / "other.jsonl"
    label = json.loads((SAMPLES / "pedestrian_rush" / "labels.jsonl").read_text().splitlines()[0])
    truth = label["reason_objects"][0]
    other.write_text(_reason_line(RUSH, truth["id"], truth["onset_time"]) + "\n")
    code, err = _cli(
        ["--cases", str(CUT_IN), "--reasons", str(other), "--method", "drarl", "--out", str(tmp_path)], capsys
    )
    assert code == 2
    assert "holds none of the given cases" in err


def test_cli_refuses_an_unknown_object_id(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.jsonl"
    bad.write_text(_reason_line(CUT_IN, "bg_nobody", 50.0) + "\n")
    code, err = _cli(
        ["--cases", str(CUT_IN), "--reasons", str(bad), "--method", "drarl", "--out", str(tmp_path)], capsys
    )
    assert code == 2
    assert "'bg_nobody' is not in the case" in err


def test_cli_refuses_cases_of_two_nets(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _cli(
        ["--cases", str(CUT_IN), str(RUSH), "--method", "sac-replay", "--out", str(tmp_path)], capsys
    )
    assert code == 2
    assert "2 nets" in err


def test_cli_refuses_an_unreadable_case(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    code, err = _cli(["--cases", str(junk), "--method", "sac-replay", "--out", str(tmp_path / "o")], capsys)
    assert code == 2
    assert "junk.mcap" in err


def test_cli_refuses_a_policy_of_another_net(
    tmp_path: Path, reasons: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from drarl_sumo.rl.policy import original_policy_path

    policy = str(original_policy_path("intersection"))
    args = ["--cases", str(CUT_IN), "--reasons", str(reasons), "--method", "drarl", "--policy", policy]
    code, err = _cli([*args, "--out", str(tmp_path / "o")], capsys)
    assert code == 2
    assert "trained on net 'intersection'" in err


def test_cli_refuses_a_policy_without_its_sac_state(
    tmp_path: Path, reasons: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from drarl_sumo.rl.policy import original_policy_path

    payload = torch.load(original_policy_path("two_lane_road"), weights_only=True)
    payload.pop("sac", None)
    torch.save(payload, tmp_path / "actor_only.pt")
    args = ["--cases", str(CUT_IN), "--reasons", str(reasons), "--method", "drarl"]
    code, err = _cli(
        [*args, "--policy", str(tmp_path / "actor_only.pt"), "--out", str(tmp_path / "o")], capsys
    )
    assert code == 2
    assert "no SAC state" in err


def test_drarl_skips_casual_cases_and_refuses_when_all_are(tmp_path: Path) -> None:
    casual = tmp_path / "casual.jsonl"
    casual.write_text(_reason_line(CUT_IN, None) + "\n")
    from drarl_sumo.errors import ConfigError

    with pytest.raises(ConfigError, match="reasoned casual"):
        load_cases([str(CUT_IN)], "drarl", str(casual))
    # the baselines use every case, casual or not
    assert len(load_cases([str(CUT_IN)], "random-reason", str(casual)).training) == 1


# --- a smoke run (SUMO, one child) ------------------------------------------------------------------


def _smoke(out: str, reasons: str) -> dict[str, Any]:
    """200 frames of drarl on the cut-in sample, then a resume to 300."""
    from dataclasses import replace

    from drarl_sumo.rl.policy import load_policy
    from drarl_sumo.rl.retrain import retrain

    cases = load_cases([str(CUT_IN)], "drarl", reasons)
    cfg = RetrainConfig(
        method="drarl",
        frames=200,
        seed=0,
        out=out,
        offline_frames=100,
        batch_size=32,
        inline_env=True,  # no worker start-up: SUMO runs in this child
        utd=0.1,  # 30 updates in all: an update costs ~0.1 s on a busy machine
        n_step=3,  # the n-step targets, mixed with the offline transitions, through a resume
        anchor_l2=1.0,  # and the actor's anchor on those offline rows
        metrics_every=100,
        checkpoint_every=100,
    )
    retrain(cfg, cases, progress=False)
    shutil.copytree(out, out + "-first")
    retrain(replace(cfg, frames=300), cases, resume=True, progress=False)
    policy = load_policy(out, "two_lane_road")
    # critics for an actor that has none: the actor comes out unchanged, with the whole SAC state
    from drarl_sumo.rl.policy import original_policy_path
    from drarl_sumo.rl.sac import fit_critics

    fitted = fit_critics(
        "original", "two_lane_road", frames=50, updates=5, seed=0, out=Path(out + "-critics")
    )
    a = torch.load(fitted, weights_only=True)
    b = torch.load(original_policy_path("two_lane_road"), weights_only=True)
    same_actor = all(torch.equal(a["actor"][k], b["actor"][k]) for k in b["actor"])
    return {
        "meta": policy.meta,
        "has_sac": policy.sac_state is not None,
        "critics_same_actor": same_actor,
        "critics_keys": sorted(a["sac"]),
        "critics_meta": json.loads(a["meta"])["critics"],
    }


@pytest.fixture(scope="module")
def smoke(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = tmp_path_factory.mktemp("retrain")
    label = json.loads((SAMPLES / "cut_in" / "labels.jsonl").read_text().splitlines()[0])
    obj = label["reason_objects"][0]
    reasons = root / "reasons.jsonl"
    reasons.write_text(_reason_line(CUT_IN, obj["id"], obj["onset_time"]) + "\n")
    out = root / "run"
    result = run_isolated_within(300.0, _smoke, str(out), str(reasons))  # it trains: on a busy machine 2 min
    return {"out": out, "first": Path(str(out) + "-first"), **result}


@pytest.mark.sumo
def test_a_retrain_writes_a_loadable_policy_config_metrics_and_curve(smoke: dict[str, Any]) -> None:
    out = smoke["out"]
    assert smoke["has_sac"]
    assert smoke["meta"]["frames"] == 300
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["method"] == "drarl"
    assert cfg["switch"] == "b|d"
    assert cfg["seed"] == 0
    assert [c["case_id"] for c in cfg["cases"]] == ["case-982ac81863b31ccb"]
    assert cfg["cases"][0]["reason"]["objects"][0]["id"] == "bg_veh24"
    assert cfg["offline_fraction"] > 0  # the forgetting guard is on and its share recorded
    assert cfg["n_step"] == cfg["sac"]["n_step"] == 3
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["frames"] for r in rows] == [100, 200, 300]
    assert (out / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "offline" / "DONE").is_file()


@pytest.mark.sumo
def test_fit_critics_keeps_the_actor_and_adds_the_sac_state(smoke: dict[str, Any]) -> None:
    assert smoke["critics_same_actor"]
    assert "log_alpha" in smoke["critics_keys"]
    assert any(k.startswith("target_qvalue_network_params") for k in smoke["critics_keys"])
    assert smoke["critics_meta"]["frames"] == 50
    assert smoke["critics_meta"]["updates"] == 5


@pytest.mark.sumo
def test_a_retrain_resumes_where_it_stopped(smoke: dict[str, Any]) -> None:
    first = torch.load(smoke["first"] / "ckpt.pt", weights_only=True)["counters"]
    last = torch.load(smoke["out"] / "ckpt.pt", weights_only=True)["counters"]
    assert first["frames"] == 200
    assert last["frames"] == 300
    assert last["updates"] > first["updates"]


@pytest.mark.sumo
def test_evaluate_policy_loads_a_retrained_policy(smoke: dict[str, Any]) -> None:
    """The folder is what `drarl evaluate-policy --policy DIR` loads (loading starts no SUMO)."""
    from drarl_sumo.rl.policy import load_policy

    policy = load_policy(smoke["out"], "two_lane_road")
    assert policy.meta["frames"] == 300
    assert policy.sac_state is not None
