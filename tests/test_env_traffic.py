"""drarl_sumo.envs.traffic: the pretraining env against gymnasium, TorchRL and its own outcome rules.

Every SUMO run happens in a fresh process (:func:`sumo_isolation.run_isolated`, one TrafficEnv per
child); the children measure and return plain data, the tests assert.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sumo_isolation import run_isolated

from drarl_sumo.envs.traffic import TrafficEnvConfig
from drarl_sumo.errors import ConfigError
from drarl_sumo.history import HistoryReader
from drarl_sumo.sim.traffic import TrafficConfig

NETS = ("intersection", "two_lane_road")
EMPTY = TrafficConfig(vehicles=0, cyclists=0, pedestrians=0, parked_cars=0)
DECISION_S = 0.3  # 3 SUMO steps of 0.1 s


# --- children (run in a spawned process) ----------------------------------------------------------


def _gym_check_and_random_steps(net: str, n_steps: int) -> dict[str, Any]:
    """gymnasium's env checker, then ``n_steps`` random steps (resetting when an episode ends)."""
    import warnings

    from gymnasium.utils.env_checker import check_env

    from drarl_sumo.envs.traffic import TrafficEnv

    env = TrafficEnv(TrafficEnvConfig(net=net))
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env, skip_render_check=True)
        env.action_space.seed(1)
        obs, _ = env.reset(seed=11)
        steps = [{"obs_in_space": bool(env.observation_space.contains(obs)), "reset": True}]
        for _ in range(n_steps):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            steps.append(
                {
                    "obs_in_space": bool(env.observation_space.contains(obs)),
                    "obs_shape": obs.shape,
                    "obs_dtype": str(obs.dtype),
                    "reward": reward,
                    "terms": {k: float(info[k]) for k in ("r_e", "r_p", "r_c") if k in info},
                    "outcome": info.get("outcome"),
                    "terminated": terminated,
                    "truncated": truncated,
                }
            )
            if terminated or truncated:
                obs, _ = env.reset()
                steps.append({"obs_in_space": bool(env.observation_space.contains(obs)), "reset": True})
        return {
            "warnings": [str(w.message) for w in caught],
            "steps": steps,
            "obs_shape": env.observation_space.shape,
        }
    finally:
        env.close()


def _torchrl_check_env_specs(net: str, seed: int) -> None:
    from torchrl.envs import check_env_specs

    from drarl_sumo.rl.sac import TrafficEnvFactory, make_torchrl_env

    env = make_torchrl_env(TrafficEnvFactory(net), 0, seed)
    try:
        check_env_specs(env)  # raises AssertionError on a mismatch
    finally:
        env.close()


def _trajectories(net: str, seeds: list[int], actions: list[list[float]]) -> list[dict[str, Any]]:
    """One env, reset with each seed in turn, driven by the same action sequence."""
    from drarl_sumo.envs.traffic import TrafficEnv

    env = TrafficEnv(TrafficEnvConfig(net=net))
    out = []
    try:
        for seed in seeds:
            obs, info = env.reset(seed=seed)
            observations, rewards = [obs.tolist()], []
            for a in actions:
                obs, reward, terminated, truncated, _ = env.step(np.asarray(a, dtype=np.float32))
                observations.append(obs.tolist())
                rewards.append(reward)
                if terminated or truncated:
                    break
            out.append({"route": info["route"], "obs": observations, "rewards": rewards})
    finally:
        env.close()
    return out


def _drive(
    config: TrafficEnvConfig, action: list[float], seeds: list[int], max_steps: int = 2000
) -> list[dict]:
    """Drive every seed's episode to its end with a constant action; per-step records."""
    from drarl_sumo.envs.traffic import TrafficEnv

    env = TrafficEnv(config)
    episodes = []
    try:
        for seed in seeds:
            env.reset(seed=seed)
            t_start = env._sim.time_s
            steps = []
            for _ in range(max_steps):
                _, reward, terminated, truncated, info = env.step(np.asarray(action, dtype=np.float32))
                steps.append(
                    {
                        "elapsed_s": env._sim.time_s - t_start,
                        "speed": float(info["speed"]),
                        "progress": float(info["progress"]),
                        "reward": reward,
                        "r_e": float(info["r_e"]),
                        "r_p": float(info["r_p"]),
                        "r_c": float(info["r_c"]),
                        "outcome": info["outcome"],
                        "terminated": terminated,
                        "truncated": truncated,
                    }
                )
                if terminated or truncated:
                    break
            episodes.append({"seed": seed, "steps": steps})
    finally:
        env.close()
    return episodes


