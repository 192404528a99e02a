"""drarl_sumo.sim.session: the start command, the one-simulation-per-process guard, snapshots.

Every libsumo run happens in a fresh process (:func:`sumo_isolation.run_isolated`).
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from sumo_isolation import run_isolated

from drarl_sumo import nets
from drarl_sumo.errors import ConfigError, SimError
from drarl_sumo.sim.session import VTYPES_FILE, SimConfig, SumoSim


def _option(argv: list[str], name: str) -> str:
    """Value that follows option ``name`` in an argv list."""
    assert argv.count(name) == 1, f"{name} given {argv.count(name)} times in {argv}"
    return argv[argv.index(name) + 1]


# --- start command (no SUMO needed) -------------------------------------------------------------


def test_argv_has_the_native_step_collision_options_and_files() -> None:
    argv = SimConfig(net="two_lane_road", seed=7).argv()
    assert Path(argv[0]).name == "sumo"
    assert _option(argv, "--step-length") == "0.1"
    assert _option(argv, "--seed") == "7"
    assert _option(argv, "--collision.action") == "warn"
    assert _option(argv, "--collision.check-junctions") == "true"
    assert float(_option(argv, "--collision.mingap-factor")) == 0.0
    assert float(_option(argv, "--time-to-teleport")) < 0.0  # objects never jump
    info = nets.get_net("two_lane_road")
    assert Path(_option(argv, "--net-file")) == info.net_file
    additional = [Path(p) for p in _option(argv, "--additional-files").split(",")]
    assert VTYPES_FILE in additional
    assert set(info.additional_files) <= set(additional)  # the parking areas
    assert all(p.is_file() for p in additional)


def test_argv_passes_extra_files_and_options() -> None:
    cfg = SimConfig(
        net="intersection",
        additional_files=("/tmp/x.add.xml",),
        extra_args=("--begin", "5"),
        collision_action="remove",
    )
    argv = cfg.argv()
    assert "/tmp/x.add.xml" in _option(argv, "--additional-files").split(",")
    assert _option(argv, "--collision.action") == "remove"
    assert argv[-2:] == ["--begin", "5"]


def test_unknown_net_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="no_such_net"):
        SimConfig(net="no_such_net").argv()
    with pytest.raises(ConfigError, match="no_such_net"):
        SumoSim(SimConfig(net="no_such_net"))


@pytest.mark.parametrize(
    ("field", "value"),
    [("step_length_s", 0.0), ("step_length_s", 2.0), ("collision_action", "explode"), ("backend", "carla")],
)
def test_bad_config_values_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=field):
        SimConfig(net="intersection", **{field: value})


# --- running SUMO (isolated) --------------------------------------------------------------------


def check_one_simulation_per_process() -> dict:
    """Open a sim, try a second one, close, open again; report what happened."""
    out: dict = {}
    first = SumoSim(SimConfig(net="intersection", seed=1))
    with first:
        for _ in range(5):
            first.step()
        try:
            with SumoSim(SimConfig(net="two_lane_road")):
                out["second"] = "opened"
        except SimError as err:
            out["second"] = f"SimError: {err}"
        # the refused start must not have replaced the running simulation
        out["first_time_after_refusal"] = first.time_s
        first.step()
        out["first_time_after_step"] = first.time_s
        out["dt"] = first.dt
        out["delta_t"] = first.ts.simulation.getDeltaT()
        first.close()  # idempotent with the context exit
    with pytest.raises(SimError, match="not running"):
        first.ts  # noqa: B018
    with SumoSim(SimConfig(net="two_lane_road")) as again:
        again.step()
        out["again_time"] = again.time_s
        out["again_edges"] = sorted(e for e in again.ts.edge.getIDList() if not e.startswith(":"))
    return out


@pytest.mark.sumo
def test_one_simulation_per_process() -> None:
    out = run_isolated(check_one_simulation_per_process)
    assert out["second"].startswith("SimError: ")
    msg = out["second"]
    assert "already open" in msg
    assert "one simulation per process" in msg
    assert out["first_time_after_refusal"] == pytest.approx(0.5)
    assert out["first_time_after_step"] == pytest.approx(0.6)
    assert out["dt"] == 0.1
    assert out["delta_t"] == pytest.approx(0.1, abs=1e-12)
    # after closing, a new simulation opens (and it is the new net)
    assert out["again_time"] == pytest.approx(0.1)
    assert out["again_edges"] == ["AB", "BA"]


def measure_snapshot_centres() -> dict:
    """Drive a straight and a left-turning car through the intersection; compare the snapshot
    with SUMO's own front-bumper getters every step."""
    from drarl_sumo.sim.spawn import spawn_vehicle

    rows = []
    with SumoSim(SimConfig(net="intersection", seed=0)) as sim:
        spawn_vehicle(sim, "straight", ("W2C", "C2E"), depart_pos=100.0, depart_lane=1)
        spawn_vehicle(sim, "left", ("S2C", "C2W"), depart_pos=110.0, depart_lane=1)
        sim.ts.vehicle.setLength("left", 5.0)
        for _ in range(150):
            sim.step()
            snap = sim.snapshot()
            assert snap is sim.snapshot()  # cached until the next step
            idx = snap.index()
            for vid in ("straight", "left"):
                if vid not in idx:
                    continue
                j = idx[vid]
                xf, yf = sim.ts.vehicle.getPosition(vid)
                rows.append(
                    {
                        "id": vid,
                        "kind": snap.kinds[j],
                        "time": snap.time_s,
                        "x": float(snap.x[j]),
                        "y": float(snap.y[j]),
                        "yaw": float(snap.yaw[j]),
                        "speed": float(snap.speed[j]),
                        "vx": float(snap.vx[j]),
                        "vy": float(snap.vy[j]),
                        "length": float(snap.length[j]),
                        "width": float(snap.width[j]),
                        "xf": xf,
                        "yf": yf,
                        "angle": sim.ts.vehicle.getAngle(vid),
                        "sumo_length": sim.ts.vehicle.getLength(vid),
                        "sumo_speed": sim.ts.vehicle.getSpeed(vid),
                        "sumo_lane": sim.ts.vehicle.getLaneID(vid),
                    }
                )
    return {"rows": rows}


