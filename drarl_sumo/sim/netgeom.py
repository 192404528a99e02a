"""Static geometry of the shipped networks (sumolib): lane shapes and route reference lines."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
from numpy.typing import ArrayLike

from drarl_sumo.errors import SimError
from drarl_sumo.nets import get_net
from drarl_sumo.sim.ego import ReferenceLine
from drarl_sumo.sim.geometry import FloatArray


@cache
def load_net(name: str):
    """The sumolib network of a shipped net, with internal lanes and pedestrian connections."""
    import sumolib  # sim/ is the only place that imports sumolib

    return sumolib.net.readNet(str(get_net(name).net_file), withInternal=True, withPedestrianConnections=True)


@dataclass(frozen=True)
class LaneShape:
    """One lane's centre line ``(P, 2)`` [m], width [m] and role."""

    lane_id: str
    points: FloatArray
    width_m: float
    role: str  # "road", "sidewalk", "crossing", "walkingarea", "internal"


@cache
def lane_shapes(name: str) -> tuple[LaneShape, ...]:
    """Every lane of a net, classified for drawing."""
    net = load_net(name)
    out: list[LaneShape] = []
    for edge in net.getEdges(withInternal=True):
        func = edge.getFunction()
        for lane in edge.getLanes():
            if func in ("crossing", "walkingarea"):
                role = func
            elif lane.allows("pedestrian") and not lane.allows("passenger"):
                role = "sidewalk"
            elif func == "internal":
                role = "internal"
            else:
                role = "road"
            out.append(
                LaneShape(
                    lane.getID(), np.asarray(lane.getShape(), dtype=np.float64), float(lane.getWidth()), role
                )
            )
    return tuple(out)


def _driving_lane(edge, next_edge, vclass: str):
    lanes = [ln for ln in edge.getLanes() if ln.allows(vclass)]
    if not lanes:
        raise SimError(f"edge {edge.getID()!r} has no lane for {vclass}")
    if next_edge is None:
        return lanes[-1], None
    for lane in reversed(lanes):  # leftmost first: the ego drives in the road lane, not a bike lane
        for conn in lane.getOutgoing():
            if conn.getTo().getID() == next_edge.getID() and conn.getToLane().allows(vclass):
                return lane, conn
    raise SimError(f"edge {edge.getID()!r} does not lead to {next_edge.getID()!r} for {vclass}")


@cache
def _route_parts(
    name: str, route: tuple[str, ...], vclass: str
) -> list[tuple[bool, list[tuple[float, float]]]]:
    """The lane shapes along a route in order, each flagged whether it lies inside a junction."""
    net = load_net(name)
    try:
        edges = [net.getEdge(e) for e in route]
    except KeyError as err:
        raise SimError(f"route {list(route)} has an edge not in net {name!r}: {err}") from err
    parts: list[tuple[bool, list[tuple[float, float]]]] = []
    for i, edge in enumerate(edges):
        nxt = edges[i + 1] if i + 1 < len(edges) else None
        lane, conn = _driving_lane(edge, nxt, vclass)
        parts.append((False, list(lane.getShape())))
        if conn is not None:
            via = conn.getViaLaneID()
            while via:
                vlane = net.getLane(via)
                parts.append((True, list(vlane.getShape())))
                outs = vlane.getOutgoing()
                via = outs[0].getViaLaneID() if outs else ""
    return parts


@cache
def route_reference_points(name: str, route: tuple[str, ...], vclass: str = "passenger") -> FloatArray:
    """Centre line ``(P, 2)`` of a route: the driving lanes and the junction lanes between them."""
    points = [p for _, shape in _route_parts(name, route, vclass) for p in shape]
    return np.asarray(points, dtype=np.float64)


