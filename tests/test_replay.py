"""drarl_sumo.sim.replay: log replay stays on the log; released objects drive on under SUMO's models.

Cases are recorded with :func:`~drarl_sumo.sim.record.record_random_traffic`, written and read back
through :mod:`drarl_sumo.mcap_io`, and replayed in a fresh libsumo process
(:func:`sumo_isolation.run_isolated`). The step order is the one :class:`LogReplay` documents:
``apply(k)`` (or ``release(obj, k)``) -> ``sim.step()`` -> ``measure(k, sim.snapshot())``.
"""

from __future__ import annotations

import itertools
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from sumo_isolation import run_isolated

from drarl_sumo import mcap_io
from drarl_sumo.cases import Case, cases_equal
from drarl_sumo.errors import SimError
from drarl_sumo.sim.netgeom import nearest_lane
from drarl_sumo.sim.record import RecordConfig, record_random_traffic
from drarl_sumo.sim.replay import LogReplay, replay_case
from drarl_sumo.sim.session import SimConfig, SumoSim

pytestmark = pytest.mark.sumo

DT = 0.1
NETS = ("two_lane_road", "intersection")
#: Largest jump [m] of a released object in one step beyond ``speed * dt``.
JUMP_SLACK_M = 0.5


def _record_via_mcap(net: str, seconds: float, seed: int) -> tuple[Case, Case]:
    """A recorded case and the same case after an MCAP write + read."""
    case = record_random_traffic(RecordConfig(net=net, seconds=seconds, seed=seed))
    with tempfile.TemporaryDirectory() as tmp:
        path = mcap_io.write_case(case, Path(tmp) / "case.mcap")
        return case, mcap_io.read_case(path)


def _free_ahead(case: Case, i: int, k: int, distance_m: float = 40.0, half_lane_m: float = 1.6) -> bool:
    """No logged object (nor the ego) in the lane ahead of object ``i`` within ``distance_m`` at frame k."""
    o = case.objects
    heading = np.array([math.cos(o.yaw[i, k]), math.sin(o.yaw[i, k])])
    normal = np.array([-heading[1], heading[0]])
    here = np.array([o.x[i, k], o.y[i, k]])
    others = [np.array([o.x[j, k], o.y[j, k]]) for j in range(o.num_objects) if j != i and o.valid[j, k]]
    others.append(np.array([case.ego.x[k], case.ego.y[k]]))
    for p in others:
        rel = p - here
        if 0.0 < rel @ heading < distance_m and abs(rel @ normal) < half_lane_m:
            return False
    return True


def _track(sim: SumoSim, obj_id: str) -> tuple[float, float, float] | None:
    snap = sim.snapshot()
    j = snap.index().get(obj_id)
    return None if j is None else (float(snap.x[j]), float(snap.y[j]), float(snap.speed[j]))


# --- replay accuracy ----------------------------------------------------------------------------


def measure_replay_accuracy() -> dict:
    """Record 10 s of each net, round-trip it through MCAP, replay it; report the errors."""
    out = {}
    for seed, net in enumerate(NETS):
        case, read = _record_via_mcap(net, 10.0, seed)
        with SumoSim(SimConfig(net=net, seed=seed)) as sim:
            rep = LogReplay(sim, read)
            missing = []
            teleports = []
            for k in range(read.num_frames):
                rep.apply(k)
                sim.step()
                try:
                    rep.measure(k, sim.snapshot())
                except SimError as err:
                    missing.append(str(err))
                teleports.extend(sim.teleported_ids())
        out[net] = {
            "objects": read.objects.num_objects,
            "kinds": sorted(set(read.objects.kinds)),
            "frames": read.num_frames,
            "mcap_round_trip": cases_equal(case.canonical(), read),
            "max_object_error_m": max(rep.errors.max_by_object.values()),
            "replayed_objects": len(rep.errors.max_by_object),
            "ego_error_m": rep.errors.ego_max_m,
            "max_m": rep.errors.max_m,
            "measured_frames": rep.errors.frames,
            "missing": missing,
            "teleports": teleports,
            "replay_case": replay_case(read, seed=seed).to_json(),
        }
    return out


@pytest.fixture(scope="module")
def accuracy() -> dict:
    return run_isolated(measure_replay_accuracy)


@pytest.mark.parametrize("net", NETS)
def test_replayed_objects_stay_on_their_log(accuracy: dict, net: str) -> None:
    r = accuracy[net]
    assert r["objects"] >= 20, "the recording is too thin to test replay"
    assert r["mcap_round_trip"]
    assert r["missing"] == []
    assert r["replayed_objects"] == r["objects"]
    assert r["measured_frames"] == r["frames"] == 100
    assert r["max_object_error_m"] < 0.05
    assert r["ego_error_m"] < 0.05
    assert r["max_m"] < 0.05
    assert r["teleports"] == []


