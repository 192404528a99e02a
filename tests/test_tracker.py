"""The tracker of id-less detections (issue 16, item 3) on synthetic detections with known tracks."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from drarl_sumo.errors import ConfigError
from drarl_sumo.fleetlogs.tracker import Detections, TrackerConfig, track

HZ = 20.0


def _scene(seconds: float = 12.0, crossing: bool = False):
    """Ground-truth paths ``(n_objects, n_frames, 4)`` (x, y, vx, vy) at 20 Hz: two cars in
    lanes 3.5 m apart, a pedestrian, a parked car, a cyclist that turns; ``crossing``: the two
    pedestrians' paths cross."""
    t = np.arange(0.0, seconds, 1.0 / HZ)
    paths = []

    def line(x0, y0, vx, vy):
        return np.stack([x0 + vx * t, y0 + vy * t, np.full_like(t, vx), np.full_like(t, vy)], axis=1)

    paths.append(line(0.0, 0.0, 10.0, 0.0))
    paths.append(line(5.0, 3.5, 8.0, 0.0))
    paths.append(line(30.0, -6.0, 0.0, 1.2))
    paths.append(line(60.0, -4.0, 0.0, 0.0))
    angle = 0.15 * t
    paths.append(np.stack([20 + 30 * np.sin(angle), 10 + 30 * (1 - np.cos(angle)),
                           4.5 * np.cos(angle), 4.5 * np.sin(angle)], axis=1))  # fmt: skip
    if crossing:
        paths.append(line(36.0, -6.0, -1.0, 1.0))  # crosses the pedestrian above at t = 3 s
    return t, np.stack(paths)


def _detections(t, truth, rng, *, miss=0.05, clutter=0.2, pos_std=0.15, vel_std=0.3, velocities=True):
    frames, labels = [], []
    for k, tk in enumerate(t):
        seen = [i for i in range(len(truth)) if rng.random() >= miss]
        xy = truth[seen, k, :2] + rng.normal(scale=pos_std, size=(len(seen), 2))
        vxy = truth[seen, k, 2:] + rng.normal(scale=vel_std, size=(len(seen), 2))
        lab = list(seen)
        for _ in range(rng.poisson(clutter)):  # false detections anywhere in the area
            xy = np.vstack([xy, rng.uniform([-10, -20], [150, 40])])
            vxy = np.vstack([vxy, rng.normal(size=2)])
            lab.append(-1)
        order = rng.permutation(len(lab))  # the detector lists objects in no fixed order
        frames.append(Detections(float(tk), xy[order], vxy[order] if velocities else None))
        labels.append(np.asarray(lab)[order])
    return frames, labels


def _metrics(frames, labels, tracks, n_objects):
    owner = {}
    for tr in tracks:
        for tk, j in zip(tr.t, tr.detection, strict=True):
            owner[(tk, j)] = tr.track_id
    switches = dict.fromkeys(range(n_objects), 0)
    last: dict[int, int] = {}
    tracked = total = 0
    track_truth: dict[int, Counter] = {}
    for frame, lab in zip(frames, labels, strict=True):
        for j, truth in enumerate(lab.tolist()):
            tid = owner.get((frame.t, j))
            if tid is not None:
                track_truth.setdefault(tid, Counter())[truth] += 1
            if truth < 0:
                continue
            total += 1
            if tid is None:
                continue
            tracked += 1
            if truth in last and last[truth] != tid:
                switches[truth] += 1
            last[truth] = tid
    false_tracks = sum(1 for c in track_truth.values() if c.most_common(1)[0][0] == -1)
    return switches, tracked / total, false_tracks


@pytest.mark.parametrize("velocities", [True, False], ids=["with velocities", "positions only"])
def test_separate_objects_keep_their_ids_through_misses_and_clutter(velocities):
    t, truth = _scene()
    frames, labels = _detections(t, truth, np.random.default_rng(0), velocities=velocities)
    tracks = track(frames)
    switches, coverage, false_tracks = _metrics(frames, labels, tracks, len(truth))
    assert switches == dict.fromkeys(range(len(truth)), 0)
    assert coverage > 0.99
    assert false_tracks == 0  # clutter never survives confirm_hits
    assert len(tracks) == len(truth)
    # the filtered states follow the truth (the cars' speed to within 0.3 m/s at the end)
    car = next(tr for tr in tracks if abs(tr.states()[0, 1]) < 1.0 and tr.states()[0, 0] < 2.0)
    assert car.states()[-1, 2] == pytest.approx(10.0, abs=0.3)


def test_crossing_paths_id_switches_are_counted():
    """Two pedestrians whose paths cross: with the log's velocities no id swaps (5 seeds); from
    positions alone a few do, near the crossing or where clutter falls beside a track (counted:
    README "Real logs in")."""
    with_v, without_v = [], []
    for seed in range(5):
        t, truth = _scene(crossing=True)
        for velocities, out in ((True, with_v), (False, without_v)):
            frames, labels = _detections(t, truth, np.random.default_rng(seed), velocities=velocities)
            switches, coverage, false_tracks = _metrics(frames, labels, track(frames), len(truth))
            out.append(sum(switches.values()))
            assert coverage > 0.99
            assert false_tracks == 0
    assert with_v == [0] * 5
    assert sum(without_v) <= 6  # 6 objects x 12 s x 5 seeds


def test_a_track_missed_too_long_ends_and_a_new_one_starts():
    t, truth = _scene(seconds=6.0)
    frames, _ = _detections(t, truth[:1], np.random.default_rng(2), miss=0.0, clutter=0.0)
    gap = [f for f in frames if not 2.0 <= f.t < 3.0]  # the car unseen for 1 s
    tracks = track(gap, TrackerConfig(max_missed_s=0.5))
    assert len(tracks) == 2
    assert tracks[0].t[-1] < 2.0
    assert tracks[1].t[0] >= 3.0


def test_bad_input_is_refused():
    with pytest.raises(ConfigError, match="does not come after"):
        track([Detections(1.0, np.zeros((1, 2))), Detections(1.0, np.zeros((1, 2)))])
    with pytest.raises(ConfigError, match="velocities"):
        track([Detections(1.0, np.zeros((2, 2)), np.zeros((1, 2)))])
    with pytest.raises(ConfigError, match="gate"):
        TrackerConfig(gate=0)