def _drive_with_history(net: str, root: str, runs: list[tuple[int, list[float]]]) -> list[dict]:
    """Drive ``(seed, constant action)`` episodes into a HistorySink; per episode: outcome, decisions."""
    from drarl_sumo.envs.history_sink import HistorySink
    from drarl_sumo.envs.traffic import TrafficEnv

    env = TrafficEnv(TrafficEnvConfig(net=net, time_limit_s=12.0), on_episode_end=HistorySink(Path(root)))
    episodes = []
    try:
        for seed, action in runs:
            env.reset(seed=seed)
            decisions, outcome = 0, ""
            while not outcome:
                _, _, _, _, info = env.step(np.asarray(action, dtype=np.float32))
                decisions += 1
                outcome = info["outcome"]
            episodes.append({"seed": seed, "outcome": outcome, "decisions": decisions})
    finally:
        env.close()  # flushes the history
    return episodes


# --- config (no SUMO) -----------------------------------------------------------------------------


def test_from_overrides_turns_json_lists_into_tuples() -> None:
    cfg = TrafficEnvConfig.from_overrides(
        "intersection", {"time_limit_s": 15.0, "ego_routes": ["left"], "ego_start_speed_mps": [2.0, 4.0]}
    )
    assert cfg.net == "intersection"
    assert cfg.time_limit_s == 15.0
    assert cfg.ego_routes == ("left",)
    assert cfg.ego_start_speed_mps == (2.0, 4.0)
    assert TrafficEnvConfig.from_overrides("intersection", None) == TrafficEnvConfig(net="intersection")


def test_from_overrides_rejects_unknown_fields_by_name() -> None:
    with pytest.raises(ConfigError, match="time_limit"):
        TrafficEnvConfig.from_overrides("intersection", {"time_limit": 15.0})


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ConfigError):
        TrafficEnvConfig(net="intersection", decision_steps=0)
    with pytest.raises(ConfigError):
        TrafficEnvConfig(net="intersection", ego_start_speed_mps=(5.0, 2.0))


def test_resolved_traffic_is_the_net_default_unless_set() -> None:
    default = TrafficEnvConfig(net="two_lane_road").resolved_traffic()
    assert default.parked_cars > 0  # the two-lane road has parked cars
    assert TrafficEnvConfig(net="two_lane_road", traffic=EMPTY).resolved_traffic() == EMPTY


# --- API checks -----------------------------------------------------------------------------------


@pytest.fixture(scope="module", params=NETS)
def gym_run(request: pytest.FixtureRequest) -> dict[str, Any]:
    return run_isolated(_gym_check_and_random_steps, request.param, 50)


@pytest.mark.sumo
def test_gymnasium_env_checker_passes(gym_run: dict[str, Any]) -> None:
    # check_env raised nothing in the child; it must not have warned either
    assert gym_run["warnings"] == []


@pytest.mark.sumo
def test_observations_stay_in_the_declared_space(gym_run: dict[str, Any]) -> None:
    assert all(s["obs_in_space"] for s in gym_run["steps"])
    stepped = [s for s in gym_run["steps"] if "reset" not in s]
    assert len(stepped) == 50
    assert {s["obs_shape"] for s in stepped} == {gym_run["obs_shape"]}
    assert {s["obs_dtype"] for s in stepped} == {"float32"}


@pytest.mark.sumo
def test_reward_is_the_sum_of_the_info_terms(gym_run: dict[str, Any]) -> None:
    for s in gym_run["steps"]:
        if "reset" in s:
            continue
        assert set(s["terms"]) == {"r_e", "r_p", "r_c"}
        assert s["reward"] == pytest.approx(sum(s["terms"].values()), abs=1e-5)
        if s["outcome"] != "collision":
            assert s["terms"]["r_c"] == 0.0
        assert s["terminated"] == (s["outcome"] in ("collision", "passed", "stuck"))
        assert s["truncated"] == (s["outcome"] == "timeout")


