"""The driving policy's history: every episode's ego and surrounding-object trajectories.

DRARL's reasoning step (paper §IV-B, "Historical Trajectory Generation") trains its trajectory
predictor ``N_D`` on the RL agent's *historical data D*: the trajectories of the objects the
agent met while it trained (its replay buffer). This module keeps that history at the native
step (0.1 s): :class:`HistoryWriter` appends finished episodes to compact shards with a
JSON-lines index, :class:`HistoryReader` reads them back, and :func:`object_windows` cuts them
into the predictor's training windows. Pure numpy + stdlib: no SUMO, no torch.

On-disk format (schema ``drarl.history/1``). One folder holds the history of any number of
worker processes; every worker writes only its own files, so no locks are needed:

* ``shard-wWW-NNNNN.npz`` (``WW`` = worker, ``NNNNN`` = shard number, both zero padded):
  ``np.savez_compressed`` of E episodes, written atomically (temp file, fsync, rename). With
  ``F = sum(T_e)`` frames, ``M = sum(N_e)`` objects and ``C = sum(N_e * T_e)`` object cells:

  ===================  ==============  =========================================================
  array                shape, dtype    content
  ===================  ==============  =========================================================
  ``format``           (), str         ``"drarl.history/1"``
  ``episode``          (E,) int64      global episode number
  ``seed``             (E,) int64      SUMO / traffic seed
  ``worker``           (E,) int64      worker that ran the episode
  ``net``              (E,) str        SUMO network name
  ``outcome``          (E,) str        one of :data:`OUTCOMES`
  ``dt``, ``t0``       (E,) float64    frame step [s], time of frame 0 [s]
  ``frame_offsets``    (E+1,) int64    episode e owns ego rows ``[f[e], f[e+1])``
  ``object_offsets``   (E+1,) int64    episode e owns object rows ``[o[e], o[e+1])``
  ``ego_state``        (F, 5) float32  ego ``[x, y, yaw, vx, vy]`` per frame
  ``ego_size``         (E, 2) float32  ego ``[length, width]`` [m]
  ``object_id``        (M,) str        object ids
  ``object_kind``      (M,) str        object kinds (:data:`~drarl_sumo.cases.OBJECT_KINDS`)
  ``object_size``      (M, 2) float32  object ``[length, width]`` [m]
  ``object_state``     (C, 5) float32  ``[x, y, yaw, vx, vy]``; episode e's block, in order, is
                                       its ``(N_e, T_e, 5)`` array flattened object-major; NaN
                                       where not valid
  ``object_valid``     (C,) bool       presence, flattened like ``object_state``
  ===================  ==============  =========================================================

* ``index-wWW.jsonl``: one line per episode, appended (and fsynced) after its shard landed::

    {"episode": 7, "net": "intersection", "seed": 123, "worker": 0,
     "shard": "shard-w00-00002.npz", "slot": 1, "frames": 412, "objects": 9, "outcome": "passed"}

States are stored as float32 (about 1 mm resolution at 10 km from the origin); an episode
therefore reads back as the float32-rounded values of what was written, as float64 arrays.
``dt`` and ``t0`` keep full precision.
"""

from __future__ import annotations

import io
import json
import logging
import math
import operator
import os
import re
import zipfile
import zlib
from collections import Counter, OrderedDict
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from drarl_sumo.cases import (
    OBJECT_KINDS,
    CaseLimits,
    EgoTrack,
    ObjectTracks,
    validate_ego_track,
    validate_object_tracks,
)
from drarl_sumo.durable import fsync_dir, write_bytes_atomic
from drarl_sumo.errors import CaseFormatError, ConfigError, int_at_least

logger = logging.getLogger(__name__)

HISTORY_FORMAT = "drarl.history/1"
#: Episode outcomes (the same tuple as ``drarl_sumo.envs.common.OUTCOMES``, which this pure
#: module cannot import without pulling in the simulator).
OUTCOMES = ("collision", "passed", "stuck", "timeout")
#: Per-frame state layout of the shards and of :func:`object_windows`.
STATE_FIELDS = ("x", "y", "yaw", "vx", "vy")

_INT64 = (-(2**63), 2**63 - 1)
_SHARD_NAME = re.compile(r"shard-w(\d{2,})-(\d{5,})\.npz")
_INDEX_KEYS = ("episode", "net", "seed", "worker", "shard", "slot", "frames", "objects", "outcome")
_SHARD_ARRAYS = (
    "format",
    "episode",
    "seed",
    "worker",
    "net",
    "outcome",
    "dt",
    "t0",
    "frame_offsets",
    "object_offsets",
    "ego_state",
    "ego_size",
    "object_id",
    "object_kind",
    "object_size",
    "object_state",
    "object_valid",
)


