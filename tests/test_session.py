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
    cfg = SimConfig(net="intersection", additional_files=("/tmp/x.add.xml",), extra_args=("--begin", "5"),
                    collision_action="remove")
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
    ("field", "value"), [("step_length_s", 0.0), ("step_length_s", 2.0), ("collision_action", "explode"),
                         ("backend", "carla")]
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
                rows.append({
                    "id": vid, "kind": snap.kinds[j], "time": snap.time_s,
                    "x": float(snap.x[j]), "y": float(snap.y[j]), "yaw": float(snap.yaw[j]),
                    "speed": float(snap.speed[j]), "vx": float(snap.vx[j]), "vy": float(snap.vy[j]),
                    "length": float(snap.length[j]), "width": float(snap.width[j]), "lane": snap.lane_ids[j],
                    "xf": xf, "yf": yf, "angle": sim.ts.vehicle.getAngle(vid),
                    "sumo_length": sim.ts.vehicle.getLength(vid), "sumo_speed": sim.ts.vehicle.getSpeed(vid),
                    "sumo_lane": sim.ts.vehicle.getLaneID(vid),
                })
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
        assert r["lane"] == r["sumo_lane"]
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
    straight = [r for r in rows if r["id"] == "straight" and r["lane"] == "W2C_1"]
    assert straight
    for r in straight:
        assert r["y"] == pytest.approx(-1.6, abs=1e-6)
        assert r["x"] == pytest.approx(r["xf"] - 2.25, abs=1e-6)
