"""The reason record as data (``drarl_sumo.reasons``): JSON round trip, the service's answers,
``drarl reason --json`` files, validation errors, and no torch on import."""

from __future__ import annotations

import copy
import json
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from drarl_sumo.errors import CaseFormatError, DrarlError, ReasonFormatError
from drarl_sumo.reasons import TIME_TOLERANCE_S, VERDICTS, ObjectReason, ReasonRecord, read_reasons

REPO = Path(__file__).resolve().parents[1]

#: A ``drarl reason --json`` line (the cut_in sample's, with a reaction added).
LINE: dict[str, Any] = {
    "case_id": "case-982ac81863b31ccb",
    "file": "scenarios/samples/cut_in/cases/case-982ac81863b31ccb.mcap",
    "verdict": "policy_failure",
    "d_time": 59.400000000000006,
    "objects": [
        {
            "id": "bg_veh24",
            "kind": "vehicle",
            "b_time": 48.9,
            "d_time": 59.4,
            "min_e": 6.172e-147,
            "distance_m": 13.92,
        }
    ],
    "reactions": [
        {
            "id": "bg_veh30",
            "kind": "vehicle",
            "b_time": 52.4,
            "d_time": 59.4,
            "min_e": 3.1e-06,
            "distance_m": 17.5,
            "reaction_to": "bg_veh24",
        }
    ],
}
CASUAL: dict[str, Any] = {
    "case_id": "case-eddf190f8099a03c",
    "file": "",
    "verdict": "casual",
    "d_time": 35.4,
    "objects": [],
    "reactions": [],
}


def _record() -> ReasonRecord:
    return ReasonRecord(
        case_id="case-1",
        file="cases/case-1.mcap",
        verdict="policy_failure",
        d_time=12.000000000000002,
        objects=(ObjectReason("rusher", "pedestrian", 8.123456, 12.0, 1.23456e-9, 4.56789, (8.1, 8.6)),),
        reactions=(ObjectReason("bike", "cyclist", 9.5, 12.0, 2e-5, 3.0, reaction_to="rusher"),),
    )


# ---------------------------------------------------------------------------------- round trip


def test_to_json_from_json_round_trip() -> None:
    record = _record().validate()
    text = json.dumps(record.to_json())
    back = ReasonRecord.from_json(json.loads(text))
    assert json.dumps(back.to_json()) == text
    assert back.to_json() == record.to_json()
    assert back.flagged[0].ood_times == ()  # in memory only, not part of the JSON
    assert back.objects[0] == ObjectReason("rusher", "pedestrian", 8.123, 12.0, 1.235e-9, 4.57)
    assert back.reactions[0].reaction_to == "rusher"
    assert back.d_time == record.d_time  # the record's d_time is not rounded
    assert ReasonRecord.from_json(back.to_json()) == back  # rounding again changes nothing


@pytest.mark.parametrize("line", [LINE, CASUAL], ids=["policy_failure", "casual"])
def test_a_drarl_reason_line_reads_back_to_the_same_line(line: dict[str, Any]) -> None:
    record = ReasonRecord.from_json(json.loads(json.dumps(line)))
    assert json.dumps(record.to_json()) == json.dumps(line)
    assert record.verdict in VERDICTS
    assert [o.id for o in record.flagged] == [o["id"] for o in line["objects"] + line["reactions"]]


def test_the_reasoning_uses_the_record() -> None:
    from drarl_sumo.reasoning import reason

    assert reason.ObjectReason is ObjectReason
    assert reason.VERDICTS is VERDICTS
    r = _record()
    full = reason.Reason(
        case_id=r.case_id,
        file=r.file,
        verdict=r.verdict,
        objects=r.objects,
        d_time=r.d_time,
        pairs_tested=7,
        config=reason.ReasonConfig(),
        scores=None,
        reactions=r.reactions,
    )
    assert full.record() == r
    assert json.dumps(full.to_json()) == json.dumps(r.to_json())


def test_a_record_stored_before_reactions_existed_reads() -> None:
    old = {k: v for k, v in LINE.items() if k != "reactions"}
    assert ReasonRecord.from_json(old).reactions == ()


