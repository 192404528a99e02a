"""The driving env every env of the project is: one fixed step order, one hook that fills the world.

Step order (fixed, the same in every env so that a policy runs in each unchanged): scale the
action -> for each of ``decision_steps`` SUMO steps: advance the ego kinematics and push its pose,
move the world (:meth:`DrivingEnv._world_step`: random traffic tops up, a log replays...), let a
scenario script act (:meth:`DrivingEnv._scripted_step`), step SUMO, read one snapshot, check
for a collision -> observation, reward terms and outcome from the pure functions of
:mod:`drarl_sumo.envs.common`, then record.

What differs between envs is how the world is filled at reset: :meth:`DrivingEnv._populate`
(the pretraining env: random traffic and a warm-up; the imagination env: a log replayed from a
frame). It must leave an :class:`~drarl_sumo.sim.ego.Ego` in SUMO and return an
:class:`EpisodeStart`.

Decision period: ``decision_steps`` SUMO steps of 0.1 s. Episodes end with ``info["outcome"]`` in
``collision | passed | stuck | timeout`` (``stuck`` as defined by
:class:`~drarl_sumo.envs.common.StuckRule`); ``timeout`` is a truncation, the others terminate.

SUMO is started on the first ``reset`` (never in ``__init__``) and reloaded in place for every
later episode; one env per process (libsumo), so parallel envs run in worker processes.

``reset(options=...)`` checks its options before SUMO is touched (:meth:`DrivingEnv._option_checks`):
a bad option raises ``ConfigError`` and leaves the env as it was (the episode under way goes on).
A reset that fails later (SUMO could not place the ego) leaves no episode: ``step()`` says so
until a reset succeeds. ``render_mode="rgb_array"``: :meth:`DrivingEnv.render` returns the
bird's-eye view around the ego (:class:`drarl_sumo.viz.BirdsEyeRenderer`).
"""

from __future__ import annotations

import abc
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from drarl_sumo.cases import EgoTrack
from drarl_sumo.envs.common import (
    EgoView,
    RelativeObjects,
    StuckClock,
    accelerations,
    build_observation_rel,
    clip_action,
    observation_size,
    relative_objects,
    reward_terms,
    road_is_free_rel,
)
from drarl_sumo.errors import ConfigError, SimError
from drarl_sumo.sim.ego import Ego, EgoLimits, ReferenceLine
from drarl_sumo.sim.geometry import boxes_overlap
from drarl_sumo.sim.record import TrackRecorder
from drarl_sumo.sim.session import SimConfig, Snapshot, SumoSim

#: Outcomes that end an episode as terminated (``timeout`` truncates).
TERMINAL_OUTCOMES = ("collision", "passed", "stuck", "takeover")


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


@dataclass(frozen=True)
class EpisodeStart:
    """What :meth:`DrivingEnv._populate` set up.

    Attributes:
        ego: the ego, spawned in SUMO.
        route: its route (edge ids).
        reference: the route's reference line.
        junctions: ``(s0, s1)`` junction spans along the reference line [m].
        turn: -1 left, 0 straight, +1 right (an observed feature).
        pass_s: the ego has passed once its centre's arc length reaches this [m].
        time_limit_s: episode time limit from the first decision [s].
        info: the reset's ``info`` dict.
    """

    ego: Ego
    route: tuple[str, ...]
    reference: ReferenceLine
    junctions: tuple[tuple[float, float], ...]
    turn: float
    pass_s: float
    time_limit_s: float
    info: dict[str, Any]