@cache
def route_junction_spans(
    name: str, route: tuple[str, ...], vclass: str = "passenger"
) -> tuple[tuple[float, float], ...]:
    """Arc-length intervals ``(s_enter, s_leave)`` [m] of the route's reference line inside junctions."""
    line = route_reference_line(name, route, vclass)
    spans: list[tuple[float, float]] = []
    for internal, shape in _route_parts(name, route, vclass):
        if not internal:
            continue
        s0, _ = line.project(*shape[0])
        s1, _ = line.project(*shape[-1])
        if spans and abs(spans[-1][1] - s0) < 0.5:
            spans[-1] = (spans[-1][0], s1)  # consecutive junction lanes: one span
        else:
            spans.append((s0, s1))
    return tuple(spans)


@cache
def route_reference_line(name: str, route: tuple[str, ...], vclass: str = "passenger") -> ReferenceLine:
    """:class:`ReferenceLine` along a route of a net (cached: reference lines are immutable)."""
    return ReferenceLine(route_reference_points(name, tuple(route), vclass))


@dataclass(frozen=True)
class LaneMatch:
    """The lane nearest to a pose.

    Attributes:
        lane_id: SUMO lane id.
        edge_id: its edge (internal edges start with ``:``).
        offset_m: position along the lane [m].
        distance_m: lateral distance from the lane centre line [m].
        route_head: the shortest edge sequence that contains the lane's position as a route
            prefix: ``(edge,)`` for a normal lane, ``(incoming, outgoing)`` for a junction lane.
    """

    lane_id: str
    edge_id: str
    offset_m: float
    distance_m: float
    route_head: tuple[str, ...]


@dataclass(frozen=True)
class _SegmentIndex:
    a: FloatArray  # (M, 2) segment starts
    b: FloatArray  # (M, 2) segment ends
    lane: np.ndarray  # (M,) lane row
    s0: FloatArray  # (M,) arc length at segment start
    lane_ids: tuple[str, ...]


@cache
def _segment_index(name: str, vclass: str) -> _SegmentIndex:
    net = load_net(name)
    a, b, lane_row, s0, ids = [], [], [], [], []
    for edge in net.getEdges(withInternal=True):
        if edge.getFunction() in ("crossing", "walkingarea") and vclass != "pedestrian":
            continue
        for lane in edge.getLanes():
            if not lane.allows(vclass):
                continue
            pts = np.asarray(lane.getShape(), dtype=np.float64)
            if len(pts) < 2:
                continue
            row = len(ids)
            ids.append(lane.getID())
            seg_len = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            a.append(pts[:-1])
            b.append(pts[1:])
            lane_row.append(np.full(len(pts) - 1, row))
            s0.append(np.concatenate([[0.0], np.cumsum(seg_len)[:-1]]))
    if not ids:
        raise SimError(f"net {name!r} has no lane for {vclass}")
    return _SegmentIndex(
        np.concatenate(a), np.concatenate(b), np.concatenate(lane_row), np.concatenate(s0), tuple(ids)
    )


def nearest_lane(
    name: str,
    x: float,
    y: float,
    vclass: str = "passenger",
    yaw: float | None = None,
    normal_only: bool = False,
) -> LaneMatch:
    """The lane of ``vclass`` nearest to ``(x, y)``; with ``yaw``, only lanes running within 60 deg.

    Raises:
        SimError: no lane matches.
    """
    idx = _segment_index(name, vclass)
    ab = idx.b - idx.a
    L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-12)
    p = np.array([x, y], dtype=np.float64)
    t = np.clip(np.sum((p - idx.a) * ab, axis=1) / L2, 0.0, 1.0)
    dist = np.linalg.norm(p - (idx.a + t[:, None] * ab), axis=1)
    if yaw is not None:
        heading = np.array([np.cos(yaw), np.sin(yaw)])
        seg_len = np.sqrt(L2)
        # lanes running within 60 deg of the heading
        dist = np.where(ab @ heading > 0.5 * seg_len, dist, np.inf)
    if normal_only:
        internal = np.array([lid.startswith(":") for lid in idx.lane_ids])
        dist = np.where(internal[idx.lane], np.inf, dist)
    i = int(np.argmin(dist))
    if not np.isfinite(dist[i]):
        raise SimError(f"no {vclass} lane near ({x:.1f}, {y:.1f}) in net {name!r}")
    lane_id = idx.lane_ids[idx.lane[i]]
    net = load_net(name)
    lane = net.getLane(lane_id)
    edge_id = lane.getEdge().getID()
    head: tuple[str, ...] = (edge_id,)
    if edge_id.startswith(":") and vclass != "pedestrian":  # walking areas are on no connection
        head = _junction_lane_route(net, lane_id)
    return LaneMatch(
        lane_id=lane_id,
        edge_id=edge_id,
        offset_m=float(idx.s0[i] + t[i] * np.sqrt(L2[i])),
        distance_m=float(dist[i]),
        route_head=head,
    )


