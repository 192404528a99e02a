"""The pseudo safety driver: who takes over from the policy, and when.

Three triggers, checked at every decision, in this order:

- ``policy_failure``: a collision is imminent. Every object near the ego (and not behind its
  rear bumper: a car closing in from behind is that car's to avoid) is projected with
  constant velocity (the ego too, along its current velocity) over ``horizon_s`` in steps of
  ``step_s``; the time-to-collision is the first step at which the oriented boxes overlap (0 when
  they already do). The driver takes over when it is below ``ttc_threshold_s``.
- ``non_policy``: an occupancy-grid planner that perceives what the policy does not (static
  debris) and stops for it: the debris boxes are rasterised into a grid of ``cell_m`` cells in
  the ego's path frame (arc length along the reference line x lateral offset); the driver takes
  over when an occupied cell lies in the ego's corridor closer than the distance it needs to stop
  comfortably (``v^2 / (2 b) + margin``).
- ``casual``: a takeover at a given moment of normal driving (drawn by the scenario).

The driver reacts at once by default (``reaction = "instant"``: the takeover is the moment a
trigger fires). ``reaction = "human"`` gives it a perception-reaction time drawn once per episode
from a lognormal distribution (median ``reaction_median_s``, log-sd ``reaction_log_sd``, clipped
to ``[reaction_min_s, reaction_max_s]``): the takeover comes that long after the trigger first
fired, and the policy drives on meanwhile (a collision inside that time still ends the case as
a disengagement). The defaults follow the brake-reaction literature: Green (2000, "How long does
it take to stop?", Transportation Human Factors 2(3)) puts fully expected signals at 0.70-0.75 s,
unexpected but common ones at about 1.25 s and surprises at about 1.5 s; Summala (2000, the same
issue) finds unalerted drivers braking for an obstacle at a time-to-collision of about 4 s after
1.0-1.3 s on the road. A safety driver watches the road for exactly these events, so the median
is 1.0 s, and the log-sd 0.3 puts 90 % of the draws in 0.61-1.64 s. A casual takeover is the
driver's own decision, at its drawn moment: no delay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drarl_sumo.errors import ConfigError
from drarl_sumo.sim.ego import ReferenceLine
from drarl_sumo.sim.geometry import box_corners, boxes_overlap

#: Takeover kinds, in the order the driver checks them.
TAKEOVER_KINDS = ("policy_failure", "non_policy", "casual")
#: How the driver reacts (see the module doc).
REACTIONS = ("instant", "human")


@dataclass(frozen=True)
class DriverConfig:
    """The pseudo safety driver.

    Attributes:
        ttc_threshold_s: take over below this time-to-collision [s].
        horizon_s, step_s: constant-velocity projection horizon and step [s].
        reach_m: only objects this close to the ego are projected [m].
        cell_m: occupancy grid cell [m].
        grid_range_m: how far ahead the planner looks [m].
        stop_decel_mps2: the comfortable deceleration the planner stops with [m/s^2].
        stop_margin_m: distance kept to an obstacle when stopped [m].
        corridor_margin_m: the corridor is the ego's width plus this on each side [m].
        reaction: ``"instant"`` (the takeover when a trigger fires) or ``"human"`` (a drawn
            perception-reaction time later; see the module doc).
        reaction_median_s, reaction_log_sd: the lognormal reaction time's median [s] and the
            standard deviation of its logarithm.
        reaction_min_s, reaction_max_s: the draw is clipped to this range [s].
    """

    ttc_threshold_s: float = 1.0
    horizon_s: float = 3.0
    step_s: float = 0.1
    reach_m: float = 60.0
    cell_m: float = 0.5
    grid_range_m: float = 50.0
    stop_decel_mps2: float = 3.0
    stop_margin_m: float = 6.0
    corridor_margin_m: float = 0.3
    reaction: str = "instant"
    reaction_median_s: float = 1.0
    reaction_log_sd: float = 0.3
    reaction_min_s: float = 0.4
    reaction_max_s: float = 2.5

    def __post_init__(self) -> None:
        for name in ("ttc_threshold_s", "horizon_s", "step_s", "cell_m", "grid_range_m", "stop_decel_mps2"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"DriverConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.reaction not in REACTIONS:
            raise ConfigError(f"DriverConfig.reaction = {self.reaction!r} (one of {', '.join(REACTIONS)})")
        if not (0 < self.reaction_min_s <= self.reaction_median_s <= self.reaction_max_s):
            raise ConfigError("DriverConfig: need 0 < reaction_min_s <= reaction_median_s <= reaction_max_s")
        if self.reaction_log_sd < 0:
            raise ConfigError(f"DriverConfig.reaction_log_sd must be >= 0, got {self.reaction_log_sd!r}")

    def draw_reaction_s(self, rng: np.random.Generator) -> float:
        """One episode's perception-reaction time [s] (0 for the instant driver; no draw then)."""
        if self.reaction == "instant":
            return 0.0
        t = self.reaction_median_s * math.exp(self.reaction_log_sd * float(rng.standard_normal()))
        return float(min(max(t, self.reaction_min_s), self.reaction_max_s))


