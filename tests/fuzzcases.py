"""Seeded, deterministic mutations of the real case files: the inputs of the fuzz test and benchmark.

The seeds are the shipped sample cases (``scenarios/samples/*/cases/*.mcap``, 80-170 KB each,
drarl.case/1), and for half of the byte-level mutations the same cases in drarl.case/2.
Input ``index`` of stream ``seed`` is built by :func:`mutation` from its own ``random.Random``,
so any input can be rebuilt alone from ``(seed, index)``; :func:`mutations` yields the first
``n``. Kinds take turns (input ``index`` has kind ``KINDS[index % len(KINDS)]``), so every kind
is in every stream of ``len(KINDS)`` inputs or more.

* :data:`BYTE_KINDS` damage the file's bytes (random bytes, bit flips, deleted, inserted,
  duplicated or zeroed spans, truncation, a splice of two files, empty and near-empty payloads). A third
  of their positions fall in the last 512 bytes (summary, footer), the rest anywhere. The
  CRCs catch most of them: they test the envelope and the CRC checks.
* :data:`STRUCTURE_KINDS` decode a seed (:func:`~drarl_sumo.mcap_io.read_case`, then the
  dict layout of :func:`badcases.raw_from_case`), break one thing (a metadata value, a schema
  name, a JSON field set to NaN / a string / a huge number / a negative size / null / nothing,
  a duplicate object id, frames out of order, an object in more frames than the log has, a
  60 000-character case id, an unknown kind, the disengagement, or the JSON bytes of one
  message) and re-encode with :func:`badcases.raw_mcap_bytes`: the chunk CRCs and the
  data-section CRC are valid, so the damage reaches the decompressor and the parser.

Run as a script, the inputs are fed to :func:`~drarl_sumo.mcap_io.case_from_bytes` one by one
and one JSON summary line is printed (outcomes per kind, error labels, anything that was not a
``CaseFormatError``, the slowest input, peak RSS). ``tests/test_fuzz.py`` runs it in a
subprocess so that the peak RSS is the reader's own::

    .venv/bin/python tests/fuzzcases.py --seed 20251 --n 300 [--bombs DIR]

With ``--bombs DIR`` every ``*.mcap`` file of ``DIR`` is read once as well (kind
``bomb:<name>``); ``--write-bombs DIR`` writes the entries of ``tests/bombs.py``'s ``BOMBS``
there (see :func:`write_bombs`), when that module exists.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import math
import random
import resource
import sys
import time
import traceback
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from functools import cache
from pathlib import Path
from typing import Any

from badcases import RawCase, raw_from_case, raw_mcap_bytes
from mcap.writer import CompressionType

from drarl_sumo.errors import CaseFormatError
from drarl_sumo.mcap_io import MAGIC, TOPIC_DISENGAGEMENT, TOPIC_EGO, TOPIC_OBJECTS, read_case

REPO = Path(__file__).resolve().parents[1]
SEED_FILES = tuple(sorted((REPO / "scenarios" / "samples").glob("*/cases/*.mcap")))
#: Length of the case id of ``long_case_id`` (the issue's 60 000 characters).
LONG_ID_CHARS = 60_000
#: Largest span a byte mutation inserts, duplicates or zeroes [bytes].
MAX_SPAN = 4096
#: Share of byte positions drawn in the file's tail (summary and footer) rather than anywhere.
TAIL_SHARE = 1 / 3
TAIL_BYTES = 512


@cache
def seed_bytes() -> tuple[bytes, ...]:
    """The bytes of every seed file, in :data:`SEED_FILES` order."""
    if not SEED_FILES:
        raise FileNotFoundError(f"no seed cases under {REPO / 'scenarios' / 'samples'}")
    return tuple(path.read_bytes() for path in SEED_FILES)


@cache
def seed_bytes_v2() -> tuple[bytes, ...]:
    """The seed files written again as drarl.case/2 (the shipped samples are drarl.case/1)."""
    from drarl_sumo.mcap_io import case_to_bytes

    return tuple(case_to_bytes(read_case(path), version="drarl.case/2") for path in SEED_FILES)


@cache
def seed_raws() -> tuple[RawCase, ...]:
    """Every seed file decoded into the breakable dict layout of :mod:`badcases`."""
    return tuple(raw_from_case(read_case(path)) for path in SEED_FILES)


# ================================================================================ byte level


def _position(rng: random.Random, size: int) -> int:
    """A position in ``[0, size]``, in the tail ``TAIL_SHARE`` of the time."""
    if size == 0:
        return 0
    if rng.random() < TAIL_SHARE:
        return rng.randint(max(0, size - TAIL_BYTES), size)
    return rng.randint(0, size)


def _span(rng: random.Random, size: int, longest: int) -> tuple[int, int]:
    """``(start, stop)`` of a non-empty span of at most ``longest`` bytes inside ``[0, size)``."""
    length = rng.randint(1, max(1, min(longest, size)))
    start = min(_position(rng, size), max(0, size - length))
    return start, start + length


def _random_bytes(rng: random.Random, data: bytes) -> bytes:
    body = rng.randbytes(rng.randint(0, MAX_SPAN))
    # framed by the magic half of the time, so that the footer and record parsers see it
    return MAGIC + body + MAGIC if rng.random() < 0.5 else body


def _bit_flip(rng: random.Random, data: bytes) -> bytes:
    out = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        pos = min(_position(rng, len(out)), len(out) - 1)
        out[pos] ^= 1 << rng.randrange(8)
    return bytes(out)


def _delete(rng: random.Random, data: bytes) -> bytes:
    start, stop = _span(rng, len(data), max(1, len(data) // 8))
    return data[:start] + data[stop:]


def _truncate(rng: random.Random, data: bytes) -> bytes:
    return data[: _position(rng, len(data) - 1)]


def _insert(rng: random.Random, data: bytes) -> bytes:
    pos = _position(rng, len(data))
    return data[:pos] + rng.randbytes(rng.randint(1, MAX_SPAN)) + data[pos:]


def _duplicate_span(rng: random.Random, data: bytes) -> bytes:
    start, stop = _span(rng, len(data), MAX_SPAN)
    pos = _position(rng, len(data))
    return data[:pos] + data[start:stop] + data[pos:]


def _zero_span(rng: random.Random, data: bytes) -> bytes:
    start, stop = _span(rng, len(data), MAX_SPAN)
    return data[:start] + bytes(stop - start) + data[stop:]


def _splice(rng: random.Random, data: bytes) -> bytes:
    other = rng.choice(seed_bytes())
    return data[: rng.randint(0, len(data))] + other[rng.randint(0, len(other)) :]


def _empty(rng: random.Random, data: bytes) -> bytes:
    """The empty payload, or one of a few bytes (part of the magic, the magic twice...)."""
    return rng.choice((b"", b"", b"\x00", MAGIC[: rng.randint(1, len(MAGIC))], MAGIC, MAGIC + MAGIC))


#: kind -> mutation of a seed file's bytes.
BYTE_MUTATORS: dict[str, Callable[[random.Random, bytes], bytes]] = {
    "random_bytes": _random_bytes,
    "bit_flip": _bit_flip,
    "delete": _delete,
    "truncate": _truncate,
    "insert": _insert,
    "duplicate_span": _duplicate_span,
    "zero_span": _zero_span,
    "splice": _splice,
    "empty": _empty,
}

# =========================================================================== structure level

_METADATA_VALUES: dict[str, tuple[str, ...]] = {
    "schema_version": ("drarl.case/2", "drarl.case/0", "", "drarl.case/1 "),
    "dt": ("0", "-0.1", "0.2", "nan", "inf", "1e400", "abc", "", "0x10"),
    "disengagement_time": ("-1", "nan", "1e400", "1e9", "", "twelve"),
    "ego_route": ("[", "{}", "[]", "[1, 2]", "null", '"W2C"', '[""]', "[" * 5000, "[[" * 3 + "]]" * 3),
    "net": ("", "no_such_net", "../../etc/passwd", "intersection/../two_lane_road"),
    "net_sha256": ("0" * 64, "z" * 64, "", "A" * 64, "0" * 63),
    "case_id": ("", "../../x", "a/b", "*", "$*", "case with spaces"),
    "vehicle_id": ("", "../fleet", "v/1", "**"),
    "source": ("", "\x00"),
    "created_at": ("", "yesterday", "2025-13-45T99:99:99+00:00", "2025-03-01T12:00:00"),
}
#: A value that is wrong for any metadata key.
_ANY_METADATA_VALUES = ("", "\x00", "null", "x" * 10_000, "\u202e\u00e9" * 50)
_SCHEMA_NAMES = ("drarl.EgoState", "drarl.ObjectList", "drarl.Disengagement", "", "foxglove.Log", "x" * 1000)
_OBJECT_FIELDS = ("id", "kind", "x", "y", "yaw", "vx", "vy", "length", "width")
_SIZE_FIELDS = ("length", "width")


def _copy(raw: RawCase) -> RawCase:
    """A copy that shares the message payloads: mutators replace what they change."""
    return RawCase(
        metadata=None if raw.metadata is None else dict(raw.metadata),
        messages={topic: list(messages) for topic, messages in raw.messages.items()},
        schema_names=dict(raw.schema_names),
    )


def _take(raw: RawCase, topic: str, k: int) -> Any:
    """Message ``k`` of ``topic`` as a private copy, put back in place: safe to change."""
    ns, payload = raw.messages[topic][k]
    payload = copy.deepcopy(payload)
    raw.messages[topic][k] = (ns, payload)
    return payload


def _frame_index(rng: random.Random, raw: RawCase, topic: str) -> int:
    return rng.randrange(len(raw.messages[topic]))


def _field_target(
    rng: random.Random, raw: RawCase, fields: tuple[str, ...] | None = None
) -> tuple[dict, str]:
    """A JSON object of some message and one of its field names (from ``fields`` if given)."""
    while True:
        where = rng.choice((TOPIC_EGO, TOPIC_OBJECTS, TOPIC_OBJECTS, TOPIC_DISENGAGEMENT))
        body = _take(raw, where, _frame_index(rng, raw, where))
        if where == TOPIC_OBJECTS and body["objects"] and rng.random() < 0.85:
            target = rng.choice(body["objects"])
            names = _OBJECT_FIELDS
        else:
            target = body
            names = tuple(body)
        names = tuple(n for n in names if fields is None or n in fields)
        if names:
            return target, rng.choice(names)


def _set_field(values: tuple[Any, ...], fields: tuple[str, ...] | None = None) -> Callable:
    def mutate(rng: random.Random, raw: RawCase) -> None:
        target, name = _field_target(rng, raw, fields)
        target[name] = rng.choice(values)

    return mutate


def _field_missing(rng: random.Random, raw: RawCase) -> None:
    target, name = _field_target(rng, raw)
    del target[name]


def _metadata_wrong(rng: random.Random, raw: RawCase) -> None:
    assert raw.metadata is not None
    key = rng.choice(tuple(raw.metadata))
    values = _METADATA_VALUES.get(key, ()) + _ANY_METADATA_VALUES
    raw.metadata[key] = rng.choice(values)


def _metadata_missing(rng: random.Random, raw: RawCase) -> None:
    assert raw.metadata is not None
    if rng.random() < 0.2:
        raw.metadata = None
    else:
        del raw.metadata[rng.choice(tuple(raw.metadata))]


def _schema_name(rng: random.Random, raw: RawCase) -> None:
    topic = rng.choice(tuple(raw.messages))
    if rng.random() < 0.25:  # a renamed topic: the channel is missing, another one is unknown
        raw.messages[f"{topic}_v2"] = raw.messages.pop(topic)
        raw.schema_names[f"{topic}_v2"] = raw.schema_names.pop(topic)
    else:
        raw.schema_names[topic] = rng.choice([n for n in _SCHEMA_NAMES if n != raw.schema_names[topic]])


def _duplicate_id(rng: random.Random, raw: RawCase) -> None:
    frames = [k for k, (_, body) in enumerate(raw.messages[TOPIC_OBJECTS]) if body["objects"]]
    body = _take(raw, TOPIC_OBJECTS, rng.choice(frames))
    twin = dict(rng.choice(body["objects"]))
    if rng.random() < 0.5:
        twin["kind"] = "pedestrian" if twin["kind"] != "pedestrian" else "vehicle"
    body["objects"].insert(rng.randint(0, len(body["objects"])), twin)


def _frames_reordered(rng: random.Random, raw: RawCase) -> None:
    topics = rng.choice(((TOPIC_EGO,), (TOPIC_OBJECTS,), (TOPIC_EGO, TOPIC_OBJECTS)))
    n = len(raw.messages[TOPIC_EGO])
    a = rng.randrange(n)
    b = min(n - 1, a + 1) if rng.random() < 0.5 else rng.randrange(n)
    if a == b:
        b = (a + 1) % n
    for topic in topics:
        messages = raw.messages[topic]
        if rng.random() < 0.2:
            rng.shuffle(messages)
        else:
            messages[a], messages[b] = messages[b], messages[a]


def _object_extra_frames(rng: random.Random, raw: RawCase) -> None:
    """Objects listed in frames the log does not have (after its end, or in between)."""
    messages = raw.messages[TOPIC_OBJECTS]
    last = messages[-1][1]
    dt = float(last["t"]) - float(messages[-2][1]["t"])
    if rng.random() < 0.7:
        for j in range(1, rng.randint(1, 5) + 1):
            t = float(last["t"]) + j * dt
            messages.append((round(t * 1e9), {"t": t, "objects": copy.deepcopy(last["objects"])}))
    else:
        k = rng.randrange(len(messages) - 1)
        body = messages[k][1]
        t = float(body["t"]) + dt / 2
        messages.insert(k + 1, (round(t * 1e9), {"t": t, "objects": copy.deepcopy(body["objects"])}))


def _long_case_id(rng: random.Random, raw: RawCase) -> None:
    assert raw.metadata is not None
    key = "case_id" if rng.random() < 0.75 else "vehicle_id"
    raw.metadata[key] = rng.choice("cv/.") * LONG_ID_CHARS if rng.random() < 0.25 else "c" * LONG_ID_CHARS


def _unknown_kind(rng: random.Random, raw: RawCase) -> None:
    frames = [k for k, (_, body) in enumerate(raw.messages[TOPIC_OBJECTS]) if body["objects"]]
    body = _take(raw, TOPIC_OBJECTS, rng.choice(frames))
    rng.choice(body["objects"])["kind"] = rng.choice(("truck", "", "VEHICLE", "vehicle ", 7, None, ["car"]))


def _disengagement(rng: random.Random, raw: RawCase) -> None:
    messages = raw.messages[TOPIC_DISENGAGEMENT]
    choice = rng.randrange(4)
    if choice == 0:
        messages.clear()
    elif choice == 1:
        messages.append(messages[0])
    else:
        t_end = float(raw.messages[TOPIC_EGO][-1][1]["t"])
        d = rng.choice((-1.0, 0.0, t_end + 10.0, 1e9)) if choice == 2 else float(messages[0][1]["t"]) + 0.05
        messages[0] = (max(0, round(d * 1e9)), {"t": d})  # a log time must fit in 64 bits
        if rng.random() < 0.5 and raw.metadata is not None:
            raw.metadata["disengagement_time"] = repr(d)


def _json_bytes(rng: random.Random, raw: RawCase) -> None:
    """The JSON text of one message damaged at the byte level (then framed with valid CRCs)."""
    topic = rng.choice((TOPIC_EGO, TOPIC_OBJECTS, TOPIC_OBJECTS, TOPIC_DISENGAGEMENT))
    k = _frame_index(rng, raw, topic)
    ns, payload = raw.messages[topic][k]
    text = json.dumps(payload).encode()
    how = rng.randrange(6)
    if how == 4:  # deep nesting: the JSON parser's recursion limit
        text = b'{"t": ' + b"[" * rng.choice((1000, 100_000)) + b"]"
    elif how == 5:
        text = rng.choice((b"", b"null", b"[]", b'"frame"', b"1e999", b"\xff\xfe\x00"))
    else:
        mutate = (_bit_flip, _delete, _insert, _truncate)[how]
        text = mutate(rng, text)
    raw.messages[topic][k] = (ns, text)


#: kind -> in-place mutation of a decoded seed (a :func:`_copy`); re-encoded with valid CRCs.
STRUCTURE_MUTATORS: dict[str, Callable[[random.Random, RawCase], None]] = {
    "metadata_wrong": _metadata_wrong,
    "metadata_missing": _metadata_missing,
    "schema_name": _schema_name,
    "field_nan": _set_field((math.nan, math.inf, -math.inf)),
    "field_string": _set_field(("1.5", "", "NaN", "x" * 5000)),
    "field_huge": _set_field((1e308, -1e308, 10**400, -(10**400), 2**63)),
    "field_negative_size": _set_field((-1.0, -1e-9, 0.0, -1e300, -(10**30)), _SIZE_FIELDS),
    "field_null": _set_field((None,)),
    "field_missing": _field_missing,
    "field_wrong_type": _set_field((True, [], {}, [1.0, 2.0], {"value": 1.0})),
    "duplicate_id": _duplicate_id,
    "frames_reordered": _frames_reordered,
    "object_extra_frames": _object_extra_frames,
    "long_case_id": _long_case_id,
    "unknown_kind": _unknown_kind,
    "disengagement": _disengagement,
    "json_bytes": _json_bytes,
}
BYTE_KINDS = tuple(BYTE_MUTATORS)
STRUCTURE_KINDS = tuple(STRUCTURE_MUTATORS)
KINDS = BYTE_KINDS + STRUCTURE_KINDS
#: Chunk compressions of the re-encoded structure-level inputs, with their weights.
_COMPRESSIONS = ((CompressionType.ZSTD, 8), (CompressionType.LZ4, 1), (CompressionType.NONE, 1))


@cache
def _seed_json() -> dict[int, bytes]:
    """``id(payload) -> JSON bytes`` of every seed message, as :func:`badcases.raw_mcap_bytes`
    would write it: a copy that still holds the seed's payload objects reuses them."""
    return {
        id(payload): json.dumps(payload).encode()
        for raw in seed_raws()
        for messages in raw.messages.values()
        for _, payload in messages
    }