def shard_name(worker: int, number: int) -> str:
    """File name of shard ``number`` of ``worker`` (``shard-w00-00000.npz``)."""
    return f"shard-w{worker:02d}-{number:05d}.npz"


def _shard_number(name: str) -> int:
    m = _SHARD_NAME.fullmatch(name)
    if m is None:
        raise CaseFormatError(f"bad shard name: {name!r}")
    return int(m.group(2))


def index_name(worker: int) -> str:
    """File name of the index of ``worker`` (``index-w00.jsonl``)."""
    return f"index-w{worker:02d}.jsonl"


# ================================================================================= data model


@dataclass(frozen=True, eq=False)
class Episode:
    """One finished episode of the driving policy, at the native step.

    Attributes:
        episode: global episode number.
        net: name of the SUMO network.
        seed: SUMO / traffic seed of the episode.
        worker: number of the worker process that ran it (>= 0).
        dt: frame step [s] (0.1 s native).
        t0: time of frame 0 [s].
        ego: the ego's track, T >= 1 frames.
        objects: the surrounding objects, N x T (objects that are never valid are allowed).
        outcome: how the episode ended, one of :data:`OUTCOMES`.

    Raises:
        CaseFormatError: a field has the wrong type, shape, kind or value; the message names it.
    """

    episode: int
    net: str
    seed: int
    worker: int
    dt: float
    t0: float
    ego: EgoTrack
    objects: ObjectTracks
    outcome: str

    def __post_init__(self) -> None:
        for name in ("episode", "seed", "worker"):
            object.__setattr__(self, name, _int(name, getattr(self, name)))
        if self.worker < 0:
            raise CaseFormatError(f"bad field: worker = {self.worker} (must be >= 0)")
        for name in ("dt", "t0"):
            object.__setattr__(self, name, _finite_float(name, getattr(self, name)))
        if self.dt <= 0:
            raise CaseFormatError(f"bad field: dt = {self.dt!r} (must be > 0)")
        if not isinstance(self.net, str) or not self.net:
            raise CaseFormatError(f"bad field: net = {self.net!r} (expected a non-empty string)")
        if self.outcome not in OUTCOMES:
            raise CaseFormatError(
                f"unknown outcome: outcome = {self.outcome!r} (known: {', '.join(OUTCOMES)})"
            )
        _validate_ego(self.ego)
        _validate_objects(self.objects, self.ego.num_frames)

    @property
    def num_frames(self) -> int:
        """T, the number of frames."""
        return self.ego.num_frames

    @property
    def t(self) -> np.ndarray:
        """(T,) frame times ``t0 + k * dt`` [s]."""
        return self.t0 + self.dt * np.arange(self.num_frames)


def _int(field: str, value: Any) -> int:
    if isinstance(value, (bool, np.bool_)):
        raise CaseFormatError(f"bad field: {field} = {value!r} (expected an integer)")
    try:
        out = operator.index(value)
    except TypeError:
        raise CaseFormatError(f"bad field: {field} = {value!r} (expected an integer)") from None
    if not _INT64[0] <= out <= _INT64[1]:
        raise CaseFormatError(f"bad field: {field} = {out} (does not fit in int64)")
    return out


def _finite_float(field: str, value: Any) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise CaseFormatError(f"bad field: {field} = {value!r} (expected a number)") from None
    if not math.isfinite(out):
        raise CaseFormatError(f"bad field: {field} = {out!r} (must be finite)")
    return out


def _validate_ego(ego: Any) -> None:
    if not isinstance(ego, EgoTrack):
        raise CaseFormatError(f"bad field: ego is a {type(ego).__name__}, expected an EgoTrack")
    T = ego.num_frames
    if ego.x.ndim != 1 or T == 0:
        raise CaseFormatError(f"empty episode: ego.x has shape {ego.x.shape}, expected (T,) with T >= 1")
    validate_ego_track(ego, T)


def _validate_objects(objects: Any, T: int) -> None:
    if not isinstance(objects, ObjectTracks):
        raise CaseFormatError(f"bad field: objects is a {type(objects).__name__}, expected ObjectTracks")
    # an episode keeps every object SUMO reported, so objects never valid are allowed here
    validate_object_tracks(objects, T, CaseLimits(max_objects=10**9), allow_never_valid=True)


