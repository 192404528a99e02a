"""Predictor samples from the history and from cases: features, no future leak, neighbours, split."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from drarl_sumo.cases import OBJECT_KINDS, Case, EgoTrack, ObjectTracks
from drarl_sumo.errors import ConfigError
from drarl_sumo.history import Episode, HistoryReader, HistoryWriter
from drarl_sumo.reasoning.features import (
    EGO_KIND,
    EGO_NEIGHBOUR,
    FEATURES,
    KINDS,
    MODEL_KEYS,
    NO_NEIGHBOUR,
    FeatureConfig,
    build_history_dataset,
    case_features,
    points_to_world,
    sample_features,
    split_episodes,
)

STATE = ("x", "y", "yaw", "vx", "vy")
F = {name: k for k, name in enumerate(FEATURES)}
DT = 0.1


# ---------------------------------------------------------------------------------- helpers


def _track(T: int, fn) -> dict[str, np.ndarray]:
    """States over T native frames from ``fn(t) -> (x, y, yaw, vx, vy)`` (t in seconds)."""
    t = DT * np.arange(T)
    return dict(zip(STATE, (np.broadcast_to(np.asarray(v, dtype=float), (T,)) for v in fn(t)), strict=True))


def _parked(x: float, y: float, yaw: float = 0.0):
    return lambda t: (np.full_like(t, x), np.full_like(t, y), yaw, 0.0, 0.0)


def _episode(
    T: int,
    objects: list[tuple[str, str, dict[str, np.ndarray], np.ndarray | None]],
    ego: dict[str, np.ndarray] | None = None,
    *,
    episode: int = 0,
    worker: int = 0,
) -> Episode:
    """An episode from ``(id, kind, states, valid or None)`` objects; the ego parks far away."""
    ego = _track(T, _parked(-500.0, -500.0)) if ego is None else ego
    N = len(objects)
    valid = (
        np.stack([np.ones(T, bool) if v is None else v for *_, v in objects]) if N else np.zeros((0, T), bool)
    )
    tracks = (
        ObjectTracks(
            ids=tuple(o[0] for o in objects),
            kinds=tuple(o[1] for o in objects),
            **{n: np.stack([o[2][n] for o in objects]) for n in STATE},
            length_m=np.full(N, 4.5),
            width_m=np.full(N, 1.8),
            valid=valid,
        )
        if N
        else ObjectTracks.empty(T)
    )
    return Episode(
        episode=episode,
        net="intersection",
        seed=1,
        worker=worker,
        dt=DT,
        t0=0.0,
        ego=EgoTrack(**ego, length_m=4.5, width_m=1.8),
        objects=tracks,
        outcome="passed",
    )


def _random_episode(rng: np.random.Generator, T: int = 61, N: int = 6, **kw) -> Episode:
    """Objects wandering within a few tens of metres of each other, with gaps in their logs."""
    objects = []
    for i in range(N):
        st = {n: rng.normal(size=T) for n in STATE}
        st["x"] = 8.0 * rng.normal() + np.cumsum(rng.normal(size=T)) * 0.3
        st["y"] = 8.0 * rng.normal() + np.cumsum(rng.normal(size=T)) * 0.3
        valid = np.ones(T, bool)
        a = int(rng.integers(0, T // 3))
        valid[:a] = False
        if rng.random() < 0.5:
            valid[int(rng.integers(a + 1, T)) :] = False
        objects.append((f"o{i}", OBJECT_KINDS[i % 4], st, valid))
    ego = {n: rng.normal(size=T) for n in STATE}
    return _episode(T, objects, ego, **kw)


def _case(ep: Episode, d_frame: int, case_id: str = "case-1") -> Case:
    """A disengagement case holding exactly the tracks of ``ep``."""
    return Case(
        case_id=case_id,
        vehicle_id="av-1",
        net=ep.net,
        net_sha256="0" * 64,
        dt=ep.dt,
        t=ep.t,
        ego_route=("W2C",),
        disengagement_time=float(ep.t[d_frame]),
        source="synthetic",
        created_at="2025-03-01T12:00:00+00:00",
        ego=ep.ego,
        objects=ep.objects,
    ).validate()


def _at(feats: dict[str, np.ndarray], obj: int, frame: int) -> int:
    hits = np.flatnonzero((feats["object"] == obj) & (feats["frame"] == frame))
    assert hits.size == 1, f"no single sample for object {obj} at frame {frame}"
    return int(hits[0])


def _lags() -> np.ndarray:
    return 0.5 * np.arange(-4, 1)  # times of the 5 rows relative to t [s]


# ------------------------------------------------------------------------- known motions


def test_constant_velocity_gives_straight_past_and_target() -> None:
    T = 61
    car = _track(T, lambda t: (100 + 2 * t, 50 + 1 * t, np.arctan2(1, 2), 2.0, 1.0))
    f = sample_features(_episode(T, [("car", "vehicle", car, None)]))

    # c = 4 past frames need t >= 20; the target 2 frames (10 native) later needs t <= 50.
    assert f["frame"].tolist() == [20, 25, 30, 35, 40, 45, 50]
    np.testing.assert_allclose(f["time"], 0.1 * f["frame"])
    S = 7
    assert f["past"].shape == (S, 5, len(FEATURES))
    assert f["past"].dtype == np.float32
    assert f["neighbour_past"].shape == (S, 8, 5, len(FEATURES))
    assert f["kind"].shape == (S, len(KINDS))
    assert f["kind"][:, OBJECT_KINDS.index("vehicle")].tolist() == [1.0] * S
    assert f["past_mask"].all()

    want = np.zeros((5, len(FEATURES)))
    want[:, F["x"]], want[:, F["y"]] = 2 * _lags(), 1 * _lags()
    want[:, F["vx"]], want[:, F["vy"]] = 2.0, 1.0
    want[:, F["sin_yaw"]], want[:, F["cos_yaw"]] = 1 / np.sqrt(5), 2 / np.sqrt(5)
    for k in range(S):
        np.testing.assert_allclose(f["past"][k], want, atol=1e-5)
    np.testing.assert_allclose(f["target"], np.tile([2.0, 1.0], (S, 1)), atol=1e-5)  # 1 s ahead
    np.testing.assert_allclose(f["origin"][:, 0], 100 + 2 * 0.1 * f["frame"])
    assert f["target_valid"].all()

    # the only neighbour is the ego, parked far beyond the radius but always included
    assert (f["neighbour_object"][:, 0] == EGO_NEIGHBOUR).all()
    assert (f["neighbour_object"][:, 1:] == NO_NEIGHBOUR).all()
    assert f["neighbour_kind"][:, 0, EGO_KIND].tolist() == [1.0] * S
    assert not f["neighbour_kind"][:, 1:].any()
    assert not f["neighbour_mask"][:, 1:].any()
    ego_x = np.broadcast_to((-500.0 - f["origin"][:, 0])[:, None], (S, 5))
    np.testing.assert_allclose(f["neighbour_past"][:, 0, :, F["x"]], ego_x, atol=1e-4)


def test_constant_acceleration_by_backward_differences() -> None:
    T, v0, a = 61, 1.0, 1.5
    car = _track(T, lambda t: (v0 * t + 0.5 * a * t**2, 0.0, 0.0, v0 + a * t, 0.0))
    f = sample_features(_episode(T, [("car", "vehicle", car, None)]))
    for k, frame in enumerate(f["frame"]):
        t = 0.1 * frame
        x = lambda s: v0 * s + 0.5 * a * s**2  # noqa: E731
        np.testing.assert_allclose(f["past"][k, :, F["x"]], x(t + _lags()) - x(t), atol=1e-5)
        np.testing.assert_allclose(f["past"][k, :, F["vx"]], v0 + a * (t + _lags()), atol=1e-5)
        # the oldest row of the first sample is the log's frame 0: nothing earlier, so 0
        acc = np.full(5, a)
        if frame == 20:
            acc[0] = 0.0
        np.testing.assert_allclose(f["past"][k, :, F["ax"]], acc, atol=1e-5)
        np.testing.assert_allclose(f["past"][k, :, F["ay"]], 0.0, atol=1e-9)
        np.testing.assert_allclose(f["target"][k], [x(t + 1.0) - x(t), 0.0], atol=1e-4)


def test_acceleration_uses_only_the_frame_and_earlier_ones() -> None:
    """A velocity step at native frame 50 shows in the acceleration at 50, not at 45."""
    T = 81
    car = _track(
        T,
        lambda t: (
            np.where(t < 5.0 - 1e-9, 0.0, 4.0 * (t - 5.0)),
            0.0,
            0.0,
            np.where(t < 5.0 - 1e-9, 0.0, 4.0),
            0.0,
        ),
    )
    f = sample_features(_episode(T, [("car", "vehicle", car, None)]))
    at50, at45 = _at(f, 0, 50), _at(f, 0, 45)
    np.testing.assert_allclose(f["past"][at50, :, F["ax"]], [0, 0, 0, 0, 8.0], atol=1e-5)
    np.testing.assert_allclose(f["past"][at45, :, F["ax"]], 0.0, atol=1e-9)  # central diff: 4.0
    np.testing.assert_allclose(f["past"][_at(f, 0, 55), :, F["ax"]], [0, 0, 0, 8.0, 0], atol=1e-5)


def test_turning_object_in_world_and_heading_frames() -> None:
    T, r, w = 81, 10.0, 0.3
    car = _track(
        T,
        lambda t: (
            r * np.cos(w * t),
            r * np.sin(w * t),
            w * t + np.pi / 2,
            -r * w * np.sin(w * t),
            r * w * np.cos(w * t),
        ),
    )
    ep = _episode(T, [("car", "vehicle", car, None)])
    world = sample_features(ep)
    aligned = sample_features(ep, FeatureConfig(align_to_heading=True))
    assert world["frame"].tolist() == aligned["frame"].tolist() == list(range(20, 75, 5))

    pos = lambda s: np.stack([r * np.cos(w * s), r * np.sin(w * s)], -1)  # noqa: E731
    vel = lambda s: r * w * np.stack([-np.sin(w * s), np.cos(w * s)], -1)  # noqa: E731
    for k, frame in enumerate(world["frame"]):
        t = 0.1 * frame
        s = t + _lags()
        p = world["past"][k]
        np.testing.assert_allclose(p[:, [F["x"], F["y"]]], pos(s) - pos(t), atol=1e-4)
        np.testing.assert_allclose(p[:, [F["vx"], F["vy"]]], vel(s), atol=1e-4)
        acc = (vel(s) - vel(s - 0.5)) / 0.5
        if frame == 20:
            acc[0] = 0.0
        np.testing.assert_allclose(p[:, [F["ax"], F["ay"]]], acc, atol=1e-4)
        np.testing.assert_allclose(p[:, F["sin_yaw"]], np.sin(w * s + np.pi / 2), atol=1e-5)
        np.testing.assert_allclose(world["target"][k], pos(t + 1.0) - pos(t), atol=1e-4)

        # heading frame: a left turn at constant speed, whatever the time
        q = aligned["past"][k]
        np.testing.assert_allclose(
            q[-1, [F["vx"], F["vy"], F["sin_yaw"], F["cos_yaw"]]], [r * w, 0, 0, 1], atol=1e-5
        )
        np.testing.assert_allclose(q[:, F["sin_yaw"]], np.sin(w * _lags()), atol=1e-5)
        np.testing.assert_allclose(aligned["target"][k], [r * np.sin(w), r * (1 - np.cos(w))], atol=1e-4)
    for f in (world, aligned):  # both map back to where the car really is 1 s later
        np.testing.assert_allclose(
            points_to_world(f["target"], f["origin"], f["frame_yaw"]), pos(0.1 * f["frame"] + 1.0), atol=1e-4
        )
    np.testing.assert_allclose(aligned["frame_yaw"], w * 0.1 * aligned["frame"] + np.pi / 2)


def test_heading_frame_features_do_not_depend_on_where_the_world_is() -> None:
    ep = _random_episode(np.random.default_rng(3), N=5)
    a, c, s = 0.7, np.cos(0.7), np.sin(0.7)

    def move(st):
        x, y = st["x"], st["y"]
        return {
            "x": c * x - s * y + 1234.5,
            "y": s * x + c * y - 876.0,
            "yaw": st["yaw"] + a,
            "vx": c * st["vx"] - s * st["vy"],
            "vy": s * st["vx"] + c * st["vy"],
        }

    obj = ep.objects
    moved = dataclasses.replace(
        ep,
        ego=dataclasses.replace(ep.ego, **move({n: getattr(ep.ego, n) for n in STATE})),
        objects=dataclasses.replace(obj, **move({n: getattr(obj, n) for n in STATE})),
    )
    cfg = FeatureConfig(align_to_heading=True, min_past_frames=1)
    f, g = sample_features(ep, cfg, require_target=False), sample_features(moved, cfg, require_target=False)
    assert f["object"].size > 10
    for key in ("past", "neighbour_past", "target"):
        np.testing.assert_allclose(f[key], g[key], atol=2e-3, equal_nan=True)
    for key in ("past_mask", "neighbour_mask", "neighbour_object", "frame"):
        assert np.array_equal(f[key], g[key])


# ------------------------------------------------------------------------- no future leak


def test_changing_the_future_leaves_the_features_unchanged() -> None:
    rng = np.random.default_rng(7)
    ep = _random_episode(rng, T=81, N=7)
    cfg = FeatureConfig(min_past_frames=1)
    base = sample_features(ep, cfg, require_target=False)
    assert (base["neighbour_object"] >= 0).sum() > 20  # objects do meet each other
    checked = changed_targets = 0
    for t in (20, 35, 50, 60):
        future = np.arange(ep.num_frames) > t
        obj = ep.objects
        valid = np.where(future, rng.random(obj.valid.shape) < 0.7, obj.valid)
        noisy = {n: np.where(future, rng.normal(size=obj.valid.shape) * 30, getattr(obj, n)) for n in STATE}
        ego = {n: np.where(future, rng.normal(size=ep.num_frames) * 30, getattr(ep.ego, n)) for n in STATE}
        other = dataclasses.replace(
            ep,
            ego=dataclasses.replace(ep.ego, **ego),
            objects=dataclasses.replace(
                obj, **{n: np.where(valid, v, np.nan) for n, v in noisy.items()}, valid=valid
            ),
        )
        got = sample_features(other, cfg, require_target=False)
        here_a, here_b = base["frame"] == t, got["frame"] == t
        assert here_a.sum() == here_b.sum() > 0
        for key, arr in base.items():
            if key in ("target", "target_valid"):
                continue
            assert np.array_equal(arr[here_a], got[key][here_b]), f"{key} at frame {t} saw the future"
        checked += int(here_a.sum())
        changed_targets += int(
            (~np.isclose(base["target"][here_a], got["target"][here_b], equal_nan=True)).any()
        )
    assert checked > 10
    assert changed_targets > 0


# ---------------------------------------------------------------------- presence and masks


def test_objects_entering_and_leaving() -> None:
    T = 81
    valid = np.zeros(T, bool)
    valid[12:61] = True  # enters at 1.2 s, leaves after 6.0 s
    walker = _track(T, lambda t: (1.2 * t, 0.0, 0.0, 1.2, 0.0))
    ep = _episode(T, [("walker", "pedestrian", walker, valid)])

    # complete 2 s history needs frame t-20 >= 12, the target t+10 <= 60
    assert sample_features(ep)["frame"].tolist() == [35, 40, 45, 50]
    assert sample_features(ep, require_target=False)["frame"].tolist() == [35, 40, 45, 50, 55, 60]

    # masked instead: present now and in one earlier reasoning frame
    f = sample_features(ep, FeatureConfig(min_past_frames=2))
    assert f["frame"].tolist() == [20, 25, 30, 35, 40, 45, 50]
    k = _at(f, 0, 20)  # rows at native 0, 5, 10, 15, 20; present from 12
    assert f["past_mask"][k].tolist() == [False, False, False, True, True]
    assert not f["past"][k, :3].any()  # masked rows are zero, not NaN
    assert np.isfinite(f["past"]).all()
    assert np.isfinite(f["neighbour_past"]).all()
    np.testing.assert_allclose(f["past"][k, 3, [F["x"], F["vx"], F["ax"]]], [-0.6, 1.2, 0.0], atol=1e-5)
    np.testing.assert_allclose(f["past"][_at(f, 0, 25), :, F["ax"]], 0.0, atol=1e-9)
    assert f["kind_index"].tolist() == [OBJECT_KINDS.index("pedestrian")] * 7

    # absent at one native frame between reasoning frames: nothing changes; on one: dropped
    off_grid, on_grid = valid.copy(), valid.copy()
    off_grid[42], on_grid[40] = False, False
    for v, frames in ((off_grid, [35, 40, 45, 50]), (on_grid, [35])):
        assert sample_features(_episode(T, [("walker", "pedestrian", walker, v)]))["frame"].tolist() == frames
    gap = _episode(T, [("walker", "pedestrian", walker, on_grid)])
    assert sample_features(gap, require_target=False)["frame"].tolist() == [35]  # 40 sits in every later past


def test_kinds_filter_keeps_other_kinds_as_neighbours() -> None:
    T = 41
    ep = _episode(
        T,
        [
            ("car", "vehicle", _track(T, _parked(0, 0)), None),
            ("bin", "static", _track(T, _parked(3, 0)), None),
        ],
    )
    f = sample_features(ep, FeatureConfig(kinds=("vehicle",)))
    assert set(f["object"].tolist()) == {0}
    assert (f["neighbour_object"][:, 0] == 1).all()
    assert f["neighbour_kind"][:, 0, OBJECT_KINDS.index("static")].tolist() == [1.0] * f["object"].size


# ------------------------------------------------------------------------------ neighbours


def _crowd(ego_xy: tuple[float, float]) -> Episode:
    T = 41
    blink = np.ones(T, bool)
    blink[20] = False  # absent at the reasoning frame t = 20 only
    objects = [
        ("A", "vehicle", _track(T, _parked(0, 0)), None),
        ("B", "pedestrian", _track(T, _parked(5, 0)), None),
        ("C", "cyclist", _track(T, _parked(0, -3)), None),
        ("D", "vehicle", _track(T, _parked(25, 0)), None),  # beyond the 20 m radius
        ("E", "static", _track(T, _parked(12, 0)), None),
        ("F", "vehicle", _track(T, _parked(1, 1)), blink),
    ]
    return _episode(T, objects, _track(T, _parked(*ego_xy)))


def test_neighbours_nearest_first_with_the_ego_and_within_the_radius() -> None:
    A, B, C, E, Fo = 0, 1, 2, 4, 5
    f = sample_features(_crowd((30.0, 0.0)), require_target=False, frames=[20, 25])
    k = _at(f, A, 20)
    assert f["neighbour_object"][k].tolist() == [C, B, E, EGO_NEIGHBOUR, *[NO_NEIGHBOUR] * 4]
    cur = f["neighbour_past"][k, :, -1]
    np.testing.assert_allclose(cur[:4, [F["x"], F["y"]]], [[0, -3], [5, 0], [12, 0], [30, 0]], atol=1e-6)
    assert f["neighbour_mask"][k].tolist() == [[True] * 5] * 4 + [[False] * 5] * 4
    assert [int(np.argmax(v)) for v in f["neighbour_kind"][k, :4]] == [
        KINDS.index("cyclist"),
        KINDS.index("pedestrian"),
        KINDS.index("static"),
        EGO_KIND,
    ]
    # F is absent at t = 20 but back at 25: then the nearest, with its row at 20 masked
    k25 = _at(f, A, 25)
    assert f["neighbour_object"][k25, 0] == Fo
    assert f["neighbour_mask"][k25, 0].tolist() == [True, True, True, False, True]
    assert not (f["object"][f["frame"] == 20] == Fo).any()
    assert not (f["neighbour_object"] == f["object"][:, None]).any()  # never its own neighbour

    # K = 3: the ego keeps its slot, the two nearest objects take the others
    f3 = sample_features(
        _crowd((30.0, 0.0)), FeatureConfig(max_neighbours=3), require_target=False, frames=[20]
    )
    assert f3["neighbour_object"][_at(f3, A, 20)].tolist() == [C, B, EGO_NEIGHBOUR]
    near = sample_features(
        _crowd((4.0, 0.0)), FeatureConfig(max_neighbours=3), require_target=False, frames=[20]
    )
    assert near["neighbour_object"][_at(near, A, 20)].tolist() == [C, EGO_NEIGHBOUR, B]
    # distances never decrease along the slots, for every sample
    d = np.hypot(f["neighbour_past"][..., -1, F["x"]], f["neighbour_past"][..., -1, F["y"]])
    d = np.where(f["neighbour_mask"][..., -1], d, np.inf)
    assert np.array_equal(np.sort(d, axis=1), d)


# -------------------------------------------------------------------- cases and episodes


def test_case_and_episode_give_identical_features() -> None:
    ep = _random_episode(np.random.default_rng(11), T=71, N=6)
    case = _case(ep, d_frame=55)
    cfg = FeatureConfig(min_past_frames=3)
    a, b = sample_features(ep, cfg), sample_features(case, cfg)
    assert a["object"].size > 5
    assert a.keys() == b.keys()
    for key in a:
        assert np.array_equal(a[key], b[key], equal_nan=a[key].dtype.kind == "f"), key

    full = case_features(case, cfg)  # d = frame 55 is on the 5-frame grid from 0
    same = sample_features(ep, cfg, require_target=False)
    for key in same:
        assert np.array_equal(full[key], same[key], equal_nan=same[key].dtype.kind == "f"), key
    assert full["case_id"].tolist() == ["case-1"] * full["object"].size
    assert full["object_id"].tolist() == [ep.objects.ids[i] for i in full["object"]]
    last = full["frame"] > 70 - 10
    assert not full["target_valid"][last].any()
    assert np.isnan(full["target"][last]).all()
    assert full["target_valid"][~last].any()

    shifted = case_features(_case(ep, d_frame=33), cfg)  # frames aligned on d instead
    assert set((shifted["frame"] % 5).tolist()) == {3}
    assert 33 in shifted["frame"]


# -------------------------------------------------------------------------------- dataset


def test_dataset_is_split_by_episode_and_deterministic(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    eps = []
    for worker, numbers in ((0, [0, 2, 4, 6, 8, 10]), (1, [1, 3, 5, 7])):
        with HistoryWriter(tmp_path, worker=worker, episodes_per_shard=3) as writer:
            for n in numbers:
                ep = _random_episode(rng, T=51, N=4, episode=n, worker=worker)
                writer.add(ep)
                eps.append(ep)

    ds = build_history_dataset(tmp_path, val_fraction=0.3, seed=0, progress=False)
    train, val = {tuple(k) for k in ds.train_episodes.tolist()}, {tuple(k) for k in ds.val_episodes.tolist()}
    assert len(val) == 3
    assert len(train) == 7
    assert not train & val
    assert train | val == {(e.episode, e.worker) for e in eps}
    for side, keys in ((ds.train, train), (ds.val, val)):
        assert {
            (e, w) for e, w in zip(side["episode"].tolist(), side["worker"].tolist(), strict=True)
        } <= keys
        assert side["target_valid"].all()
        for key in MODEL_KEYS:
            assert side[key].dtype in (np.float32, np.bool_), key
    assert ds.train["object"].size > 0
    assert ds.val["object"].size > 0

    # the samples are those of each episode as read back (float32 in the shards)
    reader = HistoryReader(tmp_path)
    for i in range(len(reader)):
        ep = reader.load(i)
        side = ds.val if (ep.episode, ep.worker) in val else ds.train
        mine = (side["episode"] == ep.episode) & (side["worker"] == ep.worker)
        want = sample_features(ep)
        for key in ("past", "neighbour_past", "target", "object", "frame"):
            assert np.array_equal(side[key][mine], want[key]), key

    again = build_history_dataset(HistoryReader(tmp_path), val_fraction=0.3, seed=0, progress=False)
    assert np.array_equal(again.val_episodes, ds.val_episodes)
    for key in ds.train:
        assert np.array_equal(again.train[key], ds.train[key], equal_nan=True)
    other = build_history_dataset(tmp_path, val_fraction=0.3, seed=1, progress=False)
    assert {tuple(k) for k in other.val_episodes.tolist()} != val
    assert ds.summary()["val"]["episodes"] == 3

    # the split does not depend on the order episodes are listed in
    keys = np.array(sorted(train | val))
    is_val = split_episodes(keys, 0.3, seed=0)
    assert {tuple(k) for k in keys[is_val].tolist()} == val
    perm = np.random.default_rng(0).permutation(len(keys))
    assert np.array_equal(split_episodes(keys[perm], 0.3, seed=0), is_val[perm])

    with pytest.raises(ConfigError, match="roundabout"):
        build_history_dataset(tmp_path, net="roundabout", progress=False)
    with pytest.raises(ConfigError, match=r"val_fraction = 1\.0"):
        build_history_dataset(tmp_path, val_fraction=1.0, progress=False)


# ------------------------------------------------------------------------ config and edges


def test_config_checks_name_the_field_and_value() -> None:
    cases = [
        ({"frame_step": 0}, "frame_step = 0"),
        ({"past_frames": -1}, "past_frames = -1"),
        ({"gamma": 1.5}, "gamma = 1.5"),
        ({"neighbour_radius_m": -2.0}, "neighbour_radius_m = -2.0"),
        ({"max_neighbours": 0}, "max_neighbours = 0"),
        ({"min_past_frames": 6}, "min_past_frames = 6"),
        ({"kinds": ("tram",)}, "kinds = \\['tram'\\]"),
        ({"align_to_heading": "yes"}, "align_to_heading = 'yes'"),
    ]
    for kwargs, message in cases:
        with pytest.raises(ConfigError, match=message):
            FeatureConfig(**kwargs)
    cfg = FeatureConfig(past_frames=6, kinds=("vehicle", "cyclist"))
    assert FeatureConfig.from_json(cfg.to_json()) == cfg
    assert cfg.rows == cfg.required_past == 7
    assert cfg.frame_s == pytest.approx(0.5)
    with pytest.raises(ConfigError, match="radius"):
        FeatureConfig.from_json({"radius": 3})

    ep = _random_episode(np.random.default_rng(1))
    with pytest.raises(ConfigError, match=r"dt mismatch: episode 0 \(worker 0\) has dt = 0.1"):
        sample_features(ep, FeatureConfig(dt=0.05))
    with pytest.raises(ConfigError, match="frames"):
        sample_features(ep, frames=[10, 5])


def test_no_objects_gives_empty_arrays_of_the_right_shape() -> None:
    cfg = FeatureConfig(past_frames=2, max_neighbours=3)
    for f in (sample_features(_episode(30, []), cfg), case_features(_case(_episode(30, []), 29), cfg)):
        assert f["past"].shape == (0, 3, len(FEATURES))
        assert f["neighbour_past"].shape == (0, 3, 3, len(FEATURES))
        assert f["target"].shape == (0, 2)
    # an ego-only crowd: one object, its only neighbour the ego
    one = sample_features(_episode(30, [("car", "vehicle", _track(30, _parked(1, 2)), None)]), cfg)
    assert one["neighbour_object"][:, 0].tolist() == [EGO_NEIGHBOUR] * one["object"].size


# ------------------------------------------------------------------------------------ jumps


def test_a_jump_splits_a_track_into_pieces() -> None:
    from drarl_sumo.reasoning.features import track_pieces

    T = 10
    x = np.arange(T, dtype=float)  # 1 m per frame
    x[6:] += 600.0  # a teleport between frames 5 and 6
    xy = np.stack([x, np.zeros(T)], axis=-1)[None]
    valid = np.ones((1, T), bool)
    np.testing.assert_array_equal(track_pieces(xy, valid, 7.0)[0], [0] * 6 + [1] * 4)
    # a gap of 3 frames allows 3 frames' worth of motion: 15 m over 3 frames is no jump at 7 m/frame
    xy2 = np.stack([np.array([0.0, 1.0, 0.0, 0.0, 16.0, 17.0]), np.zeros(6)], axis=-1)[None]
    valid2 = np.array([[True, True, False, False, True, True]])
    np.testing.assert_array_equal(track_pieces(xy2, valid2, 7.0)[0], [0] * 6)
    np.testing.assert_array_equal(track_pieces(xy2, valid2, 4.0)[0], [0, 0, 0, 0, 1, 1])


def test_no_sample_spans_a_jump() -> None:
    T = 61

    def teleporting(t):
        x = 1.0 * t + np.where(t >= 3.0, 600.0, 0.0)  # walks at 1 m/s, then jumps 600 m at 3 s
        return x, np.zeros_like(t), 0.0, 1.0, 0.0

    ep = _episode(T, [("p", "pedestrian", _track(T, teleporting), None)])
    feats = sample_features(ep, FeatureConfig())
    jump_t = 3.0
    t = feats["time"]
    assert t.size > 0
    assert not np.any((t < jump_t) & (t + 1.0 >= jump_t))  # no target across the jump
    assert not np.any((t >= jump_t) & (t - 2.0 < jump_t))  # no past row across it
    assert np.all(np.abs(feats["target"][:, 0]) < 2.0)  # 1 s at 1 m/s, never 600 m
    # after the jump the object starts afresh: its first full-history sample is 2 s later
    after = feats["time"][feats["time"] >= jump_t]
    assert after.min() == pytest.approx(jump_t + 2.0)
    # a faster limit than the jump keeps the track whole
    whole = sample_features(ep, FeatureConfig(max_speed_mps=1e4))
    assert (np.abs(whole["target"][:, 0]) > 500).any()
