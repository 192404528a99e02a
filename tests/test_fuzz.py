"""Fuzzing the case reader: 300 mutated real case files each give a Case or a CaseFormatError.

The inputs come from :mod:`fuzzcases` (seeded and deterministic: input ``i`` of stream
``SEED`` is ``fuzzcases.mutation(SEED, i)``), and with them every decompression bomb of
``tests/bombs.py`` when that module exists. They are read in a subprocess, so that its peak RSS
measures the reader (and the interpreter) and nothing the test session has loaded.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import fuzzcases

SEED = 20251
N_INPUTS = 300
#: Peak RSS of the whole reading process (interpreter, numpy, mcap, the decoded seeds) [KiB].
MAX_RSS_KIB = 300 * 1024
#: Longest any single input may take to read [s] (the seeds take ~0.05 s; shared CPU).
MAX_SECONDS_PER_INPUT = 10.0
RUN_TIMEOUT_S = 180.0


def _run(bombs_dir: Path | None) -> dict:
    script = Path(fuzzcases.__file__)
    cmd = [sys.executable, str(script), "--seed", str(SEED), "--n", str(N_INPUTS)]
    if bombs_dir is not None:
        cmd += ["--bombs", str(bombs_dir)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=RUN_TIMEOUT_S, check=False)
    except subprocess.TimeoutExpired as exc:
        err = exc.stderr.decode(errors="replace") if isinstance(exc.stderr, bytes) else exc.stderr or ""
        last = err.strip().splitlines()[-1:] or ["(none)"]
        raise AssertionError(
            f"the fuzz run took over {RUN_TIMEOUT_S} s; last input started: {last[0]}"
        ) from None
    if proc.returncode != 0:
        last = proc.stderr.strip().splitlines()
        started = [line for line in last if line.split(" ")[0].isdigit() or line.startswith("bomb:")]
        raise AssertionError(
            f"the fuzz run died with status {proc.returncode} during input {started[-1:] or '(none)'}:\n"
            + "\n".join(last[-15:])
        )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_every_mutated_case_reads_or_raises_case_format_error_in_bounded_memory(tmp_path: Path) -> None:
    # the bombs are built here: some builders need more memory than the reader may use
    written = fuzzcases.write_bombs(tmp_path / "bombs")
    summary = _run(None if written is None else tmp_path / "bombs")
    failures = summary["failures"]
    assert not failures, (
        f"{len(failures)} input(s) raised something other than CaseFormatError "
        f"(rebuild one with fuzzcases.mutation({SEED}, index)):\n"
        + "\n".join(f"  #{f['index']} {f['kind']}: {f['exception']}\n{f['traceback']}" for f in failures[:5])
    )
    bombs = summary["bombs"]
    assert bombs == (written or [])
    assert summary["inputs"] == N_INPUTS + len(bombs)
    assert summary["peak_rss_kib"] <= MAX_RSS_KIB, f"peak RSS {summary['peak_rss_kib']} KiB"
    slowest = summary["slowest"]
    assert slowest["seconds"] <= MAX_SECONDS_PER_INPUT, f"slowest input: {slowest}"

    outcomes, labels = summary["outcomes"], summary["labels"]
    assert set(fuzzcases.KINDS) <= set(outcomes), sorted(set(fuzzcases.KINDS) - set(outcomes))
    for name in bombs:  # each bomb read once, and refused
        assert outcomes[f"bomb:{name}"] == {"error": 1}, (name, outcomes[f"bomb:{name}"])
    # damaged bytes are caught by the envelope and CRC checks...
    byte_labels = {label for kind in fuzzcases.BYTE_KINDS for label in labels.get(kind, {})}
    assert {"crc mismatch", "truncated MCAP", "empty"} <= byte_labels, byte_labels
    # ...while structure-level damage comes with valid CRCs: it must reach the parser
    for kind in fuzzcases.STRUCTURE_KINDS:
        assert "crc mismatch" not in labels.get(kind, {}), (kind, labels.get(kind))
    parsed_errors = sum(sum(labels.get(kind, {}).values()) for kind in fuzzcases.STRUCTURE_KINDS)
    structure_inputs = sum(sum(outcomes[kind].values()) for kind in fuzzcases.STRUCTURE_KINDS)
    assert parsed_errors >= 0.7 * structure_inputs, (parsed_errors, structure_inputs)
    distinct = {label for kind in fuzzcases.STRUCTURE_KINDS for label in labels.get(kind, {})}
    assert len(distinct) >= 10, distinct  # many different checks were reached, not one
