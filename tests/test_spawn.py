"""drarl_sumo.sim.spawn and drarl_sumo.sim.traffic: sampled drivers and what SUMO makes of them.

Sampling is pure; every libsumo run happens in a fresh process (:func:`sumo_isolation.run_isolated`).
"""

from __future__ import annotations

import dataclasses
from collections import Counter

import numpy as np
import pytest
from sumo_isolation import run_isolated

from drarl_sumo.errors import ConfigError
from drarl_sumo.sim.geometry import box_distance
from drarl_sumo.sim.session import SimConfig, Snapshot, SumoSim
from drarl_sumo.sim.spawn import (
    DriverParamRanges,
    DriverParams,
    ParamRange,
    VulnerableParamRanges,
    apply_driver_params,
    spawn_debris,
    spawn_parked_car,
    spawn_vehicle,
)
from drarl_sumo.sim.traffic import RandomTraffic, TrafficConfig

#: A driver unlike the vType defaults in every parameter SUMO can be asked about.
DRIVER = DriverParams(
    desired_speed_mps=9.0,
    delta=4.0,
    time_gap_s=1.7,
    jam_distance_m=3.5,
    max_accel_mps2=1.9,
    comfort_decel_mps2=2.3,
    politeness=0.3,
    lc_threshold_mps2=0.2,
)


def _box(snap: Snapshot, j: int) -> tuple[float, ...]:
    """``(x, y, yaw, length, width)`` of row ``j``."""
    return tuple(float(getattr(snap, name)[j]) for name in ("x", "y", "yaw", "length", "width"))


# --- sampling (pure) ----------------------------------------------------------------------------


def test_sampled_driver_params_are_within_their_ranges() -> None:
    ranges = DriverParamRanges()
    rng = np.random.default_rng(0)
    draws = [ranges.sample(rng) for _ in range(2000)]
    for f in dataclasses.fields(DriverParams):
        r: ParamRange = getattr(ranges, f.name)
        values = np.array([getattr(p, f.name) for p in draws])
        assert np.all(values >= r.low), f.name
        assert np.all(values <= r.high), f.name
        if r.rel_std == 0.0:
            assert np.all(values == r.mean), f.name
        else:
            # a real spread on both sides of the nominal value
            assert np.mean(values < r.mean) > 0.2, f.name
            assert np.mean(values > r.mean) > 0.2, f.name
    # nobody drives backwards or brakes with a negative deceleration
    assert min(p.desired_speed_mps for p in draws) >= 3.0
    assert min(p.max_accel_mps2 for p in draws) > 0.0


def test_same_seed_gives_the_same_drivers() -> None:
    ranges = DriverParamRanges()

    def draws(seed: int) -> list[DriverParams]:
        rng = np.random.default_rng(seed)
        return [ranges.sample(rng) for _ in range(20)]

    assert draws(42) == draws(42)
    assert draws(43) != draws(42)


def test_vulnerable_speeds_are_within_their_ranges() -> None:
    ranges = VulnerableParamRanges()
    rng = np.random.default_rng(5)
    peds = np.array([ranges.pedestrian_speed_mps.sample(rng) for _ in range(500)])
    bikes = np.array([ranges.cyclist_speed_mps.sample(rng) for _ in range(500)])
    assert 0.8 <= peds.min() <= peds.max() <= 1.8
    assert 2.5 <= bikes.min() <= bikes.max() <= 6.5
    assert bikes.mean() > 2.0 * peds.mean()


def test_param_range_rejects_inconsistent_bounds() -> None:
    with pytest.raises(ConfigError, match="ParamRange"):
        ParamRange(5.0, 0.1, 6.0, 10.0)
    with pytest.raises(ConfigError, match="rel_std"):
        ParamRange(5.0, -0.1)


def test_param_range_clips_when_redraws_fail() -> None:
    # a window far in the tail: 64 redraws fail, the clipped draw still respects the bounds
    r = ParamRange(1.0, 0.01, 1.0, 1.0 + 1e-12)
    rng = np.random.default_rng(0)
    assert all(1.0 <= r.sample(rng) <= 1.0 + 1e-12 for _ in range(20))


