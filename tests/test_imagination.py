"""drarl_sumo.envs.imagination: the reason-augmented imagination env (paper §V).

Mode switching is checked without SUMO. The SUMO checks (gymnasium's and TorchRL's env
contracts, replay fidelity with switch ``never``, a released follower that stops behind a
stopped ego, a released rusher that keeps moving) run in ONE spawned child on the shipped sample
cases (:func:`sumo_isolation.run_isolated`): the child measures, the tests assert.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sumo_isolation import run_isolated

from drarl_sumo.envs.imagination import (
    ImaginationEnv,
    ImaginationEnvConfig,
    TrainingCase,
    parse_switch,
    waiting_until,
)
from drarl_sumo.errors import ConfigError
from drarl_sumo.mcap_io import read_case
from drarl_sumo.reasons import ObjectReason, ReasonRecord

SAMPLES = Path(__file__).resolve().parent.parent / "scenarios" / "samples"


def _sample(family: str) -> tuple[str, str, float]:
    """``(case file, reason object id, its onset)`` of a shipped sample case."""
    label = json.loads((SAMPLES / family / "labels.jsonl").read_text().splitlines()[0])
    obj = label["reason_objects"][0]
    return str(SAMPLES / family / label["file"]), obj["id"], float(obj["onset_time"])


def _reason(case_file: str, obj_id: str, b_time: float) -> ReasonRecord:
    case = read_case(case_file)
    kind = case.objects.kinds[case.objects.index_of(obj_id)]
    d = case.disengagement_time
    return ReasonRecord(
        case_id=case.case_id,
        file=case_file,
        verdict="policy_failure",
        d_time=d,
        objects=(ObjectReason(id=obj_id, kind=kind, b_time=b_time, d_time=d, min_e=0.0, distance_m=10.0),),
    ).validate()


def _training(family: str) -> TrainingCase:
    file, oid, onset = _sample(family)
    return TrainingCase(read_case(file), _reason(file, oid, onset))


# --- no SUMO ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("rule", ["b|d", "b", "d", "never", "random", "fixed:0", "fixed:1.5"])
def test_switch_rules_parse(rule: str) -> None:
    kind, seconds = parse_switch(rule)
    assert kind == rule.split(":", maxsplit=1)[0]
    assert seconds == (float(rule.split(":")[1]) if ":" in rule else None)


@pytest.mark.parametrize("rule", ["sometimes", "fixed:", "fixed:-1", "fixed:nan", "fixed:x"])
def test_bad_switch_rules_are_config_errors_naming_the_rule(rule: str) -> None:
    with pytest.raises(ConfigError, match="switch"):
        ImaginationEnvConfig(net="two_lane_road", switch=rule)


def test_the_switch_frame_of_each_mode() -> None:
    """b: the reason's start; d and never: none (released when the log ends); random: one frame in
    [k0, d] per episode; fixed:S: d - S seconds; b|d: both, about half each."""
    tc = _training("cut_in")
    case, oid = tc.case, tc.reason_ids[0]
    env = ImaginationEnv(ImaginationEnvConfig.from_policy(case.net, switch="b|d"), [tc])
    k0 = int(case.objects.first_frames()[case.objects.index_of(oid)])
    kd = case.disengagement_frame
    kb = case.frame_index(tc.reason.objects[0].b_time)
    rng = np.random.default_rng(0)
    assert env._switch_frames(tc, k0, kd, rng, "b") == ("b", {oid: kb})
    assert env._switch_frames(tc, k0, kd, rng, "d") == ("d", {})
    assert env._switch_frames(tc, k0, kd, rng, "never") == ("never", {})
    assert env._switch_frames(tc, k0, kd, rng, "fixed:2") == (
        "fixed",
        {oid: case.frame_index(case.disengagement_time - 2)},
    )
    assert env._switch_frames(tc, k0, kd, rng, "fixed:0") == ("fixed", {oid: kd})
    randoms = [env._switch_frames(tc, k0, kd, rng, "random")[1][oid] for _ in range(200)]
    assert min(randoms) >= k0
    assert max(randoms) <= kd
    assert len(set(randoms)) > 50  # spread over the window
    modes = [env._switch_frames(tc, k0, kd, rng, None)[0] for _ in range(400)]
    assert 150 < modes.count("b") < 250
    assert set(modes) == {"b", "d"}


def test_an_episode_starts_when_a_reason_object_comes_into_view() -> None:
    """The rusher waits at its kerb from the log's first frame, 200 m down the road: by default
    the episode starts there; with a radius (None: the observation's), when it is first within
    that distance of the logged ego."""
    tc = _training("pedestrian_rush")
    case = tc.case
    row = case.objects.index_of(tc.reason_ids[0])
    dist = np.hypot(case.objects.x[row] - case.ego.x, case.objects.y[row] - case.ego.y)
    for radius, expected_radius in ((None, 50.0), (30.0, 30.0)):
        env = ImaginationEnv(ImaginationEnvConfig.from_policy(case.net, appearance_radius_m=radius), [tc])
        k0 = env._appearance_frame(tc)
        assert dist[k0] <= expected_radius < dist[k0 - 1]
    first = int(case.objects.first_frames()[row])
    assert dist[first] > 50.0  # in the log long before it is in view
    default = ImaginationEnv(ImaginationEnvConfig.from_policy(case.net), [tc])
    assert default._appearance_frame(tc) == first
    with pytest.raises(ConfigError, match="appearance_radius_m"):
        ImaginationEnvConfig(net=case.net, appearance_radius_m=0.0)


class _FakeEgo:
    """An ego at a given pose and speed (what ``_release_followers`` reads)."""

    def __init__(self, x: float, y: float, yaw: float, v: float, length_m: float, width_m: float) -> None:
        self._pose = (x, y, yaw)
        self.state = type("S", (), {"v_s": v})()
        self.length_m, self.width_m = length_m, width_m

    def pose(self) -> tuple[float, float, float]:
        return self._pose


@pytest.mark.parametrize(("ego_behind_log_m", "released"), [(0.0, False), (0.3, False), (2.0, True)])
def test_a_follower_is_released_only_when_the_ego_is_closer_to_it_than_the_logged_ego(
    ego_behind_log_m: float, released: bool
) -> None:
    """A replayed car 2.5 m behind the logged ego and faster than it (an overtaker closing in to
    swing out): behind an ego where the log has it, it stays replayed (released, it would just
    follow the ego and the cut-in would never happen: the defect this guards); behind an ego that
    is 2 m back from its logged position (it braked where the log did not), it is released."""
    from dataclasses import replace

    tc = _training("cut_in")
    case, oid = tc.case, tc.reason_ids[0]
    i, k = case.objects.index_of(oid), 50
    ego = case.ego
    c, s = np.cos(ego.yaw[k]), np.sin(ego.yaw[k])
    back = 2.5 + 0.5 * (ego.length_m + case.objects.length_m[i])
    x, y, valid = case.objects.x.copy(), case.objects.y.copy(), case.objects.valid.copy()
    x[i, k], y[i, k], valid[i, k] = ego.x[k] - c * back, ego.y[k] - s * back, True
    moved = replace(case, objects=replace(case.objects, x=x, y=y, valid=valid))
    env = ImaginationEnv(ImaginationEnvConfig.from_policy(case.net), [TrainingCase(moved, tc.reason)])
    env._case, env._movers = moved, np.array([i])
    env._speeds = np.full((moved.objects.num_objects, moved.num_frames), float(ego.speed[k]) + 2.0)
    env._replay = type("R", (), {"released": {}})()
    env._follower_releases = 0
    env._release = env._replay.released.__setitem__
    d = ego_behind_log_m
    env._ego = _FakeEgo(
        ego.x[k] - c * d, ego.y[k] - s * d, ego.yaw[k], float(ego.speed[k]), ego.length_m, ego.width_m
    )
    env._release_followers(k)
    assert (oid in env._replay.released) is released
    assert env._follower_releases == int(released)


def test_a_case_without_reason_replays_every_object() -> None:
    tc = TrainingCase(_training("cut_in").case, None)
    env = ImaginationEnv(ImaginationEnvConfig.from_policy("two_lane_road", switch="b"), [tc])
    assert env._switch_frames(tc, 0, 10, np.random.default_rng(0), None)[1] == {}


def test_bad_training_cases_are_config_errors() -> None:
    tc = _training("cut_in")
    file, _, onset = _sample("cut_in")
    bad = ReasonRecord(
        case_id=tc.case.case_id,
        file=file,
        verdict="policy_failure",
        d_time=tc.case.disengagement_time,
        objects=(
            ObjectReason(
                id="bg_nobody",
                kind="vehicle",
                b_time=onset,
                d_time=tc.case.disengagement_time,
                min_e=0.0,
                distance_m=1.0,
            ),
        ),
    )
    with pytest.raises(ConfigError, match="not in the case"):
        TrainingCase(tc.case, bad)
    other = _training("pedestrian_rush")
    with pytest.raises(ConfigError, match="not 'case-"):
        TrainingCase(tc.case, other.reason)
    with pytest.raises(ConfigError, match="net"):
        ImaginationEnv(ImaginationEnvConfig.from_policy("intersection"), [tc])
    with pytest.raises(ConfigError, match="at least one"):
        ImaginationEnv(ImaginationEnvConfig.from_policy("two_lane_road"), [])


# --- SUMO (one child) ----------------------------------------------------------------------------


def _contracts(cut_in: TrainingCase, rush: TrainingCase) -> dict[str, Any]:
    """gymnasium's check_env and TorchRL's check_env_specs (on the factory the retrain uses)."""
    import warnings

    from gymnasium.utils.env_checker import check_env
    from torchrl.envs import check_env_specs

    from drarl_sumo.rl.retrain import ImaginationEnvFactory
    from drarl_sumo.rl.sac import make_torchrl_env

    out: dict[str, Any] = {}
    env = ImaginationEnv(ImaginationEnvConfig.from_policy("two_lane_road"), [cut_in])
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env, skip_render_check=True)
        out["gym_warnings"] = [str(w.message) for w in caught if "imagination" in str(w.filename)]
    finally:
        env.close()
    factory = ImaginationEnvFactory(
        net="intersection",
        files=(_sample("pedestrian_rush")[0],),
        reasons=(rush.reason.to_json(),),
        env_overrides={},
        env={"switch": "b|d"},
    )
    tenv = make_torchrl_env(factory, 0, 3)
    try:
        check_env_specs(tenv)
        out["torchrl_ok"] = True
    finally:
        tenv.close()
    return out


def _fidelity(tc: TrainingCase) -> dict[str, Any]:
    """Switch never, one SUMO step per decision, the ego tracking its logged speed: the replayed
    objects' largest error while the log lasts."""
    cfg = ImaginationEnvConfig.from_policy(tc.case.net, switch="never", decision_steps=1)
    env = ImaginationEnv(cfg, [tc])
    case = tc.case
    try:
        env.reset(seed=0)
        worst, frames, releases = 0.0, 0, 0
        done = False
        while not done and not env._log_over:
            k = env._k + 1
            target = float(case.ego.speed[min(k, case.num_frames - 1)])
            accel = (target - env._ego.state.v_s) / case.dt
            a0 = accel / (2.5 if accel >= 0 else 6.0)
            _, _, term, trunc, info = env.step(np.array([np.clip(a0, -1, 1), 0.0], dtype=np.float32))
            done = term or trunc
            if env._log_over:
                break
            errs = env._replay.measure(env._k, env._sim.snapshot())
            worst = max([worst, *errs.values()])
            frames += 1
            releases = int(info["follower_releases"])
        return {"worst_m": worst, "frames": frames, "follower_releases": releases, "k0": env.episode["k0"]}
    finally:
        env.close()


def _released_follower(tc: TrainingCase) -> dict[str, Any]:
    """cut_in, switch b: the overtaker (behind the ego at b) is released; the ego brakes to a stop.
    The released car must slow down and stay behind the ego without touching it."""
    cfg = ImaginationEnvConfig.from_policy(tc.case.net, switch="b")
    env = ImaginationEnv(cfg, [tc])
    oid = tc.reason_ids[0]
    try:
        env.reset(seed=1)
        rows = []
        for _ in range(80):
            _, _, term, trunc, info = env.step(np.array([-1.0, 0.0], dtype=np.float32))
            snap = env._sim.snapshot()
            j = snap.index().get(oid)
            x, y, yaw = env._ego.pose()
            if j is not None:
                rx = np.cos(yaw) * (snap.x[j] - x) + np.sin(yaw) * (snap.y[j] - y)
                rows.append(
                    {
                        "released": oid in env._replay.released,
                        "speed": float(np.hypot(snap.vx[j], snap.vy[j])),
                        "rx": float(rx),
                        "ego_speed": env._ego.state.v_s,
                    }
                )
            if term or trunc:
                return {"rows": rows, "outcome": info["outcome"], "collision_type": info["collision_type"]}
        return {"rows": rows, "outcome": "", "collision_type": ""}
    finally:
        env.close()


def _released_rusher(tc: TrainingCase) -> dict[str, Any]:
    """pedestrian_rush, switch b: the rusher is released at b and keeps moving."""
    cfg = ImaginationEnvConfig.from_policy(tc.case.net, switch="b")
    env = ImaginationEnv(cfg, [tc])
    oid = tc.reason_ids[0]
    try:
        env.reset(seed=2)
        path = []
        for _ in range(100):
            # the ego keeps its speed: it reaches the crossing about when the logged one did
            _, _, term, trunc, info = env.step(np.array([0.0, 0.0], dtype=np.float32))
            snap = env._sim.snapshot()
            j = snap.index().get(oid)
            if j is not None and oid in env._replay.released:
                path.append((float(snap.x[j]), float(snap.y[j])))
            if term or trunc:
                break
        return {"path": path, "outcome": info["outcome"]}
    finally:
        env.close()


def _rusher_on_clock(
    tc: TrainingCase, clock: str, action: float, onset_scale: tuple[float, float] = (1.0, 1.0)
) -> dict[str, Any]:
    """pedestrian_rush, switch d, the ego braking (-1) or keeping its speed (0): how far the
    reason object ends up from where the log has it wait, and whether the ego set it off."""
    from drarl_sumo.envs.common import StuckRule

    cfg = ImaginationEnvConfig.from_policy(
        tc.case.net, switch="d", reason_clock=clock, stuck=StuckRule(duration_s=60.0), onset_scale=onset_scale
    )
    env = ImaginationEnv(cfg, [tc])
    oid = tc.reason_ids[0]
    obj = tc.case.objects
    i = obj.index_of(oid)
    j = waiting_until(obj.speed[i], obj.valid[i], tc.case.disengagement_frame, tc.case.dt, 0.3, 1.0)
    assert j is not None
    waited = np.array([obj.x[i, j], obj.y[i, j]])
    try:
        env.reset(seed=3)
        last, info = waited, {}
        for _ in range(100):
            _, _, term, trunc, info = env.step(np.array([action, 0.0], dtype=np.float32))
            snap = env._sim.snapshot()
            k = snap.index().get(oid)
            if k is not None:
                last = np.array([snap.x[k], snap.y[k]])
            if term or trunc:
                break
        return {
            "from_wait_m": float(np.linalg.norm(last - waited)),
            "trigger": info.get("held_triggers", {}).get(oid),
            "held": env.episode["held"],
            "onset_s": env.episode["onset_s"].get(oid),
            "ego_speed": env._ego.state.v_s,
        }
    finally:
        env.close()


def _start_speeds(tc: TrainingCase) -> dict[str, Any]:
    """The ego's start speed (its state and its observation) with ``ego_speed_scale`` at 0.5 and
    as logged, in view of the rusher (``appearance_radius_m`` None), and the logged speed there."""
    out: dict[str, Any] = {}
    for name, scale in (("logged", (1.0, 1.0)), ("half", (0.5, 0.5)), ("drawn", (0.3, 0.9))):
        cfg = ImaginationEnvConfig.from_policy(tc.case.net, appearance_radius_m=None, ego_speed_scale=scale)
        env = ImaginationEnv(cfg, [tc])
        try:
            obs, _ = env.reset(seed=5)
            k0 = env.episode["k0"]
            out[name] = {
                "state": env._ego.state.v_s,
                "observed": float(obs[0]) * cfg.observation.speed_ref_mps,
                "episode": env.episode["start_speed_mps"],
                "log": float(tc.case.ego.speed[k0]),
                "k0": k0,
            }
        finally:
            env.close()
    return out


def _all_sumo_checks() -> dict[str, Any]:
    cut_in, rush = _training("cut_in"), _training("pedestrian_rush")
    return {
        "clock_ego_stopped": _rusher_on_clock(rush, "ego", -1.0),
        "clock_log_stopped": _rusher_on_clock(rush, "log", -1.0),
        "clock_ego_driving": _rusher_on_clock(rush, "ego", 0.0),
        "clock_ego_driving_half": _rusher_on_clock(rush, "ego", 0.0, onset_scale=(0.5, 0.5)),
        "contracts": _contracts(cut_in, rush),
        "fidelity": _fidelity(cut_in),
        "fidelity_rush": _fidelity(rush),
        "follower": _released_follower(cut_in),
        "rusher": _released_rusher(rush),
        "start_speeds": _start_speeds(rush),
    }


@pytest.fixture(scope="module")
def sumo() -> dict[str, Any]:
    return run_isolated(_all_sumo_checks)


@pytest.mark.sumo
def test_the_env_passes_gymnasium_and_torchrl_contracts(sumo: dict[str, Any]) -> None:
    assert sumo["contracts"]["gym_warnings"] == []
    assert sumo["contracts"]["torchrl_ok"]


@pytest.mark.sumo
@pytest.mark.parametrize("which", ["fidelity", "fidelity_rush"])
def test_switch_never_reproduces_the_log_within_5_cm(sumo: dict[str, Any], which: str) -> None:
    f = sumo[which]
    assert f["frames"] > 50
    assert f["follower_releases"] == 0
    assert f["worst_m"] <= 0.05


@pytest.mark.sumo
def test_a_follower_released_at_b_stops_behind_a_stopped_ego(sumo: dict[str, Any]) -> None:
    rows = [r for r in sumo["follower"]["rows"] if r["released"]]
    assert rows, "the overtaker was never released"
    assert sumo["follower"]["outcome"] != "collision", sumo["follower"]
    assert all(r["rx"] < 0 for r in rows)  # always behind the ego
    stopped = [r for r in rows if r["ego_speed"] < 0.1]
    assert stopped, "the ego never stopped"
    assert stopped[-1]["speed"] < 0.5  # it came to a stop behind it
    assert max(r["speed"] for r in rows) > 1.0  # and it was moving after the release


@pytest.mark.sumo
def test_a_rusher_released_at_b_keeps_moving(sumo: dict[str, Any]) -> None:
    path = np.asarray(sumo["rusher"]["path"])
    assert len(path) > 5, sumo["rusher"]
    assert float(np.linalg.norm(path[-1] - path[0])) > 1.0


@pytest.mark.sumo
def test_a_waiting_rusher_waits_for_the_ego_on_the_egos_clock(sumo: dict[str, Any]) -> None:
    stopped, log, driving = sumo["clock_ego_stopped"], sumo["clock_log_stopped"], sumo["clock_ego_driving"]
    assert stopped["held"], "the sample's rusher waited at the kerb: it must be on the ego's clock"
    # the ego stops far from the crossing: on the log's clock the rusher runs anyway ...
    assert log["from_wait_m"] > 2.0, log
    # ... on the ego's clock it keeps waiting where it was
    assert stopped["ego_speed"] < 0.1, stopped
    assert stopped["trigger"] is None, stopped
    assert stopped["from_wait_m"] < 0.3, stopped
    # an ego that drives on sets it off, and it rushes
    assert driving["trigger"] is not None, driving
    assert driving["from_wait_m"] > 2.0, driving


@pytest.mark.sumo
def test_onset_scale_sets_the_rusher_off_nearer_the_conflict(sumo: dict[str, Any]) -> None:
    """onset_scale (0.5, 0.5): the same rusher waits until the ego has covered half the logged
    distance from its set-off point to d, later along the route and later in time."""
    full, half = sumo["clock_ego_driving"], sumo["clock_ego_driving_half"]
    assert half["onset_s"] > full["onset_s"] + 1.0, (full, half)
    assert half["trigger"] is not None, half
    assert half["trigger"] > full["trigger"], (full, half)


@pytest.mark.parametrize("name", ["onset_scale", "ego_speed_scale"])
def test_the_episode_factors_are_checked(name: str) -> None:
    for bad in ((0.0, 1.0), (1.2, 0.8), (1.0,), "wide"):
        with pytest.raises(ConfigError, match=name):
            ImaginationEnvConfig(net="intersection", **{name: bad})
    assert getattr(ImaginationEnvConfig(net="intersection", **{name: [0.6, 1]}), name) == (0.6, 1.0)


@pytest.mark.sumo
def test_ego_speed_scale_starts_the_ego_slower_than_its_log(sumo: dict[str, Any]) -> None:
    """The same start frame, the ego at half its logged speed (state, observation, episode record)."""
    logged, half, drawn = (sumo["start_speeds"][k] for k in ("logged", "half", "drawn"))
    assert logged["log"] > 5.0, logged  # the rush sample's ego is driving when the rusher comes into view
    assert logged["k0"] == half["k0"] == drawn["k0"]
    for row, factor in ((logged, 1.0), (half, 0.5)):
        assert row["state"] == pytest.approx(factor * row["log"], abs=1e-6), row
        assert row["episode"] == pytest.approx(row["state"])
        assert row["observed"] == pytest.approx(row["state"], abs=0.05), row
    assert 0.3 * drawn["log"] - 1e-6 <= drawn["state"] <= 0.9 * drawn["log"] + 1e-6, drawn


def test_waiting_until_finds_the_end_of_the_last_wait() -> None:
    ones = np.ones(8, dtype=bool)
    speed = np.array([0.0, 0.1, 0.0, 0.2, 2.0, 3.0, 3.0, 3.0])
    assert waiting_until(speed, ones, 7, 0.5, 0.3, 1.0) == 3  # 2 frames of 0.5 s still, then off
    assert waiting_until(speed, ones, 2, 0.5, 0.3, 1.0) == 2  # still waiting at k_end
    assert waiting_until(np.full(8, 5.0), ones, 7, 0.5, 0.3, 1.0) is None  # always moving
    assert waiting_until(speed, ones, 7, 0.5, 0.3, 3.0) is None  # never still for 3 s
    gaps = ones.copy()
    gaps[2] = False  # not in the log is not waiting
    assert waiting_until(speed, gaps, 7, 0.5, 0.3, 1.0) == 1