def _junction_lane_route(net, lane_id: str) -> tuple[str, ...]:
    """``(incoming, outgoing)`` normal edges of a junction-internal lane."""
    for edge in net.getEdges(withInternal=False):
        for lane in edge.getLanes():
            for conn in lane.getOutgoing():
                via = conn.getViaLaneID()
                chain = []
                while via:
                    chain.append(via)
                    outs = net.getLane(via).getOutgoing()
                    via = outs[0].getViaLaneID() if outs else ""
                if lane_id in chain:
                    return (edge.getID(), conn.getTo().getID())
    raise SimError(f"junction lane {lane_id!r} is not on any connection")


@cache
def shortest_path(name: str, from_edge: str, to_edge: str, vclass: str = "passenger") -> tuple[str, ...]:
    """Shortest edge sequence from ``from_edge`` to ``to_edge`` (both included); ``()`` if none."""
    net = load_net(name)
    if from_edge == to_edge:
        return (from_edge,)
    try:
        path, _ = net.getShortestPath(net.getEdge(from_edge), net.getEdge(to_edge), vClass=vclass)
    except KeyError:
        return ()
    return tuple(e.getID() for e in path) if path else ()


def extend_to_sink(
    name: str, route: tuple[str, ...], sinks: tuple[str, ...], vclass: str = "passenger"
) -> tuple[str, ...]:
    """``route`` continued along the shortest path to the nearest reachable sink edge.

    A route that already ends at a sink is returned as is; so is one from which no sink is
    reachable (it ends where the net ends).
    """
    if not route or route[-1] in sinks:
        return route
    best: tuple[str, ...] = ()
    for sink in sinks:
        leg = shortest_path(name, route[-1], sink, vclass)
        if leg and (not best or len(leg) < len(best)):
            best = leg
    return (*route, *best[1:]) if best else route


def infer_route(
    name: str, x: FloatArray, y: FloatArray, yaw: FloatArray, vclass: str = "passenger", every: int = 5
) -> tuple[str, ...]:
    """The edge sequence a logged track drives along (normal edges; gaps filled by shortest paths).

    Args:
        name: net.
        x, y, yaw: ``(T,)`` valid poses of one object.
        vclass: SUMO vehicle class of the object.
        every: sample every n-th pose (plus the last).

    Returns:
        Connected edge ids in driving order; ``()`` when the track cannot be matched.
    """
    n = len(x)
    if n == 0:
        return ()
    frames = sorted({*range(0, n, max(every, 1)), n - 1})
    seq: list[str] = []
    for k in frames:
        try:
            m = nearest_lane(name, float(x[k]), float(y[k]), vclass, yaw=float(yaw[k]), normal_only=True)
        except SimError:
            continue
        if not seq or seq[-1] != m.edge_id:
            seq.append(m.edge_id)
    if not seq:
        return ()
    route: list[str] = [seq[0]]
    for edge in seq[1:]:
        if edge in route:
            continue  # matched back onto an earlier edge (noise near a junction)
        leg = shortest_path(name, route[-1], edge, vclass)
        if leg:  # an unreachable match is noise (a pose inside a junction): skip it
            route.extend(leg[1:])
    return tuple(route)


