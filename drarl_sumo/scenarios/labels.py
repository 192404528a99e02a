"""Ground truth of generated cases: ``labels.jsonl`` next to the case files.

One JSON object per line and case::

    {"case_id": "...", "family": "pedestrian_rush", "file": "cases/....mcap",
     "reason_objects": [{"id": "rush_ped", "onset_time": 12.3}]}

``file`` is relative to the folder of ``labels.jsonl``. ``reason_objects`` is empty for the
``casual`` and ``non_policy`` families and their mild variants (nothing the policy should learn
from). Ground truth never goes into the MCAP files: reasoning code reads cases, never labels.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from drarl_sumo.durable import write_text_atomic
from drarl_sumo.errors import CaseFormatError

LABELS_FILE = "labels.jsonl"


@dataclass(frozen=True)
class ReasonObject:
    """One object behind a disengagement and the time its abnormal behaviour starts [s]."""

    id: str
    onset_time: float


@dataclass(frozen=True)
class CaseLabel:
    """The ground truth of one generated case."""

    case_id: str
    family: str
    file: str
    reason_objects: tuple[ReasonObject, ...] = field(default_factory=tuple)

    def to_json(self) -> dict:
        return {
            "case_id": self.case_id,
            "family": self.family,
            "file": self.file,
            "reason_objects": [{"id": r.id, "onset_time": r.onset_time} for r in self.reason_objects],
        }

    def highlight(self) -> dict[str, float]:
        """``object id -> onset time`` (what :func:`drarl_sumo.viz.plot_case` highlights)."""
        return {r.id: r.onset_time for r in self.reason_objects}


def _label_from(obj: object, where: str) -> CaseLabel:
    if not isinstance(obj, dict):
        raise CaseFormatError(f"{where}: a label must be a JSON object, got {type(obj).__name__}")
    for key, kind in (("case_id", str), ("family", str), ("file", str), ("reason_objects", list)):
        if not isinstance(obj.get(key), kind):
            raise CaseFormatError(f"{where}: field {key!r} must be a {kind.__name__}, got {obj.get(key)!r}")
    reasons = []
    for j, r in enumerate(obj["reason_objects"]):
        rid = r.get("id") if isinstance(r, dict) else None
        onset = r.get("onset_time") if isinstance(r, dict) else None
        if not isinstance(rid, str) or not isinstance(onset, int | float) or not math.isfinite(onset):
            raise CaseFormatError(
                f"{where}: reason_objects[{j}] must be {{'id': str, 'onset_time': finite number}}, got {r!r}"
            )
        reasons.append(ReasonObject(id=rid, onset_time=float(onset)))
    return CaseLabel(obj["case_id"], obj["family"], obj["file"], tuple(reasons))


def read_labels(path: str | os.PathLike[str]) -> list[CaseLabel]:
    """All labels of a ``labels.jsonl`` (or of the folder holding one).

    Raises:
        CaseFormatError: a missing file, a line that is not JSON, or a field of the wrong type
            (the message names the line and the field).
    """
    p = Path(path)
    if p.is_dir():
        p = p / LABELS_FILE
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise CaseFormatError(f"cannot read labels {p}: {err.strerror or err}") from err
    out = []
    for n, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as err:
            raise CaseFormatError(f"{p}:{n}: not JSON ({err.msg})") from err
        out.append(_label_from(obj, f"{p}:{n}"))
    return out


def label_for(labels: list[CaseLabel], case_id: str) -> CaseLabel | None:
    """The label of ``case_id``, or None."""
    return next((lab for lab in labels if lab.case_id == case_id), None)


def write_labels(path: str | os.PathLike[str], labels: list[CaseLabel]) -> Path:
    """Write ``labels.jsonl`` atomically (temp file, fsync, rename)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    return write_text_atomic(p, "".join(json.dumps(lab.to_json(), sort_keys=True) + "\n" for lab in labels))
