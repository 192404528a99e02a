"""The columnar case format ``drarl.case/2``: an independent writer of its description reads
back as the case, and each way a hostile upload can break it is refused with a clear error.

The files are built by ``badcases.raw_v2_from_case`` (the format's description, written with
the mcap library), then one thing is broken.
"""

from __future__ import annotations

import base64
import copy
import struct
from collections.abc import Callable

import numpy as np
import pytest
from badcases import make_case, raw_from_case, raw_mcap_bytes, raw_v2_from_case

from drarl_sumo.cases import CaseLimits, cases_equal
from drarl_sumo.errors import CaseFormatError
from drarl_sumo.mcap_io import case_from_bytes, case_to_bytes

CASE = make_case(num_objects=5, num_frames=16)


def _read(raw, limits: CaseLimits | None = None):
    return case_from_bytes(raw_mcap_bytes(raw), check_net=False, limits=limits or CaseLimits())


def _raw():
    return copy.deepcopy(raw_v2_from_case(CASE))


def test_an_independent_writer_of_the_format_is_read_back():
    assert cases_equal(_read(_raw()), CASE)


def test_the_writer_and_the_description_agree():
    """Our writer's bytes and the description's read as the same case."""
    assert cases_equal(case_from_bytes(case_to_bytes(CASE), check_net=False), _read(_raw()))


def _b64_ints(values) -> str:
    return base64.b64encode(struct.pack(f"<{len(values)}i", *values)).decode()


def _rows(raw, k: int) -> list[int]:
    data = base64.b64decode(raw.messages["/objects"][k][1]["rows"])
    return list(struct.unpack(f"<{len(data) // 4}i", data))


def _states(raw, k: int) -> list[float]:
    data = base64.b64decode(raw.messages["/objects"][k][1]["state"])
    return list(struct.unpack(f"<{len(data) // 8}d", data))


def _set_frame(raw, k: int, rows: list[int] | None = None, states: list[float] | None = None) -> None:
    frame = raw.messages["/objects"][k][1]
    if rows is not None:
        frame["rows"] = _b64_ints(rows)
    if states is not None:
        frame["state"] = base64.b64encode(struct.pack(f"<{len(states)}d", *states)).decode()


def _table(raw) -> dict:
    return raw.messages["/object_table"][0][1]


