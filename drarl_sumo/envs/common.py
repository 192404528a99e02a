"""Pure pieces every driving environment shares: observation, action scaling, reward, outcomes.

The environments (:mod:`drarl_sumo.envs.traffic`, the imagination environments later) push the
action into SUMO, read one snapshot, and call these functions on it; nothing here touches SUMO.

Observation (``float32`` vector of length :func:`observation_size`), the paper's imagination
state ``s = {q_e, {q_i}}`` without the transition models:

- ego block (:data:`EGO_FEATURES` = 9 values): longitudinal speed ``v_s / v_ref``, lateral speed
  ``v_d / 2``, lateral offset ``d / 1.5``, route progress ``s / L``, remaining route
  ``min(L - s, 100) / 100``, signed distance to the next junction ``clip((s_j - s) / 50, -1, 1)``
  (negative inside it, 1 when none is ahead), the route's turn ``-1`` left / ``0`` straight /
  ``+1`` right, and the previous action (2 values in [-1, 1]);
- K object blocks (:data:`OBJECT_FEATURES` = 9 values each), the K nearest objects within
  ``radius_m`` sorted by distance: relative position ``x, y`` and velocity ``vx, vy`` in the
  ego frame (x forward, y left; positions / 50 m, velocities / 15 m/s), the kind one-hot
  (vehicle, pedestrian, cyclist, static) and a presence flag (empty slots are all zero).

Driver-model parameters are never observed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drarl_sumo.cases import OBJECT_KINDS
from drarl_sumo.errors import ConfigError

EGO_FEATURES = 9
OBJECT_FEATURES = 9
_KIND_INDEX = {k: i for i, k in enumerate(OBJECT_KINDS)}

#: Episode outcomes, in this order wherever they are counted.
OUTCOMES = ("collision", "passed", "stuck", "timeout")


@dataclass(frozen=True)
class ObservationConfig:
    """Observation layout.

    Attributes:
        k_nearest: number of object slots K.
        radius_m: objects farther than this from the ego are not observed [m].
        position_scale_m: relative positions are divided by this [m].
        speed_scale_mps: relative velocities are divided by this [m/s].
        speed_ref_mps: ego speeds are divided by this [m/s].
    """

    k_nearest: int = 8
    radius_m: float = 50.0
    position_scale_m: float = 50.0
    speed_scale_mps: float = 15.0
    speed_ref_mps: float = 12.0

    def __post_init__(self) -> None:
        if self.k_nearest < 1 or self.radius_m <= 0:
            raise ConfigError(f"ObservationConfig needs k_nearest >= 1 and radius_m > 0, got {self}")


def observation_size(cfg: ObservationConfig) -> int:
    """Length of the observation vector."""
    return EGO_FEATURES + cfg.k_nearest * OBJECT_FEATURES


@dataclass(frozen=True)
class EgoView:
    """What the observation needs to know about the ego (world frame, SI units)."""

    x: float
    y: float
    yaw: float
    vx: float
    vy: float
    v_s: float
    v_d: float
    d: float
    s: float
    route_length_m: float
    next_junction_m: float | None
    route_turn: float
    prev_action: tuple[float, float]


def ego_features(ego: EgoView, cfg: ObservationConfig) -> np.ndarray:
    """The ego block ``(EGO_FEATURES,)`` of the observation."""
    junction = 1.0 if ego.next_junction_m is None else float(np.clip(ego.next_junction_m / 50.0, -1.0, 1.0))
    return np.array(
        [
            ego.v_s / cfg.speed_ref_mps,
            ego.v_d / 2.0,
            ego.d / 1.5,
            ego.s / max(ego.route_length_m, 1e-6),
            min(max(ego.route_length_m - ego.s, 0.0), 100.0) / 100.0,
            junction,
            ego.route_turn,
            ego.prev_action[0],
            ego.prev_action[1],
        ],
        dtype=np.float32,
    )


def to_ego_frame(
    ego: EgoView, x: np.ndarray, y: np.ndarray, vx: np.ndarray, vy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World-frame positions and velocities ``(N,)`` -> ego frame (x forward, y left), relative."""
    c, s = np.cos(ego.yaw), np.sin(ego.yaw)
    dx, dy = np.asarray(x) - ego.x, np.asarray(y) - ego.y
    dvx, dvy = np.asarray(vx) - ego.vx, np.asarray(vy) - ego.vy
    return c * dx + s * dy, -s * dx + c * dy, c * dvx + s * dvy, -s * dvx + c * dvy


def object_features(
    ego: EgoView,
    kinds: tuple[str, ...],
    x: np.ndarray,
    y: np.ndarray,
    vx: np.ndarray,
    vy: np.ndarray,
    cfg: ObservationConfig,
) -> np.ndarray:
    """The K object blocks ``(K, OBJECT_FEATURES)``: nearest first, empty slots zero.

    Args:
        ego: the ego.
        kinds: ``(N,)`` object kinds.
        x, y, vx, vy: ``(N,)`` world-frame centres [m] and velocities [m/s].
        cfg: observation layout.
    """
    out = np.zeros((cfg.k_nearest, OBJECT_FEATURES), dtype=np.float32)
    if len(kinds) == 0:
        return out
    rx, ry, rvx, rvy = to_ego_frame(ego, x, y, vx, vy)
    dist = np.hypot(rx, ry)
    order = [i for i in np.argsort(dist, kind="stable") if dist[i] <= cfg.radius_m][: cfg.k_nearest]
    for slot, i in enumerate(order):
        out[slot, 0] = rx[i] / cfg.position_scale_m
        out[slot, 1] = ry[i] / cfg.position_scale_m
        out[slot, 2] = rvx[i] / cfg.speed_scale_mps
        out[slot, 3] = rvy[i] / cfg.speed_scale_mps
        out[slot, 4 + _KIND_INDEX[kinds[i]]] = 1.0
        out[slot, 8] = 1.0
    return out


