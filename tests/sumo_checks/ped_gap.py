"""libsumo check: pedestrians wait at an unprioritised crossing of ``intersection`` for a gap.

Usage (one libsumo simulation per process, so always in a subprocess)::

    python ped_gap.py NET_FILE SEED

Scenario: car ``v`` drives W->E (W2C, C2E) on the major road at 13.89 m/s. Pedestrian ``p``
walks along the south sidewalk of the W arm towards the junction and crosses the W arm
(crossing :C_c3, W2C then C2W) just as ``v`` approaches it. Pedestrian ``r`` crosses the N arm
(crossing :C_c0), where no car comes. Prints one JSON object with the measured facts.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import libsumo as ts

STEP_S = 0.1
CROSSING_P = ":C_c3"  # W arm
CROSSING_R = ":C_c0"  # N arm
KERB_P = ":C_w3"  # walking area at the SW corner, where p waits
KERB_R = ":C_w0"  # walking area at the NW corner, where r waits
CROSSING_P_X = (-7.2, -3.2)  # x extent of the W-arm crossing strip (and of its junction side)
STANDING_MPS = 0.05

ROUTES = """<routes>
    <vType id="car" speedDev="0" sigma="0"/>
    <vType id="ped" vClass="pedestrian" speedDev="0"/>
    <vehicle id="v" type="car" depart="0" departPos="20" departSpeed="max" departLane="best">
        <route edges="W2C C2E"/>
    </vehicle>
    <person id="p" type="ped" depart="0" departPos="141"><walk edges="W2C C2W"/></person>
    <person id="r" type="ped" depart="0" departPos="136"><walk edges="N2C C2N"/></person>
</routes>
"""


def _edge(lane_id: str) -> str:
    return lane_id.rpartition("_")[0]


def main(net_file: str, seed: int) -> dict[str, object]:
    with tempfile.TemporaryDirectory() as tmp:
        routes = Path(tmp) / "ped_gap.rou.xml"
        routes.write_text(ROUTES)
        ts.start([
            "sumo", "-n", net_file, "-r", str(routes),
            "--step-length", str(STEP_S), "--no-step-log", "true", "--no-warnings", "true",
            "--seed", str(seed),
        ])  # fmt: skip
        v_len = None
        v_speeds: list[float] = []
        v_cleared_t = None  # first time the rear of v is past the crossing
        p: dict[str, object] = {"kerb_wait_s": 0.0, "wait_start_t": None, "enter_t": None, "done": False}
        r: dict[str, object] = {"kerb_wait_s": 0.0, "enter_t": None, "done": False}
        v_gap_at_wait_start = None
        v_gaps_while_waiting: list[float] = []
        t = 0.0
        while t < 40.0 and not (p["done"] and r["done"]):
            ts.simulationStep()
            t = ts.simulation.getTime()
            v_front_x = None
            if "v" in ts.vehicle.getIDList():
                v_len = v_len or ts.vehicle.getLength("v")
                v_front_x = ts.vehicle.getPosition("v")[0]
                v_speeds.append(ts.vehicle.getSpeed("v"))
                if v_cleared_t is None and v_front_x - v_len > CROSSING_P_X[1]:
                    v_cleared_t = t
            persons = ts.person.getIDList()
            for pid, rec, kerb, crossing, goal in (
                ("p", p, KERB_P, CROSSING_P, "C2W"),
                ("r", r, KERB_R, CROSSING_R, "C2N"),
            ):
                if pid not in persons:
                    continue
                edge = _edge(ts.person.getLaneID(pid))
                if edge == kerb and rec["enter_t"] is None and ts.person.getSpeed(pid) < STANDING_MPS:
                    rec["kerb_wait_s"] = round(float(rec["kerb_wait_s"]) + STEP_S, 3)
                    if pid == "p":
                        # distance from v's front bumper to the near edge of the crossing strip
                        gap = None if v_front_x is None else CROSSING_P_X[0] - v_front_x
                        if rec["wait_start_t"] is None:
                            rec["wait_start_t"] = round(t, 2)
                            v_gap_at_wait_start = gap
                        if gap is not None:
                            v_gaps_while_waiting.append(gap)
                if edge == crossing and rec["enter_t"] is None:
                    rec["enter_t"] = round(t, 2)
                if edge == goal:
                    rec["done"] = True
        ts.close()
    return {
        "p": p,
        "r": r,
        "v_gap_at_wait_start_m": v_gap_at_wait_start,
        "v_min_gap_while_waiting_m": min(v_gaps_while_waiting) if v_gaps_while_waiting else None,
        "v_cleared_crossing_t": v_cleared_t,
        "v_min_speed_mps": min(v_speeds) if v_speeds else None,
        "v_max_speed_mps": max(v_speeds) if v_speeds else None,
        "end_t": round(t, 2),
    }


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1], int(sys.argv[2]))))