@dataclass(frozen=True)
class Takeover:
    """One takeover: when, why, and (policy failure) by which object."""

    time_s: float
    kind: str
    object_id: str | None = None
    ttc_s: float | None = None
    trigger_time_s: float | None = None  # when the trigger fired (a human driver takes over later)


def time_to_collision(
    ego: tuple[float, float, float, float, float],
    ego_velocity: tuple[float, float],
    objects: tuple[np.ndarray, ...],
    horizon_s: float,
    step_s: float,
) -> np.ndarray:
    """Constant-velocity time-to-collision of every object with the ego [s] (inf: none in horizon).

    Args:
        ego: ``(x, y, yaw, length, width)`` box of the ego.
        ego_velocity: its world-frame velocity ``(vx, vy)``.
        objects: ``(x, y, yaw, length, width, vx, vy)`` arrays ``(N,)``.
        horizon_s, step_s: projection horizon and step.
    """
    x, y, yaw, length, width, vx, vy = (np.asarray(a, dtype=np.float64) for a in objects)
    ttc = np.full(len(x), np.inf)
    ex, ey, eyaw, el, ew = ego
    evx, evy = ego_velocity
    for k in range(round(horizon_s / step_s) + 1):
        t = k * step_s
        open_ = np.isinf(ttc)
        if not open_.any():
            break
        hit = boxes_overlap(
            (ex + evx * t, ey + evy * t, eyaw, el, ew),
            (x[open_] + vx[open_] * t, y[open_] + vy[open_] * t, yaw[open_], length[open_], width[open_]),
        )
        rows = np.flatnonzero(open_)[hit]
        ttc[rows] = t
    return ttc


def debris_ahead_m(
    reference: ReferenceLine,
    ego_s: float,
    ego_width_m: float,
    debris: tuple[np.ndarray, ...],
    cfg: DriverConfig,
) -> float:
    """Distance from the ego's front along its path to the nearest occupied corridor cell [m] (inf: none).

    Args:
        reference: the ego's reference line.
        ego_s: arc length of the ego's front bumper.
        ego_width_m: ego width.
        debris: ``(x, y, yaw, length, width)`` arrays of the obstacles the planner perceives.
        cfg: grid and corridor.
    """
    x, y, yaw, length, width = (np.asarray(a, dtype=np.float64) for a in debris)
    n_s = math.ceil(cfg.grid_range_m / cfg.cell_m)
    half = 0.5 * ego_width_m + cfg.corridor_margin_m
    n_d = 2 * math.ceil(half / cfg.cell_m)
    grid = np.zeros((n_s, n_d), dtype=bool)
    for i in range(len(x)):
        # sample each box densely enough that no cell it covers is missed
        corners = box_corners(x[i], y[i], yaw[i], length[i], width[i])
        n = max(2, math.ceil(max(length[i], width[i]) / (0.5 * cfg.cell_m)) + 1)
        u, v = np.meshgrid(np.linspace(0.0, 1.0, n), np.linspace(0.0, 1.0, n))
        a, b, d = corners[0], corners[1], corners[3]
        pts = a + u.reshape(-1, 1) * (b - a) + v.reshape(-1, 1) * (d - a)
        for px, py in pts:
            s, off = reference.project(float(px), float(py))
            ks = math.floor((s - ego_s) / cfg.cell_m)
            kd = math.floor((off + 0.5 * n_d * cfg.cell_m) / cfg.cell_m)  # grid centred on the path
            if 0 <= ks < n_s and 0 <= kd < n_d and abs(off) <= half:
                grid[ks, kd] = True
    rows = np.flatnonzero(grid.any(axis=1))
    return float(rows[0] * cfg.cell_m) if len(rows) else math.inf


