"""The envs under gymnasium's and TorchRL's conventions (issue 16, item 2): registered ids, the
TypeError of an unknown keyword, ``render_mode="rgb_array"``, reset options checked first.

SUMO runs only in spawned children (:func:`sumo_isolation.run_isolated`); the children measure,
the tests assert.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest
from sumo_isolation import run_isolated

import drarl_sumo.envs
from drarl_sumo.envs.imagination import ImaginationEnv
from drarl_sumo.envs.traffic import TrafficEnv
from drarl_sumo.errors import ConfigError

SAMPLE = Path(__file__).resolve().parents[1] / "scenarios" / "samples" / "cut_in" / "cases"


# --- children ---------------------------------------------------------------------------------------


def _traffic_child() -> dict[str, Any]:
    """Bad reset options around a running episode; a frame; a failed reset after SUMO moved."""
    import numpy as np

    out: dict[str, Any] = {}
    env = gym.make("drarl/Traffic-v0", net="intersection", render_mode="rgb_array")
    base = env.unwrapped
    try:
        env.reset(options={"route": "nope"})
    except ConfigError as err:
        out["first_reset_error"] = str(err)
    out["sumo_started_by_bad_reset"] = base._sim is not None
    env.reset(seed=5, options={"route": "straight"})
    for _ in range(3):
        env.step(np.zeros(2, np.float32))
    t_before = base._sim.time_s
    for bad in ({"route": "nope"}, {"bogus": 1}, ["route"]):
        try:
            env.reset(options=bad)
        except ConfigError as err:
            out.setdefault("errors", []).append(str(err))
    out["time_unchanged"] = base._sim.time_s == t_before
    _, _, _, _, info = env.step(np.zeros(2, np.float32))  # the episode under way goes on
    out["stepped_on"] = round(base._sim.time_s - t_before, 3)
    frame = env.render()
    out["frame"] = [list(frame.shape), str(frame.dtype)]
    red = (frame[..., 0] > 200) & (frame[..., 1] < 60) & (frame[..., 2] < 60)
    out["ego_pixels"] = int(red.sum())
    out["colours"] = len(np.unique(frame.reshape(-1, 3), axis=0))
    # a reset that fails after SUMO was reloaded leaves no episode, and the next reset works
    real = base._populate

    def broken(*args, **kwargs):
        raise RuntimeError("the ego could not be placed")

    base._populate = broken
    with contextlib.suppress(RuntimeError):
        env.reset()
    base._populate = real
    try:
        env.step(np.zeros(2, np.float32))
    except Exception as err:
        out["step_after_failed_reset"] = f"{type(err).__name__}: {err}"
    obs, info = env.reset(seed=6)
    out["reset_after_failure"] = [list(obs.shape), info["route"] in ("straight", "left", "right")]
    env.close()
    return out


def _failed_start_child() -> list[str]:
    """SUMO that will not start the first time: the next reset starts it."""
    import numpy as np

    from drarl_sumo.envs import base
    from drarl_sumo.errors import SimError

    real = base.SumoSim
    calls = []

    class Flaky(real):
        def start(self):
            calls.append("start")
            if len(calls) == 1:
                raise SimError("SUMO would not start")
            return super().start()

    base.SumoSim = Flaky
    env = gym.make("drarl/Traffic-v0")
    out = []
    try:
        env.reset(seed=1)
    except SimError as err:
        out.append(str(err))
    out.append(str(env.reset(seed=2)[0].shape))
    env.step(np.zeros(2, np.float32))
    env.close()
    return out + calls


def _torchrl_child() -> dict[str, Any]:
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    env = GymEnv("drarl/Traffic-v0", net="two_lane_road")
    check_env_specs(env)
    td = env.rollout(4)
    out = {
        "batch": list(td.batch_size),
        "obs": list(td["observation"].shape),
        "net": env._env.unwrapped.config.net,
    }
    env.close()
    return out


def _imagination_child(reasons: str) -> dict[str, Any]:
    import numpy as np

    env = gym.make("drarl/Imagination-v0", cases=[str(SAMPLE)], reasons=reasons, switch="b")
    out: dict[str, Any] = {"errors": []}
    for bad in ({"case": 1}, {"case": True}, {"mode": "sometimes"}):
        try:
            env.reset(options=bad)
        except ConfigError as err:
            out["errors"].append(str(err))
    out["sumo_started"] = env.unwrapped._sim is not None
    _, info = env.reset(seed=0, options={"case": 0, "mode": "d"})
    out["mode"] = info["mode"]
    env.step(np.zeros(2, np.float32))
    env.close()
    return out


# --- tests ------------------------------------------------------------------------------------------


def test_the_ids_are_registered_and_make_builds_without_sumo():
    assert {drarl_sumo.envs.TRAFFIC_ID, drarl_sumo.envs.IMAGINATION_ID} <= set(gym.registry)
    env = gym.make("drarl/Traffic-v0", net="two_lane_road", warmup_s=5.0)
    assert isinstance(env.unwrapped, TrafficEnv)
    assert env.unwrapped.config.net == "two_lane_road"
    assert env.unwrapped.config.warmup_s == 5.0
    assert env.unwrapped._sim is None  # SUMO starts on the first reset, never in make
    assert "rgb_array" in env.metadata["render_modes"]
    assert env.metadata["render_fps"] == pytest.approx(1 / 0.3)
    env.close()
    assert gym.make("drarl/Traffic-v0").unwrapped.config.net == "intersection"  # a default that works
    drarl_sumo.envs.register_envs()  # again: a no-op


@pytest.mark.parametrize("env_id", ["drarl/Traffic-v0", "drarl/Imagination-v0"])
def test_an_unknown_keyword_is_pythons_type_error(env_id):
    kwargs = {"cases": [str(SAMPLE)]} if "Imagination" in env_id else {}
    with pytest.raises(TypeError, match="unexpected keyword argument 'frameskip'"):  # TorchRL's probe
        gym.make(env_id, frameskip=1, **kwargs)


def test_bad_values_are_config_errors():
    with pytest.raises(ConfigError, match="nowhere"):
        gym.make("drarl/Traffic-v0", net="nowhere")
    with pytest.raises(ConfigError, match="render_mode"):
        gym.make("drarl/Traffic-v0", render_mode="human")
    with pytest.raises(ConfigError, match="ego route"):
        gym.make("drarl/Traffic-v0", ego_routes=("sideways",))


def test_reset_checks_its_options_before_sumo_and_a_failed_reset_leaves_the_env_usable():
    out = run_isolated(_traffic_child)
    assert "'nope'" in out["first_reset_error"]
    assert "straight, left, right" in out["first_reset_error"]
    assert out["sumo_started_by_bad_reset"] is False
    assert len(out["errors"]) == 3
    assert "unknown reset option(s) ['bogus']" in out["errors"][1]
    assert "must be a dict" in out["errors"][2]
    assert out["time_unchanged"] is True
    assert out["stepped_on"] == pytest.approx(0.3)
    assert out["frame"] == [[480, 480, 3], "uint8"]
    assert out["ego_pixels"] > 50  # the ego's red box is drawn
    assert out["colours"] > 5  # the net and the traffic, not a blank frame
    assert out["step_after_failed_reset"].startswith("SimError: step() without an episode")
    assert out["reset_after_failure"] == [[81], True]


def test_torchrl_gymenv_builds_the_registered_env():
    out = run_isolated(_torchrl_child)
    assert out == {"batch": [4], "obs": [4, 81], "net": "two_lane_road"}


def test_the_imagination_id_over_sample_cases(tmp_path):
    from drarl_sumo.reasons import ReasonRecord

    record = {
        "case_id": "case-982ac81863b31ccb",
        "file": str(next(SAMPLE.glob("*.mcap"))),
        "verdict": "policy_failure",
        "d_time": 59.4,
        "objects": [
            {
                "id": "bg_veh24",
                "kind": "vehicle",
                "b_time": 48.4,
                "d_time": 59.4,
                "min_e": 1e-100,
                "distance_m": 13.9,
            }
        ],
        "reactions": [],
    }
    ReasonRecord.from_json(record)  # the record is well formed
    reasons = tmp_path / "reasons.jsonl"
    reasons.write_text(json.dumps(record) + "\n")
    env = gym.make("drarl/Imagination-v0", cases=str(SAMPLE), reasons=str(reasons))
    assert isinstance(env.unwrapped, ImaginationEnv)
    assert env.unwrapped.cases[0].reason_ids == ("bg_veh24",)
    env.close()
    out = run_isolated(_imagination_child, str(reasons))
    assert len(out["errors"]) == 3
    assert "there are 1 training cases" in out["errors"][0]
    assert "expected a case index" in out["errors"][1]
    assert "unknown switch 'sometimes'" in out["errors"][2]
    assert out["sumo_started"] is False
    assert out["mode"] == "d"


def test_a_failed_sumo_start_is_tried_again_at_the_next_reset():
    assert run_isolated(_failed_start_child) == ["SUMO would not start", "(81,)", "start", "start"]
