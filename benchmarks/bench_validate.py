"""Validation alone: ``case_from_bytes`` of the 1 MB case of ``bench_service.py``, and its floor.

Rows (medians of ``--repeat`` runs, every variant run once per round, round after round, so a
busy machine slows them alike), the ratio against ``before`` (else the field-by-field path):

* ``v1 1 MB``, the ``drarl.case/1`` case of ``bench_service.py`` (37 539 object states):
  ``fast path`` (``case_from_bytes`` as the service runs it); ``field-by-field path`` (the
  fast decoder off: the reader that words errors); ``before`` (with ``--before FILE``:
  ``case_from_bytes`` of another ``mcap_io.py``, e.g. the code before issue 16, ``git show
  dc180ab:drarl_sumo/mcap_io.py > /tmp/mcap_io_before.py``); and the floor of any JSON reader of
  drarl.case/1: ``zstd + CRC`` (the chunks decompressed and checked, nothing decoded) and
  ``msgspec decode only`` (every /objects and /ego message decoded into the fast path's structs,
  nothing copied or checked);
* ``v2 same case``: that case written as ``drarl.case/2`` (the same states, fewer bytes);
* ``v2 1 MB``: the bench's 1 MB case in ``drarl.case/2`` (more states in the same bytes).

    python benchmarks/bench_validate.py [--before /tmp/mcap_io_before.py] [--repeat 15]
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
import zlib
from collections.abc import Callable
from pathlib import Path

from drarl_sumo.cases import CASE_V1

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _load(path: Path):
    spec = importlib.util.spec_from_file_location("drarl_sumo._mcap_io_before", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    # code from before drarl.case/2 compares with the version it imported, now the new one
    module.SCHEMA_VERSION = CASE_V1
    return module


def _floors(data: bytes) -> dict[str, Callable[[], object]]:
    from mcap.opcode import Opcode

    from drarl_sumo import mcap_io

    body = memoryview(data)[len(mcap_io.MAGIC) : len(data) - len(mcap_io.MAGIC)]
    chunks = [mcap_io._chunk_of(r) for op, r, _ in mcap_io._records(body, "") if op == Opcode.CHUNK]
    limit = mcap_io.DEFAULT_LIMITS.max_chunk_bytes
    plain = [mcap_io._zstd_exact(c.data, c.uncompressed_size, limit) for c in chunks]
    messages = [
        mcap_io._message_of(r)
        for buf in plain
        for op, r, _ in mcap_io._records(buf, "")
        if op == Opcode.MESSAGE
    ]
    topics: dict[int, str] = {}
    for buf in plain:
        for op, r, _ in mcap_io._records(buf, ""):
            if op == Opcode.CHANNEL:
                channel = mcap_io._read_record(mcap_io.Channel, r, "")
                topics[channel.id] = channel.topic
    objects = [m.data for m in messages if topics.get(m.channel_id) == mcap_io.TOPIC_OBJECTS]
    ego = [m.data for m in messages if topics.get(m.channel_id) == mcap_io.TOPIC_EGO]

    def zstd_crc() -> None:
        for c in chunks:
            zlib.crc32(mcap_io._zstd_exact(c.data, c.uncompressed_size, limit))

    def decode_only() -> None:
        for m in objects:
            mcap_io._FAST_DECODER.decode(m)
        for m in ego:
            mcap_io._FAST_EGO_DECODER.decode(m)

    return {"zstd + CRC": zstd_crc, "msgspec decode only": decode_only}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--before", type=Path, help="another mcap_io.py to time beside this one")
    p.add_argument("--repeat", type=int, default=15)
    args = p.parse_args()

    from bench_service import _samples, big_case

    from drarl_sumo import mcap_io
    from drarl_sumo.cases import CASE_V1, CASE_V2

    case = big_case(_samples()[0], version=CASE_V1)
    data = mcap_io.case_to_bytes(case, version=CASE_V1)
    same_v2 = mcap_io.case_to_bytes(case, version=CASE_V2)
    case_v2 = big_case(_samples()[0], version=CASE_V2)
    mb_v2 = mcap_io.case_to_bytes(case_v2, version=CASE_V2)

    def slow() -> None:
        found = mcap_io._Scan(mcap_io.DEFAULT_LIMITS).run(data, crc_checked=False)
        assert found.objects.rows

    variants: dict[str, Callable[[], object]] = {
        "v1 1 MB: fast path": lambda: mcap_io.case_from_bytes(data),
        "v1 1 MB: field-by-field path (scan only)": slow,
    }
    if args.before:
        before = _load(args.before)
        variants["v1 1 MB: before"] = lambda: before.case_from_bytes(data)
    variants.update({f"v1 1 MB: {name}": fn for name, fn in _floors(data).items()})
    variants["v2 same case"] = lambda: mcap_io.case_from_bytes(same_v2)
    variants["v2 1 MB"] = lambda: mcap_io.case_from_bytes(mb_v2)
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.repeat):
        for name, fn in variants.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    med = {name: statistics.median(ts) * 1e3 for name, ts in times.items()}
    print(f"v1 1 MB: {len(data)} bytes, {int(case.objects.valid.sum())} object states")
    states_v2 = int(case_v2.objects.valid.sum())
    print(f"v2 same case: {len(same_v2)} bytes; v2 1 MB: {len(mb_v2)} bytes, {states_v2} states")
    ref = med.get("v1 1 MB: before", med["v1 1 MB: field-by-field path (scan only)"])
    for name, ms in med.items():
        print(f"{name:44s} {ms:8.1f} ms   {ref / ms:5.1f}x")
    floor = med["v1 1 MB: zstd + CRC"] + med["v1 1 MB: msgspec decode only"]
    print(f"{'v1 1 MB: floor (zstd + CRC + decode)':44s} {floor:8.1f} ms   {ref / floor:5.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
