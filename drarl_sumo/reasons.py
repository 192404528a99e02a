"""The reason of a disengagement case as data: what ``drarl reason --json`` prints and the service serves.

The reasoning (:mod:`drarl_sumo.reasoning.reason`, which needs torch) finds, for one case, the
objects whose motion went out of the policy's distribution (paper §IV-D) and reports them as a
*reason record*. This module holds that record without the reasoning, so that code that only
reads reasons (envs, the service, scripts) needs no torch: stdlib plus :mod:`drarl_sumo.cases`
(for the id rules and object kinds); it imports neither torch nor :mod:`drarl_sumo.reasoning`.

The JSON of a record (one line of ``drarl reason --json``; the service stores the same object and
answers it unchanged on ``drarl/reasons/{vehicle_id}/{case_id}``)::

    {"case_id": str, "file": str, "verdict": "policy_failure" | "casual", "d_time": float,
     "objects": [OBJECT, ...], "reactions": [OBJECT, ...]}
    OBJECT = {"id": str, "kind": str, "b_time": float, "d_time": float, "min_e": float,
              "distance_m": float, "reaction_to": str (reactions only)}

Times in seconds of the case's log, ``distance_m`` in metres. Object times are rounded to 1 ms,
``min_e`` to 4 significant digits and ``distance_m`` to 1 cm; the record's ``d_time`` is the
case's disengagement time unrounded.

:meth:`ReasonRecord.from_json` checks everything it reads and raises
:class:`~drarl_sumo.errors.ReasonFormatError` naming the field and the value. Unknown keys are
refused, with one exception: a record stored before reactions existed has no ``"reactions"``
(read as none). The service's other answer for a case, ``{"case_id", "vehicle_id", "state",
"error"}`` (not reasoned yet, or failed), is not a reason and is refused with its state named.
"""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drarl_sumo.cases import ID_PATTERN, MAX_OBJECT_ID_CHARS, OBJECT_KINDS
from drarl_sumo.errors import ReasonFormatError

#: The verdicts of a case: some object was flagged (the policy failed), or none was.
VERDICTS = ("policy_failure", "casual")
#: Slack [s] when comparing times of one record (object times are rounded to 1 ms in the JSON).
TIME_TOLERANCE_S = 1e-3
#: Keys of an object's JSON (``reaction_to`` only for a reaction).
OBJECT_KEYS = ("id", "kind", "b_time", "d_time", "min_e", "distance_m", "reaction_to")
#: Keys of a record's JSON (``reactions`` may be missing: records stored before reactions existed).
RECORD_KEYS = ("case_id", "file", "verdict", "d_time", "objects", "reactions")

_OPTIONAL_OBJECT_KEYS = frozenset({"reaction_to"})
_OPTIONAL_RECORD_KEYS = frozenset({"reactions"})


