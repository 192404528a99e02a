"""Clients of the service: the fleet upload and the reason / status queries (over zenoh)."""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from drarl_sumo.errors import DrarlError
from drarl_sumo.service import bus

#: An upload this large [bytes] that gets no reply may have been dropped by the router's
#: message limit (zenoh drops, without a reply, a message over ``max_message_size``).
LARGE_UPLOAD = 16 * 2**20


class ServiceError(DrarlError):
    """The service answered with an error, or did not answer."""


@dataclass(frozen=True)
class UploadResult:
    """The service's answer to one upload: ``status`` is ``stored``, ``duplicate`` or ``error``.

    ``detail`` is the error; for a duplicate of a case the service gave up on it says so (its
    ``state`` is then ``failed``), and why.
    """

    case_id: str
    status: str
    detail: str = ""
    state: str = ""


def _answers(session, selector: str, payload: bytes | None = None, timeout: float = 10.0) -> list[Any]:
    return list(session.get(selector, payload=payload, timeout=timeout))


def _error_text(reply) -> str:
    text = reply.err.payload.to_string()
    try:
        return str(json.loads(text).get("error", text))
    except (ValueError, AttributeError):
        return text


def upload_bytes(
    session, data: bytes, case_id: str, vehicle_id: str, *, timeout: float = 30.0
) -> UploadResult:
    """Upload one case's MCAP bytes to ``drarl/ingest/{vehicle_id}/{case_id}``."""
    try:
        key = bus.ingest_key(vehicle_id, case_id)
    except DrarlError as exc:
        return UploadResult(str(case_id), "error", str(exc))
    replies = _answers(session, key, data, timeout)
    for reply in replies:
        if reply.ok is not None:
            body = json.loads(reply.ok.payload.to_bytes())
            stored_id, state = str(body.get("case_id", case_id)), str(body.get("state", ""))
            detail = ""
            if state == "failed":
                retry_cmd = f"drarl case retry {stored_id} --vehicle {vehicle_id}"
                detail = f"already stored and failed: {body.get('error')} (`{retry_cmd}` queues it again)"
            return UploadResult(stored_id, str(body["status"]), detail, state)
    for reply in replies:
        if reply.err is not None:
            text = _error_text(reply)
            if text == "Timeout" and len(data) > LARGE_UPLOAD:
                text = (
                    f"no reply within {timeout:g} s: an upload of {len(data)} bytes may be over the "
                    "router's zenoh message limit (80 MiB in the committed configs; the upload limit "
                    "+ 16 MiB on the embedded default), which drops it unanswered"
                )
            return UploadResult(case_id, "error", text)
    return UploadResult(case_id, "error", "no ingest service answered (is `drarl serve` running?)")


def upload_file(session, path, vehicle_id: str | None = None, *, timeout: float = 30.0) -> UploadResult:
    """Upload a case file; its case id (and, by default, vehicle id) come from its metadata.

    The file is only read here, not validated: the service validates every upload, and its
    error reply names the problem.
    """
    from pathlib import Path

    from drarl_sumo.cases import CaseLimits
    from drarl_sumo.mcap_io import case_metadata

    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        return UploadResult(p.stem, "error", f"{p}: {exc.strerror}")
    try:
        # the ids only: the service validates the whole case, with its own limits and CRC policy
        meta = case_metadata(data, limits=CaseLimits(max_bytes=max(len(data), 1), require_crcs=False))
        case_id, vehicle = meta["case_id"], meta["vehicle_id"]
    except DrarlError:
        case_id, vehicle = p.stem, "unknown"  # let the service name what is wrong with it
    return upload_bytes(session, data, case_id, vehicle_id or vehicle, timeout=timeout)


