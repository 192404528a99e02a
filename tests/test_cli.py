"""The ``drarl`` command: exit codes, one-line errors, and the record -> replay path end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from badcases import BAD_CASES, make_case

from drarl_sumo.cases import CaseLimits
from drarl_sumo.cli import main
from drarl_sumo.mcap_io import write_case
from drarl_sumo.nets import get_net


def _drarl(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """Run the real command in a fresh process (libsumo wants one simulation per process)."""
    return subprocess.run(
        [sys.executable, "-m", "drarl_sumo.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
        check=False,
    )


def _limit_args(limits: CaseLimits | None) -> list[str]:
    if limits is None:
        return []
    return [
        "--max-objects",
        str(limits.max_objects),
        "--max-frames",
        str(limits.max_frames),
        "--max-bytes",
        str(limits.max_bytes),
        *([] if limits.require_crcs else ["--allow-no-crc"]),
    ]


@pytest.mark.parametrize("name", sorted(BAD_CASES))
def test_validate_rejects_each_bad_case_with_one_line(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = BAD_CASES[name]
    path = bad.build(tmp_path)
    code = main(["case", "validate", str(path), *_limit_args(bad.limits)])
    out, err = capsys.readouterr()
    assert code == 2, (name, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, lines
    assert bad.expect in lines[0].lower(), (bad.expect, lines[0])
    assert "Traceback" not in err
    assert out == ""


def test_validate_accepts_a_good_case(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    case = make_case(net="intersection", net_sha256=get_net("intersection").sha256)
    path = write_case(case, tmp_path / "good.mcap")
    assert main(["case", "validate", str(path)]) == 0
    out, err = capsys.readouterr()
    assert "valid" in out
    assert err == ""


def test_show_json_is_one_object(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    case = make_case(net="intersection", net_sha256=get_net("intersection").sha256)
    path = write_case(case, tmp_path / "good.mcap")
    assert main(["case", "show", str(path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["case_id"] == case.case_id
    assert summary["frames"] == case.num_frames
    assert summary["objects"] == case.objects.num_objects


@pytest.mark.parametrize(
    ("argv", "expect"),
    [
        ([], "required"),
        (["frobnicate"], "invalid choice"),
        (["case", "validate", "/no/such/file.mcap"], "no such file"),
        (["case", "validate"], "required"),
        (["record", "--net", "nowhere", "--out", "x.mcap"], "invalid choice"),
        (["record", "--net", "intersection", "--seconds", "-3", "--out", "x.mcap"], "seconds"),
        (["record", "--net", "intersection", "--seed", "abc", "--out", "x.mcap"], "integer"),
        (["case", "validate", __file__, "--max-objects", "0"], "positive integer"),
        (["sim", "replay", "/no/such.mcap"], "no such file"),
        (["nets", "build", "nowhere"], "unknown net"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(
    argv: list[str], expect: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, lines
    assert expect in lines[0].lower()
    assert "usage:" not in err


def test_directory_instead_of_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["case", "validate", str(tmp_path)]) == 2
    assert "not a file" in capsys.readouterr().err


def test_release_argument_is_checked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    case = make_case(net="intersection", net_sha256=get_net("intersection").sha256)
    path = write_case(case, tmp_path / "good.mcap")
    assert main(["sim", "replay", str(path), "--release", "nobody@3"]) == 2
    assert "not in case" in capsys.readouterr().err
    assert main(["sim", "replay", str(path), "--release", "garbage"]) == 2
    assert "ID@FRAME" in capsys.readouterr().err


@pytest.mark.parametrize("net", ["intersection", "two_lane_road"])
def test_record_validate_plot_replay_end_to_end(net: str, tmp_path: Path) -> None:
    case_file = tmp_path / f"{net}.mcap"
    rec = _drarl("record", "--net", net, "--seconds", "12", "--seed", "3", "--out", str(case_file), "--quiet")
    assert rec.returncode == 0, rec.stderr
    assert case_file.is_file()
    val = _drarl("case", "validate", str(case_file))
    assert val.returncode == 0, val.stderr
    summary = json.loads(_drarl("case", "show", str(case_file), "--json").stdout)
    assert summary["net"] == net
    assert summary["frames"] == 120
    assert summary["objects"] >= 20
    png = tmp_path / f"{net}.png"
    plot = _drarl("case", "plot", str(case_file), "-o", str(png))
    assert plot.returncode == 0, plot.stderr
    assert png.stat().st_size > 20_000
    rep = _drarl("sim", "replay", str(case_file), "--json")
    assert rep.returncode == 0, rep.stderr
    result = json.loads(rep.stdout)
    assert result["frames"] == 120
    assert result["objects"] == summary["objects"]
    assert result["max_position_error_m"] < 0.05
    assert result["teleports"] == []


def test_console_script_runs() -> None:
    exe = Path(sys.executable).with_name("drarl")
    res = subprocess.run([str(exe), "nets", "list"], capture_output=True, text=True, check=False, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "intersection" in res.stdout
    assert "two_lane_road" in res.stdout