@dataclass(frozen=True)
class ObjectReason:
    """One flagged object of a case: its reason runs from ``b_time`` to ``d_time``.

    Attributes:
        id, kind: the object's id and kind (one of :data:`~drarl_sumo.cases.OBJECT_KINDS`).
        b_time: time of its first OOD state [s] (the frame ``t`` whose prediction failed).
        d_time: the disengagement time [s].
        min_e: its smallest ``e`` over the tested frames, in ``[0, 1]``.
        distance_m: its distance to the ego at ``b_time`` [m].
        ood_times: every frame time at which it was OOD [s]; kept in memory by the reasoning,
            not part of the JSON (a record read back has none).
        reaction_to: for a reaction, the id of the flagged object it reacted to; None for a reason.
    """

    id: str
    kind: str
    b_time: float
    d_time: float
    min_e: float
    distance_m: float
    ood_times: tuple[float, ...] = ()
    reaction_to: str | None = None

    def to_json(self) -> dict[str, Any]:
        """The schema of ``drarl reason --json`` (``ood_times`` left out)."""
        return {
            "id": self.id,
            "kind": self.kind,
            "b_time": round(self.b_time, 3),
            "d_time": round(self.d_time, 3),
            "min_e": float(f"{self.min_e:.4g}"),
            "distance_m": round(self.distance_m, 2),
        } | ({} if self.reaction_to is None else {"reaction_to": self.reaction_to})

    @classmethod
    def from_json(cls, data: Any, where: str = "object") -> ObjectReason:
        """An object read from its JSON (:meth:`to_json`), checked (:meth:`validate`).

        Args:
            data: the decoded JSON object.
            where: the field name used in error messages (e.g. ``"objects[0]"``).

        Raises:
            ReasonFormatError: naming the field and the value.
        """
        _check_keys(where, data, OBJECT_KEYS, _OPTIONAL_OBJECT_KEYS)
        return cls(
            id=_text(f"{where}.id", data["id"]),
            kind=_text(f"{where}.kind", data["kind"]),
            b_time=_number(f"{where}.b_time", data["b_time"]),
            d_time=_number(f"{where}.d_time", data["d_time"]),
            min_e=_number(f"{where}.min_e", data["min_e"]),
            distance_m=_number(f"{where}.distance_m", data["distance_m"]),
            reaction_to=_optional_text(f"{where}.reaction_to", data.get("reaction_to")),
        ).validate(where)

    def validate(self, where: str = "object") -> ObjectReason:
        """Check the object on its own (types, id, kind, finite non-negative values, ``b <= d``).

        Returns:
            ``self``.

        Raises:
            ReasonFormatError: naming the field (prefixed by ``where``) and the value.
        """
        _check_object_id(f"{where}.id", self.id)
        _text(f"{where}.kind", self.kind)
        if self.kind not in OBJECT_KINDS:
            raise ReasonFormatError(
                f"unknown kind: {where}.kind = {self.kind!r} for object {self.id!r} "
                f"(known: {', '.join(OBJECT_KINDS)})"
            )
        for name in ("b_time", "d_time", "distance_m"):
            _non_negative(f"{where}.{name}", getattr(self, name))
        min_e = _finite(f"{where}.min_e", self.min_e)
        if not 0.0 <= min_e <= 1.0:
            raise ReasonFormatError(f"bad probability: {where}.min_e = {min_e!r} (must be in [0, 1])")
        if self.b_time > self.d_time + TIME_TOLERANCE_S:
            raise ReasonFormatError(
                f"start after the disengagement: {where}.b_time = {float(self.b_time)!r} s "
                f"> {where}.d_time = {float(self.d_time)!r} s"
            )
        if self.reaction_to is not None:
            _check_object_id(f"{where}.reaction_to", self.reaction_to)
        return self


