"""A team's own tracks as a case: ``drarl import tracks FILE.csv --net NET --takeover T``.

The CSV (a header row, then one row per object per time; rows in any order; ``#`` lines are
comments)::

    t,id,kind,x,y,yaw,vx,vy,length,width
    1592113644.87,ego,ego,-1200.37,1395.44,1.57,0.0,5.1,4.6,1.9
    1592113644.87,ped7,pedestrian,-1193.36,1410.15,,0.75,5.52,,

- ``t`` [s] on any clock (Unix seconds give the case its ``created_at``); ``id`` a track id
  (``ego`` for the ego's rows); ``kind`` one of ``vehicle pedestrian cyclist static`` (``ego``
  for the ego); ``x, y`` [m] in the net's coordinates; ``vx, vy`` [m/s]; ``yaw`` [rad,
  counter-clockwise from +x] may be empty (then the direction of motion, or the last known);
  ``length, width`` [m] may be empty (then the kind's usual size).
- The case gets frames every ``dt`` (0.1 s) over the ego's span, each track linearly
  interpolated between its rows and absent where its nearest row is more than ``max_gap_s``
  away; ``t`` starts at 0 at the ego's first row; the ego route is the net's edges under the
  ego's path (the nearest lane running its way, frame by frame).

Every problem is a ``ConfigError`` naming the line and the column.
"""

from __future__ import annotations

import csv
import hashlib
import math
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from drarl_sumo.cases import OBJECT_KINDS, Case, EgoTrack, ObjectTracks
from drarl_sumo.errors import ConfigError, SimError

COLUMNS = ("t", "id", "kind", "x", "y", "yaw", "vx", "vy", "length", "width")
OPTIONAL = frozenset({"yaw", "length", "width"})
EGO = "ego"
#: Usual box sizes (length, width) [m] of a kind when the CSV has none.
DEFAULT_SIZE_M = {
    "vehicle": (4.5, 1.8),
    "pedestrian": (0.5, 0.5),
    "cyclist": (1.8, 0.6),
    "static": (4.5, 1.8),
}
#: A row without a yaw faces its direction of motion when it moves at least this fast [m/s].
HEADING_MIN_SPEED_MPS = 0.3
#: Times above this are taken as Unix seconds (the case's created_at is then the first one).
UNIX_EPOCH_FLOOR_S = 1e9


@dataclass(frozen=True)
class ImportConfig:
    """How tracks become a case.

    Attributes:
        dt: frame step of the case [s].
        max_gap_s: a track is absent at a frame whose nearest row is further than this [s].
        source: the case's ``source``.
    """

    dt: float = 0.1
    max_gap_s: float = 0.3
    source: str = "import:tracks"


@dataclass
class _Rows:
    kind: str
    t: list[float]
    values: list[list[float]]  # x, y, yaw (nan: none), vx, vy, length (nan), width (nan)


def _parse_row(path: Path, n: int, cell: dict[str, str]) -> tuple[str, str, list[float]]:
    """``(id, kind, [t, x, y, yaw, vx, vy, length, width])`` of one line (nan: an empty optional)."""
    oid, kind = cell["id"], cell["kind"]
    if not oid:
        raise ConfigError(f"{path}:{n}: empty id")
    if EGO in (oid, kind):
        if oid != EGO or kind != EGO:
            raise ConfigError(f"{path}:{n}: the ego's rows have id 'ego' and kind 'ego'")
    elif kind not in OBJECT_KINDS:
        raise ConfigError(f"{path}:{n}: kind {kind!r} (one of {', '.join(OBJECT_KINDS)}, or ego)")
    numbers = []
    for c in ("t", "x", "y", "yaw", "vx", "vy", "length", "width"):
        text = cell[c]
        if not text and c in OPTIONAL:
            numbers.append(math.nan)
            continue
        try:
            value = float(text)
        except ValueError:
            raise ConfigError(f"{path}:{n}: column {c} = {text!r} is not a number") from None
        if not math.isfinite(value) or (c in ("length", "width") and value <= 0):
            raise ConfigError(f"{path}:{n}: column {c} = {text!r} out of range")
        numbers.append(value)
    return oid, kind, numbers


