"""The in-memory disengagement case: frozen dataclasses of numpy arrays plus validation.

A *case* is the last seconds of driving before a safety driver took over: the ego's own
track, the tracks of every surrounding object, and the disengagement time ``d``. This
module is pure (numpy only, no I/O); :mod:`drarl_sumo.mcap_io` converts cases to and from
MCAP files.

Conventions (see ``DESIGN.md``): SI units, positions in SUMO network coordinates [m] at the
*centre* of the object's box, ``yaw`` [rad] counter-clockwise from +x, velocities in the
world frame [m/s]. Object arrays are ``(num_objects, num_frames)``; an object is present in
a frame where ``valid`` is True, and its other entries there are NaN.

Object order: :mod:`drarl_sumo.mcap_io` reads objects in order of first appearance, so a
case survives a write/read round trip exactly when :meth:`Case.canonical` leaves it unchanged.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

import numpy as np

from drarl_sumo.errors import CaseFormatError

CASE_V1 = "drarl.case/1"  # /objects as JSON objects, one per object and frame
CASE_V2 = "drarl.case/2"  # /objects as columns (base64 arrays) beside one /object_table
#: The version the writer writes; the reader reads every one of ``SCHEMA_VERSIONS``.
SCHEMA_VERSION = CASE_V2
SCHEMA_VERSIONS = (CASE_V1, CASE_V2)
OBJECT_KINDS = ("vehicle", "pedestrian", "cyclist", "static")

#: Largest difference [s] between a frame step ``t[i+1] - t[i]`` and ``dt``.
DT_TOLERANCE_S = 1e-6
#: Slack [s] when checking that a time lies inside ``[t[0], t[-1]]``.
TIME_TOLERANCE_S = 1e-9
#: Largest frame time [s] whose nanosecond MCAP log time still fits an int64.
MAX_TIME_S = (2**63 - 1) / 1e9
#: What a case id or a vehicle id may look like (they become parts of zenoh keys and file names):
#: 1 to 128 characters of ``A-Z a-z 0-9 _ . -`` starting with a letter or a digit.
ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")
#: Longest object id [characters] (any characters; an id is a label inside the case).
MAX_OBJECT_ID_CHARS = 128
#: Plausibility bounds: positions [m] (SUMO network coordinates) and box sizes [m]. Speeds have
#: none: logged velocities are finite differences, and SUMO's own jumps (a pedestrian moved 600 m
#: at a dead end) give a few frames of 1 000+ m/s in real generated cases; the reasoning splits
#: such tracks (``FeatureConfig.max_speed_mps``).
MAX_ABS_POSITION_M = 1e7
MAX_SIZE_M = 100.0

_SHA256_HEX = re.compile(r"[0-9a-f]{64}")
_STATE_FIELDS = ("x", "y", "yaw", "vx", "vy")


@dataclass(frozen=True)
class CaseLimits:
    """Upper bounds that protect readers from oversized or hostile cases.

    Reading a case never holds more than a bounded amount of memory, whatever the bytes claim:
    the file itself (``max_bytes``), at most ``max_decoded_bytes`` of decompressed chunk data and
    messages outside chunks (decoded one chunk at a time, each at most ``max_chunk_bytes``), one
    JSON message at a time (:func:`max_message_bytes`), the schema / channel records and the
    case's metadata record (``mcap_io.MAX_DEFINITION_BYTES``, ``MAX_METADATA_BYTES``; every other
    record is skipped unparsed), and the case's arrays (at most ``max_object_frames`` cells of
    ``(N, T)``, checked as the frames come). README ("Case format") states the measured peak.

    Attributes:
        max_objects: most surrounding objects in one case.
        max_frames: most frames in one case (36 000 = one hour at 0.1 s).
        max_bytes: largest serialised (MCAP) case [bytes]; checked before parsing.
        max_object_frames: most cells ``N x T`` of the object arrays (objects times frames,
            present or not): 2 000 000 is e.g. 200 objects over 16.7 minutes.
        max_decoded_bytes: most decompressed chunk bytes in one case [bytes], summed over the
            chunks (a decompression bomb is refused before it is inflated).
        max_chunk_bytes: largest decompressed chunk [bytes] (MCAP writers use 1-4 MiB).
        require_crcs: refuse files without CRCs (a zero data-section or chunk CRC means "not
            computed", and then corruption in transit goes unnoticed). Valid MCAP may omit them;
            ``--allow-no-crc`` (False here) accepts such files.
    """

    max_objects: int = 1000
    max_frames: int = 36000
    max_bytes: int = 64 * 2**20
    max_object_frames: int = 2_000_000
    max_decoded_bytes: int = 128 * 2**20
    max_chunk_bytes: int = 32 * 2**20
    require_crcs: bool = True

    def max_message_bytes(self, topic_objects: bool) -> int:
        """Largest JSON message accepted [bytes]: 4 KiB for an ``/ego`` or ``/disengagement``
        message, plus 1 KiB per object (``max_objects``) for an ``/objects`` message, so that no
        single message is parsed beyond what the object limit allows."""
        return 4096 + (self.max_objects * 1024 if topic_objects else 0)

    def max_table_bytes(self) -> int:
        """Largest ``/object_table`` message (drarl.case/2) accepted [bytes]: 4 KiB plus 2 KiB per
        object, so that every object fits with the longest id escaped (128 characters of 12
        bytes each, ``\\ud83d\\ude00`` in JSON), its kind and its two sizes."""
        return 4096 + self.max_objects * 2048


#: The default limits (a module constant, usable as a default argument).
DEFAULT_LIMITS = CaseLimits()


def _fmt(value: Any) -> str:
    """A number or string as it should appear in an error message (no numpy reprs)."""
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    return repr(value)


def _float_array(field: str, value: Any) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CaseFormatError(f"bad field: {field} is not numeric ({exc})") from exc
    arr.setflags(write=False)
    return arr


def _bool_array(field: str, value: Any) -> np.ndarray:
    try:
        arr = np.array(value, dtype=bool)
    except (TypeError, ValueError) as exc:
        raise CaseFormatError(f"bad field: {field} is not boolean ({exc})") from exc
    arr.setflags(write=False)
    return arr


def _float(field: str, value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError) as exc:
        raise CaseFormatError(f"bad field: {field} = {_fmt(value)} is not a number") from exc


@dataclass(frozen=True, eq=False)
class EgoTrack:
    """The ego vehicle's logged track. Always valid (the ego is present in every frame).

    Attributes:
        x: (T,) box-centre x in SUMO network coordinates [m].
        y: (T,) box-centre y in SUMO network coordinates [m].
        yaw: (T,) heading, counter-clockwise from +x [rad].
        vx: (T,) world-frame velocity along x [m/s].
        vy: (T,) world-frame velocity along y [m/s].
        length_m: box length [m].
        width_m: box width [m].
    """

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    length_m: float
    width_m: float

    def __post_init__(self) -> None:
        for name in _STATE_FIELDS:
            object.__setattr__(self, name, _float_array(f"ego.{name}", getattr(self, name)))
        object.__setattr__(self, "length_m", _float("ego.length_m", self.length_m))
        object.__setattr__(self, "width_m", _float("ego.width_m", self.width_m))

    @property
    def num_frames(self) -> int:
        """T, the number of frames."""
        return int(self.x.shape[0]) if self.x.ndim else 0

    @property
    def speed(self) -> np.ndarray:
        """(T,) speed [m/s]."""
        return np.hypot(self.vx, self.vy)

    @property
    def xy(self) -> np.ndarray:
        """(T, 2) box-centre positions [m]."""
        return np.stack([self.x, self.y], axis=-1)


@dataclass(frozen=True, eq=False)
class ObjectTracks:
    """Logged tracks of the N surrounding objects over T frames.

    Entries where ``valid`` is False hold NaN; the constructor enforces this, so values
    passed for absent frames are discarded.

    Attributes:
        ids: (N,) unique, non-empty object ids.
        kinds: (N,) kinds, each one of :data:`OBJECT_KINDS`.
        x: (N, T) box-centre x in SUMO network coordinates [m].
        y: (N, T) box-centre y [m].
        yaw: (N, T) heading, counter-clockwise from +x [rad].
        vx: (N, T) world-frame velocity along x [m/s].
        vy: (N, T) world-frame velocity along y [m/s].
        length_m: (N,) box length [m].
        width_m: (N,) box width [m].
        valid: (N, T) bool, True where the object was observed.
    """

    ids: tuple[str, ...]
    kinds: tuple[str, ...]
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    valid: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "ids", tuple(self.ids))
        object.__setattr__(self, "kinds", tuple(self.kinds))
        valid = _bool_array("objects.valid", self.valid)
        object.__setattr__(self, "valid", valid)
        for name in _STATE_FIELDS:
            arr = _float_array(f"objects.{name}", getattr(self, name))
            if arr.shape == valid.shape and not valid.all():
                arr = np.where(valid, arr, np.nan)
                arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "length_m", _float_array("objects.length_m", self.length_m))
        object.__setattr__(self, "width_m", _float_array("objects.width_m", self.width_m))

    @classmethod
    def empty(cls, num_frames: int) -> ObjectTracks:
        """No objects over ``num_frames`` frames (arrays of shape ``(0, num_frames)``)."""
        nan = np.full((0, num_frames), np.nan)
        return cls(
            ids=(),
            kinds=(),
            x=nan,
            y=nan,
            yaw=nan,
            vx=nan,
            vy=nan,
            length_m=np.zeros(0),
            width_m=np.zeros(0),
            valid=np.zeros((0, num_frames), dtype=bool),
        )

    @property
    def num_objects(self) -> int:
        """N, the number of objects."""
        return len(self.ids)

    @property
    def num_frames(self) -> int:
        """T, the number of frames."""
        return int(self.valid.shape[1]) if self.valid.ndim == 2 else 0

    @property
    def speed(self) -> np.ndarray:
        """(N, T) speed [m/s]; NaN where not valid."""
        return np.hypot(self.vx, self.vy)

    @property
    def xy(self) -> np.ndarray:
        """(N, T, 2) box-centre positions [m]; NaN where not valid."""
        return np.stack([self.x, self.y], axis=-1)

    def index_of(self, obj_id: str) -> int:
        """Row of object ``obj_id``.

        Raises:
            CaseFormatError: no object has this id.
        """
        try:
            return self.ids.index(obj_id)
        except ValueError:
            raise CaseFormatError(f"unknown object id: {obj_id!r} is not in this case") from None

    def first_frames(self) -> np.ndarray:
        """(N,) int index of each object's first valid frame (T for a never-valid object)."""
        if self.num_objects == 0:
            return np.zeros(0, dtype=np.int64)
        first = np.argmax(self.valid, axis=1)
        return np.where(self.valid.any(axis=1), first, self.num_frames)

    def take(self, rows: Sequence[int]) -> ObjectTracks:
        """The objects at ``rows``, in that order."""
        idx = np.asarray(rows, dtype=np.int64)
        return ObjectTracks(
            ids=tuple(self.ids[i] for i in idx),
            kinds=tuple(self.kinds[i] for i in idx),
            **{name: getattr(self, name)[idx] for name in (*_STATE_FIELDS, "length_m", "width_m", "valid")},
        )

    def sorted_by_first_appearance(self) -> ObjectTracks:
        """The same objects ordered by first valid frame (stable: ties keep their order)."""
        order = np.argsort(self.first_frames(), kind="stable")
        if np.array_equal(order, np.arange(self.num_objects)):
            return self
        return self.take(order)


@dataclass(frozen=True, eq=False)
class Case:
    """One disengagement case.

    Attributes:
        case_id: unique id of the case.
        vehicle_id: id of the fleet vehicle that uploaded it.
        net: name of the SUMO network in ``sumo_nets/``.
        net_sha256: content hash of that network (:func:`drarl_sumo.nets.net_sha256`).
        dt: frame step [s].
        t: (T,) frame times [s], strictly increasing with step ``dt``.
        ego_route: SUMO edge ids of the ego's route.
        disengagement_time: time ``d`` the safety driver took over [s], in ``[t[0], t[-1]]``.
        source: where the case comes from (e.g. ``"fleet"``, ``"generated:<family>"``).
        created_at: creation time, ISO-8601 in UTC.
        ego: the ego's track, T frames.
        objects: the surrounding objects, N x T.
    """

    case_id: str
    vehicle_id: str
    net: str
    net_sha256: str
    dt: float
    t: np.ndarray
    ego_route: tuple[str, ...]
    disengagement_time: float
    source: str
    created_at: str
    ego: EgoTrack
    objects: ObjectTracks

    def __post_init__(self) -> None:
        object.__setattr__(self, "dt", _float("dt", self.dt))
        object.__setattr__(self, "t", _float_array("t", self.t))
        object.__setattr__(self, "ego_route", tuple(self.ego_route))
        object.__setattr__(self, "disengagement_time", _float("disengagement_time", self.disengagement_time))

    # ----------------------------------------------------------------------------- queries

    @property
    def num_frames(self) -> int:
        """T, the number of frames."""
        return int(self.t.shape[0]) if self.t.ndim else 0

    @property
    def duration_s(self) -> float:
        """Time from the first to the last frame [s]."""
        return float(self.t[-1] - self.t[0]) if self.num_frames else 0.0

    @property
    def disengagement_frame(self) -> int:
        """Index of the frame nearest to :attr:`disengagement_time`."""
        return self.frame_index(self.disengagement_time)

    def frame_index(self, time: float) -> int:
        """Index of the frame nearest to ``time`` [s] (the earlier one on a tie).

        Raises:
            CaseFormatError: ``time`` lies outside ``[t[0], t[-1]]`` (or the case has no frames).
        """
        if self.num_frames == 0:
            raise CaseFormatError("empty case: 0 frames")
        time = float(time)
        lo, hi = float(self.t[0]), float(self.t[-1])
        if not (lo - TIME_TOLERANCE_S <= time <= hi + TIME_TOLERANCE_S):
            raise CaseFormatError(
                f"time outside the log: time = {_fmt(time)} s not in [{_fmt(lo)}, {_fmt(hi)}] s"
            )
        right = int(np.searchsorted(self.t, time))
        if right == 0:
            return 0
        if right >= self.num_frames:
            return self.num_frames - 1
        return right if self.t[right] - time < time - self.t[right - 1] else right - 1

    def window(self, k0: int, k1: int) -> Case:
        """Frames ``k0 .. k1 - 1`` of this case (objects never seen in them dropped).

        The disengagement time must lie in the window (it is not moved).
        """
        k0, k1 = max(int(k0), 0), min(int(k1), self.num_frames)
        if k1 <= k0:
            raise CaseFormatError(f"empty window: frames [{k0}, {k1}) of a {self.num_frames}-frame case")
        ego = self.ego
        cut_ego = dataclasses.replace(
            ego, **{name: getattr(ego, name)[k0:k1] for name in ("x", "y", "yaw", "vx", "vy")}
        )
        obj = self.objects
        seen = np.flatnonzero(obj.valid[:, k0:k1].any(axis=1))
        kept = obj.take(seen)
        cut_obj = dataclasses.replace(
            kept, **{name: getattr(kept, name)[:, k0:k1] for name in (*_STATE_FIELDS, "valid")}
        )
        return dataclasses.replace(self, t=self.t[k0:k1], ego=cut_ego, objects=cut_obj)

    def canonical(self) -> Case:
        """This case with its objects in order of first appearance (the order MCAP reading gives)."""
        objects = self.objects.sorted_by_first_appearance()
        return self if objects is self.objects else dataclasses.replace(self, objects=objects)

    def summary(self) -> dict[str, Any]:
        """A JSON-able overview of the case (ids, timing, object counts, ego motion)."""
        kinds = self.objects.kinds
        ego_xy = self.ego.xy
        distance = float(np.sum(np.hypot(*np.diff(ego_xy, axis=0).T))) if self.num_frames > 1 else 0.0
        return {
            "case_id": self.case_id,
            "vehicle_id": self.vehicle_id,
            "net": self.net,
            "net_sha256": self.net_sha256,
            "source": self.source,
            "created_at": self.created_at,
            "dt": self.dt,
            "frames": self.num_frames,
            "t_start": float(self.t[0]) if self.num_frames else None,
            "t_end": float(self.t[-1]) if self.num_frames else None,
            "duration_s": self.duration_s,
            "objects": self.objects.num_objects,
            "objects_per_kind": {kind: kinds.count(kind) for kind in OBJECT_KINDS},
            "disengagement_time": self.disengagement_time,
            "disengagement_frame": self.disengagement_frame if self.num_frames else None,
            "ego_route": list(self.ego_route),
            "ego_distance_m": distance,
            "ego_mean_speed_mps": float(np.mean(self.ego.speed)) if self.num_frames else 0.0,
        }

    # -------------------------------------------------------------------------- validation

    def validate(self, limits: CaseLimits | None = None) -> Case:
        """Check every invariant of the case format.

        Args:
            limits: size bounds; ``None`` means the defaults of :class:`CaseLimits`.

        Returns:
            ``self``, so that ``case = Case(...).validate()`` reads naturally.

        Raises:
            CaseFormatError: the first problem found; the message starts with a short label
                (e.g. ``"time not increasing:"``) and names the field and its value.
        """
        limits = DEFAULT_LIMITS if limits is None else limits
        self._validate_header()
        self._validate_time(limits)
        _validate_ego(self.ego, self.num_frames, bounded=True)
        _validate_objects(self.objects, self.num_frames, limits, bounded=True)
        self._validate_disengagement()
        return self

    def _validate_header(self) -> None:
        for name in ("case_id", "vehicle_id", "net"):
            value = getattr(self, name)
            _check_str(name, value)
            if not value:
                raise CaseFormatError(f"empty id: {name} = ''")
        for name in ("case_id", "vehicle_id"):
            value = getattr(self, name)
            if not ID_PATTERN.fullmatch(value):
                shown = repr(value) if len(value) <= 40 else f"{value[:32]!r}... ({len(value)} chars)"
                raise CaseFormatError(
                    f"bad id: {name} = {shown} must be 1-128 characters of A-Z a-z 0-9 _ . - "
                    "starting with a letter or digit"
                )
        _check_str("net_sha256", self.net_sha256)
        if not _SHA256_HEX.fullmatch(self.net_sha256):
            raise CaseFormatError(
                f"bad net hash: net_sha256 = {self.net_sha256!r} (expected 64 lowercase hex digits)"
            )
        _check_str("source", self.source)
        _check_str("created_at", self.created_at)
        _check_utc_timestamp(self.created_at)
        if not self.ego_route:
            raise CaseFormatError("empty route: ego_route = ()")
        for i, edge in enumerate(self.ego_route):
            _check_str(f"ego_route[{i}]", edge)
            if not edge:
                raise CaseFormatError(f"empty id: ego_route[{i}] = ''")

    def _validate_time(self, limits: CaseLimits) -> None:
        t = self.t
        if t.ndim != 1:
            raise CaseFormatError(f"shape mismatch: t has shape {t.shape}, expected (T,)")
        if t.shape[0] == 0:
            raise CaseFormatError("empty case: 0 frames")
        if t.shape[0] > limits.max_frames:
            raise CaseFormatError(f"too many frames: {t.shape[0]} frames > max_frames = {limits.max_frames}")
        _check_finite("t", t)
        if not (t[0] >= 0.0 and t[-1] <= MAX_TIME_S):
            raise CaseFormatError(
                f"time out of range: t[0] = {_fmt(t[0])}, t[-1] = {_fmt(t[-1])} "
                f"(frame times must lie in [0, {MAX_TIME_S:.6g}] s)"
            )
        steps = np.diff(t)
        bad = np.flatnonzero(steps <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise CaseFormatError(
                f"time not increasing: t[{i}] = {_fmt(t[i])} <= t[{i - 1}] = {_fmt(t[i - 1])}"
            )
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise CaseFormatError(f"inconsistent dt: dt = {_fmt(self.dt)} (must be finite and > 0)")
        off = np.flatnonzero(np.abs(steps - self.dt) > DT_TOLERANCE_S)
        if off.size:
            i = int(off[0]) + 1
            raise CaseFormatError(
                f"inconsistent dt: t[{i}] - t[{i - 1}] = {_fmt(steps[i - 1])} s but dt = {_fmt(self.dt)} s"
            )

    def _validate_disengagement(self) -> None:
        d = self.disengagement_time
        lo, hi = float(self.t[0]), float(self.t[-1])
        if not (math.isfinite(d) and lo - TIME_TOLERANCE_S <= d <= hi + TIME_TOLERANCE_S):
            raise CaseFormatError(
                f"disengagement outside the log: disengagement_time = {_fmt(d)} "
                f"not in [{_fmt(lo)}, {_fmt(hi)}]"
            )


def _check_str(field: str, value: Any) -> None:
    if not isinstance(value, str):
        raise CaseFormatError(f"bad field: {field} = {_fmt(value)} (expected a string)")


def _check_utc_timestamp(value: str) -> None:
    try:
        stamp = datetime.fromisoformat(value)
    except ValueError:
        raise CaseFormatError(f"bad timestamp: created_at = {value!r} is not ISO-8601") from None
    if stamp.utcoffset() != timedelta(0):
        raise CaseFormatError(f"bad timestamp: created_at = {value!r} is not in UTC")


def _check_finite(field: str, arr: np.ndarray, mask: np.ndarray | None = None) -> None:
    bad = ~np.isfinite(arr)
    if mask is not None:
        bad &= mask
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        index = ", ".join(map(str, where))
        raise CaseFormatError(f"non-finite value: {field}[{index}] = {_fmt(arr[where])}")


def _check_shape(field: str, arr: np.ndarray, shape: tuple[int, ...]) -> None:
    if arr.shape != shape:
        raise CaseFormatError(f"shape mismatch: {field} has shape {arr.shape}, expected {shape}")


def _check_size(field: str, value: float, bounded: bool = False) -> None:
    if not (math.isfinite(value) and value > 0):
        raise CaseFormatError(f"non-positive size: {field} = {_fmt(value)} (must be finite and > 0)")
    if bounded and value > MAX_SIZE_M:
        raise CaseFormatError(f"implausible size: {field} = {_fmt(value)} m > {MAX_SIZE_M:g} m")


#: field -> bound of its absolute value (see MAX_ABS_POSITION_M)
_STATE_BOUNDS = {"x": MAX_ABS_POSITION_M, "y": MAX_ABS_POSITION_M}


def _check_states(prefix: str, track: Any, mask: np.ndarray | None, bounded: bool) -> None:
    """Finite states (where ``mask``, if given), and within the plausibility bounds if ``bounded``
    (a case's states; a policy's own history is not held to them)."""
    for name in _STATE_FIELDS:
        arr = getattr(track, name)
        _check_finite(f"{prefix}.{name}", arr, mask)
        bound = _STATE_BOUNDS.get(name)
        if bound is None or not bounded:
            continue
        with np.errstate(invalid="ignore"):
            bad = np.abs(arr) > bound
        if mask is not None:
            bad &= mask
        if bad.any():
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise CaseFormatError(
                f"implausible value: {prefix}.{name}[{', '.join(map(str, where))}] = "
                f"{_fmt(arr[where])} (|{name}| <= {bound:g} m)"
            )


def validate_ego_track(ego: EgoTrack, T: int) -> None:
    """Check an ego track of ``T`` frames (shapes, finite values, positive size).

    Raises:
        CaseFormatError: naming the field and the value.
    """
    _validate_ego(ego, T)


def validate_object_tracks(
    objects: ObjectTracks, T: int, limits: CaseLimits | None = None, *, allow_never_valid: bool = False
) -> None:
    """Check object tracks over ``T`` frames (shapes, ids, kinds, sizes, finite values where valid).

    Args:
        objects: the tracks.
        T: number of frames.
        limits: bounds on the number of objects (default: :class:`CaseLimits`).
        allow_never_valid: accept objects that are absent in every frame (a case may not hold
            them; an episode of the history may).

    Raises:
        CaseFormatError: naming the field and the value.
    """
    _validate_objects(objects, T, limits or CaseLimits(), allow_never_valid=allow_never_valid)


def _validate_ego(ego: EgoTrack, T: int, bounded: bool = False) -> None:
    for name in _STATE_FIELDS:
        _check_shape(f"ego.{name}", getattr(ego, name), (T,))
    _check_states("ego", ego, None, bounded)
    _check_size("ego.length_m", ego.length_m, bounded)
    _check_size("ego.width_m", ego.width_m, bounded)


def _validate_objects(
    objects: ObjectTracks,
    T: int,
    limits: CaseLimits,
    *,
    allow_never_valid: bool = False,
    bounded: bool = False,
) -> None:
    N = len(objects.ids)
    if limits.max_objects < N:
        raise CaseFormatError(f"too many objects: {N} objects > max_objects = {limits.max_objects}")
    if len(objects.kinds) != N:
        raise CaseFormatError(f"shape mismatch: objects.kinds has {len(objects.kinds)} entries, expected {N}")
    _check_shape("objects.valid", objects.valid, (N, T))
    for name in _STATE_FIELDS:
        _check_shape(f"objects.{name}", getattr(objects, name), (N, T))
    _check_shape("objects.length_m", objects.length_m, (N,))
    _check_shape("objects.width_m", objects.width_m, (N,))
    seen: dict[str, int] = {}
    for i, (obj_id, kind) in enumerate(zip(objects.ids, objects.kinds, strict=True)):
        _check_str(f"objects.ids[{i}]", obj_id)
        if not obj_id:
            raise CaseFormatError(f"empty id: objects.ids[{i}] = ''")
        if not obj_id.isascii():  # a lone surrogate (JSON "\ud800") is no text: no file, key or log takes it
            try:
                obj_id.encode("utf-8")
            except UnicodeEncodeError:
                raise CaseFormatError(
                    f"bad id: objects.ids[{i}] = {obj_id[:32]!r} is not text (a lone UTF-16 surrogate)"
                ) from None
        if len(obj_id) > MAX_OBJECT_ID_CHARS:
            raise CaseFormatError(
                f"bad id: objects.ids[{i}] = {obj_id[:32]!r}... has {len(obj_id)} characters "
                f"(at most {MAX_OBJECT_ID_CHARS})"
            )
        if obj_id in seen:
            raise CaseFormatError(f"duplicate object id: {obj_id!r} at objects.ids[{seen[obj_id]}] and [{i}]")
        seen[obj_id] = i
        if kind not in OBJECT_KINDS:
            raise CaseFormatError(
                f"unknown kind: objects.kinds[{i}] = {_fmt(kind)} for object {obj_id!r} "
                f"(known: {', '.join(OBJECT_KINDS)})"
            )
        _check_size(f"objects.length_m[{i}] (object {obj_id!r})", objects.length_m[i], bounded)
        _check_size(f"objects.width_m[{i}] (object {obj_id!r})", objects.width_m[i], bounded)
    _check_states("objects", objects, objects.valid, bounded)
    never = np.flatnonzero(~objects.valid.any(axis=1)) if N else np.zeros(0, dtype=np.int64)
    if never.size and not allow_never_valid:
        i = int(never[0])
        raise CaseFormatError(
            f"object never valid: objects.ids[{i}] = {objects.ids[i]!r} is absent in every frame"
        )


def cases_equal(a: Case, b: Case) -> bool:
    """Exact equality of two cases (NaN equals NaN, so absent entries compare equal).

    Meant for tests: float fields must match bit for bit up to the sign of zero.
    """
    scalars = (
        "case_id",
        "vehicle_id",
        "net",
        "net_sha256",
        "dt",
        "ego_route",
        "disengagement_time",
        "source",
        "created_at",
    )
    if any(getattr(a, name) != getattr(b, name) for name in scalars):
        return False
    if not _arrays_equal(a.t, b.t):
        return False
    if (a.ego.length_m, a.ego.width_m) != (b.ego.length_m, b.ego.width_m):
        return False
    if not all(_arrays_equal(getattr(a.ego, n), getattr(b.ego, n)) for n in _STATE_FIELDS):
        return False
    oa, ob = a.objects, b.objects
    if (oa.ids, oa.kinds) != (ob.ids, ob.kinds):
        return False
    return all(
        _arrays_equal(getattr(oa, n), getattr(ob, n))
        for n in (*_STATE_FIELDS, "length_m", "width_m", "valid")
    )


def _arrays_equal(a: np.ndarray, b: np.ndarray) -> bool:
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype == bool:
        return bool(np.array_equal(a, b))
    return bool(np.array_equal(a, b, equal_nan=True))