def test_b_time_may_pass_d_time_by_the_rounding_only() -> None:
    line = copy.deepcopy(LINE)
    line["objects"][0]["b_time"] = line["objects"][0]["d_time"] + TIME_TOLERANCE_S / 2
    ReasonRecord.from_json(line)
    line["objects"][0]["b_time"] = line["objects"][0]["d_time"] + 2 * TIME_TOLERANCE_S
    with pytest.raises(ReasonFormatError, match=r"objects\[0\]\.b_time"):
        ReasonRecord.from_json(line)


# --------------------------------------------------------------------------- the service


class _Query:
    """What a zenoh query offers a handler (key, parameters, payload, replies)."""

    def __init__(self, key: str, parameters: str = "", payload: str | None = None) -> None:
        self.key_expr = key
        self.parameters = parameters
        self.payload = None if payload is None else SimpleNamespace(to_string=lambda: payload)
        self.replies: list[tuple[str, bytes]] = []
        self.errors: list[dict[str, Any]] = []

    def __enter__(self) -> _Query:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def reply(self, key: str, payload: bytes, **_: Any) -> None:
        self.replies.append((str(key), bytes(payload)))

    def reply_err(self, payload: bytes, **_: Any) -> None:
        self.errors.append(json.loads(payload))


def test_the_service_reply_of_a_reasoned_case_parses() -> None:
    from drarl_sumo.service.server import IngestRole

    # what the reasoning subprocess hands in (service/worker.py): the --json object, compact
    sent = json.dumps(dict(LINE, file=""), separators=(",", ":"))
    record = SimpleNamespace(vehicle_id="av-1", case_id=LINE["case_id"], reason_json=sent)
    query = _Query(f"drarl/reasons/av-1/{LINE['case_id']}")
    IngestRole._reply_record(query, record)
    ((key, payload),) = query.replies
    assert key == f"drarl/reasons/av-1/{LINE['case_id']}"
    assert payload == sent.encode()  # the wire format: the stored text, unchanged
    parsed = ReasonRecord.from_json(json.loads(payload))
    assert parsed.to_json() == dict(LINE, file="")


@pytest.mark.parametrize("status", ["queued", "failed"])
def test_the_service_reply_of_a_case_without_a_reason_is_refused_with_its_state(status: str) -> None:
    from drarl_sumo.service.server import IngestRole

    record = SimpleNamespace(
        vehicle_id="av-1",
        case_id="case-2",
        reason_json=None,
        status=status,
        error="worker died" if status == "failed" else None,
    )
    query = _Query("drarl/reasons/av-1/case-2")
    IngestRole._reply_record(query, record)
    ((_, payload),) = query.replies
    state = "pending" if status == "queued" else "failed"
    with pytest.raises(ReasonFormatError, match=f"not a reason: case 'case-2' has state = '{state}'"):
        ReasonRecord.from_json(json.loads(payload))


def _hand_in(payload: str, case_id: str = LINE["case_id"]) -> tuple[_Query, list]:
    """``drarl/work/done/av-1/{case_id}`` with ``payload``; returns the query and what was stored."""
    from drarl_sumo.service.server import IngestRole

    stored: list = []
    put: list = []
    counted: list = []
    role = SimpleNamespace(
        store=SimpleNamespace(complete=lambda *args: stored.append(args) or True),
        session=SimpleNamespace(put=lambda key, value: put.append((key, value))),
        jobs=SimpleNamespace(on_reasoned=counted.append),  # the automatic jobs' counter
    )
    query = _Query(f"drarl/work/done/av-1/{case_id}", "worker=w1;predictor=p1", payload)
    IngestRole._on_done(role, query)
    assert len(put) == len(stored)  # an event for every stored reason, none for a refused one
    assert counted == [args[3] for args in stored]  # and every stored verdict counted once
    return query, stored


def test_the_service_stores_a_handed_in_reason_as_sent() -> None:
    sent = json.dumps(LINE, separators=(",", ":"))
    query, stored = _hand_in(sent)
    assert stored == [("av-1", LINE["case_id"], "w1", "policy_failure", sent, "p1")]
    assert not query.errors


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        ("{not json", "bad reason: JSONDecodeError"),
        (json.dumps({"verdict": "casual"}), "missing field: reason.case_id"),
        (json.dumps(dict(CASUAL, forged_by="fleet")), "unknown field: reason.forged_by"),
        (json.dumps(dict(LINE, verdict="casual")), "inconsistent verdict"),
        (json.dumps(dict(LINE, case_id="case-other")), "case_id = 'case-other' but the key names"),
    ],
)
def test_the_service_refuses_a_malformed_reason(payload: str, message: str) -> None:
    query, stored = _hand_in(payload)
    assert stored == []
    (error,) = [e["error"] for e in query.errors]
    assert error.startswith("bad reason: ")
    assert message in error