def read_tracks(path: str | Path) -> dict[str, _Rows]:
    """The CSV's rows by track id (checked: columns, numbers, kinds, one kind per id)."""
    path = Path(path)
    tracks: dict[str, _Rows] = {}
    # utf-8-sig: a spreadsheet's export starts with a byte-order mark; one line is one row (the
    # format has no quoted newlines), so an error names the file's own line number
    with path.open(newline="", encoding="utf-8-sig") as f:
        lines = [(n, line) for n, line in enumerate(f, start=1) if not line.lstrip().startswith("#")]
    lines = [(n, line) for n, line in lines if line.strip()]
    if not lines:
        raise ConfigError(f"{path}: empty (expected a header row {','.join(COLUMNS)})")
    header = [h.strip() for h in next(csv.reader([lines[0][1]]))]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise ConfigError(f"{path}:{lines[0][0]}: the header lacks {missing} (columns: {','.join(COLUMNS)})")
    col = {c: header.index(c) for c in COLUMNS}
    for n, line in lines[1:]:
        row = next(csv.reader([line]))
        if len(row) < len(header):
            raise ConfigError(f"{path}:{n}: {len(row)} cells, the header has {len(header)}")
        oid, kind, numbers = _parse_row(path, n, {c: row[i].strip() for c, i in col.items()})
        entry = tracks.setdefault(oid, _Rows(kind, [], []))
        if entry.kind != kind:
            raise ConfigError(f"{path}:{n}: {oid!r} was a {entry.kind}, is a {kind} here")
        entry.t.append(numbers[0])
        entry.values.append(numbers[1:])
    if EGO not in tracks:
        raise ConfigError(f"{path}: no ego rows (id 'ego', kind 'ego')")
    return tracks