def reason(session, case_id: str, vehicle_id: str | None = None, *, timeout: float = 10.0) -> dict[str, Any]:
    """The reason JSON of a case, or ``{"case_id", "vehicle_id", "state": "pending"}``.

    Args:
        case_id: the case.
        vehicle_id: its vehicle; None finds the case of that id whatever its vehicle (an error
            if several vehicles have one).

    Raises:
        ServiceError: ``unknown case`` (or another error reply), an ambiguous id, or no answer.
    """
    key = bus.reasons_of_case_id(case_id) if vehicle_id is None else bus.reason_key(vehicle_id, case_id)
    replies = _answers(session, key, timeout=timeout)
    found = [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
    if len(found) > 1:
        vehicles = ", ".join(sorted(str(f.get("vehicle_id", "?")) for f in found))
        raise ServiceError(
            f"case {case_id!r}: stored for {len(found)} vehicles ({vehicles}): name the vehicle"
        )
    if found:
        return found[0]
    for reply in replies:
        if reply.err is not None:
            raise ServiceError(f"case {case_id!r}: {_error_text(reply)}")
    raise ServiceError("no reasons service answered (is `drarl serve` running?)")


def retry(session, case_id: str, vehicle_id: str | None = None, *, timeout: float = 10.0) -> dict[str, Any]:
    """Ask the service to queue a failed case again (an operator's credential; the ACL decides).

    Raises:
        ServiceError: the case is unknown or not failed, or no service answered (a credential
            the ACL refuses gets no answer at all).
    """
    key = bus.retry_key(vehicle_id, case_id) if vehicle_id else bus.retry_any_vehicle(case_id)
    for reply in _answers(session, key, timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
        if reply.err is not None:
            raise ServiceError(f"case {case_id!r}: {_error_text(reply)}")
    raise ServiceError(
        "no service answered the retry (is `drarl serve` running, and may this credential retry?)"
    )


def reasons(
    session,
    *,
    verdict: str | None = None,
    vehicle: str | None = None,
    state: str | None = None,
    limit: int | None = None,
    timeout: float = 10.0,
) -> list[dict[str, Any]]:
    """Every reason result (filtered by the selector parameters), oldest case first."""
    params = {"verdict": verdict, "vehicle": vehicle, "state": state, "limit": limit}
    query = ";".join(f"{k}={v}" for k, v in params.items() if v is not None)
    out: list[dict[str, Any]] = []
    selector = f"{bus.REASONS_ALL}?{query}" if query else bus.REASONS_ALL
    replies = _answers(session, selector, timeout=timeout)
    for reply in replies:
        if reply.ok is not None:
            out.append(json.loads(reply.ok.payload.to_bytes()))
        elif reply.err is not None:
            raise ServiceError(_error_text(reply))
    if not replies:
        status(session, timeout=timeout)  # nothing matched, or no service at all? this raises for the latter
    return out


def status(session, *, timeout: float = 10.0) -> dict[str, Any]:
    """The service's ``drarl/status``."""
    for reply in _answers(session, bus.STATUS, timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
        if reply.err is not None:
            raise ServiceError(_error_text(reply))
    raise ServiceError("no status service answered (is `drarl serve` running?)")


def wait_for_reasons(
    session,
    case_ids: Iterable[str],
    vehicle_id: str | None = None,
    *,
    timeout: float = 300.0,
    poll_s: float = 0.5,
) -> dict[str, dict[str, Any]]:
    """Poll until every case (of ``vehicle_id``, or of whichever vehicle has that id) has a
    reason or has failed (or ``timeout``); returns the answers so far by case id."""
    pending = list(case_ids)
    done: dict[str, dict[str, Any]] = {}
    deadline = time.monotonic() + timeout
    while pending and time.monotonic() < deadline:
        still = []
        for case_id in pending:
            try:
                answer = reason(session, case_id, vehicle_id)
            except ServiceError as exc:
                if "unknown case" not in str(exc):
                    raise
                answer = {"case_id": case_id, "state": "unknown"}  # never stored: nothing to wait for
            if "verdict" in answer or answer.get("state") in ("failed", "unknown"):
                done[case_id] = answer
            else:
                still.append(case_id)
        pending = still
        if pending:
            time.sleep(poll_s)
    return done


# ------------------------------------------------------------------------- jobs and policies
def _one(session, selector: str, what: str, *, payload: bytes | None = None, timeout: float = 10.0):
    """The first good reply to ``selector`` (its JSON, or its payload and its JSON attachment)."""
    for reply in _answers(session, selector, payload, timeout):
        if reply.ok is not None:
            return reply.ok
        if reply.err is not None:
            raise ServiceError(f"{what}: {_error_text(reply)}")
    raise ServiceError(
        f"{what}: no service answered (is `drarl serve` running, and may this credential ask?)"
    )


def submit_job(session, spec: dict[str, Any], *, timeout: float = 30.0) -> dict[str, Any]:
    """Queue a retrain job (``drarl/jobs/submit``); returns the queued job's JSON."""
    ok = _one(session, bus.JOBS_SUBMIT, "job", payload=json.dumps(spec).encode(), timeout=timeout)
    return json.loads(ok.payload.to_bytes())


def job(session, job_id: str, *, timeout: float = 10.0) -> dict[str, Any]:
    """A job's JSON (state, progress, cases, gate)."""
    return json.loads(_one(session, bus.job_key(job_id), f"job {job_id}", timeout=timeout).payload.to_bytes())


def _listing(session, selector: str, timeout: float) -> list[dict[str, Any]]:
    """The JSON of every reply to a listing (an error reply raises)."""
    out = []
    for reply in _answers(session, selector, timeout=timeout):
        if reply.ok is not None:
            out.append(json.loads(reply.ok.payload.to_bytes()))
        elif reply.err is not None:
            raise ServiceError(_error_text(reply))
    return out


def jobs(session, *, state: str | None = None, timeout: float = 10.0) -> list[dict[str, Any]]:
    """Every job (oldest first), or those in ``state``."""
    selector = bus.JOBS_ALL + (f"?state={state}" if state else "")
    return sorted(_listing(session, selector, timeout), key=lambda j: j.get("created_at", 0))


def wait_for_job(
    session, job_id: str, *, timeout: float = 3600.0, poll_s: float = 1.0, on_change=None
) -> dict[str, Any]:
    """Poll a job until it is published, rejected or failed (or ``timeout``); its last JSON.
    ``on_change`` is called with the job's JSON whenever its state or progress changed."""
    from drarl_sumo.service.jobs import FINAL_STATES

    deadline = time.monotonic() + timeout
    seen = None
    while True:
        answer = job(session, job_id)
        now = (answer["state"], answer["frames_done"])
        if now != seen and on_change is not None:
            on_change(answer)
        seen = now
        if answer["state"] in FINAL_STATES or time.monotonic() >= deadline:
            return answer
        time.sleep(poll_s)


def policies(session, *, net: str | None = None, state: str | None = None, timeout: float = 10.0):
    """Every policy version's metadata (by net, then version number)."""
    params = ";".join(f"{k}={v}" for k, v in (("net", net), ("state", state)) if v)
    selector = f"{bus.PREFIX}/policies/*" + (f"?{params}" if params else "")
    return sorted(_listing(session, selector, timeout), key=lambda p: (p["net"], p["seq"]))


def fetch_policy(
    session, *, net: str | None = None, version: str | None = None, timeout: float = 60.0
) -> tuple[dict[str, Any], bytes]:
    """A policy version's metadata and archive: the net's current one, or ``version``."""
    if version is not None:
        ok = _one(session, bus.policy_key(version), f"policy {version}", timeout=timeout)
    elif net is not None:
        ok = _one(session, bus.current_policy_key(net), f"current policy of {net}", timeout=timeout)
    else:
        raise ServiceError("fetch a policy by net or by version")
    meta = json.loads(ok.attachment.to_bytes()) if ok.attachment is not None else {}
    return meta, ok.payload.to_bytes()


def publish(session, version: str, *, force: bool = False, note: str | None = None, timeout: float = 10.0):
    """An operator publishes a version (``force``: over its gate's rejection)."""
    from urllib.parse import quote

    # the note is percent-encoded: a `;` or `=` in it must not become a selector parameter
    params = ";".join(
        p for p in ("force=1" if force else "", f"note={quote(note, safe='')}" if note else "") if p
    )
    selector = bus.publish_key(version) + (f"?{params}" if params else "")
    return json.loads(_one(session, selector, f"publish {version}", timeout=timeout).payload.to_bytes())
