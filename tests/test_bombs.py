"""Decompression and parse bombs are refused within a stated memory bound (issue 12, item 1).

Each bomb of :mod:`bombs` is validated by a real ``drarl case validate`` process whose peak
resident memory is read from the kernel (``wait4``'s rusage), so the figure is the whole
process's: interpreter, imports and the validation. Before the fix the zstd bomb alone peaked
at 1 061 MB; the bound asserted here is :data:`BOMB_PEAK_MB`, and a valid case as large as the
default limits allow stays under :data:`VALID_PEAK_MB` (README, "Case format").
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import pytest
from badcases import make_case, raw_from_case, raw_mcap_bytes
from bombs import BOMBS, largest_valid_case, largest_valid_case_v2
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from drarl_sumo import mcap_io
from drarl_sumo.cases import CaseLimits, cases_equal
from drarl_sumo.errors import CaseFormatError

REPO = Path(__file__).resolve().parents[1]
#: Peak RSS of `drarl case validate` on any bomb [MB] (measured: 38-58 MB; imports alone: 36 MB).
BOMB_PEAK_MB = 100
#: Peak RSS of validating the largest valid case the default limits allow [MB] (measured: 239 for
#: drarl.case/1's, 261 for /2's; 278 before the object arrays were filled a field at a time).
VALID_PEAK_MB = 300


#: Runs `drarl case validate ARGS` and then prints the process's peak RSS (VmHWM, which starts
#: afresh at exec; rusage's ru_maxrss would carry over the forking pytest process's size).
_RUN = """
import re, sys
from drarl_sumo.cli import main
code = main(["case", "validate", *sys.argv[1:]])
status = open("/proc/self/status").read()
print(int(re.search(r"VmHWM:\\s+(\\d+) kB", status).group(1)) / 1024)
sys.exit(code)
"""


def _validate(path: Path, *args: str) -> tuple[int, str, float]:
    """``drarl case validate PATH`` in a child process: (exit status, stderr, peak RSS [MB])."""
    proc = subprocess.run(
        [sys.executable, "-c", _RUN, str(path), *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
        check=False,
    )
    return proc.returncode, proc.stderr, float(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def bomb_files(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("bombs")
    out = {}
    for name, (build, _) in BOMBS.items():
        out[name] = folder / f"{name}.mcap"
        out[name].write_bytes(build())
    return out


@pytest.mark.parametrize("name", sorted(BOMBS))
def test_each_bomb_is_refused_with_bounded_memory(name: str, bomb_files: dict[str, Path]) -> None:
    path = bomb_files[name]
    assert path.stat().st_size < 3 * 2**20  # small uploads, every one of them
    code, err, peak_mb = _validate(path)
    assert code == 2, err
    assert BOMBS[name][1] in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert peak_mb <= BOMB_PEAK_MB, f"{name}: peak {peak_mb:.0f} MB"


def test_the_largest_valid_case_stays_under_the_bound(tmp_path: Path) -> None:
    # 2.0 M object-frames (max_object_frames), 1.48 M object states in ~125 MiB of terse JSON
    # (max_decoded_bytes 128 MiB): what a hostile but valid upload can make the reader hold
    path = tmp_path / "largest.mcap"
    path.write_bytes(largest_valid_case())
    code, err, peak_mb = _validate(path)
    assert code == 0, err
    assert peak_mb <= VALID_PEAK_MB, f"peak {peak_mb:.0f} MB"


def test_the_largest_valid_columnar_case_stays_under_the_bound(tmp_path: Path) -> None:
    # drarl.case/2: 2.0 M object states (every cell of max_object_frames) in ~118 MB of columns
    path = tmp_path / "largest_v2.mcap"
    path.write_bytes(largest_valid_case_v2())
    assert mcap_io.case_metadata(path.read_bytes())["schema_version"] == "drarl.case/2"
    code, err, peak_mb = _validate(path)
    assert code == 0, err
    assert peak_mb <= VALID_PEAK_MB, f"peak {peak_mb:.0f} MB"


# ------------------------------------------------------------------- decompression, exactly


def test_a_frame_followed_by_more_bytes_is_refused() -> None:
    import zstandard

    frame = zstandard.ZstdCompressor().compress(b"x" * 1000)
    assert mcap_io._zstd_exact(frame, 1000, 2**20) == b"x" * 1000
    with pytest.raises(ValueError, match="unused data"):
        mcap_io._zstd_exact(frame + frame, 1000, 2**20)
    with pytest.raises(ValueError, match="holds 1000 bytes"):
        mcap_io._zstd_exact(frame, 999, 2**20)
    with pytest.raises(ValueError, match="not a zstd frame"):
        mcap_io._zstd_exact(b"nonsense", 1000, 2**20)


def test_an_lz4_frame_must_end_at_the_claimed_size() -> None:
    import lz4.frame

    frame = lz4.frame.compress(b"y" * 1000)
    assert mcap_io._lz4_exact(frame, 1000) == b"y" * 1000
    with pytest.raises(ValueError, match="holds more"):
        mcap_io._lz4_exact(frame, 999)
    with pytest.raises(ValueError, match="ends after 1000 bytes"):
        mcap_io._lz4_exact(frame, 1001)
    with pytest.raises(ValueError, match="follow its lz4 frame"):
        mcap_io._lz4_exact(frame + b"junk", 1000)
    with pytest.raises(ValueError, match="cut"):
        mcap_io._lz4_exact(frame[:-6], 1000)


# ------------------------------------------------------------------------------- CRC policy


def _without_chunk_crcs(compression: CompressionType) -> bytes:
    """A valid case written by mcap with the data-section CRC but no chunk CRCs."""
    raw = raw_from_case(make_case(num_frames=15))
    buffer = io.BytesIO()
    writer = Writer(buffer, compression=compression, enable_crcs=False, enable_data_crcs=True)
    writer.start(profile="drarl", library="other-writer")
    for topic, messages in raw.messages.items():
        sid = writer.register_schema(
            name=raw.schema_names[topic], encoding=SchemaEncoding.JSONSchema, data=b"{}"
        )
        cid = writer.register_channel(topic=topic, message_encoding=MessageEncoding.JSON, schema_id=sid)
        for seq, (ns, body) in enumerate(messages):
            writer.add_message(
                cid, log_time=ns, data=json.dumps(body).encode(), publish_time=ns, sequence=seq
            )
    writer.add_metadata("drarl.case", raw.metadata)
    writer.finish()
    return buffer.getvalue()


@pytest.mark.parametrize("compression", [CompressionType.LZ4, CompressionType.ZSTD])
def test_chunks_without_crc_are_refused_unless_allowed(compression: CompressionType) -> None:
    data = _without_chunk_crcs(compression)
    with pytest.raises(CaseFormatError, match="no crc: chunk 0 has no CRC"):
        mcap_io.case_from_bytes(data, check_net=False)
    back = mcap_io.case_from_bytes(data, check_net=False, limits=CaseLimits(require_crcs=False))
    assert cases_equal(back, make_case(num_frames=15))


def test_the_data_crc_requirement_applies_to_the_metadata_look_too() -> None:
    data = raw_mcap_bytes(raw_from_case(make_case()), data_crcs=False)
    with pytest.raises(CaseFormatError, match="no crc"):
        mcap_io.case_metadata(data)
    assert mcap_io.case_metadata(data, limits=CaseLimits(require_crcs=False))["case_id"] == "case-0000"
