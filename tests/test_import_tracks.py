"""``drarl import tracks`` (issue 16, item 3): a documented CSV of tracks becomes a case."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from drarl_sumo.cli import main
from drarl_sumo.errors import ConfigError
from drarl_sumo.fleetlogs.tracks_csv import COLUMNS, import_tracks_csv
from drarl_sumo.mcap_io import read_case

SAMPLE = next((Path(__file__).resolve().parents[1] / "scenarios/samples/cut_in/cases").glob("*.mcap"))
CLOCK = 1_592_113_644.0  # the CSV on Unix seconds, as a fleet's log is


@pytest.fixture(scope="module")
def sample():
    return read_case(SAMPLE)


def _write_csv(case, path: Path, *, drop: float = 0.0, seed: int = 0, empty_optional: bool = False) -> Path:
    """The case's rows as the documented CSV, shuffled; ``drop``: a share of object rows left out."""
    rng = np.random.default_rng(seed)
    rows = []
    ego, obj = case.ego, case.objects
    for k, t in enumerate(case.t.tolist()):
        rows.append([CLOCK + t, "ego", "ego", ego.x[k], ego.y[k], ego.yaw[k], ego.vx[k], ego.vy[k],
                     ego.length_m, ego.width_m])  # fmt: skip
        for i in np.flatnonzero(obj.valid[:, k]).tolist():
            if rng.random() < drop:
                continue
            yaw = "" if empty_optional else obj.yaw[i, k]
            rows.append([CLOCK + t, obj.ids[i], obj.kinds[i], obj.x[i, k], obj.y[i, k], yaw, obj.vx[i, k],
                         obj.vy[i, k], obj.length_m[i], obj.width_m[i]])  # fmt: skip
    order = rng.permutation(len(rows))
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        f.write("# exported from a drarl case for the round trip test\n")
        w.writerow(COLUMNS)
        for j in order.tolist():
            w.writerow([repr(float(v)) if isinstance(v, (float, np.floating)) else v for v in rows[j]])
    return path


def test_a_case_comes_back_from_its_csv(sample, tmp_path):
    path = _write_csv(sample, tmp_path / "tracks.csv")
    case = import_tracks_csv(path, net=sample.net, takeover_s=CLOCK + sample.disengagement_time)
    assert case.num_frames == sample.num_frames
    assert case.disengagement_time == pytest.approx(sample.disengagement_time - sample.t[0], abs=1e-6)
    assert case.t[0] == 0.0
    assert case.created_at.startswith("2020-06-14")  # from the Unix-second clock
    assert case.ego_route == sample.ego_route  # map-matched from the ego's path
    assert set(case.objects.ids) == set(sample.objects.ids)
    rows = [sample.objects.ids.index(oid) for oid in case.objects.ids]
    assert case.objects.kinds == tuple(sample.objects.kinds[i] for i in rows)
    assert np.array_equal(case.objects.valid, sample.objects.valid[rows])
    v = case.objects.valid
    np.testing.assert_allclose(case.objects.x[v], sample.objects.x[rows][v], atol=1e-4)
    np.testing.assert_allclose(case.ego.y, sample.ego.y, atol=1e-4)


def test_gaps_are_bridged_up_to_max_gap_and_empty_yaws_come_from_the_motion(sample, tmp_path):
    path = _write_csv(sample, tmp_path / "gappy.csv", drop=0.2, empty_optional=True)
    case = import_tracks_csv(path, net=sample.net, takeover_s=CLOCK + sample.disengagement_time)
    rows = [sample.objects.ids.index(oid) for oid in case.objects.ids]
    # single missing rows (0.1 s) are interpolated: the import holds as many states as the original
    assert case.objects.valid.sum() >= 0.97 * sample.objects.valid.sum()
    moving = case.objects.valid & (np.hypot(case.objects.vx, case.objects.vy) > 1.0)
    err = np.angle(np.exp(1j * (case.objects.yaw[moving] - sample.objects.yaw[rows][moving])))
    assert np.median(np.abs(err)) < 0.05


HEADER = "t,id,kind,x,y,yaw,vx,vy,length,width\n"


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("t,id,kind,x,y\n", "bad.csv:1: the header lacks"),
        (HEADER + "1,ego,ego,0,0,,0,0,,\n1,a,tram,0,0,,0,0,,\n", "bad.csv:3: kind 'tram'"),
        ("# a comment\n\n" + HEADER + "# another\n1,ego,ego,0,zero,,0,0,,\n", "bad.csv:5: column y"),
        (HEADER + "1,a,vehicle,0,0,,0,0,,\n", "no ego rows"),
        (HEADER + "1,ego,vehicle,0,0,,0,0,,\n", "bad.csv:2: the ego's rows"),
        ("\ufeff" + HEADER + "1,ego,ego,0,zero,,0,0,,\n", "bad.csv:2: column y"),  # a BOM is fine
    ],
)
def test_a_bad_csv_is_one_error_naming_the_line(text, named, tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError, match=named):
        import_tracks_csv(path, net="two_lane_road", takeover_s=1.0)


def test_the_command(sample, tmp_path, capsys):
    path = _write_csv(sample, tmp_path / "tracks.csv")
    out = tmp_path / "case.mcap"
    argv = ["import", "tracks", str(path), "--net", sample.net, "--takeover",
            repr(CLOCK + sample.disengagement_time), "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    assert "imported" in capsys.readouterr().out
    assert read_case(out).objects.num_objects == sample.objects.num_objects
    assert main([*argv[:5], "--takeover", "5", "--out", str(out)]) == 2
    assert "outside the ego's rows" in capsys.readouterr().err
