"""The trajectory predictor's samples (paper §IV-B, "Historical Trajectory Generation").

DRARL's predictor ``N_D`` learns ``p(o_i^{t+gamma} | s^{t-c:t})`` on the RL agent's history
*D* (:mod:`drarl_sumo.history`); the reasoning then runs it on disengagement cases and asks
whether an object really went where the history says it could. Both sides must see exactly
the same features, so everything here works on a :class:`TrackView` (frame times, ego track,
object tracks) that an :class:`~drarl_sumo.history.Episode` and a
:class:`~drarl_sumo.cases.Case` both give.

A *sample* is one object ``i`` at one *reasoning frame* ``t`` (every ``frame_step``-th native
frame, 0.5 s at the defaults):

* its own states at the ``c + 1`` reasoning frames ``t - c, ..., t`` (``c = past_frames``; the
  last row is the current frame) and its kind;
* the states of up to ``K`` neighbours over the same frames: the ego (always, whatever its
  distance) and the nearest other objects that are present at ``t`` within
  ``neighbour_radius_m`` of the object, all nearest first. Tracks without an ego (a
  :class:`TrackView` with ``ego=None``, e.g. a pedestrian benchmark) give all ``K`` slots to
  other objects;
* the target: the object's displacement ``gamma`` reasoning frames later.

Per-frame features (:data:`FEATURES`), in the sample's *local frame*: origin at the object's
position at ``t``; axes parallel to the world's (default) or, with ``align_to_heading``,
+x along the object's heading at ``t``:

    ``x, y`` position [m]; ``vx, vy`` velocity [m/s]; ``ax, ay`` acceleration [m/s^2];
    ``sin_yaw, cos_yaw`` of the heading (world heading, or relative to the heading at ``t``).

Neighbours use the same frame (the sample object's), so their positions are relative to it
and their velocities are their own. World-parallel axes are the default because the
predictor sees no map: the absolute direction is what tells it which way traffic flows on
the networks the agent trained on. :func:`points_to_world` maps local points back.

**No future leaks into the present.** Velocities are the logged ``vx, vy`` (both the case and
the history formats require them wherever an object is present). Accelerations are backward
differences of the velocity over one reasoning frame, ``a_k = (v_k - v_{k-1}) / (frame_step *
dt)``, using the reasoning frame before ``t - c`` for the oldest row; where that earlier frame
is absent (or before the log starts) the acceleration is 0. Central differences
(``np.gradient``) would put ``v_{k+1}`` into the features at ``k``: that is the bug that
inflated Trajectron++'s published numbers (StanfordASL/Trajectron-plus-plus issues #26, #40,
#53), and here it would make the OOD test overconfident, since the "prediction" would already
have seen where the object went. Every feature at ``t`` depends only on native frames ``<= t``;
only ``target`` looks ahead.

**Presence.** Only reasoning frames are read: an object absent at a native frame in between
changes nothing. A sample needs the object present at ``t`` and in at least
``min_past_frames`` of its ``c + 1`` rows (default: all of them, so an object that entered
less than ``c`` frames ago gives no sample); the rows where it is absent are masked
(``past_mask`` False, features 0). For training, the target frame must exist and hold the
object; for a case (:func:`case_features`) every frame gets a sample and ``target_valid``
says whether the real position at ``t + gamma`` is known (it is not for the last ``gamma``
frames of the log). Masked entries are 0, never NaN, so arrays go to torch as they are.

Pure numpy (plus tqdm for the progress bar); no SUMO, no torch.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drarl_sumo.cases import (
    DT_TOLERANCE_S,
    OBJECT_KINDS,
    Case,
    CaseLimits,
    EgoTrack,
    ObjectTracks,
    validate_ego_track,
    validate_object_tracks,
)
from drarl_sumo.errors import CaseFormatError, ConfigError, int_at_least
from drarl_sumo.history import STATE_FIELDS, Episode, HistoryReader, _to_frame
from drarl_sumo.progress import bar_disable
from drarl_sumo.sim.netgeom import MAP_LAYERS

#: Per-frame feature layout of ``past`` and ``neighbour_past`` (last axis).
FEATURES = ("x", "y", "vx", "vy", "ax", "ay", "sin_yaw", "cos_yaw")
#: Kinds of the one-hot ``kind`` / ``neighbour_kind`` columns: the object kinds, then the ego.
KINDS = (*OBJECT_KINDS, "ego")
EGO_KIND = KINDS.index("ego")
#: ``neighbour_object`` value of the ego's slot.
EGO_NEIGHBOUR = -1
#: ``neighbour_object`` value of an empty slot.
NO_NEIGHBOUR = -2
#: The map patch array of a sample (only with ``FeatureConfig.map_cells > 0``): (S, C, G, G) uint8,
#: the covered share of each cell in 255ths.
MAP_KEY = "map"
#: The arrays a predictor trains on (all float32 or bool), in a fixed order for TensorDataset.
MODEL_KEYS = (
    "past",
    "past_mask",
    "kind",
    "neighbour_past",
    "neighbour_mask",
    "neighbour_kind",
    "target",
)

_CHUNK = 4096  # samples per neighbour-search block: bounds the (chunk, N) distance matrix


# ==================================================================================== config


@dataclass(frozen=True)
class FeatureConfig:
    """How tracks become predictor samples; saved next to every predictor checkpoint.

    Attributes:
        dt: native frame step the tracks must have [s].
        frame_step: native frames per reasoning frame (5: 0.5 s frames, paper §VI).
        past_frames: ``c``, reasoning frames of history before ``t``; a sample has
            ``c + 1`` rows ``t - c .. t`` (4: 2 s of history).
        gamma: reasoning frames ahead of ``t`` that the target lies (2: 1 s, the paper's
            human reaction time).
        neighbour_radius_m: other objects farther than this from the object at ``t`` are not
            neighbours [m]; the ego is a neighbour at any distance.
        max_neighbours: ``K``, neighbour slots per sample (>= 1), one of them the ego's
            (unless the tracks have no ego).
        min_past_frames: rows (of ``c + 1``, the current one included) in which the object
            must be present; ``None`` means all ``c + 1``.
        kinds: kinds of the objects that get samples (every kind is a neighbour).
        align_to_heading: rotate the local frame so that +x is the object's heading at ``t``
            (default False: world-parallel axes).
        map_cells: side ``G`` of the map patch around the object at ``t`` (0: no map). The
            patch is a ``G x G`` grid of ``map_cell_m`` cells centred on the object, in the
            local frame, holding the share of each cell covered by each layer of
            :data:`~drarl_sumo.sim.netgeom.MAP_LAYERS` (lanes, junctions, walkable areas,
            crossings) of the tracks' net.
        map_cell_m: side of a map cell [m].
        max_speed_mps: a track that moves faster than this between two logged frames has
            jumped (a tracker id switch, a SUMO teleport): its frames before and after the jump
            are treated as two objects, so no sample spans it [m/s].
    """

    dt: float = 0.1
    frame_step: int = 5
    past_frames: int = 4
    gamma: int = 2
    neighbour_radius_m: float = 20.0
    max_neighbours: int = 8
    min_past_frames: int | None = None
    kinds: tuple[str, ...] = OBJECT_KINDS
    align_to_heading: bool = False
    map_cells: int = 0
    map_cell_m: float = 2.0
    max_speed_mps: float = 70.0

    def __post_init__(self) -> None:
        for name, minimum in (
            ("frame_step", 1),
            ("past_frames", 0),
            ("gamma", 1),
            ("max_neighbours", 1),
            ("map_cells", 0),
        ):
            object.__setattr__(
                self, name, int_at_least(f"FeatureConfig.{name}", getattr(self, name), minimum)
            )
        for name in ("dt", "neighbour_radius_m", "map_cell_m", "max_speed_mps"):
            value = getattr(self, name)
            ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
            if not ok or not math.isfinite(value) or value <= 0:
                raise ConfigError(f"FeatureConfig.{name} = {value!r} (must be a finite number > 0)")
            object.__setattr__(self, name, float(value))
        if self.min_past_frames is not None:
            m = int_at_least("FeatureConfig.min_past_frames", self.min_past_frames, 1)
            if m > self.past_frames + 1:
                raise ConfigError(
                    f"FeatureConfig.min_past_frames = {m} (must be <= past_frames + 1 = "
                    f"{self.past_frames + 1})"
                )
            object.__setattr__(self, "min_past_frames", m)
        if isinstance(self.kinds, str):
            raise ConfigError(f"FeatureConfig.kinds = {self.kinds!r} (expected a list of kinds)")
        kinds = tuple(self.kinds)
        unknown = [k for k in kinds if k not in OBJECT_KINDS]
        if not kinds or unknown or len(set(kinds)) != len(kinds):
            raise ConfigError(
                f"FeatureConfig.kinds = {list(kinds)!r} (must be distinct kinds out of "
                f"{', '.join(OBJECT_KINDS)}, at least one)"
            )
        object.__setattr__(self, "kinds", kinds)
        if not isinstance(self.align_to_heading, (bool, np.bool_)):
            raise ConfigError(f"FeatureConfig.align_to_heading = {self.align_to_heading!r} (expected a bool)")
        object.__setattr__(self, "align_to_heading", bool(self.align_to_heading))

    @property
    def frame_s(self) -> float:
        """Duration of one reasoning frame [s]."""
        return self.frame_step * self.dt

    @property
    def map_shape(self) -> tuple[int, int, int]:
        """``(layers, G, G)`` of a sample's ``"map"`` (no map: ``map_cells`` is 0)."""
        return (len(MAP_LAYERS), self.map_cells, self.map_cells)

    @property
    def rows(self) -> int:
        """``c + 1``, rows of past per sample."""
        return self.past_frames + 1

    @property
    def required_past(self) -> int:
        """Rows in which a sample's object must be present (``min_past_frames`` resolved)."""
        return self.rows if self.min_past_frames is None else self.min_past_frames

    def to_json(self) -> dict[str, Any]:
        """The config as a JSON-able dict (:meth:`from_json` reads it back)."""
        d = asdict(self)
        d["kinds"] = list(self.kinds)
        return d

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> FeatureConfig:
        """A config from a dict (JSON or a TOML table); unknown keys are an error.

        Raises:
            ConfigError: an unknown key or a bad value (named).
        """
        unknown = sorted(set(data) - set(cls.__dataclass_fields__))
        if unknown:
            raise ConfigError(f"unknown FeatureConfig fields: {unknown}")
        values = dict(data)
        if "kinds" in values and isinstance(values["kinds"], list):
            values["kinds"] = tuple(values["kinds"])
        return cls(**values)


