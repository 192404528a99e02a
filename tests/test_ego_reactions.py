"""SUMO's traffic reacts to the ego we push in with moveToXY (real libsumo, isolated processes)."""

from __future__ import annotations

import numpy as np
from sumo_isolation import run_isolated


def _follower_behind_braking_ego() -> dict[str, float]:
    from drarl_sumo.sim.ego import Ego, EgoState
    from drarl_sumo.sim.netgeom import route_reference_line
    from drarl_sumo.sim.session import SimConfig, SumoSim
    from drarl_sumo.sim.spawn import DriverParamRanges, spawn_vehicle

    route = ("W2C", "C2E")
    with SumoSim(SimConfig(net="intersection", seed=1)) as sim:
        ego = Ego(
            sim,
            route,
            route_reference_line("intersection", route),
            start=EgoState(s=60.0, d=0.0, v_s=10.0, v_d=0.0),
        )
        ego.spawn()
        sim.step()
        spawn_vehicle(
            sim,
            "f",
            route,
            DriverParamRanges().sample(np.random.default_rng(0)),
            depart_pos="10",
            depart_speed="max",
        )
        gaps, collisions = [], 0
        for k in range(150):
            ego.apply(-4.0 if k > 20 else 0.0, 0.0)  # cruise 2 s, then brake to a stop
            sim.step()
            snap = sim.snapshot()
            i = snap.index().get("f")
            if i is not None:
                x, _, _ = ego.pose()
                gaps.append(x - 0.5 * ego.length_m - (snap.x[i] + 0.5 * snap.length[i]))
            collisions += len(sim.collisions())
        return {
            "ego_speed": ego.state.v_s,
            "follower_speed": float(sim.ts.vehicle.getSpeed("f")),
            "min_gap": float(min(gaps)),
            "collisions": collisions,
        }


def _pedestrian_waits_for_ego(ego_start_s: float) -> dict[str, int | None]:
    from drarl_sumo.sim.ego import Ego, EgoState
    from drarl_sumo.sim.netgeom import route_reference_line
    from drarl_sumo.sim.session import SimConfig, SumoSim
    from drarl_sumo.sim.spawn import spawn_pedestrian

    route = ("W2C", "C2E")
    with SumoSim(SimConfig(net="intersection", seed=1)) as sim:
        ego = Ego(
            sim,
            route,
            route_reference_line("intersection", route),
            start=EgoState(s=ego_start_s, d=0.0, v_s=10.0, v_d=0.0),
        )
        ego.spawn()
        # from the SW corner across the west arm (crossing :C_c3), i.e. across the ego's lane
        spawn_pedestrian(sim, "p", ("W2C", ":C_c3", "C2W"), 1.2, depart_pos=139.0)
        sim.step()
        on_crossing = ego_past = None
        for k in range(200):
            ego.apply(0.0, 0.0)
            sim.step()
            lane = sim.ts.person.getLaneID("p") if "p" in sim.ts.person.getIDList() else ""
            if lane.startswith(":C_c3") and on_crossing is None:
                on_crossing = k
            if ego.pose()[0] - 0.5 * ego.length_m > -3.2 and ego_past is None:  # rear clears the crossing
                ego_past = k
        return {"on_crossing": on_crossing, "ego_past": ego_past, "collisions": len(sim.collisions())}


def test_sumo_follower_stops_behind_the_braking_ego() -> None:
    r = run_isolated(_follower_behind_braking_ego)
    assert r["ego_speed"] == 0.0
    assert r["follower_speed"] < 0.5  # it stopped too
    assert r["min_gap"] > 1.0  # behind the ego, never into it
    assert r["collisions"] == 0


def test_pedestrian_waits_for_the_approaching_ego_then_crosses() -> None:
    # ego arrives ~8.5 s after the start; the pedestrian reaches the kerb after ~3.5 s
    r = run_isolated(_pedestrian_waits_for_ego, 60.0)
    assert r["ego_past"] is not None
    assert r["on_crossing"] is not None, "the pedestrian never crossed"
    assert r["on_crossing"] >= r["ego_past"] - 5, r  # it waited for the ego's gap
    assert r["on_crossing"] > 50, r  # i.e. it stood at the kerb for > 1.5 s
    assert r["collisions"] == 0