def encode(raw: RawCase, rng: random.Random | None = None) -> bytes:
    """``raw`` as MCAP bytes with chunk CRCs and the data-section CRC (ZSTD, or with ``rng``
    mostly ZSTD and sometimes LZ4 or uncompressed chunks).

    Payloads still shared with a seed (see :func:`_copy`) are not serialised again.
    """
    known = _seed_json()
    messages = {
        topic: [(ns, known.get(id(payload), payload)) for ns, payload in items]
        for topic, items in raw.messages.items()
    }
    compression = CompressionType.ZSTD
    if rng is not None:
        kinds, weights = zip(*_COMPRESSIONS, strict=True)
        compression = rng.choices(kinds, weights)[0]
    framed = RawCase(metadata=raw.metadata, messages=messages, schema_names=raw.schema_names)
    return raw_mcap_bytes(framed, compression=compression, data_crcs=True)


def _draw(seed: int, index: int) -> tuple[random.Random, int]:
    """The random stream of input ``index`` and the seed file it mutates (its first draw)."""
    rng = random.Random(seed * 1_000_003 + index)
    return rng, rng.randrange(len(SEED_FILES))


def seed_of(seed: int, index: int) -> int:
    """Which seed file (its place in :data:`SEED_FILES`) input ``index`` of stream ``seed`` mutates."""
    return _draw(seed, index)[1]


