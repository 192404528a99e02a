"""Bird's-eye plots of cases: lanes, the ego path, every object track, the disengagement.

matplotlib runs headless (Agg); every function writes a PNG and returns its path.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib as mpl

mpl.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Polygon

from drarl_sumo.cases import Case
from drarl_sumo.sim.geometry import box_corners
from drarl_sumo.sim.netgeom import lane_shapes

#: Track colour of each object kind.
KIND_COLOURS = {
    "vehicle": "tab:blue",
    "pedestrian": "tab:green",
    "cyclist": "tab:orange",
    "static": "dimgray",
}
_LANE_FACE = {
    "road": "#cfcfcf",
    "internal": "#d8d8d8",
    "sidewalk": "#ece4d4",
    "crossing": "#f4f4f4",
    "walkingarea": "#ece4d4",
}
_LANE_ORDER = {"sidewalk": 0, "walkingarea": 1, "road": 2, "internal": 3, "crossing": 4}


def lane_polygon(points: np.ndarray, width_m: float) -> np.ndarray:
    """Outline ``(2P, 2)`` of a lane: its centre line offset by +-width/2 (mitred at vertices)."""
    pts = np.asarray(points, dtype=np.float64)
    seg = np.diff(pts, axis=0)
    n = np.stack([-seg[:, 1], seg[:, 0]], axis=1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
    vn = np.concatenate([n[:1], n[:-1] + n[1:], n[-1:]])
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-9)
    half = 0.5 * width_m
    return np.concatenate([pts + half * vn, (pts - half * vn)[::-1]])


def draw_net(ax: plt.Axes, net: str) -> None:
    """Draw every lane of a net (roads grey, sidewalks beige, crossings striped white)."""
    for shape in sorted(lane_shapes(net), key=lambda s: _LANE_ORDER.get(s.role, 9)):
        if len(shape.points) < 2:
            continue
        if shape.role == "walkingarea":
            poly = Polygon(
                shape.points, closed=True, facecolor=_LANE_FACE["walkingarea"], edgecolor="none", zorder=0
            )
        else:
            poly = Polygon(
                lane_polygon(shape.points, shape.width_m),
                closed=True,
                facecolor=_LANE_FACE.get(shape.role, "#dddddd"),
                edgecolor="#bbbbbb" if shape.role == "road" else "none",
                linewidth=0.4,
                hatch="||" if shape.role == "crossing" else None,
                zorder=0,
            )
        ax.add_patch(poly)


#: Colour of highlighted (reason) objects: magenta, apart from the ego's red.
HIGHLIGHT_COLOUR = "#c000c0"
#: Smallest extent of a case plot along x and y [m].
FRAME_MIN_M = 60.0
#: A case plot frames the last seconds before the disengagement (tracks are drawn whole).
FRAME_FOCUS_S = 8.0


def _frame(ax: plt.Axes, case: Case, kd: int, hot_rows: list[int]) -> None:
    """Limits framing the ego and the highlighted objects over the last FRAME_FOCUS_S before the
    disengagement, plus a margin, at least FRAME_MIN_M wide each way."""
    obj, ego = case.objects, case.ego
    w = slice(max(0, kd - round(FRAME_FOCUS_S / max(case.dt, 1e-6))), kd + 1)
    xs = np.concatenate([ego.x[w], *(obj.x[i, w][obj.valid[i, w]] for i in hot_rows)])
    ys = np.concatenate([ego.y[w], *(obj.y[i, w][obj.valid[i, w]] for i in hot_rows)])
    pad = 20.0
    for lo, hi, setter in ((xs.min(), xs.max(), ax.set_xlim), (ys.min(), ys.max(), ax.set_ylim)):
        half = max(0.5 * (hi - lo) + pad, 0.5 * FRAME_MIN_M)
        mid = 0.5 * (lo + hi)
        setter(mid - half, mid + half)


def plot_case(
    case: Case,
    out: str | Path | None,
    *,
    highlight: dict[str, float] | None = None,
    ax: plt.Axes | None = None,
    title: str | None = None,
    legend: bool = True,
) -> Path | None:
    """Bird's-eye view of a case.

    Args:
        case: the case.
        out: PNG path (ignored when ``ax`` is given).
        highlight: object id -> onset time [s] to emphasise (e.g. ground-truth reason objects).
        ax: draw into these axes instead of a new figure.
        title: the axes title (default: case id, net, duration and object count).
        legend: draw the legend.

    Returns:
        The PNG path, or None when drawing into ``ax``.
    """
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(9, 9))
    assert ax is not None
    draw_net(ax, case.net)
    obj = case.objects
    kd = case.disengagement_frame
    highlight = highlight or {}
    seen_labels: set[str] = set()
    for i, oid in enumerate(obj.ids):
        v = obj.valid[i]
        kind = obj.kinds[i]
        colour = KIND_COLOURS.get(kind, "black")
        hot = oid in highlight
        # a highlighted track is HIGHLIGHT_COLOUR whatever its kind: it gets its own legend entry
        key = "reason object" if hot else kind
        label = key if key not in seen_labels else None
        seen_labels.add(key)
        ax.plot(
            obj.x[i, v],
            obj.y[i, v],
            color=HIGHLIGHT_COLOUR if hot else colour,
            linewidth=2.4 if hot else 1.0,
            alpha=0.95 if hot else 0.7,
            label=label,
            zorder=3 if hot else 2,
        )
        frames = np.flatnonzero(v)
        k = kd if v[kd] else int(frames[-1])
        corners = box_corners(obj.x[i, k], obj.y[i, k], obj.yaw[i, k], obj.length_m[i], obj.width_m[i])
        ax.add_patch(
            Polygon(
                corners,
                closed=True,
                facecolor=colour,
                edgecolor="black",
                linewidth=0.5,
                alpha=0.9 if v[kd] else 0.3,
                zorder=4,
            )
        )
        if hot:
            onset = case.frame_index(min(max(highlight[oid], case.t[0]), case.t[-1]))
            if v[onset]:
                ax.plot(
                    obj.x[i, onset],
                    obj.y[i, onset],
                    marker="o",
                    color=HIGHLIGHT_COLOUR,
                    markersize=9,
                    markerfacecolor="none",
                    markeredgewidth=2,
                    zorder=6,
                )
                ax.annotate(
                    f"{oid} onset {highlight[oid]:.1f}s",
                    (obj.x[i, onset], obj.y[i, onset]),
                    textcoords="offset points",
                    xytext=(8, 8),
                    color=HIGHLIGHT_COLOUR,
                    fontsize=8,
                )
    ego = case.ego
    ax.plot(ego.x, ego.y, color="red", linewidth=2.2, label="ego path", zorder=5)
    corners = box_corners(ego.x[kd], ego.y[kd], ego.yaw[kd], ego.length_m, ego.width_m)
    ax.add_patch(Polygon(corners, closed=True, facecolor="red", edgecolor="black", linewidth=0.6, zorder=6))
    ax.plot(
        ego.x[kd],
        ego.y[kd],
        marker="X",
        color="black",
        markersize=12,
        linestyle="none",
        label=f"disengagement t={case.disengagement_time:.1f}s",
        zorder=7,
    )
    _frame(ax, case, kd, [i for i, oid in enumerate(obj.ids) if oid in highlight])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if title is None:
        title = f"{case.case_id}  ({case.net}, {case.duration_s:.1f} s, {obj.num_objects} objects)"
    ax.set_title(title, fontsize=10)
    if legend:
        ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    if not own:
        return None
    fig.tight_layout()
    return _save_png(fig, out, dpi=110)


def _save_png(fig: plt.Figure, out: str | Path | None, *, dpi: int) -> Path:
    """Write ``fig`` to ``out`` (creating its folder) and close it."""
    if out is None:
        plt.close(fig)
        raise ValueError("a figure of its own needs an output path")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


#: Size of one gallery panel [in]; at :data:`GALLERY_DPI` a panel is 450 x 450 px.
GALLERY_PANEL_IN = 4.5
GALLERY_DPI = 100


def plot_gallery(
    entries: Sequence[tuple[Case, dict[str, float], str]], out: str | Path, *, cols: int = 4
) -> Path:
    """A grid of bird's-eye plots, one panel per case, written as one PNG.

    The grid has ``min(cols, len(entries))`` columns and as many rows as needed; each panel is
    :data:`GALLERY_PANEL_IN` inches square, so the PNG is ``(columns x 450, rows x 450)`` px.
    Only the first panel carries a legend.

    Args:
        entries: ``(case, highlight, title)`` per panel; ``highlight`` maps object id -> onset
            time [s] (see :func:`plot_case`).
        out: PNG path.
        cols: maximum number of columns.

    Returns:
        The PNG path.

    Raises:
        ValueError: no entries, or ``cols < 1``.
    """
    if not entries:
        raise ValueError("plot_gallery needs at least one case")
    if cols < 1:
        raise ValueError(f"cols must be >= 1, got {cols}")
    ncols = min(cols, len(entries))
    nrows = math.ceil(len(entries) / ncols)
    fig, axes = plt.subplots(
        nrows,
        ncols,
        figsize=(GALLERY_PANEL_IN * ncols, GALLERY_PANEL_IN * nrows),
        squeeze=False,
        layout="constrained",
    )
    flat = axes.ravel()
    for n, (case, highlight, title) in enumerate(entries):
        ax = flat[n]
        plot_case(case, None, highlight=highlight, ax=ax, title=title, legend=False)
        ax.title.set_fontsize(8)
        ax.tick_params(labelsize=6)
        ax.xaxis.label.set_fontsize(7)
        ax.yaxis.label.set_fontsize(7)
        if n == 0:
            ax.legend(loc="upper right", fontsize=6, framealpha=0.9)
    for ax in flat[len(entries) :]:
        ax.set_axis_off()
    return _save_png(fig, out, dpi=GALLERY_DPI)


class BirdsEyeRenderer:
    """Frames of a live simulation as ``(H, W, 3)`` uint8 arrays (an env's ``render()``).

    The net is drawn once; each frame moves the object boxes and the view (``view_m`` wide,
    centred on the ego, north up). Objects the policy does not perceive are drawn hollow.

    Args:
        net: the shipped net.
        size_px: frame side [px] (square).
        view_m: side of the area shown [m].
    """

    def __init__(self, net: str, *, size_px: int = 480, view_m: float = FRAME_MIN_M) -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.collections import PolyCollection
        from matplotlib.figure import Figure

        if size_px < 64 or not view_m > 0:
            raise ValueError(f"size_px >= 64 and view_m > 0 needed, got {size_px!r}, {view_m!r}")
        self.view_m = float(view_m)
        dpi = 100
        self._fig = Figure(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)  # no pyplot: no global state
        self._canvas = FigureCanvasAgg(self._fig)
        self._ax = self._fig.add_axes((0.0, 0.0, 1.0, 0.94))
        self._ax.set_axis_off()
        draw_net(self._ax, net)
        self._ax.set_aspect("equal", adjustable="box")
        self._objects = PolyCollection([], linewidths=0.6, edgecolors="black", zorder=4)
        self._ego = PolyCollection([], facecolors="red", edgecolors="black", linewidths=0.8, zorder=6)
        self._ax.add_collection(self._objects)
        self._ax.add_collection(self._ego)
        self._title = self._fig.text(0.5, 0.97, "", ha="center", va="center", fontsize=9)

    def draw(
        self,
        ego: tuple[float, float, float, float, float],
        snap,
        *,
        hidden: frozenset[str] | set[str] = frozenset(),
        title: str = "",
    ) -> np.ndarray:
        """One frame: ``ego`` = ``(x, y, yaw, length, width)``; ``snap`` a
        :class:`~drarl_sumo.sim.session.Snapshot` (ids, kinds, x, y, yaw, length, width)."""
        x, y, yaw, length, width = ego
        self._ego.set_verts([box_corners(x, y, yaw, length, width)])
        if len(snap.ids):
            corners = box_corners(snap.x, snap.y, snap.yaw, snap.length, snap.width)
            faces = [
                "none" if oid in hidden else KIND_COLOURS.get(kind, "black")
                for oid, kind in zip(snap.ids, snap.kinds, strict=True)
            ]
            self._objects.set_verts(list(corners))
            self._objects.set_facecolors(faces)
        else:
            self._objects.set_verts([])
        half = 0.5 * self.view_m
        self._ax.set_xlim(x - half, x + half)
        self._ax.set_ylim(y - half, y + half)
        self._title.set_text(title)
        self._canvas.draw()
        return np.asarray(self._canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        """Release the figure."""
        self._fig.clear()