def build_observation(
    ego: EgoView,
    kinds: tuple[str, ...],
    x: np.ndarray,
    y: np.ndarray,
    vx: np.ndarray,
    vy: np.ndarray,
    cfg: ObservationConfig,
) -> np.ndarray:
    """The full observation vector (float32)."""
    return np.concatenate([ego_features(ego, cfg), object_features(ego, kinds, x, y, vx, vy, cfg).ravel()])


@dataclass(frozen=True)
class ActionConfig:
    """Scaling of the policy's action ``a in [-1, 1]^2`` to target accelerations.

    ``a[0] >= 0`` scales to ``max_accel_mps2``, ``a[0] < 0`` to ``max_decel_mps2`` (braking is
    stronger than accelerating); ``a[1]`` scales to ``max_lat_accel_mps2`` (positive = left).
    """

    max_accel_mps2: float = 2.5
    max_decel_mps2: float = 6.0
    max_lat_accel_mps2: float = 1.5


def scale_action(action: np.ndarray, cfg: ActionConfig) -> tuple[float, float]:
    """``a in [-1, 1]^2`` -> (longitudinal, lateral) acceleration [m/s^2]; out-of-range is clipped."""
    a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
    lon = a[0] * (cfg.max_accel_mps2 if a[0] >= 0 else cfg.max_decel_mps2)
    return float(lon), float(a[1] * cfg.max_lat_accel_mps2)


@dataclass(frozen=True)
class RewardConfig:
    """``r = r_e + r_p + r_c`` per decision.

    Attributes:
        efficiency_weight: ``r_e = efficiency_weight * min(v_s / speed_ref, 1)`` (speed, capped).
        progress_weight: ``r_p = progress_weight * ds / L``: the whole route is worth this much.
        collision_penalty: ``r_c`` on the decision a collision happens (0 otherwise), negative.
        speed_ref_mps: the speed that earns the full efficiency reward [m/s].
    """

    efficiency_weight: float = 0.02
    progress_weight: float = 5.0
    collision_penalty: float = -10.0
    speed_ref_mps: float = 12.0


def reward_terms(
    v_s: float, ds: float, route_length_m: float, collided: bool, cfg: RewardConfig
) -> dict[str, float]:
    """The three reward terms of one decision."""
    return {
        "r_e": cfg.efficiency_weight * float(np.clip(v_s / cfg.speed_ref_mps, 0.0, 1.0)),
        "r_p": cfg.progress_weight * float(ds) / max(route_length_m, 1e-6),
        "r_c": cfg.collision_penalty if collided else 0.0,
    }


@dataclass(frozen=True)
class StuckRule:
    """THE definition of "stuck", used by every env and every metric.

    The ego is stuck when its speed stays below ``speed_mps`` for longer than ``duration_s``
    while the road is free: nothing within ``free_distance_m`` ahead in a corridor of
    ``free_half_width_m`` around its path.
    """

    speed_mps: float = 0.5
    duration_s: float = 10.0
    free_distance_m: float = 20.0
    free_half_width_m: float = 2.5


def road_is_free(ego: EgoView, x: np.ndarray, y: np.ndarray, rule: StuckRule) -> bool:
    """Whether no object is in the corridor ahead of the ego (see :class:`StuckRule`)."""
    if len(x) == 0:
        return True
    zeros = np.zeros(len(x))
    rx, ry, _, _ = to_ego_frame(ego, x, y, zeros + ego.vx, zeros + ego.vy)
    blocked = (rx > 0.0) & (rx < rule.free_distance_m) & (np.abs(ry) < rule.free_half_width_m)
    return not bool(blocked.any())


class StuckClock:
    """Accumulates the time the ego has been slow on a free road (:class:`StuckRule`)."""

    def __init__(self, rule: StuckRule) -> None:
        self.rule = rule
        self.slow_free_s = 0.0

    def update(self, speed_mps: float, free: bool, dt: float) -> bool:
        """Advance by ``dt``; returns whether the ego is now stuck."""
        if speed_mps < self.rule.speed_mps and free:
            self.slow_free_s += dt
        else:
            self.slow_free_s = 0.0
        return self.slow_free_s > self.rule.duration_s


def outcome_rates(outcomes: list[str]) -> dict[str, float]:
    """``{pass_rate, collision_rate, stuck_rate, timeout_rate}`` of a list of outcomes."""
    n = max(len(outcomes), 1)
    return {
        "pass_rate": outcomes.count("passed") / n,
        "collision_rate": outcomes.count("collision") / n,
        "stuck_rate": outcomes.count("stuck") / n,
        "timeout_rate": outcomes.count("timeout") / n,
    }
