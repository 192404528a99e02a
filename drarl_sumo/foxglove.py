"""A case as a Foxglove 3D scene: the case file again, with Foxglove's own messages beside it.

``drarl case export CASE --foxglove OUT.mcap [--reasons reasons.jsonl]`` and ``drarl reason
... --foxglove DIR`` write it. The export is still a valid case (``drarl case validate`` reads
it: readers skip channels that are not the case's), on the case's real clock: every log time is
``created_at`` + t, so Foxglove's timeline shows the day of the drive, not 1970. Beside the
case's JSON topics:

- ``/foxglove/map`` (one ``foxglove.SceneUpdate`` at the first frame, kept for the whole
  log): the net's lanes as line primitives, roads grey, sidewalks and walking areas beige,
  crossings white, each lane's outline;
- ``/foxglove/scene`` (one ``foxglove.SceneUpdate`` per frame): the ego (red) and every
  object as a box coloured by kind (the plots' colours), its id as text above it; the reason
  objects in magenta from their onset ``b`` on, labelled ``reason``; each update first deletes
  the previous frame's entities (objects come and go);
- ``/foxglove/tf`` (``foxglove.FrameTransform`` per frame): ``map`` -> ``ego``, so a panel can
  follow the ego;
- ``/foxglove/predictions`` (``foxglove.PointCloud`` per frame, only with :class:`Clouds`, as
  ``drarl reason --foxglove`` writes): at each tested frame t, where the predictor expected
  each tested object ``gamma`` later (the first ``CLOUD_POINTS`` of its samples, in the
  object's colour, magenta where the pair is OOD: ``e < e_o``; a ``log10_e`` field to colour
  by), the convention of the paper's figure and ``drarl reason --plot``; and in
  ``/foxglove/scene`` the real position at t + gamma as a small sphere (entity
  ``<id>@t+gamma``, its ``e`` in the entity's metadata). Frames without tested pairs get an
  empty cloud, so no stale cloud stays on screen.

The schemas are Foxglove's published protobuf definitions (the ``foxglove-schemas-protobuf``
package, written as ``FileDescriptorSet`` schemas, the encoding Foxglove decodes natively):
typed messages checked by protobuf as they are built, a small pure-Python package, and the
same definitions Foxglove's own SDKs write. :func:`render_export` draws an export's scene
from the exported messages alone (the README's picture), which also checks what was written.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import UTC, datetime
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np

from drarl_sumo.cases import DEFAULT_LIMITS, Case, CaseLimits
from drarl_sumo.mcap_io import TOPIC_DISENGAGEMENT, ExtraChannel, read_channels, write_case_with
from drarl_sumo.reasons import ReasonRecord

MAP_TOPIC = "/foxglove/map"
SCENE_TOPIC = "/foxglove/scene"
TF_TOPIC = "/foxglove/tf"
PREDICTIONS_TOPIC = "/foxglove/predictions"
#: Predicted positions drawn per tested pair (the first of its ``samples``; iid draws, so a fair
#: subsample): with all 1 000, the export of the cut_in sample is 1.24 MB instead of 0.36.
CLOUD_POINTS = 100
WORLD_FRAME = "map"
EGO_FRAME = "ego"
#: Box height of each kind [m] (cases carry length and width only).
HEIGHT_M = {"vehicle": 1.5, "cyclist": 1.7, "pedestrian": 1.8, "static": 1.5}
EGO_RGBA = (0.85, 0.1, 0.1, 1.0)
REASON_RGBA = (0.75, 0.0, 0.75, 1.0)
LANE_RGBA = {
    "road": (0.55, 0.55, 0.55, 1.0),
    "internal": (0.65, 0.65, 0.65, 1.0),
    "sidewalk": (0.8, 0.7, 0.5, 1.0),
    "walkingarea": (0.8, 0.7, 0.5, 1.0),
    "crossing": (0.95, 0.95, 0.95, 1.0),
}


def _descriptor_set(message_class) -> bytes:
    """The serialised ``FileDescriptorSet`` of a protobuf message type and its dependencies."""
    from google.protobuf import descriptor_pb2

    files: dict[str, Any] = {}

    def add(fd) -> None:
        if fd.name in files:
            return
        for dep in fd.dependencies:
            add(dep)
        proto = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(proto)
        files[fd.name] = proto

    add(message_class.DESCRIPTOR.file)
    out = descriptor_pb2.FileDescriptorSet()
    out.file.extend(files.values())
    return out.SerializeToString()


#: A cloud point as ``PREDICTIONS_TOPIC`` packs it (Foxglove reads ``red`` .. ``alpha`` as colour).
_POINT = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
     ("alpha", "u1"), ("log10_e", "<f4")]
)  # fmt: skip


@dataclass(frozen=True, eq=False)
class Clouds:
    """The predicted positions of a reasoned case's tested pairs (:class:`PairScores` of
    :mod:`drarl_sumo.reasoning.reason`, kept samples), to draw beside the scene.

    Attributes:
        object_row: (P,) object row of each pair; ``time``: (P,) its t [s].
        samples: (P, S, 2) predicted world positions at t + gamma [m] (S <= ``CLOUD_POINTS``).
        real: (P, 2) where the object really was at t + gamma [m]; ``e``: (P,) its OOD score.
        e_o: the threshold the reasoning used (a pair with ``e < e_o`` is OOD).
    """

    object_row: np.ndarray
    time: np.ndarray
    samples: np.ndarray
    real: np.ndarray
    e: np.ndarray
    e_o: float

    @classmethod
    def of(cls, reason: Any, points: int = CLOUD_POINTS) -> Clouds:
        """From a :class:`~drarl_sumo.reasoning.reason.Reason` reasoned with ``keep_samples``."""
        s = reason.scores
        if s.samples is None:
            raise ValueError("the clouds need the predicted samples (reason_case(..., keep_samples=True))")
        return cls(s.object_row, s.time, s.samples[:, :points], s.real, s.e, float(reason.config.e_o))

    def by_frame(self, t: np.ndarray) -> list[np.ndarray]:
        """The pairs tested at each of the frame times ``t`` (T,), ascending, found in one pass."""
        k = np.searchsorted(t, self.time - 1e-6)
        hit = k < len(t)
        hit[hit] = np.abs(t[k[hit]] - self.time[hit]) < 1e-6
        pairs = np.flatnonzero(hit)
        frames = k[pairs]
        order = np.argsort(frames, kind="stable")  # stable: each frame's pairs stay ascending
        bounds = np.searchsorted(frames[order], np.arange(len(t) + 1))
        return [pairs[order[a:b]] for a, b in pairwise(bounds.tolist())]


def _channels(clouds: bool = False) -> list[ExtraChannel]:
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    def channel(topic: str, message_class, schema: bytes | None = None) -> ExtraChannel:
        schema = _descriptor_set(message_class) if schema is None else schema
        return ExtraChannel(topic, message_class.DESCRIPTOR.full_name, "protobuf", schema, "protobuf")

    scene = _descriptor_set(SceneUpdate)
    channels = [
        channel(MAP_TOPIC, SceneUpdate, scene),
        channel(SCENE_TOPIC, SceneUpdate, scene),
        channel(TF_TOPIC, FrameTransform),
    ]
    return [*channels, channel(PREDICTIONS_TOPIC, PointCloud)] if clouds else channels


def clock_of(case: Case) -> float:
    """The case's real clock: ``created_at`` in seconds since the epoch (t is added to it)."""
    return datetime.fromisoformat(case.created_at.replace("Z", "+00:00")).timestamp()