@dataclass(frozen=True)
class ReasonRecord:
    """The reason of one case, as ``drarl reason --json`` prints it and the service serves it.

    Attributes:
        case_id: the case's id (:data:`~drarl_sumo.cases.ID_PATTERN`).
        file: the case file it was read from ("" when reasoned in memory, as the service does).
        verdict: ``"policy_failure"`` (some object flagged) or ``"casual"`` (:data:`VERDICTS`).
        d_time: the disengagement time [s].
        objects: the flagged objects (the reasons), earliest ``b_time`` first.
        reactions: flagged objects that reacted to an earlier flagged one (not reasons).
    """

    case_id: str
    file: str
    verdict: str
    d_time: float
    objects: tuple[ObjectReason, ...] = ()
    reactions: tuple[ObjectReason, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "objects", tuple(self.objects))
        object.__setattr__(self, "reactions", tuple(self.reactions))

    @property
    def flagged(self) -> tuple[ObjectReason, ...]:
        """Every flagged object: the reasons, then the reactions."""
        return self.objects + self.reactions

    def to_json(self) -> dict[str, Any]:
        """One line of ``drarl reason --json``."""
        return {
            "case_id": self.case_id,
            "file": self.file,
            "verdict": self.verdict,
            "d_time": self.d_time,
            "objects": [o.to_json() for o in self.objects],
            "reactions": [o.to_json() for o in self.reactions],
        }

    @classmethod
    def from_json(cls, data: Any) -> ReasonRecord:
        """A record read from its JSON: a ``drarl reason --json`` line, or the service's answer
        on ``drarl/reasons/{vehicle_id}/{case_id}`` for a reasoned case (the same object).

        Raises:
            ReasonFormatError: naming the field and the value; for the service's answer on a case
                without a reason (``{"case_id", "state": "pending" | "failed", ...}``), naming
                its state.
        """
        if isinstance(data, Mapping) and "verdict" not in data and "state" in data:
            error = f"; error: {data['error']}" if data.get("error") else ""
            raise ReasonFormatError(
                f"not a reason: case {data.get('case_id')!r} has state = {data['state']!r} (no reason{error})"
            )
        _check_keys("reason", data, RECORD_KEYS, _OPTIONAL_RECORD_KEYS)
        lists = {name: data.get(name, []) for name in ("objects", "reactions")}
        for name, value in lists.items():
            if not isinstance(value, list):
                raise ReasonFormatError(f"bad field: {name} = {_shown(value)} (expected a list)")
        return cls(
            case_id=_text("case_id", data["case_id"]),
            file=_text("file", data["file"]),
            verdict=_text("verdict", data["verdict"]),
            d_time=_number("d_time", data["d_time"]),
            objects=tuple(ObjectReason.from_json(o, f"objects[{i}]") for i, o in enumerate(lists["objects"])),
            reactions=tuple(
                ObjectReason.from_json(o, f"reactions[{i}]") for i, o in enumerate(lists["reactions"])
            ),
        ).validate()

    def validate(self) -> ReasonRecord:
        """Check every invariant of a record.

        The case id follows :data:`~drarl_sumo.cases.ID_PATTERN`; the verdict is one of
        :data:`VERDICTS` and agrees with the objects (``casual``: none, ``policy_failure``: at
        least one reason); every object is valid (:meth:`ObjectReason.validate`) with the
        record's ``d_time`` (within :data:`TIME_TOLERANCE_S`); object ids are unique over the
        reasons and reactions; a reason has no ``reaction_to``, a reaction names another flagged
        object.

        Returns:
            ``self``.

        Raises:
            ReasonFormatError: the first problem found, naming the field and the value.
        """
        _text("case_id", self.case_id)
        if not ID_PATTERN.fullmatch(self.case_id):
            raise ReasonFormatError(
                f"bad id: case_id = {_shown(self.case_id)} must be 1-128 characters of "
                "A-Z a-z 0-9 _ . - starting with a letter or digit"
            )
        _text("file", self.file)
        _text("verdict", self.verdict)
        if self.verdict not in VERDICTS:
            raise ReasonFormatError(
                f"unknown verdict: verdict = {self.verdict!r} (known: {', '.join(VERDICTS)})"
            )
        d_time = _non_negative("d_time", self.d_time)
        named = [(f"objects[{i}]", o) for i, o in enumerate(self.objects)]
        named += [(f"reactions[{i}]", o) for i, o in enumerate(self.reactions)]
        seen: dict[str, str] = {}
        for where, obj in named:
            if not isinstance(obj, ObjectReason):
                raise ReasonFormatError(f"bad field: {where} = {_shown(obj)} (expected an ObjectReason)")
            obj.validate(where)
            if abs(obj.d_time - d_time) > TIME_TOLERANCE_S:
                raise ReasonFormatError(
                    f"inconsistent d_time: {where}.d_time = {float(obj.d_time)!r} s but d_time = {d_time!r} s"
                )
            if obj.id in seen:
                raise ReasonFormatError(f"duplicate object id: {obj.id!r} at {seen[obj.id]} and {where}")
            seen[obj.id] = where
        for where, obj in named:
            is_reaction = where.startswith("reactions")
            if not is_reaction and obj.reaction_to is not None:
                raise ReasonFormatError(
                    f"bad field: {where}.reaction_to = {obj.reaction_to!r} (a reason reacts to nothing; "
                    "reactions go in reactions)"
                )
            if is_reaction and (obj.reaction_to in (None, obj.id) or obj.reaction_to not in seen):
                raise ReasonFormatError(
                    f"bad field: {where}.reaction_to = {_shown(obj.reaction_to)} for object {obj.id!r} "
                    "(a reaction names another flagged object)"
                )
        expected = VERDICTS[0] if self.objects else VERDICTS[1]
        if self.verdict != expected or (self.reactions and not self.objects):
            raise ReasonFormatError(
                f"inconsistent verdict: verdict = {self.verdict!r} with {len(self.objects)} objects "
                f"and {len(self.reactions)} reactions ('policy_failure' has at least one object, "
                "'casual' none)"
            )
        return self