@pytest.mark.sumo
def test_snapshot_reports_box_centres() -> None:
    rows = run_isolated(measure_snapshot_centres)["rows"]
    assert {r["id"] for r in rows} == {"straight", "left"}
    turning = [r for r in rows if r["id"] == "left"]
    # the left turn sweeps the heading from north (S2C) to west (C2W), through diagonal headings
    angles = {round(r["angle"]) for r in turning}
    assert any(10 < a < 80 or 280 < a < 350 for a in angles), angles
    for r in rows:
        assert r["kind"] == "vehicle"
        assert r["length"] == r["sumo_length"]
        assert r["speed"] == pytest.approx(r["sumo_speed"])
        # centre = SUMO's front bumper minus half a length along the heading, computed here directly
        heading = math.radians(90.0 - r["angle"])
        cx = r["xf"] - 0.5 * r["length"] * math.cos(heading)
        cy = r["yf"] - 0.5 * r["length"] * math.sin(heading)
        assert r["x"] == pytest.approx(cx, abs=1e-6)
        assert r["y"] == pytest.approx(cy, abs=1e-6)
        assert math.hypot(r["x"] - r["xf"], r["y"] - r["yf"]) == pytest.approx(0.5 * r["length"], abs=1e-6)
        assert math.cos(r["yaw"] - heading) == pytest.approx(1.0, abs=1e-9)
        assert math.hypot(r["vx"], r["vy"]) == pytest.approx(r["speed"], abs=1e-9)
    # on W2C (eastbound, lane 1 at y = -1.6) the centre is 2.25 m behind the bumper, on the lane
    straight = [r for r in rows if r["id"] == "straight" and r["sumo_lane"] == "W2C_1"]
    assert straight
    for r in straight:
        assert r["y"] == pytest.approx(-1.6, abs=1e-6)
        assert r["x"] == pytest.approx(r["xf"] - 2.25, abs=1e-6)


def measure_ego_in_sumo() -> dict:
    """Drive the kinematic ego along every ego route (with a lateral swerve) and compare the pose
    SUMO reports with the one the kinematics put it at."""
    from drarl_sumo.sim.ego import Ego, EgoState
    from drarl_sumo.sim.netbuild import get_layout
    from drarl_sumo.sim.netgeom import route_reference_line
    from drarl_sumo.sim.session import EGO_ID

    out = {}
    for net in ("intersection", "two_lane_road"):
        for name, route in get_layout(net).ego_routes.items():
            ref = route_reference_line(net, route)
            errors, yaw_errors, lanes, in_snapshot, max_d = [], [], set(), False, 0.0
            with SumoSim(SimConfig(net=net)) as sim:
                ego = Ego(sim, route, ref, start=EgoState(s=5.0, d=0.0, v_s=8.0, v_d=0.0))
                ego.spawn()
                for k in range(250):
                    sim.step()
                    pose = sim.ego_pose()
                    if pose is None:
                        errors.append(None)
                        break
                    x, y, yaw = ego.pose()
                    errors.append(math.hypot(pose.x - x, pose.y - y))
                    yaw_errors.append(abs(math.remainder(pose.yaw - yaw, 2.0 * math.pi)))
                    lanes.add(pose.lane_id)
                    in_snapshot |= EGO_ID in sim.snapshot().ids
                    max_d = max(max_d, abs(ego.state.d))
                    swerve = 0.3 if 50 <= k < 80 else (-0.3 if 80 <= k < 110 else 0.0)
                    ego.apply(0.0, swerve)
            out[f"{net}:{name}"] = {
                "errors": errors,
                "yaw_errors": yaw_errors,
                "lanes": sorted(lanes),
                "in_snapshot": in_snapshot,
                "max_d": max_d,
            }
    return out


@pytest.mark.sumo
def test_sumo_shows_the_ego_where_its_kinematics_put_it() -> None:
    out = run_isolated(measure_ego_in_sumo)
    assert set(out) == {
        "intersection:straight",
        "intersection:left",
        "intersection:right",
        "two_lane_road:eastbound",
        "two_lane_road:westbound",
    }
    for name, r in out.items():
        assert None not in r["errors"], f"{name}: the ego left the simulation"
        assert len(r["errors"]) == 250
        assert max(r["errors"]) < 0.01, name
        assert max(r["yaw_errors"]) < 1e-3, name
        assert r["max_d"] > 0.3, name  # the swerve really moved it off the centre line
        assert not r["in_snapshot"], f"{name}: the ego must not be one of the snapshot's objects"
    # the turning routes drive through their junction lanes (net README)
    assert {":C_11_0", ":C_15_0", "C2N_1"} <= set(out["intersection:left"]["lanes"])
    assert {":C_9_0", ":C_14_0", "C2S_1"} <= set(out["intersection:right"]["lanes"])
