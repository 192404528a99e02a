"""drarl_sumo.sim.control: remote-controlled objects stay where they are put; released ones drive on.

One real libsumo run on ``two_lane_road`` (600 m straight road, eastbound lane ``AB_2`` at
y = -1.6 m, sidewalk ``AB_0`` at y = -6.7 m) in a spawned process
(:func:`sumo_isolation.run_isolated`, as every SUMO test: libsumo is one simulation per process).
The child measures and returns plain data; the tests assert on it.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from sumo_isolation import run_isolated

from drarl_sumo.sim import control
from drarl_sumo.sim.geometry import sumo_from_pose

#: The promise of a placement: a controlled object's box centre is this close to it [m].
PLACE_TOLERANCE_M = 0.05
LANE_Y = -1.6  # centre of AB_2
SIDEWALK_Y = -6.7  # centre of AB_0
CONTROLLED_SPEED = 10.0  # [m/s] 1 m per 0.1 s step
LEAD_FRONT_X = 80.0  # a standing SUMO car ahead on the same lane


def control_run() -> dict:
    """Drive a vehicle and a person by hand, release both, and measure (in a spawned process)."""
    from drarl_sumo.errors import SimError
    from drarl_sumo.sim.session import SimConfig, SumoSim
    from drarl_sumo.sim.spawn import DriverParams, spawn_vehicle

    out: dict = {"errors": {}}
    with SumoSim(SimConfig(net="two_lane_road", seed=1)) as sim:
        ts = sim.ts
        spawn_vehicle(sim, "lead", ("AB",), None, depart_pos=LEAD_FRONT_X, depart_lane=2, depart_speed=0.0)
        ts.vehicle.setSpeed("lead", 0.0)  # it stands for the whole run
        control.add_controlled_vehicle(
            sim, "car", ("AB",), vtype="npc", kind="vehicle", length_m=4.5, width_m=1.8
        )
        control.add_controlled_person(sim, "walker", ("AB",), vtype="ped", kind="pedestrian")
        out["modes_controlled"] = (ts.vehicle.getSpeedMode("car"), ts.vehicle.getLaneChangeMode("car"))

        # controlled: the car at 10 m/s straight at the standing car (IDM would brake hard from
        # ~45 m on), the walker at 1 m/s along the sidewalk
        car_err, car_speed, walker_err = [], [], []
        x_car, x_walker = 20.0, 100.0
        for _ in range(26):
            control.place_vehicle(sim, "car", x_car, LANE_Y, 0.0, 4.5, keep_route=3)
            control.place_person(sim, "walker", x_walker, SIDEWALK_Y, 0.0, 0.3, keep_route=2)
            sim.step()
            snap = sim.snapshot()
            idx = snap.index()
            j, p = idx["car"], idx["walker"]
            car_err.append(math.hypot(snap.x[j] - x_car, snap.y[j] - LANE_Y))
            car_speed.append(float(snap.speed[j]))
            walker_err.append(math.hypot(snap.x[p] - x_walker, snap.y[p] - SIDEWALK_Y))
            x_car += CONTROLLED_SPEED * sim.dt
            x_walker += 1.0 * sim.dt
        out["car_err"], out["car_speed"], out["walker_err"] = car_err, car_speed, walker_err
        out["gap_at_release_m"] = (LEAD_FRONT_X - 4.5) - (x_car + 2.25)
        out["present"] = (control.vehicle_present(sim, "car"), control.vehicle_present(sim, "nobody"))

        # release: SUMO's models from the next step on
        driver = DriverParams(
            desired_speed_mps=13.0,
            delta=4.0,
            time_gap_s=1.5,
            jam_distance_m=2.0,
            max_accel_mps2=1.4,
            comfort_decel_mps2=2.0,
            politeness=0.5,
            lc_threshold_mps2=0.1,
        )
        control.release_vehicle(sim, "car", x_car, LANE_Y, 0.0, 4.5, params=driver)
        control.release_person(sim, "walker", ("AB",), -1.0, x_walker, SIDEWALK_Y, 0.0, 0.3, speed_mps=1.2)
        out["modes_released"] = (ts.vehicle.getSpeedMode("car"), ts.vehicle.getLaneChangeMode("car"))
        out["max_speed_released"] = ts.vehicle.getMaxSpeed("car")
        rel_speed, rel_front, walker_x, collisions = [], [], [], 0
        for _ in range(100):
            sim.step()
            snap = sim.snapshot()
            idx = snap.index()
            j, p = idx["car"], idx["walker"]
            rel_speed.append(float(snap.speed[j]))
            rel_front.append(float(snap.x[j] + 0.5 * snap.length[j]))
            walker_x.append(float(snap.x[p]))
            collisions += len(sim.collisions())
        out["rel_speed"], out["rel_front"], out["walker_x"] = rel_speed, rel_front, walker_x
        out["collisions"] = collisions
        out["route_after"] = list(ts.vehicle.getRoute("car"))

        # every SUMO-level failure is a SimError naming the object and the value
        for name, call in {
            "place": lambda: control.place_vehicle(sim, "ghost", 1.0, 2.0, 0.0, 4.5, keep_route=3),
            "add": lambda: control.add_controlled_vehicle(sim, "car", ("AB",), vtype="npc", kind="vehicle"),
            "route": lambda: control.release_vehicle(sim, "car", 1.0, LANE_Y, 0.0, 4.5, route=("BA",)),
            "person": lambda: control.place_person(sim, "nobody", 1.0, 2.0, 0.0, 0.3, keep_route=2),
        }.items():
            try:
                call()
                out["errors"][name] = None
            except SimError as err:
                out["errors"][name] = str(err)
    return out


@pytest.fixture(scope="module")
def run() -> dict:
    return run_isolated(control_run)


@pytest.mark.sumo
def test_a_controlled_vehicle_stays_where_it_is_placed_and_ignores_car_following(run: dict) -> None:
    assert run["modes_controlled"] == (control.SPEED_MODE_CONTROLLED, control.LANE_CHANGE_MODE_CONTROLLED)
    assert max(run["car_err"]) < PLACE_TOLERANCE_M
    # a standing car 30-55 m ahead: IDM would brake; SUMO only reports the placements' speed
    assert run["gap_at_release_m"] < 30.0
    assert run["car_speed"][2:] == pytest.approx([CONTROLLED_SPEED] * 24, abs=1e-6)
    assert max(run["walker_err"]) < PLACE_TOLERANCE_M
    assert run["present"] == (True, False)


@pytest.mark.sumo
def test_a_released_vehicle_drives_under_sumos_models(run: dict) -> None:
    assert run["modes_released"] == (control.SPEED_MODE_DEFAULT, control.LANE_CHANGE_MODE_DEFAULT)
    assert run["modes_released"] == (31, 1621)
    assert run["max_speed_released"] == pytest.approx(13.0)  # the sampled driver is applied
    speed = np.asarray(run["rel_speed"])
    # IDM brakes on its own for the standing car and stops behind it, without touching it
    assert speed[0] > 8.0
    assert speed[-1] < 0.1
    assert np.all(np.diff(speed) <= 1e-6)
    assert len(np.unique(np.round(speed, 3))) > 20
    assert max(run["rel_front"]) < LEAD_FRONT_X - 4.5
    assert run["collisions"] == 0
    assert run["route_after"] == ["AB"]


@pytest.mark.sumo
def test_a_released_person_keeps_walking(run: dict) -> None:
    x = np.asarray(run["walker_x"])
    assert np.all(np.diff(x) > 0.0)  # never frozen
    assert x[-1] - x[49] > 0.7 * 1.2 * 5.0  # near its speed over the last 5 s


@pytest.mark.sumo
def test_sumo_failures_name_the_object_and_the_value(run: dict) -> None:
    errors = run["errors"]
    assert "'ghost'" in errors["place"]
    assert "(1.0, 2.0)" in errors["place"]
    assert "'car'" in errors["add"]
    assert "['AB']" in errors["add"]
    assert "'car'" in errors["route"]
    assert "['BA']" in errors["route"]
    assert "'nobody'" in errors["person"]


@given(
    st.floats(-1e4, 1e4),
    st.floats(-1e4, 1e4),
    st.floats(-4 * math.pi, 4 * math.pi),
    st.floats(0.1, 20.0),
)
def test_front_bumper_pose_is_sumo_from_pose(x: float, y: float, yaw: float, length: float) -> None:
    xf, yf, angle = control.front_bumper_pose(x, y, yaw, length)
    ref = sumo_from_pose(x, y, yaw, length)
    assert (xf, yf, angle) == pytest.approx(tuple(float(v) for v in ref), abs=1e-9)
    assert 0.0 <= angle < 360.0


class _RecordingVehicles:
    """A stand-in for ``libsumo.vehicle`` that records ``moveToXY`` calls."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def moveToXY(self, *args: object, **kwargs: object) -> None:  # noqa: N802 - libsumo's name
        self.calls.append((args, kwargs))