class DrivingEnv(gym.Env, abc.ABC):
    """Gymnasium env: the ego drives, SUMO moves the world (see the module docstring).

    Subclasses set ``self.config`` (with ``net``, ``decision_steps``, ``observation``, ``action``,
    ``reward``, ``stuck``) before calling ``super().__init__`` and implement :meth:`_populate`.

    Args:
        on_episode_end: called with an :class:`EpisodeRecord` after every finished episode
            (e.g. to write the history); None records nothing.
        render_mode: None or ``"rgb_array"`` (:meth:`render`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012 - gymnasium's convention

    config: Any

    def __init__(
        self, on_episode_end: Callable[[EpisodeRecord], None] | None = None, render_mode: str | None = None
    ) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(
                f"render_mode = {render_mode!r} (must be None or one of {self.metadata['render_modes']})"
            )
        self.render_mode = render_mode
        # one frame per decision: decision_steps SUMO steps of 0.1 s
        self.metadata = {**self.metadata, "render_fps": 1.0 / (0.1 * self.config.decision_steps)}
        self._renderer: Any = None
        n_obs = observation_size(self.config.observation)
        self.observation_space = gym.spaces.Box(-10.0, 10.0, shape=(n_obs,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.on_episode_end = on_episode_end
        self._sim: SumoSim | None = None
        self._episode_seed = 0
        self._ego: Ego | None = None
        self._recorder: TrackRecorder | None = None
        self._hidden: frozenset[str] = frozenset()
        #: ids of the objects the ego's box overlapped in the last collision check
        self.last_hits: tuple[str, ...] = ()

    # ------------------------------------------------------------------ the hooks
    @abc.abstractmethod
    def _populate(self, sim: SumoSim, rng: np.random.Generator, options: dict[str, Any]) -> EpisodeStart:
        """Fill the freshly (re)loaded simulation and spawn the ego (before the first step)."""

    def _world_step(self) -> None:
        """Move the world for the coming SUMO step (after the ego's pose is pushed)."""

    def _scripted_step(self) -> None:
        """Called before every SUMO step (after the world has moved): a scenario's script."""

    def _scenario_outcome(self, snap: Snapshot, outcome: str) -> str:
        """The decision's outcome given the env's own (``""`` while the episode goes on)."""
        return outcome

    def _step_info(self, outcome: str) -> dict[str, Any]:
        """Extra ``info`` entries of a step (the same keys every step)."""
        return {}

    def _option_checks(self) -> dict[str, Callable[[Any], None]]:
        """The ``reset`` options this env takes: name -> a check that raises ``ConfigError``."""
        return {}

    def _checked_options(self, options: Any) -> dict[str, Any]:
        """``options`` as a dict, every key known and every value checked (SUMO untouched)."""
        if options is None:
            return {}
        if not isinstance(options, dict):
            raise ConfigError(f"reset options must be a dict or None, got {type(options).__name__}")
        checks = self._option_checks()
        unknown = sorted(set(options) - set(checks))
        if unknown:
            known = ", ".join(sorted(checks)) or "none"
            raise ConfigError(f"unknown reset option(s) {unknown} for {type(self).__name__} (known: {known})")
        for name, value in options.items():
            if value is not None:  # None: the option's default
                checks[name](value)
        return dict(options)

    # ------------------------------------------------------------------ gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        options = self._checked_options(options)  # before anything changes: a bad option costs nothing
        super().reset(seed=seed)
        cfg = self.config
        self._ego = None  # no episode until this reset has succeeded (step() says so)
        self._episode_seed = int(self.np_random.integers(0, 2**31 - 1))
        rng = np.random.default_rng(self._episode_seed)
        if self._sim is None:
            sim = SumoSim(SimConfig(net=cfg.net, seed=self._episode_seed))
            sim.start()
            self._sim = sim  # only a started simulation: a failed start is tried again next reset
        else:
            self._sim.reload(seed=self._episode_seed)
        sim = self._sim
        self._hidden = frozenset()
        self.last_hits = ()
        start = self._populate(sim, rng, options)
        self._ego = start.ego
        self._route = start.route
        self._reference = start.reference
        self._junctions = start.junctions
        self._turn = start.turn
        self._pass_s = start.pass_s
        sim.step()
        self._t_start = sim.time_s
        self._prev_action = (0.0, 0.0)
        self._stuck = StuckClock(cfg.stuck)
        self._time_limit = start.time_limit_s
        self._recorder = TrackRecorder() if self.on_episode_end is not None else None
        snap = sim.snapshot()
        self._record(snap)
        return self._observe(snap), start.info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._sim is None or self._ego is None:
            raise SimError("step() without an episode: call reset() (first, or again after a failed reset)")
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
            self._world_step()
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
        terminated = outcome in TERMINAL_OUTCOMES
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
            **self._step_info(outcome),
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
        if ego.state.s >= self._pass_s:
            return "passed"
        if stuck:
            return "stuck"
        if sim.time_s - self._t_start >= self._time_limit:
            return "timeout"
        return ""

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

    def render(self) -> np.ndarray | None:
        """The bird's-eye view around the ego, ``(H, W, 3)`` uint8 (``render_mode="rgb_array"``);
        None without a render mode (gymnasium's convention)."""
        if self.render_mode is None:
            return None
        if self._sim is None or self._ego is None:
            raise SimError("render() without an episode: call reset() first")
        if self._renderer is None:
            from drarl_sumo.viz import BirdsEyeRenderer  # matplotlib only when rendering

            self._renderer = BirdsEyeRenderer(self.config.net)
        ego = self._ego
        x, y, yaw = ego.pose()
        snap = self._sim.snapshot()
        return self._renderer.draw(
            (x, y, yaw, ego.length_m, ego.width_m),
            snap,
            hidden=self._hidden,
            title=f"t = {snap.time_s - self._t_start:.1f} s, v = {ego.state.v_s:.1f} m/s",
        )

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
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
        """Whether the ego's box overlaps an object's; ``dist``: centre distances if known.

        The overlapped objects' ids are left in :attr:`last_hits`.
        """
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
        if not np.any(hit):
            return False
        rows = np.flatnonzero(near)[np.asarray(hit, dtype=bool)]
        self.last_hits = tuple(snap.ids[j] for j in rows.tolist())
        return True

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
        if not np.any(hit):
            return False
        rows = np.flatnonzero(close)[np.asarray(hit, dtype=bool)]
        self.last_hits = tuple(near[j][0] for j in rows.tolist())
        return True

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


def driving_ego_limits() -> EgoLimits:
    """The ego's limits in every driving env: urban top speed (50 km/h), lateral offset inside
    the 3.2 m lane."""
    return EgoLimits(max_speed_mps=13.89, d_min_m=-0.7, d_max_m=0.7)


def route_turn(reference: ReferenceLine) -> float:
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
