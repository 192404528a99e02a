"""The fast decoder of case files (issue 16, item 4) accepts exactly what the field-by-field
reader accepts, gives the same case, and lets that reader word every error.

Each mutation below is one the fast path must *not* wave through; the reference is the
field-by-field scan (``mcap_io._Scan`` without ``fast``), run on the same bytes.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from badcases import BAD_CASES, make_case, raw_from_case, raw_mcap_bytes

from drarl_sumo import mcap_io
from drarl_sumo.cases import CaseLimits
from drarl_sumo.errors import CaseFormatError
from drarl_sumo.mcap_io import case_from_bytes, case_to_bytes

SAMPLES = sorted((Path(__file__).resolve().parents[1] / "scenarios" / "samples").glob("*/cases/*.mcap"))
FIELDS = ("x", "y", "yaw", "vx", "vy", "length_m", "width_m", "valid")


def _slow(data: bytes, limits: CaseLimits = mcap_io.DEFAULT_LIMITS, check_net: bool = False):
    """``case_from_bytes`` with the field-by-field scan only."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(mcap_io, "_scan_messages", lambda d, lim, crc: mcap_io._Scan(lim).run(d, crc_checked=crc))
        return case_from_bytes(data, limits=limits, check_net=check_net)


def _outcome(fn: Callable[[], object]) -> str:
    try:
        fn()
    except CaseFormatError as err:
        return f"error: {err}"
    return "accepted"


def _same_case(a, b) -> None:
    assert a.objects.ids == b.objects.ids
    assert a.objects.kinds == b.objects.kinds
    for name in FIELDS:
        assert np.array_equal(getattr(a.objects, name), getattr(b.objects, name), equal_nan=True), name
    for name in ("x", "y", "yaw", "vx", "vy"):
        assert np.array_equal(getattr(a.ego, name), getattr(b.ego, name)), name
    assert np.array_equal(a.t, b.t)


@pytest.mark.parametrize("path", SAMPLES, ids=lambda p: p.parent.parent.name)
def test_the_fast_path_reads_the_sample_cases_as_the_slow_one(path):
    data = path.read_bytes()
    _same_case(case_from_bytes(data, check_net=False), _slow(data))


@pytest.fixture(params=["one batch", "a batch of 3 states"])
def batch(request, monkeypatch):
    """The fast path copies states in batches of messages (``_FAST_BATCH_STATES``); with 3, the
    small cases below span many batches, objects appearing and leaving between them."""
    if request.param != "one batch":
        monkeypatch.setattr(mcap_io, "_FAST_BATCH_STATES", 3)
    return request.param


def test_the_fast_path_takes_the_valid_case(monkeypatch, batch):
    """A valid case never falls back (else the speed-up would be lost without a sign)."""
    data = case_to_bytes(make_case(num_objects=12, num_frames=30))

    def no_fallback(d, lim, crc):
        found = mcap_io._Scan(lim, fast=True).run(d, crc_checked=crc)
        found.ego.finish()
        found.objects.finish()
        return found

    monkeypatch.setattr(mcap_io, "_scan_messages", no_fallback)
    _same_case(case_from_bytes(data, check_net=False), _slow(data))


@pytest.mark.parametrize("name", sorted(BAD_CASES))
def test_every_bad_case_gets_the_slow_paths_error(name, tmp_path, request):
    bad = BAD_CASES[name]
    if bad.needs_net:
        request.getfixturevalue("fake_nets")
    data = bad.build(tmp_path).read_bytes()
    limits = bad.limits or mcap_io.DEFAULT_LIMITS
    fast = _outcome(lambda: case_from_bytes(data, limits=limits))
    assert fast.startswith("error: ")
    assert fast == _outcome(lambda: _slow(data, limits, check_net=True))


def _objects(k: int) -> Callable[[dict], list]:
    return lambda raw: raw.messages["/objects"][k][1]["objects"]


