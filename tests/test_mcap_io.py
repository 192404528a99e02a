"""Cases to and from MCAP: exact round trips, the file layout, every broken file, atomic writes."""

from __future__ import annotations

import dataclasses
import io
import json
import os
from datetime import UTC
from pathlib import Path

import hypothesis.extra.numpy as hnp
import numpy as np
import pytest
from badcases import BAD_CASES, flip_byte, make_case, raw_from_case, raw_mcap_bytes, with_objects_reversed
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType

from drarl_sumo import mcap_io, nets
from drarl_sumo.cases import ID_PATTERN, OBJECT_KINDS, Case, CaseLimits, EgoTrack, ObjectTracks, cases_equal
from drarl_sumo.errors import CaseFormatError, ConfigError
from drarl_sumo.mcap_io import case_from_bytes, case_metadata, case_to_bytes, read_case, write_case

FINITE = st.floats(allow_nan=False, allow_infinity=False)
#: every value the format allows (cases.MAX_ABS_POSITION_M, MAX_SIZE_M)
BOUNDED = {"x": st.floats(-1e7, 1e7), "y": st.floats(-1e7, 1e7), "yaw": FINITE}
BOUNDED |= {"vx": FINITE, "vy": FINITE}
SIZES = st.floats(min_value=1e-6, max_value=100.0)
NAMES = st.text(min_size=1, max_size=8)
IDS = st.from_regex(ID_PATTERN, fullmatch=True)


@st.composite
def random_cases(draw: st.DrawFn) -> Case:
    """Cases with random sizes, ids (any unicode), kinds, float values and presence masks."""
    T = draw(st.integers(1, 12))
    N = draw(st.integers(0, 5))
    dt = draw(st.sampled_from([0.05, 0.1, 0.5, 1.0]))
    t0 = draw(st.floats(0.0, 1e5))
    t = t0 + dt * np.arange(T)
    valid = draw(hnp.arrays(bool, (N, T)))
    for i in range(N):  # every object is seen at least once
        valid[i, draw(st.integers(0, T - 1))] = True
    state = {name: draw(hnp.arrays(np.float64, (N, T), elements=BOUNDED[name])) for name in BOUNDED}
    objects = ObjectTracks(
        ids=tuple(draw(st.lists(NAMES, min_size=N, max_size=N, unique=True))),
        kinds=tuple(draw(st.lists(st.sampled_from(OBJECT_KINDS), min_size=N, max_size=N))),
        length_m=draw(hnp.arrays(np.float64, (N,), elements=SIZES)),
        width_m=draw(hnp.arrays(np.float64, (N,), elements=SIZES)),
        valid=valid,
        **state,
    )
    ego = EgoTrack(
        *(draw(hnp.arrays(np.float64, (T,), elements=BOUNDED[name])) for name in BOUNDED),
        length_m=draw(SIZES),
        width_m=draw(SIZES),
    )
    return Case(
        case_id=draw(IDS),
        vehicle_id=draw(IDS),
        net=draw(NAMES),
        net_sha256=draw(st.text(alphabet="0123456789abcdef", min_size=64, max_size=64)),
        dt=dt,
        t=t,
        ego_route=tuple(draw(st.lists(NAMES, min_size=1, max_size=3))),
        disengagement_time=draw(st.floats(float(t[0]), float(t[-1]))),
        source=draw(st.text(max_size=10)),
        created_at=draw(st.datetimes(timezones=st.just(UTC))).isoformat(),
        ego=ego,
        objects=objects,
    ).validate()


# ------------------------------------------------------------------------------ round trips


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=random_cases())
def test_round_trip_is_exact(case: Case) -> None:
    back = case_from_bytes(case_to_bytes(case), check_net=False)
    assert cases_equal(back, case.canonical())
    assert back.objects.ids == tuple(
        case.objects.ids[i] for i in np.argsort(case.objects.first_frames(), kind="stable")
    )


def test_round_trip_through_a_file(tmp_path: Path, fake_nets: Path) -> None:
    case = make_case(num_objects=5, num_frames=40)
    path = write_case(case, tmp_path / "case.mcap")
    assert path == tmp_path / "case.mcap"
    back = read_case(path)
    assert cases_equal(back, case)
    assert back.summary() == case.summary()