# --- behaviour in SUMO (isolated) ---------------------------------------------------------------


def measure_followers_behind_debris() -> dict:
    """Two IDM followers drive up to debris on the intersection's driving lanes: ``plain`` (vType
    defaults) behind debris on W2C_1, ``tuned`` (:data:`DRIVER`) behind debris on E2C_1."""
    with SumoSim(SimConfig(net="intersection", seed=0)) as sim:
        spawn_debris(sim, "debris_w", "W2C", 1, 100.0)
        spawn_debris(sim, "debris_e", "E2C", 1, 100.0)
        spawn_vehicle(sim, "plain", ("W2C", "C2E"), depart_pos=5.0, depart_lane=1)
        spawn_vehicle(sim, "tuned", ("E2C", "C2W"), depart_pos=5.0, depart_lane=1, depart_speed=0.0)
        apply_driver_params(sim, "tuned", DRIVER)
        sim.step()
        v = sim.ts.vehicle
        getters = {
            "max_speed": v.getMaxSpeed("tuned"),
            "tau": v.getTau("tuned"),
            "min_gap": v.getMinGap("tuned"),
            "accel": v.getAccel("tuned"),
            "decel": v.getDecel("tuned"),
            "lc_cooperative": float(v.getParameter("tuned", "laneChangeModel.lcCooperative")),
            "lc_speed_gain": float(v.getParameter("tuned", "laneChangeModel.lcSpeedGain")),
            "plain_min_gap": v.getMinGap("plain"),
            "plain_tau": v.getTau("plain"),
        }
        gaps: dict[str, list[float]] = {"plain": [], "tuned": []}
        speeds: dict[str, list[float]] = {"plain": [], "tuned": []}
        debris_x: list[float] = []
        collisions = []
        kinds = {}
        for _ in range(600):
            sim.step()
            snap = sim.snapshot()
            idx = snap.index()
            kinds = dict(zip(snap.ids, snap.kinds, strict=True))
            collisions.extend(c.type for c in sim.collisions())
            for car, debris in (("plain", "debris_w"), ("tuned", "debris_e")):
                a, b = idx[car], idx[debris]
                gaps[car].append(float(box_distance(_box(snap, a), _box(snap, b))))
                speeds[car].append(float(snap.speed[a]))
            debris_x.append(float(snap.x[idx["debris_w"]]))
    return {
        "getters": getters,
        "gaps": gaps,
        "speeds": speeds,
        "collisions": collisions,
        "kinds": kinds,
        "debris_x": debris_x,
    }


@pytest.fixture(scope="module")
def followers() -> dict:
    return run_isolated(measure_followers_behind_debris)


@pytest.mark.sumo
def test_idm_follower_stops_behind_debris(followers: dict) -> None:
    assert followers["collisions"] == []
    assert followers["kinds"]["debris_w"] == "static"
    assert followers["kinds"]["plain"] == "vehicle"
    for car in ("plain", "tuned"):
        gaps, speeds = np.array(followers["gaps"][car]), np.array(followers["speeds"][car])
        assert gaps.min() > 0.5, car
        assert speeds[-50:].max() < 0.05, f"{car} does not come to rest"
        assert gaps[0] > 50.0, car  # it really drove up to the debris
    # the debris stands still once it has reached its stop (0.4 m from where it is inserted)
    debris_x = np.array(followers["debris_x"][20:])
    assert np.ptp(debris_x) < 1e-6


@pytest.mark.sumo
def test_driver_params_reach_sumo(followers: dict) -> None:
    g = followers["getters"]
    assert g["max_speed"] == pytest.approx(DRIVER.desired_speed_mps)
    assert g["tau"] == pytest.approx(DRIVER.time_gap_s)
    assert g["min_gap"] == pytest.approx(DRIVER.jam_distance_m)
    assert g["accel"] == pytest.approx(DRIVER.max_accel_mps2)
    assert g["decel"] == pytest.approx(DRIVER.comfort_decel_mps2)
    assert g["lc_cooperative"] == pytest.approx(DRIVER.politeness)
    assert g["lc_speed_gain"] == pytest.approx(0.1 / DRIVER.lc_threshold_mps2)
    assert (g["plain_min_gap"], g["plain_tau"]) != (g["min_gap"], g["tau"])
    # and they shape the motion: the tuned driver never exceeds its desired speed and stands its
    # own jam distance behind the debris, the plain one its vType's 2 m
    assert max(followers["speeds"]["tuned"]) <= DRIVER.desired_speed_mps + 0.01
    assert max(followers["speeds"]["plain"]) > DRIVER.desired_speed_mps + 1.0
    assert followers["gaps"]["tuned"][-1] == pytest.approx(DRIVER.jam_distance_m, abs=0.3)
    assert followers["gaps"]["plain"][-1] == pytest.approx(g["plain_min_gap"], abs=0.3)