@pytest.mark.parametrize("net", NETS)
def test_replay_case_reports_the_position_error(accuracy: dict, net: str) -> None:
    r = accuracy[net]["replay_case"]
    assert r["frames"] == 100
    assert r["objects"] >= 20
    assert r["max_position_error_m"] < 0.05
    assert r["ego_max_position_error_m"] < 0.05
    assert r["teleports"] == []
    assert r["released"] == {}


def check_replay_rejects_another_net() -> str:
    _, read = _record_via_mcap("two_lane_road", 1.0, 0)
    with SumoSim(SimConfig(net="intersection")) as sim:
        try:
            LogReplay(sim, read)
        except SimError as err:
            return str(err)
    return "accepted"


def test_replay_rejects_a_case_of_another_net() -> None:
    msg = run_isolated(check_replay_rejects_another_net)
    assert "two_lane_road" in msg
    assert "intersection" in msg


# --- release on two_lane_road -------------------------------------------------------------------


def measure_release_on_two_lane_road() -> dict:
    """Release a moving car with free road ahead and a parked car at frame K; follow both for 2 s."""
    K, steps = 30, 20
    _, case = _record_via_mcap("two_lane_road", 10.0, 0)
    o = case.objects
    candidates = [
        i for i, kind in enumerate(o.kinds)
        if kind == "vehicle" and o.valid[i, K - 1 : K + steps].all() and o.speed[i, K] > 2.0
        and _free_ahead(case, i, K) and 40.0 < o.x[i, K] < 560.0
    ]
    static = next(i for i, kind in enumerate(o.kinds) if kind == "static" and o.valid[i, K : K + steps].all())
    if not candidates:
        return {"candidate": None}
    car, parked = o.ids[candidates[0]], o.ids[static]
    out: dict = {"candidate": car, "log_speed": float(o.speed[candidates[0], K]), "parked": parked,
                 "parked_log": (float(o.x[static, K]), float(o.y[static, K]))}
    with SumoSim(SimConfig(net="two_lane_road", seed=0)) as sim:
        rep = LogReplay(sim, case)
        for k in range(K):
            rep.apply(k)
            sim.step()
        before = _track(sim, car)
        try:
            rep.release("no_such_object", K)
        except SimError as err:
            out["unknown_error"] = str(err)
        rep.release(car, K)
        rep.release(parked, K)
        out["released"] = sorted(rep.released)
        car_track, parked_track, teleports, collisions = [before], [], [], []
        for k in range(K, K + steps):
            rep.apply(k)
            sim.step()
            rep.measure(k, sim.snapshot())  # every other object is still on its log
            car_track.append(_track(sim, car))
            parked_track.append(_track(sim, parked))
            teleports.extend(sim.teleported_ids())
            collisions.extend((c.collider, c.victim) for c in sim.collisions())
        out["still_in_sim"] = car in sim.ts.vehicle.getIDList()
        out["lane"] = sim.ts.vehicle.getLaneID(car)
    out.update(car_track=car_track, parked_track=parked_track, teleports=teleports, collisions=collisions,
               replay_error_m=rep.errors.max_m)
    return out


@pytest.fixture(scope="module")
def released_road() -> dict:
    return run_isolated(measure_release_on_two_lane_road)


def _assert_no_jumps(track: list[tuple[float, float, float] | None], what: str) -> None:
    assert None not in track, f"{what} vanished"
    for a, b in itertools.pairwise(track):
        step_m = math.hypot(b[0] - a[0], b[1] - a[1])
        assert step_m <= max(a[2], b[2]) * DT + JUMP_SLACK_M, f"{what} jumped {step_m:.2f} m in one step"


def test_released_car_drives_on(released_road: dict) -> None:
    r = released_road
    assert r["candidate"] is not None, "no moving car with a free road ahead in the log"
    track = r["car_track"]
    assert None not in track
    _assert_no_jumps(track, r["candidate"])
    assert track[-1][2] > 0.0
    assert r["still_in_sim"]
    assert r["lane"] in ("AB_2", "BA_2")
    assert r["teleports"] == []
    assert not [c for c in r["collisions"] if r["candidate"] in c]
    # it drove on: 2 s at (about) its logged speed
    travelled = math.hypot(track[-1][0] - track[0][0], track[-1][1] - track[0][1])
    assert travelled > 0.5 * r["log_speed"] * 2.0
    assert r["replay_error_m"] < 0.05