def seed_ids(which: int) -> tuple[str, str]:
    """``(vehicle_id, case_id)`` of seed file ``which``."""
    metadata = seed_raws()[which].metadata
    assert metadata is not None
    return metadata["vehicle_id"], metadata["case_id"]


def mutation(seed: int, index: int) -> tuple[str, bytes]:
    """Input ``index`` of stream ``seed``: ``(kind, data)``, the same on every call."""
    rng, which = _draw(seed, index)
    kind = KINDS[index % len(KINDS)]
    if kind in BYTE_MUTATORS:  # half of them on the seed in drarl.case/2 (its own stream of draws)
        v2 = random.Random(seed * 7_919 + index).random() < 0.5
        return kind, BYTE_MUTATORS[kind](rng, (seed_bytes_v2() if v2 else seed_bytes())[which])
    raw = _copy(seed_raws()[which])
    STRUCTURE_MUTATORS[kind](rng, raw)
    return kind, encode(raw, rng)


def mutations(seed: int, n: int) -> Iterator[tuple[str, bytes]]:
    """The first ``n`` inputs of stream ``seed`` (see :func:`mutation`)."""
    for index in range(n):
        yield mutation(seed, index)


def valid_variant(which: int, case_id: str, vehicle_id: str | None = None) -> bytes:
    """Seed file ``which`` (a valid case) re-encoded under a new case id (and vehicle id)."""
    raw = _copy(seed_raws()[which])
    assert raw.metadata is not None
    raw.metadata["case_id"] = case_id
    if vehicle_id is not None:
        raw.metadata["vehicle_id"] = vehicle_id
    return encode(raw)