def _mutations() -> dict[str, Callable[[object], None]]:
    def set_field(k: int, i: int, key: str, value) -> Callable[[object], None]:
        def mutate(raw) -> None:
            raw.messages["/objects"][k][1]["objects"][i][key] = value

        return mutate

    def raw_payload(k: int, text: bytes) -> Callable[[object], None]:
        def mutate(raw) -> None:
            raw.messages["/objects"][k] = (raw.messages["/objects"][k][0], text)

        return mutate

    def twice(raw) -> None:
        listed = raw.messages["/objects"][3][1]["objects"]
        listed.append(dict(listed[0]))

    def ego(key: str, value) -> Callable[[object], None]:
        def mutate(raw) -> None:
            raw.messages["/ego"][4][1][key] = value

        return mutate

    def drop(key: str) -> Callable[[object], None]:
        def mutate(raw) -> None:
            del raw.messages["/objects"][2][1]["objects"][0][key]

        return mutate

    def with_extra(field: bytes, topic: str = "/objects") -> Callable[[object], None]:
        def mutate(raw) -> None:
            ns, body = raw.messages[topic][3]
            text = json.dumps(body).encode()
            raw.messages[topic][3] = (ns, text[:-1] + b", " + field + b"}")

        return mutate

    return {
        "an id twice in a frame": twice,
        "an empty id": set_field(2, 0, "id", ""),
        "a numeric id": set_field(2, 0, "id", 7),
        "an unknown kind": set_field(2, 0, "kind", "tram"),
        "a kind that changes": set_field(5, 0, "kind", "static"),
        "a size that changes": set_field(5, 0, "length", 9.5),
        "a bool for a number": set_field(2, 0, "x", True),
        "a string for a number": set_field(2, 0, "x", "1.0"),
        "a missing field": drop("vy"),
        "NaN": set_field(2, 0, "x", float("nan")),
        "infinity": set_field(2, 0, "x", float("inf")),
        "a number beyond float": raw_payload(
            2,
            b'{"t": 10.2, "objects": [{"id": "vehicle0", "kind": "vehicle", '
            b'"x": 1e999, "y": 0, "yaw": 0, "vx": 0, "vy": 0, "length": 4.5, "width": 1.8}]}',
        ),
        "an integer beyond float": set_field(2, 0, "y", 10**400),
        "objects not a list": raw_payload(2, b'{"t": 10.2, "objects": {}}'),
        "a message that is a list": raw_payload(2, b"[1, 2]"),
        "a lone surrogate id": set_field(2, 0, "id", "\ud800"),
        "ego time not increasing": ego("t", 0.0),
        "ego box that changes": ego("width", 2.5),
        "ego NaN": ego("vx", float("nan")),
        "an ego bool": ego("x", False),
        "invalid UTF-8 in an unknown field": with_extra(b'"note": "\xff"'),
        "an invalid UTF-8 key": with_extra(b'"\xfe": 0'),
        "an unknown field of 4301 digits": with_extra(b'"n": ' + b"7" * 4301),
        "deep nesting in an unknown field": with_extra(b'"z": ' + b"[" * 1500 + b"]" * 1500),
        "invalid UTF-8 in an unknown ego field": with_extra(b'"note": "\xff"', topic="/ego"),
        "an unknown field": with_extra(b'"note": "fine"'),
    }


@pytest.mark.parametrize("name", sorted(_mutations()))
def test_a_mutation_is_judged_as_the_slow_path_judges_it(name, batch):
    raw = copy.deepcopy(raw_from_case(make_case(num_objects=4, num_frames=12)))
    _mutations()[name](raw)
    data = raw_mcap_bytes(raw)
    fast = _outcome(lambda: case_from_bytes(data, check_net=False))
    assert fast == _outcome(lambda: _slow(data))
    if name != "an unknown field":  # json accepts it (a lone surrogate id: refused by the case model)
        assert fast.startswith("error: "), fast


def test_equal_keys_the_last_one_counts_in_both_paths():
    raw = copy.deepcopy(raw_from_case(make_case(num_objects=2, num_frames=6)))
    ns, body = raw.messages["/objects"][1]
    text = raw_mcap_bytes(raw)  # the valid case, for the reference below
    obj = body["objects"][0]
    first = json.dumps(obj)[1:]  # '"id": ..., "x": ..., ...}': an earlier x goes in front of it
    dup = f'{{"t": {body["t"]!r}, "objects": [{{"x": 999.0, {first}'
    rest = "".join(f", {json.dumps(o)}" for o in body["objects"][1:])
    raw.messages["/objects"][1] = (ns, (dup + rest + "]}").encode())
    data = raw_mcap_bytes(raw)
    fast, slow = case_from_bytes(data, check_net=False), _slow(data)
    _same_case(fast, slow)
    _same_case(fast, case_from_bytes(text, check_net=False))  # the last x (the true one) was kept
