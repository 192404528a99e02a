"""Synthetic cases and a registry of broken MCAP case files, shared by the I/O and CLI tests.

* :func:`make_case` builds a valid synthetic case.
* :func:`raw_from_case` / :func:`write_raw_mcap` re-implement the ``drarl.case/1`` layout
  independently of :mod:`drarl_sumo.mcap_io`, as plain dicts that a test can break at will
  (NaN values, missing channels, wrong metadata...) before writing them with mcap directly.
* :data:`BAD_CASES` maps a problem name to a :class:`BadCase`: a builder that writes one bad
  file into a folder, the lowercase substring the reader's error must contain, and the
  :class:`CaseLimits` to read it with (``None``: the defaults).

Every builder except ``net_hash_mismatch`` gives its error whatever nets are installed (the
reader checks the net last); ``net_hash_mismatch`` needs a net named ``intersection``, such
as the one the ``fake_nets`` fixture provides (``BadCase.needs_net``).
"""

from __future__ import annotations

import base64
import copy
import dataclasses
import hashlib
import io
import json
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from drarl_sumo import nets
from drarl_sumo.cases import CASE_V1, OBJECT_KINDS, Case, CaseLimits, EgoTrack, ObjectTracks
from drarl_sumo.errors import ConfigError
from drarl_sumo.mcap_io import case_to_bytes, write_case

SCHEMA_NAMES = {
    "/ego": "drarl.EgoState",
    "/objects": "drarl.ObjectList",
    "/disengagement": "drarl.Disengagement",
}


# ============================================================================ synthetic cases


def _net_sha256(net: str) -> str:
    try:
        return nets.get_net(net).sha256
    except ConfigError:  # no such net installed: any well-formed hash will do
        return hashlib.sha256(f"fake net {net}".encode()).hexdigest()


