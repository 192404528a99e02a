"""drarl_sumo.rl: SAC pretraining (main, checkpoints, resume), policies, evaluation, the prior, the CLI.

One tiny training run (400 frames, then resumed to 600, then a 2-episode evaluation) happens in a
spawned child (:func:`sumo_isolation.run_isolated`) and is shared by the tests of this module:
training is the expensive part and a long run may be using the CPU. The tests read what the run
left on disk; nothing here starts SUMO in the pytest process.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from sumo_isolation import run_isolated

from drarl_sumo.cli import main as drarl
from drarl_sumo.envs.common import (
    EGO_FEATURES,
    OBJECT_FEATURES,
    OUTCOMES,
    ActionConfig,
    EgoView,
    ObservationConfig,
    build_observation,
    observation_size,
)
from drarl_sumo.errors import ConfigError
from drarl_sumo.history import HistoryReader
from drarl_sumo.rl import sac
from drarl_sumo.rl.policy import load_policy
from drarl_sumo.rl.prior import IDMPrior
from drarl_sumo.rl.sac import SACConfig

NET = "intersection"
TIME_LIMIT_S = 15.0
EVAL_SEED = 5
RATE_KEYS = ("pass_rate", "collision_rate", "stuck_rate", "timeout_rate")


def _config(out: Path | str, **changes: Any) -> SACConfig:
    """The tiny training configuration of these tests."""
    cfg = SACConfig(
        net=NET,
        frames=400,
        seed=0,
        out=str(out),
        frames_per_batch=100,
        init_random_frames=200,
        batch_size=32,
        buffer_size=1_000,
        hidden=(32, 32),
        metrics_every=200,
        checkpoint_every=200,
        critic_prefit_updates=20,
        utd=1.0,
        env_overrides={"time_limit_s": TIME_LIMIT_S},
    )
    return replace(cfg, **changes)


def _train_resume_evaluate(out: str) -> dict[str, Any]:
    """Train 400 frames, keep a copy of that run, resume to 600 frames, evaluate 2 episodes."""
    from drarl_sumo.rl.evaluate import evaluate_policy
    from drarl_sumo.rl.sac import main

    cfg = _config(out)
    main(cfg, progress=False)
    shutil.copytree(out, out + "-first")
    main(replace(cfg, frames=600), resume=True, progress=False)
    policy = load_policy(out, NET)
    return evaluate_policy(policy, NET, 2, EVAL_SEED, env_overrides=policy.env_overrides)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """``{"out", "first", "eval"}``: the resumed run folder, its state after 400 frames, the evaluation."""
    out = tmp_path_factory.mktemp("sac") / "run"
    evaluation = run_isolated(_train_resume_evaluate, str(out))
    return {"out": out, "first": Path(str(out) + "-first"), "eval": evaluation}


def _counters(out: Path) -> dict[str, Any]:
    return torch.load(out / "ckpt.pt", weights_only=True)["counters"]


def _metrics(out: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.strip()]


# --- configuration (no SUMO) ---------------------------------------------------------------------------


def test_config_json_round_trip() -> None:
    cfg = _config("somewhere")
    data = json.loads(json.dumps(cfg.to_json()))
    assert data["hidden"] == [32, 32]
    assert SACConfig.from_json(data) == cfg


@pytest.mark.parametrize(
    "bad",
    [
        {"frames": 0},
        {"batch_size": -1},
        {"num_envs": 3},  # frames_per_batch 100 is not a multiple of 3
        {"utd": 0.0},
        {"init_random_frames": -1},
    ],
)
def test_config_rejects_bad_values(bad: dict[str, Any]) -> None:
    with pytest.raises(ConfigError):
        _config("x", **bad)


def test_config_from_json_reads_the_shipped_configs_and_refuses_a_retired_behaviour() -> None:
    """The shipped config.json files carry options that were dropped; their one value maps."""
    for net in ("intersection", "two_lane_road"):
        data = json.loads((sac_assets() / net / "config.json").read_text())
        assert SACConfig.from_json(data).net == net
    data = json.loads((sac_assets() / "intersection" / "config.json").read_text())
    for key, value in (("actor", "mlp"), ("warmup_policy", "random"), ("bc_updates", 100)):
        with pytest.raises(ConfigError, match=key):
            SACConfig.from_json({**data, key: value})


def sac_assets() -> Path:
    from drarl_sumo.rl.policy import ASSETS_DIR

    return ASSETS_DIR / "original"


def test_config_from_json_rejects_unknown_fields_by_name() -> None:
    with pytest.raises(ConfigError, match="learning_rate"):
        SACConfig.from_json({**_config("x").to_json(), "learning_rate": 1e-3})


# --- the training run ------------------------------------------------------------------------------------


@pytest.mark.sumo
def test_main_writes_config_metrics_curve_checkpoint_buffer_policy_and_history(run: dict[str, Any]) -> None:
    first = run["first"]
    assert json.loads((first / "config.json").read_text()) == _config(run["out"]).to_json()
    for name in ("metrics.jsonl", "ckpt.pt", "policy.pt"):
        assert (first / name).is_file(), name
    assert (first / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the checkpoint names its buffer; no other buffer is left beside it
    buffer = torch.load(first / "ckpt.pt", weights_only=True)["buffer"]
    assert buffer == "buffer-000000400"
    assert [p.name for p in first.glob("buffer*")] == [buffer]
    assert any((first / buffer).iterdir())
    # the policy carries the whole SAC state (what fine-tuning starts from)
    sac_state = torch.load(first / "policy.pt", weights_only=True)["sac"]
    assert "log_alpha" in sac_state
    assert any(k.startswith("qvalue_network_params") for k in sac_state)
    assert any(k.startswith("target_qvalue_network_params") for k in sac_state)
    assert len(HistoryReader(first / "history")) > 0
    counters = _counters(first)
    assert counters["frames"] == 400
    # updates start once init_random_frames are in the buffer: utd (1) per frame after that
    assert counters["updates"] == 400 - 200


@pytest.mark.sumo
def test_metrics_rows_hold_frames_reward_rates_losses_alpha_and_speed(run: dict[str, Any]) -> None:
    rows = _metrics(run["out"])
    assert rows
    for row in rows:
        assert row["net"] == NET
        assert row["frames"] in (200, 400, 600)
        assert row["updates"] == max(0, row["frames"] - 200)
        assert row["episodes"] > 0  # 15 s episodes are at most 50 frames
        assert math.isfinite(row["episode_reward"])
        assert all(0.0 <= row[k] <= 1.0 for k in RATE_KEYS)
        assert sum(row[k] for k in RATE_KEYS) == pytest.approx(1.0)
        assert 0.0 < row["alpha"] < 10.0
        assert row["frames_per_s"] > 0.0
        if row["updates"] > 0:
            assert all(math.isfinite(row[k]) for k in ("loss_actor", "loss_qvalue", "loss_alpha"))
    assert [r["frames"] for r in rows] == sorted({r["frames"] for r in rows})


@pytest.mark.sumo
def test_a_metrics_row_every_metrics_every_frames_warm_up_included(run: dict[str, Any]) -> None:
    assert [r["frames"] for r in _metrics(run["out"])] == [200, 400, 600]


@pytest.mark.sumo
def test_resume_continues_the_counters_buffer_metrics_and_history(run: dict[str, Any]) -> None:
    out, first = run["out"], run["first"]
    before, after = _counters(first), _counters(out)
    assert after["frames"] == 600
    assert after["updates"] == 600 - 200
    assert after["episodes"] > before["episodes"]
    assert after["wall_s"] > before["wall_s"]
    rb = sac.make_replay_buffer(_config(out))
    rb.loads(out / "buffer-000000600")
    assert len(rb) == 600
    # metrics are appended, not rewritten
    rows_before, rows_after = _metrics(first), _metrics(out)
    assert rows_after[: len(rows_before)] == rows_before
    assert rows_after[-1]["frames"] == 600
    assert json.loads((out / "config.json").read_text())["frames"] == 600
    # the history goes on numbering episodes after the ones already written
    numbers_before = [e["episode"] for e in HistoryReader(first / "history").index]
    numbers_after = [e["episode"] for e in HistoryReader(out / "history").index]
    assert numbers_after[: len(numbers_before)] == numbers_before
    assert numbers_after == list(range(len(numbers_after)))
    policy = load_policy(out)
    assert policy.meta["frames"] == 600


@pytest.mark.sumo
def test_history_holds_every_finished_training_episode(run: dict[str, Any]) -> None:
    out = run["out"]
    reader = HistoryReader(out / "history")
    assert len(reader) == _counters(out)["episodes"]
    max_frames = 1 + 3 * round(TIME_LIMIT_S / 0.3)  # reset frame + 3 SUMO steps per decision
    for entry in reader.index:
        assert entry["net"] == NET
        assert entry["outcome"] in OUTCOMES
        assert 1 < entry["frames"] <= max_frames
        if entry["outcome"] == "timeout":
            assert entry["frames"] == max_frames


def _copy_run(run_dir: Path, dest: Path) -> Path:
    """``config.json`` (pointing at ``dest``) and ``ckpt.pt`` of a run: enough for the resume checks."""
    dest.mkdir()
    shutil.copy(run_dir / "ckpt.pt", dest / "ckpt.pt")
    saved = json.loads((run_dir / "config.json").read_text())
    (dest / "config.json").write_text(json.dumps({**saved, "out": str(dest)}))
    return dest


class _TrainingStartedError(Exception):
    """main() got past its output-folder checks."""


@pytest.fixture
def no_training(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make main() stop where it would start building the learner (and SUMO)."""

    def stop(cfg: SACConfig, factory: Any = None) -> None:
        raise _TrainingStartedError(cfg.out)

    monkeypatch.setattr(sac, "build_learner", stop)


