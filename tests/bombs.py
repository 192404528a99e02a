"""Decompression and parse bombs: small MCAP uploads that claim little and would inflate a lot.

Each builder returns the bytes of one hostile file that passes the cheap checks (magic, footer,
data-section CRC, a real ``drarl.case`` metadata record and the case's channels) so that the
reader gets as far as the bomb. The inflated payloads are produced by streaming compressors fed
1 MiB at a time, so building a 512 MiB bomb costs this process a few MiB, not 512.

:data:`BOMBS` maps a name to ``(builder, expected error substring)``; the names are the shapes
of issue 12 (zstd / lz4 chunks that lie about their size, three of them, an ``/objects`` frame
listing a million objects) plus the ones found while fixing it (an honest but huge chunk,
budget-busting honest chunks, a frame that fits in a chunk but not under the message limit, a
sparse case whose ``(N, T)`` arrays would take gigabytes).
"""

from __future__ import annotations

import dataclasses
import json
import struct
import zlib
from collections.abc import Callable, Iterable

import lz4.frame
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.records import (
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    Schema,
)

from drarl_sumo import mcap_io

MiB = 2**20
_ZEROS = b"\0" * MiB
#: The metadata of a plausible case (the reader reaches the bomb before it checks these values).
_META = {
    "schema_version": "drarl.case/1",
    "case_id": "bomb-1",
    "vehicle_id": "av-1",
    "net": "intersection",
    "net_sha256": "0" * 64,
    "dt": "0.1",
    "ego_route": '["W2C", "C2E"]',
    "disengagement_time": "1.0",
    "source": "bomb",
    "created_at": "2026-12-17T00:00:00+00:00",
}
_CHANNEL_IDS = {topic: i + 1 for i, topic in enumerate(mcap_io.FORMATS["drarl.case/1"])}


def _case_records(metadata: bool = True) -> list[McapRecord]:
    """Schemas and channels of the three topics (top level, before any chunk) and the metadata."""
    out: list[McapRecord] = []
    for topic, (name, schema) in mcap_io.FORMATS["drarl.case/1"].items():
        sid = _CHANNEL_IDS[topic]
        out.append(Schema(id=sid, name=name, encoding="jsonschema", data=json.dumps(schema).encode()))
        out.append(Channel(id=sid, schema_id=sid, topic=topic, message_encoding="json", metadata={}))
    if metadata:
        out.append(Metadata(name=mcap_io.METADATA_NAME, metadata=dict(_META)))
    return out


def assemble(records: Iterable[McapRecord]) -> bytes:
    """A complete MCAP file: magic, header, ``records``, DataEnd with a correct CRC, footer."""
    builder = RecordBuilder()
    Header(profile="drarl", library="bombs").write(builder)
    for record in records:
        record.write(builder)
    body = mcap_io.MAGIC + builder.end()
    tail = RecordBuilder()
    DataEnd(data_section_crc=zlib.crc32(body)).write(tail)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(tail)
    return body + tail.end() + mcap_io.MAGIC


