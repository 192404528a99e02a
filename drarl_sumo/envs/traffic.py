"""The pretraining environment: the ego on a random route of a net, in random SUMO traffic.

Step order (fixed): scale the action -> for each of ``decision_steps`` SUMO steps: advance the ego
kinematics and push its pose, top the traffic up, step SUMO, read one snapshot, check for a
collision -> compute observation, reward terms and outcome with the pure functions of
:mod:`drarl_sumo.envs.common`.

Decision period: ``decision_steps = 3`` SUMO steps of 0.1 s, i.e. the policy acts every 0.3 s
(SUMO and the ego kinematics still advance at 0.1 s). Episodes end with ``info["outcome"]`` in
``collision | passed | stuck | timeout`` (``stuck`` as defined by
:class:`~drarl_sumo.envs.common.StuckRule`); ``timeout`` is a truncation, the others terminate.

SUMO is started on the first ``reset`` (never in ``__init__``) and reloaded in place for every
later episode; one env per process (libsumo), so parallel envs run in worker processes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import gymnasium as gym
import numpy as np

from drarl_sumo.cases import EgoTrack
from drarl_sumo.envs.common import (
    ActionConfig,
    EgoView,
    ObservationConfig,
    RelativeObjects,
    RewardConfig,
    StuckClock,
    StuckRule,
    accelerations,
    build_observation_rel,
    clip_action,
    observation_size,
    relative_objects,
    reward_terms,
    road_is_free_rel,
)
from drarl_sumo.errors import ConfigError, SimError
from drarl_sumo.sim.ego import Ego, EgoLimits, EgoState
from drarl_sumo.sim.geometry import boxes_overlap
from drarl_sumo.sim.netbuild import get_layout
from drarl_sumo.sim.netgeom import route_junction_spans, route_reference_line
from drarl_sumo.sim.record import TrackRecorder
from drarl_sumo.sim.session import SimConfig, Snapshot, SumoSim
from drarl_sumo.sim.traffic import RandomTraffic, TrafficConfig

#: Per-net traffic defaults (the two-lane road has parked cars and fewer cyclists: nobody may
#: overtake them across the double yellow line, so each one slows a whole queue).
DEFAULT_TRAFFIC = {
    "intersection": TrafficConfig(vehicles=10, cyclists=2, pedestrians=8, parked_cars=0),
    "two_lane_road": TrafficConfig(vehicles=8, cyclists=1, pedestrians=6, parked_cars=8),
}


@dataclass(frozen=True)
class TrafficEnvConfig:
    """The traffic environment.

    Attributes:
        net: shipped network.
        ego_routes: names of the ego routes to draw from (None: all routes of the net).
        decision_steps: SUMO steps (0.1 s each) per decision.
        warmup_s: traffic-only time before the ego enters [s].
        time_limit_s: episode limit [s] (None: route length / 3 m/s + 20 s).
        ego_start_s: where on its route the ego starts [m].
        ego_start_speed_mps: range of the ego's initial speed [m/s].
        traffic: background traffic (None: :data:`DEFAULT_TRAFFIC` of the net).
        observation, action, reward, stuck: see :mod:`drarl_sumo.envs.common`.
        ego_limits: physical limits of the ego (lateral offset kept inside the 3.2 m lane).
    """

    net: str
    ego_routes: tuple[str, ...] | None = None
    decision_steps: int = 3
    warmup_s: float = 20.0
    time_limit_s: float | None = None
    ego_start_s: float = 5.0
    ego_start_speed_mps: tuple[float, float] = (3.0, 8.0)
    traffic: TrafficConfig | None = None
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    stuck: StuckRule = field(default_factory=StuckRule)
    ego_limits: EgoLimits = field(
        default_factory=lambda: EgoLimits(max_speed_mps=13.89, d_min_m=-0.7, d_max_m=0.7)
    )

    def __post_init__(self) -> None:
        if self.decision_steps < 1:
            raise ConfigError(f"decision_steps must be >= 1, got {self.decision_steps!r}")
        lo, hi = self.ego_start_speed_mps
        if not 0.0 <= lo <= hi:
            raise ConfigError(f"ego_start_speed_mps must be (lo, hi) with 0 <= lo <= hi, got {(lo, hi)!r}")

    @classmethod
    def from_overrides(cls, net: str, overrides: dict[str, Any] | None = None) -> TrafficEnvConfig:
        """Config of ``net`` with JSON-style overrides (lists become tuples).

        Raises:
            ConfigError: an unknown field.
        """
        out = dict(overrides or {})
        unknown = set(out) - set(cls.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"unknown TrafficEnvConfig fields: {sorted(unknown)}")
        for key in ("ego_routes", "ego_start_speed_mps"):
            if out.get(key) is not None:
                out[key] = tuple(out[key])
        return cls(net=net, **out)

    def resolved_traffic(self) -> TrafficConfig:
        """The traffic of this env (the net's default unless set)."""
        return self.traffic or DEFAULT_TRAFFIC.get(self.net, TrafficConfig())


@dataclass(frozen=True)
class EpisodeRecord:
    """One finished episode: what the history (the paper's data ``D``) keeps of it."""

    net: str
    seed: int
    route: tuple[str, ...]
    outcome: str
    t0: float
    dt: float
    ego: EgoTrack
    recorder: TrackRecorder


class TrafficEnv(gym.Env):
    """Gymnasium env: drive the ego along a random route through random SUMO traffic.

    Args:
        config: the environment.
        on_episode_end: called with an :class:`EpisodeRecord` after every finished episode
            (e.g. to write the history); None records nothing.
    """

    metadata = {"render_modes": []}  # noqa: RUF012 - gymnasium's convention

    def __init__(
        self, config: TrafficEnvConfig, on_episode_end: Callable[[EpisodeRecord], None] | None = None
    ) -> None:
        super().__init__()
        self.config = config
        self.layout = get_layout(config.net)
        names = config.ego_routes or tuple(self.layout.ego_routes)
        self.routes = {n: self.layout.ego_route(n) for n in names}
        n_obs = observation_size(config.observation)
        self.observation_space = gym.spaces.Box(-10.0, 10.0, shape=(n_obs,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.on_episode_end = on_episode_end
        self._sim: SumoSim | None = None
        self._episode_seed = 0
        self._ego: Ego | None = None
        self._recorder: TrackRecorder | None = None
        self._ego_rows: list[tuple[float, float, float, float, float]] = []

    # ------------------------------------------------------------------ gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        cfg = self.config
        self._episode_seed = int(self.np_random.integers(0, 2**31 - 1))
        rng = np.random.default_rng(self._episode_seed)
        if self._sim is None:
            self._sim = SumoSim(SimConfig(net=cfg.net, seed=self._episode_seed))
            self._sim.start()
        else:
            self._sim.reload(seed=self._episode_seed)
        sim = self._sim
        route_name = (options or {}).get("route") or list(self.routes)[int(rng.integers(len(self.routes)))]
        if route_name not in self.routes:
            raise ConfigError(f"unknown ego route {route_name!r} for net {cfg.net!r}")
        self._route_name = route_name
        self._route = self.routes[route_name]
        self._traffic = RandomTraffic(sim, cfg.resolved_traffic(), rng)
        for _ in range(round(cfg.warmup_s / sim.dt)):
            self._traffic.step()
            sim.step()
        reference = route_reference_line(cfg.net, self._route)
        self._reference = reference
        self._junctions = route_junction_spans(cfg.net, self._route)
        self._turn = _route_turn(reference)
        start = EgoState(s=cfg.ego_start_s, d=0.0, v_s=float(rng.uniform(*cfg.ego_start_speed_mps)), v_d=0.0)
        self._ego = Ego(sim, self._route, reference, limits=cfg.ego_limits, start=start)
        if not self._traffic.clear_start(self._route[0], start.s + self._ego.length_m + 10.0):
            raise SimError(f"the start of route {route_name!r} on {cfg.net} never became clear")
        self._ego.spawn()
        self._hidden: frozenset[str] = frozenset()
        self._start_scenario(rng, options or {})
        sim.step()
        self._t_start = sim.time_s
        self._prev_action = (0.0, 0.0)
        self._stuck = StuckClock(cfg.stuck)
        self._time_limit = cfg.time_limit_s or reference.length_m / 3.0 + 20.0
        self._recorder = TrackRecorder() if self.on_episode_end is not None else None
        snap = sim.snapshot()
        self._record(snap)
        return self._observe(snap), {"route": route_name, "seed": self._episode_seed}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._sim is None or self._ego is None:
            raise SimError("step() before reset()")
        cfg, sim, ego = self.config, self._sim, self._ego
        clipped = clip_action(action)
        a_lon, a_lat = accelerations(clipped, cfg.action)
        s_before = ego.state.s
        collided = False
        fast = self._recorder is None and cfg.decision_steps > 1
        rel: RelativeObjects | None = None
        near = self._near_objects(sim.snapshot()) if fast else []
        for sub in range(cfg.decision_steps):
            ego.apply(a_lon, a_lat)
            self._traffic.step()
            self._scripted_step()
            sim.step()
            if fast and sub < cfg.decision_steps - 1:
                # between decisions only the objects that can reach the ego matter
                if self._collides_near(near):
                    collided = True
                    snap = sim.snapshot()
                    break
                continue
            snap = sim.snapshot()
            self._record(snap)
            if sub == cfg.decision_steps - 1:  # the decision's objects, shared with the collision check
                view = self._view()
                rel = relative_objects(view, snap.kinds, snap.x, snap.y, snap.vx, snap.vy)
            if self._collides(snap, rel.dist if rel is not None else None):
                collided = True
                break
        self._prev_action = clipped
        terms = reward_terms(
            ego.state.v_s, ego.state.s - s_before, self._reference.length_m, collided, cfg.reward
        )
        if rel is None:  # the decision ended early (a collision between sub-steps)
            view = self._view()
            rel = relative_objects(view, snap.kinds, snap.x, snap.y, snap.vx, snap.vy)
        rel = self._perceived(rel, snap)
        outcome = self._scenario_outcome(snap, self._outcome(collided, rel))
        terminated = outcome in ("collision", "passed", "stuck", "takeover")
        truncated = outcome == "timeout"
        info = {
            "r_e": np.float32(terms["r_e"]),
            "r_p": np.float32(terms["r_p"]),
            "r_c": np.float32(terms["r_c"]),
            "outcome": outcome,
            "collision": np.bool_(outcome == "collision"),
            "passed": np.bool_(outcome == "passed"),
            "stuck": np.bool_(outcome == "stuck"),
            "timeout": np.bool_(outcome == "timeout"),
            "progress": np.float32(ego.state.s / self._reference.length_m),
            "speed": np.float32(ego.state.v_s),
        }
        if outcome:
            self._finish(outcome)
        reward = float(terms["r_e"] + terms["r_p"] + terms["r_c"])
        return self._observe(snap, view, rel), reward, terminated, truncated, info

    def _outcome(self, collided: bool, rel: RelativeObjects) -> str:
        """``collision | passed | stuck | timeout`` after a decision, or ``""`` (goes on)."""
        cfg, sim, ego = self.config, self._sim, self._ego
        assert sim is not None
        assert ego is not None
        free = road_is_free_rel(rel.rx, rel.ry, cfg.stuck)
        stuck = self._stuck.update(ego.state.v_s, free, cfg.decision_steps * sim.dt)
        if collided:
            return "collision"
        if ego.state.s >= self._reference.length_m - ego.length_m:
            return "passed"
        if stuck:
            return "stuck"
        if sim.time_s - self._t_start >= self._time_limit:
            return "timeout"
        return ""

    # ------------------------------------------------------- scenario hooks
    # The pretraining env has no scenario: these do nothing. Scenario envs
    # (drarl_sumo.scenarios.runner) override them.
    def _start_scenario(self, rng: np.random.Generator, options: dict[str, Any]) -> None:
        """Called once per episode, after the ego is spawned and before its first step."""

    def _scripted_step(self) -> None:
        """Called before every SUMO step (after the ego's pose and the traffic top-up)."""

    def _scenario_outcome(self, snap: Snapshot, outcome: str) -> str:
        """The decision's outcome given the env's own (``""`` while the episode goes on)."""
        return outcome

    def _perceived(self, rel: RelativeObjects, snap: Snapshot) -> RelativeObjects:
        """``rel`` without the objects in ``self._hidden`` (what the policy does not perceive)."""
        if not self._hidden:
            return rel
        keep = np.array([oid not in self._hidden for oid in snap.ids], dtype=bool)
        return RelativeObjects(
            kinds=tuple(k for k, v in zip(rel.kinds, keep, strict=True) if v),
            rx=rel.rx[keep],
            ry=rel.ry[keep],
            rvx=rel.rvx[keep],
            rvy=rel.rvy[keep],
            dist=rel.dist[keep],
        )

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
            self._sim = None
        closer = getattr(self.on_episode_end, "close", None)
        if callable(closer):
            closer()  # e.g. flush the history
        super().close()

    # ---------------------------------------------------------------- internals
    def _view(self) -> EgoView:
        ego = self._ego
        assert ego is not None
        x, y, yaw = ego.pose()
        vx, vy = ego.velocity()
        s = ego.state.s
        nxt = None
        for s0, s1 in self._junctions:
            if s < s1:
                nxt = s0 - s  # negative while inside
                break
        return EgoView(
            x=x,
            y=y,
            yaw=yaw,
            vx=vx,
            vy=vy,
            v_s=ego.state.v_s,
            v_d=ego.state.v_d,
            d=ego.state.d,
            s=s,
            route_length_m=self._reference.length_m,
            next_junction_m=nxt,
            route_turn=self._turn,
            prev_action=self._prev_action,
        )

    def _observe(
        self, snap: Snapshot, view: EgoView | None = None, rel: RelativeObjects | None = None
    ) -> np.ndarray:
        view = view or self._view()
        rel = rel or self._perceived(
            relative_objects(view, snap.kinds, snap.x, snap.y, snap.vx, snap.vy), snap
        )
        obs = build_observation_rel(view, rel, self.config.observation)
        return np.clip(obs, -10.0, 10.0, out=obs)

    def _collides(self, snap: Snapshot, dist: np.ndarray | None = None) -> bool:
        """Whether the ego's box overlaps an object's; ``dist``: centre distances if known."""
        ego = self._ego
        assert ego is not None
        if len(snap) == 0:
            return False
        x, y, yaw = ego.pose()
        if dist is None:
            dist = np.hypot(snap.x - x, snap.y - y)
        # only boxes whose bounding circles touch the ego's can overlap it
        reach = 0.5 * math.hypot(ego.length_m, ego.width_m) + 0.5 * np.hypot(snap.length, snap.width)
        near = dist <= reach
        if not near.any():
            return False
        hit = boxes_overlap(
            (x, y, yaw, ego.length_m, ego.width_m),
            (snap.x[near], snap.y[near], snap.yaw[near], snap.length[near], snap.width[near]),
        )
        return bool(np.any(hit))

    def _near_objects(self, snap: Snapshot) -> list[tuple[str, str, float, float]]:
        """``(id, kind, length, width)`` of the objects that could touch the ego within one decision.

        Bound: both move at most 20 m/s for a decision, plus both bounding circles.
        """
        ego = self._ego
        assert ego is not None
        if len(snap) == 0:
            return []
        x, y, _ = ego.pose()
        horizon = 2 * 20.0 * self.config.decision_steps * 0.1 + 0.5 * math.hypot(ego.length_m, ego.width_m)
        reach = horizon + 0.5 * np.hypot(snap.length, snap.width)
        rows = np.flatnonzero(np.hypot(snap.x - x, snap.y - y) <= reach)
        return [(snap.ids[j], snap.kinds[j], float(snap.length[j]), float(snap.width[j])) for j in rows]

    def _collides_near(self, near: list[tuple[str, str, float, float]]) -> bool:
        """:meth:`_collides` for a few known objects, read one by one (no full snapshot)."""
        if not near or self._sim is None or self._ego is None:
            return False
        poses = self._sim.poses_of([(oid, kind == "pedestrian") for oid, kind, _, _ in near])
        if poses is None:
            return self._collides(self._sim.snapshot())  # an object left: fall back to a full read
        ego = self._ego
        x, y, yaw = ego.pose()
        ox, oy, oyaw = poses
        length = np.array([n[2] for n in near])
        width = np.array([n[3] for n in near])
        reach = 0.5 * math.hypot(ego.length_m, ego.width_m) + 0.5 * np.hypot(length, width)
        close = np.hypot(ox - x, oy - y) <= reach
        if not close.any():
            return False
        hit = boxes_overlap(
            (x, y, yaw, ego.length_m, ego.width_m),
            (ox[close], oy[close], oyaw[close], length[close], width[close]),
        )
        return bool(np.any(hit))

    def _record(self, snap: Snapshot) -> None:
        if self._recorder is None or self._ego is None:
            return
        x, y, yaw = self._ego.pose()
        vx, vy = self._ego.velocity()
        self._recorder.add(snap.time_s, (x, y, yaw, vx, vy), snap)

    def _finish(self, outcome: str) -> None:
        if self._recorder is None or self.on_episode_end is None or self._ego is None:
            return
        rec = self._recorder
        e = np.asarray(rec.ego_rows, dtype=np.float64).reshape(-1, 5)
        ego = EgoTrack(
            x=e[:, 0],
            y=e[:, 1],
            yaw=e[:, 2],
            vx=e[:, 3],
            vy=e[:, 4],
            length_m=self._ego.length_m,
            width_m=self._ego.width_m,
        )
        self.on_episode_end(
            EpisodeRecord(
                net=self.config.net,
                seed=self._episode_seed,
                route=self._route,
                outcome=outcome,
                t0=rec.t[0],
                dt=self._sim.dt if self._sim else 0.1,
                ego=ego,
                recorder=rec,
            )
        )
        self._recorder = None


def _route_turn(reference: Any) -> float:
    """-1 for a left turn, +1 for a right turn, 0 for straight (heading change beyond 30 deg)."""
    pts = reference.points
    a = pts[1] - pts[0]
    b = pts[-1] - pts[-2]
    turn = math.atan2(a[0] * b[1] - a[1] * b[0], a @ b)
    if turn > math.radians(30):
        return -1.0
    if turn < -math.radians(30):
        return 1.0
    return 0.0


def make_traffic_env(net: str, **overrides: Any) -> TrafficEnv:
    """A :class:`TrafficEnv` for ``net`` with config fields overridden by keyword."""
    return TrafficEnv(replace(TrafficEnvConfig(net=net), **overrides))
