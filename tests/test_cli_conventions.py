"""The ``drarl`` command's conventions (issue 16, item 5): --version, --json, one error prefix,
paths checked before any work, errors on stderr, progress bars only on a terminal."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from badcases import make_case

import drarl_sumo
from drarl_sumo.cli import main
from drarl_sumo.durable import write_bytes_atomic
from drarl_sumo.mcap_io import write_case
from drarl_sumo.nets import get_net, known_nets
from drarl_sumo.progress import bar_disable


def _good_case(tmp_path: Path) -> Path:
    case = make_case(net="intersection", net_sha256=get_net("intersection").sha256)
    return write_case(case, tmp_path / "good.mcap")


def _one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("drarl: error: "), lines[0]
    assert "error: drarl" not in lines[0], lines[0]  # one prefix, not `drarl: error: drarl case ...`
    return lines[0]


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"drarl {drarl_sumo.__version__}"


def test_a_usage_error_has_one_prefix_and_names_the_subcommand(capsys):
    assert main(["case", "show", "/no/such.mcap"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "no such file: /no/such.mcap" in line
    assert "`drarl case show --help`" in line


def test_case_validate_json(tmp_path, capsys):
    good = _good_case(tmp_path)
    assert main(["case", "validate", str(good), "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["valid"] is True
    assert row["file"] == str(good)
    assert row["net"] == "intersection"
    assert row["frames"] > 0
    assert row["objects"] > 0
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"junk")
    assert main(["case", "validate", str(bad), "--json"]) == 2
    out, err = capsys.readouterr()
    row = json.loads(out)
    assert row == {"file": str(bad), "valid": False, "error": row["error"]}
    assert "not an MCAP" in row["error"]
    assert err == ""


def test_nets_list_json(capsys):
    assert main(["nets", "list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == list(known_nets())
    for row in rows:
        assert row["sha256"] == get_net(row["name"]).sha256
        assert row["ego_routes"]
        assert all(isinstance(v, list) for v in row["ego_routes"].values())


def test_record_checks_its_output_path_before_simulating(tmp_path, capsys, monkeypatch):
    from drarl_sumo.sim import record

    def must_not_run(*args, **kwargs):
        raise AssertionError("simulated before the output path was checked")

    monkeypatch.setattr(record, "record_random_traffic", must_not_run)
    target = tmp_path / "nodir" / "x.mcap"
    assert main(["record", "--net", "intersection", "--out", str(target)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert str(target) in line
    assert "no such folder" in line
    assert main(["record", "--net", "intersection", "--out", str(tmp_path)]) == 2  # a folder
    assert "is a folder" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv",
    [
        ["case", "plot", "CASE", "-o", "{tmp}/nodir/p.png"],
        ["gallery", "{tmp}", "-o", "{tmp}/nodir/g.png"],
        ["generate", "casual", "--out", "{tmp}/afile/sub"],
        ["history", "--policy", "original", "--net", "intersection", "--out", "{tmp}/afile"],
        ["predictor", "calibrate", "{tmp}", "--fit", "{tmp}/nodir/c.json"],
        ["eval-reasoning", "{tmp}", "--out", "{tmp}/nodir/r.json"],
    ],
)
def test_output_paths_are_checked_before_any_work(argv, tmp_path, capsys):
    (tmp_path / "afile").write_text("a file, not a folder")
    case = _good_case(tmp_path)
    argv = [a.replace("{tmp}", str(tmp_path)).replace("CASE", str(case)) for a in argv]
    assert main(argv) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert str(tmp_path) in line, line
    assert "nodir" in line or "afile" in line, line


def test_an_atomic_write_names_the_callers_path_not_its_temporary_file(tmp_path):
    target = tmp_path / "nodir" / "x.mcap"
    with pytest.raises(FileNotFoundError) as err:
        write_bytes_atomic(target, b"data")
    assert err.value.filename == str(target)
    assert ".tmp" not in str(err.value)


def test_upload_checks_its_files_before_connecting(tmp_path, capsys, monkeypatch):
    from drarl_sumo import cli_service

    def must_not_connect(args):
        raise AssertionError("connected before the files were checked")

    monkeypatch.setattr(cli_service, "_client_session", must_not_connect)
    missing = tmp_path / "missing.mcap"
    assert main(["upload", str(_good_case(tmp_path)), str(missing)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert f"no such file: {missing}" in line
    assert ".rs" not in line


def test_reason_reports_a_bad_file_on_stderr(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"junk")
    assert main(["reason", str(bad)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err.startswith(f"{bad}: error: not an MCAP")
    assert main(["reason", str(bad), "--json"]) == 2  # the JSON stream keeps its line per file
    out, err = capsys.readouterr()
    assert json.loads(out)["file"] == str(bad)
    assert "not an MCAP" in err


def test_progress_bars_only_on_a_terminal(monkeypatch):
    monkeypatch.delenv("DRARL_PROGRESS", raising=False)
    assert bar_disable(False) is True
    assert bar_disable(True) is None  # tqdm: a bar only when its stream is a terminal
    monkeypatch.setenv("DRARL_PROGRESS", "1")
    assert bar_disable(True) is False
    assert bar_disable(False) is True
    monkeypatch.setenv("DRARL_PROGRESS", "0")
    assert bar_disable(True) is True


def test_a_redirected_long_command_writes_no_bar_frames(tmp_path):
    """`drarl record` with stderr to a file: the log holds no carriage-return bar frames."""
    log = tmp_path / "log"
    with log.open("w") as stderr:
        res = subprocess.run(
            [
                sys.executable,
                "-m",
                "drarl_sumo.cli",
                "record",
                "--net",
                "intersection",
                "--seconds",
                "2",
                "--out",
                str(tmp_path / "r.mcap"),
            ],
            stdout=subprocess.PIPE,
            stderr=stderr,
            text=True,
            timeout=120,
            check=False,
        )
    assert res.returncode == 0, log.read_text()
    assert "\r" not in log.read_text()
    assert "step/s" not in log.read_text()
    assert "recorded" in res.stdout


def test_a_closed_pipe_ends_the_command_quietly():
    proc = subprocess.Popen(
        [sys.executable, "-m", "drarl_sumo.cli", "nets", "list", "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    proc.stdout.close()  # the reader is gone before the command writes (like `| head -c 0`)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode in (0, 141), err
    assert b"error" not in err
    assert b"Traceback" not in err


def test_calibration_with_a_predictor_that_has_none_is_refused(capsys):
    """Not raw scores in silence: the user asked for calibrated ones."""
    sample = next(Path("scenarios/samples/casual/cases").glob("*.mcap"))
    for command in (["reason", str(sample)], ["eval-reasoning", "scenarios/samples/casual"]):
        assert main([*command, "--predictor", "nomap", "--calibration"]) == 2
        line = _one_error_line(capsys.readouterr().err)
        assert "has no tail calibration" in line
