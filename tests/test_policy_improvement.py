"""drarl_sumo.experiments.policy_improvement without SUMO: the evaluations are faked, the
bookkeeping is real (folders, caching, resuming, incomplete suites, the tables and figures)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from drarl_sumo.errors import ConfigError
from drarl_sumo.experiments import policy_improvement as pi


def _suite(folder: Path, n: int, accepted: int) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "generate.json").write_text(json.dumps({"n": n, "accepted": accepted}))
    (folder / "labels.jsonl").write_text("")
    return folder


def _rates(pass_rate: float) -> dict[str, Any]:
    return {
        "pass_rate": pass_rate,
        "collision_rate": 1 - pass_rate,
        "stuck_rate": 0.0,
        "timeout_rate": 0.0,
        "mean_reward": 5 * pass_rate,
        "mean_pass_time_s": 12.0,
    }


@pytest.fixture
def fakes(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, str]]:
    """Fake closed-loop evaluations; returns the log of calls ``(kind, what)``."""
    calls: list[tuple[str, str]] = []

    def suite(policy: str, folder: Path, progress: bool = True) -> dict[str, Any]:
        calls.append(("suite", Path(folder).name))
        return _rates(0.5)

    def traffic(policy: Any, net: str, episodes: int, seed: int, **_: Any) -> dict[str, Any]:
        calls.append(("traffic", net))
        return _rates(0.99)

    class _Policy:
        env_overrides: dict[str, Any] = {}  # noqa: RUF012

    import drarl_sumo.rl.evaluate as ev
    import drarl_sumo.rl.policy as pol
    import drarl_sumo.scenarios.generate as gen

    monkeypatch.setattr(gen, "evaluate_suite", suite)
    monkeypatch.setattr(ev, "evaluate_policy", traffic)
    monkeypatch.setattr(pol, "load_policy", lambda spec, net=None: _Policy())
    return calls


def test_evaluate_makes_its_folder_caches_each_part_and_waits_for_incomplete_suites(
    tmp_path: Path, fakes: list[tuple[str, str]]
) -> None:
    data = tmp_path / "data"
    _suite(data / "pedestrian_rush", 100, 100)
    _suite(data / "pedestrian_rush_mild", 100, 40)  # still being generated
    cfg = pi.ExperimentConfig(out=str(tmp_path / "out"), families=("pedestrian_rush",), datasets=str(data))
    folder = tmp_path / "out" / "pedestrian_rush" / "original"  # does not exist yet
    first = pi.evaluate(cfg, "pedestrian_rush", "original", folder, progress=False)
    assert set(first) == {"suite", "traffic"}  # unseen missing, mild incomplete: left for later
    assert json.loads((folder / "evaluation.json").read_text()).keys() == first.keys()
    _suite(data / "pedestrian_rush_mild", 100, 100)
    _suite(data / "pedestrian_rush_seed2", 100, 100)
    calls_before = len(fakes)
    second = pi.evaluate(cfg, "pedestrian_rush", "original", folder, progress=False)
    assert set(second) == {"suite", "unseen", "mild", "traffic"}
    # only the two new parts ran
    assert fakes[calls_before:] == [("suite", "pedestrian_rush_seed2"), ("suite", "pedestrian_rush_mild")]


def test_a_missing_training_suite_names_the_command_that_makes_it(tmp_path: Path) -> None:
    cfg = pi.ExperimentConfig(out=str(tmp_path), families=("cut_in",), datasets=str(tmp_path / "none"))
    with pytest.raises(ConfigError, match="drarl generate cut_in --n 100 --seed 1"):
        pi.check_datasets(cfg, only=("suite",))


def test_unknown_families_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="casual"):
        pi.ExperimentConfig(out=str(tmp_path), families=("casual",))


def test_the_runs_are_table_methods_per_seed_then_the_fixed_moments(tmp_path: Path) -> None:
    cfg = pi.ExperimentConfig(out=str(tmp_path), families=("cut_in",), seeds=2)
    runs = cfg.runs()
    assert runs[:6] == [
        ("cut_in", "sac-replay", 0),
        ("cut_in", "random-reason", 0),
        ("cut_in", "drarl", 0),
        ("cut_in", "sac-replay", 1),
        ("cut_in", "random-reason", 1),
        ("cut_in", "drarl", 1),
    ]
    assert runs[6:] == [("cut_in", f"frarl:{s:g}", 0) for s in (0, 1, 2, 3)]
    later = pi.ExperimentConfig(out=str(tmp_path), families=("cut_in",), seeds=2, first_seed=101).runs()
    assert [r[2] for r in later] == [101] * 3 + [102] * 3 + [101] * 4
    with pytest.raises(ConfigError, match="first_seed"):
        pi.ExperimentConfig(out=str(tmp_path), first_seed=-1)


def test_only_trains_the_named_runs_and_the_report_still_sees_all(tmp_path: Path) -> None:
    cfg = pi.ExperimentConfig(
        out=str(tmp_path), families=("cut_in",), seeds=2, first_seed=101, only=("drarl:102", "frarl:1:101")
    )
    assert cfg.runs() == [("cut_in", "drarl", 102), ("cut_in", "frarl:1", 101)]
    assert len(cfg.all_runs()) == 10
    with pytest.raises(ConfigError, match="drarl:7: not a run"):
        pi.ExperimentConfig(out=str(tmp_path), families=("cut_in",), only=("drarl:7",))


def test_no_train_reports_what_is_finished_and_starts_nothing(tmp_path: Path, monkeypatch) -> None:
    import drarl_sumo.rl.retrain as rt

    def refuse(*args, **kwargs):
        raise AssertionError("--no-train must not train")

    monkeypatch.setattr(rt, "retrain", refuse)
    monkeypatch.setattr(rt, "load_cases", refuse)
    monkeypatch.setattr(pi, "check_datasets", lambda cfg, only=(): None)
    monkeypatch.setattr(pi, "training_cases", lambda cfg, fam: ["a.mcap"])
    monkeypatch.setattr(pi, "reasons_file", lambda cfg, fam, files, progress: tmp_path / "r.jsonl")
    evaluated: list[str] = []

    def evaluate(cfg, fam, policy, folder, progress):
        evaluated.append(policy)
        return {}

    monkeypatch.setattr(pi, "evaluate", evaluate)
    cfg = pi.ExperimentConfig(out=str(tmp_path), families=("cut_in",), seeds=1, train=False)
    done = pi._run_dir(cfg, "cut_in", "drarl", 0)
    done.mkdir(parents=True)
    (done / "DONE").write_text("{}")
    pi.run_all(cfg, progress=False, log=lambda _: None)
    assert evaluated == ["original", str(done)]  # the finished run is evaluated, no other
    assert (tmp_path / "table3.md").is_file()


def test_the_report_tables_finished_runs_with_mean_and_sd(tmp_path: Path) -> None:
    cfg = pi.ExperimentConfig(out=str(tmp_path), families=("pedestrian_rush",), seeds=2)
    full = {"suite": _rates(0.8), "unseen": _rates(0.7), "mild": _rates(1.0), "traffic": _rates(0.99)}
    for seed, p in ((0, 0.8), (1, 0.9)):
        folder = tmp_path / "pedestrian_rush" / "drarl" / f"seed{seed}"
        folder.mkdir(parents=True)
        (folder / "evaluation.json").write_text(json.dumps({**full, "suite": _rates(p)}))
    half = tmp_path / "pedestrian_rush" / "sac-replay" / "seed0"
    half.mkdir(parents=True)
    (half / "evaluation.json").write_text(json.dumps({"suite": _rates(0.5)}))  # unfinished: left out
    results = pi.write_report(cfg)
    rows = results["pedestrian_rush"]["methods"]
    assert set(rows) == {"drarl"}
    assert len(rows["drarl"]) == 2
    table = (tmp_path / "table3.md").read_text()
    assert "| drarl | 2 | 85 ± 7% |" in table
    assert "82% / 0%" in table  # the paper's row beside it
    assert (tmp_path / "frarl.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((tmp_path / "results.json").read_text()) == json.loads(json.dumps(results))


def _finished_run(root: Path, family: str, method: str, seed: int, suite_pass: float) -> Path:
    folder = root / family / method.replace(":", "_") / f"seed{seed}"
    folder.mkdir(parents=True)
    full = {"suite": _rates(suite_pass), "unseen": _rates(0.7), "mild": _rates(1.0), "traffic": _rates(0.99)}
    (folder / "evaluation.json").write_text(json.dumps(full))
    for name in ("policy.pt", "config.json", "metrics.jsonl", "learning_curve.png"):
        (folder / name).write_text(f"{name} of seed {seed}")
    return folder


def test_the_median_drarl_seed_is_shipped_with_its_command(tmp_path: Path) -> None:
    cfg = pi.ExperimentConfig(out=str(tmp_path / "exp"), families=("cut_in",), seeds=3, first_seed=101)
    for seed, p in ((101, 0.9), (102, 0.6), (103, 0.8)):
        _finished_run(tmp_path / "exp", "cut_in", "drarl", seed, p)
    assert pi.median_seed(pi.collect(cfg), "cut_in") == "103"
    assert pi.median_seed(pi.collect(cfg), "pedestrian_rush") is None
    shipped = pi.ship_policies(cfg, tmp_path / "assets")
    assert shipped == {"cut_in": "103"}
    folder = tmp_path / "assets" / "cut_in"
    assert (folder / "policy.pt").read_text() == "policy.pt of seed 103"
    assert json.loads((folder / "evaluation.json").read_text())["suite"]["pass_rate"] == 0.8
    command = (folder / "COMMAND.md").read_text()
    assert "--first-seed 101" in command
    assert "seed 103" in command
    assert sorted(p.name for p in folder.iterdir()) == sorted([*pi.SHIPPED_FILES, "COMMAND.md"])
    # its normal traffic: 99 % pass and 1 % collision: within the targets; mild 100 %
    assert "suite pass 80.0 % / collision 20.0 %" in command
    assert "meets the over-conservativeness and safety targets" in command


def test_a_shipped_policy_that_loses_normal_driving_says_it_is_not_for_the_road(tmp_path: Path) -> None:
    cfg = pi.ExperimentConfig(out=str(tmp_path / "exp"), families=("cut_in",), seeds=1, first_seed=101)
    folder = _finished_run(tmp_path / "exp", "cut_in", "drarl", 101, 0.6)
    evaluation = json.loads((folder / "evaluation.json").read_text())
    evaluation["traffic"] = _rates(0.96)  # 4 % collisions in normal traffic
    (folder / "evaluation.json").write_text(json.dumps(evaluation))
    pi.ship_policies(cfg, tmp_path / "assets")
    command = (tmp_path / "assets" / "cut_in" / "COMMAND.md").read_text()
    assert "**Not for the road**" in command
    assert "normal-traffic pass at least 98 % (measured 96.0 %)" in command
    assert "normal-traffic collision at most 1 % (measured 4.0 %)" in command
    assert "mild" not in command.split("**Not for the road**")[1]  # mild 100 %: not named
    assert pi.road_misses({"mild_pass": 0.97, "traffic_pass": 0.99}) == [
        "normal-traffic collision at most 1 % (measured -)"
    ]


def test_the_frarl_points_are_those_of_the_first_seed(tmp_path: Path) -> None:
    cfg = pi.ExperimentConfig(out=str(tmp_path), families=("cut_in",), seeds=1, first_seed=101)
    for moment, p in ((0, 0.5), (2, 0.7)):
        _finished_run(tmp_path, "cut_in", f"frarl:{moment}", 101, p)
    _finished_run(tmp_path, "cut_in", "frarl:1", 7, 0.1)  # not a run of this experiment
    xs, reward, passed = pi.frarl_points(cfg, pi.collect(cfg), "cut_in")
    assert xs == [0.0, 2.0]
    assert passed == [0.5, 0.7]
    assert reward == [2.5, 3.5]


def test_the_command_passes_its_retrain_settings_and_case_count_to_every_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`reproduce policy-improvement --set KEY=VALUE --train-cases N` (a tuning run is the same
    command with other settings); a bad --set exits 2 with one line, before anything runs."""
    from drarl_sumo.cli import main as drarl

    seen: list[pi.ExperimentConfig] = []
    monkeypatch.setattr(pi, "run_all", lambda cfg, progress=True: seen.append(cfg))
    base = ["reproduce", "policy-improvement", "--families", "pedestrian_rush", "--out", str(tmp_path)]
    assert drarl([*base, "--set", "n_step=1", "--set", "anchor_l2=0", "--train-cases", "3", "--quiet"]) == 0
    assert seen[0].retrain == {"n_step": 1, "anchor_l2": 0}
    assert seen[0].train_cases == 3
    assert drarl([*base, "--set", "warp=9"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "--set warp: not a retrain setting" in err
    assert drarl([*base, "--set", "n_step=0"]) == 2
    assert "n_step must be an integer >= 1" in capsys.readouterr().err
    assert len(seen) == 1