def read_reasons(path: Path | str) -> dict[str, ReasonRecord]:
    """The records of a ``drarl reason --json`` file (JSON lines), by case id, in file order.

    Blank lines and the error lines of files that ``drarl reason`` could not read (exactly
    ``{"file", "error"}``) are skipped.

    Raises:
        ReasonFormatError: a line is not JSON or not a valid record, or a case id appears twice;
            the message starts with ``{path}:{line}:``.
        OSError: the file cannot be read.
    """
    path = Path(path)
    out: dict[str, ReasonRecord] = {}
    line_of: dict[str, int] = {}
    for n, raw in enumerate(path.read_bytes().splitlines(), start=1):
        if not raw.strip():
            continue
        try:
            data = json.loads(raw)
        except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
            raise ReasonFormatError(f"{path}:{n}: not JSON ({exc})") from None
        if (
            isinstance(data, dict)
            and set(data) == {"file", "error"}
            and all(isinstance(v, str) for v in data.values())
        ):
            continue
        try:
            record = ReasonRecord.from_json(data)
        except ReasonFormatError as exc:
            raise ReasonFormatError(f"{path}:{n}: {exc}") from None
        if record.case_id in out:
            raise ReasonFormatError(
                f"{path}:{n}: duplicate case_id: {record.case_id!r} (also at line {line_of[record.case_id]})"
            )
        out[record.case_id] = record
        line_of[record.case_id] = n
    return out


# ====================================================================================== checks


def _shown(value: Any) -> str:
    """A value as an error message shows it (long strings cut)."""
    if isinstance(value, str) and len(value) > 40:
        return f"{value[:32]!r}... ({len(value)} chars)"
    text = repr(value)
    return text if len(text) <= 80 else f"{text[:72]}... ({type(value).__name__})"


def _check_keys(where: str, data: Any, keys: tuple[str, ...], optional: frozenset[str]) -> None:
    if not isinstance(data, Mapping):
        raise ReasonFormatError(f"bad field: {where} = {_shown(data)} (expected a JSON object)")
    unknown = [k for k in data if k not in keys]
    if unknown:
        k = unknown[0]
        raise ReasonFormatError(
            f"unknown field: {where}.{k} = {_shown(data[k])} (known: {', '.join(keys)})"
            if isinstance(k, str)
            else f"unknown field: {where} has key {k!r} (known: {', '.join(keys)})"
        )
    missing = [k for k in keys if k not in data and k not in optional]
    if missing:
        also = f" (also missing: {', '.join(missing[1:])})" if len(missing) > 1 else ""
        raise ReasonFormatError(f"missing field: {where}.{missing[0]}{also}")


def _text(field: str, value: Any) -> str:
    if not isinstance(value, str):
        raise ReasonFormatError(f"bad field: {field} = {_shown(value)} (expected a string)")
    return value


def _optional_text(field: str, value: Any) -> str | None:
    return None if value is None else _text(field, value)


def _check_object_id(field: str, value: Any) -> None:
    _text(field, value)
    if not value:
        raise ReasonFormatError(f"empty id: {field} = ''")
    if len(value) > MAX_OBJECT_ID_CHARS:
        raise ReasonFormatError(
            f"bad id: {field} = {_shown(value)} has {len(value)} characters (at most {MAX_OBJECT_ID_CHARS})"
        )


def _number(field: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ReasonFormatError(f"bad field: {field} = {_shown(value)} (expected a number)")
    try:
        return float(value)
    except OverflowError:  # a JSON integer beyond float
        raise ReasonFormatError(f"non-finite value: {field} = {_shown(value)}") from None


def _finite(field: str, value: Any) -> float:
    out = _number(field, value)
    if not math.isfinite(out):
        raise ReasonFormatError(f"non-finite value: {field} = {out!r}")
    return out


def _non_negative(field: str, value: Any) -> float:
    out = _finite(field, value)
    if out < 0:
        raise ReasonFormatError(f"negative value: {field} = {out!r} (must be >= 0)")
    return out
