"""libsumo check: roadside parking and the "double yellow line" on ``two_lane_road``.

Usage (one libsumo simulation per process, so always in a subprocess)::

    python parking.py NET_FILE ADD_FILE SEED

Scenario on the eastbound edge AB: ``park_0``/``park_1`` are inserted parked in the off-road
areas pa_AB_0 (x 100..160) and pa_AB_1 (x 260..320); car ``thru`` drives the whole edge.
``blk_e`` stands on the driving lane AB_2 at x=540 (a stop without parking), so ``thru`` has
to overtake it through the opposite lane BA_2. On the westbound edge, ``blk_w`` stands on
BA_2 at x=300 and ``law`` (lcOpposite=0: keeps to its lane, the double yellow line) follows.
Prints one JSON object with the measured facts.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import libsumo as ts

STEP_S = 0.1
END_S = 70.0
PARKED = {"park_0": "pa_AB_0", "park_1": "pa_AB_1"}
PARKING_ZONE_X = (0.0, 400.0)  # both occupied areas lie inside; blk_e is well beyond

ROUTES = """<routes>
    <vType id="car" speedDev="0"/>
    <vType id="law" speedDev="0" lcOpposite="0"/>
    <vehicle id="park_0" type="car" depart="0" departPos="stop" departSpeed="0">
        <route edges="AB"/><stop parkingArea="pa_AB_0" parking="true" duration="100000"/>
    </vehicle>
    <vehicle id="park_1" type="car" depart="0" departPos="stop" departSpeed="0">
        <route edges="AB"/><stop parkingArea="pa_AB_1" parking="true" duration="100000"/>
    </vehicle>
    <vehicle id="blk_e" type="car" depart="0" departPos="stop" departSpeed="0">
        <route edges="AB"/><stop lane="AB_2" endPos="540" parking="false" duration="100000"/>
    </vehicle>
    <vehicle id="blk_w" type="car" depart="0" departPos="stop" departSpeed="0">
        <route edges="BA"/><stop lane="BA_2" endPos="300" parking="false" duration="100000"/>
    </vehicle>
    <vehicle id="law" type="law" depart="0" departPos="0" departSpeed="max"><route edges="BA"/></vehicle>
    <vehicle id="thru" type="car" depart="1" departPos="0" departSpeed="max"><route edges="AB"/></vehicle>
</routes>
"""


def main(net_file: str, add_file: str, seed: int) -> dict[str, object]:
    with tempfile.TemporaryDirectory() as tmp:
        routes = Path(tmp) / "parking.rou.xml"
        routes.write_text(ROUTES)
        ts.start([
            "sumo", "-n", net_file, "-a", add_file, "-r", str(routes),
            "--step-length", str(STEP_S), "--no-step-log", "true", "--no-warnings", "true",
            "--seed", str(seed),
            "--collision.action", "warn", "--collision.mingap-factor", "0",
        ])  # fmt: skip
        lane_y = ts.lane.getShape("AB_2")[0][1]
        lane_half_width = ts.lane.getWidth("AB_2") / 2.0
        parked_since: dict[str, float] = {}
        parked_xy: dict[str, list[float]] = {}
        parked_lane: dict[str, str] = {}
        parked_area: dict[str, str] = {}
        parked_width: dict[str, float] = {}
        thru_zone_speeds: list[float] = []
        thru_zone_lanes: set[str] = set()
        thru_lanes: list[str] = []
        thru_arrived = False
        law_lanes: set[str] = set()
        law_min_x = None
        collisions = 0
        t = 0.0
        while t < END_S:
            ts.simulationStep()
            t = ts.simulation.getTime()
            collisions += len(ts.simulation.getCollisions())
            ids = set(ts.vehicle.getIDList())
            for vid, area in PARKED.items():
                if vid in ids and vid not in parked_since and ts.vehicle.isStoppedParking(vid):
                    parked_since[vid] = round(t, 2)
                    parked_area[vid] = area if ts.vehicle.getStops(vid)[0].stoppingPlaceID == area else "?"
                if vid in parked_since:
                    parked_xy[vid] = list(ts.vehicle.getPosition(vid))
                    parked_lane[vid] = ts.vehicle.getLaneID(vid)
                    parked_width[vid] = ts.vehicle.getWidth(vid)
            if "thru" in ids:
                lane = ts.vehicle.getLaneID("thru")
                if not thru_lanes or thru_lanes[-1] != lane:
                    thru_lanes.append(lane)
                x = ts.vehicle.getPosition("thru")[0]
                if PARKING_ZONE_X[0] <= x <= PARKING_ZONE_X[1]:
                    thru_zone_speeds.append(ts.vehicle.getSpeed("thru"))
                    thru_zone_lanes.add(lane)
            thru_arrived = thru_arrived or "thru" in ts.simulation.getArrivedIDList()
            if "law" in ids:
                law_lanes.add(ts.vehicle.getLaneID("law"))
                x = ts.vehicle.getPosition("law")[0]
                law_min_x = x if law_min_x is None else min(law_min_x, x)
        law_speed = ts.vehicle.getSpeed("law") if "law" in ts.vehicle.getIDList() else None
        ts.close()
    return {
        "driving_lane_y": lane_y,
        "driving_lane_half_width_m": lane_half_width,
        "parked_since_t": parked_since,
        "parked_area": parked_area,
        "parked_xy": parked_xy,
        "parked_lane": parked_lane,
        "parked_width_m": parked_width,
        "thru_zone_min_speed_mps": min(thru_zone_speeds) if thru_zone_speeds else None,
        "thru_zone_lanes": sorted(thru_zone_lanes),
        "thru_lanes": thru_lanes,
        "thru_arrived": thru_arrived,
        "law_lanes": sorted(law_lanes),
        "law_min_x": law_min_x,
        "law_final_speed_mps": law_speed,
        "collisions": collisions,
    }


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1], sys.argv[2], int(sys.argv[3]))))
