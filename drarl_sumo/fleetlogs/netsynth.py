"""A SUMO net for a log that comes without one: the road the ego drove, built by netconvert.

The ego's path (smoothed, a point every ``step_m``) is the centre of its driving lane; the net
is one two-way road along it, each direction a 3.2 m driving lane and a 2.0 m sidewalk (the
shipped two-lane road's cross-section without its parking strip), written as plain XML and
built with ``netconvert`` like the shipped nets. Its name is ``synth-`` and the hash of its
sources, its folder ``<synth nets dir>/<name>/`` (:func:`drarl_sumo.nets.synth_nets_dir`), so
the same path gives the same net and a case names it as it names a shipped net.

What it is not: the real road. Lanes the ego did not drive, junctions, kerbs and crossings are
unknown, so objects elsewhere (the oncoming lanes, side streets) are off this net: a replay
puts them where the log has them (SUMO moves them freely), and the reasoning should use a
predictor without the map (README "Real logs in").
"""

from __future__ import annotations

import hashlib
from xml.sax.saxutils import quoteattr

import numpy as np

from drarl_sumo.errors import ConfigError
from drarl_sumo.nets import SYNTH_PREFIX, NetInfo, synth_nets_dir

LANE_WIDTH_M = 3.2
SIDEWALK_WIDTH_M = 2.0
#: Edge ids of the synthesised road: the ego's direction and the opposite one.
FORWARD_EDGE, BACKWARD_EDGE = "E0", "E0r"


def centre_line(xy: np.ndarray, *, step_m: float = 5.0, smooth_m: float = 10.0) -> np.ndarray:
    """The road's centre line ``(P, 2)`` for an ego path ``(K, 2)``: the path resampled every
    ``step_m`` of arc length, smoothed over ``smooth_m``, moved half a lane to the left.

    Raises:
        ConfigError: a path shorter than 2 steps.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    keep = np.concatenate([[True], np.hypot(*np.diff(xy, axis=0).T) > 0.05])  # standing still
    xy = xy[keep]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    if len(xy) < 2 or s[-1] < 2 * step_m:
        raise ConfigError(
            f"the ego drove {s[-1]:.1f} m: too little to build a road along (>= {2 * step_m} m)"
        )
    grid = np.linspace(0.0, s[-1], max(round(s[-1] / step_m) + 1, 3))
    pts = np.stack([np.interp(grid, s, xy[:, 0]), np.interp(grid, s, xy[:, 1])], axis=1)
    half = max(round(smooth_m / step_m / 2), 0)
    if half:
        padded = np.vstack([np.repeat(pts[:1], half, axis=0), pts, np.repeat(pts[-1:], half, axis=0)])
        kernel = np.ones(2 * half + 1) / (2 * half + 1)
        smooth = np.stack([np.convolve(padded[:, i], kernel, mode="valid") for i in range(2)], axis=1)
        smooth[0], smooth[-1] = pts[0], pts[-1]
        pts = smooth
    tangent = np.gradient(pts, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    left = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    return pts + 0.5 * LANE_WIDTH_M * left


def _sources(line: np.ndarray) -> dict[str, str]:
    def shape(points: np.ndarray) -> str:
        return " ".join(f"{x:.2f},{y:.2f}" for x, y in points.tolist())

    (ax, ay), (bx, by) = line[0].tolist(), line[-1].tolist()
    nodes = (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        "<!-- synthesised by drarl import: the two ends of the road the ego drove -->\n"
        "<nodes>\n"
        f'    <node id="A" x="{ax:.2f}" y="{ay:.2f}" type="dead_end"/>\n'
        f'    <node id="B" x="{bx:.2f}" y="{by:.2f}" type="dead_end"/>\n'
        "</nodes>\n"
    )
    lanes = (
        f'        <lane index="0" allow="pedestrian" width="{SIDEWALK_WIDTH_M}"/>\n'
        f'        <lane index="1" disallow="pedestrian" width="{LANE_WIDTH_M}"/>\n'
    )
    edges = (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        "<!-- synthesised by drarl import: the ego's road, one driving lane and a sidewalk each way -->\n"
        "<edges>\n"
        f'    <edge id="{FORWARD_EDGE}" from="A" to="B" priority="1" numLanes="2" speed="13.89" '
        f"shape={quoteattr(shape(line))}>\n{lanes}"
        f'        <neigh lane="{BACKWARD_EDGE}_1"/>\n    </edge>\n'
        f'    <edge id="{BACKWARD_EDGE}" from="B" to="A" priority="1" numLanes="2" speed="13.89" '
        f"shape={quoteattr(shape(line[::-1]))}>\n{lanes}"
        f'        <neigh lane="{FORWARD_EDGE}_1"/>\n    </edge>\n'
        "</edges>\n"
    )
    return {"nod.xml": nodes, "edg.xml": edges}


#: The layout (``net.toml``) replay and the envs read: the road both ways, its sidewalks.
_LAYOUT = f"""# Layout of a net synthesised by drarl import (read by drarl_sumo.sim.netbuild.get_layout).
description = "the road an imported log's ego drove, one driving lane and a sidewalk each way"
crossings = []

[ego_routes]
drive = ["{FORWARD_EDGE}"]

[spawn]
vehicle_sources = ["{FORWARD_EDGE}", "{BACKWARD_EDGE}"]
vehicle_sinks = ["{FORWARD_EDGE}", "{BACKWARD_EDGE}"]
pedestrian_edges = ["{FORWARD_EDGE}", "{BACKWARD_EDGE}"]
"""


def _netccfg(name: str) -> str:
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        "<!-- synthesised by drarl import; rebuild: netconvert -c this file, from this folder -->\n"
        "<netconvertConfiguration>\n"
        f'    <input>\n        <node-files value="{name}.nod.xml"/>\n'
        f'        <edge-files value="{name}.edg.xml"/>\n    </input>\n'
        f'    <output>\n        <output-file value="{name}.net.xml"/>\n    </output>\n'
        '    <processing>\n        <offset.disable-normalization value="true"/>\n    </processing>\n'
        '    <junctions>\n        <no-turnarounds value="true"/>\n    </junctions>\n'
        '    <pedestrian>\n        <sidewalks.guess value="false"/>\n'
        '        <crossings.guess value="false"/>\n        <walkingareas value="true"/>\n    </pedestrian>\n'
        '    <report>\n        <verbose value="false"/>\n    </report>\n'
        "</netconvertConfiguration>\n"
    )


def synth_net(ego_xy: np.ndarray) -> str:
    """Build (or find, when already built) the net of an ego path in
    :func:`~drarl_sumo.nets.synth_nets_dir`; returns its name.

    Raises:
        ConfigError: a path too short for a road.
        SimError: netconvert fails.
    """
    from drarl_sumo.sim.netbuild import LAYOUT_FILE, build_net_at

    sources = _sources(centre_line(ego_xy))
    digest = hashlib.sha256("".join(sources[k] for k in sorted(sources)).encode()).hexdigest()[:12]
    name = f"{SYNTH_PREFIX}{digest}"
    folder = synth_nets_dir() / name
    info = NetInfo(name=name, folder=folder)
    if info.net_file.is_file():
        return name
    folder.mkdir(parents=True, exist_ok=True)
    for suffix, text in sources.items():
        (folder / f"{name}.{suffix}").write_text(text)
    info.netccfg_file.write_text(_netccfg(name))
    (folder / LAYOUT_FILE).write_text(_LAYOUT)
    build_net_at(info)
    return name