# ------------------------------------------------------------------------------ files


def test_read_reasons_of_a_drarl_reason_json_file(tmp_path: Path) -> None:
    path = tmp_path / "reasons.jsonl"
    error_line = {"file": "bad.mcap", "error": "not an MCAP file: bad magic"}
    lines = [json.dumps(LINE), "", json.dumps(error_line), json.dumps(CASUAL)]
    path.write_text("\n".join(lines) + "\n")
    records = read_reasons(path)
    assert list(records) == [LINE["case_id"], CASUAL["case_id"]]
    assert records[CASUAL["case_id"]].verdict == "casual"
    assert json.dumps(records[LINE["case_id"]].to_json()) == json.dumps(LINE)


@pytest.mark.parametrize(
    ("lines", "message"),
    [
        ([json.dumps(CASUAL), "{oops"], ":2: not JSON"),
        (
            [json.dumps(CASUAL), json.dumps(CASUAL)],
            ":2: duplicate case_id: 'case-eddf190f8099a03c' (also at line 1)",
        ),
        (["", json.dumps(dict(CASUAL, verdict="ood"))], ":2: unknown verdict: verdict = 'ood'"),
        ([json.dumps({"file": "x.mcap", "error": 3})], ":1: unknown field: reason.error"),
    ],
)
def test_read_reasons_names_the_line_of_a_bad_one(tmp_path: Path, lines: list[str], message: str) -> None:
    path = tmp_path / "reasons.jsonl"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ReasonFormatError) as err:
        read_reasons(path)
    assert str(err.value).startswith(f"{path}:")
    assert message in str(err.value)


# ------------------------------------------------------------------------------ validation