def episodes_equal(a: Episode, b: Episode) -> bool:
    """Exact equality of two episodes (NaN equals NaN). Meant for tests."""
    meta = ("episode", "net", "seed", "worker", "dt", "t0", "outcome")
    if any(getattr(a, n) != getattr(b, n) for n in meta):
        return False
    if (a.ego.length_m, a.ego.width_m) != (b.ego.length_m, b.ego.width_m):
        return False
    if not all(np.array_equal(getattr(a.ego, n), getattr(b.ego, n)) for n in STATE_FIELDS):
        return False
    oa, ob = a.objects, b.objects
    if (oa.ids, oa.kinds) != (ob.ids, ob.kinds) or not np.array_equal(oa.valid, ob.valid):
        return False
    return all(
        np.array_equal(getattr(oa, n), getattr(ob, n), equal_nan=True)
        for n in (*STATE_FIELDS, "length_m", "width_m")
    )


# ==================================================================================== shards


def _pack(episodes: Sequence[Episode]) -> dict[str, np.ndarray]:
    """The arrays of one shard (see the module docstring)."""
    frames = [ep.num_frames for ep in episodes]
    counts = [ep.objects.num_objects for ep in episodes]
    ego_state = np.concatenate(
        [np.stack([getattr(ep.ego, n) for n in STATE_FIELDS], axis=1) for ep in episodes]
    ).astype(np.float32)
    object_state = np.concatenate(
        [
            np.stack([getattr(ep.objects, n) for n in STATE_FIELDS], axis=-1).reshape(-1, len(STATE_FIELDS))
            for ep in episodes
        ]
    ).astype(np.float32)
    object_valid = np.concatenate([ep.objects.valid.reshape(-1) for ep in episodes])
    if not np.isfinite(ego_state).all():
        raise CaseFormatError("value out of float32 range: an ego state overflows float32")
    if not np.isfinite(object_state[object_valid]).all():
        raise CaseFormatError("value out of float32 range: an object state overflows float32")
    sizes = [np.stack([ep.objects.length_m, ep.objects.width_m], axis=-1).reshape(-1, 2) for ep in episodes]
    return {
        "format": np.array(HISTORY_FORMAT),
        "episode": np.array([ep.episode for ep in episodes], dtype=np.int64),
        "seed": np.array([ep.seed for ep in episodes], dtype=np.int64),
        "worker": np.array([ep.worker for ep in episodes], dtype=np.int64),
        "net": np.array([ep.net for ep in episodes], dtype=str),
        "outcome": np.array([ep.outcome for ep in episodes], dtype=str),
        "dt": np.array([ep.dt for ep in episodes], dtype=np.float64),
        "t0": np.array([ep.t0 for ep in episodes], dtype=np.float64),
        "frame_offsets": np.concatenate([[0], np.cumsum(frames)]).astype(np.int64),
        "object_offsets": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        "ego_state": ego_state,
        "ego_size": np.array([[ep.ego.length_m, ep.ego.width_m] for ep in episodes], dtype=np.float32),
        "object_id": np.array([i for ep in episodes for i in ep.objects.ids], dtype=str),
        "object_kind": np.array([k for ep in episodes for k in ep.objects.kinds], dtype=str),
        "object_size": np.concatenate(sizes).astype(np.float32),
        "object_state": object_state,
        "object_valid": object_valid,
    }


