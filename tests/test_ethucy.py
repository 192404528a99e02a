"""ETH/UCY benchmark: file reader, ego-less tracks, samples without future leak, the fold runner, the CLI."""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from drarl_sumo.cases import EgoTrack, ObjectTracks
from drarl_sumo.cli_reasoning import add_ethucy_parser
from drarl_sumo.errors import CaseFormatError, ConfigError
from drarl_sumo.reasoning.cvae import INPUT_KEYS, batch_from_samples
from drarl_sumo.reasoning.ethucy import (
    DT_S,
    ETHUCY_FEATURES,
    FRAME_ID_STEP,
    PREDICTED_FRAMES,
    SCENES,
    draw_targets,
    read_recording,
    run_ethucy,
    samples_from_recording,
    track_view_from_recording,
)
from drarl_sumo.reasoning.features import (
    EGO_KIND,
    EGO_NEIGHBOUR,
    FEATURES,
    NO_NEIGHBOUR,
    FeatureConfig,
    TrackView,
    sample_features,
)

F = {name: k for k, name in enumerate(FEATURES)}
_CANDIDATES = [  # next to the checkout (as the CLI's default), or the machine's shared folder
    Path(os.environ.get("DRARL_ETHUCY", "/nonexistent")) / "raw",
    Path(__file__).resolve().parents[2] / "shared" / "data" / "ethucy" / "raw",
    Path("/work/shared/data/ethucy/raw"),
]
REAL_DATA = next((p for p in _CANDIDATES if p.is_dir()), _CANDIDATES[1])
INPUTS = (*INPUT_KEYS, "neighbour_object")


# ---------------------------------------------------------------------------------- helpers


def _walkers(
    n: int, frames: int, seed: int, first_frame_id: int = 780
) -> list[tuple[int, int, float, float]]:
    """Rows ``(frame_id, track_id, x, y)`` of ``n`` pedestrians crossing a 12 m square.

    Each walks for ``frames`` frames at about 1.3 m/s with a gentle sway, entering at a
    staggered frame, so that some of them are within 3 m of each other.
    """
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        start = int(rng.integers(0, 10))
        heading = rng.uniform(-math.pi, math.pi)
        speed = rng.uniform(1.0, 1.6)
        x0, y0 = rng.uniform(2, 10, size=2)
        for k in range(frames):
            t = k * DT_S
            sway = 0.2 * math.sin(0.8 * t + i)
            x = x0 + speed * t * math.cos(heading) - sway * math.sin(heading)
            y = y0 + speed * t * math.sin(heading) + sway * math.cos(heading)
            rows.append((first_frame_id + FRAME_ID_STEP * (start + k), i + 1, round(x, 4), round(y, 4)))
    rows.sort()
    return rows