@cache
def _lane_points_cached(name: str, lane_id: str) -> FloatArray:
    pts = np.asarray(load_net(name).getLane(lane_id).getShape(), dtype=np.float64)
    pts.setflags(write=False)
    return pts


def lane_points(name: str, lane_id: str) -> FloatArray:
    """Centre line ``(P, 2)`` of a lane [m] (read-only)."""
    try:
        return _lane_points_cached(name, lane_id)
    except KeyError as err:
        raise SimError(f"net {name!r} has no lane {lane_id!r}") from err


# ---------------------------------------------------------------------------- pedestrian walks
@dataclass(frozen=True)
class _PedGraph:
    """Pedestrian lanes of a net (sidewalks, crossings, walking areas) as an undirected graph."""

    lanes: tuple[str, ...]
    role: dict[str, str]
    points: dict[str, FloatArray]
    width: dict[str, float]
    adjacent: dict[str, tuple[str, ...]]


@cache
def _ped_graph(name: str) -> _PedGraph:
    net = load_net(name)
    lanes, role, points, width = [], {}, {}, {}
    adj: dict[str, set[str]] = {}
    for edge in net.getEdges(withInternal=True):
        func = edge.getFunction()
        for lane in edge.getLanes():
            if not lane.allows("pedestrian"):
                continue
            lid = lane.getID()
            if func not in ("crossing", "walkingarea") and lane.allows("passenger"):
                continue  # a shared road lane, not a sidewalk
            lanes.append(lid)
            role[lid] = func if func in ("crossing", "walkingarea") else "sidewalk"
            points[lid] = np.asarray(lane.getShape(), dtype=np.float64)
            width[lid] = float(lane.getWidth())
            adj.setdefault(lid, set())
            for conn in lane.getOutgoing():
                to = conn.getToLane().getID()
                adj[lid].add(to)
                adj.setdefault(to, set()).add(lid)
    return _PedGraph(
        tuple(lanes),
        role,
        points,
        width,
        {k: tuple(sorted(v & set(lanes))) for k, v in adj.items() if k in role},
    )


def _inside(poly: FloatArray, x: FloatArray, y: FloatArray) -> np.ndarray:
    """Point-in-polygon for ``(M,)`` points -> ``(M,)`` bool: matplotlib's crossing test (the
    even-odd rule), ~6x faster than the numpy version it replaced.

    Pitfall: a point exactly on an edge is where two crossing tests may part (matplotlib's
    cross product against the old code's division), and the map raster's cell centres fall on
    edges of the junctions and walking areas (236 cells of the intersection's raster did). Each
    query is moved one float step to the left, off such an edge, which gives the previous
    raster bit for bit (the shipped predictor was trained on it): ``tests/test_netgeom.py``.
    """
    from matplotlib.path import Path as MplPath  # the path module only: no pyplot, no backend

    x = np.nextafter(np.asarray(x, dtype=np.float64), -np.inf)
    return MplPath(np.asarray(poly, dtype=np.float64)).contains_points(np.column_stack([x, y]))


def _seg_distance(points: FloatArray, x: FloatArray, y: FloatArray) -> FloatArray:
    """Distance of ``(M,)`` points to a polyline -> ``(M,)``."""
    a, b = points[:-1][None], points[1:][None]
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, axis=-1), 1e-12)
    p = np.stack([x, y], axis=-1)[:, None, :]
    t = np.clip(np.sum((p - a) * ab, axis=-1) / L2, 0.0, 1.0)
    return np.min(np.linalg.norm(p - (a + t[..., None] * ab), axis=-1), axis=1)