def test_released_static_object_stays_put(released_road: dict) -> None:
    r = released_road
    assert r["parked"] not in r["released"]
    track = r["parked_track"]
    assert None not in track
    for x, y, speed in track:
        assert (x, y) == pytest.approx(r["parked_log"], abs=1e-6)
        assert speed == 0.0


def test_release_of_an_unknown_id_raises(released_road: dict) -> None:
    assert "no_such_object" in released_road["unknown_error"]


# --- release on intersection --------------------------------------------------------------------


def _junction_approach(case: Case, i: int) -> tuple[int, str, str] | None:
    """``(release frame, edge at release, edge where the log leaves the junction)`` for a vehicle
    that crosses the junction inside the log, released 1 s before it enters; None otherwise."""
    o = case.objects
    frames = np.flatnonzero(o.valid[i])
    edges = [nearest_lane(case.net, float(o.x[i, k]), float(o.y[i, k]), "passenger",
                          yaw=float(o.yaw[i, k])).edge_id for k in frames]
    inside = [n for n, e in enumerate(edges) if e.startswith(":")]
    if not inside or inside[0] < 10 or edges[-1].startswith(":"):
        return None
    k_release = int(frames[inside[0] - 10])
    start, later = edges[inside[0] - 10], edges[-1]
    if start.startswith(":") or later == start:
        return None
    return k_release, start, later


def measure_release_at_intersection() -> dict:
    """Release a car 1 s before it enters the junction and every walking pedestrian; follow them."""
    _, case = _record_via_mcap("intersection", 20.0, 1)
    o = case.objects
    approaches = {i: a for i, kind in enumerate(o.kinds)
                  if kind == "vehicle" and (a := _junction_approach(case, i))}
    if not approaches:
        return {"car": None}
    i_car, (K, start_edge, later_edge) = min(approaches.items(), key=lambda item: item[1][0])
    car = o.ids[i_car]
    walkers = [o.ids[i] for i, kind in enumerate(o.kinds)
               if kind == "pedestrian" and o.valid[i, K - 1 : K + 50].all() and o.speed[i, K] > 0.5]
    out: dict = {"car": car, "K": K, "start_edge": start_edge, "later_edge": later_edge, "walkers": walkers}
    with SumoSim(SimConfig(net="intersection", seed=1)) as sim:
        rep = LogReplay(sim, case)
        for k in range(K):
            rep.apply(k)
            sim.step()
        tracks = {oid: [_track(sim, oid)] for oid in [car, *walkers]}
        rep.release(car, K)
        for ped in walkers:
            rep.release(ped, K)
        roads, teleports = [], []
        for k in range(K, K + 150):
            if k < case.num_frames:
                rep.apply(k)
            sim.step()
            for oid, track in tracks.items():
                track.append(_track(sim, oid))
            roads.append(sim.ts.vehicle.getRoadID(car) if car in sim.ts.vehicle.getIDList() else "")
            teleports.extend(sim.teleported_ids())
        out["route"] = list(sim.ts.vehicle.getRoute(car)) if car in sim.ts.vehicle.getIDList() else []
    out.update(tracks=tracks, roads=roads, teleports=teleports)
    return out


@pytest.fixture(scope="module")
def released_junction() -> dict:
    return run_isolated(measure_release_at_intersection)


def test_car_released_before_the_junction_takes_its_logged_exit(released_junction: dict) -> None:
    r = released_junction
    assert r["car"] is not None, "no car crosses the junction in the log"
    assert r["start_edge"].endswith("2C")  # on an approach, not yet inside
    assert r["later_edge"] in r["route"]
    assert r["later_edge"] in r["roads"], f"{r['car']} drove {sorted(set(r['roads']))}, not {r['later_edge']}"
    track = r["tracks"][r["car"]]
    first_on_exit = r["roads"].index(r["later_edge"]) + 1
    assert None not in track[:first_on_exit]
    _assert_no_jumps(track[: first_on_exit + 1], r["car"])
    assert r["teleports"] == []


def test_released_pedestrians_keep_walking(released_junction: dict) -> None:
    r = released_junction
    assert r["walkers"], "no walking pedestrian at the release frame"
    for ped in r["walkers"]:
        track = r["tracks"][ped][:51]  # the release frame and 5 s after it
        assert None not in track, f"{ped} vanished within 5 s"
        _assert_no_jumps(track, ped)
        moved = math.hypot(track[-1][0] - track[0][0], track[-1][1] - track[0][1])
        assert moved > 1.0, f"{ped} moved only {moved:.2f} m in 5 s"