def measure_parked_car_and_through_traffic() -> dict:
    """A car parked in pa_AB_0 (x 100..160) on two_lane_road while a car drives the whole of AB."""
    with SumoSim(SimConfig(net="two_lane_road", seed=0)) as sim:
        spawn_parked_car(sim, "parked", "pa_AB_0")
        spawn_vehicle(sim, "thru", ("AB",), depart_pos=0.0, depart_lane=2)
        parked, thru, gaps = [], [], []
        for _ in range(500):
            sim.step()
            snap = sim.snapshot()
            idx = snap.index()
            if "parked" in idx:
                j = idx["parked"]
                parked.append(
                    (
                        snap.time_s,
                        float(snap.x[j]),
                        float(snap.y[j]),
                        float(snap.speed[j]),
                        sim.ts.vehicle.getLaneID("parked"),
                        snap.kinds[j],
                    )
                )
            if "thru" in idx:
                j = idx["thru"]
                thru.append(
                    (
                        snap.time_s,
                        float(snap.x[j]),
                        float(snap.y[j]),
                        float(snap.speed[j]),
                        sim.ts.vehicle.getLaneID("thru"),
                    )
                )
                if "parked" in idx:
                    gaps.append(float(box_distance(_box(snap, j), _box(snap, idx["parked"]))))
            assert not sim.collisions()
    return {"parked": parked, "thru": thru, "gaps": gaps}


@pytest.mark.sumo
def test_parked_car_stands_beside_the_road_while_traffic_passes() -> None:
    out = run_isolated(measure_parked_car_and_through_traffic)
    parked = [p for p in out["parked"] if p[0] >= 0.2]  # parked from the second step on
    assert len(parked) > 400
    xs = np.array([p[1] for p in parked])
    ys = np.array([p[2] for p in parked])
    assert np.ptp(xs) < 1e-6, "the parked car moved"
    assert np.ptp(ys) < 1e-6, "the parked car moved"
    assert 100.0 <= xs[0] <= 160.0
    assert ys[0] == pytest.approx(-4.45, abs=0.05)  # on the parking strip, off the driving lane
    assert all(p[3] == 0.0 and p[4] == "" and p[5] == "static" for p in parked)
    thru = out["thru"]
    assert {t[4] for t in thru} == {"AB_2"}
    assert thru[-1][1] > 200.0, "the through car did not get past the parking area"
    assert min(t[3] for t in thru) > 13.0, "the through car slowed down for a parked car"
    assert min(out["gaps"]) > 0.5


def measure_random_traffic(net: str, seed: int, config: TrafficConfig, seconds: float = 120.0) -> dict:
    """Counts per kind in every step, and the ids and centres at a few times."""
    counts: list[dict[str, int]] = []
    samples: dict[str, list] = {}
    collisions = 0
    teleports = 0
    with SumoSim(SimConfig(net=net, seed=seed)) as sim:
        traffic = RandomTraffic(sim, config, np.random.default_rng(seed))
        for k in range(round(seconds / sim.dt)):
            traffic.step()
            sim.step()
            snap = sim.snapshot()
            counts.append(dict(Counter(snap.kinds)))
            collisions += len(sim.collisions())
            teleports += len(sim.teleported_ids())
            if k % 100 == 99:
                samples[f"{snap.time_s:.1f}"] = [
                    (oid, round(float(snap.x[j]), 6), round(float(snap.y[j]), 6))
                    for j, oid in enumerate(snap.ids)
                ]
    return {"counts": counts, "samples": samples, "collisions": collisions, "teleports": teleports}


