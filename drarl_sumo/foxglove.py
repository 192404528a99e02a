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
  follow the ego.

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
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from drarl_sumo.cases import DEFAULT_LIMITS, Case, CaseLimits
from drarl_sumo.mcap_io import TOPIC_DISENGAGEMENT, ExtraChannel, read_channels, write_case_with
from drarl_sumo.reasons import ReasonRecord

MAP_TOPIC = "/foxglove/map"
SCENE_TOPIC = "/foxglove/scene"
TF_TOPIC = "/foxglove/tf"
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


def _channels() -> list[ExtraChannel]:
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    scene = _descriptor_set(SceneUpdate)
    return [
        ExtraChannel(MAP_TOPIC, SceneUpdate.DESCRIPTOR.full_name, "protobuf", scene, "protobuf"),
        ExtraChannel(SCENE_TOPIC, SceneUpdate.DESCRIPTOR.full_name, "protobuf", scene, "protobuf"),
        ExtraChannel(
            TF_TOPIC,
            FrameTransform.DESCRIPTOR.full_name,
            "protobuf",
            _descriptor_set(FrameTransform),
            "protobuf",
        ),
    ]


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


def _frame_messages(case: Case, reason: ReasonRecord | None, clock_s: float):
    """``extra_messages(k)`` for :func:`~drarl_sumo.mcap_io.write_case_with`."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    from drarl_sumo.viz import KIND_COLOURS

    kind_rgba = {kind: _rgba(colour) for kind, colour in KIND_COLOURS.items()}
    onsets = {o.id: o.b_time for o in reason.objects} if reason is not None else {}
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
        yield SCENE_TOPIC, update.SerializeToString()
        tf = FrameTransform(parent_frame_id=WORLD_FRAME, child_frame_id=EGO_FRAME)
        _stamp(tf.timestamp, seconds)
        tf.translation.x, tf.translation.y = float(ego.x[k]), float(ego.y[k])
        yaw = float(ego.yaw[k])
        tf.rotation.z, tf.rotation.w = math.sin(yaw / 2), math.cos(yaw / 2)
        yield TF_TOPIC, tf.SerializeToString()

    return messages


def export_foxglove(
    case: Case, out: str | Path, reason: ReasonRecord | None = None, *, limits: CaseLimits | None = None
) -> Path:
    """Write ``case`` as a Foxglove scene to ``out`` (see the module docstring).

    Args:
        case: the case.
        out: the ``.mcap`` to write (atomically).
        reason: its reason (``drarl reason --json``): the reason objects are highlighted from
            their onset on; None: no highlight.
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
        extra=_channels(),
        extra_messages=_frame_messages(case, reason, clock_s),
        limits=limits or DEFAULT_LIMITS,
    )


def read_export(path: str | Path) -> dict[str, Any]:
    """An export read back with the plain MCAP reader: ``{"schemas": {topic: name}, "counts":
    {topic: n}, "first_log_time_ns", "disengagement_ns", "map": SceneUpdate, "scenes": [(log
    time, SceneUpdate)], "tf": [FrameTransform]}``."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    out: dict[str, Any] = {"schemas": {}, "counts": {}, "first_log_time_ns": None, "scenes": [], "tf": []}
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
        elif topic == TOPIC_DISENGAGEMENT:
            out["disengagement_ns"] = log_time
    return out


def render_export(
    path: str | Path, png: str | Path, *, at_s: float | None = None, view_m: float = 70.0
) -> Path:
    """Draw an export's scene from its messages alone: the map's lines and the scene update at
    ``at_s`` seconds after the first (default: the last before the disengagement), top-down."""
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    from drarl_sumo.sim.geometry import box_corners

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
    for entity in found["map"].entities if "map" in found else ():
        for line in entity.lines:
            pts = np.array([[p.x, p.y] for p in line.points])
            if len(pts):
                pts = np.vstack([pts, pts[:1]])
                ax.plot(pts[:, 0], pts[:, 1], color=(line.color.r, line.color.g, line.color.b), linewidth=0.6)
    ego_xy = (0.0, 0.0)
    for entity in update.entities:
        for cube in entity.cubes:
            q = cube.pose.orientation
            yaw = 2 * math.atan2(q.z, q.w)
            corners = box_corners(cube.pose.position.x, cube.pose.position.y, yaw, cube.size.x, cube.size.y)
            colour = (cube.color.r, cube.color.g, cube.color.b)
            ax.add_patch(Polygon(corners, closed=True, facecolor=colour, edgecolor="black", linewidth=0.5))
            if entity.id == "ego":
                ego_xy = (cube.pose.position.x, cube.pose.position.y)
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
                )
    half = view_m / 2
    ax.set_xlim(ego_xy[0] - half, ego_xy[0] + half)
    ax.set_ylim(ego_xy[1] - half, ego_xy[1] + half)
    ax.set_aspect("equal")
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