@pytest.mark.sumo
def test_torchrl_check_env_specs_passes() -> None:
    run_isolated(_torchrl_check_env_specs, "intersection", 3)


# --- determinism ----------------------------------------------------------------------------------


@pytest.mark.sumo
def test_same_seed_gives_the_same_episode_in_a_fresh_process_and_after_a_reload() -> None:
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, (40, 2)).tolist()
    first, again = run_isolated(_trajectories, "intersection", [7, 7], actions)
    fresh, other = run_isolated(_trajectories, "intersection", [7, 8], actions)
    assert len(first["rewards"]) > 5
    for ep in (again, fresh):  # a reloaded SUMO and a newly started one replay the same episode
        assert ep["route"] == first["route"]
        np.testing.assert_array_equal(np.asarray(ep["obs"]), np.asarray(first["obs"]))
        assert ep["rewards"] == first["rewards"]
    assert other["obs"][0] != first["obs"][0]  # another seed, other traffic or start


# --- outcomes -------------------------------------------------------------------------------------


@pytest.mark.sumo
def test_full_braking_on_an_empty_road_is_stuck_after_10_s_of_standing() -> None:
    (ep,) = run_isolated(_drive, TrafficEnvConfig(net="intersection", traffic=EMPTY), [-1.0, 0.0], [0])
    steps = ep["steps"]
    last = steps[-1]
    assert last["outcome"] == "stuck"
    assert last["terminated"]
    assert not last["truncated"]
    assert all(s["outcome"] == "" for s in steps[:-1])
    assert last["speed"] < 0.5
    first_slow = next(i for i, s in enumerate(steps) if s["speed"] < 0.5)
    # the clock counts the first slow decision too: it must read more than 10 s, by less than a decision
    slow_s = last["elapsed_s"] - steps[first_slow]["elapsed_s"] + DECISION_S
    assert 10.0 < slow_s <= 10.0 + DECISION_S + 1e-6
    # full braking (6 m/s^2) stops a car of at most 8 m/s within 1.4 s
    assert 10.0 < last["elapsed_s"] < 10.0 + 8.0 / 6.0 + 2 * DECISION_S


@pytest.mark.sumo
def test_full_throttle_on_an_empty_road_passes() -> None:
    (ep,) = run_isolated(_drive, TrafficEnvConfig(net="intersection", traffic=EMPTY), [1.0, 0.0], [0])
    last = ep["steps"][-1]
    assert last["outcome"] == "passed"
    assert last["terminated"]
    assert not last["truncated"]
    assert last["progress"] > 0.9
    assert last["speed"] == pytest.approx(13.89, abs=0.01)  # the ego's speed limit
    # r_p = progress_weight (5) * ds / L: each decision earns 5 x the route fraction it covered
    progress = np.array([s["progress"] for s in ep["steps"]])
    r_p = np.array([s["r_p"] for s in ep["steps"]])
    np.testing.assert_allclose(r_p[1:], 5.0 * np.diff(progress), rtol=1e-4, atol=1e-6)
    assert (r_p > 0).all()
    assert all(s["r_c"] == 0.0 for s in ep["steps"])


@pytest.mark.sumo
def test_slow_driving_past_the_time_limit_is_a_timeout_truncation() -> None:
    cfg = TrafficEnvConfig(net="intersection", traffic=EMPTY, time_limit_s=3.0)
    (ep,) = run_isolated(_drive, cfg, [-0.1, 0.0], [0])
    last = ep["steps"][-1]
    assert last["outcome"] == "timeout"
    assert last["truncated"]
    assert not last["terminated"]
    assert 3.0 - 1e-6 <= last["elapsed_s"] < 3.0 + DECISION_S
    assert last["speed"] > 0.5  # still moving: a timeout, not stuck
    assert len(ep["steps"]) == 10


@pytest.mark.sumo
def test_full_speed_through_default_traffic_collides_and_pays_the_penalty() -> None:
    cfg = TrafficEnvConfig(net="intersection")
    episodes = run_isolated(_drive, cfg, [1.0, 0.0], [0, 1, 2, 3])
    collisions = [ep["steps"][-1] for ep in episodes if ep["steps"][-1]["outcome"] == "collision"]
    assert collisions, [ep["steps"][-1]["outcome"] for ep in episodes]
    for last in collisions:
        assert last["terminated"]
        assert not last["truncated"]
        assert last["r_c"] == cfg.reward.collision_penalty
        assert last["reward"] == pytest.approx(last["r_e"] + last["r_p"] + last["r_c"], abs=1e-5)
    for ep in episodes:  # the penalty is paid once, on the collision
        assert all(s["r_c"] == 0.0 for s in ep["steps"][:-1])


