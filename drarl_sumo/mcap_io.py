"""Disengagement cases to and from MCAP (schemas ``drarl.case/2`` and ``/1``); the only module
importing mcap.

File layout (profile ``"drarl"``, library ``"drarl-sumo"``, ZSTD chunks, data-section CRC):

* metadata record ``drarl.case`` with string values ``schema_version``, ``case_id``,
  ``vehicle_id``, ``net``, ``net_sha256``, ``dt``, ``ego_route`` (a JSON list),
  ``disengagement_time``, ``source``, ``created_at``;
* channel ``/ego`` (JSON, schema ``drarl.EgoState``): one message per frame,
  ``{"t", "x", "y", "yaw", "vx", "vy", "length", "width"}``;
* ``drarl.case/2`` (what :func:`write_case` writes): channel ``/object_table`` (JSON, schema
  ``drarl.ObjectTable``), one message before the first ``/objects`` one, ``{"ids", "kinds",
  "length", "width"}`` (a list each, the case's objects in order of first appearance), and
  channel ``/objects`` (JSON, schema ``drarl.ObjectColumns``), one message per frame,
  ``{"t", "rows", "state"}``: ``rows`` the table rows of the objects present (little-endian
  int32, strictly increasing), ``state`` their ``x, y, yaw, vx, vy`` (little-endian float64,
  row after row), both base64 strings;
* ``drarl.case/1`` (read, and written on request): channel ``/objects`` (JSON, schema
  ``drarl.ObjectList``), one message per frame, ``{"t", "objects": [{"id", "kind", "x", "y",
  "yaw", "vx", "vy", "length", "width"}]}`` listing only the objects present in that frame;
* channel ``/disengagement`` (JSON, schema ``drarl.Disengagement``): one message ``{"t": d}``.

Every message's log time is ``round(t * 1e9)`` ns. Floats are written with Python's ``json``
(shortest repr) or as their 8 bytes, so they read back bit for bit. Reading takes objects in
order of first appearance and an object's size from its first frame, so ``read(write(case))``
equals ``case.canonical()`` in either version. Why a second version: README "Case format".

Reading raises only :class:`~drarl_sumo.errors.CaseFormatError`; its message starts with a
short label (``"truncated MCAP:"``, ``"missing channel:"``, ...) followed by the detail.
"""

from __future__ import annotations

import base64
import io
import json
import math
import operator
import os
import struct
import zlib
from array import array
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from itertools import chain
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Message, Metadata, Schema
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from drarl_sumo import nets
from drarl_sumo.cases import (
    CASE_V1,
    CASE_V2,
    DEFAULT_LIMITS,
    OBJECT_KINDS,
    SCHEMA_VERSION,
    SCHEMA_VERSIONS,
    Case,
    CaseLimits,
    EgoTrack,
    ObjectTracks,
)
from drarl_sumo.durable import write_bytes_atomic
from drarl_sumo.errors import CaseFormatError, ConfigError

PROFILE = "drarl"
LIBRARY = "drarl-sumo"
METADATA_NAME = "drarl.case"
METADATA_KEYS = (
    "schema_version",
    "case_id",
    "vehicle_id",
    "net",
    "net_sha256",
    "dt",
    "ego_route",
    "disengagement_time",
    "source",
    "created_at",
)
TOPIC_EGO = "/ego"
TOPIC_OBJECTS = "/objects"
TOPIC_OBJECT_TABLE = "/object_table"
TOPIC_DISENGAGEMENT = "/disengagement"
MAGIC = b"\x89MCAP0\r\n"

# Fixed-size records at the end of an MCAP file: Footer (opcode, length, summary_start,
# summary_offset_start, summary_crc) and DataEnd (opcode, length, data_section_crc).
_FOOTER = struct.Struct("<BQQQI")
_DATA_END = struct.Struct("<BQI")

_STATE = ("x", "y", "yaw", "vx", "vy")
_BOX = ("length", "width")


def _number_schema(description: str) -> dict[str, str]:
    return {"type": "number", "description": description}


_STATE_PROPERTIES = {
    "t": _number_schema("frame time [s]"),
    "x": _number_schema("box-centre x, SUMO network coordinates [m]"),
    "y": _number_schema("box-centre y, SUMO network coordinates [m]"),
    "yaw": _number_schema("heading, counter-clockwise from +x [rad]"),
    "vx": _number_schema("world-frame velocity along x [m/s]"),
    "vy": _number_schema("world-frame velocity along y [m/s]"),
    "length": _number_schema("box length [m]"),
    "width": _number_schema("box width [m]"),
}
_OBJECT_PROPERTIES = {
    "id": {"type": "string", "minLength": 1, "description": "object id, unique within a frame"},
    "kind": {"type": "string", "enum": list(OBJECT_KINDS)},
    **{k: v for k, v in _STATE_PROPERTIES.items() if k != "t"},
}
_DRAFT = "https://json-schema.org/draft/2020-12/schema"

_EGO_SCHEMA = (
    "drarl.EgoState",
    {
        "$schema": _DRAFT,
        "title": "drarl.EgoState",
        "description": "The ego vehicle in one frame.",
        "type": "object",
        "properties": _STATE_PROPERTIES,
        "required": list(_STATE_PROPERTIES),
    },
)
_DISENGAGEMENT_SCHEMA = (
    "drarl.Disengagement",
    {
        "$schema": _DRAFT,
        "title": "drarl.Disengagement",
        "description": "The moment the safety driver took over.",
        "type": "object",
        "properties": {"t": _number_schema("disengagement time d [s]")},
        "required": ["t"],
    },
)


def _base64_schema(description: str) -> dict[str, str]:
    return {"type": "string", "contentEncoding": "base64", "description": description}


def _list_schema(items: dict[str, Any], description: str) -> dict[str, Any]:
    return {"type": "array", "items": items, "description": description}


_COLUMNS_PROPERTIES = {
    "t": _STATE_PROPERTIES["t"],
    "rows": _base64_schema(
        "the /object_table rows of the objects present in this frame, strictly increasing: "
        "little-endian int32"
    ),
    "state": _base64_schema(
        "for each of those rows: x, y [m] (box centre, SUMO network coordinates), yaw [rad] "
        "(counter-clockwise from +x), vx, vy [m/s] (world frame): little-endian float64, row after row"
    ),
}
_TABLE_PROPERTIES = {
    "ids": _list_schema(_OBJECT_PROPERTIES["id"], "object ids, unique, in order of first appearance"),
    "kinds": _list_schema(_OBJECT_PROPERTIES["kind"], "each object's kind"),
    "length": _list_schema(_STATE_PROPERTIES["length"], "each object's box length [m]"),
    "width": _list_schema(_STATE_PROPERTIES["width"], "each object's box width [m]"),
}

#: version -> topic -> (schema name, JSON schema)
FORMATS: dict[str, dict[str, tuple[str, dict[str, Any]]]] = {}
FORMATS[CASE_V2] = {
    TOPIC_EGO: _EGO_SCHEMA,
    TOPIC_OBJECT_TABLE: (
        "drarl.ObjectTable",
        {
            "$schema": _DRAFT,
            "title": "drarl.ObjectTable",
            "description": "Every surrounding object of the case, once (before the first /objects).",
            "type": "object",
            "properties": _TABLE_PROPERTIES,
            "required": list(_TABLE_PROPERTIES),
            "additionalProperties": False,
        },
    ),
    TOPIC_OBJECTS: (
        "drarl.ObjectColumns",
        {
            "$schema": _DRAFT,
            "title": "drarl.ObjectColumns",
            "description": "The states of the objects present in one frame, as columns.",
            "type": "object",
            "properties": _COLUMNS_PROPERTIES,
            "required": list(_COLUMNS_PROPERTIES),
            "additionalProperties": False,
        },
    ),
    TOPIC_DISENGAGEMENT: _DISENGAGEMENT_SCHEMA,
}
FORMATS[CASE_V1] = {
    TOPIC_EGO: _EGO_SCHEMA,
    TOPIC_OBJECTS: (
        "drarl.ObjectList",
        {
            "$schema": _DRAFT,
            "title": "drarl.ObjectList",
            "description": "Every surrounding object observed in one frame.",
            "type": "object",
            "properties": {
                "t": _STATE_PROPERTIES["t"],
                "objects": {
                    "type": "array",
                    "items": {
                        "type": "object",
                        "properties": _OBJECT_PROPERTIES,
                        "required": list(_OBJECT_PROPERTIES),
                    },
                },
            },
            "required": ["t", "objects"],
        },
    ),
    TOPIC_DISENGAGEMENT: _DISENGAGEMENT_SCHEMA,
}
#: the written version's topics (``FORMATS[SCHEMA_VERSION]``)
SCHEMAS = FORMATS[SCHEMA_VERSION]
#: every topic of some version -> the schema names it may have
_SCHEMA_NAMES: dict[str, tuple[str, ...]] = {
    topic: tuple(dict.fromkeys(f[topic][0] for f in FORMATS.values() if topic in f))
    for topic in dict.fromkeys(topic for f in FORMATS.values() for topic in f)
}