def _mutations() -> dict[str, tuple[Callable[[object], None], str]]:
    """name -> (mutate the raw case, the error's expected start)."""

    def no_table(raw):
        del raw.messages["/object_table"]

    def table_twice(raw):
        raw.messages["/object_table"].append(raw.messages["/object_table"][0])

    def table_after_objects(raw):
        table = raw.messages.pop("/object_table")
        disengagement = raw.messages.pop("/disengagement")
        raw.messages["/object_table"], raw.messages["/disengagement"] = table, disengagement

    def table_field(key, value):
        return lambda raw: _table(raw).__setitem__(key, value)

    def frame_field(k, key, value):
        return lambda raw: raw.messages["/objects"][k][1].__setitem__(key, value)

    def swap_rows(raw):
        rows, states = _rows(raw, 8), _states(raw, 8)
        assert len(rows) >= 2
        _set_frame(raw, 8, [rows[1], rows[0], *rows[2:]], states[5:10] + states[:5] + states[10:])

    def row_twice(raw):
        rows, states = _rows(raw, 8), _states(raw, 8)
        _set_frame(raw, 8, [rows[0], *rows], states[:5] + states)

    def row(value):
        def mutate(raw):
            rows = _rows(raw, 8)
            _set_frame(raw, 8, [*rows[:-1], value])

        return mutate

    def short_state(raw):
        _set_frame(raw, 8, states=_states(raw, 8)[:-1])

    def state_value(j, value):
        def mutate(raw):
            states = _states(raw, 8)
            states[j] = value
            _set_frame(raw, 8, states=states)

        return mutate

    def extra_object(raw):
        table = _table(raw)
        for key, value in (("ids", "ghost"), ("kinds", "vehicle"), ("length", 4.5), ("width", 1.8)):
            table[key].append(value)

    def table_out_of_order(raw):
        table = _table(raw)  # objects 0 and 1 appear first at frames 0 and 1: swap them in the table
        for key in table:
            table[key][0], table[key][1] = table[key][1], table[key][0]
        for k in range(len(raw.messages["/objects"])):
            rows, states = _rows(raw, k), _states(raw, k)
            swapped = sorted(({0: 1, 1: 0}.get(r, r), j) for j, r in enumerate(rows))
            _set_frame(
                raw, k, [r for r, _ in swapped], [v for _, j in swapped for v in states[5 * j : 5 * j + 5]]
            )

    def as_version(version):
        return lambda raw: raw.metadata.__setitem__("schema_version", version)

    def v1_channels_in_v2(raw):
        v1 = raw_from_case(CASE)
        raw.messages["/objects"] = v1.messages["/objects"]
        raw.schema_names["/objects"] = "drarl.ObjectList"

    def huge_time(raw):
        ns, _ = raw.messages["/objects"][2]
        raw.messages["/objects"][2] = (ns, b'{"t": 1e400, "rows": "", "state": ""}')

    def table_in_v1(first: bool, metadata: bool = True):
        def mutate(raw):
            v1 = raw_from_case(CASE)
            table = raw.messages["/object_table"]
            raw.messages.clear()
            raw.metadata = {**raw.metadata, "schema_version": "drarl.case/1"} if metadata else None
            raw.schema_names["/objects"] = "drarl.ObjectList"
            if first:
                raw.messages["/object_table"] = table
            raw.messages.update(v1.messages)
            if not first:
                raw.messages["/object_table"] = table

        return mutate

    def frame_time(raw):
        raw.messages["/objects"][3][1]["t"] += 0.05

    return {
        "no table": (no_table, "missing object table: /objects message 0 comes before"),
        "the table twice": (table_twice, "bad object table: more than one /object_table"),
        "the table after the objects": (table_after_objects, "missing object table"),
        "table lists of other lengths": (
            table_field("width", [1.0]),
            "bad object table: /object_table lists 5 ids",
        ),
        "an id twice in the table": (
            table_field("ids", ["a", "b", "a", "c", "d"]),
            "duplicate object id: 'a'",
        ),
        "an unknown kind": (table_field("kinds", ["tram"] * 5), "unknown kind"),
        "an empty id": (table_field("ids", ["", "b", "c", "d", "e"]), "empty id"),
        "a negative size": (table_field("length", [-1.0] * 5), "non-positive size"),
        "ids not a list": (
            table_field("ids", "abcde"),
            "bad message: /object_table message 0: Expected `array`",
        ),
        "an unknown table field": (table_field("note", 1), "bad message: /object_table message 0:"),
        "a number as an id": (table_field("ids", [1, 2, 3, 4, 5]), "bad message: /object_table message 0:"),
        "rows not whole int32": (
            frame_field(8, "rows", base64.b64encode(b"\0\0\0").decode()),
            "bad message: /objects t=",
        ),
        "rows that are not base64": (frame_field(8, "rows", "%%%"), "bad message: /objects message 8:"),
        "rows that are a list": (frame_field(8, "rows", [0, 1]), "bad message: /objects message 8:"),
        "a state too short": (short_state, "bad message: /objects t="),
        "rows not increasing": (swap_rows, "rows not increasing: /objects t="),
        "a row twice in a frame": (row_twice, "rows not increasing"),
        "a row past the table": (row(5), "unknown object row: /objects t="),
        "a negative row": (row(-1), "unknown object row"),
        "a NaN state": (state_value(0, float("nan")), "non-finite value: objects.x"),
        "an infinite speed": (state_value(3, float("inf")), "non-finite value: objects.vx"),
        "an implausible position": (state_value(1, 1e9), "implausible value: objects.y"),
        "an unknown frame field": (frame_field(2, "note", "x"), "bad message: /objects message 2:"),
        "a time beyond float": (huge_time, "bad message: /objects message 2: Number out of range"),
        "a table object never seen": (extra_object, "object never seen: 'ghost'"),
        "the table out of order": (table_out_of_order, "object table out of order"),
        "frame times that disagree": (frame_time, "frame times disagree"),
        "a table before v1 objects": (
            table_in_v1(True),
            "bad channel: '/object_table' is not a channel of drarl.case/1",
        ),
        "a table after v1 objects": (
            table_in_v1(False),
            "bad channel: '/object_table' is not a channel of drarl.case/1",
        ),
        "a table beside v1 objects, no metadata yet": (
            table_in_v1(True, metadata=False),
            "bad channel: /object_table beside /objects",
        ),
        "a future version": (
            as_version("drarl.case/3"),
            "unknown schema version: schema_version = 'drarl.case/3'",
        ),
        "v2 channels under v1 metadata": (as_version("drarl.case/1"), "bad channel:"),
        "v1 objects under v2 metadata": (
            v1_channels_in_v2,
            "bad channel: '/objects' has schema 'drarl.ObjectList' (expected 'drarl.ObjectColumns')",
        ),
    }