# --- history --------------------------------------------------------------------------------------


@pytest.mark.sumo
def test_history_sink_writes_every_episode_with_net_outcome_and_frames(tmp_path: Path) -> None:
    root = tmp_path / "history"
    # coasting, coasting into a collision, braking to a stand-still (seeds found by trying)
    runs = [(0, [0.0, 0.0]), (2, [0.0, 0.0]), (0, [-1.0, 0.0])]
    driven = run_isolated(_drive_with_history, "two_lane_road", str(root), runs)
    outcomes = [r["outcome"] for r in driven]
    assert "collision" in outcomes, outcomes  # the cut-short case is exercised (else pick other seeds)
    assert len(set(outcomes)) > 1, outcomes
    reader = HistoryReader(root)
    assert len(reader) == len(driven) == 3
    episodes = list(reader)
    for ep, run in zip(episodes, driven, strict=True):
        assert ep.net == "two_lane_road"
        assert ep.outcome == run["outcome"]
        full = 1 + 3 * run["decisions"]  # the reset frame + 3 SUMO steps per decision
        if run["outcome"] == "collision":  # the collision ends the last decision early
            assert full - 2 <= ep.num_frames <= full
        else:
            assert ep.num_frames == full
        assert ep.dt == pytest.approx(0.1)
        # the ego moves forward at most its speed limit per step
        step = np.hypot(np.diff(ep.ego.x), np.diff(ep.ego.y))
        assert step.max() <= 13.89 * 0.1 + 1e-3
    assert [e["episode"] for e in reader.index] == [0, 1, 2]
    assert [e["outcome"] for e in reader.index] == [r["outcome"] for r in driven]
    assert [e["frames"] for e in reader.index] == [ep.num_frames for ep in episodes]


def _outcomes_with_and_without_history(net: str, seeds: list[int]) -> tuple[list, list]:
    """Drive the same episodes twice: once reading every SUMO step in full (history on), once with
    the between-decision shortcut that reads only the objects near the ego (history off)."""
    from drarl_sumo.envs.traffic import TrafficEnv

    runs = []
    for sink in (lambda rec: None, None):
        env = TrafficEnv(TrafficEnvConfig(net=net), on_episode_end=sink)
        out = []
        for seed in seeds:
            env.reset(seed=seed)
            total, done, steps = 0.0, False, 0
            info: dict[str, Any] = {}
            while not done:
                _, r, term, trunc, info = env.step(np.array([0.6, 0.0], dtype=np.float32))
                total += r
                steps += 1
                done = term or trunc
            out.append((info["outcome"], steps, round(total, 9)))
        env.close()
        runs.append(out)
    return runs[0], runs[1]


def test_collision_shortcut_between_decisions_changes_no_outcome() -> None:
    full, shortcut = run_isolated(_outcomes_with_and_without_history, "intersection", [11, 12, 13, 14])
    assert shortcut == full
    assert any(outcome == "collision" for outcome, _, _ in full)  # the check was exercised


def _history_twice(net: str, root_a: str, root_b: str) -> bool:
    from drarl_sumo.history import episodes_equal
    from drarl_sumo.rl.evaluate import evaluate_policy
    from drarl_sumo.rl.policy import load_policy

    policy = load_policy("original", net)
    for root in (root_a, root_b):
        evaluate_policy(policy, net, 2, 21, env_overrides=policy.env_overrides, history_dir=root)
    a = list(HistoryReader(Path(root_a)).episodes())
    b = list(HistoryReader(Path(root_b)).episodes())
    return len(a) == 2 and len(b) == 2 and all(episodes_equal(x, y) for x, y in zip(a, b, strict=True))


def test_history_is_regenerated_identically_from_the_shipped_policy_and_a_seed(tmp_path: Path) -> None:
    assert run_isolated(_history_twice, "intersection", str(tmp_path / "a"), str(tmp_path / "b"))