def _stamp(msg, seconds: float) -> None:
    whole = math.floor(seconds)
    msg.seconds, msg.nanos = int(whole), min(round((seconds - whole) * 1e9), 999_999_999)


def _rgba(colour) -> tuple[float, float, float, float]:
    from matplotlib.colors import to_rgba

    return tuple(float(c) for c in to_rgba(colour))  # type: ignore[return-value]


def _map_update(case: Case, seconds: float):
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    from drarl_sumo.sim.netgeom import lane_shapes
    from drarl_sumo.viz import lane_polygon

    update = SceneUpdate()
    entity = update.entities.add(frame_id=WORLD_FRAME, id="net")
    _stamp(entity.timestamp, seconds)
    entity.metadata.add(key="net", value=case.net)
    for shape in lane_shapes(case.net):
        if len(shape.points) < 2:
            continue
        outline = shape.points if shape.role == "walkingarea" else lane_polygon(shape.points, shape.width_m)
        line = entity.lines.add(type=LinePrimitive.LINE_LOOP, thickness=0.08, scale_invariant=False)
        line.pose.orientation.w = 1.0
        r, g, b, a = LANE_RGBA.get(shape.role, (0.6, 0.6, 0.6, 1.0))
        line.color.r, line.color.g, line.color.b, line.color.a = r, g, b, a
        for x, y in np.asarray(outline, dtype=np.float64).tolist():
            line.points.add(x=x, y=y, z=0.0)
    return update