# ================================================================================ track view


@dataclass(frozen=True, eq=False)
class TrackView:
    """The part of an episode or a case that features are made of.

    Attributes:
        name: what the tracks come from, for error messages (``"episode 7 (worker 0)"``).
        t: (T,) frame times [s], step ``dt``.
        dt: native frame step [s].
        ego: the ego's track, T frames (always present); None for tracks without an ego
            (no neighbour slot is then kept for it).
        objects: the N surrounding objects over T frames.
        net: the SUMO network the tracks are on (needed for map patches); None if unknown.

    Raises:
        CaseFormatError: shapes or values are inconsistent (the message names the field).
    """

    name: str
    t: np.ndarray
    dt: float
    ego: EgoTrack | None
    objects: ObjectTracks
    net: str | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=np.float64)
        if t.ndim != 1 or t.shape[0] == 0:
            raise CaseFormatError(f"bad field: {self.name}: t has shape {t.shape}, expected (T,) with T >= 1")
        object.__setattr__(self, "t", t)
        dt = float(self.dt)
        if not (math.isfinite(dt) and dt > 0):
            raise CaseFormatError(f"bad field: {self.name}: dt = {dt!r} (must be finite and > 0)")
        object.__setattr__(self, "dt", dt)
        T = t.shape[0]
        if self.ego is not None:
            validate_ego_track(self.ego, T)
        validate_object_tracks(self.objects, T, CaseLimits(max_objects=10**9), allow_never_valid=True)

    @property
    def num_frames(self) -> int:
        """T, the number of native frames."""
        return int(self.t.shape[0])

    @classmethod
    def from_episode(cls, ep: Episode) -> TrackView:
        """The tracks of a history episode."""
        return cls(f"episode {ep.episode} (worker {ep.worker})", ep.t, ep.dt, ep.ego, ep.objects, ep.net)

    @classmethod
    def from_case(cls, case: Case) -> TrackView:
        """The tracks of a disengagement case."""
        return cls(f"case {case.case_id!r}", case.t, case.dt, case.ego, case.objects, case.net)