def test_bytes_are_deterministic() -> None:
    assert case_to_bytes(make_case(seed=5)) == case_to_bytes(make_case(seed=5))


def test_objects_read_in_order_of_first_appearance() -> None:
    case = make_case(num_objects=4)
    back = case_from_bytes(case_to_bytes(with_objects_reversed(case)), check_net=False)
    assert back.objects.ids == case.objects.ids
    assert cases_equal(back, case)


def test_an_independent_writer_of_the_format_is_read_back() -> None:
    """The layout in badcases.raw_from_case, written by mcap directly, reads as the same case."""
    case = make_case(num_objects=4, num_frames=25)
    assert cases_equal(case_from_bytes(raw_mcap_bytes(raw_from_case(case)), check_net=False), case)


@pytest.mark.parametrize("later", [99.0, 0.0, -1.0])
def test_an_object_size_that_changes_in_a_later_frame_is_refused(later: float) -> None:
    # one size per object (the format's rule): before, later sizes were silently dropped, so a
    # length of -1 or a width of 0 in frame 5 was accepted
    case = make_case(num_objects=2)
    raw = raw_from_case(case)
    for _, frame in raw.messages["/objects"][5:]:
        for obj in frame["objects"]:
            obj["width"] = later
    with pytest.raises(
        CaseFormatError, match=r"object size changes: .* is [0-9.]+ x -?[0-9.]+ m at /objects t="
    ):
        case_from_bytes(raw_mcap_bytes(raw), check_net=False)


@pytest.mark.parametrize("later", [4.6, 0.0, -1e-9])
def test_an_ego_size_that_changes_in_a_later_frame_is_refused(later: float) -> None:
    # found by fuzzing: only the first /ego frame's size was read (a width of -1e-9 later passed)
    raw = raw_from_case(make_case())
    for _, frame in raw.messages["/ego"][5:]:
        frame["width"] = later
    with pytest.raises(CaseFormatError, match=r"ego size changes: was 4.5 x 1.8 m, is 4.5 x .* m at /ego t="):
        case_from_bytes(raw_mcap_bytes(raw), check_net=False)


# ------------------------------------------------------------------------------ file layout


def _layout(case, version: str):
    reader = make_reader(io.BytesIO(case_to_bytes(case, version=version)))
    header = reader.get_header()
    assert (header.profile, header.library) == ("drarl", "drarl-sumo")
    [meta] = list(reader.iter_metadata())
    assert meta.name == "drarl.case"
    assert meta.metadata["schema_version"] == version
    assert json.loads(meta.metadata["ego_route"]) == list(case.ego_route)
    assert float(meta.metadata["dt"]) == case.dt
    assert all(isinstance(v, str) for v in meta.metadata.values())
    summary = reader.get_summary()
    assert summary is not None
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    schemas = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
    for schema in schemas.values():
        assert schema.encoding == "jsonschema"
        assert json.loads(schema.data)["type"] == "object"
    assert {ch.message_encoding for ch in summary.channels.values()} == {"json"}
    messages: dict[str, list[tuple[int, dict]]] = {}
    order = []
    for _, channel, message in reader.iter_messages(log_time_order=False):
        messages.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
        order.append(channel.topic)
    assert [ns for ns, _ in messages["/ego"]] == [round(t * 1e9) for t in case.t]
    assert messages["/disengagement"] == [
        (round(case.disengagement_time * 1e9), {"t": case.disengagement_time})
    ]
    ego0 = messages["/ego"][0][1]
    assert set(ego0) == {"t", "x", "y", "yaw", "vx", "vy", "length", "width"}
    assert ego0["x"] == case.ego.x[0]
    return {topic: s.name for topic, s in schemas.items()}, messages, order


def test_file_layout_matches_the_format_v1(fake_nets: Path) -> None:
    case = make_case(num_objects=3, num_frames=20)
    schemas, messages, _ = _layout(case, "drarl.case/1")
    assert schemas == {
        "/ego": "drarl.EgoState",
        "/objects": "drarl.ObjectList",
        "/disengagement": "drarl.Disengagement",
    }
    for k, (_, frame) in enumerate(messages["/objects"]):  # only the objects present in the frame
        assert [o["id"] for o in frame["objects"]] == [
            case.objects.ids[i] for i in np.flatnonzero(case.objects.valid[:, k])
        ]
    obj = messages["/objects"][0][1]["objects"][0]
    assert set(obj) == {"id", "kind", "x", "y", "yaw", "vx", "vy", "length", "width"}