def _cloud_message(case: Case, clouds: Clouds, pairs: np.ndarray, kind_rgba: dict, seconds: float):
    """The ``foxglove.PointCloud`` of the pairs tested at one frame (see the module docstring)."""
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    msg = PointCloud(frame_id=WORLD_FRAME, point_stride=_POINT.itemsize)
    _stamp(msg.timestamp, seconds)
    msg.pose.orientation.w = 1.0
    for name in _POINT.names:
        kind = PackedElementField.UINT8 if _POINT[name] == np.uint8 else PackedElementField.FLOAT32
        msg.fields.add(name=name, offset=_POINT.fields[name][1], type=kind)
    S = clouds.samples.shape[1]
    points = np.zeros((pairs.size, S), dtype=_POINT)
    for j, p in enumerate(pairs.tolist()):
        ood = clouds.e[p] < clouds.e_o
        kind = case.objects.kinds[clouds.object_row[p]]
        rgba = REASON_RGBA if ood else kind_rgba.get(kind, (0.5, 0.5, 0.5, 1.0))
        row = points[j]
        row["x"], row["y"] = clouds.samples[p, :, 0], clouds.samples[p, :, 1]
        row["z"] = 0.1
        row["red"], row["green"], row["blue"] = (round(255 * c) for c in rgba[:3])
        row["alpha"] = 200 if ood else 110
        row["log10_e"] = math.log10(max(float(clouds.e[p]), 1e-300))
    msg.data = points.tobytes()
    return msg


def _add_real_positions(update, case: Case, clouds: Clouds, pairs: np.ndarray, seconds: float) -> None:
    """Where each object tested at this frame really was at t + gamma: a small sphere."""
    for p in pairs.tolist():
        oid = case.objects.ids[clouds.object_row[p]]
        entity = update.entities.add(frame_id=WORLD_FRAME, id=f"{oid}@t+gamma")
        _stamp(entity.timestamp, seconds)
        entity.metadata.add(key="e", value=f"{float(clouds.e[p]):.3g}")
        sphere = entity.spheres.add()
        sphere.pose.position.x, sphere.pose.position.y = (float(v) for v in clouds.real[p])
        sphere.pose.position.z = 0.3
        sphere.pose.orientation.w = 1.0
        sphere.size.x = sphere.size.y = sphere.size.z = 0.6
        ood = clouds.e[p] < clouds.e_o
        sphere.color.r, sphere.color.g, sphere.color.b, sphere.color.a = (
            REASON_RGBA if ood else (0.05, 0.05, 0.05, 1.0)
        )