class PseudoSafetyDriver:
    """Watches the ego and decides when to take over (see the module docstring).

    Args:
        config: thresholds.
        casual_time_s: simulation time of a casual takeover (None: never).
    """

    def __init__(
        self,
        config: DriverConfig | None = None,
        casual_time_s: float | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.config = config or DriverConfig()
        self.casual_time_s = casual_time_s
        # drawn only for the human driver, so the instant driver leaves the scenario's draws as they were
        self.reaction_s = self.config.draw_reaction_s(rng if rng is not None else np.random.default_rng(0))
        self._pending: Takeover | None = None

    @property
    def pending(self) -> Takeover | None:
        """The trigger a human driver has seen and not yet acted on (None: none, or instant)."""
        return self._pending

    def check(self, time_s: float, *args, **kwargs) -> Takeover | None:
        """The takeover at this moment, or None (a human driver's comes ``reaction_s`` after its
        first trigger; see :meth:`trigger` for the arguments)."""
        if self._pending is None:
            fired = self.trigger(time_s, *args, **kwargs)
            if fired is None or self.reaction_s == 0.0 or fired.kind == "casual":
                return fired
            self._pending = fired
        pending = self._pending
        if time_s + 1e-9 < pending.time_s + self.reaction_s:
            return None
        return Takeover(time_s, pending.kind, pending.object_id, pending.ttc_s, trigger_time_s=pending.time_s)

    def trigger(
        self,
        time_s: float,
        ego: tuple[float, float, float, float, float],
        ego_velocity: tuple[float, float],
        objects: tuple[tuple[str, ...], tuple[np.ndarray, ...]],
        *,
        reference: ReferenceLine | None = None,
        ego_s: float = 0.0,
        speed_mps: float = 0.0,
        debris: tuple[np.ndarray, ...] | None = None,
        unperceived: frozenset[str] = frozenset(),
    ) -> Takeover | None:
        """What the driver sees at this moment that calls for a takeover, or None.

        Args:
            time_s: simulation time.
            ego: ``(x, y, yaw, length, width)``; ego_velocity: ``(vx, vy)``.
            objects: ``(ids, (x, y, yaw, length, width, vx, vy))`` of every moving or static object.
            reference, ego_s, speed_mps, debris: the planner's view (debris boxes), if any.
            unperceived: ids of objects the policy does not perceive (an imminent collision with
                one of them is a ``non_policy`` takeover).
        """
        cfg = self.config
        ids, arrays = objects
        if len(ids):
            # objects behind the ego's rear bumper are theirs to avoid, not the ego's
            dx, dy = arrays[0] - ego[0], arrays[1] - ego[1]
            ahead = math.cos(ego[2]) * dx + math.sin(ego[2]) * dy > -0.5 * ego[3]
            near = (np.hypot(dx, dy) < cfg.reach_m) & ahead
            if near.any():
                sub = tuple(a[near] for a in arrays)
                ttc = time_to_collision(ego, ego_velocity, sub, cfg.horizon_s, cfg.step_s)
                j = int(np.argmin(ttc))
                if ttc[j] < cfg.ttc_threshold_s:
                    oid = [o for o, m in zip(ids, near, strict=True) if m][j]
                    # about to hit what the policy cannot perceive: not the policy's failure
                    kind = "non_policy" if oid in unperceived else "policy_failure"
                    return Takeover(time_s, kind, object_id=oid, ttc_s=float(ttc[j]))
        if debris is not None and reference is not None and len(debris[0]):
            gap = debris_ahead_m(reference, ego_s, ego[4], debris, cfg)
            if gap < speed_mps**2 / (2.0 * cfg.stop_decel_mps2) + cfg.stop_margin_m:
                return Takeover(time_s, "non_policy")
        if self.casual_time_s is not None and time_s >= self.casual_time_s:
            return Takeover(time_s, "casual")
        return None