# ==================================================================================== writing


def _log_time(t: float) -> int:
    return max(0, round(t * 1e9))


def _json(obj: Any) -> bytes:
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()


def _metadata_of(case: Case, version: str) -> dict[str, str]:
    return {
        "schema_version": version,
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


def _ego_messages(case: Case) -> list[dict[str, Any]]:
    ego = case.ego
    cols = [getattr(ego, k).tolist() for k in _STATE]
    return [
        {"t": t, **{name: col[k] for name, col in zip(_STATE, cols, strict=True)},
         "length": ego.length_m, "width": ego.width_m}
        for k, t in enumerate(case.t.tolist())
    ]  # fmt: skip


def _object_lists(case: Case) -> Iterator[bytes]:
    """``drarl.case/1``: each frame's ``/objects`` message, an object a JSON object."""
    objs = case.objects
    obj_cols = [getattr(objs, k).tolist() for k in _STATE]
    lengths, widths = objs.length_m.tolist(), objs.width_m.tolist()
    present = [np.flatnonzero(col).tolist() for col in objs.valid.T] if objs.num_objects else None
    for k, t in enumerate(case.t.tolist()):
        listed = []
        for i in present[k] if present is not None else ():
            obj = {"id": objs.ids[i], "kind": objs.kinds[i]}
            obj.update({name: col[i][k] for name, col in zip(_STATE, obj_cols, strict=True)})
            obj.update(length=lengths[i], width=widths[i])
            listed.append(obj)
        yield _json({"t": t, "objects": listed})


def _object_columns(case: Case) -> Iterator[bytes]:
    """``drarl.case/2``: each frame's ``/objects`` message, the present rows and their states."""
    objs = case.objects
    states = np.stack([getattr(objs, k) for k in _STATE], axis=-1)  # (N, T, 5)
    for k, t in enumerate(case.t.tolist()):
        rows = np.flatnonzero(objs.valid[:, k]) if objs.num_objects else np.zeros(0, dtype=np.int64)
        state = np.ascontiguousarray(states[rows, k], dtype="<f8")
        yield _json({"t": t, "rows": _b64(rows.astype("<i4")), "state": _b64(state)})


def _b64(array: np.ndarray) -> str:
    return base64.b64encode(array.tobytes()).decode("ascii")


def _object_table(case: Case) -> bytes:
    objs = case.objects
    return _json({"ids": list(objs.ids), "kinds": list(objs.kinds), "length": objs.length_m.tolist(),
                  "width": objs.width_m.tolist()})  # fmt: skip


@dataclass(frozen=True)
class ExtraChannel:
    """A channel written beside a case's own (e.g. Foxglove's scene, :mod:`drarl_sumo.foxglove`).

    Attributes:
        topic: its topic (not one of the case's).
        schema_name: e.g. ``foxglove.SceneUpdate``.
        schema_encoding: ``protobuf``, ``jsonschema``, ...
        schema_data: the schema (for protobuf a serialised ``FileDescriptorSet``).
        message_encoding: ``protobuf``, ``json``, ...
    """

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str


#: extra messages of one frame: ``(topic, payload)``, written at the frame's log time
ExtraMessages = Callable[[int], Iterable[tuple[str, bytes]]]


def _write_mcap(
    case: Case,
    stream: io.BytesIO,
    *,
    clock_s: float = 0.0,
    extra: Sequence[ExtraChannel] = (),
    extra_messages: ExtraMessages | None = None,
    version: str = SCHEMA_VERSION,
) -> None:
    """Write ``case`` (log time = ``clock_s`` + t); ``extra_messages(k)`` is written with frame k."""
    if version not in FORMATS:
        raise ConfigError(f"unknown case format {version!r} (known: {', '.join(FORMATS)})")
    case = case.canonical()  # objects in order of first appearance: the /object_table's order
    writer = Writer(stream, compression=CompressionType.ZSTD, enable_data_crcs=True)
    writer.start(profile=PROFILE, library=LIBRARY)
    channel = {}
    for topic, (schema_name, schema) in FORMATS[version].items():
        schema_id = writer.register_schema(
            name=schema_name, encoding=SchemaEncoding.JSONSchema, data=_json(schema)
        )
        channel[topic] = writer.register_channel(
            topic=topic, message_encoding=MessageEncoding.JSON, schema_id=schema_id
        )
    for ch in extra:
        if ch.topic in channel:
            raise ConfigError(f"extra channel {ch.topic!r} is one of the case's own topics")
        schema_id = writer.register_schema(
            name=ch.schema_name, encoding=ch.schema_encoding, data=ch.schema_data
        )
        channel[ch.topic] = writer.register_channel(
            topic=ch.topic, message_encoding=ch.message_encoding, schema_id=schema_id
        )
    writer.add_metadata(METADATA_NAME, _metadata_of(case, version))

    d = case.disengagement_time
    d_written = False

    def write_disengagement() -> None:
        ns = _log_time(clock_s + d)
        writer.add_message(channel[TOPIC_DISENGAGEMENT], log_time=ns, data=_json({"t": d}), publish_time=ns)

    objects = _object_columns(case) if version == CASE_V2 else _object_lists(case)
    for k, (ego_msg, objects_msg) in enumerate(zip(_ego_messages(case), objects, strict=True)):
        if not d_written and ego_msg["t"] > d:  # keep the file in log-time order
            write_disengagement()
            d_written = True
        ns = _log_time(clock_s + ego_msg["t"])
        writer.add_message(channel[TOPIC_EGO], log_time=ns, data=_json(ego_msg), publish_time=ns, sequence=k)
        if k == 0 and version == CASE_V2:
            writer.add_message(
                channel[TOPIC_OBJECT_TABLE], log_time=ns, data=_object_table(case), publish_time=ns
            )
        writer.add_message(channel[TOPIC_OBJECTS], log_time=ns, data=objects_msg, publish_time=ns, sequence=k)
        for topic, payload in extra_messages(k) if extra_messages is not None else ():
            writer.add_message(channel[topic], log_time=ns, data=payload, publish_time=ns, sequence=k)
    if not d_written:
        write_disengagement()
    writer.finish()


def case_to_bytes(case: Case, *, limits: CaseLimits | None = None, version: str = SCHEMA_VERSION) -> bytes:
    """Serialise a case to MCAP bytes.

    Args:
        case: the case; validated first.
        limits: bounds the case and the resulting bytes must respect (default :class:`CaseLimits`),
            so that whatever is written can be read back with the same limits.
        version: the format (``drarl.case/2``, or ``drarl.case/1`` for a reader of the old one).

    Raises:
        CaseFormatError: the case is invalid or exceeds ``limits``.
    """
    limits = DEFAULT_LIMITS if limits is None else limits
    case.validate(limits)
    buffer = io.BytesIO()
    _write_mcap(case, buffer, version=version)
    data = buffer.getvalue()
    if len(data) > limits.max_bytes:
        raise CaseFormatError(f"too many bytes: case is {len(data)} bytes > max_bytes = {limits.max_bytes}")
    return data


def write_case_with(
    case: Case,
    path: str | os.PathLike[str],
    *,
    clock_s: float,
    extra: Sequence[ExtraChannel],
    extra_messages: ExtraMessages,
    limits: CaseLimits = DEFAULT_LIMITS,
) -> Path:
    """Write ``case`` with ``extra`` channels beside its own, atomically: still a valid case
    file (readers skip channels that are not the case's), on a clock ``clock_s`` [s since the
    epoch] + t (e.g. ``created_at``: Foxglove shows the date of the drive, not 1970)."""
    case.validate(limits)
    buffer = io.BytesIO()
    _write_mcap(case, buffer, clock_s=clock_s, extra=extra, extra_messages=extra_messages)
    data = buffer.getvalue()
    try:  # the promise: still a case (the extra channels count against the limits too)
        case_from_bytes(data, limits=limits, check_net=False)
    except CaseFormatError as exc:
        raise ConfigError(f"the export of case {case.case_id} would not be a valid case: {exc}") from None
    return write_bytes_atomic(Path(path), data)


def read_channels(data: bytes, topics: Sequence[str] | None = None) -> Iterator[tuple[str, str, int, bytes]]:
    """Every message of an MCAP file as ``(topic, schema name, log time [ns], payload)``, in log
    order (``topics``: only these). For reading exports back; cases are read by :func:`read_case`."""
    from mcap.reader import make_reader

    try:
        reader = make_reader(io.BytesIO(data))
        for schema, channel, message in reader.iter_messages(topics=list(topics) if topics else None):
            yield channel.topic, schema.name if schema is not None else "", message.log_time, message.data
    except McapError as exc:
        raise CaseFormatError(f"not a readable MCAP: {exc}") from None


def write_case(
    case: Case,
    path: str | os.PathLike[str],
    *,
    limits: CaseLimits | None = None,
    version: str = SCHEMA_VERSION,
) -> Path:
    """Write a case to an MCAP file atomically.

    The bytes go to a temporary file in the same folder, which is flushed, fsynced and then
    renamed over ``path``; on any failure the temporary file is removed and an existing
    ``path`` is left untouched.

    Args:
        case: the case; validated before anything touches the disk.
        path: destination file; its folder must exist.
        limits, version: see :func:`case_to_bytes`.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        CaseFormatError: the case is invalid (nothing is written).
        OSError: the file system refused the write.
    """
    return write_bytes_atomic(Path(path), case_to_bytes(case, limits=limits, version=version))


# ==================================================================================== reading
#
# Reading is one pass over the records, in file order, that never holds more than a bounded
# amount of memory whatever the bytes claim (CaseLimits): chunks are decompressed one at a time
# into a buffer of exactly the size their header claims (a frame that would produce more, or
# ends elsewhere, is refused before it is inflated), every message is checked against the count
# and size limits as it is read and parsed at once into compact arrays, and the messages of
# other channels are dropped. Pitfalls of the libraries this replaces:
# * ``zstandard.decompress(data, max_output_size=n)`` ignores ``n`` when the frame header states
#   its own content size (a 16 KB frame that says 512 MiB gets 512 MiB);
# * ``lz4.frame.decompress`` has no cap at all;
# * mcap's ``breakup_chunk`` trusts ``uncompressed_size`` and skips the CRC check when it is 0,
#   and its records (each a copy of its bytes) are all kept before any limit applies;
# * mcap's ``StreamReader`` parses every record into Python objects, index and statistics
#   records and metadata maps included (~8x their size): records are walked here by their
#   length instead, and only the ones a case needs are parsed, each bounded.


def _check_envelope(data: bytes, limits: CaseLimits) -> bool:
    """Checks that need no parsing: size, magic at both ends, the footer's CRCs.

    Returns:
        Whether the data-section CRC was verified (False: the footer did not lead to it, or it
        is 0; :class:`_Scan` then checks what it finds).
    """
    if len(data) == 0:
        raise CaseFormatError("empty: 0 bytes (not an MCAP file)")
    if len(data) > limits.max_bytes:
        raise CaseFormatError(f"too many bytes: case is {len(data)} bytes > max_bytes = {limits.max_bytes}")
    head = data[: len(MAGIC)]
    if head != MAGIC:
        if len(data) < len(MAGIC) and MAGIC.startswith(head):
            raise CaseFormatError(f"truncated MCAP: only {len(data)} bytes, cut inside the magic")
        raise CaseFormatError(f"not an MCAP: bad magic {head!r} (expected {MAGIC!r})")
    if len(data) < 2 * len(MAGIC) or data[-len(MAGIC) :] != MAGIC:
        raise CaseFormatError(f"truncated MCAP: {len(data)} bytes and no closing magic (file cut short?)")
    return _check_crcs(data, limits)


_NO_CRC = "(written without CRCs; read it with --allow-no-crc if your fleet cannot write them)"


def _check_crcs(data: bytes, limits: CaseLimits) -> bool:
    """Check the summary and data-section CRCs named by the footer before parsing anything.

    Structures that do not look like a plain MCAP v0 footer / DataEnd are left to the
    stream reader, which validates the data-section CRC itself (and :class:`_Scan` then
    requires a non-zero one).
    """
    footer_pos = len(data) - len(MAGIC) - _FOOTER.size
    if footer_pos < len(MAGIC):
        raise CaseFormatError(f"truncated MCAP: {len(data)} bytes is too short for a footer")
    opcode, length, summary_start, _, summary_crc = _FOOTER.unpack_from(data, footer_pos)
    if opcode != Opcode.FOOTER or length != _FOOTER.size - 9:
        return False
    if summary_start:
        if not len(MAGIC) + _DATA_END.size <= summary_start <= footer_pos:
            raise CaseFormatError(
                f"corrupt MCAP: footer points at summary offset {summary_start} outside the file"
            )
        summary = memoryview(data)[summary_start : len(data) - len(MAGIC) - 4]
        if summary_crc and zlib.crc32(summary) != summary_crc:
            raise CaseFormatError("crc mismatch: the summary section does not match its CRC")
        data_end_pos = summary_start - _DATA_END.size
    else:
        data_end_pos = footer_pos - _DATA_END.size
    opcode, length, data_crc = _DATA_END.unpack_from(data, data_end_pos)
    if opcode != Opcode.DATA_END or length != _DATA_END.size - 9:
        return False
    if data_crc == 0 and limits.require_crcs:
        raise CaseFormatError(f"no crc: the data section has no CRC {_NO_CRC}")
    if data_crc and zlib.crc32(memoryview(data)[:data_end_pos]) != data_crc:  # a view: no copy
        raise CaseFormatError("crc mismatch: the data section does not match its CRC")
    return bool(data_crc)


def _zstd_exact(data: bytes, size: int, window: int) -> bytes:
    """The one zstd frame in ``data``, which must decompress to exactly ``size`` bytes."""
    try:
        declared = zstandard.get_frame_parameters(data).content_size
    except zstandard.ZstdError as exc:
        raise ValueError(f"not a zstd frame ({exc})") from None
    if declared not in (zstandard.CONTENTSIZE_UNKNOWN, size):
        # checked first: with a declared size, decompress() allocates it whatever the cap says
        raise ValueError(f"its zstd frame holds {declared} bytes")
    dctx = zstandard.ZstdDecompressor(max_window_size=window)
    try:
        out = dctx.decompress(data, max_output_size=size, allow_extra_data=False)
    except zstandard.ZstdError as exc:
        raise ValueError(f"zstd: {exc}") from None
    if len(out) != size:
        raise ValueError(f"its zstd frame holds {len(out)} bytes")
    return out


def _lz4_exact(data: bytes, size: int) -> bytes:
    """The one lz4 frame in ``data``, which must decompress to exactly ``size`` bytes."""
    import lz4.frame

    decompressor = lz4.frame.LZ4FrameDecompressor()
    try:
        out = decompressor.decompress(data, max_length=size + 1)  # one byte more tells "too much"
    except RuntimeError as exc:
        raise ValueError(f"lz4: {exc}") from None
    if len(out) > size:
        raise ValueError("its lz4 frame holds more bytes")
    if len(out) < size or not decompressor.eof:
        raise ValueError(
            f"its lz4 frame ends after {len(out)} bytes" if decompressor.eof else "lz4 frame cut"
        )
    if decompressor.unused_data:
        raise ValueError(f"{len(decompressor.unused_data)} bytes follow its lz4 frame")
    return out


def _records(buf: bytes | memoryview, where: str) -> Iterator[tuple[int, memoryview, int]]:
    """``(opcode, body, offset of the record in buf)`` of every record in ``buf`` (a chunk's
    records, or the file's after its magic): the body is a view, nothing is copied or parsed
    here."""
    view = memoryview(buf)
    pos, end = 0, len(view)
    while pos < end:
        if pos + 9 > end:
            raise CaseFormatError(f"truncated MCAP: {where} ends inside a record header")
        opcode, length = _RECORD_HEAD.unpack_from(view, pos)
        if opcode == 0:  # reserved: never written, but what a run of zeros would parse as
            raise CaseFormatError(f"corrupt MCAP: {where} holds a record of opcode 0x00 (reserved)")
        start, pos = pos + 9, pos + 9 + length
        if pos > end:
            raise CaseFormatError(f"truncated MCAP: {where} has a record of {length} bytes past its end")
        yield opcode, view[start:pos], start - 9


def _message_of(body: memoryview) -> Message:
    """A Message record's body as a Message whose ``data`` is a view of ``body``."""
    if len(body) < _MESSAGE_HEAD.size:
        raise CaseFormatError(f"corrupt MCAP: a message record of {len(body)} bytes")
    channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(body)
    return Message(
        channel_id=channel_id,
        sequence=sequence,
        log_time=log_time,
        publish_time=publish_time,
        data=body[_MESSAGE_HEAD.size :],  # type: ignore[arg-type]
    )


@dataclass(frozen=True)
class _ChunkHead:
    """A Chunk record's fields; ``data`` is a view of the file (the compressed records)."""

    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    data: memoryview


def _chunk_of(body: memoryview) -> _ChunkHead:
    try:
        _, _, size, crc, name_len = _CHUNK_HEAD.unpack_from(body)
        pos = _CHUNK_HEAD.size
        compression = bytes(body[pos : pos + name_len]).decode()
        pos += name_len
        (data_len,) = struct.unpack_from("<Q", body, pos)
    except (struct.error, UnicodeDecodeError) as exc:
        raise CaseFormatError(f"corrupt MCAP: a bad chunk record ({exc})") from None
    pos += 8
    if pos + data_len > len(body):
        raise CaseFormatError(f"corrupt MCAP: a chunk says it holds {data_len} bytes, its record fewer")
    return _ChunkHead(size, crc, compression, body[pos : pos + data_len])


def _read_record(kind: type, body: memoryview, where: str) -> Any:
    """A Schema, Channel or Metadata record parsed by mcap from its (bounded) body."""
    try:
        return kind.read(ReadDataStream(io.BytesIO(body)))
    except (McapError, EndOfFile, ValueError, struct.error, UnicodeDecodeError) as exc:
        raise CaseFormatError(f"corrupt MCAP: a bad {kind.__name__} record in {where} ({exc})") from None


_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start time, end time, uncompressed size and CRC, name length
#: What may follow the DataEnd record (the summary section and the footer).
_SUMMARY_OPCODES = frozenset(
    {
        Opcode.SCHEMA,
        Opcode.CHANNEL,
        Opcode.CHUNK_INDEX,
        Opcode.ATTACHMENT_INDEX,
        Opcode.METADATA_INDEX,
        Opcode.STATISTICS,
        Opcode.SUMMARY_OFFSET,
        Opcode.FOOTER,
    }
)
#: Schema and Channel records of one file, summed [bytes]: mcap parses their maps into Python
#: objects (~8x their size), so they are bounded apart from the messages.
MAX_DEFINITION_BYTES = 1 << 20
#: The ``drarl.case`` metadata record [bytes] (10 short values; the ego route is the longest).
MAX_METADATA_BYTES = 64 * 1024


class _Scan:
    """One pass over an MCAP file's records, routed as they are read (see the section comment).

    Only the data section is read (everything up to its DataEnd): the summary section repeats
    what the data section holds, and its index records would be parsed into Python objects for
    nothing. Records reading does not need (indexes, attachments, statistics, metadata other
    than ``drarl.case``) are skipped by their length, unparsed.

    With ``messages=False`` the chunks (where the messages are) are skipped too:
    :func:`case_metadata`'s cheap look at the metadata.
    """

    def __init__(self, limits: CaseLimits, *, messages: bool = True, fast: bool = False) -> None:
        self.limits = limits
        self.messages = messages
        self.metadata: list[Metadata] = []
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.ego = _EgoTable(limits, fast=fast)
        self.objects = _ObjectTable(limits, fast=fast)
        self.disengagements: list[float] = []
        self.decoded = 0  # decompressed chunk bytes and message bytes outside chunks
        self.definitions = 0  # Schema and Channel bytes
        self.chunks = 0
        self._topic_of: dict[int, str | None] = {}  # channel id -> our topic (checked), or None

    def run(self, data: bytes, *, crc_checked: bool = False) -> _Scan:
        """Read ``data`` (a whole file); ``crc_checked``: the data-section CRC was verified."""
        data_end, data_end_pos, last = None, 0, None
        body = memoryview(data)[len(MAGIC) : len(data) - len(MAGIC)]
        for opcode, record, offset in _records(body, "the file"):
            last = opcode, len(record)
            if data_end is not None:  # the summary section: its structure only, nothing parsed
                if opcode not in _SUMMARY_OPCODES:
                    raise CaseFormatError(f"corrupt MCAP: a record of opcode {opcode:#x} after DataEnd")
            elif opcode == Opcode.CHUNK:
                if self.messages:
                    self._chunk(_chunk_of(record))
                self.chunks += 1
            elif opcode == Opcode.MESSAGE:
                self._count(len(record), "messages outside chunks")
                self._record(opcode, record, "the file")
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                self._record(opcode, record, "the file")
            elif opcode == Opcode.METADATA:
                self._metadata_record(record)
            elif opcode == Opcode.DATA_END:
                data_end, data_end_pos = record, len(MAGIC) + offset
        self._check_end(data, data_end, data_end_pos, last, crc_checked)
        return self

    def _check_end(
        self, data: bytes, data_end: memoryview | None, pos: int, last: Any, crc_checked: bool
    ) -> None:
        """The data section ends with a DataEnd (at ``pos``), the file with a Footer."""
        if data_end is None:  # every MCAP ends its data section with one; without it no CRC was checked
            raise CaseFormatError("corrupt MCAP: no DataEnd record closes the data section")
        if len(data_end) != 4:
            raise CaseFormatError(f"corrupt MCAP: a DataEnd record of {len(data_end)} bytes (not 4)")
        if last != (Opcode.FOOTER, _FOOTER.size - 9):
            raise CaseFormatError("corrupt MCAP: the file does not end with a Footer record")
        (crc,) = struct.unpack_from("<I", data_end)
        if crc == 0 and self.limits.require_crcs:
            raise CaseFormatError(f"no crc: the data section has no CRC {_NO_CRC}")
        if crc and not crc_checked and zlib.crc32(memoryview(data)[:pos]) != crc:
            # a file whose footer does not lead to its DataEnd: its CRC is checked here
            raise CaseFormatError("crc mismatch: the data section does not match its CRC")

    def _count(self, n: int, what: str) -> None:
        if self.decoded + n > self.limits.max_decoded_bytes:
            raise CaseFormatError(
                f"too many bytes: {what} bring the case to {self.decoded + n} decoded bytes "
                f"> max_decoded_bytes = {self.limits.max_decoded_bytes}"
            )
        self.decoded += n

    def _metadata_record(self, body: memoryview) -> None:
        """Keep the ``drarl.case`` record (one, bounded); skip every other metadata record."""
        if len(body) < 4:
            raise CaseFormatError("corrupt MCAP: a metadata record of fewer than 4 bytes")
        (name_len,) = struct.unpack_from("<I", body)
        if bytes(body[4 : 4 + name_len]) != METADATA_NAME.encode():
            return
        if self.metadata:
            raise CaseFormatError(f"duplicate metadata: more than one {METADATA_NAME!r} metadata record")
        if len(body) > MAX_METADATA_BYTES:
            raise CaseFormatError(
                f"too many bytes: the {METADATA_NAME!r} metadata record is {len(body)} bytes "
                f"> {MAX_METADATA_BYTES}"
            )
        self.metadata.append(_read_record(Metadata, body, "the file"))

    def _chunk(self, chunk: _ChunkHead) -> None:
        """Decompress one chunk within the budgets, check its CRC, route its records."""
        n, limits, claimed = self.chunks, self.limits, chunk.uncompressed_size
        if claimed > limits.max_chunk_bytes:
            raise CaseFormatError(
                f"too many bytes: chunk {n} claims {claimed} decompressed bytes "
                f"> max_chunk_bytes = {limits.max_chunk_bytes}"
            )
        if self.decoded + claimed > limits.max_decoded_bytes:
            raise CaseFormatError(
                f"too many bytes: chunks 0-{n} decompress to {self.decoded + claimed} bytes "
                f"> max_decoded_bytes = {limits.max_decoded_bytes}"
            )
        if chunk.uncompressed_crc == 0 and limits.require_crcs:
            raise CaseFormatError(f"no crc: chunk {n} has no CRC {_NO_CRC}")
        try:
            if chunk.compression == "zstd":
                buf = _zstd_exact(chunk.data, claimed, limits.max_chunk_bytes)
            elif chunk.compression == "lz4":
                buf = _lz4_exact(chunk.data, claimed)
            elif chunk.compression == "":
                buf = chunk.data
                if len(buf) != claimed:
                    raise ValueError(f"it holds {len(buf)} bytes")
            else:
                raise CaseFormatError(
                    f"corrupt MCAP: chunk {n} has unknown compression {chunk.compression!r}"
                )
        except ValueError as exc:
            # a flipped byte in compressed data often breaks decompression before the CRC check
            raise CaseFormatError(
                f"crc mismatch: chunk {n} is corrupt: it claims {claimed} bytes but {exc}"
            ) from None
        self.decoded += claimed
        if chunk.uncompressed_crc and zlib.crc32(buf) != chunk.uncompressed_crc:
            raise CaseFormatError(f"crc mismatch: chunk {n} does not match its CRC")
        for opcode, record, _ in _records(buf, f"chunk {n}"):
            if opcode in (Opcode.MESSAGE, Opcode.SCHEMA, Opcode.CHANNEL):
                self._record(opcode, record, f"chunk {n}")

    def _record(self, opcode: int, body: memoryview, where: str) -> None:
        if opcode == Opcode.MESSAGE:
            self._message(_message_of(body))
            return
        self.definitions += len(body)
        if self.definitions > MAX_DEFINITION_BYTES:
            raise CaseFormatError(
                f"too many bytes: schema and channel records of more than {MAX_DEFINITION_BYTES} bytes"
            )
        if opcode == Opcode.SCHEMA:
            schema = _read_record(Schema, body, where)
            self.schemas.setdefault(schema.id, schema)
            return
        record = _read_record(Channel, body, where)
        known = self.channels.setdefault(record.id, record)
        if record.topic in _SCHEMA_NAMES and known is record:
            for other in self.channels.values():
                if other is not record and other.topic == record.topic:
                    raise CaseFormatError(f"duplicate channel: {record.topic!r} is declared 2 times")

    def _message(self, message: Message) -> None:
        topic = self._topic_of.get(message.channel_id, "")
        if topic == "":
            channel = self.channels.get(message.channel_id)
            if channel is None:
                raise CaseFormatError(
                    f"corrupt MCAP: a message on channel {message.channel_id} comes before its Channel record"
                )
            topic = self._topic_of[message.channel_id] = (
                _check_channel(channel, self.schemas, self._schema_names(channel.topic))
                if channel.topic in _SCHEMA_NAMES
                else None
            )
            if topic == TOPIC_OBJECTS:  # the /objects channel's schema says how its messages read
                self.objects.columns = self.schemas[channel.schema_id].name == FORMATS[CASE_V2][topic][0]
        if topic is None:
            return  # another channel's message: not part of the case, not kept
        if topic == TOPIC_OBJECT_TABLE:
            limit = self.limits.max_table_bytes()
        else:
            limit = self.limits.max_message_bytes(topic == TOPIC_OBJECTS)
        if len(message.data) > limit:
            raise CaseFormatError(
                f"too many bytes: a {topic} message of {len(message.data)} bytes > {limit} "
                f"(the most a message of it may have with max_objects = {self.limits.max_objects})"
            )
        if topic == TOPIC_EGO:
            self.ego.add(message)
        elif topic == TOPIC_OBJECTS:
            self.objects.add_frame(message)
        elif topic == TOPIC_OBJECT_TABLE:
            self.objects.set_table(message)
        else:
            if self.disengagements:
                raise CaseFormatError(
                    f"bad disengagement: {TOPIC_DISENGAGEMENT} has more than 1 message (expected exactly 1)"
                )
            body = _load(TOPIC_DISENGAGEMENT, 0, message)
            self.disengagements.append(_number(body, "t", f"{TOPIC_DISENGAGEMENT} message 0"))

    def _schema_names(self, topic: str) -> tuple[str, ...]:
        """The schema names a channel of ``topic`` may have: once the case's metadata is read (our
        writer puts it before the messages), its version's, so that a file of another version
        says so first (not some later error of reading it the wrong way); before, any version's."""
        if not self.metadata:
            return _SCHEMA_NAMES[topic]
        version = _check_version(self.metadata[0].metadata)
        if topic not in FORMATS[version]:
            raise CaseFormatError(f"bad channel: {topic!r} is not a channel of {version}")
        return (FORMATS[version][topic][0],)

    def check_channels(self, version: str) -> None:
        """Every topic of the case's version is declared with that version's schema (a channel
        without messages is still checked), and no topic of another version is."""
        topics = FORMATS[version]
        for topic, (name, _) in topics.items():
            matches = [c for c in self.channels.values() if c.topic == topic]
            if not matches:
                raise CaseFormatError(f"missing channel: {topic!r}")
            _check_channel(matches[0], self.schemas, (name,))
        for channel in self.channels.values():
            if channel.topic in _SCHEMA_NAMES and channel.topic not in topics:
                raise CaseFormatError(f"bad channel: {channel.topic!r} is not a channel of {version}")


def _check_channel(channel: Channel, schemas: dict[int, Schema], expected: tuple[str, ...]) -> str:
    """The topic of one of the case's channels, after checking its encoding and schema."""
    topic = channel.topic
    if channel.message_encoding != MessageEncoding.JSON:
        raise CaseFormatError(
            f"bad channel: {topic!r} has message encoding {channel.message_encoding!r} (expected 'json')"
        )
    schema = schemas.get(channel.schema_id)
    if schema is None or schema.name not in expected:
        name = None if schema is None else schema.name
        names = " or ".join(map(repr, expected))
        raise CaseFormatError(f"bad channel: {topic!r} has schema {name!r} (expected {names})")
    return topic


def _check_version(meta: dict[str, str]) -> str:
    """The metadata's ``schema_version``, one this reader reads."""
    if "schema_version" not in meta:
        raise CaseFormatError(f"missing metadata key: 'schema_version' in {METADATA_NAME!r}")
    if meta["schema_version"] not in SCHEMA_VERSIONS:
        raise CaseFormatError(
            f"unknown schema version: schema_version = {meta['schema_version']!r} "
            f"(supported: {', '.join(map(repr, SCHEMA_VERSIONS))})"
        )
    return meta["schema_version"]


def _metadata(found: _Scan) -> dict[str, str]:
    records = [m for m in found.metadata if m.name == METADATA_NAME]
    if not records:
        raise CaseFormatError(f"missing metadata: no {METADATA_NAME!r} metadata record")
    if len(records) > 1:
        raise CaseFormatError(f"duplicate metadata: {len(records)} {METADATA_NAME!r} metadata records")
    meta = records[0].metadata
    _check_version(meta)
    for key in METADATA_KEYS:
        if key not in meta:
            raise CaseFormatError(f"missing metadata key: {key!r} in {METADATA_NAME!r}")
    return meta


def _metadata_float(meta: dict[str, str], key: str) -> float:
    try:
        value = float(meta[key])
    except ValueError:
        raise CaseFormatError(f"bad metadata: {key} = {meta[key]!r} is not a number") from None
    if not math.isfinite(value):
        raise CaseFormatError(f"non-finite value: metadata {key} = {meta[key]!r}")
    return value


def _metadata_route(meta: dict[str, str]) -> tuple[str, ...]:
    try:
        route = json.loads(meta["ego_route"])
    except (ValueError, RecursionError):
        route = None
    if not isinstance(route, list) or not all(isinstance(edge, str) for edge in route):
        raise CaseFormatError(
            f"bad metadata: ego_route = {meta['ego_route']!r} (expected a JSON list of edge ids)"
        )
    return tuple(route)


def _load(topic: str, k: int, message: Message) -> dict[str, Any]:
    data = message.data
    try:
        body = json.loads(data.tobytes() if isinstance(data, memoryview) else data)
    except (ValueError, RecursionError) as exc:
        raise CaseFormatError(f"bad message: {topic} message {k} is not JSON ({exc})") from None
    if not isinstance(body, dict):
        raise CaseFormatError(
            f"bad message: {topic} message {k} is a JSON {type(body).__name__}, not an object"
        )
    return body


def _number(body: dict[str, Any], key: str, where: str) -> float:
    """Field ``key`` of a JSON object as a finite float; ``where`` names the message."""
    if key not in body:
        raise CaseFormatError(f"bad message: {where} has no field {key!r}")
    value = body[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CaseFormatError(f"bad message: {where} field {key!r} = {value!r} is not a number")
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise CaseFormatError(f"non-finite value: {where} field {key!r} = {value!r}")
    return number


def _frame_time(topic: str, k: int, body: dict[str, Any]) -> float:
    return _number(body, "t", f"{topic} message {k}")


# ------------------------------------------------------------------ the fast decoder
# A valid upload's time went to its ~40 000 object states (1 MB compressed, 5.9 MB of JSON),
# decoded by ``json`` into dicts and checked field by field in Python. The fast path decodes
# each message with msgspec straight into typed structs (the types, a non-empty id and a known
# kind are checked in C), copies the numbers of a batch of messages into compact arrays a column
# at a time (batches of a few thousand states: kept longer, the structs cost more in cache misses
# than the copy saves; 12 % faster than a copy per message), and runs the other
# checks over the whole case with numpy (finite numbers, one kind and one size per object, no
# id twice in a frame, the object limits; /ego: times increasing, one box size). It only ever
# *accepts*: on any doubt it gives up (``_FallbackError``) and the case is read again by the
# field-by-field path, which alone decides what is an error and words it. So every check runs
# on every case, and an invalid case gets the very same message (tests/test_mcap_fast.py).
# Pitfalls: msgspec, like ``json``, keeps the last of two equal keys (tested too); it would skip
# an unknown field without reading it, where ``json`` checks it (invalid UTF-8, an integer of
# over 4300 digits, deep nesting): the structs forbid unknown fields, so such a message falls
# back (our writer writes none), and a RecursionError falls back too.


class _FallbackError(Exception):
    """The fast path cannot accept the case: read it again the field-by-field way."""


_KIND = Literal[tuple(OBJECT_KINDS)]  # type: ignore[valid-type]  # the format's kinds, checked by msgspec


class _FastBox(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    """The numbers of a state (/ego and each /objects entry)."""

    x: float
    y: float
    yaw: float
    vx: float
    vy: float
    length: float
    width: float


class _FastObject(_FastBox, gc=False, forbid_unknown_fields=True):
    id: Annotated[str, msgspec.Meta(min_length=1)]
    kind: _KIND


class _FastObjects(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    t: float
    objects: list[_FastObject]


class _FastEgo(_FastBox, gc=False, forbid_unknown_fields=True):
    t: float


_FAST_DECODER = msgspec.json.Decoder(_FastObjects)
_FAST_EGO_DECODER = msgspec.json.Decoder(_FastEgo)
_FAST_EGO = operator.attrgetter("t", *_STATE, *_BOX)
_FAST_COLUMNS = tuple(operator.attrgetter(name) for name in (*_STATE, *_BOX))
_FAST_BATCH_STATES = 4096  # states decoded before they are copied (bounds the structs alive at once)
_FAST_ID = operator.attrgetter("id")
_FAST_KIND = operator.attrgetter("kind")
_KIND_CODE = {kind: code for code, kind in enumerate(OBJECT_KINDS)}


# ------------------------------------------------------------------ drarl.case/2 objects
# The columns need no fast and slow path: decoding a frame is one msgspec call (the base64 is
# decoded in C) and two ``np.frombuffer``; every check is vectorised over the whole case
# (``_ObjectTable._check_columns``) and words its own error. The checks of the object values
# themselves (finite, plausible, sizes, ids, kinds, no object absent in every frame) are the
# case model's (``Case.validate``), as for drarl.case/1.


class _Columns(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    t: float
    rows: bytes
    state: bytes


class _Table(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    ids: list[str]
    kinds: list[str]
    length: list[float]
    width: list[float]


_COLUMNS_DECODER = msgspec.json.Decoder(_Columns)
_TABLE_DECODER = msgspec.json.Decoder(_Table)
_STATE_BYTES = 8 * len(_STATE)  # a state in the columns: x, y, yaw, vx, vy as float64
_TABLE_IN_V1 = (
    f"bad channel: {TOPIC_OBJECT_TABLE} beside {TOPIC_OBJECTS} messages of schema 'drarl.ObjectList' "
    "(the table is drarl.case/2's, whose /objects are 'drarl.ObjectColumns')"
)


def _decode_strict(decoder: msgspec.json.Decoder, topic: str, k: int, message: Message) -> Any:
    try:
        return decoder.decode(message.data)
    except msgspec.ValidationError as exc:
        raise CaseFormatError(f"bad message: {topic} message {k}: {exc}") from None
    except (msgspec.DecodeError, RecursionError) as exc:
        raise CaseFormatError(f"bad message: {topic} message {k} is not JSON ({exc})") from None


class _EgoTable:
    """``/ego`` frames as they are read: rows ``(t, x, y, yaw, vx, vy, length, width)``."""

    def __init__(self, limits: CaseLimits, *, fast: bool = False) -> None:
        self.limits = limits
        self.fast = fast
        self.rows = array("d")
        self.count = 0

    def add(self, message: Message) -> None:
        k = self.count
        if k >= self.limits.max_frames:
            raise CaseFormatError(
                f"too many frames: more than max_frames = {self.limits.max_frames} {TOPIC_EGO} messages"
            )
        if self.fast:  # checked in finish()
            try:
                self.rows.extend(_FAST_EGO(_FAST_EGO_DECODER.decode(message.data)))
            except (msgspec.MsgspecError, RecursionError):
                raise _FallbackError from None
            self.count += 1
            return
        body = _load(TOPIC_EGO, k, message)
        t = _frame_time(TOPIC_EGO, k, body)
        if k and t <= self.rows[8 * (k - 1)]:
            raise CaseFormatError(
                f"time not increasing: {TOPIC_EGO} frame {k} t = {t!r} "
                f"<= previous t = {self.rows[8 * (k - 1)]!r}"
            )
        where = f"{TOPIC_EGO} t={t!r}"
        row = [t, *(_number(body, key, where) for key in (*_STATE, *_BOX))]
        if k and row[6:] != self.rows[6:8].tolist():  # the ego's box is one size, as an object's
            raise CaseFormatError(
                f"ego size changes: was {self.rows[6]!r} x {self.rows[7]!r} m, "
                f"is {row[6]!r} x {row[7]!r} m at {where}"
            )
        self.rows.extend(row)
        self.count += 1

    def finish(self) -> None:
        """The fast path's checks: finite numbers, times increasing, one box size."""
        if not self.fast:
            return
        rows = np.frombuffer(self.rows, dtype=np.float64).reshape(-1, 8)
        if (
            not np.isfinite(rows).all()
            or (np.diff(rows[:, 0]) <= 0).any()
            or (rows[1:, 6:] != rows[:1, 6:]).any()
        ):
            raise _FallbackError
        self.fast = False

    def frames(self) -> tuple[np.ndarray, EgoTrack]:
        """(frame times (T,), the ego track)."""
        if not self.count:
            raise CaseFormatError(f"empty case: {TOPIC_EGO} has no messages (0 frames)")
        rows = np.frombuffer(self.rows, dtype=np.float64).reshape(-1, 8)
        track = EgoTrack(*rows[:, 1:6].T, length_m=float(rows[0, 6]), width_m=float(rows[0, 7]))
        return rows[:, 0].copy(), track


class _ObjectTable:
    """``/objects`` frames as they are read: objects by first appearance, and every observation
    in compact arrays (8 bytes a number, not a Python float) until :meth:`tracks` lays them out.

    An object's box size is the same in every frame (the format's rule: a case holds one size
    per object); a frame that lists another size is refused, not silently dropped.
    """

    def __init__(self, limits: CaseLimits, *, fast: bool = False) -> None:
        self.limits = limits
        self.fast = fast
        self.index: dict[str, int] = {}
        self.kinds: list[str] = []
        self.sizes: list[tuple[float, float]] = []
        self.times = array("d")  # the t of each /objects message, checked against /ego at the end
        self.rows = array("i")
        self.frames = array("i")
        self.values = array("d")  # 5 numbers a state
        self._boxes = array("d")  # the fast path: each state's (length, width), checked in finish()
        self._codes = array("b")  # ... and its kind code
        self._counts: list[int] = []  # ... and the states of each frame
        self._pending: list[list[_FastObject]] = []  # decoded messages not yet copied (_flush)
        self._pending_states = 0
        self.columns = False  # drarl.case/2: /objects as columns, the objects from /object_table
        self.table: tuple[str, ...] | None = None

    def set_table(self, message: Message) -> None:
        """The ``/object_table`` message (drarl.case/2): the objects, in row order."""
        if self.table is not None:
            raise CaseFormatError(f"bad object table: more than one {TOPIC_OBJECT_TABLE} message")
        if self.times and not self.columns:
            raise CaseFormatError(_TABLE_IN_V1)
        table = _decode_strict(_TABLE_DECODER, TOPIC_OBJECT_TABLE, 0, message)
        n = len(table.ids)
        if not n == len(table.kinds) == len(table.length) == len(table.width):
            raise CaseFormatError(
                f"bad object table: {TOPIC_OBJECT_TABLE} lists {n} ids, {len(table.kinds)} kinds, "
                f"{len(table.length)} lengths and {len(table.width)} widths (one of each per object)"
            )
        if n > self.limits.max_objects:
            raise CaseFormatError(
                f"too many objects: {n} in {TOPIC_OBJECT_TABLE} > max_objects = {self.limits.max_objects}"
            )
        self.index = {oid: i for i, oid in enumerate(table.ids)}
        if len(self.index) != n:
            twice = next(oid for i, oid in enumerate(table.ids) if self.index[oid] != i)
            raise CaseFormatError(
                f"duplicate object id: {_short(twice)} is listed twice in {TOPIC_OBJECT_TABLE}"
            )
        self.table = tuple(table.ids)
        self.kinds = list(table.kinds)  # checked by Case.validate, as the sizes
        self.sizes = list(zip(table.length, table.width, strict=True))

    def _add_columns(self, k: int, message: Message) -> None:
        """One ``/objects`` message of drarl.case/2, copied; its rows are checked in
        :meth:`_check_columns`, its states by ``Case.validate``."""
        if self.table is None:
            raise CaseFormatError(
                f"missing object table: {TOPIC_OBJECTS} message {k} comes before any "
                f"{TOPIC_OBJECT_TABLE} message"
            )
        frame = _decode_strict(_COLUMNS_DECODER, TOPIC_OBJECTS, k, message)  # t finite: msgspec's check
        n, odd = divmod(len(frame.rows), 4)
        if odd:
            raise CaseFormatError(
                f"bad message: {TOPIC_OBJECTS} t={frame.t!r} field 'rows' holds {len(frame.rows)} bytes "
                "(not a whole number of int32)"
            )
        if n > self.limits.max_objects:
            raise CaseFormatError(
                f"too many objects: {n} listed at {TOPIC_OBJECTS} t={frame.t!r} "
                f"> max_objects = {self.limits.max_objects}"
            )
        if len(frame.state) != n * _STATE_BYTES:
            raise CaseFormatError(
                f"bad message: {TOPIC_OBJECTS} t={frame.t!r} field 'state' holds {len(frame.state)} bytes, "
                f"but {n} rows need {n * _STATE_BYTES} ({len(_STATE)} float64 each)"
            )
        self.rows.frombytes(np.frombuffer(frame.rows, dtype="<i4").astype(np.int32).tobytes())
        self.values.frombytes(np.frombuffer(frame.state, dtype="<f8").astype(np.float64).tobytes())
        self._counts.append(n)
        self.times.append(frame.t)
        self._check_cells(len(self.table), k + 1)

    def _state_frames(self) -> np.ndarray:
        """The frame of each state copied from the per-frame counts (kept as ``self.frames``,
        which the slow path fills as it goes)."""
        frames = np.repeat(np.arange(len(self._counts), dtype=np.int32), self._counts)
        self.frames = array("i", frames.tobytes())
        return frames

    def _check_columns(self) -> None:
        """Every row is one of the table's, each at most once a frame (rows increasing), and
        the table lists the objects in order of first appearance, none never seen."""
        N, times = len(self.index), np.frombuffer(self.times, dtype=np.float64)
        rows = np.frombuffer(self.rows, dtype=np.int32)
        frames = self._state_frames()

        def at(j: int) -> str:
            return f"{TOPIC_OBJECTS} t={float(times[frames[j]])!r}"

        bad = np.flatnonzero((rows < 0) | (rows >= N))
        if bad.size:
            j = int(bad[0])
            raise CaseFormatError(
                f"unknown object row: {at(j)} lists row {int(rows[j])}, {TOPIC_OBJECT_TABLE} has {N} objects"
            )
        down = np.flatnonzero((frames[1:] == frames[:-1]) & (rows[1:] <= rows[:-1]))
        if down.size:
            j = int(down[0]) + 1
            raise CaseFormatError(
                f"rows not increasing: {at(j)} lists row {int(rows[j])} ({_short(self.table[rows[j]])}) "
                f"after row {int(rows[j - 1])} (each object once a frame, in increasing row order)"
            )
        first = np.full(N, len(times), dtype=np.int64)  # each row's first frame (frames ascend)
        seen, at_first = np.unique(rows, return_index=True)
        first[seen] = frames[at_first]
        never = np.flatnonzero(first == len(times))
        if never.size:
            raise CaseFormatError(
                f"object never seen: {_short(self.table[never[0]])} is in {TOPIC_OBJECT_TABLE} "
                f"but in no {TOPIC_OBJECTS} frame"
            )
        late = np.flatnonzero(first[1:] < first[:-1])
        if late.size:
            i = int(late[0])
            raise CaseFormatError(
                f"object table out of order: {_short(self.table[i])} (first seen at t="
                f"{float(times[first[i]])!r}) is listed before {_short(self.table[i + 1])} (first seen at "
                f"t={float(times[first[i + 1]])!r}); the table lists objects in order of first appearance"
            )

    def _add_fast(self, k: int, message: Message) -> None:
        """One /objects message the fast way (see the section comment): decoded and kept until
        :meth:`_flush` copies a batch of messages into the arrays; unchecked."""
        try:
            decoded = _FAST_DECODER.decode(message.data)
        except (msgspec.MsgspecError, RecursionError):
            raise _FallbackError from None
        listed = decoded.objects
        if len(listed) > self.limits.max_objects:
            raise _FallbackError
        self._pending.append(listed)
        self._pending_states += len(listed)
        self._counts.append(len(listed))
        self.times.append(decoded.t)
        if self._pending_states >= _FAST_BATCH_STATES:
            self._flush()

    def _flush(self) -> None:
        """Copy the pending messages' states into the compact arrays, a column at a time (a few
        C loops over every state of the batch instead of Python work per state or message)."""
        listed = list(chain.from_iterable(self._pending))
        self._pending, self._pending_states = [], 0
        n, index = len(listed), self.index
        ids = list(map(_FAST_ID, listed))
        for oid in dict.fromkeys(ids):  # new objects in order of first appearance
            if oid not in index:
                index[oid] = len(index)
        if len(index) > self.limits.max_objects:
            raise _FallbackError
        self.rows.frombytes(np.fromiter(map(index.__getitem__, ids), np.int32, n).tobytes())
        values = np.empty((n, len(_FAST_COLUMNS)))
        for j, column in enumerate(_FAST_COLUMNS):
            values[:, j] = np.fromiter(map(column, listed), np.float64, n)
        self.values.frombytes(values[:, :5].tobytes())
        self._boxes.frombytes(values[:, 5:].tobytes())
        self._codes.frombytes(np.fromiter(map(_KIND_CODE.__getitem__, map(_FAST_KIND, listed)), np.int8, n))

    def finish(self) -> None:
        """The fast path's checks over the whole case; then the tables are the slow path's."""
        if not self.fast or self.columns:
            self.fast = False
            return
        self._flush()
        times = np.frombuffer(self.times, dtype=np.float64)
        values = np.frombuffer(self.values, dtype=np.float64)
        boxes = np.frombuffer(self._boxes, dtype=np.float64).reshape(-1, 2)
        if not (np.isfinite(times).all() and np.isfinite(values).all() and np.isfinite(boxes).all()):
            raise _FallbackError
        n = len(self.index)
        if self.limits.max_object_frames < n * len(times):
            raise _FallbackError
        rows = np.frombuffer(self.rows, dtype=np.int32)
        first = np.empty(n, dtype=np.int64)  # each object's first state
        first[rows[::-1]] = np.arange(len(rows) - 1, -1, -1)
        codes = np.frombuffer(self._codes, dtype=np.int8)
        if (codes != codes[first][rows]).any() or (boxes != boxes[first][rows]).any():
            raise _FallbackError  # an object whose kind or size changes
        frames = self._state_frames()
        cells = np.sort(frames.astype(np.int64) * n + rows)
        if (cells[1:] == cells[:-1]).any():
            raise _FallbackError  # an id twice in a frame
        self.kinds = [OBJECT_KINDS[c] for c in codes[first].tolist()]
        self.sizes = [(a, b) for a, b in boxes[first].tolist()]
        self._boxes, self._codes, self._counts = array("d"), array("b"), []
        self.fast = False

    def add_frame(self, message: Message) -> None:
        k = len(self.times)
        if k >= self.limits.max_frames:
            raise CaseFormatError(
                f"too many frames: more than max_frames = {self.limits.max_frames} {TOPIC_OBJECTS} messages"
            )
        if self.columns:
            self._add_columns(k, message)
            return
        if self.table is not None:  # its rows would not be the ones the objects get here
            raise CaseFormatError(_TABLE_IN_V1)
        if self.fast:
            self._add_fast(k, message)
            return
        body = _load(TOPIC_OBJECTS, k, message)
        t = _frame_time(TOPIC_OBJECTS, k, body)
        listed = body.get("objects")
        if not isinstance(listed, list):
            raise CaseFormatError(
                f"bad message: {TOPIC_OBJECTS} t={t!r} field 'objects' = {_short(listed)} is not a list"
            )
        if len(listed) > self.limits.max_objects:
            raise CaseFormatError(
                f"too many objects: {len(listed)} listed at {TOPIC_OBJECTS} t={t!r} "
                f"> max_objects = {self.limits.max_objects}"
            )
        seen: set[str] = set()
        for obj in listed:
            self._add(k, t, obj, seen)
        self.times.append(t)
        self._check_cells(len(self.index), k + 1)

    def _check_cells(self, n: int, frames: int) -> None:
        """``n`` objects over at least ``frames`` frames fit ``max_object_frames`` (checked as the
        frames come: the case's T is at least the frames read so far)."""
        if self.limits.max_object_frames < n * frames:
            raise CaseFormatError(
                f"too many object frames: {n} objects x {frames} frames = {n * frames} "
                f"> max_object_frames = {self.limits.max_object_frames}"
            )

    def _add(self, k: int, t: float, obj: Any, seen: set[str]) -> None:
        if not isinstance(obj, dict):
            raise CaseFormatError(f"bad message: {TOPIC_OBJECTS} t={t!r} lists a non-object {_short(obj)}")
        obj_id, kind = obj.get("id"), obj.get("kind")
        if not isinstance(obj_id, str) or not obj_id:
            raise CaseFormatError(f"empty id: {TOPIC_OBJECTS} t={t!r} object id = {_short(obj_id)}")
        where = f"{TOPIC_OBJECTS} t={t!r} object {_short(obj_id)}"
        if obj_id in seen:
            raise CaseFormatError(
                f"duplicate object id: {_short(obj_id)} listed twice at {TOPIC_OBJECTS} t={t!r}"
            )
        seen.add(obj_id)
        if kind not in OBJECT_KINDS:
            raise CaseFormatError(
                f"unknown kind: {where} kind = {_short(kind)} (known: {', '.join(OBJECT_KINDS)})"
            )
        values = [_number(obj, key, where) for key in (*_STATE, *_BOX)]
        size = (values[5], values[6])
        row = self.index.get(obj_id)
        if row is None:
            if len(self.index) >= self.limits.max_objects:
                raise CaseFormatError(
                    f"too many objects: more than max_objects = {self.limits.max_objects} "
                    f"(object {_short(obj_id)} at t={t!r})"
                )
            row = self.index[obj_id] = len(self.kinds)
            self.kinds.append(kind)
            self.sizes.append(size)
        elif kind != self.kinds[row]:
            raise CaseFormatError(
                f"object kind changes: {_short(obj_id)} was {self.kinds[row]!r}, "
                f"is {kind!r} at {TOPIC_OBJECTS} t={t!r}"
            )
        elif size != self.sizes[row]:
            first = self.sizes[row]
            raise CaseFormatError(
                f"object size changes: {_short(obj_id)} was {first[0]!r} x {first[1]!r} m, "
                f"is {size[0]!r} x {size[1]!r} m at {TOPIC_OBJECTS} t={t!r} (one size per object)"
            )
        self.rows.append(row)
        self.frames.append(k)
        self.values.extend(values[:5])

    def tracks(self, t: np.ndarray) -> ObjectTracks:
        """The (N, T) tracks, once every frame is read; ``t`` are the /ego frame times."""
        T, N = len(t), len(self.kinds)
        if len(self.times) != T:
            raise CaseFormatError(
                f"frame times disagree: {TOPIC_EGO} has {T} messages, {TOPIC_OBJECTS} has {len(self.times)}"
            )
        times = np.frombuffer(self.times, dtype=np.float64)
        off = np.flatnonzero(times != t)
        if off.size:
            k = int(off[0])
            raise CaseFormatError(
                f"frame times disagree: frame {k} is t = {float(t[k])!r} on {TOPIC_EGO} "
                f"but t = {float(times[k])!r} on {TOPIC_OBJECTS}"
            )
        self._check_cells(N, T)
        if self.columns:
            self._check_columns()
        state = np.full((5, N, T), np.nan)
        valid = np.zeros((N, T), dtype=bool)
        if self.rows:
            rows = np.frombuffer(self.rows, dtype=np.int32)
            frames = np.frombuffer(self.frames, dtype=np.int32)
            cells = rows.astype(np.int64) * T + frames  # flat (N, T) indices: no (5, states) temporary
            values = np.frombuffer(self.values, dtype=np.float64).reshape(-1, 5)
            for j in range(5):
                state[j].ravel()[cells] = values[:, j]
            valid.ravel()[cells] = True
            del cells, values
            self.rows, self.frames, self.values = array("i"), array("i"), array("d")  # the memory back
        sizes = np.asarray(self.sizes, dtype=np.float64).reshape(N, 2)
        return ObjectTracks(
            ids=tuple(self.index),
            kinds=tuple(self.kinds),
            **dict(zip(_STATE, state, strict=True)),
            length_m=sizes[:, 0],
            width_m=sizes[:, 1],
            valid=valid,
        )


def _short(value: Any) -> str:
    """``repr(value)`` for an error message, cut when long (a hostile id may be 60 000 chars)."""
    text = repr(value)
    return text if len(text) <= 80 else f"{text[:64]}... ({len(text)} chars)"


def _disengagement(found: _Scan, metadata_d: float) -> float:
    if len(found.disengagements) != 1:
        raise CaseFormatError(
            f"bad disengagement: {TOPIC_DISENGAGEMENT} has {len(found.disengagements)} messages "
            "(expected exactly 1)"
        )
    d = found.disengagements[0]
    if d != metadata_d:
        raise CaseFormatError(
            f"bad disengagement: {TOPIC_DISENGAGEMENT} t = {d!r} "
            f"but metadata disengagement_time = {metadata_d!r}"
        )
    return d


def _check_net(case: Case) -> None:
    known = nets.known_nets()
    if case.net not in known and not case.net.startswith(nets.SYNTH_PREFIX):
        raise CaseFormatError(f"unknown net: {case.net!r} (known nets: {', '.join(known) or '(none)'})")
    try:
        shipped = nets.get_net(case.net).sha256
    except (ConfigError, OSError) as exc:
        raise CaseFormatError(f"unknown net: {case.net!r} cannot be read ({exc})") from None
    if shipped != case.net_sha256:
        raise CaseFormatError(
            f"net hash mismatch: case net {case.net!r} has net_sha256 = {case.net_sha256!r} "
            f"but the shipped net has {shipped!r}"
        )


def case_metadata(
    data: bytes | bytearray | memoryview, *, limits: CaseLimits = DEFAULT_LIMITS
) -> dict[str, str]:
    """The ``drarl.case`` metadata of MCAP bytes (case_id, vehicle_id, net, ...), without
    parsing the messages: a cheap look at what a file claims to be (it is not a validation).

    Raises:
        CaseFormatError: the bytes are not MCAP, or carry no (or a bad) ``drarl.case`` record.
    """
    data = bytes(data)
    crc_checked = _check_envelope(data, limits)
    return dict(_metadata(_Scan(limits, messages=False).run(data, crc_checked=crc_checked)))


def _scan_messages(data: bytes, limits: CaseLimits, crc_checked: bool) -> _Scan:
    """The fast scan; where it cannot accept (or anything in the file is wrong) the
    field-by-field scan, which raises the error (see "the fast /objects decoder")."""
    try:
        found = _Scan(limits, fast=True).run(data, crc_checked=crc_checked)
        found.ego.finish()
        found.objects.finish()
        return found
    except (_FallbackError, CaseFormatError):
        return _Scan(limits).run(data, crc_checked=crc_checked)


def case_from_bytes(
    data: bytes | bytearray | memoryview, *, limits: CaseLimits = DEFAULT_LIMITS, check_net: bool = True
) -> Case:
    """Parse and validate MCAP bytes.

    Args:
        data: the whole MCAP file.
        limits: size bounds; ``max_bytes`` is checked before any parsing.
        check_net: also require ``net`` to be a shipped network (:mod:`drarl_sumo.nets`) whose
            hash equals ``net_sha256``.

    Returns:
        The validated case, objects in order of first appearance.

    Raises:
        CaseFormatError: for every problem (never a raw mcap, json or zstd error).
    """
    data = bytes(data)
    crc_checked = _check_envelope(data, limits)
    found = _scan_messages(data, limits, crc_checked)
    meta = _metadata(found)
    dt = _metadata_float(meta, "dt")
    metadata_d = _metadata_float(meta, "disengagement_time")
    route = _metadata_route(meta)
    found.check_channels(meta["schema_version"])
    t, ego = found.ego.frames()
    objects = found.objects.tracks(t)
    d = _disengagement(found, metadata_d)
    case = Case(
        case_id=meta["case_id"],
        vehicle_id=meta["vehicle_id"],
        net=meta["net"],
        net_sha256=meta["net_sha256"],
        dt=dt,
        t=t,
        ego_route=route,
        disengagement_time=d,
        source=meta["source"],
        created_at=meta["created_at"],
        ego=ego,
        objects=objects,
    ).validate(limits)
    if check_net:
        _check_net(case)
    return case


def read_case(
    path: str | os.PathLike[str], *, limits: CaseLimits = DEFAULT_LIMITS, check_net: bool = True
) -> Case:
    """Read and validate an MCAP case file (see :func:`case_from_bytes`).

    The file size is checked against ``limits.max_bytes`` before the file is read.

    Raises:
        CaseFormatError: the file cannot be read or is not a valid case; the message ends
            with the path.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > limits.max_bytes:  # before reading a byte of it
            raise CaseFormatError(f"too many bytes: case is {size} bytes > max_bytes = {limits.max_bytes}")
        return case_from_bytes(path.read_bytes(), limits=limits, check_net=check_net)
    except OSError as exc:
        raise CaseFormatError(f"cannot read: {exc.strerror or exc} ({path})") from None
    except CaseFormatError as exc:
        raise CaseFormatError(f"{exc} ({path})") from exc