def _frame_messages(case: Case, reason: ReasonRecord | None, clock_s: float, clouds: Clouds | None = None):
    """``extra_messages(k)`` for :func:`~drarl_sumo.mcap_io.write_case_with`."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    from drarl_sumo.viz import KIND_COLOURS

    kind_rgba = {kind: _rgba(colour) for kind, colour in KIND_COLOURS.items()}
    onsets = {o.id: o.b_time for o in reason.objects} if reason is not None else {}
    cloud_pairs = clouds.by_frame(case.t) if clouds is not None else []
    obj, ego = case.objects, case.ego

    def box(update, entity_id: str, x, y, yaw, length, width, height, rgba, label: str, seconds: float):
        entity = update.entities.add(frame_id=WORLD_FRAME, id=entity_id)
        _stamp(entity.timestamp, seconds)
        cube = entity.cubes.add()
        cube.pose.position.x, cube.pose.position.y, cube.pose.position.z = x, y, height / 2
        cube.pose.orientation.z, cube.pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
        cube.size.x, cube.size.y, cube.size.z = length, width, height
        cube.color.r, cube.color.g, cube.color.b, cube.color.a = rgba
        text = entity.texts.add(billboard=True, font_size=12.0, scale_invariant=True, text=label)
        text.pose.position.x, text.pose.position.y, text.pose.position.z = x, y, height + 0.8
        text.pose.orientation.w = 1.0
        text.color.r = text.color.g = text.color.b = text.color.a = 1.0

    def messages(k: int) -> Iterable[tuple[str, bytes]]:
        t = float(case.t[k])
        seconds = clock_s + t
        if k == 0:
            yield MAP_TOPIC, _map_update(case, seconds).SerializeToString()
        update = SceneUpdate()
        gone = update.deletions.add(type=SceneEntityDeletion.ALL)
        _stamp(gone.timestamp, seconds)
        box(update, "ego", float(ego.x[k]), float(ego.y[k]), float(ego.yaw[k]), ego.length_m, ego.width_m,
            1.5, EGO_RGBA, "ego", seconds)  # fmt: skip
        for i in np.flatnonzero(obj.valid[:, k]).tolist():
            oid, kind = obj.ids[i], obj.kinds[i]
            hot = oid in onsets and t >= onsets[oid]
            box(
                update,
                oid,
                float(obj.x[i, k]),
                float(obj.y[i, k]),
                float(obj.yaw[i, k]),
                float(obj.length_m[i]),
                float(obj.width_m[i]),
                HEIGHT_M.get(kind, 1.5),
                REASON_RGBA if hot else kind_rgba.get(kind, (0.0, 0.0, 0.0, 1.0)),
                f"{oid} (reason)" if hot else oid,
                seconds,
            )
        if clouds is None:
            yield SCENE_TOPIC, update.SerializeToString()
        else:
            pairs = cloud_pairs[k]
            _add_real_positions(update, case, clouds, pairs, seconds)
            yield SCENE_TOPIC, update.SerializeToString()
            cloud = _cloud_message(case, clouds, pairs, kind_rgba, seconds)
            yield PREDICTIONS_TOPIC, cloud.SerializeToString()
        tf = FrameTransform(parent_frame_id=WORLD_FRAME, child_frame_id=EGO_FRAME)
        _stamp(tf.timestamp, seconds)
        tf.translation.x, tf.translation.y = float(ego.x[k]), float(ego.y[k])
        yaw = float(ego.yaw[k])
        tf.rotation.z, tf.rotation.w = math.sin(yaw / 2), math.cos(yaw / 2)
        yield TF_TOPIC, tf.SerializeToString()

    return messages


def export_foxglove(
    case: Case,
    out: str | Path,
    reason: ReasonRecord | None = None,
    *,
    clouds: Clouds | None = None,
    limits: CaseLimits | None = None,
) -> Path:
    """Write ``case`` as a Foxglove scene to ``out`` (see the module docstring).

    Args:
        case: the case.
        out: the ``.mcap`` to write (atomically).
        reason: its reason (``drarl reason --json``): the reason objects are highlighted from
            their onset on; None: no highlight.
        clouds: the predicted positions of its tested pairs (``Clouds.of(reason)``), drawn on
            ``/foxglove/predictions``; None: no such topic.
        limits: the limits the export must still be a case under (default: the defaults; the
            Foxglove channels count against ``max_decoded_bytes`` too).

    Raises:
        ConfigError: a reason of another case, or an export that would not be a valid case.
    """
    from drarl_sumo.errors import ConfigError

    if reason is not None and reason.case_id != case.case_id:
        raise ConfigError(f"the reason is for case {reason.case_id!r}, not {case.case_id!r}")
    clock_s = clock_of(case)
    return write_case_with(
        case,
        out,
        clock_s=clock_s,
        extra=_channels(clouds is not None),
        extra_messages=_frame_messages(case, reason, clock_s, clouds),
        limits=limits or DEFAULT_LIMITS,
    )


def read_export(path: str | Path) -> dict[str, Any]:
    """An export read back with the plain MCAP reader: ``{"schemas": {topic: name}, "counts":
    {topic: n}, "first_log_time_ns", "disengagement_ns", "map": SceneUpdate, "scenes": [(log
    time, SceneUpdate)], "tf": [FrameTransform], "predictions": {log time: PointCloud}}``."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    out: dict[str, Any] = {"schemas": {}, "counts": {}, "first_log_time_ns": None, "scenes": [], "tf": []}
    out["predictions"] = {}
    for topic, schema, log_time, data in read_channels(Path(path).read_bytes()):
        out["schemas"][topic] = schema
        out["counts"][topic] = out["counts"].get(topic, 0) + 1
        if out["first_log_time_ns"] is None:
            out["first_log_time_ns"] = log_time
        if topic == MAP_TOPIC:
            out["map"] = SceneUpdate.FromString(data)
        elif topic == SCENE_TOPIC:
            out["scenes"].append((log_time, SceneUpdate.FromString(data)))
        elif topic == TF_TOPIC:
            out["tf"].append(FrameTransform.FromString(data))
        elif topic == PREDICTIONS_TOPIC:
            out["predictions"][log_time] = PointCloud.FromString(data)
        elif topic == TOPIC_DISENGAGEMENT:
            out["disengagement_ns"] = log_time
    return out


def cloud_points(cloud) -> np.ndarray:
    """A ``foxglove.PointCloud`` of ``/foxglove/predictions`` as a structured array (``_POINT``);
    its fields and stride are checked against the layout this module writes."""
    fields = {f.name: f.offset for f in cloud.fields}
    if cloud.point_stride != _POINT.itemsize or fields != {n: _POINT.fields[n][1] for n in _POINT.names}:
        raise ValueError(f"not a {PREDICTIONS_TOPIC} cloud of this exporter: fields {fields}")
    return np.frombuffer(cloud.data, dtype=_POINT)