def _write_atomic_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write a shard: temp file in the same folder, fsync, rename; never over an existing shard."""
    if path.exists():
        raise FileExistsError(f"shard {path} already exists (two writers with the same worker number?)")
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    write_bytes_atomic(path, buf.getvalue())


def _read_shard(path: Path, names: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """Arrays ``names`` (all when None) of a shard, checked for consistency.

    Raises:
        CaseFormatError: the shard is missing, unreadable or inconsistent; names the shard.
    """
    wanted = _SHARD_ARRAYS if names is None else ("format", *names)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [n for n in wanted if n not in z.files]
            if missing:
                raise CaseFormatError(f"corrupt shard {path}: missing arrays {', '.join(missing)}")
            arrays = {n: z[n] for n in wanted}
    except CaseFormatError:
        raise
    except FileNotFoundError:
        raise CaseFormatError(f"missing shard {path}: listed in the index but not on disk") from None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise CaseFormatError(f"corrupt shard {path}: {type(exc).__name__}: {exc}") from exc
    if arrays["format"].shape != () or str(arrays["format"]) != HISTORY_FORMAT:
        raise CaseFormatError(
            f"corrupt shard {path}: format = {arrays['format']!r}, expected {HISTORY_FORMAT!r}"
        )
    if names is None:
        _check_shard(path, arrays)
    return arrays


def _check_shard(path: Path, a: dict[str, np.ndarray]) -> None:
    def fail(detail: str) -> CaseFormatError:
        return CaseFormatError(f"corrupt shard {path}: {detail}")

    E = a["episode"].shape[0] if a["episode"].ndim == 1 else -1
    if E < 1:
        raise fail(f"episode has shape {a['episode'].shape}, expected (E,) with E >= 1")
    for name in ("seed", "worker", "net", "outcome", "dt", "t0"):
        if a[name].shape != (E,):
            raise fail(f"{name} has shape {a[name].shape}, expected ({E},)")
    for name in ("frame_offsets", "object_offsets"):
        off = a[name]
        if off.shape != (E + 1,) or off[0] != 0 or (np.diff(off) < 0).any():
            raise fail(f"{name} = {off.tolist()} is not a non-decreasing ({E + 1},) array from 0")
    frames = np.diff(a["frame_offsets"])
    counts = np.diff(a["object_offsets"])
    F, M, C = int(a["frame_offsets"][-1]), int(a["object_offsets"][-1]), int(np.sum(frames * counts))
    expected = {
        "ego_state": (F, len(STATE_FIELDS)),
        "ego_size": (E, 2),
        "object_id": (M,),
        "object_kind": (M,),
        "object_size": (M, 2),
        "object_state": (C, len(STATE_FIELDS)),
        "object_valid": (C,),
    }
    for name, shape in expected.items():
        if a[name].shape != shape:
            raise fail(f"{name} has shape {a[name].shape}, expected {shape}")
    if a["object_valid"].dtype != bool:
        raise fail(f"object_valid has dtype {a['object_valid'].dtype}, expected bool")


def _episode_from_shard(path: Path, a: dict[str, np.ndarray], slot: int) -> Episode:
    f0, f1 = (int(v) for v in a["frame_offsets"][slot : slot + 2])
    o0, o1 = (int(v) for v in a["object_offsets"][slot : slot + 2])
    T, N = f1 - f0, o1 - o0
    cell0 = int(np.sum(np.diff(a["frame_offsets"])[:slot] * np.diff(a["object_offsets"])[:slot]))
    ego = a["ego_state"][f0:f1].astype(np.float64)
    obj = a["object_state"][cell0 : cell0 + N * T].astype(np.float64).reshape(N, T, len(STATE_FIELDS))
    size = a["object_size"][o0:o1].astype(np.float64)
    try:
        return Episode(
            episode=int(a["episode"][slot]),
            net=str(a["net"][slot]),
            seed=int(a["seed"][slot]),
            worker=int(a["worker"][slot]),
            dt=float(a["dt"][slot]),
            t0=float(a["t0"][slot]),
            ego=EgoTrack(
                **{n: ego[:, k] for k, n in enumerate(STATE_FIELDS)},
                length_m=float(a["ego_size"][slot, 0]),
                width_m=float(a["ego_size"][slot, 1]),
            ),
            objects=ObjectTracks(
                ids=tuple(a["object_id"][o0:o1].tolist()),
                kinds=tuple(a["object_kind"][o0:o1].tolist()),
                **{n: obj[..., k] for k, n in enumerate(STATE_FIELDS)},
                length_m=size[:, 0],
                width_m=size[:, 1],
                valid=a["object_valid"][cell0 : cell0 + N * T].reshape(N, T),
            ),
            outcome=str(a["outcome"][slot]),
        )
    except CaseFormatError as exc:
        raise CaseFormatError(f"corrupt shard {path}: slot {slot}: {exc}") from exc


# ===================================================================================== index


def _index_line(ep: Episode, shard: str, slot: int) -> str:
    entry = {
        "episode": ep.episode,
        "net": ep.net,
        "seed": ep.seed,
        "worker": ep.worker,
        "shard": shard,
        "slot": slot,
        "frames": ep.num_frames,
        "objects": ep.objects.num_objects,
        "outcome": ep.outcome,
    }
    return json.dumps(entry, separators=(",", ":")) + "\n"


def _parse_entry(line: str) -> dict[str, Any]:
    """One index line as a dict; ValueError when it is not a complete, well-typed entry."""
    entry = json.loads(line)
    if not isinstance(entry, dict):
        raise ValueError("not a JSON object")
    missing = [k for k in _INDEX_KEYS if k not in entry]
    if missing:
        raise ValueError(f"missing keys {', '.join(missing)}")
    for key in ("episode", "seed", "worker", "slot", "frames", "objects"):
        if not isinstance(entry[key], int) or isinstance(entry[key], bool):
            raise ValueError(f"{key} = {entry[key]!r} is not an integer")
    for key in ("net", "shard", "outcome"):
        if not isinstance(entry[key], str):
            raise ValueError(f"{key} = {entry[key]!r} is not a string")
    if not _SHARD_NAME.fullmatch(entry["shard"]):
        raise ValueError(f"shard = {entry['shard']!r} is not a shard file name")
    return {k: entry[k] for k in _INDEX_KEYS}


def _read_index(path: Path) -> list[dict[str, Any]]:
    """The entries of one index file.

    Blank lines are skipped. A last line that does not parse (the writer crashed while
    appending) is ignored with a warning.

    Raises:
        CaseFormatError: any earlier line does not parse (names the file and line).
    """
    text = path.read_bytes().decode("utf-8", errors="replace")
    lines = [(k, line) for k, line in enumerate(text.split("\n"), start=1) if line.strip(" \t\r\0")]
    entries = []
    for pos, (k, line) in enumerate(lines):
        try:
            entries.append(_parse_entry(line))
        except ValueError as exc:
            if pos == len(lines) - 1:
                logger.warning("ignoring truncated last line %d of %s (%s)", k, path, exc)
            else:
                raise CaseFormatError(f"corrupt index {path}: line {k}: {exc}") from exc
    return entries


# ==================================================================================== writer


class HistoryWriter:
    """Appends episodes to the history in ``root`` (one writer per worker process).

    Episodes are buffered; every ``episodes_per_shard`` episodes become one shard
    ``shard-w{worker:02d}-{n:05d}.npz`` (written atomically), then their lines are appended to
    ``index-w{worker:02d}.jsonl`` and fsynced. A writer for a root and worker that already hold
    a history continues the shard numbering and never overwrites; it first repairs the index
    (a truncated last line is cut off; episodes of a shard whose index lines were lost in a
    crash are indexed again from the shard).

    Use it as a context manager, or call :meth:`close` (which writes a partial shard).

    Args:
        root: history folder (created if missing).
        worker: number of this worker process (>= 0); episodes must carry the same number.
        episodes_per_shard: episodes per shard (>= 1).

    Raises:
        ConfigError: ``worker`` or ``episodes_per_shard`` is out of range.
        CaseFormatError: the existing index or newest shard of this worker is corrupt.
    """

    def __init__(self, root: Path, *, worker: int = 0, episodes_per_shard: int = 50) -> None:
        worker = int_at_least("worker", worker, 0)
        episodes_per_shard = int_at_least("episodes_per_shard", episodes_per_shard, 1)
        self.root = Path(root)
        self.worker = worker
        self.episodes_per_shard = episodes_per_shard
        self.root.mkdir(parents=True, exist_ok=True)
        self.index_path = self.root / index_name(worker)
        self._buffer: list[Episode] = []
        self._next_shard = self._recover()

    # ------------------------------------------------------------------------------ API

    @property
    def pending(self) -> int:
        """Number of buffered episodes not yet on disk."""
        return len(self._buffer)

    @property
    def next_shard(self) -> int:
        """Number of the next shard this writer will write."""
        return self._next_shard

    def add(self, ep: Episode) -> Path | None:
        """Buffer one episode; write a shard when the buffer is full.

        Returns:
            The path of the shard written, or None when the episode was only buffered.

        Raises:
            ConfigError: ``ep.worker`` differs from this writer's worker.
            CaseFormatError: ``ep`` is not an :class:`Episode` or a state overflows float32.
        """
        if not isinstance(ep, Episode):
            raise CaseFormatError(f"bad episode: expected an Episode, got a {type(ep).__name__}")
        if ep.worker != self.worker:
            raise ConfigError(
                f"episode {ep.episode} has worker = {ep.worker} but this writer is worker {self.worker}"
            )
        self._buffer.append(ep)
        if len(self._buffer) >= self.episodes_per_shard:
            return self.flush()
        return None

    def flush(self) -> Path | None:
        """Write the buffered episodes as one (possibly partial) shard and index them.

        Returns:
            The path of the shard written, or None when nothing was buffered.
        """
        if not self._buffer:
            return None
        arrays = _pack(self._buffer)
        name = shard_name(self.worker, self._next_shard)
        path = self.root / name
        _write_atomic_npz(path, arrays)
        self._next_shard += 1
        episodes, self._buffer = self._buffer, []
        self._append_index("".join(_index_line(ep, name, slot) for slot, ep in enumerate(episodes)))
        logger.debug("wrote %s (%d episodes)", path, len(episodes))
        return path

    def close(self) -> None:
        """Same as :meth:`flush`; the writer stays usable."""
        self.flush()

    def __enter__(self) -> HistoryWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        # Episodes that finished before an error are complete and worth keeping.
        self.close()

    # ------------------------------------------------------------------------ internals

    def _append_index(self, text: str) -> None:
        created = not self.index_path.exists()
        with open(self.index_path, "a", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        if created:
            fsync_dir(self.root)

    def _own_shards(self) -> dict[int, str]:
        shards = {}
        for path in self.root.glob(f"shard-w{self.worker:02d}-*.npz"):
            m = _SHARD_NAME.fullmatch(path.name)
            if m and int(m.group(1)) == self.worker:
                shards[int(m.group(2))] = path.name
        return shards

    def _recover(self) -> int:
        """Repair this worker's index after a crash; return the next shard number."""
        shards = self._own_shards()
        if self.index_path.exists():
            self._repair_index_tail()
            entries = _read_index(self.index_path)
        else:
            entries = []
        indexed: dict[str, set[int]] = {}
        for e in entries:
            indexed.setdefault(e["shard"], set()).add(e["slot"])
        newest = max((_shard_number(name) for name in indexed), default=-1)
        # Shards are indexed in order, one shard at a time, so only the newest indexed shard
        # and the ones after it can lack index lines.
        lines = []
        for n in sorted(k for k in shards if k >= newest):
            name = shards[n]
            meta = _read_shard(
                self.root / name,
                ("episode", "seed", "worker", "net", "outcome", "frame_offsets", "object_offsets"),
            )
            for slot in range(meta["episode"].shape[0]):
                if slot in indexed.get(name, set()):
                    continue
                entry = {
                    "episode": int(meta["episode"][slot]),
                    "net": str(meta["net"][slot]),
                    "seed": int(meta["seed"][slot]),
                    "worker": int(meta["worker"][slot]),
                    "shard": name,
                    "slot": slot,
                    "frames": int(np.diff(meta["frame_offsets"])[slot]),
                    "objects": int(np.diff(meta["object_offsets"])[slot]),
                    "outcome": str(meta["outcome"][slot]),
                }
                lines.append(json.dumps(entry, separators=(",", ":")) + "\n")
        if lines:
            logger.warning("re-indexing %d episodes whose index lines were lost in %s", len(lines), self.root)
            self._append_index("".join(lines))
        return max(shards, default=-1) + 1

    def _repair_index_tail(self) -> None:
        data = self.index_path.read_bytes()
        if not data or data.endswith(b"\n"):
            return
        cut = data.rfind(b"\n") + 1
        tail = data[cut:]
        try:
            _parse_entry(tail.decode("utf-8"))
        except (ValueError, UnicodeDecodeError):
            logger.warning("cutting a truncated last line (%d bytes) off %s", len(tail), self.index_path)
            with open(self.index_path, "r+b") as f:
                f.truncate(cut)
                f.flush()
                os.fsync(f.fileno())
        else:  # only the newline was lost
            self._append_index("\n")