@given(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4), st.floats(-4 * math.pi, 4 * math.pi))
def test_place_vehicle_sends_the_front_bumper_pose(x: float, y: float, yaw: float) -> None:
    vehicles = _RecordingVehicles()
    sim = SimpleNamespace(ts=SimpleNamespace(vehicle=vehicles))
    control.place_vehicle(sim, "v", x, y, yaw, 4.5, keep_route=3)  # type: ignore[arg-type]
    xf, yf, angle = control.front_bumper_pose(x, y, yaw, 4.5)
    assert vehicles.calls == [(("v", "", -1, xf, yf), {"angle": angle, "keepRoute": 3})]


def test_front_bumper_pose_just_past_north_is_0_not_360() -> None:
    just_past_north = math.nextafter(math.pi / 2, 4.0)  # 90 - degrees(yaw) = -1.4e-14
    assert control.front_bumper_pose(0.0, 0.0, just_past_north, 2.0)[2] == 0.0
    assert control.front_bumper_pose(0.0, 0.0, -1e-15, 2.0)[2] == pytest.approx(90.0)


def test_the_release_modes_are_still_importable_from_the_replay() -> None:
    from drarl_sumo.sim.replay import LANE_CHANGE_MODE_DEFAULT, SPEED_MODE_DEFAULT

    assert (SPEED_MODE_DEFAULT, LANE_CHANGE_MODE_DEFAULT) == (31, 1621)