def _draw_map(ax, found: dict[str, Any]) -> None:
    for entity in found["map"].entities if "map" in found else ():
        for line in entity.lines:
            pts = np.array([[p.x, p.y] for p in line.points])
            if len(pts):
                pts = np.vstack([pts, pts[:1]])
                ax.plot(pts[:, 0], pts[:, 1], color=(line.color.r, line.color.g, line.color.b), linewidth=0.6)


def _draw_update(ax, update) -> dict[str, tuple[float, float]]:
    """One scene update's boxes, real positions at t + gamma and labels; returns each box's xy."""
    from matplotlib.patches import Polygon

    from drarl_sumo.sim.geometry import box_corners

    centres: dict[str, tuple[float, float]] = {}
    for entity in update.entities:
        for cube in entity.cubes:
            q = cube.pose.orientation
            yaw = 2 * math.atan2(q.z, q.w)
            corners = box_corners(cube.pose.position.x, cube.pose.position.y, yaw, cube.size.x, cube.size.y)
            colour = (cube.color.r, cube.color.g, cube.color.b)
            ax.add_patch(Polygon(corners, closed=True, facecolor=colour, edgecolor="black", linewidth=0.5))
            centres[entity.id] = (cube.pose.position.x, cube.pose.position.y)
        for sphere in entity.spheres:
            at, colour = sphere.pose.position, (sphere.color.r, sphere.color.g, sphere.color.b)
            ax.plot(at.x, at.y, "x", color=colour, markersize=6, mew=1.2, zorder=5)
        for text in entity.texts:
            if entity.id != "ego":
                reason = "(reason)" in text.text
                ax.annotate(
                    text.text,
                    (text.pose.position.x, text.pose.position.y),
                    textcoords="offset points",
                    xytext=(4, 6),
                    fontsize=7,
                    color="#c000c0" if reason else "0.25",
                    fontweight="bold" if reason else "normal",
                    bbox={"facecolor": "white", "alpha": 0.7, "linewidth": 0, "pad": 1},
                )
    return centres


def render_export(
    path: str | Path,
    png: str | Path,
    *,
    at_s: float | None = None,
    view_m: float = 70.0,
    focus: str = "ego",
) -> Path:
    """Draw an export's scene from its messages alone: the map's lines and the scene update at
    ``at_s`` seconds after the first (default: the last before the disengagement), top-down,
    ``view_m`` wide around the entity ``focus`` (an object id, or the ego); with
    ``/foxglove/predictions``, that frame's predicted clouds and real positions (x).

    Raises:
        ValueError: no scene in the export, or no ``focus`` in the frame drawn.
    """
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    found = read_export(path)
    scenes = found["scenes"]
    if not scenes:
        raise ValueError(f"{path}: no {SCENE_TOPIC} messages")
    t0 = scenes[0][0]
    if at_s is None:
        d_ns = found.get("disengagement_ns")
        times = [ns for ns, _ in scenes]
        pick = len(scenes) - 1 if d_ns is None else max(0, bisect.bisect_right(times, d_ns) - 1)
    else:
        pick = int(np.argmin([abs((ns - t0) / 1e9 - at_s) for ns, _ in scenes]))
    log_time, update = scenes[pick]
    fig, ax = plt.subplots(figsize=(8, 8))
    cloud = found["predictions"].get(log_time)
    if cloud is not None and cloud.data:
        pts = cloud_points(cloud)
        rgba = np.stack([pts["red"], pts["green"], pts["blue"], pts["alpha"]], axis=1) / 255.0
        ax.scatter(pts["x"], pts["y"], s=4, c=rgba, linewidths=0, zorder=6)  # over the x: often on it
        ax.scatter([], [], s=8, color="0.4", label="predicted positions at t + gamma (a dot a sample)")
        ax.plot([], [], "x", color="black", label="real position at t + gamma")
    _draw_map(ax, found)
    centres = _draw_update(ax, update)
    if focus not in centres:
        plt.close(fig)
        raise ValueError(f"{path}: no entity {focus!r} in the scene at {(log_time - t0) / 1e9:.2f} s")
    half, (cx, cy) = view_m / 2, centres[focus]
    ax.set_xlim(cx - half, cx + half)
    ax.set_ylim(cy - half, cy + half)
    ax.set_aspect("equal")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    when = datetime.fromtimestamp(log_time / 1e9, tz=UTC).isoformat(timespec="milliseconds")
    ax.set_title(
        f"{Path(path).name}: {SCENE_TOPIC} at {when}\n(drawn from the exported messages)", fontsize=9
    )
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png