# ==================================================================================== reader


class HistoryReader:
    """Reads the history in ``root`` written by any number of workers.

    The index files are read once, here; shards are read lazily when an episode is loaded and
    kept in a small LRU cache (iterating in index order touches each shard a few times only).

    Args:
        root: history folder.
        cache_shards: how many decoded shards to keep in memory (>= 1).

    Raises:
        FileNotFoundError: ``root`` does not exist or is not a folder.
        CaseFormatError: an index file has a corrupt line before its last one.
    """

    def __init__(self, root: Path, *, cache_shards: int = 4) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"history folder not found: {self.root}")
        cache_shards = int_at_least("cache_shards", cache_shards, 1)
        entries = [e for p in sorted(self.root.glob("index-w*.jsonl")) for e in _read_index(p)]
        entries.sort(key=lambda e: (e["episode"], e["worker"], e["shard"], e["slot"]))
        self._index = entries
        self._cache: OrderedDict[str, dict[str, np.ndarray]] = OrderedDict()
        self._cache_size = cache_shards

    @property
    def index(self) -> list[dict[str, Any]]:
        """The index entries (copies), in ``(episode, worker)`` order."""
        return [dict(e) for e in self._index]

    def __len__(self) -> int:
        return len(self._index)

    def __iter__(self) -> Iterator[Episode]:
        return self.episodes()

    def load(self, i: int) -> Episode:
        """The ``i``-th episode in ``(episode, worker)`` order (negative ``i`` counts from the end).

        Raises:
            IndexError: ``i`` is out of range.
            CaseFormatError: its shard is missing, corrupt or disagrees with the index.
        """
        entry = self._index[i]
        path = self.root / entry["shard"]
        arrays = self._shard(entry["shard"])
        slot = entry["slot"]
        if not 0 <= slot < arrays["episode"].shape[0]:
            raise CaseFormatError(f"corrupt shard {path}: index names slot {slot}, shard has fewer episodes")
        ep = _episode_from_shard(path, arrays, slot)
        got = (ep.episode, ep.worker, ep.num_frames, ep.objects.num_objects)
        want = (entry["episode"], entry["worker"], entry["frames"], entry["objects"])
        if got != want:
            raise CaseFormatError(
                f"corrupt shard {path}: slot {slot} holds (episode, worker, frames, objects) = {got}, "
                f"the index says {want}"
            )
        return ep

    def episodes(self, net: str | None = None) -> Iterator[Episode]:
        """All episodes (of network ``net`` when given), in ``(episode, worker)`` order."""
        for i, entry in enumerate(self._index):
            if net is None or entry["net"] == net:
                yield self.load(i)

    def summary(self) -> dict[str, Any]:
        """A JSON-able overview: episodes per net, frames, objects per kind, outcomes, bytes.

        Object kinds come from the shards (only their small id/kind arrays are read).
        """
        kinds: Counter[str] = Counter()
        by_shard: dict[str, list[int]] = {}
        for e in self._index:
            by_shard.setdefault(e["shard"], []).append(e["slot"])
        for name, slots in by_shard.items():
            a = _read_shard(self.root / name, ("object_kind", "object_offsets"))
            off = a["object_offsets"]
            for slot in slots:
                kinds.update(a["object_kind"][int(off[slot]) : int(off[slot + 1])].tolist())
        files = [*self.root.glob("shard-w*.npz"), *self.root.glob("index-w*.jsonl")]
        nets = Counter(e["net"] for e in self._index)
        outcomes = Counter(e["outcome"] for e in self._index)
        return {
            "episodes": len(self._index),
            "episodes_per_net": dict(sorted(nets.items())),
            "workers": sorted({e["worker"] for e in self._index}),
            "shards": len(by_shard),
            "frames": sum(e["frames"] for e in self._index),
            "objects": sum(e["objects"] for e in self._index),
            "objects_per_kind": {k: kinds.get(k, 0) for k in OBJECT_KINDS},
            "outcomes": {k: outcomes.get(k, 0) for k in OUTCOMES},
            "bytes": sum(p.stat().st_size for p in files),
        }

    def _shard(self, name: str) -> dict[str, np.ndarray]:
        if name in self._cache:
            self._cache.move_to_end(name)
            return self._cache[name]
        arrays = _read_shard(self.root / name)
        self._cache[name] = arrays
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return arrays