def pedestrian_lanes_at(name: str, x: ArrayLike, y: ArrayLike) -> list[str]:
    """The pedestrian lane under each position: a walking area containing it, else the nearest
    sidewalk or crossing (distance to its centre line minus half its width)."""
    g = _ped_graph(name)
    xs = np.atleast_1d(np.asarray(x, dtype=np.float64))
    ys = np.atleast_1d(np.asarray(y, dtype=np.float64))
    out = np.full(len(xs), "", dtype=object)
    for lid in g.lanes:
        if g.role[lid] == "walkingarea" and len(g.points[lid]) >= 3:
            hit = _inside(g.points[lid], xs, ys) & (out == "")
            out[hit] = lid
    linear = [lid for lid in g.lanes if g.role[lid] != "walkingarea" and len(g.points[lid]) >= 2]
    if not linear:
        raise SimError(f"net {name!r} has no pedestrian lanes")
    dist = np.stack([_seg_distance(g.points[lid], xs, ys) - 0.5 * g.width[lid] for lid in linear], axis=1)
    nearest = np.asarray(linear, dtype=object)[np.argmin(dist, axis=1)]
    out = np.where(out == "", nearest, out)
    return [str(v) for v in out]


def pedestrian_lane_at(name: str, x: float, y: float) -> str:
    """:func:`pedestrian_lanes_at` for one position."""
    return pedestrian_lanes_at(name, [x], [y])[0]


def _edge_of(lane_id: str) -> str:
    return lane_id.rsplit("_", 1)[0]