def make_case(
    num_objects: int = 3,
    num_frames: int = 20,
    net: str = "intersection",
    seed: int = 0,
    *,
    dt: float = 0.1,
    net_sha256: str | None = None,
) -> Case:
    """A valid synthetic case: the ego drives along +x, objects come and go.

    Object ``i`` has kind ``OBJECT_KINDS[i % 4]`` and id ``"<kind><i>"``; objects are listed
    in order of first appearance (so the case survives an MCAP round trip unchanged), and
    every object after the first is absent for some frames at the start, some at the end.

    Args:
        num_objects: N.
        num_frames: T (>= 1).
        net: network name; its hash comes from :mod:`drarl_sumo.nets` when installed.
        seed: numpy seed for positions and velocities.
        dt: frame step [s].
        net_sha256: override the hash (e.g. a wrong one).
    """
    rng = np.random.default_rng(seed)
    T, N = num_frames, num_objects
    t = 10.0 + dt * np.arange(T)
    speed = 8.0 + rng.uniform(0, 4)
    ego = EgoTrack(
        x=-50.0 + speed * (t - t[0]),
        y=np.full(T, -1.6),
        yaw=np.zeros(T),
        vx=np.full(T, speed),
        vy=np.zeros(T),
        length_m=4.5,
        width_m=1.8,
    )
    valid = np.zeros((N, T), dtype=bool)
    for i in range(N):
        start = min(i, T - 1)
        stop = T - (i % 3) if T - (i % 3) > start else T
        valid[i, start:stop] = True
    kinds = tuple(OBJECT_KINDS[i % len(OBJECT_KINDS)] for i in range(N))
    sizes = {"vehicle": (4.6, 1.9), "pedestrian": (0.5, 0.5), "cyclist": (1.8, 0.6), "static": (4.2, 1.8)}
    heading = rng.uniform(-np.pi, np.pi, size=(N, 1))
    speeds = rng.uniform(0.0, 12.0, size=(N, 1)) * np.array([k != "static" for k in kinds])[:, None]
    x0, y0 = rng.uniform(-60, 60, size=(2, N, 1))
    objects = ObjectTracks(
        ids=tuple(f"{kind}{i}" for i, kind in enumerate(kinds)),
        kinds=kinds,
        x=x0 + speeds * np.cos(heading) * (t - t[0]),
        y=y0 + speeds * np.sin(heading) * (t - t[0]),
        yaw=np.broadcast_to(heading, (N, T)),
        vx=np.broadcast_to(speeds * np.cos(heading), (N, T)),
        vy=np.broadcast_to(speeds * np.sin(heading), (N, T)),
        length_m=np.array([sizes[k][0] for k in kinds]),
        width_m=np.array([sizes[k][1] for k in kinds]),
        valid=valid,
    )
    return Case(
        case_id=f"case-{seed:04d}",
        vehicle_id="av-7",
        net=net,
        net_sha256=_net_sha256(net) if net_sha256 is None else net_sha256,
        dt=dt,
        t=t,
        ego_route=("W2C", "C2E"),
        disengagement_time=float(t[(3 * T) // 4]),
        source="synthetic",
        created_at="2025-03-01T12:00:00+00:00",
        ego=ego,
        objects=objects,
    ).validate()


# ================================================================= raw (breakable) MCAP files


@dataclass
class RawCase:
    """The content of a case file before serialisation.

    Attributes:
        metadata: values of the ``drarl.case`` metadata record (``None``: no record).
        messages: topic -> list of (log time [ns], payload); a dict payload is written with
            ``json.dumps`` (NaN allowed), a bytes payload as is.
        schema_names: topic -> schema name.
    """

    metadata: dict[str, str] | None
    messages: dict[str, list[tuple[int, Any]]]
    schema_names: dict[str, str] = field(default_factory=lambda: dict(SCHEMA_NAMES))


def raw_from_case(case: Case) -> RawCase:
    """The ``drarl.case/1`` content of ``case``, built from the format description alone."""
    metadata = {
        "schema_version": CASE_V1,
        "case_id": case.case_id,
        "vehicle_id": case.vehicle_id,
        "net": case.net,
        "net_sha256": case.net_sha256,
        "dt": repr(case.dt),
        "ego_route": json.dumps(list(case.ego_route)),
        "disengagement_time": repr(case.disengagement_time),
        "source": case.source,
        "created_at": case.created_at,
    }
    ego, objs = case.ego, case.objects
    ego_msgs, obj_msgs = [], []
    for k, t in enumerate(case.t.tolist()):
        ns = round(t * 1e9)
        ego_msgs.append(
            (
                ns,
                {
                    "t": t,
                    "x": float(ego.x[k]),
                    "y": float(ego.y[k]),
                    "yaw": float(ego.yaw[k]),
                    "vx": float(ego.vx[k]),
                    "vy": float(ego.vy[k]),
                    "length": ego.length_m,
                    "width": ego.width_m,
                },
            )
        )
        listed = [
            {
                "id": objs.ids[i],
                "kind": objs.kinds[i],
                "x": float(objs.x[i, k]),
                "y": float(objs.y[i, k]),
                "yaw": float(objs.yaw[i, k]),
                "vx": float(objs.vx[i, k]),
                "vy": float(objs.vy[i, k]),
                "length": float(objs.length_m[i]),
                "width": float(objs.width_m[i]),
            }
            for i in range(objs.num_objects)
            if objs.valid[i, k]
        ]
        obj_msgs.append((ns, {"t": t, "objects": listed}))
    d = case.disengagement_time
    return RawCase(
        metadata=metadata,
        messages={"/ego": ego_msgs, "/objects": obj_msgs, "/disengagement": [(round(d * 1e9), {"t": d})]},
    )


SCHEMA_NAMES_V2 = {
    "/ego": "drarl.EgoState",
    "/object_table": "drarl.ObjectTable",
    "/objects": "drarl.ObjectColumns",
    "/disengagement": "drarl.Disengagement",
}


def raw_v2_from_case(case: Case) -> RawCase:
    """The ``drarl.case/2`` content of ``case`` (its objects already in order of first
    appearance), built from the format description alone: the /object_table first, then each
    frame's rows and states as base64 little-endian int32 / float64."""
    v1 = raw_from_case(case)
    objs = case.objects
    table = {"ids": list(objs.ids), "kinds": list(objs.kinds), "length": [float(v) for v in objs.length_m],
             "width": [float(v) for v in objs.width_m]}  # fmt: skip
    frames = []
    for k, (ns, _) in enumerate(v1.messages["/objects"]):
        rows = [i for i in range(objs.num_objects) if objs.valid[i, k]]
        values = [float(getattr(objs, name)[i, k]) for i in rows for name in ("x", "y", "yaw", "vx", "vy")]
        frame = {
            "t": float(case.t[k]),
            "rows": base64.b64encode(struct.pack(f"<{len(rows)}i", *rows)).decode(),
            "state": base64.b64encode(struct.pack(f"<{len(values)}d", *values)).decode(),
        }
        frames.append((ns, frame))
    return RawCase(
        metadata={**v1.metadata, "schema_version": "drarl.case/2"},
        messages={
            "/ego": v1.messages["/ego"],
            "/object_table": [(v1.messages["/ego"][0][0], table)],
            "/objects": frames,
            "/disengagement": v1.messages["/disengagement"],
        },
        schema_names=dict(SCHEMA_NAMES_V2),
    )


def raw_mcap_bytes(
    raw: RawCase, *, compression: CompressionType = CompressionType.ZSTD, data_crcs: bool = True
) -> bytes:
    """Serialise ``raw`` with the mcap library, messages in list order, topic by topic."""
    buffer = io.BytesIO()
    writer = Writer(buffer, compression=compression, enable_data_crcs=data_crcs)
    writer.start(profile="drarl", library="drarl-sumo-tests")
    for topic, messages in raw.messages.items():
        schema_id = writer.register_schema(
            name=raw.schema_names.get(topic, topic),
            encoding=SchemaEncoding.JSONSchema,
            data=b'{"type": "object"}',
        )
        channel_id = writer.register_channel(
            topic=topic, message_encoding=MessageEncoding.JSON, schema_id=schema_id
        )
        for seq, (ns, payload) in enumerate(messages):
            data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
            writer.add_message(channel_id, log_time=ns, data=data, publish_time=ns, sequence=seq)
    if raw.metadata is not None:
        writer.add_metadata("drarl.case", raw.metadata)
    writer.finish()
    return buffer.getvalue()


def write_raw_mcap(path: Path, raw: RawCase, **kwargs: Any) -> Path:
    """Write :func:`raw_mcap_bytes` to ``path``."""
    path.write_bytes(raw_mcap_bytes(raw, **kwargs))
    return path


def flip_byte(data: bytes, pos: int) -> bytes:
    """``data`` with every bit of byte ``pos`` inverted."""
    out = bytearray(data)
    out[pos] ^= 0xFF
    return bytes(out)


def chunk_middle(data: bytes) -> int:
    """Offset of a byte in the middle of the first chunk's (compressed) records."""
    summary = make_reader(io.BytesIO(data)).get_summary()
    assert summary is not None
    assert summary.chunk_indexes
    chunk = summary.chunk_indexes[0]
    return chunk.chunk_start_offset + chunk.chunk_length // 2


# ================================================================================ bad cases


@dataclass(frozen=True)
class BadCase:
    """One broken case file.

    Attributes:
        build: writes the file into the given folder and returns its path.
        expect: lowercase substring the :class:`CaseFormatError` message must contain.
        limits: limits to read with (``None``: the default :class:`CaseLimits`).
        needs_net: the reader must find a net named ``intersection`` (e.g. ``fake_nets``).
    """

    build: Callable[[Path], Path]
    expect: str
    limits: CaseLimits | None = None
    needs_net: bool = False


def _raw(tmp: Path, name: str, mutate: Callable[[RawCase], None], **kwargs: Any) -> Path:
    raw = copy.deepcopy(raw_from_case(make_case()))
    mutate(raw)
    return write_raw_mcap(tmp / f"{name}.mcap", raw, **kwargs)


def _frame(raw: RawCase, topic: str, k: int) -> dict[str, Any]:
    return raw.messages[topic][k][1]


def _good(tmp: Path, name: str, case: Case | None = None) -> Path:
    return write_case(make_case() if case is None else case, tmp / f"{name}.mcap")


def _bytes(tmp: Path, name: str, data: bytes) -> Path:
    path = tmp / f"{name}.mcap"
    path.write_bytes(data)
    return path


def _set_metadata(key: str, value: str | None) -> Callable[[RawCase], None]:
    def mutate(raw: RawCase) -> None:
        assert raw.metadata is not None
        if value is None:
            del raw.metadata[key]
        else:
            raw.metadata[key] = value

    return mutate


def _drop_metadata(raw: RawCase) -> None:
    raw.metadata = None


def _drop_objects_channel(raw: RawCase) -> None:
    del raw.messages["/objects"]


def _nan_object_x(raw: RawCase) -> None:
    _frame(raw, "/objects", 5)["objects"][0]["x"] = float("nan")


def _inf_ego_vx(raw: RawCase) -> None:
    _frame(raw, "/ego", 2)["vx"] = float("inf")


def _swap_frames(raw: RawCase) -> None:
    for topic in ("/ego", "/objects"):
        a, b = _frame(raw, topic, 5), _frame(raw, topic, 6)
        a["t"], b["t"] = b["t"], a["t"]


def _late_disengagement(raw: RawCase) -> None:
    d = float(_frame(raw, "/ego", -1)["t"]) + 5.0
    assert raw.metadata is not None
    raw.metadata["disengagement_time"] = repr(d)
    raw.messages["/disengagement"] = [(round(d * 1e9), {"t": d})]


def _two_disengagements(raw: RawCase) -> None:
    raw.messages["/disengagement"].append(raw.messages["/disengagement"][0])


def _duplicate_id(raw: RawCase) -> None:
    listed = _frame(raw, "/objects", 3)["objects"]
    listed.append(dict(listed[0]))


def _shift_objects_time(raw: RawCase) -> None:
    _frame(raw, "/objects", 4)["t"] += 0.001


def _change_kind(raw: RawCase) -> None:
    obj = _frame(raw, "/objects", 7)["objects"][0]
    obj["kind"] = "pedestrian" if obj["kind"] != "pedestrian" else "vehicle"


def _unknown_kind(raw: RawCase) -> None:
    _frame(raw, "/objects", 1)["objects"][0]["kind"] = "truck"


def _not_json(raw: RawCase) -> None:
    ns, _ = raw.messages["/ego"][2]
    raw.messages["/ego"][2] = (ns, b"{this is not json")


def _wrong_schema(raw: RawCase) -> None:
    raw.schema_names["/ego"] = "foxglove.PosesInFrame"


def _crc_in_chunk(tmp: Path) -> Path:
    """A byte flipped inside a ZSTD chunk of a file without a data-section CRC."""
    data = raw_mcap_bytes(raw_from_case(make_case(num_frames=60)), data_crcs=False)
    return _bytes(tmp, "crc_mismatch_chunk", flip_byte(data, chunk_middle(data)))


def _crc_in_data(tmp: Path) -> Path:
    data = case_to_bytes(make_case(num_frames=60))
    return _bytes(tmp, "crc_mismatch", flip_byte(data, chunk_middle(data)))


def _truncated(tmp: Path) -> Path:
    data = case_to_bytes(make_case(num_frames=60))
    return _bytes(tmp, "truncated", data[: int(len(data) * 0.6)])


BAD_CASES: dict[str, BadCase] = {
    "not_mcap": BadCase(
        lambda tmp: _bytes(tmp, "not_mcap", b"PK\x03\x04 this is a zip, not a case"), "not an mcap"
    ),
    "empty": BadCase(lambda tmp: _bytes(tmp, "empty", b""), "empty"),
    "truncated": BadCase(_truncated, "truncated"),
    "crc_mismatch": BadCase(_crc_in_data, "crc mismatch"),
    # a file without a data-section CRC is refused by default ("no crc"); read without that
    # requirement, the flipped byte is still caught by the chunk's own CRC
    "crc_mismatch_chunk": BadCase(_crc_in_chunk, "crc mismatch", limits=CaseLimits(require_crcs=False)),
    "no_data_crc": BadCase(
        lambda tmp: _bytes(tmp, "no_data_crc", raw_mcap_bytes(raw_from_case(make_case()), data_crcs=False)),
        "no crc",
    ),
    "unknown_schema_version": BadCase(
        lambda tmp: _raw(tmp, "unknown_schema_version", _set_metadata("schema_version", "drarl.case/99")),
        "unknown schema version: schema_version = 'drarl.case/99'",
    ),
    "missing_channel": BadCase(
        lambda tmp: _raw(tmp, "missing_channel", _drop_objects_channel), "missing channel: '/objects'"
    ),
    "missing_metadata": BadCase(
        lambda tmp: _raw(tmp, "missing_metadata", _drop_metadata), "missing metadata"
    ),
    "missing_metadata_key": BadCase(
        lambda tmp: _raw(tmp, "missing_metadata_key", _set_metadata("ego_route", None)),
        "missing metadata key: 'ego_route'",
    ),
    "wrong_schema": BadCase(lambda tmp: _raw(tmp, "wrong_schema", _wrong_schema), "bad channel: '/ego'"),
    "not_json": BadCase(
        lambda tmp: _raw(tmp, "not_json", _not_json), "bad message: /ego message 2 is not json"
    ),
    "non_finite": BadCase(
        lambda tmp: _raw(tmp, "non_finite", _nan_object_x),
        "non-finite value: /objects t=10.5 object 'vehicle0' field 'x' = nan",
    ),
    "non_finite_ego": BadCase(
        lambda tmp: _raw(tmp, "non_finite_ego", _inf_ego_vx), "non-finite value: /ego t=10.2 field 'vx' = inf"
    ),
    "non_finite_metadata": BadCase(
        lambda tmp: _raw(tmp, "non_finite_metadata", _set_metadata("dt", "nan")),
        "non-finite value: metadata dt",
    ),
    "time_not_increasing": BadCase(
        lambda tmp: _raw(tmp, "time_not_increasing", _swap_frames), "time not increasing: /ego frame 6"
    ),
    "inconsistent_dt": BadCase(
        lambda tmp: _raw(tmp, "inconsistent_dt", _set_metadata("dt", "0.2")), "inconsistent dt"
    ),
    "frame_times_disagree": BadCase(
        lambda tmp: _raw(tmp, "frame_times_disagree", _shift_objects_time), "frame times disagree: frame 4"
    ),
    "unknown_net": BadCase(
        lambda tmp: _good(tmp, "unknown_net", make_case(net="no_such_net")), "unknown net"
    ),
    "net_hash_mismatch": BadCase(
        lambda tmp: _good(tmp, "net_hash_mismatch", make_case(net_sha256="0" * 64)),
        "net hash mismatch",
        needs_net=True,
    ),
    "disengagement_outside": BadCase(
        lambda tmp: _raw(tmp, "disengagement_outside", _late_disengagement), "disengagement outside the log"
    ),
    "two_disengagements": BadCase(
        lambda tmp: _raw(tmp, "two_disengagements", _two_disengagements), "bad disengagement"
    ),
    "duplicate_ids": BadCase(
        lambda tmp: _raw(tmp, "duplicate_ids", _duplicate_id), "duplicate object id: 'vehicle0' listed twice"
    ),
    "kind_changes": BadCase(
        lambda tmp: _raw(tmp, "kind_changes", _change_kind), "object kind changes: 'vehicle0'"
    ),
    "unknown_kind": BadCase(lambda tmp: _raw(tmp, "unknown_kind", _unknown_kind), "unknown kind"),
    "too_many_objects": BadCase(
        lambda tmp: _good(tmp, "too_many_objects"), "too many objects", limits=CaseLimits(max_objects=2)
    ),
    "too_many_frames": BadCase(
        lambda tmp: _good(tmp, "too_many_frames"), "too many frames", limits=CaseLimits(max_frames=10)
    ),
    "too_many_bytes": BadCase(
        lambda tmp: _good(tmp, "too_many_bytes"), "too many bytes", limits=CaseLimits(max_bytes=1024)
    ),
}


def with_objects_reversed(case: Case) -> Case:
    """``case`` with its object rows in reverse order (not first-appearance order)."""
    objects = case.objects.take(list(range(case.objects.num_objects))[::-1])
    return dataclasses.replace(case, objects=objects)