# ========================================================================= predictor windows


def _wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def _to_frame(states: np.ndarray, x0: np.ndarray, y0: np.ndarray, yaw0: np.ndarray) -> np.ndarray:
    """``(..., S, 5)`` world states expressed in the frames ``(x0, y0, yaw0)`` of shape ``(...,)``."""
    c, s = np.cos(yaw0)[..., None], np.sin(yaw0)[..., None]
    dx, dy = states[..., 0] - x0[..., None], states[..., 1] - y0[..., None]
    vx, vy = states[..., 3], states[..., 4]
    return np.stack(
        [
            c * dx + s * dy,
            -s * dx + c * dy,
            _wrap_angle(states[..., 2] - yaw0[..., None]),
            c * vx + s * vy,
            -s * vx + c * vy,
        ],
        axis=-1,
    )


def object_windows(
    episodes: Iterable[Episode],
    *,
    frame_step: int = 5,
    past: int = 8,
    future: int = 2,
    kinds: Iterable[str] | None = None,
) -> dict[str, np.ndarray]:
    """Cut episodes into the training windows of the trajectory predictor ``N_D`` (§IV-B).

    Reasoning frames are every ``frame_step``-th native frame of an episode (frame 0 included;
    0.5 s at the defaults). A window is an object ``i`` and a reasoning frame ``t`` such that
    frames ``t - past .. t + future`` exist and the object is valid in *every native frame*
    of that span. Everything is expressed in the object's own frame at ``t``: origin at its
    position, +x along its heading ``yaw_t`` (translate, then rotate by ``-yaw_t``); yaw
    becomes ``yaw - yaw_t`` wrapped to [-pi, pi), velocities are rotated likewise.

    Args:
        episodes: the history (e.g. ``HistoryReader(root).episodes()``).
        frame_step: native frames per reasoning frame (>= 1).
        past: ``c``, reasoning frames of past context before ``t`` (>= 0).
        future: ``gamma``, reasoning frames ahead of ``t`` to predict (>= 1).
        kinds: keep only objects of these kinds; None keeps all.

    Returns:
        W windows as a dict of arrays:

        * ``"past"``: (W, past+1, 5) float32 object states ``[x, y, yaw, vx, vy]`` at
          ``t - past .. t`` [m, rad, m/s]; the last row is ``(0, 0, 0, v_lon, v_lat)``.
        * ``"future"``: (W, 2) float32 object position at ``t + future`` [m].
        * ``"ego_past"``: (W, past+1, 5) float32 ego states at ``t - past .. t``.
        * ``"kind"``: (W,) int64 index into :data:`~drarl_sumo.cases.OBJECT_KINDS`.
        * ``"episode"``, ``"worker"``: (W,) int64 episode number and worker.
        * ``"object"``: (W,) int64 object row in its episode.
        * ``"frame"``: (W,) int64 native frame index of ``t`` in its episode.

    Raises:
        ConfigError: a parameter is out of range or a kind is unknown.
    """
    if frame_step < 1 or past < 0 or future < 1:
        raise ConfigError(
            f"object_windows needs frame_step >= 1, past >= 0, future >= 1; "
            f"got frame_step={frame_step!r}, past={past!r}, future={future!r}"
        )
    keep = None
    if kinds is not None:
        keep = set(kinds)
        unknown = sorted(keep - set(OBJECT_KINDS))
        if unknown:
            raise ConfigError(f"unknown kinds {unknown} (known: {', '.join(OBJECT_KINDS)})")
    kind_index = {k: i for i, k in enumerate(OBJECT_KINDS)}
    span = (past + future) * frame_step + 1  # native frames a window covers
    offsets = np.arange(-past, future + 1) * frame_step  # native offsets of its reasoning frames
    parts: dict[str, list[np.ndarray]] = {
        k: [] for k in ("past", "future", "ego_past", "kind", "episode", "worker", "object", "frame")
    }
    for ep in episodes:
        objs = ep.objects
        rows = np.arange(objs.num_objects)
        if keep is not None:
            rows = rows[np.array([k in keep for k in objs.kinds], dtype=bool)]
        K = (ep.num_frames - 1) // frame_step + 1
        centres = np.arange(past, K - future) * frame_step  # native frames of t
        if rows.size == 0 or centres.size == 0:
            continue
        # valid in every native frame of [t - past, t + future]: a run of `span` True values.
        csum = np.concatenate(
            [np.zeros((rows.size, 1), dtype=np.int64), np.cumsum(objs.valid[rows], axis=1)], axis=1
        )
        start = centres - past * frame_step
        ok = (csum[:, start + span] - csum[:, start]) == span  # (rows, centres)
        r_idx, c_idx = np.nonzero(ok)
        if r_idx.size == 0:
            continue
        obj_rows, t_frames = rows[r_idx], centres[c_idx]
        cols = t_frames[:, None] + offsets[None, :]  # (W, past+future+1)
        state = np.stack([getattr(objs, n) for n in STATE_FIELDS], axis=-1)  # (N, T, 5)
        window = state[obj_rows[:, None], cols]  # (W, past+future+1, 5)
        x0, y0, yaw0 = (window[:, past, k] for k in range(3))
        rel = _to_frame(window, x0, y0, yaw0)
        ego_state = np.stack([getattr(ep.ego, n) for n in STATE_FIELDS], axis=-1)  # (T, 5)
        ego_rel = _to_frame(ego_state[cols[:, : past + 1]], x0, y0, yaw0)
        parts["past"].append(rel[:, : past + 1])
        parts["future"].append(rel[:, -1, :2])
        parts["ego_past"].append(ego_rel)
        parts["kind"].append(np.array([kind_index[objs.kinds[r]] for r in obj_rows], dtype=np.int64))
        parts["episode"].append(np.full(r_idx.size, ep.episode, dtype=np.int64))
        parts["worker"].append(np.full(r_idx.size, ep.worker, dtype=np.int64))
        parts["object"].append(obj_rows.astype(np.int64))
        parts["frame"].append(t_frames.astype(np.int64))
    empty = {
        "past": np.zeros((0, past + 1, len(STATE_FIELDS))),
        "future": np.zeros((0, 2)),
        "ego_past": np.zeros((0, past + 1, len(STATE_FIELDS))),
    }
    out: dict[str, np.ndarray] = {}
    for key, chunks in parts.items():
        if key in empty:
            out[key] = np.concatenate(chunks or [empty[key]]).astype(np.float32)
        else:
            out[key] = np.concatenate(chunks) if chunks else np.zeros(0, dtype=np.int64)
    return out