def track_view(source: Episode | Case | TrackView) -> TrackView:
    """``source`` as a :class:`TrackView`.

    Raises:
        CaseFormatError: ``source`` is none of the three.
    """
    if isinstance(source, TrackView):
        return source
    if isinstance(source, Episode):
        return TrackView.from_episode(source)
    if isinstance(source, Case):
        return TrackView.from_case(source)
    raise CaseFormatError(
        f"bad source: expected an Episode, a Case or a TrackView, got a {type(source).__name__}"
    )


# ================================================================================== features


def _local_features(
    states: np.ndarray, valid: np.ndarray, x0: np.ndarray, y0: np.ndarray, rot: np.ndarray, frame_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Features of ``(..., R, 5)`` world states ``[x, y, yaw, vx, vy]`` over R frames.

    Row 0 only serves the backward difference of row 1; it is dropped from the result.

    Args:
        states: (..., R, 5) states at consecutive reasoning frames, oldest first (NaN if absent).
        valid: (..., R) presence.
        x0, y0, rot: (...) local frame origin [m] and rotation [rad].
        frame_s: reasoning frame duration [s].

    Returns:
        ``(..., R - 1, 8)`` features (:data:`FEATURES`, 0 where absent) and ``(..., R - 1)`` mask.
    """
    rel = _to_frame(states, x0, y0, rot)  # [x, y, yaw, vx, vy] in the local frame
    vel = rel[..., 3:5]
    both = valid[..., 1:] & valid[..., :-1]
    acc = np.where(both[..., None], (vel[..., 1:, :] - vel[..., :-1, :]) / frame_s, 0.0)
    cur = rel[..., 1:, :]
    feat = np.concatenate(
        [cur[..., 0:2], cur[..., 3:5], acc, np.sin(cur[..., 2:3]), np.cos(cur[..., 2:3])], axis=-1
    )
    mask = valid[..., 1:]
    return np.where(mask[..., None], feat, 0.0), mask


def _empty_features(config: FeatureConfig) -> dict[str, np.ndarray]:
    R, K, F, C = config.rows, config.max_neighbours, len(FEATURES), len(KINDS)
    extra = {MAP_KEY: np.zeros((0, *config.map_shape), np.uint8)} if config.map_cells else {}
    return extra | {
        "past": np.zeros((0, R, F), np.float32),
        "past_mask": np.zeros((0, R), bool),
        "kind": np.zeros((0, C), np.float32),
        "kind_index": np.zeros(0, np.int64),
        "neighbour_past": np.zeros((0, K, R, F), np.float32),
        "neighbour_mask": np.zeros((0, K, R), bool),
        "neighbour_kind": np.zeros((0, K, C), np.float32),
        "neighbour_object": np.zeros((0, K), np.int64),
        "target": np.zeros((0, 2), np.float32),
        "target_valid": np.zeros(0, bool),
        "origin": np.zeros((0, 2), np.float64),
        "frame_yaw": np.zeros(0, np.float64),
        "object": np.zeros(0, np.int64),
        "frame": np.zeros(0, np.int64),
        "time": np.zeros(0, np.float64),
    }


def _check_frames(frames: Any, T: int) -> np.ndarray:
    arr = np.asarray(frames)
    if arr.ndim != 1 or (arr.size and not np.issubdtype(arr.dtype, np.integer)):
        raise ConfigError(f"frames = {frames!r} (expected a 1-D array of native frame indices)")
    arr = arr.astype(np.int64)
    if arr.size and (arr.min() < 0 or arr.max() >= T or (np.diff(arr) <= 0).any()):
        raise ConfigError(f"frames = {arr.tolist()} (must be increasing native frame indices in [0, {T}))")
    return arr


def sample_features(
    source: Episode | Case | TrackView,
    config: FeatureConfig | None = None,
    *,
    frames: Any = None,
    require_target: bool = True,
) -> dict[str, np.ndarray]:
    """Predictor samples of every (object, reasoning frame) of one episode or case.

    Args:
        source: the tracks.
        config: feature settings (default :class:`FeatureConfig`).
        frames: native frame indices of the current frames ``t`` (increasing); default every
            ``frame_step``-th frame from frame 0. Past frames are ``t - k * frame_step``.
        require_target: keep only samples whose object is present ``gamma`` frames after
            ``t`` (training). When False every sample with enough past is kept and
            ``target_valid`` tells where the target exists.

    Returns:
        S samples, ordered by object row then frame, as a dict of arrays (``R = c + 1``,
        ``K = max_neighbours``, ``F = len(FEATURES)``, ``C = len(KINDS)``):

        * ``"past"``: (S, R, F) float32 the object's features at ``t - c .. t`` (last row
          current: position 0).
        * ``"past_mask"``: (S, R) bool, the object present in that row.
        * ``"kind"``: (S, C) float32 one-hot of its kind; ``"kind_index"``: (S,) int64.
        * ``"neighbour_past"``: (S, K, R, F) float32 neighbours' features in the object's
          local frame, nearest (at ``t``) first.
        * ``"neighbour_mask"``: (S, K, R) bool, neighbour present (False for empty slots).
        * ``"neighbour_kind"``: (S, K, C) float32 one-hot (the ego has its own column; empty
          slots are all zero).
        * ``"neighbour_object"``: (S, K) int64 neighbour's object row, :data:`EGO_NEIGHBOUR`
          for the ego, :data:`NO_NEIGHBOUR` for an empty slot.
        * ``"target"``: (S, 2) float32 displacement from ``t`` to ``t + gamma`` in the local
          frame [m]; NaN where ``target_valid`` is False.
        * ``"target_valid"``: (S,) bool.
        * ``"origin"``: (S, 2) float64 world position of the object at ``t`` [m];
          ``"frame_yaw"``: (S,) float64 rotation of the local frame [rad] (0 unless
          ``align_to_heading``). See :func:`points_to_world`.
        * ``"object"``: (S,) int64 object row; ``"frame"``: (S,) int64 native frame index of
          ``t``; ``"time"``: (S,) float64 time of ``t`` [s].

    Raises:
        ConfigError: the tracks' ``dt`` differs from ``config.dt``, or ``frames`` is bad.
        CaseFormatError: the tracks are malformed.
    """
    config = FeatureConfig() if config is None else config
    view = track_view(source)
    if abs(view.dt - config.dt) > DT_TOLERANCE_S:
        raise ConfigError(
            f"dt mismatch: {view.name} has dt = {view.dt!r} s but FeatureConfig.dt = {config.dt!r} s"
        )
    T, N = view.num_frames, view.objects.num_objects
    fs, R = config.frame_step, config.rows
    frames = np.arange(0, T, fs, dtype=np.int64) if frames is None else _check_frames(frames, T)
    if N == 0 or frames.size == 0:
        return _empty_features(config)

    # Nodes: the objects, then the ego as row N (without an ego: a row that is never present).
    obj, ego = view.objects, view.ego
    ego_state = (
        np.zeros((T, len(STATE_FIELDS)))
        if ego is None
        else np.stack([getattr(ego, n) for n in STATE_FIELDS], axis=-1)
    )
    state = np.concatenate(
        [np.stack([getattr(obj, n) for n in STATE_FIELDS], axis=-1), ego_state[None]]
    )  # (N+1, T, 5)
    valid = np.concatenate([obj.valid, np.full((1, T), ego is not None)])  # (N+1, T)
    kind_index = np.array([KINDS.index(k) for k in obj.kinds] + [EGO_KIND], dtype=np.int64)

    # Rows t - (c+1) .. t: the extra oldest row only feeds the oldest row's acceleration.
    cols = frames[:, None] - fs * np.arange(R, -1, -1)[None, :]  # (Fr, R+1)
    in_log = cols >= 0
    cols = np.maximum(cols, 0)
    piece = track_pieces(state[:N, :, :2], valid[:N], config.max_speed_mps * view.dt)  # (N, T)
    same = piece[:, cols] == piece[:, frames][:, :, None]  # (N, Fr, R+1): no jump since the row
    row_valid = valid[:N][:, cols] & in_log & same  # (N, Fr, R+1)
    eligible = np.array([k in config.kinds for k in obj.kinds], dtype=bool)
    ok = eligible[:, None] & row_valid[:, :, -1] & (row_valid[:, :, 1:].sum(-1) >= config.required_past)
    target_col = frames + config.gamma * fs
    target_at = np.minimum(target_col, T - 1)
    target_ok = valid[:N][:, target_at] & (target_col < T)[None, :]  # (N, Fr)
    target_ok &= piece[:, target_at] == piece[:, frames]
    if require_target:
        ok &= target_ok
    n_idx, f_idx = np.nonzero(ok)
    S = n_idx.size
    if S == 0:
        return _empty_features(config)
    t_col = frames[f_idx]
    cur = state[n_idx, t_col]  # (S, 5)
    x0, y0 = cur[:, 0], cur[:, 1]
    rot = cur[:, 2] if config.align_to_heading else np.zeros(S)

    past, past_mask = _local_features(
        state[n_idx[:, None], cols[f_idx]], row_valid[n_idx, f_idx], x0, y0, rot, config.frame_s
    )

    nbr = _neighbours(state, valid, n_idx, t_col, config, ego=ego is not None)  # (S, K), N = ego, -1 = empty
    present = nbr >= 0
    nbr_rows = np.where(present, nbr, N)
    nbr_cols = cols[f_idx][:, None, :]  # (S, 1, R+1)
    nbr_valid = valid[nbr_rows[:, :, None], nbr_cols] & in_log[f_idx][:, None, :] & present[:, :, None]
    K = config.max_neighbours
    nbr_past, nbr_mask = _local_features(
        state[nbr_rows[:, :, None], nbr_cols],
        nbr_valid,
        np.broadcast_to(x0[:, None], (S, K)),
        np.broadcast_to(y0[:, None], (S, K)),
        np.broadcast_to(rot[:, None], (S, K)),
        config.frame_s,
    )
    nbr_kind = np.eye(len(KINDS), dtype=np.float32)[kind_index[nbr_rows]] * present[:, :, None]
    nbr_object = np.where(present, np.where(nbr_rows == N, EGO_NEIGHBOUR, nbr_rows), NO_NEIGHBOUR)

    target_valid = target_ok[n_idx, f_idx]
    ahead = state[n_idx, np.minimum(target_col[f_idx], T - 1)]  # (S, 5)
    target = _to_frame(ahead[:, None, :], x0, y0, rot)[:, 0, :2]
    target = np.where(target_valid[:, None], target, np.nan)

    extra = {MAP_KEY: map_patches(view, x0, y0, rot, config)} if config.map_cells else {}
    return extra | {
        "past": past.astype(np.float32),
        "past_mask": past_mask,
        "kind": np.eye(len(KINDS), dtype=np.float32)[kind_index[n_idx]],
        "kind_index": kind_index[n_idx],
        "neighbour_past": nbr_past.astype(np.float32),
        "neighbour_mask": nbr_mask,
        "neighbour_kind": nbr_kind.astype(np.float32),
        "neighbour_object": nbr_object.astype(np.int64),
        "target": target.astype(np.float32),
        "target_valid": target_valid,
        "origin": np.stack([x0, y0], axis=-1),
        "frame_yaw": rot.astype(np.float64),
        "object": n_idx.astype(np.int64),
        "frame": t_col.astype(np.int64),
        "time": view.t[t_col],
    }


def track_pieces(xy: np.ndarray, valid: np.ndarray, max_step_m: float) -> np.ndarray:
    """(N, T) int: which piece of its track each frame of each object belongs to.

    A new piece starts where an object is logged farther than ``max_step_m`` per frame from
    where it was last logged (gaps count their frames), so a jump splits the track.

    Args:
        xy: (N, T, 2) positions (anything where absent).
        valid: (N, T) presence.
        max_step_m: the largest plausible motion per native frame [m].
    """
    N, T = valid.shape
    pieces = np.zeros((N, T), dtype=np.int64)
    for n in range(N):
        frames = np.nonzero(valid[n])[0]
        if frames.size < 2:
            continue
        step = np.hypot(*np.diff(xy[n, frames], axis=0).T)
        jump = step > max_step_m * np.diff(frames)
        if jump.any():
            piece_of_valid = np.concatenate([[0], np.cumsum(jump)])
            pieces[n] = piece_of_valid[np.maximum(np.searchsorted(frames, np.arange(T), side="right") - 1, 0)]
    return pieces


def _neighbours(
    state: np.ndarray,
    valid: np.ndarray,
    n_idx: np.ndarray,
    t_col: np.ndarray,
    config: FeatureConfig,
    *,
    ego: bool = True,
) -> np.ndarray:
    """(S, K) node rows of each sample's neighbours, nearest first; the ego is row N; -1 empty.

    The ego always takes a slot; the other ``K - 1`` go to the nearest objects present at
    ``t`` within the radius. Ties keep object order, objects before the ego. Without an ego
    (``ego=False``: row N is a placeholder) all ``K`` slots go to the nearest objects.
    """
    N = state.shape[0] - 1
    K = config.max_neighbours
    m = min(K - 1 if ego else K, N - 1)  # other objects that can take a slot
    out = np.full((n_idx.size, K), -1, dtype=np.int64)
    for lo in range(0, n_idx.size, _CHUNK):
        rows, cols = n_idx[lo : lo + _CHUNK], t_col[lo : lo + _CHUNK]
        B = rows.size
        here = state[:, cols, :2]  # (N+1, B, 2)
        d = np.hypot(here[..., 0] - state[rows, cols, 0], here[..., 1] - state[rows, cols, 1]).T  # (B, N+1)
        other = valid[:, cols].T.copy()
        other[np.arange(B), rows] = False
        other[:, N] = False
        d_other = np.where(other & (d <= config.neighbour_radius_m), d, np.inf)
        order = np.argsort(d_other[:, :N], axis=1, kind="stable")[:, :m]
        cand = np.concatenate([order, np.full((B, int(ego)), N)], axis=1)
        cand_d = np.concatenate([np.take_along_axis(d_other, order, axis=1), d[:, N : N + int(ego)]], axis=1)
        srt = np.argsort(cand_d, axis=1, kind="stable")
        cand, cand_d = np.take_along_axis(cand, srt, axis=1), np.take_along_axis(cand_d, srt, axis=1)
        out[lo : lo + B, : cand.shape[1]] = np.where(np.isfinite(cand_d), cand, -1)
    return out


def map_patches(
    view: TrackView, x0: np.ndarray, y0: np.ndarray, rot: np.ndarray, config: FeatureConfig
) -> np.ndarray:
    """(S, C, G, G) uint8 map patches of the tracks' net around ``(x0, y0)``, in the local frame.

    Cell ``[j, i]`` is centred at local ``((i - (G-1)/2) * map_cell_m, (j - (G-1)/2) *
    map_cell_m)``; its value is the share of the cell (255 = all of it) each layer covers.

    Raises:
        ConfigError: the tracks name no net, or a net that is not shipped.
    """
    from drarl_sumo.nets import get_net
    from drarl_sumo.sim.netgeom import net_raster

    if view.net is None:
        raise ConfigError(
            f"{view.name}: the predictor uses map patches (FeatureConfig.map_cells = {config.map_cells}) "
            "but the tracks name no SUMO network"
        )
    get_net(view.net)  # a clear error for an unknown net
    raster = net_raster(view.net, config.map_cell_m)
    G = config.map_cells
    off = (np.arange(G) - (G - 1) / 2.0) * config.map_cell_m
    lx, ly = np.meshgrid(off, off)  # (G, G): [j, i] -> (x_i, y_j)
    c, s = np.cos(rot)[:, None, None], np.sin(rot)[:, None, None]
    wx = x0[:, None, None] + c * lx - s * ly
    wy = y0[:, None, None] + s * lx + c * ly
    vals = raster.sample(wx, wy)  # (S, G, G, C)
    return np.rint(np.moveaxis(vals, -1, 1) * 255.0).astype(np.uint8)


def points_to_world(points: np.ndarray, origin: np.ndarray, frame_yaw: np.ndarray) -> np.ndarray:
    """Local points of samples back in world coordinates.

    Args:
        points: (S, ..., 2) points in each sample's local frame (e.g. ``target`` or predicted
            positions) [m].
        origin: (S, 2) the samples' ``origin`` [m].
        frame_yaw: (S,) the samples' ``frame_yaw`` [rad].

    Returns:
        (S, ..., 2) world positions [m].
    """
    points = np.asarray(points, dtype=np.float64)
    extra = (1,) * (points.ndim - 2)
    c = np.cos(frame_yaw).reshape(-1, *extra)
    s = np.sin(frame_yaw).reshape(-1, *extra)
    ox, oy = (np.asarray(origin)[:, k].reshape(-1, *extra) for k in (0, 1))
    px, py = points[..., 0], points[..., 1]
    return np.stack([ox + c * px - s * py, oy + s * px + c * py], axis=-1)


def case_features(
    case: Case, config: FeatureConfig | None = None, *, anchor_time: float | None = None
) -> dict[str, np.ndarray]:
    """The samples of a disengagement case, for the reasoning (no sample is dropped for its target).

    Reasoning frames are aligned on ``anchor_time`` (default the disengagement time ``d``), so
    the frame nearest to it is one of them and the trace-back from ``d`` lands on frames.
    ``target`` is the real displacement at ``t + gamma`` where the log holds it
    (``target_valid``), NaN for the last ``gamma`` frames or where the object is gone.

    Returns:
        The arrays of :func:`sample_features` (``require_target=False``) plus ``"case_id"``
        and ``"object_id"``: (S,) str arrays.

    Raises:
        ConfigError: the case's ``dt`` differs from ``config.dt``.
        CaseFormatError: the case is malformed or ``anchor_time`` lies outside its log.
    """
    config = FeatureConfig() if config is None else config
    view = TrackView.from_case(case)
    anchor = case.disengagement_frame if anchor_time is None else case.frame_index(anchor_time)
    frames = np.arange(anchor % config.frame_step, view.num_frames, config.frame_step)
    out = sample_features(view, config, frames=frames, require_target=False)
    ids = np.array([*case.objects.ids, ""], dtype=str)  # "" keeps the dtype when N = 0
    out["case_id"] = np.full(out["object"].size, case.case_id, dtype=f"<U{max(len(case.case_id), 1)}")
    out["object_id"] = ids[out["object"]]
    return out


# =================================================================================== dataset


def split_episodes(keys: np.ndarray, val_fraction: float, seed: int) -> np.ndarray:
    """Which episodes go to validation: a seeded, order-independent split.

    Episodes are ranked by a hash of ``(seed, episode, worker)``; the first
    ``round(val_fraction * E)`` (at least 1 and at most ``E - 1`` when ``E >= 2`` and the
    fraction is > 0) are validation. The same episodes and seed give the same split whatever
    order they are listed in, and every sample of an episode lands on the same side.

    Args:
        keys: (E, 2) int ``[episode, worker]``.
        val_fraction: share of episodes for validation, in [0, 1).
        seed: split seed.

    Returns:
        (E,) bool, True for validation episodes.

    Raises:
        ConfigError: ``val_fraction`` is out of range.
    """
    if not (isinstance(val_fraction, (int, float)) and 0.0 <= val_fraction < 1.0):
        raise ConfigError(f"val_fraction = {val_fraction!r} (must be a number in [0, 1))")
    keys = np.asarray(keys, dtype=np.int64).reshape(-1, 2)
    E = keys.shape[0]
    n_val = 0
    if E >= 2 and val_fraction > 0:
        n_val = min(max(math.floor(val_fraction * E + 0.5), 1), E - 1)
    digest = np.array(
        [
            int.from_bytes(hashlib.blake2b(f"{seed}/{e}/{w}".encode(), digest_size=8).digest(), "big")
            for e, w in keys.tolist()
        ],
        dtype=np.uint64,
    )
    order = np.lexsort((keys[:, 1], keys[:, 0], digest)) if E else np.zeros(0, dtype=np.int64)
    is_val = np.zeros(E, dtype=bool)
    is_val[order[:n_val]] = True
    return is_val


@dataclass(frozen=True, eq=False)
class HistoryDataset:
    """The predictor's training and validation samples, split by episode.

    Attributes:
        config: the feature settings they were made with.
        train, val: the arrays of :func:`sample_features` (targets always valid) plus
            ``"episode"`` and ``"worker"``: (S,) int64. Float arrays are float32 except the
            bookkeeping ``origin``, ``frame_yaw`` and ``time`` (float64).
        train_episodes, val_episodes: (E, 2) int64 ``[episode, worker]`` of each side.
    """

    config: FeatureConfig
    train: dict[str, np.ndarray]
    val: dict[str, np.ndarray]
    train_episodes: np.ndarray
    val_episodes: np.ndarray

    def summary(self) -> dict[str, Any]:
        """A JSON-able overview: episodes and samples (per kind) of each side, and the config."""

        def side(arrays: dict[str, np.ndarray], episodes: np.ndarray) -> dict[str, Any]:
            counts = np.bincount(arrays["kind_index"], minlength=len(KINDS))
            return {
                "episodes": int(episodes.shape[0]),
                "samples": int(arrays["object"].size),
                "samples_per_kind": {k: int(counts[i]) for i, k in enumerate(OBJECT_KINDS)},
            }

        return {
            "train": side(self.train, self.train_episodes),
            "val": side(self.val, self.val_episodes),
            "config": self.config.to_json(),
        }


def build_history_dataset(
    history: Path | str | HistoryReader,
    config: FeatureConfig | None = None,
    *,
    val_fraction: float = 0.2,
    seed: int = 0,
    net: str | None = None,
    progress: bool = True,
) -> HistoryDataset:
    """Samples of every episode of a history folder, split into train and validation by episode.

    The split is decided from the index alone (:func:`split_episodes`), before any shard is
    read; then episodes are read one at a time in index order.

    Args:
        history: the history folder (or a reader of it).
        config: feature settings (default :class:`FeatureConfig`).
        val_fraction: share of episodes for validation, in [0, 1).
        seed: split seed.
        net: use only the episodes of this SUMO network.
        progress: show a tqdm progress bar.

    Returns:
        The dataset.

    Raises:
        ConfigError: no episode to use, bad ``val_fraction``, or an episode's ``dt`` differs
            from ``config.dt``.
        CaseFormatError: a shard is missing or corrupt.
        FileNotFoundError: the folder does not exist.
    """
    from tqdm import tqdm

    config = FeatureConfig() if config is None else config
    reader = history if isinstance(history, HistoryReader) else HistoryReader(Path(history))
    entries = [(i, e) for i, e in enumerate(reader.index) if net is None or e["net"] == net]
    if not entries:
        where = "" if net is None else f" on net {net!r}"
        raise ConfigError(f"no episodes{where} in history {reader.root} ({len(reader)} episodes in all)")
    keys = np.array([[e["episode"], e["worker"]] for _, e in entries], dtype=np.int64)
    is_val = split_episodes(keys, val_fraction, seed)
    parts: dict[bool, list[dict[str, np.ndarray]]] = {False: [], True: []}
    for (i, _), to_val in tqdm(
        list(zip(entries, is_val.tolist(), strict=True)),
        desc="history samples",
        unit="episode",
        disable=bar_disable(progress),
    ):
        ep = reader.load(i)
        feats = sample_features(ep, config, require_target=True)
        S = feats["object"].size
        feats["episode"] = np.full(S, ep.episode, dtype=np.int64)
        feats["worker"] = np.full(S, ep.worker, dtype=np.int64)
        parts[to_val].append(feats)
    empty = _empty_features(config)
    empty["episode"] = np.zeros(0, np.int64)
    empty["worker"] = np.zeros(0, np.int64)

    def join(chunks: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        return {k: np.concatenate([empty[k], *(c[k] for c in chunks)]) for k in empty}

    return HistoryDataset(
        config=config,
        train=join(parts[False]),
        val=join(parts[True]),
        train_episodes=keys[~is_val],
        val_episodes=keys[is_val],
    )