def _resample(rows: _Rows, frames: np.ndarray, max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``(5, T)`` x, y, yaw, vx, vy at ``frames`` and the frames present."""
    order = np.argsort(rows.t, kind="stable")
    t = np.asarray(rows.t)[order]
    v = np.asarray(rows.values, dtype=np.float64)[order]
    if np.any(np.diff(t) <= 0):
        raise ConfigError(f"a {rows.kind} track has two rows at the same time t = {t[np.diff(t) <= 0][0]!r}")
    yaw = v[:, 2].copy()
    moving = np.hypot(v[:, 3], v[:, 4]) > HEADING_MIN_SPEED_MPS
    yaw = np.where(np.isnan(yaw) & moving, np.arctan2(v[:, 4], v[:, 3]), yaw)
    known = ~np.isnan(yaw)
    yaw = np.interp(np.arange(len(t)), np.flatnonzero(known), yaw[known]) if known.any() else np.zeros(len(t))
    yaw = np.unwrap(yaw)
    out = np.stack([np.interp(frames, t, col) for col in (v[:, 0], v[:, 1], yaw, v[:, 3], v[:, 4])])
    out[2] = (out[2] + math.pi) % (2 * math.pi) - math.pi
    after = np.searchsorted(t, frames)
    nearest = np.minimum(
        np.abs(t[np.clip(after, 0, len(t) - 1)] - frames),
        np.abs(t[np.clip(after - 1, 0, len(t) - 1)] - frames),
    )
    present = (frames >= t[0] - 1e-9) & (frames <= t[-1] + 1e-9) & (nearest <= max_gap_s + 1e-9)
    return out, present


def _size(rows: _Rows) -> tuple[float, float]:
    v = np.asarray(rows.values, dtype=np.float64)
    default = DEFAULT_SIZE_M.get(rows.kind, (4.5, 1.8))
    length = float(np.nanmedian(v[:, 5])) if np.isfinite(v[:, 5]).any() else default[0]
    width = float(np.nanmedian(v[:, 6])) if np.isfinite(v[:, 6]).any() else default[1]
    return length, width


def ego_route_of(net: str, ego: EgoTrack) -> tuple[str, ...]:
    """The net's normal edges under the ego's path, in the order it drives them."""
    from drarl_sumo.sim.netgeom import nearest_lane

    route: list[str] = []
    for x, y, yaw in zip(ego.x.tolist(), ego.y.tolist(), ego.yaw.tolist(), strict=True):
        try:
            edge = nearest_lane(net, x, y, yaw=yaw, normal_only=True).edge_id
        except SimError:
            continue
        if not route or route[-1] != edge:
            route.append(edge)
    if not route:
        raise ConfigError(f"the ego's path is on no lane of net {net!r} (are x, y in its coordinates?)")
    return tuple(route)


def case_from_tracks(
    tracks: dict[str, _Rows],
    *,
    net: str,
    takeover_s: float,
    vehicle_id: str,
    case_id: str,
    created_at: str | None = None,
    config: ImportConfig | None = None,
) -> Case:
    """The case of :func:`read_tracks`' tracks (see the module docstring).

    Raises:
        ConfigError: the takeover outside the ego's span, a net that is not shipped.
    """
    from drarl_sumo.nets import get_net

    cfg = config or ImportConfig()
    info = get_net(net)
    ego_rows = tracks[EGO]
    t0, t1 = min(ego_rows.t), max(ego_rows.t)
    if not t0 <= takeover_s <= t1:
        raise ConfigError(f"--takeover {takeover_s!r} is outside the ego's rows ({t0!r} .. {t1!r})")
    # Pitfall: on a Unix-second clock t carries ~1e-7 s of rounding: 1e-3 frames of slack
    frames = t0 + cfg.dt * np.arange(math.floor((t1 - t0) / cfg.dt + 1e-3) + 1)
    state, _ = _resample(ego_rows, frames, math.inf)
    length, width = _size(ego_rows)
    ego = EgoTrack(*state, length_m=length, width_m=width)
    ids = [oid for oid in tracks if oid != EGO]
    rows = [(oid, *_resample(tracks[oid], frames, cfg.max_gap_s)) for oid in ids]
    rows = [(oid, s, p) for oid, s, p in rows if p.any()]
    rows.sort(key=lambda r: (int(np.argmax(r[2])), ids.index(r[0])))  # by first appearance
    N, T = len(rows), len(frames)
    cols = np.full((5, N, T), np.nan)
    valid = np.zeros((N, T), dtype=bool)
    for i, (_, s, p) in enumerate(rows):
        cols[:, i, p] = s[:, p]
        valid[i] = p
    sizes = np.array([_size(tracks[oid]) for oid, _, _ in rows], dtype=np.float64).reshape(N, 2)
    objects = ObjectTracks(
        ids=tuple(oid for oid, _, _ in rows),
        kinds=tuple(tracks[oid].kind for oid, _, _ in rows),
        x=cols[0], y=cols[1], yaw=cols[2], vx=cols[3], vy=cols[4],
        length_m=sizes[:, 0], width_m=sizes[:, 1], valid=valid,
    )  # fmt: skip
    if created_at is None:
        when = datetime.fromtimestamp(t0, tz=UTC) if t0 > UNIX_EPOCH_FLOOR_S else datetime.now(tz=UTC)
        created_at = when.isoformat(timespec="seconds")
    d = frames[int(np.argmin(np.abs(frames - takeover_s)))]
    case = Case(
        case_id=case_id,
        vehicle_id=vehicle_id,
        net=net,
        net_sha256=info.sha256,
        dt=cfg.dt,
        t=np.round(frames - t0, 6),
        ego_route=ego_route_of(net, ego),
        disengagement_time=round(float(d - t0), 6),
        source=cfg.source,
        created_at=created_at,
        ego=ego,
        objects=objects,
    )
    return case.validate()


def import_tracks_csv(
    path: str | Path,
    *,
    net: str,
    takeover_s: float,
    vehicle_id: str = "imported",
    case_id: str | None = None,
    created_at: str | None = None,
    config: ImportConfig | None = None,
) -> Case:
    """``drarl import tracks``: the case of a tracks CSV (its id from the file's bytes by default)."""
    path = Path(path)
    if case_id is None:
        case_id = "imp-" + hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    return case_from_tracks(
        read_tracks(path),
        net=net,
        takeover_s=takeover_s,
        vehicle_id=vehicle_id,
        case_id=case_id,
        created_at=created_at,
        config=config,
    )
