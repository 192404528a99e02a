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

import math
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


@dataclass(slots=True)
class EgoView:
    """What the observation needs to know about the ego (world frame, SI units); built every step."""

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
    junction = 1.0 if ego.next_junction_m is None else min(max(ego.next_junction_m / 50.0, -1.0), 1.0)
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


def rotate_into(dx: np.ndarray, dy: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """World-frame offsets ``(dx, dy)`` -> the frame of heading ``yaw``: (ahead, left)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return c * dx + s * dy, -s * dx + c * dy


def to_pose_frame(
    px: np.ndarray, py: np.ndarray, x: float, y: float, yaw: float
) -> tuple[np.ndarray, np.ndarray]:
    """World-frame points ``(px, py)`` in the frame of a pose ``(x, y, yaw)``: (ahead, left) [m]."""
    return rotate_into(np.asarray(px) - x, np.asarray(py) - y, yaw)


def to_ego_frame(
    ego: EgoView, x: np.ndarray, y: np.ndarray, vx: np.ndarray, vy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World-frame positions and velocities ``(N,)`` -> ego frame (x forward, y left), relative."""
    rx, ry = to_pose_frame(x, y, ego.x, ego.y, ego.yaw)
    rvx, rvy = rotate_into(np.asarray(vx) - ego.vx, np.asarray(vy) - ego.vy, ego.yaw)
    return rx, ry, rvx, rvy


@dataclass(slots=True)
class RelativeObjects:
    """Objects in the ego frame (x forward, y left), computed once per decision and shared by the
    observation, the stuck rule and the collision pre-filter.

    Attributes:
        kinds: ``(N,)`` object kinds.
        rx, ry: relative positions [m]; rvx, rvy: relative velocities [m/s]; dist: ``hypot(rx, ry)``.
    """

    kinds: tuple[str, ...]
    rx: np.ndarray
    ry: np.ndarray
    rvx: np.ndarray
    rvy: np.ndarray
    dist: np.ndarray


def relative_objects(
    ego: EgoView, kinds: tuple[str, ...], x: np.ndarray, y: np.ndarray, vx: np.ndarray, vy: np.ndarray
) -> RelativeObjects:
    """World-frame objects ``(N,)`` -> :class:`RelativeObjects`."""
    rx, ry, rvx, rvy = to_ego_frame(ego, x, y, vx, vy)
    return RelativeObjects(kinds=kinds, rx=rx, ry=ry, rvx=rvx, rvy=rvy, dist=np.hypot(rx, ry))


def object_features_rel(rel: RelativeObjects, cfg: ObservationConfig) -> np.ndarray:
    """The K object blocks ``(K, OBJECT_FEATURES)`` from objects already in the ego frame."""
    out = np.zeros((cfg.k_nearest, OBJECT_FEATURES), dtype=np.float32)
    if len(rel.kinds) == 0:
        return out
    order = np.argsort(rel.dist, kind="stable")[: cfg.k_nearest]
    order = order[rel.dist[order] <= cfg.radius_m]
    n = len(order)
    if n == 0:
        return out
    pos, vel = cfg.position_scale_m, cfg.speed_scale_mps
    out[:n, :4] = np.stack(
        [rel.rx[order] / pos, rel.ry[order] / pos, rel.rvx[order] / vel, rel.rvy[order] / vel], 1
    )
    kinds = rel.kinds
    out[np.arange(n), [4 + _KIND_INDEX[kinds[i]] for i in order.tolist()]] = 1.0
    out[:n, 8] = 1.0
    return out


def observed_objects(obs: np.ndarray, cfg: ObservationConfig) -> RelativeObjects:
    """The objects an observation holds, read back from its layout (:func:`object_features_rel`):
    the filled slots, nearest first, in the ego frame (positions [m], velocities [m/s])."""
    objs = np.asarray(obs)[EGO_FEATURES:].reshape(cfg.k_nearest, OBJECT_FEATURES)
    filled = objs[objs[:, 8] > 0.5].astype(np.float64)
    rx, ry = filled[:, 0] * cfg.position_scale_m, filled[:, 1] * cfg.position_scale_m
    return RelativeObjects(
        kinds=tuple(OBJECT_KINDS[int(i)] for i in np.argmax(filled[:, 4:8], axis=1)),
        rx=rx,
        ry=ry,
        rvx=filled[:, 2] * cfg.speed_scale_mps,
        rvy=filled[:, 3] * cfg.speed_scale_mps,
        dist=np.hypot(rx, ry),
    )


#: The region "near a pedestrian or cyclist" ahead of the ego [m] (along, across): what the
#: approach diagnostics and the speed-cap reference (``benchmarks/``) look at.
VULNERABLE_AHEAD_M = (0.0, 25.0)
VULNERABLE_ACROSS_M = 6.0


def vulnerable_ahead(
    obs: np.ndarray,
    cfg: ObservationConfig,
    ahead_m: tuple[float, float] = VULNERABLE_AHEAD_M,
    across_m: float = VULNERABLE_ACROSS_M,
) -> bool:
    """Whether an observation holds a pedestrian or cyclist ``ahead_m`` along and within ``across_m``
    across the ego (ego frame) [m]."""
    seen = observed_objects(obs, cfg)
    rx, ry = seen.rx, seen.ry
    vulnerable = np.array([k in ("pedestrian", "cyclist") for k in seen.kinds], dtype=bool)
    return bool((vulnerable & (rx > ahead_m[0]) & (rx < ahead_m[1]) & (np.abs(ry) < across_m)).any())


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
    return object_features_rel(relative_objects(ego, kinds, x, y, vx, vy), cfg)


def build_observation_rel(ego: EgoView, rel: RelativeObjects, cfg: ObservationConfig) -> np.ndarray:
    """The full observation vector (float32) from objects already in the ego frame."""
    return np.concatenate([ego_features(ego, cfg), object_features_rel(rel, cfg).ravel()])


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
    return build_observation_rel(ego, relative_objects(ego, kinds, x, y, vx, vy), cfg)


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
    return accelerations(clip_action(action), cfg)


def accelerations(clipped: tuple[float, float], cfg: ActionConfig) -> tuple[float, float]:
    """An action already in [-1, 1]^2 (:func:`clip_action`) -> (longitudinal, lateral) [m/s^2]."""
    a0, a1 = clipped
    return a0 * (cfg.max_accel_mps2 if a0 >= 0 else cfg.max_decel_mps2), a1 * cfg.max_lat_accel_mps2


def clip_action(action: np.ndarray) -> tuple[float, float]:
    """The two action components clipped to [-1, 1], as floats (NaN raises)."""
    a = np.asarray(action, dtype=np.float64).reshape(2)
    a0, a1 = float(a[0]), float(a[1])
    if math.isnan(a0) or math.isnan(a1):
        raise ValueError(f"the action has a NaN: {a.tolist()}")
    return min(max(a0, -1.0), 1.0), min(max(a1, -1.0), 1.0)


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
        "r_e": cfg.efficiency_weight * min(max(v_s / cfg.speed_ref_mps, 0.0), 1.0),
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
    return road_is_free_rel(rx, ry, rule)


def road_is_free_rel(rx: np.ndarray, ry: np.ndarray, rule: StuckRule) -> bool:
    """:func:`road_is_free` from ego-frame positions ``(N,)``."""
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