def _zstd(size: int, *, content_size: bool) -> bytes:
    """A zstd frame of ``size`` zero bytes, with or without the size in its header."""
    compressor = zstandard.ZstdCompressor(write_content_size=content_size)
    stream = compressor.compressobj(size=size if content_size else -1)
    parts = [stream.compress(_ZEROS) for _ in range(size // MiB)]
    return b"".join([*parts, stream.flush()])


def _lz4(size: int) -> bytes:
    compressor = lz4.frame.LZ4FrameCompressor()
    parts = [compressor.begin(source_size=size)]
    parts += [compressor.compress(_ZEROS) for _ in range(size // MiB)]
    return b"".join([*parts, compressor.flush()])


def _chunk(data: bytes, compression: str, claimed: int, crc: int = 1) -> Chunk:
    return Chunk(
        compression=compression,
        data=data,
        message_start_time=0,
        message_end_time=0,
        uncompressed_crc=crc,
        uncompressed_size=claimed,
    )


def _honest_chunk(records: Iterable[McapRecord]) -> Chunk:
    """A zstd chunk that tells the truth about its size and CRC."""
    builder = RecordBuilder()
    for record in records:
        record.write(builder)
    raw = builder.end()
    return _chunk(zstandard.ZstdCompressor().compress(raw), "zstd", len(raw), zlib.crc32(raw))


def _message(topic: str, body: bytes, k: int = 0) -> Message:
    ns = k * 100_000_000
    return Message(channel_id=_CHANNEL_IDS[topic], sequence=k, log_time=ns, publish_time=ns, data=body)


def zstd_lies(size: int = 512 * MiB) -> bytes:
    """One zstd chunk claiming 1 000 bytes whose frame (size in its header) holds ``size``."""
    return assemble([*_case_records(), _chunk(_zstd(size, content_size=True), "zstd", 1000)])


def zstd_lies_unsized(size: int = 512 * MiB) -> bytes:
    """The same, with a frame that does not state its size (a streaming writer's frame)."""
    return assemble([*_case_records(), _chunk(_zstd(size, content_size=False), "zstd", 1000)])


def lz4_lies(size: int = 512 * MiB) -> bytes:
    """One lz4 chunk claiming 1 000 bytes whose frame holds ``size``."""
    return assemble([*_case_records(), _chunk(_lz4(size), "lz4", 1000)])


def three_zstd_lies(size: int = 200 * MiB) -> bytes:
    """Three lying zstd chunks (before, each one's output was kept while the next inflated)."""
    frame = _zstd(size, content_size=True)
    return assemble([*_case_records(), *(_chunk(frame, "zstd", 1000) for _ in range(3))])


def honest_huge_chunk(size: int = 512 * MiB) -> bytes:
    """A chunk that truthfully claims ``size`` bytes: over ``max_chunk_bytes``."""
    return assemble([*_case_records(), _chunk(_zstd(size, content_size=True), "zstd", size)])


def honest_chunks_over_budget(n: int = 9, size: int = 16 * MiB) -> bytes:
    """``n`` truthful chunks of ``size`` bytes each (one padding record of an unknown kind, which
    a reader skips): every one fits, their sum does not."""
    head = struct.pack("<BQ", 0x80, size - 9)  # opcode 0x80 (user range), then its length
    compressor = zstandard.ZstdCompressor().compressobj(size=size)
    frame = compressor.compress(head + _ZEROS[: MiB - 9])
    frame += b"".join(compressor.compress(_ZEROS) for _ in range(size // MiB - 1)) + compressor.flush()
    crc = zlib.crc32(head + _ZEROS[: MiB - 9])
    for _ in range(size // MiB - 1):
        crc = zlib.crc32(_ZEROS, crc)
    return assemble([*_case_records(), *(_chunk(frame, "zstd", size, crc) for _ in range(n))])


def _objects_body(n: int) -> bytes:
    obj = '{"id":"o%d","kind":"static","x":1.5,"y":2.5,"yaw":0.0,"vx":0.0,"vy":0.0,"length":4.0,"width":2.0}'
    return ('{"t":0.0,"objects":[' + ",".join(obj % i for i in range(n)) + "]}").encode()


def objects_million() -> bytes:
    """One ``/objects`` frame listing 10**6 objects (about 100 MB of JSON), in an honest chunk."""
    return assemble([*_case_records(), _honest_chunk([_message("/objects", _objects_body(10**6))])])


def objects_in_one_chunk(n: int = 200_000) -> bytes:
    """An ``/objects`` frame small enough for one chunk (about 20 MB) but over the message limit."""
    return assemble([*_case_records(), _honest_chunk([_message("/objects", _objects_body(n))])])


def sparse_cells(num_objects: int = 1000, num_frames: int = 36000) -> bytes:
    """Every object in one frame only, the other frames empty: few bytes, but ``(N, T)`` arrays
    of 36 million cells (1.4 GB) if the reader laid them out."""
    ego = '{"t":%r,"x":0.0,"y":0.0,"yaw":0.0,"vx":1.0,"vy":0.0,"length":4.5,"width":1.8}'
    messages: list[McapRecord] = []
    for k in range(num_frames):
        t = round(k * 0.1, 1)
        messages.append(_message("/ego", (ego % t).encode(), k))
        listed = _objects_body(1).replace(b"o0", f"o{k}".encode()).replace(b"0.0,", f"{t!r},".encode(), 1)
        messages.append(_message("/objects", listed if k < num_objects else b'{"t":%r,"objects":[]}' % t, k))
    chunks = [_honest_chunk(messages[i : i + 20000]) for i in range(0, len(messages), 20000)]
    return assemble([*_case_records(), *chunks])


def _big_map(n: int) -> dict[str, str]:
    return {f"k{i}": "v" for i in range(n)}


def junk_metadata_map(n: int = 200_000) -> bytes:
    """A metadata record (not the case's) with a map of ``n`` entries: mcap's reader turned it
    into ``n`` Python strings (~8x the file); it is skipped unparsed now."""
    return assemble([*_case_records(), Metadata(name="junk", metadata=_big_map(n))])


def case_metadata_map(n: int = 200_000) -> bytes:
    """The case's own metadata record padded with ``n`` extra keys."""
    return assemble([*_case_records(metadata=False), Metadata(mcap_io.METADATA_NAME, _META | _big_map(n))])


def message_index_flood(n: int = 150_000) -> bytes:
    """Message-index records of ``n`` entries (index records are skipped, never parsed)."""
    index = MessageIndex(channel_id=1, records=[(i, i) for i in range(n)])
    return assemble([*_case_records(), index])


def channel_map_in_chunk(n: int = 300_000, chunks: int = 4) -> bytes:
    """Chunks that each declare a channel with a metadata map of ``n`` entries (all within the
    decode budget): a 300 KB upload that would have kept ~1 GB of Python strings."""
    channel = Channel(id=99, schema_id=1, topic="/junk", message_encoding="json", metadata=_big_map(n))
    parts = [_honest_chunk([dataclasses.replace(channel, id=99 + k)]) for k in range(chunks)]
    return assemble([*_case_records(), *parts])


def largest_valid_case(num_objects: int = 333, num_frames: int = 6000, window: int = 4450) -> bytes:
    """A *valid* case as large as the default limits allow, in JSON terser than the project's
    writer: 333 objects x 6 000 frames (2.0 M object-frames), each object in a window of 4 450
    frames (1.48 M object states), ~125 MiB of JSON in zstd chunks of ~24 MiB, a 160 KB file."""
    from drarl_sumo import nets

    meta = _META | {"net_sha256": nets.get_net("intersection").sha256, "disengagement_time": "599.9"}
    obj = '{"id":"o%d","kind":"static","x":1,"y":2,"yaw":0,"vx":0,"vy":0,"length":4,"width":2}'
    starts = [(i * 97) % (num_frames - window) for i in range(num_objects)]
    messages: list[McapRecord] = []
    chunks, size = [], 0
    for k in range(num_frames):
        t = round(k * 0.1, 1)
        ego = b'{"t":%r,"x":0,"y":0,"yaw":0,"vx":1,"vy":0,"length":4.5,"width":1.8}' % t
        listed = ",".join(obj % i for i, s in enumerate(starts) if s <= k < s + window)
        body = b'{"t":%r,"objects":[%s]}' % (t, listed.encode())
        messages += [_message("/ego", ego, k), _message("/objects", body, k)]
        size += len(ego) + len(body)
        if size > 24 * MiB:
            chunks.append(_honest_chunk(messages))
            messages, size = [], 0
    messages.append(_message("/disengagement", b'{"t":599.9}', num_frames - 1))
    chunks.append(_honest_chunk(messages))
    return assemble([*_case_records(metadata=False), Metadata(mcap_io.METADATA_NAME, meta), *chunks])


def largest_valid_case_v2(num_objects: int = 333, num_frames: int = 6000) -> bytes:
    """The same bound in drarl.case/2, by the project's writer: its columns (~59 bytes a state)
    fit the whole 2.0 M object-frames into the decode budget, every object in every frame."""
    import numpy as np

    from drarl_sumo import nets
    from drarl_sumo.cases import Case, EgoTrack, ObjectTracks

    T, N = num_frames, num_objects
    t = np.round(np.arange(T) * 0.1, 1)
    rng = np.random.default_rng(0)
    zeros = np.zeros((N, T))
    objects = ObjectTracks(ids=tuple(f"o{i}" for i in range(N)), kinds=("static",) * N,
                           x=rng.uniform(-100, 100, (N, T)), y=rng.uniform(-100, 100, (N, T)), yaw=zeros,
                           vx=zeros, vy=zeros, length_m=np.full(N, 4.0), width_m=np.full(N, 2.0),
                           valid=np.ones((N, T), dtype=bool))  # fmt: skip
    ego = EgoTrack(x=t * 1.0, y=np.zeros(T), yaw=np.zeros(T), vx=np.ones(T), vy=np.zeros(T),
                   length_m=4.5, width_m=1.8)  # fmt: skip
    case = Case(case_id="largest-v2", vehicle_id="av-1", net="intersection",
                net_sha256=nets.get_net("intersection").sha256, dt=0.1, t=t, ego_route=("W2C", "C2E"),
                disengagement_time=float(t[-1]), source="bomb", created_at="2026-12-17T00:00:00+00:00",
                ego=ego, objects=objects)  # fmt: skip
    return mcap_io.case_to_bytes(case, version="drarl.case/2")


#: name -> (builder, a substring of the error the reader must raise)
BOMBS: dict[str, tuple[Callable[[], bytes], str]] = {
    "zstd_lies": (
        zstd_lies,
        "crc mismatch: chunk 0 is corrupt: it claims 1000 bytes but its zstd frame holds",
    ),
    "zstd_lies_unsized": (zstd_lies_unsized, "crc mismatch: chunk 0 is corrupt: it claims 1000 bytes"),
    "lz4_lies": (lz4_lies, "crc mismatch: chunk 0 is corrupt: it claims 1000 bytes but its lz4 frame"),
    "three_zstd_lies": (three_zstd_lies, "crc mismatch: chunk 0 is corrupt"),
    "honest_huge_chunk": (honest_huge_chunk, "> max_chunk_bytes"),
    "honest_chunks_over_budget": (honest_chunks_over_budget, "> max_decoded_bytes"),
    "objects_million": (objects_million, "> max_chunk_bytes"),
    "objects_in_one_chunk": (objects_in_one_chunk, "too many bytes: a /objects message of"),
    "sparse_cells": (sparse_cells, "too many object frames: 1000 objects x"),
    "junk_metadata_map": (junk_metadata_map, "empty case: /ego has no messages"),
    "case_metadata_map": (case_metadata_map, "too many bytes: the 'drarl.case' metadata record is"),
    "message_index_flood": (message_index_flood, "empty case: /ego has no messages"),
    "channel_map_in_chunk": (channel_map_in_chunk, "too many bytes: schema and channel records of more than"),
}