@pytest.mark.parametrize("name", sorted(_mutations()))
def test_a_broken_columnar_case_is_refused_with_a_clear_error(name):
    mutate, expected = _mutations()[name]
    raw = _raw()
    mutate(raw)
    with pytest.raises(CaseFormatError) as info:
        _read(raw)
    assert str(info.value).startswith(expected) or expected in str(info.value), str(info.value)
    assert "\n" not in str(info.value)


def test_a_case_without_objects():
    empty = make_case(num_objects=0, num_frames=5)
    assert cases_equal(_read(copy.deepcopy(raw_v2_from_case(empty))), empty)
    assert cases_equal(case_from_bytes(case_to_bytes(empty), check_net=False), empty)


def test_the_object_limits_hold_for_the_table_and_the_frames():
    limits = CaseLimits(max_objects=4)
    with pytest.raises(CaseFormatError, match="too many objects: 5 in /object_table > max_objects = 4"):
        _read(_raw(), limits)
    cells = CaseLimits(max_object_frames=5 * 10)
    with pytest.raises(CaseFormatError, match="too many object frames: 5 objects x 11 frames"):
        _read(_raw(), cells)


def test_random_damage_to_the_columns_gives_only_case_format_errors():
    """Flipped bytes, cut and joined strings in the base64 columns and the table: every outcome
    is an accepted case or a CaseFormatError, never another exception."""
    rng = np.random.default_rng(16)
    outcomes = {"accepted": 0, "refused": 0}
    for _ in range(120):
        raw = _raw()
        k = int(rng.integers(len(raw.messages["/objects"])))
        frame = raw.messages["/objects"][k][1]
        key = ["rows", "state"][int(rng.integers(2))]
        data = bytearray(base64.b64decode(frame[key]))
        if data:
            for _ in range(int(rng.integers(1, 4))):
                data[int(rng.integers(len(data)))] = int(rng.integers(256))
        if rng.random() < 0.3:
            data = data[: int(rng.integers(len(data) + 1))]
        frame[key] = base64.b64encode(bytes(data)).decode()
        try:
            _read(raw)
            outcomes["accepted"] += 1
        except CaseFormatError:
            outcomes["refused"] += 1
    assert outcomes["refused"] > 60  # most damage is found (a flipped low mantissa byte is not)


def test_convert_goes_both_ways_and_back_to_the_same_bytes(tmp_path, capsys):
    """A shipped drarl.case/1 sample converted to /2 and back is the very same file."""
    from pathlib import Path

    from drarl_sumo.cli import main

    sample = next((Path(__file__).resolve().parents[1] / "scenarios/samples/casual/cases").glob("*.mcap"))
    v2, v1 = tmp_path / "v2.mcap", tmp_path / "v1.mcap"
    assert main(["case", "convert", str(sample), "--out", str(v2)]) == 0
    assert "drarl.case/2 (was drarl.case/1)" in capsys.readouterr().out
    assert v2.stat().st_size < 0.8 * sample.stat().st_size
    assert main(["case", "validate", str(v2)]) == 0
    assert "valid drarl.case/2 case" in capsys.readouterr().out
    assert main(["case", "convert", str(v2), "--out", str(v1), "--format", "drarl.case/1"]) == 0
    assert v1.read_bytes() == sample.read_bytes()


def test_the_longest_ids_fit_the_table():
    """1 000 objects with 128-character ids of astral characters (12 bytes each in JSON's
    escapes): the table (1.5 MB) is within its limit, so what the writer writes is read back
    (the limit was the 1 KiB an object of an /objects message: 1.03 MB, and such a case was
    written but refused)."""
    import dataclasses

    case = make_case(num_objects=1000, num_frames=3)
    ids = tuple(f"{i:04d}" + "\U0001f600" * 124 for i in range(1000))
    case = dataclasses.replace(case, objects=dataclasses.replace(case.objects, ids=ids))
    back = case_from_bytes(case_to_bytes(case), check_net=False)
    assert back.objects.ids == ids


def test_a_lone_surrogate_id_is_refused_in_both_versions():
    """JSON can spell a lone UTF-16 surrogate ("\\ud800"); no file name, zenoh key or log line
    takes it, and drarl.case/1 used to accept it."""
    v1 = raw_from_case(CASE)
    for _, frame in v1.messages["/objects"]:
        for obj in frame["objects"]:
            if obj["id"] == CASE.objects.ids[0]:
                obj["id"] = "car\ud800"
    with pytest.raises(CaseFormatError, match="is not text"):
        _read(v1)
    v2 = _raw()
    _table(v2)["ids"][0] = "car\ud800"
    with pytest.raises(CaseFormatError, match="bad message: /object_table message 0"):
        _read(v2)