def test_file_layout_matches_the_format_v2(fake_nets: Path) -> None:
    import base64

    case = make_case(num_objects=5, num_frames=20)
    schemas, messages, order = _layout(case, "drarl.case/2")
    assert schemas == {"/ego": "drarl.EgoState", "/object_table": "drarl.ObjectTable",
                       "/objects": "drarl.ObjectColumns",
                       "/disengagement": "drarl.Disengagement"}  # fmt: skip
    assert order.index("/object_table") < order.index("/objects")  # the table comes first
    [(ns, table)] = messages["/object_table"]
    assert ns == round(case.t[0] * 1e9)
    objs = case.objects
    assert table == {"ids": list(objs.ids), "kinds": list(objs.kinds), "length": objs.length_m.tolist(),
                     "width": objs.width_m.tolist()}  # fmt: skip
    for k, (_, frame) in enumerate(messages["/objects"]):
        assert set(frame) == {"t", "rows", "state"}
        assert frame["t"] == case.t[k]
        rows = np.frombuffer(base64.b64decode(frame["rows"]), dtype="<i4")
        assert rows.tolist() == np.flatnonzero(objs.valid[:, k]).tolist()  # increasing rows
        state = np.frombuffer(base64.b64decode(frame["state"]), dtype="<f8").reshape(-1, 5)
        for j, name in enumerate(("x", "y", "yaw", "vx", "vy")):
            assert np.array_equal(state[:, j], getattr(objs, name)[rows, k])  # bit for bit


def test_both_versions_read_as_the_same_case(fake_nets: Path) -> None:
    case = make_case(num_objects=9, num_frames=40)
    shuffled = dataclasses.replace(case, objects=case.objects.take(np.arange(9)[::-1]))  # not in order
    for c in (case, shuffled):
        v1 = case_from_bytes(case_to_bytes(c, version="drarl.case/1"), check_net=False)
        v2 = case_from_bytes(case_to_bytes(c, version="drarl.case/2"), check_net=False)
        assert cases_equal(v1, v2)
        assert cases_equal(v2, c.canonical())
    with pytest.raises(ConfigError, match="unknown case format"):
        case_to_bytes(case, version="drarl.case/3")


# -------------------------------------------------------------------------------- bad files


@pytest.mark.usefixtures("fake_nets")
@pytest.mark.parametrize("name", sorted(BAD_CASES))
def test_every_bad_case_raises_a_clear_case_format_error(name: str, tmp_path: Path) -> None:
    bad = BAD_CASES[name]
    path = bad.build(tmp_path)
    limits = bad.limits or CaseLimits()
    with pytest.raises(CaseFormatError) as info:
        read_case(path, limits=limits)
    message = str(info.value)
    assert bad.expect in message.lower(), message
    assert str(path) in message
    assert "\n" not in message
    with pytest.raises(CaseFormatError) as from_bytes:
        case_from_bytes(path.read_bytes(), limits=limits)
    assert bad.expect in str(from_bytes.value).lower()


def test_bad_case_registry_covers_the_documented_problems() -> None:
    required = {
        "not_mcap",
        "empty",
        "truncated",
        "crc_mismatch",
        "unknown_schema_version",
        "missing_channel",
        "missing_metadata",
        "non_finite",
        "time_not_increasing",
        "inconsistent_dt",
        "unknown_net",
        "net_hash_mismatch",
        "disengagement_outside",
        "duplicate_ids",
        "too_many_objects",
        "too_many_frames",
        "too_many_bytes",
    }
    assert required <= set(BAD_CASES)
    assert all(bad.expect == bad.expect.lower() for bad in BAD_CASES.values())


def test_limit_cases_read_fine_with_default_limits(tmp_path: Path) -> None:
    for name in ("too_many_objects", "too_many_frames", "too_many_bytes"):
        read_case(BAD_CASES[name].build(tmp_path), check_net=False)