def _write(path: Path, rows: list[tuple[int, int, float, float]]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{f}\t{t}.0\t{x}\t{y}\n" for f, t, x, y in rows))
    return path


def _dataset(root: Path, scenes: tuple[str, ...] = ("eth", "hotel")) -> Path:
    """A tiny ETH/UCY layout: per scene one train, one val and one test file."""
    for k, scene in enumerate(scenes):
        _write(root / "raw" / scene / "train" / "a_train.txt", _walkers(10, 40, seed=10 * k))
        _write(root / "raw" / scene / "train" / "b_train.txt", _walkers(6, 36, seed=10 * k + 1))
        _write(root / "raw" / scene / "val" / "a_val.txt", _walkers(5, 34, seed=10 * k + 2))
        _write(root / "raw" / scene / "test" / f"{scene}.txt", _walkers(6, 34, seed=10 * k + 3))
    return root


# ---------------------------------------------------------------------------------- reader


def test_read_recording_puts_rows_on_the_frame_grid(tmp_path: Path) -> None:
    path = _write(
        tmp_path / "f.txt",
        [(100, 2, 1.0, 2.0), (110, 2, 1.5, 2.0), (110, 7, -3.0, 4.0), (150, 7, -2.0, 4.5)],
    )
    rec = read_recording(path, name="scene/test/f.txt")
    assert rec.name == "scene/test/f.txt"
    np.testing.assert_array_equal(rec.frame_ids, [100, 110, 120, 130, 140, 150])  # the empty frames are kept
    np.testing.assert_array_equal(rec.track_ids, [2, 7])
    np.testing.assert_array_equal(rec.valid, [[1, 1, 0, 0, 0, 0], [0, 1, 0, 0, 0, 1]])
    assert rec.x[0, 1] == 1.5
    assert rec.y[1, 5] == 4.5
    assert np.isnan(rec.x[0, 2])


def test_read_recording_accepts_spaces_and_blank_lines(tmp_path: Path) -> None:
    path = tmp_path / "f.txt"
    path.write_text("0 1 0.0 0.0\n\n10.0   1.0 0.5 0.0\n")
    rec = read_recording(path)
    assert rec.num_frames == 2
    assert rec.num_tracks == 1
    assert rec.valid.all()


@pytest.mark.parametrize(
    ("text", "line", "words"),
    [
        ("0\t1\t0.0\t0.0\n10\t1\t0.5\n", 2, "3 fields"),
        ("0\t1\t0.0\t0.0\n10\t1\tabc\t0.0\n", 2, "not a number"),
        ("0\t1\t0.0\t0.0\n10\t1\tnan\t0.0\n", 2, "x is not finite"),
        ("0\t1\t0.0\t0.0\n10\t1.5\t0.5\t0.0\n", 2, "track_id = 1.5"),
        ("0\t1\t0.0\t0.0\n10\t1\t0.5\t0.0\n25\t1\t1.0\t0.0\n", 3, "off the grid"),
        ("0\t1\t0.0\t0.0\n10\t2\t0.5\t0.0\n10\t2\t0.6\t0.0\n", 3, "annotated twice (also on line 2)"),
    ],
)
def test_read_recording_names_file_and_line_of_a_bad_line(
    tmp_path: Path, text: str, line: int, words: str
) -> None:
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(CaseFormatError, match=rf"bad\.txt:{line}: ") as err:
        read_recording(path)
    assert words in str(err.value)


def test_read_recording_rejects_an_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.txt"
    path.write_text("\n\n")
    with pytest.raises(CaseFormatError, match=r"empty\.txt: no data"):
        read_recording(path)


def test_read_recording_rejects_a_runaway_frame_span(tmp_path: Path) -> None:
    path = _write(tmp_path / "far.txt", [(0, 1, 0.0, 0.0), (10**10, 2, 0.0, 0.0)])
    with pytest.raises(CaseFormatError, match=r"far\.txt: 2 tracks over"):
        read_recording(path)


# ----------------------------------------------------------------------------------- tracks


def test_track_view_uses_backward_differences_and_has_no_ego(tmp_path: Path) -> None:
    vx, vy = 1.2, -0.5
    rows = [(10 * k, 1, round(1.0 + vx * DT_S * k, 6), round(2.0 + vy * DT_S * k, 6)) for k in range(5)]
    view = track_view_from_recording(read_recording(_write(tmp_path / "f.txt", rows)))
    assert view.ego is None
    assert view.dt == DT_S
    obj = view.objects
    # The first annotated frame has a position but no backward velocity: not present.
    np.testing.assert_array_equal(obj.valid[0], [False, True, True, True, True])
    np.testing.assert_allclose(obj.vx[0, 1:], vx, atol=1e-9)
    np.testing.assert_allclose(obj.vy[0, 1:], vy, atol=1e-9)
    np.testing.assert_allclose(obj.yaw[0, 1:], math.atan2(vy, vx), atol=1e-9)
    assert obj.kinds == ("pedestrian",)


def test_a_standing_pedestrian_keeps_its_heading(tmp_path: Path) -> None:
    rows = [(0, 1, 0.0, 0.0), (10, 1, 0.0, 0.5), (20, 1, 0.0, 0.5), (30, 1, 0.001, 0.5)]
    view = track_view_from_recording(read_recording(_write(tmp_path / "f.txt", rows)))
    np.testing.assert_allclose(view.objects.yaw[0, 1:], math.pi / 2)


def _view(ego: bool) -> TrackView:
    """Three parked pedestrians at x = 0, 1, 2 over 4 frames (dt 0.4), with or without a far ego."""
    T, N = 4, 3
    x = np.tile(np.arange(N, dtype=float)[:, None], (1, T))
    zeros = np.zeros((N, T))
    objects = ObjectTracks(
        ids=("a", "b", "c"),
        kinds=("pedestrian",) * N,
        x=x,
        y=zeros,
        yaw=zeros,
        vx=zeros,
        vy=zeros,
        length_m=np.full(N, 0.5),
        width_m=np.full(N, 0.5),
        valid=np.ones((N, T), bool),
    )
    far = EgoTrack(*(np.full(T, v) for v in (-500.0, -500.0, 0.0, 0.0, 0.0)), length_m=4.5, width_m=1.8)
    return TrackView("three", DT_S * np.arange(T), DT_S, far if ego else None, objects)


def test_without_an_ego_every_neighbour_slot_goes_to_objects() -> None:
    config = FeatureConfig(dt=DT_S, frame_step=1, past_frames=1, gamma=1, max_neighbours=2)
    with_ego = sample_features(_view(True), config, require_target=False)
    without = sample_features(_view(False), config, require_target=False)
    np.testing.assert_array_equal(with_ego["object"], without["object"])
    first = with_ego["object"] == 0
    # With an ego: the nearest object and the ego; without: the two nearest objects.
    np.testing.assert_array_equal(
        with_ego["neighbour_object"][first], [[1, EGO_NEIGHBOUR]] * int(first.sum())
    )
    np.testing.assert_array_equal(without["neighbour_object"][first], [[1, 2]] * int(first.sum()))
    assert not (without["neighbour_kind"][..., EGO_KIND] > 0).any()
    # The object's own features do not depend on the ego.
    for key in ("past", "past_mask", "target", "origin"):
        np.testing.assert_array_equal(with_ego[key], without[key])


def test_without_an_ego_a_lone_object_has_empty_slots() -> None:
    view = _view(False)
    config = FeatureConfig(dt=DT_S, frame_step=1, past_frames=1, gamma=1, neighbour_radius_m=0.5)
    out = sample_features(view, config, require_target=False)
    assert out["object"].size > 0
    assert (out["neighbour_object"] == NO_NEIGHBOUR).all()
    assert not out["neighbour_mask"].any()


# ---------------------------------------------------------------------------------- samples


def test_samples_follow_the_8_plus_12_protocol(tmp_path: Path) -> None:
    rows = _walkers(8, 30, seed=3)
    rec = read_recording(_write(tmp_path / "f.txt", rows))
    s = samples_from_recording(rec, episode=5)
    S, K = s["object"].size, ETHUCY_FEATURES.max_neighbours
    assert s["past"].shape == (S, 8, len(FEATURES))
    assert s["neighbour_past"].shape == (S, K, 8, len(FEATURES))
    np.testing.assert_array_equal(s["episode"], 5)
    # A track of L annotated frames has L - 7 samples (8 observed positions) and L - 19 scored.
    lengths = rec.valid.sum(1)
    assert int(np.maximum(lengths - 7, 0).sum()) == S
    assert int(s["target_valid"].sum()) == int(np.maximum(lengths - 19, 0).sum())
    # The oldest row is empty exactly where the track started 7 frames ago.
    first = rec.valid.argmax(1)
    np.testing.assert_array_equal(s["past_mask"][:, 0], s["frame"] - first[s["object"]] > 7)
    assert s["past_mask"][:, 1:].all()
    # Neighbours: pedestrians only, within 3 m at t, never the ego.
    assert not (s["neighbour_object"] == EGO_NEIGHBOUR).any()
    present = s["neighbour_mask"][:, :, -1]
    dist = np.hypot(s["neighbour_past"][..., -1, F["x"]], s["neighbour_past"][..., -1, F["y"]])
    assert present.any()
    assert (dist[present] <= 3.0 + 1e-6).all()
    # The current velocity is the backward difference of the last two positions.
    o, t = s["object"], s["frame"]
    v = (rec.x[o, t] - rec.x[o, t - 1]) / DT_S
    np.testing.assert_allclose(s["past"][:, -1, F["vx"]], v, atol=1e-5)


def test_features_do_not_see_the_future(tmp_path: Path) -> None:
    rows = _walkers(8, 34, seed=4)
    t0 = int(np.median([f for f, *_ in rows]))  # a frame id in the middle
    rng = np.random.default_rng(0)
    moved = [
        (f, i, x + rng.normal(0, 2.0), y + rng.normal(0, 2.0)) if f > t0 else (f, i, x, y)
        for f, i, x, y in rows
    ]
    a = samples_from_recording(read_recording(_write(tmp_path / "a.txt", rows)))
    b = samples_from_recording(read_recording(_write(tmp_path / "b.txt", moved)))
    first_id = min(f for f, *_ in rows)
    t_cut = (t0 - first_id) // FRAME_ID_STEP
    sel_a, sel_b = a["frame"] <= t_cut, b["frame"] <= t_cut
    assert sel_a.sum() > 10
    for key in (*INPUTS, "object", "frame", "origin"):
        np.testing.assert_array_equal(a[key][sel_a], b[key][sel_b], err_msg=key)  # bit-identical
    # ...while the targets that reach past the cut did change.
    reach = a["target_valid"][sel_a] & (a["frame"][sel_a] + PREDICTED_FRAMES > t_cut)
    assert reach.any()
    assert not np.allclose(a["target"][sel_a][reach], b["target"][sel_b][reach])


def test_every_future_step_is_found_and_files_do_not_mix(tmp_path: Path) -> None:
    rows = _walkers(6, 30, seed=5)
    rec_a = read_recording(_write(tmp_path / "a.txt", rows))
    # Same track ids and frames, shifted positions: a second file that must not be mixed in.
    rec_b = read_recording(_write(tmp_path / "b.txt", [(f, i, x + 50.0, y) for f, i, x, y in rows]))
    parts = [samples_from_recording(rec_a, episode=0), samples_from_recording(rec_b, episode=1)]
    joined = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    batch = batch_from_samples(joined, gamma=PREDICTED_FRAMES, frame_step=1)
    scored = joined["target_valid"]
    assert scored.sum() > 0
    assert batch["future_mask"][scored].all()
    o, t = joined["object"][scored], joined["frame"][scored]
    k = np.arange(1, PREDICTED_FRAMES + 1)
    want = np.stack([rec_a.x[o[:, None], t[:, None] + k], rec_a.y[o[:, None], t[:, None] + k]], -1)
    want -= np.stack([rec_a.x[o, t], rec_a.y[o, t]], -1)[:, None]
    np.testing.assert_allclose(batch["future"][scored].numpy(), want, atol=1e-4)


def test_a_training_subsample_keeps_all_future_steps(tmp_path: Path) -> None:
    s = samples_from_recording(read_recording(_write(tmp_path / "f.txt", _walkers(8, 40, seed=6))))
    drawn = draw_targets(s, 20, seed=1)
    assert int(drawn["target_valid"].sum()) == 20
    assert drawn["object"].size == s["object"].size
    assert np.isnan(drawn["target"][~drawn["target_valid"]]).all()
    batch = batch_from_samples(drawn, gamma=PREDICTED_FRAMES, frame_step=1)
    assert batch["future_mask"][drawn["target_valid"]].all()  # all 12 steps, not just the last
    assert draw_targets(s, None, seed=1) is s
    assert draw_targets(s, 10**6, seed=1) is s


@pytest.mark.skipif(
    not (REAL_DATA / "eth" / "test" / "biwi_eth.txt").is_file(),
    reason=(
        "the ETH/UCY files (biwi_eth.txt) are not on this machine: set DRARL_ETHUCY to the folder "
        "holding raw/ (the synthetic-file tests above still cover the reader)"
    ),
)
def test_real_eth_test_file() -> None:
    rec = read_recording(REAL_DATA / "eth" / "test" / "biwi_eth.txt")
    assert rec.num_tracks == 360
    assert int(rec.valid.sum()) == 5492
    s = samples_from_recording(rec)
    lengths = rec.valid.sum(1)
    assert int(s["target_valid"].sum()) == int(np.maximum(lengths - 19, 0).sum()) == 364


# --------------------------------------------------------------------------------- benchmark


def test_run_ethucy_end_to_end_and_resume(tmp_path: Path) -> None:
    data, out = _dataset(tmp_path / "data"), tmp_path / "out"
    table = run_ethucy(
        data, out, scenes=("hotel", "eth"), epochs=1, max_train_samples=300, seed=0, progress=False
    )
    saved = json.loads((out / "table.json").read_text())
    assert saved == json.loads(json.dumps(table))
    assert list(saved["rows"]) == ["eth", "hotel", "mean"]  # table order, then the mean
    for scene in ("eth", "hotel", "mean"):
        row = saved["rows"][scene]
        assert set(row) == {"ours", "trajectron_published", "trajectron_no_leak"}
        ours = row["ours"]
        keys = ("ade_best_of_20", "fde_best_of_20", "ade_most_likely", "fde_most_likely")
        assert all(math.isfinite(ours[k]) and ours[k] > 0 for k in keys)
        assert ours["ade_best_of_20"] <= ours["ade_most_likely"] + 1.0
        assert ours["samples"] > 0
    assert saved["rows"]["eth"]["trajectron_published"] == {"ade": 0.39, "fde": 0.83}
    assert saved["rows"]["mean"]["trajectron_no_leak"]["ade"] == pytest.approx(np.mean([0.67, 0.18]))
    for f in ("predictor.pt", "eval.json", "test_eval.json", "run.json", "data.json", "loss_curve.png"):
        assert (out / "eth" / f).is_file(), f
    data_json = json.loads((out / "eth" / "data.json").read_text())
    assert data_json["train_scored"] == 300 < data_json["train_scored_available"]
    episodes = [f["episode"] for split in ("train", "val", "test") for f in data_json["files"][split]]
    assert episodes == list(range(len(episodes)))  # one key per file
    assert "| eth |" in (out / "table.md").read_text()

    # Resume: finished folds are read back, not retrained.
    stamp = (out / "eth" / "predictor.pt").stat().st_mtime_ns
    again = run_ethucy(data, out, scenes=("eth",), epochs=1, max_train_samples=300, seed=0, progress=False)
    assert (out / "eth" / "predictor.pt").stat().st_mtime_ns == stamp
    assert again["rows"]["eth"] == table["rows"]["eth"]
    with pytest.raises(ConfigError, match="other settings"):
        run_ethucy(data, out, scenes=("eth",), epochs=2, max_train_samples=300, seed=0, progress=False)
    # A run.json of older code (without a field added since, at its default) still matches.
    run_json = out / "eth" / "run.json"
    saved = json.loads(run_json.read_text())
    del saved["cvae"]["kl_schedule"]
    run_json.write_text(json.dumps(saved))
    assert run_ethucy(data, out, scenes=("eth",), epochs=1, max_train_samples=300, progress=False) == again


def test_run_ethucy_rejects_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="scenes"):
        run_ethucy(tmp_path, tmp_path / "out", scenes=("eth", "paris"), progress=False)
    with pytest.raises(ConfigError, match="no scene folders"):
        run_ethucy(tmp_path, tmp_path / "out", scenes=("eth",), progress=False)
    with pytest.raises(ConfigError, match="max_train_samples"):
        run_ethucy(tmp_path, tmp_path / "out", max_train_samples=0, progress=False)


