"""The policy history: episodes to shards and back, crash tolerance, and predictor windows."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import pytest

from drarl_sumo.cases import OBJECT_KINDS, EgoTrack, ObjectTracks
from drarl_sumo.errors import CaseFormatError, ConfigError
from drarl_sumo.history import (
    OUTCOMES,
    Episode,
    HistoryReader,
    HistoryWriter,
    episodes_equal,
    object_windows,
)

STATE = ("x", "y", "yaw", "vx", "vy")


# ---------------------------------------------------------------------------------- helpers


def _random_episode(
    rng: np.random.Generator, episode: int, worker: int, net: str = "intersection"
) -> Episode:
    """An episode whose objects appear, disappear (and sometimes come back) at random."""
    T = int(rng.integers(6, 40))
    N = int(rng.integers(0, 6))
    ego = EgoTrack(
        **{n: rng.normal(size=T) * 123.456789 for n in STATE},
        length_m=4.5 + rng.random(),
        width_m=1.8 + rng.random(),
    )
    valid = np.zeros((N, T), dtype=bool)
    for i in range(N):
        a = int(rng.integers(0, T - 1))
        b = int(rng.integers(a + 1, T + 1))
        valid[i, a:b] = True
        if b - a > 3 and rng.random() < 0.5:
            valid[i, a + 1] = False  # a gap: out of sight for one frame
    objects = ObjectTracks(
        ids=tuple(f"o{episode}.{i}" for i in range(N)),
        kinds=tuple(str(k) for k in rng.choice(OBJECT_KINDS, size=N)),
        **{n: np.where(valid, rng.normal(size=(N, T)) * 1000.0 + 1e4, np.nan) for n in STATE},
        length_m=1.0 + rng.random(N) * 5,
        width_m=0.5 + rng.random(N) * 2,
        valid=valid,
    )
    return Episode(
        episode=episode,
        net=net,
        seed=int(rng.integers(0, 2**31 - 1)),
        worker=worker,
        dt=0.1,
        t0=float(rng.random() * 100),
        ego=ego,
        objects=objects,
        outcome=str(rng.choice(OUTCOMES)),
    )


def _f32(arr: np.ndarray | float) -> np.ndarray:
    return np.asarray(arr).astype(np.float32).astype(np.float64)


def _as_stored(ep: Episode) -> Episode:
    """What reading ``ep`` back must give: every state and size rounded to float32."""
    ego = dataclasses.replace(
        ep.ego,
        **{n: _f32(getattr(ep.ego, n)) for n in STATE},
        length_m=float(_f32(ep.ego.length_m)),
        width_m=float(_f32(ep.ego.width_m)),
    )
    objects = dataclasses.replace(
        ep.objects,
        **{n: _f32(getattr(ep.objects, n)) for n in (*STATE, "length_m", "width_m")},
    )
    return dataclasses.replace(ep, ego=ego, objects=objects)


def _write(root: Path, worker: int, numbers: list[int], seed: int, per_shard: int = 3) -> list[Episode]:
    rng = np.random.default_rng(seed)
    eps = [_random_episode(rng, n, worker, net="intersection" if n % 3 else "roundabout") for n in numbers]
    with HistoryWriter(root, worker=worker, episodes_per_shard=per_shard) as writer:
        for ep in eps:
            writer.add(ep)
    return eps


def _index_lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


# ------------------------------------------------------------------------------- round trip


def test_two_workers_round_trip_exactly(tmp_path: Path) -> None:
    eps0 = _write(tmp_path, 0, [0, 2, 4, 6, 8, 10, 12], seed=1)
    eps1 = _write(tmp_path, 1, [1, 3, 5, 7, 9], seed=2)

    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == [
        "index-w00.jsonl",
        "index-w01.jsonl",
        "shard-w00-00000.npz",
        "shard-w00-00001.npz",
        "shard-w00-00002.npz",
        "shard-w01-00000.npz",
        "shard-w01-00001.npz",
    ]
    reader = HistoryReader(tmp_path)
    assert len(reader) == 12
    written = sorted(eps0 + eps1, key=lambda e: (e.episode, e.worker))
    assert [e["episode"] for e in reader.index] == [*range(11), 12]
    for i, (want, got) in enumerate(zip(written, reader.episodes(), strict=True)):
        assert episodes_equal(got, _as_stored(want)), f"episode {i} differs"
        assert got.ego.x.dtype == np.float64
        assert np.array_equal(got.objects.valid, want.objects.valid)
        assert np.isnan(got.objects.x[~got.objects.valid]).all()
        assert (got.objects.ids, got.objects.kinds) == (want.objects.ids, want.objects.kinds)
        assert (got.net, got.seed, got.worker, got.dt, got.t0, got.outcome) == (
            want.net,
            want.seed,
            want.worker,
            want.dt,
            want.t0,
            want.outcome,
        )
    assert episodes_equal(reader.load(-1), _as_stored(written[-1]))
    with pytest.raises(IndexError):
        reader.load(12)

    # one index line per episode, pointing at the right slot of the right shard
    lines0 = _index_lines(tmp_path / "index-w00.jsonl")
    assert len(lines0) == 7
    assert lines0[4] == {
        "episode": 8,
        "net": eps0[4].net,
        "seed": eps0[4].seed,
        "worker": 0,
        "shard": "shard-w00-00001.npz",
        "slot": 1,
        "frames": eps0[4].num_frames,
        "objects": eps0[4].objects.num_objects,
        "outcome": eps0[4].outcome,
    }
    assert len(_index_lines(tmp_path / "index-w01.jsonl")) == 5

    # a shard is a handful of typed arrays, not one per episode
    with np.load(tmp_path / "shard-w00-00000.npz") as z:
        assert len(z.files) == 17
        assert z["object_state"].dtype == np.float32
        assert z["ego_state"].dtype == np.float32
        assert z["object_valid"].dtype == bool
        assert z["object_id"].dtype.kind == z["object_kind"].dtype.kind == "U"
        assert z["episode"].tolist() == [0, 2, 4]


def test_episodes_can_be_filtered_by_net(tmp_path: Path) -> None:
    eps = _write(tmp_path, 0, list(range(7)), seed=3)
    reader = HistoryReader(tmp_path)
    got = [e.episode for e in reader.episodes(net="roundabout")]
    assert got == [e.episode for e in eps if e.net == "roundabout"] == [0, 3, 6]


def test_resume_continues_numbering_and_never_overwrites(tmp_path: Path) -> None:
    _write(tmp_path, 0, [0, 1, 2, 3], seed=4)  # shards 0 (3 episodes) and 1 (1 episode)
    before = {p.name: p.read_bytes() for p in tmp_path.glob("shard-*.npz")}
    assert sorted(before) == ["shard-w00-00000.npz", "shard-w00-00001.npz"]

    writer = HistoryWriter(tmp_path, worker=0, episodes_per_shard=3)
    assert writer.next_shard == 2
    rng = np.random.default_rng(5)
    for n in (4, 5):
        assert writer.add(_random_episode(rng, n, 0)) is None
    assert writer.pending == 2
    assert writer.flush() == tmp_path / "shard-w00-00002.npz"
    assert writer.flush() is None  # nothing buffered

    assert {p.name: p.read_bytes() for p in tmp_path.glob("shard-*.npz") if p.name in before} == before
    reader = HistoryReader(tmp_path)
    assert [e["episode"] for e in reader.index] == [0, 1, 2, 3, 4, 5]
    assert [e["shard"][-9:-4] for e in reader.index] == ["00000"] * 3 + ["00001", "00002", "00002"]


def test_episode_of_another_worker_is_refused(tmp_path: Path) -> None:
    ep = _random_episode(np.random.default_rng(6), 0, worker=1)
    with pytest.raises(ConfigError, match="worker = 1"):
        HistoryWriter(tmp_path, worker=0).add(ep)


# ---------------------------------------------------------------------------- crash safety


def test_truncated_trailing_index_line_is_tolerated_and_repaired(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    _write(tmp_path, 0, [0, 1, 2, 3], seed=7)
    index = tmp_path / "index-w00.jsonl"
    with index.open("a") as f:
        f.write('{"episode": 99, "net": "inter')  # crash in the middle of an append

    with caplog.at_level(logging.WARNING, logger="drarl_sumo.history"):
        reader = HistoryReader(tmp_path)
    assert len(reader) == 4
    assert "truncated last line" in caplog.text

    # a resumed writer cuts the broken tail off before appending
    _write(tmp_path, 0, [4], seed=8)
    assert len(_index_lines(index)) == 5
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="drarl_sumo.history"):
        assert [e["episode"] for e in HistoryReader(tmp_path).index] == [0, 1, 2, 3, 4]
    assert caplog.text == ""


def test_index_lines_lost_in_a_crash_are_rebuilt_from_the_shard(tmp_path: Path) -> None:
    eps = _write(tmp_path, 0, [0, 1, 2, 3, 4], seed=9)  # shards 0 (0-2) and 1 (3-4)
    index = tmp_path / "index-w00.jsonl"
    lines = index.read_text().splitlines(keepends=True)
    index.write_text("".join(lines[:3]) + lines[3][:10])  # crash after shard 1 landed

    HistoryWriter(tmp_path, worker=0, episodes_per_shard=3).close()
    reader = HistoryReader(tmp_path)
    assert [e["episode"] for e in reader.index] == [0, 1, 2, 3, 4]
    assert episodes_equal(reader.load(4), _as_stored(eps[4]))


def test_a_corrupt_line_before_the_last_one_is_an_error(tmp_path: Path) -> None:
    _write(tmp_path, 0, [0, 1], seed=10)
    index = tmp_path / "index-w00.jsonl"
    lines = index.read_text().splitlines(keepends=True)
    index.write_text("\n" + lines[0][:20] + "\n\n" + lines[1])
    with pytest.raises(CaseFormatError, match=r"index-w00\.jsonl: line 2"):
        HistoryReader(tmp_path)


def test_atomic_write_leaves_no_temp_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(11)
    writer = HistoryWriter(tmp_path, worker=0, episodes_per_shard=2)
    writer.add(_random_episode(rng, 0, 0))

    def disk_full(file: object, **arrays: object) -> None:
        file.write(b"PK\x03\x04 half a zip")  # type: ignore[attr-defined]
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez_compressed", disk_full)
    with pytest.raises(OSError, match="No space"):
        writer.add(_random_episode(rng, 1, 0))
    assert list(tmp_path.iterdir()) == []  # no shard, no temp file, no index line
    assert writer.pending == 2  # nothing was lost

    monkeypatch.undo()
    assert writer.flush() == tmp_path / "shard-w00-00000.npz"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index-w00.jsonl", "shard-w00-00000.npz"]
    assert len(HistoryReader(tmp_path)) == 2


def test_corrupt_or_missing_shard_is_named_in_the_error(tmp_path: Path) -> None:
    _write(tmp_path, 0, [0, 1, 2, 3], seed=12)
    shard = tmp_path / "shard-w00-00001.npz"
    shard.write_bytes(shard.read_bytes()[:200])  # truncated on disk
    reader = HistoryReader(tmp_path)
    assert reader.load(0).episode == 0  # other shards still read
    with pytest.raises(CaseFormatError, match=r"corrupt shard .*shard-w00-00001\.npz"):
        reader.load(3)

    shard.write_bytes(b"not a zip file at all")
    with pytest.raises(CaseFormatError, match=r"corrupt shard .*shard-w00-00001\.npz"):
        HistoryReader(tmp_path).load(3)

    shard.unlink()
    with pytest.raises(CaseFormatError, match=r"missing shard .*shard-w00-00001\.npz"):
        HistoryReader(tmp_path).load(3)


def test_missing_root_is_a_clear_file_not_found(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="history folder not found"):
        HistoryReader(tmp_path / "nope")
    assert len(HistoryReader(tmp_path)) == 0  # an empty folder is an empty history


# ----------------------------------------------------------------------------- validation


def test_episode_validation_names_the_field() -> None:
    ep = _random_episode(np.random.default_rng(13), 0, 0)
    with pytest.raises(CaseFormatError, match="unknown outcome: outcome = 'crashed'"):
        dataclasses.replace(ep, outcome="crashed")
    with pytest.raises(CaseFormatError, match=r"shape mismatch: objects\.valid"):
        dataclasses.replace(ep, ego=dataclasses.replace(ep.ego, **{n: np.zeros(3) for n in STATE}))
    with pytest.raises(CaseFormatError, match="bad field: dt"):
        dataclasses.replace(ep, dt=0.0)
    with pytest.raises(CaseFormatError, match="bad field: seed"):
        dataclasses.replace(ep, seed=1.5)
    one = ObjectTracks(
        ids=("a",),
        kinds=("tram",),
        **{n: np.zeros((1, ep.num_frames)) for n in STATE},
        length_m=np.ones(1),
        width_m=np.ones(1),
        valid=np.ones((1, ep.num_frames), dtype=bool),
    )
    with pytest.raises(CaseFormatError, match=r"unknown kind: objects\.kinds\[0\] = 'tram'"):
        dataclasses.replace(ep, objects=one)
    np.testing.assert_allclose(ep.t, ep.t0 + 0.1 * np.arange(ep.num_frames))


# -------------------------------------------------------------------------------- summary


def test_summary_counts(tmp_path: Path) -> None:
    eps = _write(tmp_path, 0, [0, 2, 4, 6], seed=14) + _write(tmp_path, 1, [1, 3, 5], seed=15)
    s = HistoryReader(tmp_path).summary()
    kinds = [k for e in eps for k in e.objects.kinds]
    assert s["episodes"] == 7
    assert s["episodes_per_net"] == {"intersection": 4, "roundabout": 3}
    assert s["workers"] == [0, 1]
    assert s["shards"] == 3
    assert s["frames"] == sum(e.num_frames for e in eps)
    assert s["objects"] == len(kinds)
    assert s["objects_per_kind"] == {k: kinds.count(k) for k in OBJECT_KINDS}
    assert s["outcomes"] == {o: [e.outcome for e in eps].count(o) for o in OUTCOMES}
    assert s["bytes"] == sum(p.stat().st_size for p in tmp_path.iterdir())
    json.dumps(s)


# ------------------------------------------------------------------------- object windows


def _follow_episode(gap_frame: int | None = 72) -> Episode:
    """A car driving north (+y) at 2 m/s; the ego follows 10 m behind it at 3 m/s; 10 s.

    The car is out of sight at native frame ``gap_frame``; a pedestrian is seen for 3 s only.
    """
    T = 101
    t = 0.1 * np.arange(T)
    car_y = 2.0 * t
    valid = np.ones((2, T), dtype=bool)
    if gap_frame is not None:
        valid[0, gap_frame] = False
    valid[1, 31:] = False
    objects = ObjectTracks(
        ids=("car", "walker"),
        kinds=("vehicle", "pedestrian"),
        x=np.stack([np.full(T, 5.0), np.full(T, -3.0)]),
        y=np.stack([car_y, np.full(T, 20.0)]),
        yaw=np.stack([np.full(T, np.pi / 2), np.zeros(T)]),
        vx=np.stack([np.zeros(T), np.full(T, 1.2)]),
        vy=np.stack([np.full(T, 2.0), np.zeros(T)]),
        length_m=np.array([4.5, 0.5]),
        width_m=np.array([1.8, 0.5]),
        valid=valid,
    )
    ego = EgoTrack(
        x=np.full(T, 5.0),
        y=-10.0 + 3.0 * t,
        yaw=np.full(T, np.pi / 2),
        vx=np.zeros(T),
        vy=np.full(T, 3.0),
        length_m=4.5,
        width_m=1.8,
    )
    return Episode(
        episode=3,
        net="intersection",
        seed=1,
        worker=0,
        dt=0.1,
        t0=0.0,
        ego=ego,
        objects=objects,
        outcome="passed",
    )


def test_object_windows_in_the_objects_heading_frame() -> None:
    w = object_windows([_follow_episode()], frame_step=5, past=8, future=2)
    # Reasoning frames 8..18 have a full window; those whose native span [t-40, t+10]
    # contains the car's gap at native frame 72 (t = 65..90) are skipped; the walker is
    # never seen for the 5 s a window needs.
    assert w["frame"].tolist() == [40, 45, 50, 55, 60]
    assert w["object"].tolist() == [0] * 5
    assert w["episode"].tolist() == [3] * 5
    assert w["kind"].tolist() == [OBJECT_KINDS.index("vehicle")] * 5
    assert w["past"].shape == (5, 9, 5)
    assert w["ego_past"].shape == (5, 9, 5)
    assert w["future"].shape == (5, 2)
    assert w["past"].dtype == w["future"].dtype == np.float32

    lag_s = 0.5 * np.arange(-8, 1)  # times of the past frames relative to t
    past = np.zeros((9, 5))
    past[:, 0] = 2.0 * lag_s  # straight behind itself along its heading
    past[:, 3] = 2.0  # velocity along its heading
    future = np.array([2.0 * 2 * 0.5, 0.0])  # speed * future * 0.5 s, straight ahead
    for k, frame in enumerate(w["frame"]):
        t_s = 0.1 * frame
        ego = np.zeros((9, 5))
        ego[:, 0] = (-10.0 + 3.0 * (t_s + lag_s)) - 2.0 * t_s  # behind the car, closing in
        ego[:, 3] = 3.0
        np.testing.assert_allclose(w["past"][k], past, atol=1e-5)
        np.testing.assert_allclose(w["future"][k], future, atol=1e-5)
        np.testing.assert_allclose(w["ego_past"][k], ego, atol=1e-5)

    assert len(object_windows([_follow_episode()], kinds=["pedestrian"])["frame"]) == 0
    everything = object_windows([_follow_episode(gap_frame=None)])
    assert everything["frame"].tolist() == list(range(40, 95, 5))


def test_object_windows_do_not_depend_on_where_the_world_is() -> None:
    """Rotating and shifting the whole scene leaves every window unchanged."""
    rng = np.random.default_rng(16)
    valid = np.ones((3, 60), dtype=bool)
    valid[1, 30] = False
    objs = ObjectTracks(
        ids=("a", "b", "c"),
        kinds=("vehicle", "cyclist", "static"),
        **{n: rng.normal(size=(3, 60)) * 10 for n in STATE},
        length_m=np.ones(3),
        width_m=np.ones(3),
        valid=valid,
    )
    ego = EgoTrack(**{n: rng.normal(size=60) * 10 for n in STATE}, length_m=4, width_m=2)
    ep = Episode(
        episode=0,
        net="intersection",
        seed=0,
        worker=0,
        dt=0.1,
        t0=0.0,
        ego=ego,
        objects=objs,
        outcome="stuck",
    )

    phi, shift = 1.234, np.array([1000.0, -2000.0])
    c, s = np.cos(phi), np.sin(phi)

    def moved(track: EgoTrack | ObjectTracks) -> EgoTrack | ObjectTracks:
        return dataclasses.replace(
            track,
            x=c * track.x - s * track.y + shift[0],
            y=s * track.x + c * track.y + shift[1],
            yaw=track.yaw + phi,
            vx=c * track.vx - s * track.vy,
            vy=s * track.vx + c * track.vy,
        )

    a = object_windows([ep], frame_step=2, past=3, future=2)
    b = object_windows(
        [dataclasses.replace(ep, ego=moved(ep.ego), objects=moved(ep.objects))],
        frame_step=2,
        past=3,
        future=2,
    )
    assert a["frame"].size > 0
    assert 1 not in a["object"][(a["frame"] >= 26) & (a["frame"] <= 36)]  # b is unseen at frame 30
    assert {24, 38} <= set(a["frame"][a["object"] == 1].tolist())  # ... but seen just around it
    for key in ("frame", "object", "kind"):
        np.testing.assert_array_equal(a[key], b[key])
    for key in ("past", "future", "ego_past"):
        np.testing.assert_allclose(a[key], b[key], atol=1e-4)


def test_object_windows_reads_the_history_and_checks_its_arguments(tmp_path: Path) -> None:
    with HistoryWriter(tmp_path) as writer:
        writer.add(_follow_episode())
    w = object_windows(HistoryReader(tmp_path).episodes())
    assert w["frame"].tolist() == [40, 45, 50, 55, 60]
    empty = object_windows([])
    assert empty["past"].shape == (0, 9, 5)
    assert empty["frame"].shape == (0,)
    with pytest.raises(ConfigError, match="unknown kinds"):
        object_windows([], kinds=["tram"])
    with pytest.raises(ConfigError, match="frame_step"):
        object_windows([], frame_step=0)


def test_bad_writer_and_reader_arguments_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"worker = -1 \(must be an integer >= 0\)"):
        HistoryWriter(tmp_path, worker=-1)
    with pytest.raises(ConfigError, match=r"episodes_per_shard = 0 \(must be an integer >= 1\)"):
        HistoryWriter(tmp_path, episodes_per_shard=0)
    with pytest.raises(ConfigError, match="cache_shards"):
        HistoryReader(tmp_path, cache_shards=0)
    assert HistoryWriter(tmp_path, worker=np.int64(3)).index_path.name == "index-w03.jsonl"
