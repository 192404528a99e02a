"""The shipped SUMO nets: reproducible builds, layouts that fit the nets, and the behaviour the
scenarios rely on (pedestrians waiting for a gap, cars parked beside the road).

Every libsumo run happens in a subprocess (``tests/sumo_checks/*.py``, JSON on stdout):
libsumo holds one simulation per process and other tests use it too.
"""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import pytest
import sumolib

from drarl_sumo import nets
from drarl_sumo.errors import ConfigError, SimError
from drarl_sumo.sim import netbuild
from drarl_sumo.sim.netbuild import (
    NetLayout,
    build_net,
    build_nets,
    check_layout,
    get_layout,
    load_net_toml,
    nets_equal,
)

CHECKS = Path(__file__).resolve().parent / "sumo_checks"
NET_NAMES = ("intersection", "two_lane_road")
SPEED_MPS = 13.89


def _run_check(script: str, *args: object) -> dict:
    proc = subprocess.run(
        [sys.executable, str(CHECKS / script), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, f"{script} failed:\n{proc.stderr[-3000:]}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _read(name: str) -> sumolib.net.Net:
    return sumolib.net.readNet(
        str(nets.get_net(name).net_file), withInternal=True, withPedestrianConnections=True
    )


# --- building ---------------------------------------------------------------------------------


def test_shipped_nets_are_registered() -> None:
    assert set(NET_NAMES) <= set(nets.known_nets())


@pytest.mark.parametrize("name", NET_NAMES)
def test_rebuild_gives_the_checked_in_net(name: str, tmp_path: Path) -> None:
    info = nets.get_net(name)
    built = build_net(name, tmp_path)
    assert built == (tmp_path / f"{name}.net.xml").resolve()
    assert nets_equal(built, info.net_file), f"{info.net_file} is stale: run `make nets`"
    assert nets.net_sha256(built) == info.sha256
    assert [p.name for p in tmp_path.iterdir()] == [f"{name}.net.xml"], "temporary files left behind"
    assert b"build-" not in built.read_bytes()[:4000], "the header names a temporary path"


def test_build_nets_builds_all_by_default(tmp_path: Path) -> None:
    built = build_nets(out_dir=tmp_path)
    assert sorted(p.name for p in built) == sorted(f"{n}.net.xml" for n in nets.known_nets())


def test_nets_equal_detects_a_change(tmp_path: Path) -> None:
    src = nets.get_net("two_lane_road").net_file
    changed = tmp_path / "changed.net.xml"
    changed.write_bytes(src.read_bytes().replace(b'speed="13.89"', b'speed="13.90"', 1))
    assert nets_equal(src, src)
    assert not nets_equal(src, changed)


def test_build_net_unknown_name() -> None:
    with pytest.raises(ConfigError, match="no_such_net"):
        build_net("no_such_net")


def test_build_net_failure_reports_netconvert_stderr(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    folder = tmp_path / "broken"
    folder.mkdir()
    (folder / "broken.nod.xml").write_text('<nodes><node id="A" x="0" y="0"/></nodes>')
    (folder / "broken.edg.xml").write_text('<edges><edge id="AB" from="A" to="MISSING"/></edges>')
    (folder / "broken.netccfg").write_text(
        "<configuration><input>"
        '<node-files value="broken.nod.xml"/><edge-files value="broken.edg.xml"/>'
        "</input></configuration>"
    )
    existing = folder / "broken.net.xml"
    existing.write_text("<net/>")
    monkeypatch.setattr(nets, "NETS_DIR", tmp_path)
    monkeypatch.setattr(netbuild, "NETS_DIR", tmp_path)
    with pytest.raises(SimError, match=r"netconvert failed for net 'broken'.*MISSING"):
        build_net("broken")
    assert existing.read_text() == "<net/>", "a failed build must leave the old net alone"
    assert not [p.name for p in folder.iterdir() if "build-" in p.name], "temporary folder left behind"


def test_build_net_without_netconvert(monkeypatch: pytest.MonkeyPatch) -> None:
    from drarl_sumo.sim import tools

    monkeypatch.setattr(tools.shutil, "which", lambda *_a, **_k: None)
    with pytest.raises(SimError, match="netconvert not found"):
        build_net("intersection")


# --- layouts ----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", NET_NAMES)
def test_layout_fits_the_built_net(name: str) -> None:
    info = nets.get_net(name)
    layout = get_layout(name)
    check_layout(layout, info.net_file, info.additional_files)
    # the same fact checked directly: consecutive route edges are linked for cars
    net = _read(name)
    for route, edges in layout.ego_routes.items():
        for a, b in itertools.pairwise(edges):
            links = net.getEdge(a).getOutgoing().get(net.getEdge(b), [])
            assert any(c.getToLane().allows("passenger") for c in links), f"{name}:{route} {a}->{b}"


def test_layout_contents() -> None:
    inter = get_layout("intersection")
    assert inter.ego_route("straight") == ("W2C", "C2E")
    assert inter.ego_route("left") == ("W2C", "C2N")
    assert inter.ego_route("right") == ("W2C", "C2S")
    assert set(inter.sources) == {"W2C", "E2C", "S2C", "N2C"}
    assert set(inter.sinks) == {"C2W", "C2E", "C2S", "C2N"}
    assert len(inter.pedestrian_edges) == 8
    assert inter.crossings == (":C_c0", ":C_c1", ":C_c2", ":C_c3")
    road = get_layout("two_lane_road")
    assert road.ego_route("eastbound") == ("AB",)
    assert road.parking_areas == ("pa_AB_0", "pa_AB_1", "pa_AB_2")
    assert load_net_toml("two_lane_road")["spawn"]["parking_areas"] == list(road.parking_areas)
    with pytest.raises(ConfigError, match="no ego route 'loop'"):
        road.ego_route("loop")
    with pytest.raises(TypeError):
        road.ego_routes["x"] = ("AB",)  # type: ignore[index]


def test_check_layout_rejects_a_u_turn_route() -> None:
    info = nets.get_net("intersection")
    layout = NetLayout.from_dict(
        "intersection", {**load_net_toml("intersection"), "ego_routes": {"uturn": ["W2C", "C2W"]}}
    )
    # --no-turnarounds: there is no W2C -> C2W connection
    with pytest.raises(SimError, match=r"uturn.*W2C -> C2W"):
        check_layout(layout, info.net_file, info.additional_files)


@pytest.mark.parametrize(
    ("patch", "message"),
    [
        ({"colour": "red"}, "unknown key"),
        ({"ego_routes": {}}, "ego_routes"),
        ({"ego_routes": {"a": "W2C"}}, "ego_routes.a"),
        ({"spawn": {"vehicle_sources": ["W2C"], "vehicle_sinks": ["C2E"]}}, "pedestrian_edges missing"),
        (
            {"spawn": {"vehicle_sources": ["W2C", "W2C"], "vehicle_sinks": ["C2E"], "pedestrian_edges": []}},
            "twice",
        ),
    ],
)
def test_layout_validation_names_the_field(patch: dict, message: str) -> None:
    data = {**load_net_toml("intersection"), **patch}
    with pytest.raises(ConfigError, match=message):
        NetLayout.from_dict("intersection", data)


# --- structure --------------------------------------------------------------------------------


def test_intersection_structure() -> None:
    net = _read("intersection")
    centre = net.getNode("C")
    assert centre.getType() == "priority"
    assert centre.getCoord() == (0.0, 0.0)
    assert not net.getTrafficLights()
    for edge_id in get_layout("intersection").pedestrian_edges:
        sidewalk, road = net.getEdge(edge_id).getLanes()
        assert sidewalk.getID() == f"{edge_id}_0"
        assert sidewalk.getPermissions() == {"pedestrian"}
        assert road.allows("passenger")
        assert not road.allows("pedestrian")
        assert road.getSpeed() == pytest.approx(SPEED_MPS)
        assert net.getEdge(edge_id).getLength() == pytest.approx(142.8)
    # the E-W major road goes straight through with priority ("M"), the minor road yields ("m")
    assert net.getEdge("W2C").getOutgoing()[net.getEdge("C2E")][0].getState() == "M"
    assert net.getEdge("S2C").getOutgoing()[net.getEdge("C2N")][0].getState() == "m"
    crossings = [e for e in net.getEdges(withInternal=True) if e.getFunction() == "crossing"]
    assert sorted(e.getID() for e in crossings) == list(get_layout("intersection").crossings)
    arms = {frozenset(x.getID() for x in e.getCrossingEdges()) for e in crossings}
    assert arms == {frozenset({f"{a}2C", f"C2{a}"}) for a in "WESN"}
    for walkingarea in (e for e in net.getEdges(withInternal=True) if e.getFunction() == "walkingarea"):
        for to, conns in walkingarea.getOutgoing().items():
            if to.getFunction() == "crossing":
                # pedestrians enter every crossing on a minor link: they yield to cars
                assert {c.getState() for c in conns} == {"m"}, walkingarea.getID()


def test_two_lane_road_structure() -> None:
    net = _read("two_lane_road")
    ab, ba = net.getEdge("AB"), net.getEdge("BA")
    assert ab.getFromNode().getCoord() == (0.0, 0.0)
    assert ab.getToNode().getCoord() == (600.0, 0.0)
    for edge, opposite in ((ab, "BA_2"), (ba, "AB_2")):
        sidewalk, strip, road = edge.getLanes()
        assert sidewalk.getPermissions() == {"pedestrian"}
        assert not strip.getPermissions(), "the parking strip carries no traffic"
        assert road.allows("passenger")
        assert road.getSpeed() == pytest.approx(SPEED_MPS)
        assert road.getNeigh() == opposite
    # the parking strip lies between the driving lane and the sidewalk
    ys = [lane.getShape()[0][1] for lane in ab.getLanes()]
    assert ys == pytest.approx([-6.7, -4.45, -1.6])


# --- behaviour in SUMO ------------------------------------------------------------------------


@pytest.mark.sumo
def test_pedestrian_waits_for_a_gap_then_crosses() -> None:
    res = _run_check("ped_gap.py", nets.get_net("intersection").net_file, 7)
    p, r = res["p"], res["r"]
    # p reaches the kerb while the car is still far (~70 m, 5 s) and waits: no gap big enough
    assert p["wait_start_t"] is not None
    assert 40.0 < res["v_gap_at_wait_start_m"] < 100.0
    assert p["kerb_wait_s"] >= 4.0
    # the car drove over the crossing in front of the waiting pedestrian ...
    assert res["v_min_gap_while_waiting_m"] < 0.0
    # ... without braking: the pedestrian yielded, not the car
    assert res["v_min_speed_mps"] == pytest.approx(SPEED_MPS, abs=0.05)
    # p steps onto the crossing once the car's rear has cleared it, and gets across
    assert res["v_cleared_crossing_t"] is not None
    assert res["v_cleared_crossing_t"] - 0.05 <= p["enter_t"] <= res["v_cleared_crossing_t"] + 1.0
    assert p["done"]
    # r, at a crossing no car comes near, never stops
    assert r["kerb_wait_s"] == 0.0
    assert r["enter_t"] is not None
    assert r["done"]


@pytest.mark.sumo
def test_parked_cars_stand_beside_the_road_and_traffic_passes() -> None:
    info = nets.get_net("two_lane_road")
    res = _run_check("parking.py", info.net_file, info.additional_files[0], 7)
    assert res["parked_area"] == {"park_0": "pa_AB_0", "park_1": "pa_AB_1"}
    lane_y, half = res["driving_lane_y"], res["driving_lane_half_width_m"]
    for vid, (_x, y) in res["parked_xy"].items():
        assert res["parked_since_t"][vid] <= 0.5, "departPos=stop departSpeed=0: parked at once"
        assert res["parked_lane"][vid] == "", "a parked car is off the lane"
        # the whole car is outside the driving lane, on the parking strip (y = -4.45)
        assert abs(y - lane_y) - res["parked_width_m"][vid] / 2 >= half
        assert y == pytest.approx(-4.45)
    assert res["parked_xy"]["park_0"][0] == pytest.approx(106.0)  # first 6 m space of pa_AB_0
    # the through car passes both parked cars in its lane, without slowing down
    assert res["thru_zone_lanes"] == ["AB_2"]
    assert res["thru_zone_min_speed_mps"] > 13.0
    # the opposite lane is usable: thru overtakes blk_e (stopped on AB_2) through BA_2
    assert res["thru_lanes"] == ["AB_2", "BA_2", "AB_2"]
    assert res["thru_arrived"]
    # "double yellow line": with lcOpposite=0 a car stays behind the blocker on its own lane
    assert res["law_lanes"] == ["BA_2"]
    assert res["law_min_x"] > 300.0
    assert res["law_final_speed_mps"] == 0.0
    assert res["collisions"] == 0