@pytest.mark.usefixtures("no_training")
@pytest.mark.sumo
def test_resume_refuses_a_changed_config(run: dict[str, Any], tmp_path: Path) -> None:
    dest = _copy_run(run["out"], tmp_path / "run")
    # control: the same config with a bigger frame budget is accepted
    with pytest.raises(_TrainingStartedError):
        sac.main(_config(dest, frames=800), resume=True, progress=False)
    for change in ({"lr": 1e-3}, {"hidden": (64, 64)}, {"env_overrides": {"time_limit_s": 30.0}}):
        with pytest.raises(ConfigError, match="differs"):
            sac.main(_config(dest, frames=800, **change), resume=True, progress=False)
    assert json.loads((dest / "config.json").read_text())["frames"] == 800  # the accepted resume's


@pytest.mark.usefixtures("no_training")
@pytest.mark.sumo
def test_main_without_resume_refuses_an_existing_run(run: dict[str, Any], tmp_path: Path) -> None:
    dest = _copy_run(run["out"], tmp_path / "run")
    saved = (dest / "config.json").read_text()
    with pytest.raises(ConfigError, match="--resume"):
        sac.main(_config(dest, frames=600), progress=False)
    assert (dest / "config.json").read_text() == saved  # nothing overwritten


@pytest.mark.usefixtures("no_training")
def test_resume_without_a_checkpoint_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no checkpoint"):
        sac.main(_config(tmp_path / "empty"), resume=True, progress=False)