def test_net_checks(tmp_path: Path, fake_nets: Path) -> None:
    case = make_case()
    assert case.net_sha256 == nets.get_net("intersection").sha256
    assert cases_equal(read_case(write_case(case, tmp_path / "ok.mcap")), case)
    wrong = write_case(make_case(net_sha256="0" * 64), tmp_path / "wrong.mcap")
    with pytest.raises(CaseFormatError, match="net hash mismatch"):
        read_case(wrong)
    assert read_case(wrong, check_net=False).net_sha256 == "0" * 64


def test_byte_limit_is_checked_before_reading(tmp_path: Path) -> None:
    path = tmp_path / "big.mcap"
    path.write_bytes(b"x" * 2000)  # not an MCAP either: the size must be reported first
    with pytest.raises(CaseFormatError, match="too many bytes: case is 2000 bytes > max_bytes = 1000"):
        read_case(path, limits=CaseLimits(max_bytes=1000))


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(CaseFormatError, match="cannot read"):
        read_case(tmp_path / "nope.mcap")


_GOOD = case_to_bytes(make_case(num_objects=2, num_frames=30))
_LABELS = ("empty:", "not an MCAP:", "truncated MCAP:", "corrupt MCAP:", "crc mismatch:")


def test_every_truncation_is_rejected_as_truncated() -> None:
    for cut in range(len(_GOOD)):
        with pytest.raises(CaseFormatError, match=r"^(truncated MCAP|empty):"):
            case_from_bytes(_GOOD[:cut], check_net=False)


def test_every_flipped_byte_is_rejected() -> None:
    """No single corrupted byte anywhere in the file goes unnoticed (CRCs, magic, DataEnd)."""
    for pos in range(len(_GOOD)):
        with pytest.raises(CaseFormatError) as info:
            case_from_bytes(flip_byte(_GOOD, pos), check_net=False)
        assert str(info.value).startswith(_LABELS), (pos, str(info.value))


@pytest.mark.parametrize("compression", [CompressionType.NONE, CompressionType.LZ4, CompressionType.ZSTD])
def test_files_without_data_crc_are_refused_unless_allowed(compression: CompressionType) -> None:
    case = make_case(num_objects=3, num_frames=15)
    data = raw_mcap_bytes(raw_from_case(case), compression=compression, data_crcs=False)
    with pytest.raises(CaseFormatError, match=r"no crc: the data section has no CRC .*--allow-no-crc"):
        case_from_bytes(data, check_net=False)
    relaxed = CaseLimits(require_crcs=False)
    assert cases_equal(case_from_bytes(data, check_net=False, limits=relaxed), case)


# ---------------------------------------------------------------------------- atomic writes


def test_invalid_case_leaves_existing_file_intact_and_no_temp_file(tmp_path: Path) -> None:
    path = write_case(make_case(seed=1), tmp_path / "case.mcap")
    before = path.read_bytes()
    broken = dataclasses.replace(make_case(seed=2), disengagement_time=1e6)
    with pytest.raises(CaseFormatError, match="disengagement outside the log"):
        write_case(broken, path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["case.mcap"]


def test_failed_write_leaves_existing_file_intact_and_no_temp_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = write_case(make_case(seed=1), tmp_path / "case.mcap")
    before = path.read_bytes()

    def failing_fsync(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(mcap_io.os, "fsync", failing_fsync)
    with pytest.raises(OSError, match="No space left"):
        write_case(make_case(seed=2), path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["case.mcap"]


def test_write_replaces_an_existing_file(tmp_path: Path) -> None:
    path = tmp_path / "case.mcap"
    write_case(make_case(seed=1), path)
    write_case(make_case(seed=2), path)
    assert cases_equal(read_case(path, check_net=False), make_case(seed=2))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["case.mcap"]
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(path).st_mode & 0o777 == 0o666 & ~umask  # like open(): not mkstemp's 0600


def test_case_metadata_reads_the_ids_without_the_messages() -> None:
    case = make_case()
    meta = case_metadata(case_to_bytes(case))
    assert (meta["case_id"], meta["vehicle_id"], meta["net"]) == (case.case_id, case.vehicle_id, case.net)
    with pytest.raises(CaseFormatError, match="not an MCAP"):
        case_metadata(b"not an mcap at all")