def infer_walk(
    name: str, x: FloatArray, y: FloatArray, every: int = 1
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The pedestrian lanes a logged walk passes, and the sidewalk edges a SUMO walk must list.

    A walk that ends inside a walking area or on a crossing is continued to the sidewalk it is
    heading for (through the crossing nearest to where it stands), so the walking-area path
    SUMO derives from the walk's edges runs through the logged positions.

    Args:
        name: net.
        x, y: ``(T,)`` valid positions of one pedestrian [m].
        every: sample every n-th position (plus the last).

    Returns:
        ``(lanes, edges)``: lane ids in walking order (walking areas and crossings included) and
        the edges of a SUMO walk along them (sidewalks and crossings; starts and ends on a sidewalk
        unless the walk never leaves a crossing).
    """
    g = _ped_graph(name)
    n = len(x)
    seq: list[str] = []
    frames = sorted({*range(0, n, max(every, 1)), n - 1})
    for lid in pedestrian_lanes_at(name, np.asarray(x)[frames], np.asarray(y)[frames]):
        if not seq or seq[-1] != lid:
            seq.append(lid)
    if not seq:
        return (), ()
    xa, ya = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    _continue_walk(g, seq, xa, ya)
    # a walk that starts inside a walking area or on a crossing: extend it back to the sidewalk it
    # came from the same way (a walk listing no edge on that side makes SUMO crash, see replay.py)
    back = seq[::-1]
    _continue_walk(g, back, xa[::-1], ya[::-1])
    seq = back[::-1]
    # SUMO takes crossings in a walk's edge list, and then follows exactly those; walking areas
    # are left out (SUMO adds them itself)
    edges: list[str] = []
    for lid in seq:
        if g.role[lid] != "walkingarea":
            e = _edge_of(lid)
            if not edges or edges[-1] != e:
                edges.append(e)
    while len(edges) > 1 and edges[-1].startswith(":"):
        edges.pop()  # never end a walk on a crossing
    while len(edges) > 1 and edges[0].startswith(":"):
        edges.pop(0)
    return tuple(seq), tuple(edges)


def _continue_walk(g: _PedGraph, seq: list[str], x: FloatArray, y: FloatArray) -> None:
    """Extend ``seq`` (in place) from a walking area or crossing to the sidewalk it heads for."""
    n = len(x)
    px, py = float(x[-1]), float(y[-1])
    motion = np.array([px - x[max(n - 6, 0)], py - y[max(n - 6, 0)]], dtype=np.float64)
    speed = float(np.hypot(*motion))
    heading = motion / speed if speed > 1e-3 else np.zeros(2)

    def entry_score(lid: str, px: float, py: float) -> float:
        # distance to the lane's nearer end, discounted for ends ahead of a moving person
        pts = g.points[lid]
        entry = min((pts[0], pts[-1]), key=lambda q: float(np.hypot(q[0] - px, q[1] - py)))
        gap = np.array([entry[0] - px, entry[1] - py])
        dist = float(np.hypot(*gap))
        if speed > 1e-3 and dist > 1e-6:
            return dist * (1.5 - float(gap @ heading) / dist)
        return dist

    for _ in range(4):
        last = seq[-1]
        if g.role[last] == "sidewalk":
            return
        came_from = seq[-2] if len(seq) > 1 else ""
        options = [lid for lid in g.adjacent.get(last, ()) if lid != came_from]
        if not options:
            return
        sidewalks = [lid for lid in options if g.role[lid] == "sidewalk"]
        if g.role[last] == "walkingarea" and len(seq) > 1 and g.role[seq[-2]] == "crossing" and sidewalks:
            nxt = sidewalks[0]  # across the road: leave the walking area onto a sidewalk
        elif g.role[last] == "walkingarea":
            nxt = min(options, key=lambda lid, px=px, py=py: entry_score(lid, px, py))
        else:  # a crossing: on to the walking area at its far end
            nxt = options[0]
        seq.append(nxt)
        px, py = (float(v) for v in g.points[nxt].mean(axis=0))


@cache
def edge_nodes(name: str, edge_id: str) -> tuple[str, str]:
    """``(from_node, to_node)`` of an edge; both are the junction for internal edges (``:C_c0``)."""
    if edge_id.startswith(":"):
        node = edge_id[1:].rsplit("_", 1)[0]
        return node, node
    try:
        edge = load_net(name).getEdge(edge_id)
    except KeyError as err:
        raise SimError(f"net {name!r} has no edge {edge_id!r}") from err
    return edge.getFromNode().getID(), edge.getToNode().getID()


# ------------------------------------------------------------------------------- map rasters
#: Layers of :func:`net_raster`, in order.
MAP_LAYERS = ("drivable", "junction", "walkable", "crossing")


@dataclass(frozen=True)
class NetRaster:
    """A net's map layers on a world-parallel grid, box-averaged (values in [0, 1]).

    Attributes:
        name: the net.
        layers: (C, H, W) float32, :data:`MAP_LAYERS`; row ``j`` is ``y = y0 + j * cell_m``,
            column ``i`` is ``x = x0 + i * cell_m`` (cell centres).
        x0, y0: world position of cell (0, 0)'s centre [m].
        cell_m: grid spacing [m].
        box_m: side of the box the layers are averaged over [m].
    """

    name: str
    layers: np.ndarray
    x0: float
    y0: float
    cell_m: float
    box_m: float

    def sample(self, x: ArrayLike, y: ArrayLike) -> np.ndarray:
        """The layers at world points ``(...)`` (nearest cell; 0 off the grid) -> ``(..., C)``."""
        xs, ys = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        _, H, W = self.layers.shape
        i = np.rint((xs - self.x0) / self.cell_m)
        j = np.rint((ys - self.y0) / self.cell_m)
        inside = (i >= 0) & (i < W) & (j >= 0) & (j < H)
        ii = np.where(inside, i, 0).astype(np.int64)
        jj = np.where(inside, j, 0).astype(np.int64)
        vals = self.layers[:, jj, ii]  # (C, ...)
        return np.moveaxis(np.where(inside[None], vals, 0.0), 0, -1)


def _paint(
    layer: np.ndarray, gx: FloatArray, gy: FloatArray, lo: FloatArray, hi: FloatArray, covered
) -> None:
    """Set the cells of ``layer`` inside the box ``lo..hi`` whose centres ``covered(x, y)`` says."""
    ci = np.nonzero((gx >= lo[0]) & (gx <= hi[0]))[0]
    rj = np.nonzero((gy >= lo[1]) & (gy <= hi[1]))[0]
    if ci.size == 0 or rj.size == 0:
        return
    X, Y = np.meshgrid(gx[ci], gy[rj])
    hit = covered(X.ravel(), Y.ravel()).reshape(X.shape)
    layer[rj[0] : rj[-1] + 1, ci[0] : ci[-1] + 1][hit] = 1.0


def _paint_band(layer: np.ndarray, gx: FloatArray, gy: FloatArray, points: FloatArray, half_w: float) -> None:
    """Set the cells of ``layer`` within ``half_w`` of a polyline."""
    if len(points) >= 2:
        lo, hi = points.min(axis=0) - half_w, points.max(axis=0) + half_w
        _paint(layer, gx, gy, lo, hi, lambda x, y: _seg_distance(points, x, y) <= half_w)


def _paint_polygon(layer: np.ndarray, gx: FloatArray, gy: FloatArray, poly: FloatArray) -> None:
    """Set the cells of ``layer`` inside a polygon."""
    if len(poly) >= 3:
        _paint(layer, gx, gy, poly.min(axis=0), poly.max(axis=0), lambda x, y: _inside(poly, x, y))


def _box_average(layer: np.ndarray, k: int) -> np.ndarray:
    """Mean over a ``k x k`` box on each cell (zero padding; for an even ``k`` the box reaches
    one cell further towards higher indices): ``scipy.ndimage.uniform_filter``. On the raster's
    0/1 layers it equals the integral image it replaced bit for bit; on other float32 layers to
    ~1e-4 (it sums in float64, the old code in float32)."""
    from scipy.ndimage import uniform_filter

    if k <= 1:
        return layer
    origin = -1 if k % 2 == 0 else 0  # scipy centres an even box one cell lower
    return uniform_filter(layer.astype(np.float32), size=k, mode="constant", cval=0.0, origin=origin)


@cache
def net_raster(name: str, box_m: float = 2.0, cell_m: float = 0.5, margin_m: float = 40.0) -> NetRaster:
    """The map layers of a shipped net (:data:`MAP_LAYERS`) on a ``cell_m`` grid.

    ``drivable``: lanes that passenger cars may use (junction lanes included), each as a band
    of its width; ``junction``: the junctions' polygons; ``walkable``: sidewalks and walking
    areas; ``crossing``: pedestrian crossings. Each layer is then averaged over a ``box_m``
    box, so one sample of it tells how much of a ``box_m`` cell the layer covers.
    """
    net = load_net(name)
    shapes = lane_shapes(name)
    pts = np.concatenate([s.points for s in shapes])
    lo = pts.min(axis=0) - margin_m
    hi = pts.max(axis=0) + margin_m
    gx = np.arange(lo[0], hi[0] + cell_m, cell_m)
    gy = np.arange(lo[1], hi[1] + cell_m, cell_m)
    layers = np.zeros((len(MAP_LAYERS), gy.size, gx.size), dtype=np.float32)
    drivable, junction, walkable, crossing = (MAP_LAYERS.index(n) for n in MAP_LAYERS)
    for edge in net.getEdges(withInternal=True):
        func = edge.getFunction()
        for lane in edge.getLanes():
            shape = np.asarray(lane.getShape(), dtype=np.float64)
            half = 0.5 * float(lane.getWidth())
            if func == "walkingarea":
                if len(shape) >= 3:
                    _paint_polygon(layers[walkable], gx, gy, shape)
                else:
                    _paint_band(layers[walkable], gx, gy, shape, half)
            elif func == "crossing":
                _paint_band(layers[crossing], gx, gy, shape, half)
            elif lane.allows("passenger"):
                _paint_band(layers[drivable], gx, gy, shape, half)
            elif lane.allows("pedestrian"):
                _paint_band(layers[walkable], gx, gy, shape, half)
    for node in net.getNodes():
        shape = np.asarray(node.getShape(), dtype=np.float64)
        if len(shape) >= 3:
            _paint_polygon(layers[junction], gx, gy, shape)
    k = max(round(box_m / cell_m), 1)
    out = np.stack([_box_average(layer, k) for layer in layers])
    out.setflags(write=False)
    return NetRaster(name, out, float(gx[0]), float(gy[0]), float(cell_m), float(box_m))
