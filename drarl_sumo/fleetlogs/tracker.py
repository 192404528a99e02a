"""Tracks from detections without ids: a constant-velocity Kalman filter per track, and each
frame's detections assigned to the predicted tracks by ``scipy.optimize.linear_sum_assignment``.

A perception log (the DCARL field logs, ``../shared/data/dcarl_field``) lists per frame the
position (and often the velocity) of every detected object, with no id that holds from one
frame to the next. :func:`track` gives them ids:

1. every track is predicted to the frame's time (state ``x, y, vx, vy``; white-acceleration
   process noise ``accel_std_mps2``);
2. the cost of a (track, detection) pair is the squared Mahalanobis distance of the detection's
   position from the track's predicted position; pairs beyond the gate (``gate``, 9.21: the
   99 % point of chi-square with 2 degrees of freedom) cannot be matched;
3. the assignment of least total cost is taken (Hungarian method), each matched track is
   updated with its detection (position, and velocity when the log has it);
4. a detection left over starts a track; a track unmatched for more than ``max_missed_s`` ends;
   tracks with fewer than ``confirm_hits`` updates are dropped as clutter.

Pitfall: a gate on the position alone, not on the full state: a log's velocities are the
detector's own estimate and jump when it re-detects an object, which would break a track that
the positions continue.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from drarl_sumo.errors import ConfigError, int_at_least

#: Cost of a pair outside the gate (never chosen when a feasible pair exists).
_INFEASIBLE = 1e9


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker settings (units in the names).

    Attributes:
        gate: largest squared Mahalanobis distance of a matched detection (99 % of chi2, 2 dof).
        max_missed_s: a track not matched for longer than this ends [s].
        confirm_hits: updates a track needs to be kept.
        position_std_m: detection position noise [m].
        velocity_std_mps: detection velocity noise [m/s] (when the detections have velocities).
        accel_std_mps2: white-acceleration process noise [m/s^2].
        init_speed_std_mps: velocity uncertainty of a new track without a measured velocity [m/s].
    """

    gate: float = 9.21
    max_missed_s: float = 0.6
    confirm_hits: int = 3
    position_std_m: float = 0.3
    velocity_std_mps: float = 0.8
    accel_std_mps2: float = 3.0
    init_speed_std_mps: float = 5.0

    def __post_init__(self) -> None:
        for name in ("gate", "max_missed_s", "position_std_m", "velocity_std_mps", "accel_std_mps2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0):
                raise ConfigError(f"TrackerConfig.{name} = {value!r} (must be > 0)")
        int_at_least("TrackerConfig.confirm_hits", self.confirm_hits, 1)


@dataclass(frozen=True)
class Detections:
    """One perception frame: time [s], positions ``(M, 2)`` [m], velocities ``(M, 2)`` [m/s] or None."""

    t: float
    xy: np.ndarray
    vxy: np.ndarray | None = None


@dataclass
class Track:
    """One object's filtered states at the frames it was detected.

    Attributes:
        track_id: 0, 1, ... in order of creation.
        t: frame times [s]; ``state``: ``(x, y, vx, vy)`` after each update; ``detection``: the
        index of the detection in its frame.
    """

    track_id: int
    t: list[float] = field(default_factory=list)
    state: list[np.ndarray] = field(default_factory=list)
    detection: list[int] = field(default_factory=list)
    _x: np.ndarray = field(default_factory=lambda: np.zeros(4))
    _P: np.ndarray = field(default_factory=lambda: np.eye(4))
    _t_last: float = 0.0

    def states(self) -> np.ndarray:
        """``(K, 4)`` filtered states."""
        return np.asarray(self.state, dtype=np.float64).reshape(-1, 4)


def _predict(x: np.ndarray, P: np.ndarray, dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    g = np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]]) * q**2
    Q = np.zeros((4, 4))
    Q[np.ix_([0, 2], [0, 2])] = g
    Q[np.ix_([1, 3], [1, 3])] = g
    return F @ x, F @ P @ F.T + Q


