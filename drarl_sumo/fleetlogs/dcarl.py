"""``drarl import dcarl DIR``: a real open-road takeover log (the DCARL field tests) as a case.

The folder (``../shared/data/dcarl_field/Scenario1``, its README) holds whitespace-separated
text files, times in Unix seconds: ``automode.txt`` (``t mode``; 2 = autonomous, 0 = manual),
``traffic.txt`` (``t ? ? x y ...``: the ego's position in columns 3-4), ``surrounding_obj.txt``
(``t x y vx vy``, one row per detection, ~20 Hz, no ids). The import:

1. the takeover: the first switch from 2 to 0 in ``automode.txt``;
2. the ego: its positions, velocities by central differences over 0.5 s, heading from the
   velocity (kept while it stands);
3. the objects: the detections of a frame less than ``duplicate_m`` apart are one (the logs
   list some twice), then :func:`~drarl_sumo.fleetlogs.tracker.track` gives them ids;
4. kinds from the log alone (it has no classes; the thresholds are a guess, in README): a track
   that never moves more than ``static_m`` is ``static``; one whose 90th-percentile speed is
   under ``pedestrian_mps`` a ``pedestrian``, under ``cyclist_mps`` a ``cyclist``, else a
   ``vehicle``; box sizes the kind's usual ones;
5. the net: :func:`~drarl_sumo.fleetlogs.netsynth.synth_net` along the ego's path, and the
   case (``source`` = ``import:dcarl (net synthesised)``) through
   :func:`~drarl_sumo.fleetlogs.tracks_csv.case_from_tracks`, from ``before_s`` before the
   takeover to ``after_s`` after it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drarl_sumo.cases import Case
from drarl_sumo.errors import ConfigError
from drarl_sumo.fleetlogs.tracker import Detections, TrackerConfig, track
from drarl_sumo.fleetlogs.tracks_csv import EGO, HEADING_MIN_SPEED_MPS, ImportConfig, _Rows, case_from_tracks

SOURCE = "import:dcarl (net synthesised)"


@dataclass(frozen=True)
class DcarlConfig:
    """How a DCARL folder becomes a case (units in the names).

    Attributes:
        before_s, after_s: the case's span around the takeover [s].
        duplicate_m: detections of one frame closer than this are one object [m].
        static_m: a track that never gets further than this from its start is static [m].
        pedestrian_mps, cyclist_mps: 90th-percentile speed limits of the kinds [m/s].
        min_track_s: shorter tracks are dropped [s].
        tracker: the tracker's settings.
    """

    before_s: float = 20.0
    after_s: float = 3.0
    duplicate_m: float = 0.3
    static_m: float = 1.0
    pedestrian_mps: float = 2.5
    cyclist_mps: float = 6.0
    min_track_s: float = 1.0
    tracker: TrackerConfig = field(default_factory=TrackerConfig)


@dataclass(frozen=True)
class DcarlLog:
    """A DCARL folder read: the ego's rows, the detection frames, the takeover time [s]."""

    ego_t: np.ndarray
    ego_xy: np.ndarray
    frames: tuple[Detections, ...]
    takeover_t: float


def _table(path: Path, columns: int) -> np.ndarray:
    if not path.is_file():
        raise ConfigError(
            f"{path}: missing (a DCARL folder has automode.txt, traffic.txt, surrounding_obj.txt)"
        )
    try:
        data = np.loadtxt(path, ndmin=2)
    except ValueError as exc:
        raise ConfigError(f"{path}: not a table of numbers ({exc})") from None
    if data.shape[1] < columns or not len(data):
        raise ConfigError(f"{path}: {data.shape[1]} columns, expected at least {columns}")
    if not np.isfinite(data[:, :columns]).all():
        raise ConfigError(f"{path}: a value is not finite")
    return data


def _dedupe(xy: np.ndarray, vxy: np.ndarray, within_m: float) -> tuple[np.ndarray, np.ndarray]:
    keep: list[int] = []
    for i in range(len(xy)):
        if all(np.hypot(*(xy[i] - xy[j])) >= within_m for j in keep):
            keep.append(i)
    return xy[keep], vxy[keep]