def measure_random_traffic_runs() -> dict:
    small = TrafficConfig(vehicles=4, cyclists=1, pedestrians=3, parked_cars=3, max_new_per_check=1)
    return {
        "intersection": measure_random_traffic("intersection", 0, TrafficConfig()),
        "two_lane_road": measure_random_traffic("two_lane_road", 0, TrafficConfig()),
        "two_lane_road_small": measure_random_traffic("two_lane_road", 1, small),
        "repeat": measure_random_traffic("two_lane_road", 0, TrafficConfig(), seconds=30.0),
        "other_seed": measure_random_traffic("two_lane_road", 3, TrafficConfig(), seconds=30.0),
    }


@pytest.fixture(scope="module")
def traffic_runs() -> dict:
    return run_isolated(measure_random_traffic_runs)


_RUNS = [
    ("intersection", TrafficConfig()),
    ("two_lane_road", TrafficConfig()),
    (
        "two_lane_road_small",
        TrafficConfig(vehicles=4, cyclists=1, pedestrians=3, parked_cars=3, max_new_per_check=1),
    ),
]


@pytest.mark.sumo
@pytest.mark.parametrize(("run", "cfg"), _RUNS, ids=[r for r, _ in _RUNS])
def test_random_traffic_keeps_populations_near_their_targets(
    traffic_runs: dict, run: str, cfg: TrafficConfig
) -> None:
    out = traffic_runs[run]
    counts = out["counts"]
    assert len(counts) == 1200
    has_parking = run.startswith("two_lane_road")
    warm = round(40.0 / 0.1)  # populations fill up with at most max_new_per_check per second
    targets = {"vehicle": cfg.vehicles, "cyclist": cfg.cyclists, "pedestrian": cfg.pedestrians}
    for kind, target in targets.items():
        series = np.array([c.get(kind, 0) for c in counts])
        assert series.max() <= target + cfg.max_new_per_check, kind
        assert series[warm:].min() >= 1, f"{run}: {kind} ran dry"
        assert series[warm:].mean() >= 0.8 * target, f"{run}: {kind} mean {series[warm:].mean()}"
    parked = np.array([c.get("static", 0) for c in counts])
    assert np.all(parked[5:] == (cfg.parked_cars if has_parking else 0))
    assert out["collisions"] == 0
    assert out["teleports"] == 0


@pytest.mark.sumo
def test_random_traffic_same_seed_same_objects(traffic_runs: dict) -> None:
    full, repeat = traffic_runs["two_lane_road"], traffic_runs["repeat"]
    assert repeat["samples"]
    for time_s, objects in repeat["samples"].items():
        assert full["samples"][time_s] == objects, f"differs at t = {time_s} s"
    other = traffic_runs["other_seed"]
    assert other["samples"] != repeat["samples"]


def measure_debris(steps: int = 20) -> dict:
    """Debris on W2C_1 at lane position 100 m: its centre and speed in every step."""
    with SumoSim(SimConfig(net="intersection", seed=0)) as sim:
        spawn_debris(sim, "debris", "W2C", 1, 100.0)
        xs, speeds = [], []
        for _ in range(steps):
            sim.step()
            snap = sim.snapshot()
            j = snap.index()["debris"]
            xs.append(float(snap.x[j]))
            speeds.append(float(snap.speed[j]))
        lane_pos = sim.ts.vehicle.getLanePosition("debris")
    return {"x": xs, "speed": speeds, "lane_pos": lane_pos}


@pytest.mark.sumo
def test_debris_is_still_from_its_first_step() -> None:
    out = run_isolated(measure_debris)
    assert max(out["speed"]) == 0.0
    assert np.ptp(out["x"]) < 1e-6


@pytest.mark.parametrize(
    ("field", "value"),
    [("vehicles", -1), ("pedestrians", -2), ("max_new_per_check", -1), ("check_interval_s", 0.0)],
)
def test_traffic_config_rejects_bad_values(field: str, value: float) -> None:
    with pytest.raises(ConfigError, match=field):
        TrafficConfig(**{field: value})
