"""drarl_sumo.sim.replay: log replay stays on the log; released objects drive on under SUMO's models.

Cases are recorded with :func:`~drarl_sumo.sim.record.record_random_traffic`, written and read back
through :mod:`drarl_sumo.mcap_io`, and replayed in a fresh libsumo process
(:func:`sumo_isolation.run_isolated`). The step order is the one :class:`LogReplay` documents:
``apply(k)`` (or ``release(obj, k)``) -> ``sim.step()`` -> ``measure(k, sim.snapshot())``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from sumo_isolation import run_isolated

from drarl_sumo import mcap_io
from drarl_sumo.cases import Case, ObjectTracks, cases_equal
from drarl_sumo.errors import SimError
from drarl_sumo.sim.netgeom import nearest_lane
from drarl_sumo.sim.record import RecordConfig, record_random_traffic
from drarl_sumo.sim.replay import LogReplay, replay_case
from drarl_sumo.sim.session import SimConfig, SumoSim
from drarl_sumo.sim.spawn import DriverParams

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


def _with_gap(case: Case, start: int, stop: int) -> Case:
    """The case with every object unobserved in frames ``start..stop-1`` (occluded, say)."""
    o = case.objects
    valid = o.valid.copy()
    valid[:, start:stop] = False
    tracks = ObjectTracks(
        ids=o.ids,
        kinds=o.kinds,
        x=o.x,
        y=o.y,
        yaw=o.yaw,
        vx=o.vx,
        vy=o.vy,
        length_m=o.length_m,
        width_m=o.width_m,
        valid=valid,
    )
    return dataclasses.replace(case, objects=tracks).validate()


def _replay_all(case: Case, seed: int) -> tuple[LogReplay, list[str], list[str], list[list[str]]]:
    """Replay every frame; return the replay, missing-object errors, teleports, ids per frame."""
    with SumoSim(SimConfig(net=case.net, seed=seed)) as sim:
        rep = LogReplay(sim, case)
        missing: list[str] = []
        teleports: list[str] = []
        present: list[list[str]] = []
        for k in range(case.num_frames):
            rep.apply(k)
            sim.step()
            try:
                rep.measure(k, sim.snapshot())
            except SimError as err:
                missing.append(str(err))
            teleports.extend(sim.teleported_ids())
            present.append(list(sim.snapshot().ids))
    return rep, missing, teleports, present


def measure_replay_accuracy() -> dict:
    """Record 10 s of each net, round-trip it through MCAP, replay it; report the errors. Then
    replay it again with every object unobserved for 1 s in the middle."""
    out = {}
    for seed, net in enumerate(NETS):
        case, read = _record_via_mcap(net, 10.0, seed)
        rep, missing, teleports, _ = _replay_all(read, seed)
        gap_case = _with_gap(read, 40, 50)
        gap_rep, gap_missing, _, gap_present = _replay_all(gap_case, seed)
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
            "gap": {
                "max_m": gap_rep.errors.max_m,
                "missing": gap_missing,
                "replayed_objects": len(gap_rep.errors.max_by_object),
                "present_in_gap": sorted({oid for ids in gap_present[40:50] for oid in ids}),
                "present_after_gap": sorted(set(gap_present[50])),
            },
            "ids_at_50": sorted(read.objects.ids[i] for i in np.flatnonzero(read.objects.valid[:, 50])),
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
def test_objects_leave_and_come_back_with_their_log(accuracy: dict, net: str) -> None:
    r = accuracy[net]
    gap = r["gap"]
    assert gap["present_in_gap"] == [], "unobserved objects must not stay in SUMO"
    assert gap["present_after_gap"] == r["ids_at_50"]
    assert gap["missing"] == []
    assert gap["replayed_objects"] == r["objects"]
    assert gap["max_m"] < 0.05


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

#: Parameters for the released car: a desired speed it cannot have had in the log (lane limit 13.89).
RELEASE_DRIVER = DriverParams(
    desired_speed_mps=11.0,
    delta=4.0,
    time_gap_s=1.2,
    jam_distance_m=2.5,
    max_accel_mps2=2.0,
    comfort_decel_mps2=2.5,
    politeness=0.5,
    lc_threshold_mps2=0.1,
)


def measure_release_on_two_lane_road() -> dict:
    """At frame K release a moving car with free road ahead (with :data:`RELEASE_DRIVER`), every
    cyclist (SUMO defaults) and a parked car; follow them for 2 s."""
    K, steps = 30, 20
    _, case = _record_via_mcap("two_lane_road", 10.0, 0)
    o = case.objects
    candidates = [
        i
        for i, kind in enumerate(o.kinds)
        if kind == "vehicle"
        and o.valid[i, K - 1 : K + steps].all()
        and o.speed[i, K] > 2.0
        and _free_ahead(case, i, K)
        and 40.0 < o.x[i, K] < 560.0
    ]
    if not candidates:
        return {"car": None}
    static = next(i for i, kind in enumerate(o.kinds) if kind == "static" and o.valid[i, K : K + steps].all())
    car, parked = o.ids[candidates[0]], o.ids[static]
    bikes = [
        o.ids[i] for i, kind in enumerate(o.kinds) if kind == "cyclist" and o.valid[i, K - 1 : K + 1].all()
    ]
    out: dict = {
        "car": car,
        "bikes": bikes,
        "log_speed": float(o.speed[candidates[0], K]),
        "parked": parked,
        "parked_log": (float(o.x[static, K]), float(o.y[static, K])),
        "unknown_error": None,
    }
    with SumoSim(SimConfig(net="two_lane_road", seed=0)) as sim:
        rep = LogReplay(sim, case)
        for k in range(K):
            rep.apply(k)
            sim.step()
        tracks = {oid: [_track(sim, oid)] for oid in [car, *bikes, parked]}
        try:
            rep.release("no_such_object", K)
        except SimError as err:
            out["unknown_error"] = str(err)
        rep.release(car, K, RELEASE_DRIVER)
        for bike in bikes:
            rep.release(bike, K)
        rep.release(parked, K)
        out["released"] = sorted(rep.released)
        teleports, collisions = [], []
        for k in range(K, K + steps):
            rep.apply(k)
            sim.step()
            rep.measure(k, sim.snapshot())  # every other object is still on its log
            for oid, track in tracks.items():
                track.append(_track(sim, oid))
            teleports.extend(sim.teleported_ids())
            collisions.extend((c.collider, c.victim) for c in sim.collisions())
        ids = sim.ts.vehicle.getIDList()
        out["still_in_sim"] = {oid: oid in ids for oid in [car, *bikes]}
        out["lanes"] = {oid: sim.ts.vehicle.getLaneID(oid) for oid in [car, *bikes] if oid in ids}
        out["car_max_speed"] = sim.ts.vehicle.getMaxSpeed(car)
        out["car_min_gap"] = sim.ts.vehicle.getMinGap(car)
    out.update(tracks=tracks, teleports=teleports, collisions=collisions, replay_error_m=rep.errors.max_m)
    return out


@pytest.fixture(scope="module")
def released_road() -> dict:
    return run_isolated(measure_release_on_two_lane_road)


def _assert_no_jumps(track: list[tuple[float, float, float] | None], what: str) -> None:
    assert None not in track, f"{what} vanished"
    for a, b in itertools.pairwise(track):
        step_m = math.hypot(b[0] - a[0], b[1] - a[1])
        assert step_m <= max(a[2], b[2]) * DT + JUMP_SLACK_M, f"{what} jumped {step_m:.2f} m in one step"


def _travelled(track: list[tuple[float, float, float]]) -> float:
    return math.hypot(track[-1][0] - track[0][0], track[-1][1] - track[0][1])


def test_released_car_drives_on(released_road: dict) -> None:
    r = released_road
    car = r["car"]
    assert car is not None, "no moving car with a free road ahead in the log"
    track = r["tracks"][car]
    assert len(track) == 21
    _assert_no_jumps(track, car)
    assert track[-1][2] > 0.0
    assert r["still_in_sim"][car]
    assert r["lanes"][car] in ("AB_2", "BA_2")
    assert r["teleports"] == []
    assert not [c for c in r["collisions"] if car in c]
    # it drove on: 2 s at (about) its logged speed
    assert _travelled(track) > 0.5 * r["log_speed"] * 2.0
    assert r["replay_error_m"] < 0.05  # and the objects still replayed stayed on their log


def test_released_car_takes_the_given_driver(released_road: dict) -> None:
    r = released_road
    assert r["car_max_speed"] == pytest.approx(RELEASE_DRIVER.desired_speed_mps)
    assert r["car_min_gap"] == pytest.approx(RELEASE_DRIVER.jam_distance_m)
    assert max(p[2] for p in r["tracks"][r["car"]]) <= RELEASE_DRIVER.desired_speed_mps + 0.01


def test_released_cyclists_ride_on(released_road: dict) -> None:
    r = released_road
    assert r["bikes"], "no cyclist at the release frame"
    for bike in r["bikes"]:
        track = r["tracks"][bike]
        _assert_no_jumps(track, bike)
        assert r["still_in_sim"][bike]
        assert r["lanes"][bike] in ("AB_2", "BA_2")
        assert track[-1][2] > 0.0
        assert _travelled(track) > 1.0


def test_released_static_object_stays_put(released_road: dict) -> None:
    r = released_road
    assert r["parked"] not in r["released"]
    track = r["tracks"][r["parked"]]
    assert None not in track
    for x, y, speed in track:
        assert (x, y) == pytest.approx(r["parked_log"], abs=1e-6)
        assert speed == 0.0


def test_release_of_an_unknown_id_raises(released_road: dict) -> None:
    msg = released_road["unknown_error"]
    assert msg is not None, "release of an unknown id did not raise SimError"
    assert "no_such_object" in msg


def measure_release_on_first_appearance() -> dict:
    """Release a car in the very frame it first appears (it drives into the net at speed)."""
    _, case = _record_via_mcap("two_lane_road", 10.0, 0)
    o = case.objects
    first = o.first_frames()
    late = [
        i
        for i, kind in enumerate(o.kinds)
        if kind == "vehicle" and 0 < first[i] < case.num_frames - 10 and o.speed[i, first[i]] > 5.0
    ]
    if not late:
        return {"car": None}
    i = late[0]
    car, K = o.ids[i], int(first[i])
    speeds = []
    with SumoSim(SimConfig(net="two_lane_road", seed=0)) as sim:
        rep = LogReplay(sim, case)
        for k in range(K):
            rep.apply(k)
            sim.step()
        rep.release(car, K)
        for k in range(K, K + 10):
            rep.apply(k)
            sim.step()
            p = _track(sim, car)
            speeds.append(None if p is None else p[2])
    return {"car": car, "K": K, "log_speed": float(o.speed[i, K]), "speeds": speeds}


def test_car_released_as_it_appears_keeps_its_logged_speed() -> None:
    r = run_isolated(measure_release_on_first_appearance)
    assert r["car"] is not None, "no car enters the net during the log"
    assert None not in r["speeds"]
    # no car loses 10 m/s in 0.1 s: the first speed SUMO gives it is (about) the logged one
    assert r["speeds"][0] == pytest.approx(r["log_speed"], abs=1.0)


# --- release on intersection --------------------------------------------------------------------


def _junction_crossing(case: Case, i: int, offset: int) -> tuple[int, str, str] | None:
    """``(release frame, edge at release, edge where the log leaves the junction)`` for a vehicle
    that crosses the junction inside the log, released ``offset`` frames after it enters (before
    it, when negative); None when the vehicle does not fit."""
    o = case.objects
    frames = np.flatnonzero(o.valid[i])
    edges = [
        nearest_lane(
            case.net, float(o.x[i, k]), float(o.y[i, k]), "passenger", yaw=float(o.yaw[i, k])
        ).edge_id
        for k in frames
    ]
    inside = [n for n, e in enumerate(edges) if e.startswith(":")]
    if not inside or edges[-1].startswith(":"):
        return None
    n = inside[0] + offset
    if not 1 <= n < len(frames):
        return None
    start, later = edges[n], edges[-1]
    if later == start or start.startswith(":") != (offset >= 0):
        return None
    return int(frames[n]), start, later


def _release_plan(case: Case) -> dict[str, tuple[int, str, str]]:
    """The earliest car to release 1 s before the junction and, another one, 0.3 s inside it."""
    o = case.objects
    vehicles = [i for i, kind in enumerate(o.kinds) if kind == "vehicle"]
    plan: dict[str, tuple[int, str, str]] = {}
    for offset in (-10, 3):
        fits = [
            (c, o.ids[i])
            for i in vehicles
            if o.ids[i] not in plan and (c := _junction_crossing(case, i, offset))
        ]
        if fits:
            crossing, first = min(fits)
            plan[first] = crossing
    return plan


def measure_release_at_intersection() -> dict:
    """Release one car 1 s before it enters the junction, another 0.3 s after it entered, and every
    pedestrian walking at the first release; follow them."""
    _, case = _record_via_mcap("intersection", 20.0, 1)
    o = case.objects
    plan = _release_plan(case)
    if not plan:
        return {"cars": {}}
    K = min(k for k, _, _ in plan.values())
    walkers = [
        o.ids[i]
        for i, kind in enumerate(o.kinds)
        if kind == "pedestrian" and o.valid[i, K - 1 : K + 50].all() and o.speed[i, K] > 0.5
    ]
    cars = {
        car: {"K": k, "start_edge": start, "later_edge": later, "roads": []}
        for car, (k, start, later) in plan.items()
    }
    tracks: dict[str, list] = {oid: [] for oid in [*cars, *walkers]}
    teleports: list[str] = []
    with SumoSim(SimConfig(net="intersection", seed=1)) as sim:
        rep = LogReplay(sim, case)
        last = max(c["K"] for c in cars.values()) + 150
        for k in range(last):
            for car, c in cars.items():
                if k == c["K"]:
                    rep.release(car, k)
            if k == K:
                for ped in walkers:
                    rep.release(ped, k)
            if k < case.num_frames:
                rep.apply(k)
            sim.step()
            ids = set(sim.ts.vehicle.getIDList())
            for oid, track in tracks.items():
                track.append(_track(sim, oid))
            for car, c in cars.items():
                if k == c["K"]:  # the route it was given on release
                    c["route"] = list(sim.ts.vehicle.getRoute(car)) if car in ids else []
                if k >= c["K"]:
                    c["roads"].append(sim.ts.vehicle.getRoadID(car) if car in ids else "")
            teleports.extend(sim.teleported_ids())
    for car, c in cars.items():
        c["track"] = tracks[car][c["K"] - 1 :]  # from the last replayed frame on
    return {
        "cars": cars,
        "walkers": walkers,
        "K": K,
        "walker_tracks": {p: tracks[p][K - 1 :] for p in walkers},
        "teleports": teleports,
    }


@pytest.fixture(scope="module")
def released_junction() -> dict:
    return run_isolated(measure_release_at_intersection)


def test_cars_released_at_the_junction_take_their_logged_exit(released_junction: dict) -> None:
    r = released_junction
    cars = r["cars"]
    assert len(cars) == 2, "need a car before and a car inside the junction in the log"
    starts = sorted(c["start_edge"] for c in cars.values())
    assert starts[0].startswith(":")  # one released inside the junction
    assert starts[1].endswith("2C")  # one on an approach, not yet inside
    for car, c in cars.items():
        assert c["later_edge"] in c["route"], car
        assert c["later_edge"] in c["roads"], f"{car} drove {sorted(set(c['roads']))}, not {c['later_edge']}"
        on_exit = c["roads"].index(c["later_edge"])
        assert "" not in c["roads"][: on_exit + 1], f"{car} left the simulation before its exit edge"
        _assert_no_jumps(c["track"][: on_exit + 2], car)
    assert r["teleports"] == []


def test_released_pedestrians_keep_walking(released_junction: dict) -> None:
    r = released_junction
    assert r["walkers"], "no walking pedestrian at the release frame"
    for ped in r["walkers"]:
        track = r["walker_tracks"][ped][:51]  # the release frame and 5 s after it
        assert len(track) == 51
        _assert_no_jumps(track, ped)  # and never vanished
        moved = _travelled(track)
        assert moved > 1.0, f"{ped} moved only {moved:.2f} m in 5 s"


#: Dead-end nodes of the intersection's arms, where the sidewalks of an arm join.
DEAD_ENDS = ((-150.0, 0.0), (150.0, 0.0), (0.0, -150.0), (0.0, 150.0))


def _heading_for_a_dead_end(case: Case, i: int, k: int, within_m: float = 12.0) -> bool:
    o = case.objects
    here = np.array([o.x[i, k], o.y[i, k]])
    heading = np.array([math.cos(o.yaw[i, k]), math.sin(o.yaw[i, k])])
    return any(
        np.linalg.norm(end - here) < within_m and (end - here) @ heading > 0.0
        for end in map(np.asarray, DEAD_ENDS)
    )


def measure_release_towards_a_dead_end(seeds: list[int]) -> list[dict]:
    """Release every pedestrian of the intersection logs (20 s, ``seeds``) at the first frame it
    walks towards a dead end; report how long it stays in the simulation (at most 5 s)."""
    out = []
    for seed in seeds:
        _, case = _record_via_mcap("intersection", 20.0, seed)
        o = case.objects
        for i, kind in enumerate(o.kinds):
            if kind != "pedestrian":
                continue
            frames = [
                k
                for k in range(1, case.num_frames - 50)
                if o.valid[i, k - 1 : k + 51].all()
                and o.speed[i, k] > 0.5
                and _heading_for_a_dead_end(case, i, k)
            ]
            if not frames:
                continue
            K, ped = frames[0], o.ids[i]
            with SumoSim(SimConfig(net="intersection", seed=seed)) as sim:
                rep = LogReplay(sim, case)
                for k in range(K):
                    rep.apply(k)
                    sim.step()
                rep.release(ped, K)
                steps_present = 0
                for k in range(K, K + 50):
                    rep.apply(k)
                    sim.step()
                    if _track(sim, ped) is None:
                        break
                    steps_present += 1
            out.append({"seed": seed, "ped": ped, "K": K, "steps_present": steps_present})
    return out


def test_pedestrian_released_towards_a_dead_end_keeps_walking() -> None:
    runs = run_isolated(measure_release_towards_a_dead_end, [0, 1, 2])
    assert runs, "no pedestrian walks towards a dead end in the logs"
    vanished = [r for r in runs if r["steps_present"] < 50]
    assert not vanished, f"released pedestrians left the simulation within 5 s: {vanished}"