def read_dcarl(folder: str | Path, config: DcarlConfig | None = None) -> DcarlLog:
    """The ego, the detection frames and the takeover of a DCARL folder.

    Raises:
        ConfigError: a file missing or malformed, or no takeover (no 2 -> 0 switch).
    """
    cfg = config or DcarlConfig()
    folder = Path(folder)
    mode = _table(folder / "automode.txt", 2)
    switch = np.flatnonzero((mode[:-1, 1] == 2) & (mode[1:, 1] == 0))
    if not len(switch):
        raise ConfigError(f"{folder / 'automode.txt'}: no takeover (no switch from 2 to 0)")
    takeover = float(mode[switch[0] + 1, 0])
    ego = _table(folder / "traffic.txt", 5)
    ego = ego[np.concatenate([[True], np.diff(ego[:, 0]) > 0])]
    det = _table(folder / "surrounding_obj.txt", 5)
    frames = []
    for t in np.unique(det[:, 0]).tolist():
        rows = det[det[:, 0] == t]
        xy, vxy = _dedupe(rows[:, 1:3], rows[:, 3:5], cfg.duplicate_m)
        frames.append(Detections(float(t), xy, vxy))
    return DcarlLog(ego[:, 0], ego[:, 3:5], tuple(frames), takeover)


def _rows(kind: str, t: np.ndarray, xy: np.ndarray, v: np.ndarray) -> _Rows:
    """Rows without yaw or size: the import faces each state along its motion
    (:data:`~drarl_sumo.fleetlogs.tracks_csv.HEADING_MIN_SPEED_MPS`) and sizes it by its kind."""
    nan = np.full((len(t), 1), np.nan)
    return _Rows(kind, t.tolist(), np.column_stack([xy, nan, v, nan, nan]).tolist())


def _ego_rows(log: DcarlLog, lo: float, hi: float) -> _Rows:
    t, xy = log.ego_t, log.ego_xy
    a = np.searchsorted(t, t - 0.25)  # central differences over ~0.5 s
    b = np.minimum(np.searchsorted(t, t + 0.25), len(t) - 1)
    span = t[b] - t[a]
    v = np.where(span[:, None] > 0, (xy[b] - xy[a]) / np.where(span > 0, span, 1.0)[:, None], 0.0)
    keep = (t >= lo) & (t <= hi)
    if not (np.hypot(v[keep, 0], v[keep, 1]) > HEADING_MIN_SPEED_MPS).any():
        raise ConfigError("the ego never moves in the case's span: no heading to give it")
    return _rows("ego", t[keep], xy[keep], v[keep])


def _kind(states: np.ndarray, cfg: DcarlConfig) -> str:
    reach = np.hypot(*(states[:, :2] - states[0, :2]).T).max()
    if reach < cfg.static_m:
        return "static"
    p90 = float(np.percentile(np.hypot(states[:, 2], states[:, 3]), 90))
    if p90 < cfg.pedestrian_mps:
        return "pedestrian"
    return "cyclist" if p90 < cfg.cyclist_mps else "vehicle"


def import_dcarl(
    folder: str | Path,
    *,
    vehicle_id: str = "dcarl",
    case_id: str | None = None,
    config: DcarlConfig | None = None,
) -> Case:
    """The case of a DCARL folder (see the module docstring)."""
    from drarl_sumo.fleetlogs.netsynth import synth_net

    cfg = config or DcarlConfig()
    log = read_dcarl(folder, cfg)
    lo = max(log.takeover_t - cfg.before_s, float(log.ego_t[0]))
    hi = min(log.takeover_t + cfg.after_s, float(log.ego_t[-1]))
    tracks: dict[str, _Rows] = {EGO: _ego_rows(log, lo, hi)}
    frames = tuple(f for f in log.frames if lo - 1.0 <= f.t <= hi)
    for tr in track(frames, cfg.tracker):
        if tr.t[-1] - tr.t[0] < cfg.min_track_s or tr.t[-1] < lo or tr.t[0] > hi:
            continue
        states, t = tr.states(), np.asarray(tr.t)
        inside = (t >= lo) & (t <= hi)
        kind = _kind(states, cfg)
        tracks[f"obj{tr.track_id}"] = _rows(kind, t[inside], states[inside, :2], states[inside, 2:])
    tracks = {k: v for k, v in tracks.items() if v.t}
    ego_xy = np.asarray(tracks[EGO].values)[:, :2]
    net = synth_net(ego_xy)
    name = re.sub(r"[^A-Za-z0-9_-]+", "_", Path(folder).resolve().name)[:40] or "log"
    return case_from_tracks(
        tracks,
        net=net,
        takeover_s=log.takeover_t,
        vehicle_id=vehicle_id,
        case_id=case_id or f"dcarl-{name}-{int(log.takeover_t)}",
        config=ImportConfig(source=SOURCE),
    )
