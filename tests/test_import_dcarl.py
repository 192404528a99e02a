"""``drarl import dcarl`` (issue 16, item 3) on a synthetic DCARL folder with known objects:
the takeover, the tracks and their kinds, the synthesised net, and a replay in SUMO."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drarl_sumo.cli import main
from drarl_sumo.errors import ConfigError
from drarl_sumo.fleetlogs.dcarl import import_dcarl, read_dcarl
from drarl_sumo.mcap_io import read_case, write_case
from drarl_sumo.nets import SYNTH_NETS_ENV, get_net

T0 = 1_592_113_644.0
TAKEOVER_S = 25.0  # after T0


def _write_folder(folder: Path, seed: int = 0) -> Path:
    """An ego driving a gentle curve at 6 m/s for 30 s (20 Hz); a pedestrian walking across
    ahead, a parked car, a cyclist riding alongside; detections jittered, listed twice at times
    (as the real logs do); automode 2 until the takeover, then 0."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    t = np.arange(0.0, 30.0, 0.05)
    s = 6.0 * t
    ego = np.stack([s, 0.002 * s**2], axis=1)  # a curve: 1.8 m of drift over 180 m
    with (folder / "traffic.txt").open("w") as f:
        for tk, (x, y) in zip(t, ego, strict=True):
            f.write(f"{T0 + tk:.6f} 6.0 0.0 {x:.6f} {y:.6f} 0.0 0.0 0.0\n")
    with (folder / "automode.txt").open("w") as f:
        for tk in t:
            f.write(f"{T0 + tk:.6f} {2 if tk < TAKEOVER_S else 0}.000000\n")
    objects = {
        "pedestrian": lambda tk: (140.0, -6.0 + 1.3 * max(tk - 18.0, 0.0), 0.0, 1.3 if tk > 18.0 else 0.0),
        "static": lambda tk: (100.0, -4.0, 0.0, 0.0),
        "cyclist": lambda tk: (20.0 + 4.5 * tk, -3.0, 4.5, 0.0),
    }
    with (folder / "surrounding_obj.txt").open("w") as f:
        for tk in t[::1]:
            rows = []
            for path in objects.values():
                x, y, vx, vy = path(tk)
                rows.append((x + rng.normal(scale=0.1), y + rng.normal(scale=0.1), vx, vy))
            if rng.random() < 0.1:
                rows.append(rows[0])  # the detector lists an object twice
            for x, y, vx, vy in rows:
                f.write(f"{T0 + tk:.6f} {x:.6f} {y:.6f} {vx:.6f} {vy:.6f}\n")
    return folder


@pytest.fixture
def synth_nets(tmp_path, monkeypatch):
    folder = tmp_path / "nets"
    monkeypatch.setenv(SYNTH_NETS_ENV, str(folder))
    return folder


def test_the_log_is_read_with_its_takeover_and_duplicates_merged(tmp_path):
    log = read_dcarl(_write_folder(tmp_path / "Scenario"))
    assert log.takeover_t == pytest.approx(T0 + TAKEOVER_S)
    assert max(len(f.xy) for f in log.frames) == 3  # the doubled rows are one object


def test_a_case_with_kinds_a_synthesised_net_and_a_replay(tmp_path, synth_nets):
    folder = _write_folder(tmp_path / "Scenario")
    case = import_dcarl(folder)
    assert case.source == "import:dcarl (net synthesised)"
    assert case.net.startswith("synth-")
    assert (synth_nets / case.net / f"{case.net}.net.xml").is_file()
    assert case.disengagement_time == pytest.approx(20.0, abs=0.05)  # 20 s of log before it
    assert sorted(case.objects.kinds) == ["cyclist", "pedestrian", "static"]
    assert case.ego_route == ("E0",)
    assert case.created_at.startswith("2020-06-14")
    # the same path gives the same net: a second import finds it
    assert import_dcarl(folder).net == case.net
    out = tmp_path / "case.mcap"
    assert main(["import", "dcarl", str(folder), "--out", str(out)]) == 0
    assert read_case(out).net == case.net == get_net(case.net).name
    replay = subprocess.run(
        [sys.executable, "-m", "drarl_sumo.cli", "sim", "replay", str(out), "--json"],
        capture_output=True, text=True, timeout=300, check=False,
        env={**os.environ, SYNTH_NETS_ENV: str(synth_nets)},
    )  # fmt: skip
    assert replay.returncode == 0, replay.stderr
    result = json.loads(replay.stdout)
    assert result["objects"] == 3
    errors = result["max_error_by_kind_m"]
    assert errors["cyclist"] < 0.05
    assert errors["static"] < 0.05
    assert errors["pedestrian"] < 0.15  # SUMO puts a person on its sidewalk lane's grid
    assert result["ego_max_position_error_m"] < 0.05


def test_a_case_names_a_missing_synthesised_net_plainly(tmp_path, synth_nets, monkeypatch, capsys):
    out = tmp_path / "case.mcap"
    assert main(["import", "dcarl", str(_write_folder(tmp_path / "Scenario")), "--out", str(out)]) == 0
    monkeypatch.setenv(SYNTH_NETS_ENV, str(tmp_path / "elsewhere"))
    assert main(["case", "validate", str(out)]) == 2
    err = capsys.readouterr().err
    assert "synthesised net" in err
    assert SYNTH_NETS_ENV in err  # what to do about it
    forged = tmp_path / "forged.mcap"
    case = read_case(out, check_net=False)
    write_case(dataclasses.replace(case, net="synth-../../etc"), forged)
    assert main(["case", "validate", str(forged)]) == 2
    assert "not a synthesised net's name" in capsys.readouterr().err


def test_a_folder_without_a_takeover_is_refused(tmp_path):
    folder = _write_folder(tmp_path / "Scenario")
    text = (folder / "automode.txt").read_text().replace(" 0.000000", " 2.000000")
    (folder / "automode.txt").write_text(text)
    with pytest.raises(ConfigError, match="no takeover"):
        read_dcarl(folder)
    (folder / "automode.txt").unlink()
    with pytest.raises(ConfigError, match=r"automode\.txt: missing"):
        read_dcarl(folder)