# --- policy -----------------------------------------------------------------------------------------------


@pytest.mark.sumo
def test_loaded_policy_acts_deterministically_in_range(run: dict[str, Any]) -> None:
    policy = load_policy(run["out"], NET)
    assert policy.meta["obs_dim"] == observation_size(ObservationConfig())
    assert policy.env_overrides == {"time_limit_s": TIME_LIMIT_S}
    rng = np.random.default_rng(0)
    batch = rng.uniform(-10.0, 10.0, (16, policy.meta["obs_dim"])).astype(np.float32)
    a = policy(batch[0])
    assert a.shape == (2,)
    np.testing.assert_array_equal(policy(batch[0]), a)  # deterministic: the mean action
    actions = policy(batch)
    assert actions.shape == (16, 2)
    assert np.all(np.abs(actions) <= 1.0)
    np.testing.assert_allclose(actions[0], a, atol=1e-5)  # a batch row acts like a single call (float32)
    np.testing.assert_array_equal(load_policy(run["out"] / "policy.pt")(batch), actions)
    assert len({tuple(np.round(x, 5)) for x in actions}) > 1  # it reads its input


@pytest.mark.sumo
@pytest.mark.sumo
def test_load_policy_refuses_a_missing_file_and_another_net(run: dict[str, Any], tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no policy file"):
        load_policy(tmp_path / "nowhere")
    with pytest.raises(ConfigError, match="two_lane_road"):
        load_policy(run["out"], "two_lane_road")


# --- evaluation -----------------------------------------------------------------------------------------


@pytest.mark.sumo
def test_evaluate_policy_summarises_the_episodes(run: dict[str, Any]) -> None:
    result = run["eval"]
    assert result["episodes"] == 2
    assert (result["net"], result["seed"]) == (NET, EVAL_SEED)
    assert all(0.0 <= result[k] <= 1.0 for k in RATE_KEYS)
    assert sum(result[k] for k in RATE_KEYS) == pytest.approx(1.0)
    assert all(result[k] * 2 in (0.0, 1.0, 2.0) for k in RATE_KEYS)  # whole episodes
    assert math.isfinite(result["mean_reward"])
    assert 0.0 <= result["mean_progress"] <= 1.0
    assert sum(r["episodes"] for r in result["per_route"].values()) == 2


@pytest.mark.sumo
def test_cli_evaluate_policy_prints_one_json_object(run: dict[str, Any]) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "drarl_sumo.cli",
            "evaluate-policy",
            "--policy",
            str(run["out"]),
            "--net",
            NET,
            "--episodes",
            "2",
            "--seed",
            str(EVAL_SEED),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    result, end = json.JSONDecoder().raw_decode(proc.stdout.strip())
    assert proc.stdout.strip()[end:] == ""  # ONE object and nothing else
    assert {"pass_rate", "collision_rate", "stuck_rate", "mean_reward", "episodes"} <= set(result)
    assert result["episodes"] == 2
    # the same policy, seed and overrides as the evaluation in the training child: the same episodes
    expected = run["eval"]
    for key in RATE_KEYS:
        assert result[key] == expected[key], key
    assert result["mean_reward"] == pytest.approx(expected["mean_reward"], rel=1e-4)


def test_cli_evaluate_policy_with_a_missing_policy_exits_2_with_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    code = drarl(["evaluate-policy", "--policy", "nowhere", "--net", NET, "--episodes", "2"])
    out, err = capsys.readouterr()
    assert code == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, lines
    assert "nowhere" in lines[0]
    assert "Traceback" not in err


# --- the IDM prior ---------------------------------------------------------------------------------------


def _observation(
    speed_mps: float, objects: list[tuple[str, float, float, float]], d: float = 0.0
) -> np.ndarray:
    """An observation of an ego heading east at ``speed_mps``, objects ``(kind, x, y, vx)`` around it."""
    ego = EgoView(
        x=0.0,
        y=0.0,
        yaw=0.0,
        vx=speed_mps,
        vy=0.0,
        v_s=speed_mps,
        v_d=0.0,
        d=d,
        s=20.0,
        route_length_m=200.0,
        next_junction_m=None,
        route_turn=0.0,
        prev_action=(0.0, 0.0),
    )
    n = len(objects)
    kinds = tuple(o[0] for o in objects)
    x = np.array([o[1] for o in objects], dtype=np.float64)
    y = np.array([o[2] for o in objects], dtype=np.float64)
    vx = np.array([o[3] for o in objects], dtype=np.float64)
    return build_observation(ego, kinds, x, y, vx, np.zeros(n), ObservationConfig())


def test_idm_prior_brakes_for_an_object_ahead_and_accelerates_on_an_empty_road() -> None:
    prior = IDMPrior(ObservationConfig(), ActionConfig(), noise_std=0.0)
    obs = np.stack(
        [
            _observation(8.0, [("vehicle", 6.0, 0.0, 0.0)]),  # stopped car 6 m ahead in the lane
            _observation(8.0, [("pedestrian", 6.0, 0.5, 0.0)]),  # pedestrian 6 m ahead in the lane
            _observation(5.0, []),  # empty road
            _observation(5.0, [("vehicle", 6.0, 3.5, 0.0)]),  # stopped car 6 m ahead in the next lane
            _observation(5.0, [("vehicle", -6.0, 0.0, 0.0)]),  # car behind
        ]
    )
    with torch.no_grad():
        a = prior(torch.as_tensor(obs)).numpy()
    assert a.shape == (5, 2)
    assert a[0, 0] < -0.5
    assert a[1, 0] < -0.5
    assert a[2, 0] > 0.0
    assert a[3, 0] > 0.0
    assert a[4, 0] > 0.0
    np.testing.assert_allclose(a[:, 1], 0.0, atol=1e-6)  # on the lane centre: no steering


def test_idm_prior_steers_back_to_the_lane_centre_and_eases_off_at_its_desired_speed() -> None:
    prior = IDMPrior(ObservationConfig(), ActionConfig(), desired_speed_mps=11.0, noise_std=0.0)
    obs = np.stack([_observation(5.0, [], d=0.5), _observation(5.0, [], d=-0.5), _observation(12.0, [])])
    with torch.no_grad():
        a = prior(torch.as_tensor(obs)).numpy()
    assert a[0, 1] < 0.0  # left of centre: steer right
    assert a[1, 1] > 0.0
    assert a[2, 0] < 0.0  # faster than desired: slow down


def test_idm_prior_output_is_in_range_for_any_observation_and_batch_shape() -> None:
    cfg = ObservationConfig()
    prior = IDMPrior(cfg, ActionConfig())  # with its exploration noise
    torch.manual_seed(0)
    n = observation_size(cfg)
    obs = torch.empty(4, 8, n).uniform_(-10.0, 10.0)
    a = prior(obs)
    assert a.shape == (4, 8, 2)
    assert bool(torch.all(a.abs() <= 1.0))
    assert bool(torch.isfinite(a).all())
    assert prior(obs[0, 0]).shape == (2,)
    assert EGO_FEATURES + cfg.k_nearest * OBJECT_FEATURES == n


def test_a_mixed_batch_draws_its_share_from_each_buffer_without_warnings() -> None:
    """The two buffers are sampled with explicit sizes (a size fixed at construction as well made
    TorchRL warn at every one of the thousands of draws of a fine-tuning run)."""
    import warnings

    from tensordict import TensorDict

    cfg = sac.SACConfig(net="intersection", batch_size=8, buffer_size=32)
    online, offline = sac.make_replay_buffer(cfg), sac.make_replay_buffer(cfg)
    online.extend(TensorDict({"source": torch.zeros(20)}, [20]))
    offline.extend(TensorDict({"source": torch.ones(20)}, [20]))
    setup = sac.TrainingSetup(offline=offline, offline_fraction=0.25)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        batch = sac.sample_batch(cfg, online, setup)
        plain = sac.sample_batch(cfg, online, sac.TrainingSetup())
    assert batch.shape == (8,)
    assert float(batch["source"].sum()) == 2.0
    assert batch["source"][-2:].tolist() == [1.0, 1.0]  # the offline rows last (AnchorPenalty reads them)
    assert plain.shape == (8,)
    assert float(plain["source"].sum()) == 0.0


def test_the_collection_actor_narrows_the_noise_and_shares_the_parameters() -> None:
    """explore_scale: the same mean action, the spread times the factor, and the very same
    parameters (an update of the actor is an update of the collection policy)."""
    from tensordict import TensorDict
    from torchrl.data import Bounded
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    obs_dim = observation_size(ObservationConfig())
    actor, _ = sac.make_sac_agent(obs_dim, Bounded(-1.0, 1.0, (2,)), (32, 32), IDMPrior(noise_std=0.0))
    x = torch.randn(4000, obs_dim) * 0.3
    with torch.no_grad():
        actor(TensorDict({"observation": x[:1]}, [1]))
    assert sac.collection_actor(actor, 1.0) is actor
    narrow = sac.collection_actor(actor, 0.1)
    assert all(p is q for p, q in zip(actor.parameters(), narrow.parameters(), strict=True))

    def act(policy: Any, kind: ExplorationType) -> torch.Tensor:
        with torch.no_grad(), set_exploration_type(kind):
            return policy(TensorDict({"observation": x}, [len(x)]))["action"]

    mean = act(actor, ExplorationType.DETERMINISTIC)
    torch.testing.assert_close(act(narrow, ExplorationType.DETERMINISTIC), mean)
    wide = float((act(actor, ExplorationType.RANDOM) - mean).std())
    small = float((act(narrow, ExplorationType.RANDOM) - mean).std())
    assert 0.05 < small / wide < 0.2
    with pytest.raises(ConfigError, match="explore_scale"):
        sac.SACConfig(net="intersection", explore_scale=0.0)


def test_the_collection_drift_is_a_slow_offset_of_the_mean_on_the_chosen_dimension() -> None:
    """explore_drift: the offset has the stationary std asked for, lasts several decisions
    (correlation rho from one to the next), leaves the other dimension and the actor alone."""
    from tensordict import TensorDict
    from torchrl.data import Bounded

    obs_dim = observation_size(ObservationConfig())
    actor, _ = sac.make_sac_agent(obs_dim, Bounded(-1.0, 1.0, (2,)), (32, 32), IDMPrior(noise_std=0.0))
    x = torch.zeros(3, obs_dim)  # three envs
    with torch.no_grad():
        actor(TensorDict({"observation": x[:1]}, [1]))
        drifting = sac.collection_actor(actor, 1.0, (0.3, 0.0), 0.9, seed=1)
        assert drifting is not actor
        net = drifting.module[0].module
        base = net.net(x)[0]
        offsets = torch.stack([net(x)[0] - base for _ in range(2000)])  # (T, envs, 2)
    lon = offsets[..., 0]
    assert 0.25 < float(lon.std()) < 0.35
    lag1 = float(torch.corrcoef(torch.stack([lon[:-1].flatten(), lon[1:].flatten()]))[0, 1])
    assert 0.85 < lag1 < 0.95
    assert float(offsets[..., 1].abs().max()) == 0.0
    # the envs drift independently
    assert abs(float(torch.corrcoef(lon.T)[0, 1])) < 0.2
    with pytest.raises(ConfigError, match="explore_drift"):
        sac.SACConfig(net="intersection", explore_drift=(-0.1, 0.0))
    with pytest.raises(ConfigError, match="explore_drift_rho"):
        sac.SACConfig(net="intersection", explore_drift_rho=1.0)


def _trajectory(rewards: list[float], done_at: set[int], envs: int = 1) -> Any:
    """A collector-shaped batch ``[envs, T]``: observation t, next observation t + 0.5."""
    from tensordict import TensorDict

    horizon = len(rewards)
    obs = torch.arange(horizon, dtype=torch.float32).view(horizon, 1)
    done = torch.zeros(horizon, 1, dtype=torch.bool)
    for t in done_at:
        done[t] = True
    reward = torch.tensor(rewards, dtype=torch.float32).view(horizon, 1)
    nxt = {"observation": obs + 0.5, "reward": reward, "done": done}
    one = TensorDict(
        {"observation": obs, "action": torch.zeros(horizon, 2), "next": {**nxt, "terminated": done.clone()}},
        [horizon],
    )
    return torch.stack([one] * envs, 0) if envs > 1 else one


def test_n_step_transitions_sum_the_discounted_rewards_and_stop_at_an_episode_or_batch_end() -> None:
    """n_step: reward = sum of gamma^j r_{t+j} over k <= n decisions, next = the k-th decision's,
    k stored; a done is never crossed (the entry after it is the next episode's reset)."""
    batch = _trajectory([1, 2, 3, 4, 5, 6], done_at={2})
    out = sac.n_step_transitions(batch, 3, 0.5)
    torch.testing.assert_close(out["next", "reward"].view(-1), torch.tensor([2.75, 3.5, 3.0, 8.0, 8.0, 6.0]))
    next_obs = out["next", "observation"].view(-1)
    torch.testing.assert_close(next_obs, torch.tensor([2.5, 2.5, 2.5, 5.5, 5.5, 5.5]))
    torch.testing.assert_close(out[sac.STEPS_KEY].view(-1), torch.tensor([3.0, 2, 1, 3, 2, 1]))
    assert out["next", "done"].view(-1).tolist() == [True, True, True, False, False, False]
    torch.testing.assert_close(out["observation"], batch["observation"])  # (s, a) stay
    # every env row on its own; n = 1 is the batch itself
    two = sac.n_step_transitions(_trajectory([1, 2, 3, 4, 5, 6], done_at={2}, envs=2), 3, 0.5)
    assert two.shape == (2, 6)
    torch.testing.assert_close(two["next", "reward"][1].view(-1), out["next", "reward"].view(-1))
    assert sac.n_step_transitions(batch, 1, 0.5) is batch
    with pytest.raises(ConfigError, match="n_step"):
        sac.SACConfig(net="intersection", n_step=0)


def test_the_sac_target_of_an_n_step_transition_discounts_by_gamma_to_the_k() -> None:
    """TorchRL's TD(0) estimator reads the step count: target = R + gamma^k (1 - terminated) V(s_k)."""
    from torchrl.data import Bounded

    obs_dim = observation_size(ObservationConfig())
    actor, qvalue = sac.make_sac_agent(obs_dim, Bounded(-1.0, 1.0, (2,)), (16, 16), IDMPrior(noise_std=0.0))
    batch = _trajectory([1.0, 1.0, 1.0, 1.0], done_at=set())
    batch.set("observation", torch.zeros(4, obs_dim))
    batch.set(("next", "observation"), torch.zeros(4, obs_dim))
    with torch.no_grad():
        actor(batch.select("observation").clone())
        qvalue(batch.select("observation", "action").clone())
    cfg = sac.SACConfig(net="intersection", gamma=0.5)
    loss, _ = sac.make_loss_module(cfg, actor, qvalue)
    torch.manual_seed(0)
    one_step = loss._compute_target_v2(batch.clone())
    multi = sac.n_step_transitions(batch, 3, 0.5)
    torch.manual_seed(0)
    target = loss._compute_target_v2(multi.clone())
    v_next = (one_step - 1.0) / 0.5  # the same next state everywhere, the same sampled actions
    k = multi[sac.STEPS_KEY].view(-1)
    torch.testing.assert_close(target, multi["next", "reward"].view(-1) + 0.5**k * v_next)


def test_the_anchor_pulls_the_actor_towards_its_start_on_the_offline_rows_only() -> None:
    """anchor_l2: 0 at the start; once the actor's correction moves, the penalty is the weighted
    squared distance to the starting correction on the last (offline) rows, and its gradient
    comes from those rows alone."""
    from tensordict import TensorDict
    from torchrl.data import Bounded

    obs_dim = observation_size(ObservationConfig())
    actor, _ = sac.make_sac_agent(obs_dim, Bounded(-1.0, 1.0, (2,)), (16, 16), IDMPrior(noise_std=0.0))
    obs = torch.randn(8, obs_dim)
    with torch.no_grad():
        actor(TensorDict({"observation": obs[:1]}, [1]))
    setup = sac.TrainingSetup(offline=object(), offline_fraction=0.25, anchor_l2=2.0)
    anchor = sac.AnchorPenalty.of(setup, 8, actor)
    assert anchor is not None
    assert anchor.rows == 2
    batch = TensorDict({"observation": obs.clone().requires_grad_(True)}, [8])
    assert float(anchor(actor, batch).detach()) == 0.0
    net = sac.residual_net(actor)
    with torch.no_grad():
        [m for m in net.body.modules() if isinstance(m, torch.nn.Linear)][-1].weight.add_(0.1)
    penalty = anchor(actor, batch)
    moved = net.delta(obs[-2:]) - anchor.start.delta(obs[-2:])
    torch.testing.assert_close(penalty, 2.0 * moved.pow(2).mean())
    penalty.backward()
    grad = batch["observation"].grad
    assert float(grad[:6].abs().sum()) == 0.0
    assert float(grad[6:].abs().sum()) > 0.0
    assert sac.AnchorPenalty.of(sac.TrainingSetup(offline=object(), offline_fraction=0.25), 8, actor) is None