def _parser() -> argparse.ArgumentParser:
    from drarl_sumo.cli import _Parser

    parser = _Parser(prog="drarl predictor")
    add_ethucy_parser(parser.add_subparsers(dest="predictor_command", required=True, parser_class=_Parser))
    return parser


def test_cli_runs_the_benchmark_and_prints_the_table(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    data, out = _dataset(tmp_path / "data", ("zara1",)), tmp_path / "out"
    args = _parser().parse_args(
        [
            "ethucy",
            "--data",
            str(data),
            "--out",
            str(out),
            "--scenes",
            "zara1",
            "--epochs",
            "1",
            "--max-samples",
            "200",
            "--seed",
            "3",
            "--quiet",
        ]
    )
    assert args.scenes == ("zara1",)
    assert args.threads == 1
    assert args.func(args) == 0
    text = capsys.readouterr().out
    assert "| zara1 |" in text
    assert "| **mean** |" in text
    assert "0.25 / 0.41" in text
    table = json.loads((out / "table.json").read_text())
    assert table["settings"]["epochs"] == 1
    assert table["settings"]["seed"] == 3
    assert table["settings"]["max_train_samples"] == 200


def test_cli_defaults_and_bad_scenes() -> None:
    args = _parser().parse_args(["ethucy"])
    assert args.scenes == SCENES
    assert args.out == "runs/ethucy"
    assert args.data == "../shared/data/ethucy"
    with pytest.raises(ConfigError, match="paris"):
        _parser().parse_args(["ethucy", "--scenes", "eth,paris"])