def _update(x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    H = np.eye(4)[: len(z)]
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    return x + K @ (z - H @ x), (np.eye(4) - K @ H) @ P


def _assign(predicted: list[tuple[np.ndarray, np.ndarray]], xy: np.ndarray, r_pos: float, gate: float):
    """``(track index, detection index)`` pairs of least total cost inside the gate."""
    cost = np.full((len(predicted), len(xy)), _INFEASIBLE)
    for i, (x, P) in enumerate(predicted):
        S_inv = np.linalg.inv(P[:2, :2] + r_pos * np.eye(2))
        d = xy - x[:2]
        cost[i] = np.einsum("mi,ij,mj->m", d, S_inv, d)
    cost[cost > gate] = _INFEASIBLE
    if not cost.size:
        return []
    rows, cols = linear_sum_assignment(cost)
    return [(i, j) for i, j in zip(rows.tolist(), cols.tolist(), strict=True) if cost[i, j] < _INFEASIBLE]


def _record(tr: Track, t: float, x: np.ndarray, P: np.ndarray, j: int) -> None:
    tr._x, tr._P, tr._t_last = x, P, t
    tr.t.append(t)
    tr.state.append(x.copy())
    tr.detection.append(j)


def _frame_arrays(k: int, frame: Detections, t_prev: float) -> tuple[np.ndarray, np.ndarray | None]:
    xy = np.asarray(frame.xy, dtype=np.float64).reshape(-1, 2)
    vxy = None if frame.vxy is None else np.asarray(frame.vxy, dtype=np.float64).reshape(-1, 2)
    if vxy is not None and len(vxy) != len(xy):
        raise ConfigError(f"frame {k}: {len(xy)} positions but {len(vxy)} velocities")
    if not frame.t > t_prev:
        raise ConfigError(f"frame {k}: t = {frame.t!r} does not come after {t_prev!r}")
    return xy, vxy


def track(frames: Sequence[Detections], config: TrackerConfig | None = None) -> list[Track]:
    """Tracks of a sequence of detection frames (times increasing), confirmed ones only.

    Raises:
        ConfigError: times not increasing, or a frame's arrays of the wrong shape.
    """
    cfg = config or TrackerConfig()
    r_pos, r_vel = cfg.position_std_m**2, cfg.velocity_std_mps**2
    live: list[Track] = []
    done: list[Track] = []
    t_prev = -np.inf
    for k, frame in enumerate(frames):
        xy, vxy = _frame_arrays(k, frame, t_prev)
        t_prev = frame.t
        # end the tracks missed for too long, predict the others to this frame
        done += [tr for tr in live if frame.t - tr._t_last > cfg.max_missed_s]
        live = [tr for tr in live if frame.t - tr._t_last <= cfg.max_missed_s]
        predicted = [_predict(tr._x, tr._P, frame.t - tr._t_last, cfg.accel_std_mps2) for tr in live]
        matched = set()
        for i, j in _assign(predicted, xy, r_pos, cfg.gate):
            if vxy is None:
                z, R = xy[j], r_pos * np.eye(2)
            else:
                z, R = np.concatenate([xy[j], vxy[j]]), np.diag([r_pos, r_pos, r_vel, r_vel])
            _record(live[i], frame.t, *_update(*predicted[i], z, R), j)
            matched.add(j)
        for j in sorted(set(range(len(xy))) - matched):  # a new track for each detection left
            tr = Track(len(done) + len(live))
            v_var = cfg.init_speed_std_mps**2 if vxy is None else r_vel
            x0 = np.concatenate([xy[j], np.zeros(2) if vxy is None else vxy[j]])
            _record(tr, frame.t, x0, np.diag([r_pos, r_pos, v_var, v_var]), j)
            live.append(tr)
    done += live
    kept = [tr for tr in done if len(tr.t) >= cfg.confirm_hits]
    return sorted(kept, key=lambda tr: tr.track_id)
