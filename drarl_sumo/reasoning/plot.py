"""The paper's figure of reason detection, for one reasoned case.

Left: bird's-eye view at one reasoning frame ``t*`` (the first flagged object's ``b``, or the
last tested frame before ``d`` for a casual case): every tested object's position at ``t*``,
the cloud of positions the predictor expected ``gamma`` frames later, and where it really
arrived (x). Flagged objects are drawn in magenta with their onset. Right: each object's OOD
score ``e`` over time (log scale) with the threshold ``e_o``, the onsets ``b`` and ``d``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from drarl_sumo.cases import Case
from drarl_sumo.reasoning.reason import Reason
from drarl_sumo.viz import HIGHLIGHT_COLOUR, KIND_COLOURS, _save_png, draw_net, plt

_E_FLOOR = 1e-40  # e below this is drawn at the floor of the log axis
_VIEW_HALF_M = 35.0


def _focus_time(reason: Reason) -> float:
    s = reason.scores
    if reason.objects:
        return reason.objects[0].b_time
    if s.time.size == 0:
        return reason.d_time
    before = s.time[s.time <= reason.d_time + 1e-6]
    return float(before.max() if before.size else s.time.max())


def plot_reason(case: Case, reason: Reason, out: str | Path) -> Path:
    """Write the reason figure of ``case`` to ``out`` (PNG); needs ``keep_samples`` scores."""
    s = reason.scores
    if s.samples is None:
        raise ValueError("plot_reason needs the predicted samples (reason_case(..., keep_samples=True))")
    flagged = {o.id: o for o in reason.objects}
    t_star = _focus_time(reason)
    fig, (ax, ax_e) = plt.subplots(1, 2, figsize=(15, 7), gridspec_kw={"width_ratios": [1.1, 1]})

    draw_net(ax, case.net)
    k = case.frame_index(t_star)
    ego_xy = np.array([case.ego.x[k], case.ego.y[k]])
    ax.plot(*ego_xy, marker="s", color="red", markersize=9, zorder=6, label="ego")
    at = np.nonzero(np.abs(s.time - t_star) < 1e-6)[0]
    for p in at:
        oid = case.objects.ids[s.object_row[p]]
        hot = oid in flagged
        colour = HIGHLIGHT_COLOUR if hot else KIND_COLOURS.get(case.objects.kinds[s.object_row[p]], "gray")
        cloud = s.samples[p]
        ax.scatter(cloud[:, 0], cloud[:, 1], s=2, color=colour, alpha=0.08 if not hot else 0.15, zorder=3)
        ax.plot(*s.origin[p], "o", color=colour, markersize=5, zorder=4)
        ax.plot(
            *s.real[p], "x", color="black" if not hot else HIGHLIGHT_COLOUR, markersize=8, mew=2, zorder=5
        )
        if hot:
            ax.annotate(
                f"{oid}\nb = {flagged[oid].b_time:.1f} s, e = {s.e[p]:.1e}",
                s.real[p],
                xytext=(8, 8),
                textcoords="offset points",
                color=HIGHLIGHT_COLOUR,
                fontsize=9,
                weight="bold",
                zorder=7,
            )
    ax.plot([], [], "x", color="black", label="real position at t + gamma")
    ax.scatter([], [], s=8, color="gray", label="predicted positions (1 dot per sample)")
    ax.set_xlim(ego_xy[0] - _VIEW_HALF_M, ego_xy[0] + _VIEW_HALF_M)
    ax.set_ylim(ego_xy[1] - _VIEW_HALF_M, ego_xy[1] + _VIEW_HALF_M)
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    ax.set_title(f"{case.case_id}: t* = {t_star:.1f} s, verdict {reason.verdict}", fontsize=10)

    e = np.maximum(s.e, _E_FLOOR)
    for row in np.unique(s.object_row):
        mine = s.object_row == row
        oid = case.objects.ids[row]
        hot = oid in flagged
        ax_e.plot(
            s.time[mine],
            e[mine],
            "-o" if hot else "-",
            color=HIGHLIGHT_COLOUR if hot else "0.7",
            markersize=3,
            linewidth=2 if hot else 0.8,
            zorder=3 if hot else 2,
            label=oid if hot else None,
        )
        if hot:
            ax_e.axvline(flagged[oid].b_time, color=HIGHLIGHT_COLOUR, linestyle=":", linewidth=1)
    ax_e.axhline(
        reason.config.e_o, color="black", linestyle="--", linewidth=1, label=f"e_o = {reason.config.e_o:g}"
    )
    ax_e.axvline(reason.d_time, color="red", linewidth=1.5, label="d (takeover)")
    ax_e.set_yscale("log")
    ax_e.set_ylim(_E_FLOOR / 10, 2.0)
    ax_e.set_xlabel("t [s] (state at t, real position at t + gamma)")
    ax_e.set_ylabel("e (KDE tail probability)")
    radius = (
        "all objects" if reason.config.radius_m is None else f"objects within {reason.config.radius_m:g} m"
    )
    ax_e.set_title(f"OOD score per object ({radius}; grey: never OOD)", fontsize=10)
    ax_e.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    return _save_png(fig, out, dpi=100)