def _set(path: str, value: Any):
    """A change of :data:`LINE`: ``path`` like ``objects.0.b_time``; ``value`` DELETE removes it."""

    def change(line: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        node: Any = line
        for part in parents:
            node = node[int(part)] if isinstance(node, list) else node[part]
        key: Any = int(last) if isinstance(node, list) else last
        if value is DELETE:
            del node[key]
        else:
            node[key] = value

    return change


DELETE = object()

MALFORMED = [
    # missing keys
    (_set("d_time", DELETE), "missing field: reason.d_time"),
    (_set("case_id", DELETE), "missing field: reason.case_id"),
    (_set("objects.0.min_e", DELETE), "missing field: objects[0].min_e"),
    (_set("reactions.0.kind", DELETE), "missing field: reactions[0].kind"),
    # unknown keys (the service adds none to a reason)
    (_set("vehicle_id", "av-1"), "unknown field: reason.vehicle_id = 'av-1'"),
    (_set("objects.0.speed", 3.0), "unknown field: objects[0].speed = 3.0"),
    # wrong types
    (_set("d_time", "59.4"), "bad field: d_time = '59.4' (expected a number)"),
    (_set("objects.0.b_time", True), "bad field: objects[0].b_time = True (expected a number)"),
    (_set("objects.0.distance_m", None), "bad field: objects[0].distance_m = None (expected a number)"),
    (_set("case_id", 7), "bad field: case_id = 7 (expected a string)"),
    (_set("file", None), "bad field: file = None (expected a string)"),
    (_set("verdict", ["casual"]), "bad field: verdict = ['casual'] (expected a string)"),
    (_set("objects.0.id", 24), "bad field: objects[0].id = 24 (expected a string)"),
    (_set("reactions.0.reaction_to", 1), "bad field: reactions[0].reaction_to = 1 (expected a string)"),
    (_set("objects", {}), "bad field: objects = {} (expected a list)"),
    (_set("reactions", "none"), "bad field: reactions = 'none' (expected a list)"),
    (_set("objects.0", "bg_veh24"), "bad field: objects[0] = 'bg_veh24' (expected a JSON object)"),
    # non-finite or negative numbers
    (_set("d_time", float("nan")), "non-finite value: d_time = nan"),
    (_set("d_time", 10**400), "non-finite value: d_time = 1000"),
    (_set("objects.0.b_time", float("inf")), "non-finite value: objects[0].b_time = inf"),
    (_set("objects.0.min_e", float("nan")), "non-finite value: objects[0].min_e = nan"),
    (_set("d_time", -1), "negative value: d_time = -1.0"),
    (_set("objects.0.b_time", -0.5), "negative value: objects[0].b_time = -0.5"),
    (_set("reactions.0.distance_m", -2.0), "negative value: reactions[0].distance_m = -2.0"),
    (_set("objects.0.min_e", 1.5), "bad probability: objects[0].min_e = 1.5"),
    # times that contradict each other
    (_set("objects.0.b_time", 60.0), "start after the disengagement: objects[0].b_time = 60.0 s"),
    (_set("reactions.0.d_time", 58.0), "inconsistent d_time: reactions[0].d_time = 58.0 s"),
    # verdict
    (_set("verdict", "ood"), "unknown verdict: verdict = 'ood' (known: policy_failure, casual)"),
    (_set("verdict", "casual"), "inconsistent verdict: verdict = 'casual' with 1 objects"),
    (_set("objects", []), "bad field: reactions[0].reaction_to = 'bg_veh24'"),
    # ids
    (_set("reactions.0.id", "bg_veh24"), "duplicate object id: 'bg_veh24' at objects[0] and reactions[0]"),
    (_set("case_id", "a/b"), "bad id: case_id = 'a/b' must be 1-128 characters"),
    (_set("case_id", ""), "bad id: case_id = ''"),
    (_set("case_id", "-x"), "bad id: case_id = '-x'"),
    (_set("objects.0.id", ""), "empty id: objects[0].id = ''"),
    (_set("objects.0.id", "v" * 129), "bad id: objects[0].id = 'vvvvvvvv"),
    (_set("objects.0.kind", "tree"), "unknown kind: objects[0].kind = 'tree' for object 'bg_veh24'"),
    # reactions
    (_set("reactions.0.reaction_to", DELETE), "bad field: reactions[0].reaction_to = None"),
    (_set("reactions.0.reaction_to", "ghost"), "bad field: reactions[0].reaction_to = 'ghost'"),
    (_set("reactions.0.reaction_to", "bg_veh30"), "bad field: reactions[0].reaction_to = 'bg_veh30'"),
    (_set("objects.0.reaction_to", "bg_veh30"), "bad field: objects[0].reaction_to = 'bg_veh30'"),
]


@pytest.mark.parametrize(("change", "message"), MALFORMED, ids=[m for _, m in MALFORMED])
def test_a_malformed_record_names_the_field_and_the_value(change, message: str) -> None:
    line = copy.deepcopy(LINE)
    change(line)
    with pytest.raises(ReasonFormatError) as err:
        ReasonRecord.from_json(line)
    assert message in str(err.value)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ([], "bad field: reason = [] (expected a JSON object)"),
        ("casual", "bad field: reason = 'casual' (expected a JSON object)"),
        (None, "bad field: reason = None (expected a JSON object)"),
        (
            {"case_id": "c-1", "vehicle_id": "av-1", "state": "pending", "error": None},
            "has state = 'pending'",
        ),
    ],
)
def test_what_is_not_a_record_is_refused(data: Any, message: str) -> None:
    with pytest.raises(ReasonFormatError, match=re.escape(message)):
        ReasonRecord.from_json(data)


def test_the_error_is_a_case_format_error() -> None:
    assert issubclass(ReasonFormatError, CaseFormatError)
    assert issubclass(ReasonFormatError, DrarlError)


def test_validate_checks_a_record_built_in_memory() -> None:
    good = _record()
    assert good.validate() is good
    bad = ReasonRecord("case-1", "", "casual", 3.0, (ObjectReason("a", "vehicle", 4.0, 3.0, 0.1, 1.0),))
    with pytest.raises(
        ReasonFormatError, match=r"objects\[0\]\.b_time = 4\.0 s > objects\[0\]\.d_time = 3\.0 s"
    ):
        bad.validate()
    with pytest.raises(ReasonFormatError, match="expected an ObjectReason"):
        ReasonRecord("case-1", "", "policy_failure", 3.0, ({"id": "a"},)).validate()  # type: ignore[arg-type]


# ------------------------------------------------------------------------------ no torch


def test_importing_the_record_does_not_import_torch_or_the_reasoning() -> None:
    code = (
        "import drarl_sumo.reasons, sys; assert 'torch' not in sys.modules; "
        "assert not [m for m in sys.modules if m.startswith('drarl_sumo.reasoning')], sorted(sys.modules)"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], check=False, cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
