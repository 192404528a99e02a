"""The in-memory case model: derived properties, frame lookup, summary and validation."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable

import numpy as np
import pytest
from badcases import make_case, with_objects_reversed

from drarl_sumo.cases import OBJECT_KINDS, Case, CaseLimits, EgoTrack, ObjectTracks, cases_equal
from drarl_sumo.errors import CaseFormatError


def _objects(case: Case, **changes: object) -> Case:
    return dataclasses.replace(case, objects=dataclasses.replace(case.objects, **changes))


def _ego(case: Case, **changes: object) -> Case:
    return dataclasses.replace(case, ego=dataclasses.replace(case.ego, **changes))


def _with_nan(arr: np.ndarray, index: tuple[int, ...], value: float = np.nan) -> np.ndarray:
    out = arr.copy()
    out[index] = value
    return out


# ------------------------------------------------------------------------------- data model


def test_make_case_is_valid_and_in_first_appearance_order() -> None:
    case = make_case(num_objects=6, num_frames=30)
    assert case.validate() is case
    assert case.canonical() is case
    assert case.objects.num_objects == 6
    assert case.objects.num_frames == case.num_frames == 30
    assert set(case.objects.kinds) == set(OBJECT_KINDS)


def test_invalid_entries_are_nan_and_derived_properties_respect_valid() -> None:
    case = make_case(num_objects=4, num_frames=10)
    objs = case.objects
    assert not objs.valid.all()
    for name in ("x", "y", "yaw", "vx", "vy"):
        arr = getattr(objs, name)
        assert np.isnan(arr[~objs.valid]).all()
        assert np.isfinite(arr[objs.valid]).all()
    assert objs.speed.shape == (4, 10)
    assert objs.xy.shape == (4, 10, 2)
    assert np.isnan(objs.speed[~objs.valid]).all()
    np.testing.assert_allclose(objs.speed[objs.valid], np.hypot(objs.vx, objs.vy)[objs.valid])
    np.testing.assert_array_equal(objs.xy[..., 0], objs.x)


def test_constructor_discards_values_of_absent_frames() -> None:
    valid = np.array([[True, False, True]])
    tracks = ObjectTracks(
        ids=("a",),
        kinds=("vehicle",),
        x=[[1.0, 99.0, 3.0]],
        y=np.zeros((1, 3)),
        yaw=np.zeros((1, 3)),
        vx=np.zeros((1, 3)),
        vy=np.zeros((1, 3)),
        length_m=[4.0],
        width_m=[2.0],
        valid=valid,
    )
    assert tracks.x[0, 0] == 1.0
    assert np.isnan(tracks.x[0, 1])
    assert tracks.x.dtype == np.float64


def test_arrays_are_read_only() -> None:
    case = make_case()
    with pytest.raises(ValueError, match="read-only"):
        case.ego.x[0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        case.objects.valid[0, 0] = False
    with pytest.raises(dataclasses.FrozenInstanceError):
        case.dt = 0.2  # type: ignore[misc]


def test_index_of() -> None:
    case = make_case(num_objects=3)
    assert case.objects.index_of(case.objects.ids[2]) == 2
    with pytest.raises(CaseFormatError, match="unknown object id: 'ghost'"):
        case.objects.index_of("ghost")


def test_empty_objects() -> None:
    empty = ObjectTracks.empty(7)
    assert empty.num_objects == 0
    assert empty.num_frames == 7
    assert empty.xy.shape == (0, 7, 2)
    case = dataclasses.replace(make_case(num_frames=7), objects=empty).validate()
    assert case.summary()["objects"] == 0


def test_frame_index_is_nearest_frame_and_rejects_times_outside_the_log() -> None:
    case = make_case(num_frames=20)  # t = 10.0, 10.1, ..., 11.9
    assert case.frame_index(10.0) == 0
    assert case.frame_index(11.9) == 19
    assert case.frame_index(10.54) == 5
    assert case.frame_index(10.56) == 6
    assert case.frame_index(10.0 - 1e-10) == 0
    with pytest.raises(CaseFormatError, match="time outside the log"):
        case.frame_index(9.9)
    with pytest.raises(CaseFormatError, match="time outside the log"):
        case.frame_index(12.0)
    assert case.disengagement_frame == 15
    assert case.t[case.disengagement_frame] == case.disengagement_time


def test_summary_is_json_and_states_ego_motion() -> None:
    case = make_case(num_objects=5, num_frames=21)  # ego at constant speed along +x
    summary = json.loads(json.dumps(case.summary()))
    speed = float(case.ego.vx[0])
    assert summary["frames"] == 21
    assert summary["duration_s"] == pytest.approx(2.0)
    assert summary["ego_mean_speed_mps"] == pytest.approx(speed)
    assert summary["ego_distance_m"] == pytest.approx(speed * 2.0)
    assert summary["objects_per_kind"] == {"vehicle": 2, "pedestrian": 1, "cyclist": 1, "static": 1}
    assert summary["disengagement_frame"] == case.disengagement_frame
    assert summary["disengagement_time"] == case.disengagement_time
    assert summary["net"] == "intersection"
    assert summary["case_id"] == case.case_id


def test_canonical_orders_objects_by_first_appearance() -> None:
    case = make_case(num_objects=4)
    reversed_case = with_objects_reversed(case)
    assert not cases_equal(reversed_case, case)
    assert cases_equal(reversed_case.canonical(), case)


def test_cases_equal_treats_absent_nan_as_equal_and_values_exactly() -> None:
    a, b = make_case(seed=3), make_case(seed=3)
    assert cases_equal(a, b)
    nudged = _ego(a, x=a.ego.x + np.where(np.arange(a.num_frames) == 4, 1e-12, 0.0))
    assert not cases_equal(a, nudged)
    assert not cases_equal(a, dataclasses.replace(a, source="other"))
    assert not cases_equal(a, make_case(seed=4))


# ------------------------------------------------------------------------------- validation


def _shift_t(case: Case, k: int, delta: float) -> Case:
    return dataclasses.replace(case, t=_with_nan(case.t, (k,), case.t[k] + delta))


BROKEN: dict[str, tuple[Callable[[Case], Case], str]] = {
    "shape_mismatch": (
        lambda c: _objects(c, x=c.objects.x[:, :-1]),
        "shape mismatch: objects.x has shape (3, 19), expected (3, 20)",
    ),
    "ego_shape_mismatch": (lambda c: _ego(c, yaw=c.ego.yaw[:-1]), "shape mismatch: ego.yaw"),
    "kinds_length": (lambda c: _objects(c, kinds=c.objects.kinds[:2]), "shape mismatch: objects.kinds"),
    "ego_non_finite": (lambda c: _ego(c, vy=_with_nan(c.ego.vy, (4,))), "non-finite value: ego.vy[4] = nan"),
    "object_non_finite": (
        lambda c: _objects(c, y=_with_nan(c.objects.y, (0, 3), np.inf)),
        "non-finite value: objects.y[0, 3] = inf",
    ),
    "time_not_increasing": (
        lambda c: _shift_t(c, 5, -0.15),
        "time not increasing: t[5] = 10.35 <= t[4] = 10.4",
    ),
    "inconsistent_dt": (lambda c: _shift_t(c, 8, 0.01), "inconsistent dt: t[8] - t[7]"),
    "zero_dt": (lambda c: dataclasses.replace(c, dt=0.0), "inconsistent dt: dt = 0.0"),
    "negative_time": (lambda c: dataclasses.replace(c, t=c.t - 100.0), "time out of range: t[0] = -90.0"),
    "disengagement_before": (
        lambda c: dataclasses.replace(c, disengagement_time=9.5),
        "disengagement outside the log: disengagement_time = 9.5",
    ),
    "disengagement_after": (
        lambda c: dataclasses.replace(c, disengagement_time=12.0),
        "disengagement outside the log: disengagement_time = 12.0",
    ),
    "unknown_kind": (
        lambda c: _objects(c, kinds=("vehicle", "truck", "cyclist")),
        "unknown kind: objects.kinds[1] = 'truck'",
    ),
    "duplicate_ids": (
        lambda c: _objects(c, ids=("a", "b", "a")),
        "duplicate object id: 'a' at objects.ids[0] and [2]",
    ),
    "empty_object_id": (lambda c: _objects(c, ids=("a", "", "c")), "empty id: objects.ids[1] = ''"),
    "empty_case_id": (lambda c: dataclasses.replace(c, case_id=""), "empty id: case_id = ''"),
    "empty_vehicle_id": (lambda c: dataclasses.replace(c, vehicle_id=""), "empty id: vehicle_id = ''"),
    "non_string_id": (lambda c: _objects(c, ids=("a", 7, "c")), "bad field: objects.ids[1] = 7"),
    "zero_object_length": (
        lambda c: _objects(c, length_m=np.array([4.0, 0.0, 1.0])),
        "non-positive size: objects.length_m[1]",
    ),
    "negative_ego_width": (lambda c: _ego(c, width_m=-1.8), "non-positive size: ego.width_m = -1.8"),
    "empty_route": (lambda c: dataclasses.replace(c, ego_route=()), "empty route: ego_route = ()"),
    "empty_route_edge": (lambda c: dataclasses.replace(c, ego_route=("W2C", "")), "empty id: ego_route[1]"),
    "never_valid": (
        lambda c: _objects(c, valid=np.vstack([c.objects.valid[:2], np.zeros((1, c.num_frames), bool)])),
        "object never valid: objects.ids[2]",
    ),
    "bad_net_hash": (lambda c: dataclasses.replace(c, net_sha256="abc"), "bad net hash: net_sha256 = 'abc'"),
    "not_utc": (
        lambda c: dataclasses.replace(c, created_at="2025-03-01T12:00:00+02:00"),
        "bad timestamp: created_at",
    ),
    "not_iso": (
        lambda c: dataclasses.replace(c, created_at="yesterday"),
        "bad timestamp: created_at = 'yesterday'",
    ),
    "empty_case": (
        lambda c: dataclasses.replace(
            c,
            t=np.zeros(0),
            ego=EgoTrack(*np.zeros((5, 0)), length_m=4.5, width_m=1.8),
            objects=ObjectTracks.empty(0),
        ),
        "empty case: 0 frames",
    ),
}


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_validate_names_the_problem(name: str) -> None:
    mutate, expect = BROKEN[name]
    broken = mutate(make_case(num_objects=3, num_frames=20))
    with pytest.raises(CaseFormatError) as info:
        broken.validate()
    assert expect in str(info.value)


def test_validate_enforces_limits() -> None:
    case = make_case(num_objects=3, num_frames=20)
    assert case.validate(CaseLimits(max_objects=3, max_frames=20)) is case
    with pytest.raises(CaseFormatError, match="too many objects: 3 objects > max_objects = 2"):
        case.validate(CaseLimits(max_objects=2))
    with pytest.raises(CaseFormatError, match="too many frames: 20 frames > max_frames = 19"):
        case.validate(CaseLimits(max_frames=19))


def test_non_numeric_arrays_are_rejected_at_construction() -> None:
    with pytest.raises(CaseFormatError, match=r"bad field: ego\.x is not numeric"):
        EgoTrack(x=["a"], y=[0.0], yaw=[0.0], vx=[0.0], vy=[0.0], length_m=1.0, width_m=1.0)
    with pytest.raises(CaseFormatError, match="bad field: dt = 'fast' is not a number"):
        dataclasses.replace(make_case(), dt="fast")


# ------------------------------------------------- found by fuzzing the ingest (issue 12)


@pytest.mark.parametrize("bad", ["x" * 60_000, "////", "....", "a b", "-lead", ""])
@pytest.mark.parametrize("field", ["case_id", "vehicle_id"])
def test_case_and_vehicle_ids_follow_the_key_pattern(field: str, bad: str) -> None:
    # they become parts of zenoh keys and file names: before, `drarl case validate` passed a
    # 60 000-character id that only the service's key check refused
    with pytest.raises(CaseFormatError, match=f"(bad|empty) id: {field} = "):
        dataclasses.replace(make_case(), **{field: bad}).validate()


def test_an_object_id_is_at_most_128_characters() -> None:
    case = make_case(num_objects=2)
    long_id = dataclasses.replace(case.objects, ids=("o" * 129, case.objects.ids[1]))
    with pytest.raises(CaseFormatError, match=r"bad id: objects.ids\[0\] = .* has 129 characters"):
        dataclasses.replace(case, objects=long_id).validate()


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("x", 1e308, r"implausible value: ego.x\[3\] = 1e\+308 \(\|x\| <= 1e\+07 m\)"),
        ("y", -2e7, r"implausible value: ego.y\[3\] = -20000000.0 \(\|y\| <= 1e\+07 m\)"),
    ],
)
def test_states_must_be_plausible(field: str, value: float, match: str) -> None:
    case = make_case()
    column = getattr(case.ego, field).copy()
    column[3] = value
    with pytest.raises(CaseFormatError, match=match):
        dataclasses.replace(case, ego=dataclasses.replace(case.ego, **{field: column})).validate()


def test_sizes_must_be_plausible() -> None:
    case = make_case()
    with pytest.raises(CaseFormatError, match=r"implausible size: ego.length_m = 1e\+308 m > 100 m"):
        dataclasses.replace(case, ego=dataclasses.replace(case.ego, length_m=1e308)).validate()
