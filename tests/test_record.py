"""drarl_sumo.sim.record: ``drarl record`` is deterministic, its ego drives on safely, its objects
are the ones the net has.

Every recording runs in a fresh libsumo process (:func:`sumo_isolation.run_isolated`); the checks
run on the returned cases.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from sumo_isolation import run_isolated

from drarl_sumo.cases import Case, cases_equal
from drarl_sumo.errors import ConfigError
from drarl_sumo.nets import get_net
from drarl_sumo.sim.geometry import boxes_overlap
from drarl_sumo.sim.netbuild import get_layout
from drarl_sumo.sim.netgeom import route_reference_line
from drarl_sumo.sim.record import RecordConfig, record_random_traffic

NETS = ("two_lane_road", "intersection")
SEEDS = (0, 1, 2)
EPOCH = "1700000000"  # 2023-11-14T22:13:20Z
DT = 0.1


def record_cases(runs: list[tuple[str, int]], source_date_epoch: str | None = EPOCH) -> list[Case]:
    """Record ``(net, seed)`` runs one after the other in this process."""
    if source_date_epoch is None:
        os.environ.pop("SOURCE_DATE_EPOCH", None)
    else:
        os.environ["SOURCE_DATE_EPOCH"] = source_date_epoch
    return [record_random_traffic(RecordConfig(net=net, seed=seed)) for net, seed in runs]


_RUNS = [(net, seed) for net in NETS for seed in SEEDS]


@pytest.fixture(scope="module")
def recordings() -> dict[tuple[str, int], Case]:
    """Seeds 0..2 on both nets, plus a second recording of (two_lane_road, 0) and (intersection, 1)."""
    runs = [*_RUNS, ("two_lane_road", 0), ("intersection", 1)]
    cases = run_isolated(record_cases, runs)
    out = dict(zip(_RUNS, cases[: len(_RUNS)], strict=True))
    out["repeat", 0] = cases[len(_RUNS)]
    out["repeat", 1] = cases[len(_RUNS) + 1]
    return out


def test_record_config_rejects_bad_values() -> None:
    with pytest.raises(ConfigError, match="seconds"):
        RecordConfig(net="intersection", seconds=0.1)
    with pytest.raises(ConfigError, match="warmup_s"):
        RecordConfig(net="intersection", warmup_s=-1.0)


# --- determinism --------------------------------------------------------------------------------


@pytest.mark.sumo
def test_same_seed_gives_the_same_case(recordings: dict) -> None:
    for first, again in (
        (recordings["two_lane_road", 0], recordings["repeat", 0]),
        (recordings["intersection", 1], recordings["repeat", 1]),
    ):
        assert cases_equal(first, again), f"{first.case_id} differs between two recordings"
        assert first.created_at == "2023-11-14T22:13:20+00:00"


@pytest.mark.sumo
def test_different_seeds_give_different_cases(recordings: dict) -> None:
    for net in NETS:
        cases = [recordings[net, seed] for seed in SEEDS]
        assert len({c.case_id for c in cases}) == len(SEEDS)
        for a, b in ((0, 1), (0, 2), (1, 2)):
            ca, cb = cases[a], cases[b]
            same_objects = (
                ca.objects.ids == cb.objects.ids
                and ca.objects.valid.shape == cb.objects.valid.shape
                and np.array_equal(ca.objects.x, cb.objects.x, equal_nan=True)
            )
            assert not same_objects, f"{net}: seeds {a} and {b} give the same traffic"


# --- the recording ego --------------------------------------------------------------------------


@pytest.mark.sumo
@pytest.mark.parametrize(("net", "seed"), _RUNS)
def test_ego_drives_forward_along_its_route(recordings: dict, net: str, seed: int) -> None:
    case: Case = recordings[net, seed]
    assert case.net == net
    assert case.net_sha256 == get_net(net).sha256
    assert case.dt == DT
    assert case.ego_route in get_layout(net).ego_routes.values()
    assert case.disengagement_time == case.t[-1]
    assert np.allclose(np.diff(case.t), DT)
    ref = route_reference_line(net, case.ego_route)
    sd = np.array([ref.project(float(x), float(y)) for x, y in zip(case.ego.x, case.ego.y, strict=True)])
    s, d = sd[:, 0], sd[:, 1]
    assert np.all(np.diff(s) >= -1e-6), "the ego went backwards along its route"
    assert s[-1] - s[0] > 20.0, "the ego hardly moved"
    assert np.max(np.abs(d)) < 0.3, "the ego left its lane"
    speed = case.ego.speed
    assert speed.min() >= 0.0
    assert speed.max() <= 10.0 + 1e-6  # the recorder's desired speed
    # positions and logged velocities agree (trapezoidal integration of the ego kinematics)
    step = np.hypot(np.diff(case.ego.x), np.diff(case.ego.y))
    assert np.allclose(step, 0.5 * (speed[:-1] + speed[1:]) * DT, atol=0.02)


def _ego_overlaps(case: Case) -> list[tuple[str, int]]:
    """``(object id, frame)`` wherever the ego's box overlaps an object's box."""
    o, e = case.objects, case.ego
    hits = []
    for k in range(case.num_frames):
        rows = np.flatnonzero(o.valid[:, k])
        others = (o.x[rows, k], o.y[rows, k], o.yaw[rows, k], o.length_m[rows], o.width_m[rows])
        hit = boxes_overlap((e.x[k], e.y[k], e.yaw[k], e.length_m, e.width_m), others)
        hits.extend((o.ids[r], k) for r in rows[hit])
    return hits


@pytest.mark.sumo
@pytest.mark.parametrize(("net", "seed"), _RUNS)
def test_ego_never_collides(recordings: dict, net: str, seed: int) -> None:
    case: Case = recordings[net, seed]
    hits = _ego_overlaps(case)
    assert not hits, f"{case.case_id}: the ego overlaps (object, frame) {hits[:5]}"


# --- the recorded objects -----------------------------------------------------------------------


@pytest.mark.sumo
@pytest.mark.parametrize(("net", "seed"), _RUNS)
def test_objects_have_the_kinds_of_the_net(recordings: dict, net: str, seed: int) -> None:
    o = recordings[net, seed].objects
    kinds = set(o.kinds)
    assert {"vehicle", "cyclist", "pedestrian"} <= kinds
    static = [i for i, kind in enumerate(o.kinds) if kind == "static"]
    if net == "two_lane_road":
        assert static, "no parked cars on two_lane_road"
        for i in static:
            v = o.valid[i]
            # parked beside the road: on the parking strip (y = -4.45), not moving
            assert np.allclose(o.y[i, v], -4.45, atol=0.1)
            assert np.all(o.speed[i, v] == 0.0)
            assert np.ptp(o.x[i, v]) == 0.0
    else:
        assert not static, "intersection has no parking areas"
    peds = [i for i, kind in enumerate(o.kinds) if kind == "pedestrian"]
    assert peds
    # pedestrians keep to sidewalks, crossings and walking areas: never on a driving lane's centre
    # line, except in the dead-end walking areas (|x| or |y| > 148 m), where they cross the road end
    for i in peds:
        v = o.valid[i]
        x, y = o.x[i, v], o.y[i, v]
        if net == "two_lane_road":
            assert np.all((np.abs(y) > 5.0) | (x < 2.0) | (x > 598.0))
        else:
            on_road = np.minimum(np.abs(x), np.abs(y)) <= 2.5
            assert np.all(~on_road | (np.maximum(np.abs(x), np.abs(y)) > 148.0)), o.ids[i]


@pytest.mark.sumo
@pytest.mark.parametrize(("net", "seed"), _RUNS)
def test_recorded_objects_never_jump(recordings: dict, net: str, seed: int) -> None:
    o = recordings[net, seed].objects
    for i, oid in enumerate(o.ids):
        frames = np.flatnonzero(o.valid[i])
        assert np.all(np.diff(frames) == 1), f"{oid} disappears and comes back"
        if len(frames) < 2:
            continue
        xs, ys, speed = o.x[i, frames], o.y[i, frames], o.speed[i, frames]
        step = np.hypot(np.diff(xs), np.diff(ys))
        # SUMO's striping model shifts a pedestrian by up to ~0.85 m where it steps from a sidewalk
        # into a dead-end walking area (measured); vehicles and cyclists follow their speed exactly
        slack = 1.0 if o.kinds[i] == "pedestrian" else 0.05
        bound = np.maximum(speed[:-1], speed[1:]) * DT + slack
        worst = int(np.argmax(step - bound))
        assert step[worst] <= bound[worst], f"{oid} jumps {step[worst]:.2f} m at frame {frames[worst]}"
    assert not math.isnan(float(np.nanmax(o.speed)))


def measure_ego_overlaps(net: str, seeds: list[int]) -> dict[int, list[tuple[str, int]]]:
    """``seed -> [(object id, frame), ...]`` where the recorded ego's box overlaps an object's."""
    out: dict[int, list[tuple[str, int]]] = {}
    for seed in seeds:
        out[seed] = _ego_overlaps(record_random_traffic(RecordConfig(net=net, seed=seed)))
    return out


@pytest.mark.sumo
def test_ego_is_spawned_clear_of_background_traffic() -> None:
    overlaps = run_isolated(measure_ego_overlaps, "two_lane_road", list(range(20)))
    bad = {seed: sorted({oid for oid, _ in hits}) for seed, hits in overlaps.items() if hits}
    assert not bad, f"the ego overlaps background cars from its first frame on: {bad}"