# ===================================================================================== runner


def write_bombs(folder: Path) -> list[str] | None:
    """Write every entry of ``tests/bombs.py``'s ``BOMBS`` to ``folder/<name>.mcap``.

    ``BOMBS`` maps a name to a zero-argument builder returning bytes, or to ``(builder,
    expected error)``. Some builders need far more memory than reading their output does (a
    million-object frame is built as 100 MB of JSON), so they run here, outside the process
    whose peak RSS is measured.

    Returns:
        The names written, or None when ``tests/bombs.py`` does not exist.
    """
    try:
        import bombs
    except ModuleNotFoundError as exc:
        if exc.name != "bombs":
            raise
        return None
    folder.mkdir(parents=True, exist_ok=True)
    for name, entry in bombs.BOMBS.items():
        build = entry[0] if isinstance(entry, tuple) else entry
        (folder / f"{name}.mcap").write_bytes(build())
    return sorted(bombs.BOMBS)


def _peak_rss_kib() -> int:
    """This process's peak RSS [KiB]: ``VmHWM`` where Linux has it, else ``ru_maxrss``.

    ``ru_maxrss`` alone would not do: Linux carries the parent's RSS at ``exec`` over into the
    child's, so a child of a big test process would report the parent's size.
    """
    with contextlib.suppress(OSError):  # no /proc (not Linux): fall back to rusage below
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _reset_peak_rss() -> bool:
    """Reset this process's peak RSS (Linux ``clear_refs``), so the next peak is one input's."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


def label_of(error: CaseFormatError) -> str:
    """The short label a reader error starts with (``"crc mismatch"``, ``"bad message"``...)."""
    return str(error).split(":", 1)[0]


def run(seed: int, n: int, *, bombs_dir: Path | None = None) -> dict[str, Any]:
    """Read every input with :func:`~drarl_sumo.mcap_io.case_from_bytes`; the summary.

    Each input's index and kind go to stderr before it is read, so the last line there names
    an input that hangs or kills the process.

    Returns:
        ``inputs``; ``outcomes`` kind -> {``valid``, ``error``, ``failure``: count};
        ``labels`` kind -> {error label: count}; ``failures`` (index, kind, exception,
        traceback tail) of every input that raised anything but ``CaseFormatError``;
        ``slowest`` input; ``seconds``; ``bombs`` (the names read); ``peak_rss_kib`` of this
        process; ``largest``: the 5 inputs with the highest peak RSS while they were read (the
        peak is reset before each input where Linux allows it; else empty).
    """
    from drarl_sumo.mcap_io import case_from_bytes

    def inputs() -> Iterator[tuple[str, str, Callable[[], bytes]]]:
        for index in range(n):
            yield str(index), KINDS[index % len(KINDS)], lambda index=index: mutation(seed, index)[1]
        for path in bombs:
            yield f"bomb:{path.stem}", f"bomb:{path.stem}", path.read_bytes

    bombs = [] if bombs_dir is None else sorted(Path(bombs_dir).glob("*.mcap"))
    seed_raws()  # decoded once up front: not part of any input's time
    outcomes: dict[str, Counter] = defaultdict(Counter)
    labels: dict[str, Counter] = defaultdict(Counter)
    failures: list[dict[str, str]] = []
    slowest = {"index": None, "kind": None, "seconds": 0.0}
    peak_kib = _peak_rss_kib()
    peaks: list[tuple[int, str, str]] = []  # (peak RSS [KiB], index, kind) of each input
    start = time.perf_counter()
    for index, kind, build in inputs():
        print(f"{index} {kind}", file=sys.stderr, flush=True)
        data = build()
        per_input = _reset_peak_rss()
        t0 = time.perf_counter()
        try:
            case_from_bytes(data)
        except CaseFormatError as exc:
            outcomes[kind]["error"] += 1
            labels[kind][label_of(exc)] += 1
        except Exception as exc:
            outcomes[kind]["failure"] += 1
            failures.append(
                {
                    "index": index,
                    "kind": kind,
                    "exception": f"{type(exc).__name__}: {str(exc)[:300]}",
                    "traceback": "".join(traceback.format_exception(exc)[-3:])[-1500:],
                }
            )
        else:
            outcomes[kind]["valid"] += 1
        seconds = time.perf_counter() - t0
        if seconds > slowest["seconds"]:
            slowest = {"index": index, "kind": kind, "seconds": round(seconds, 4)}
        if per_input:
            peaks.append((_peak_rss_kib(), index, kind))
        peak_kib = max(peak_kib, _peak_rss_kib())
        del data
    peaks.sort(reverse=True)
    return {
        "seed": seed,
        "inputs": sum(sum(c.values()) for c in outcomes.values()),
        "outcomes": {k: dict(v) for k, v in outcomes.items()},
        "labels": {k: dict(v) for k, v in labels.items()},
        "failures": failures,
        "slowest": slowest,
        "seconds": round(time.perf_counter() - start, 3),
        "bombs": [path.stem for path in bombs],
        "peak_rss_kib": peak_kib,
        "largest": [{"index": i, "kind": k, "peak_rss_kib": kib} for kib, i, k in peaks[:5]],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=20251, help="stream of inputs")
    p.add_argument("--n", type=int, default=300, help="inputs read (plus the bombs)")
    p.add_argument("--bombs", type=Path, help="also read every *.mcap of this folder once (write_bombs)")
    p.add_argument("--write-bombs", type=Path, help="only write tests/bombs.py's bombs to this folder")
    args = p.parse_args(argv)
    if args.write_bombs is not None:
        print(json.dumps({"bombs": write_bombs(args.write_bombs)}))
        return 0
    print(json.dumps(run(args.seed, args.n, bombs_dir=args.bombs)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
