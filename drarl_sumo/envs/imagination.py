"""The reason-augmented imagination environment (paper §V): a disengagement case replayed in SUMO,
its reason objects handed to SUMO's interactive models at a switch time.

Same observation, action, decision period, reward terms and outcomes as the pretraining traffic
env (both are a :class:`~drarl_sumo.envs.base.DrivingEnv`), so the original policy runs in it
unchanged. Per episode (seeded):

- a training case is drawn; the world starts at frame ``k0``, the logged state when the reason
  objects first appear in the log (the paper's initial state; frame 0 without reason objects).
  ``appearance_radius_m`` starts later instead, at the first frame a reason object is within
  that distance of the logged ego (None: the observation radius, where the policy first sees
  it). Not the default: a world started mid-log has persons standing in walking areas, and SUMO
  puts a person added there up to 2 m off its logged spot (measured on the rush sample), while a
  world started at the log's first frame has every object enter where it entered in the log;
- the ego starts from its logged pose and speed at ``k0`` and is driven by the policy along the
  case's ego route;
- objects outside the reason set are log-replayed (``V^r``); a reason object is log-replayed
  until its switch frame, then released (``V^m``) to SUMO's car-following / lane-change or
  pedestrian model with parameters drawn from the pretraining ranges (the paper's table) and a
  route continued from its log (:meth:`~drarl_sumo.sim.replay.LogReplay.release`);
- the switch (:class:`ImaginationEnvConfig` ``switch``): ``b|d`` (the paper: at ``b`` or at
  ``d``, a coin per episode), ``b``, ``d``, ``never`` (pure log replay), ``random`` (one frame
  drawn uniformly in ``[k0, d]`` per episode), ``fixed:<s>`` (``d - s`` seconds);
- the reason objects' clock (``reason_clock``): a reason object that waited in the log (at
  most ``wait_speed_mps`` for ``wait_min_s``) before it moved, like a pedestrian at the kerb,
  waits until the ego is where the logged ego was when it started moving, then plays its log
  from there in real time (``"ego"``, the default). It reacted to the ego in the log, so it
  reacts to the ego here: on the log's clock (``"log"``) an ego that is early or late by a second
  "avoids" a rusher without having learnt anything about it (the tuning runs, README), and a
  faster ego even beats it to the crossing. Moving reason objects (a cut-in's overtaker) and
  every other object stay on the log's clock; with switch ``never`` every object does;
- the onset's distance (``onset_scale``, off by default): such a reason object sets off when the
  ego's distance to where the logged ego was at ``d`` is the logged distance times a factor
  drawn per episode, so the same rusher starts nearer (harder) or farther (easier), as the
  family's rushers misjudge the gap by different amounts;
- the ego's start speed (``ego_speed_scale``, off by default): the logged speed times a factor
  drawn per episode, so that the critic sees the approach to the reason at other speeds than the
  one the original policy drove it at (exploration alone moves the speed by about 0.6 m/s over
  3 s, README "The third round"); best with a later start (``appearance_radius_m``), as a slow
  start 15 s before ``d`` is driven back up to speed long before the reason;
- when the log ends (it stops at ``d``) every object still replayed is released, static ones
  are parked where the log last had them, and the episode goes on in a consistent world (a
  reason object on the ego's clock plays the rest of its log first, then it is released).

Passed: the ego's centre gets ``pass_beyond_m`` along its route past where the logged ego was
at ``d`` (so the ego got through the conflict, not merely survived the log), or to the end of
its route. Collision, stuck (the one :class:`~drarl_sumo.envs.common.StuckRule`) and timeout as
in every env; the time limit is the rest of the log plus ``after_log_s``.

Non-reactive log objects: a replayed vehicle or cyclist closing in on the ego from behind in its
lane (bumper gap under ``follower_gap_s`` of its speed, or ``follower_min_gap_m``) *and* closer
to the ego than it was to the logged ego at that frame (by ``follower_slack_m``) is released to
SUMO's car-following model right away (counted in ``info["follower_releases"]``), so a
replayed follower does not drive through an ego that brakes where the logged ego did not. A
follower doing what the log has it do behind an ego where the log has the ego stays replayed:
the overtaker of a cut-in closes in before it swings out, and releasing it there would erase
the very behaviour the case is about (it then just follows the ego). Every
collision is attributed (``info["collision_type"]``): ``ego_hit_replayed``, ``ego_hit_released``
(the object's centre ahead of the ego's) or ``replayed_hit_ego``, ``released_hit_ego`` (behind or
beside), so that the collision rate can be split into what the ego did and what was done to it.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drarl_sumo.cases import Case
from drarl_sumo.envs.base import DrivingEnv, EpisodeRecord, EpisodeStart, driving_ego_limits, route_turn
from drarl_sumo.envs.common import ActionConfig, ObservationConfig, RewardConfig, StuckRule, to_pose_frame
from drarl_sumo.envs.traffic import TrafficEnvConfig
from drarl_sumo.errors import ConfigError, SimError
from drarl_sumo.reasons import ReasonRecord
from drarl_sumo.sim.ego import Ego, EgoLimits, EgoState
from drarl_sumo.sim.netgeom import route_junction_spans, route_reference_line
from drarl_sumo.sim.replay import LogReplay
from drarl_sumo.sim.session import SumoSim
from drarl_sumo.sim.spawn import DriverParamRanges, VulnerableParamRanges

#: Switch rules (``fixed:<seconds before d>`` besides these).
SWITCH_RULES = ("b|d", "b", "d", "never", "random")

#: Whose clock a waiting reason object runs on (see the module docstring).
REASON_CLOCKS = ("ego", "log")

#: Collision attributions.
COLLISION_TYPES = ("ego_hit_replayed", "ego_hit_released", "replayed_hit_ego", "released_hit_ego")


def parse_switch(rule: str) -> tuple[str, float | None]:
    """``(kind, seconds)`` of a switch rule: ``("fixed", 1.5)`` for ``fixed:1.5``, else ``(rule, None)``.

    Raises:
        ConfigError: an unknown rule or a bad ``fixed`` value.
    """
    if rule in SWITCH_RULES:
        return rule, None
    if rule.startswith("fixed:"):
        try:
            seconds = float(rule.split(":", 1)[1])
        except ValueError:
            seconds = math.nan
        if not math.isfinite(seconds) or seconds < 0:
            raise ConfigError(f"switch {rule!r}: fixed needs a number of seconds >= 0 before d")
        return "fixed", seconds
    raise ConfigError(f"unknown switch {rule!r} (one of {', '.join(SWITCH_RULES)}, fixed:<seconds>)")


@dataclass(frozen=True)
class ImaginationEnvConfig:
    """The imagination environment.

    Attributes:
        net: the cases' network.
        switch: when reason objects are released (see the module docstring).
        decision_steps, observation, action, reward, stuck, ego_limits: as the traffic env's
            (:meth:`from_policy` copies them from the policy's env settings).
        appearance_radius_m: a reason object appears when it is this close to the logged ego
            [m] (``inf``, the default: its first frame in the log; None: the observation radius).
        pass_beyond_m: passed = this far past the logged ego's position at ``d`` [m].
        after_log_s: the time limit after the log ends [s].
        follower_gap_s: a replayed follower closer than this time gap is released [s].
        follower_min_gap_m: ... or closer than this bumper gap [m].
        follower_slack_m: ... and closer by this much than to the logged ego at that frame [m].
        reason_clock: ``"ego"`` (reason objects that waited start when the ego gets where the
            logged ego was as they started) or ``"log"`` (see the module docstring).
        wait_speed_mps: a reason object at most this fast is waiting [m/s].
        wait_min_s: ... for at least this long before it moves [s].
        onset_scale: ``(lo, hi)``: a waiting reason object sets off at the logged distance to
            ``d`` times a factor drawn uniformly in ``[lo, hi]`` per episode ((1, 1): as logged).
        ego_speed_scale: ``(lo, hi)``: the ego starts at its logged speed times a factor drawn
            uniformly in ``[lo, hi]`` per episode ((1, 1): as logged).
        driver_ranges, vulnerable_ranges: the interactive models' parameter draws.
    """

    net: str
    switch: str = "b|d"
    decision_steps: int = 3
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    stuck: StuckRule = field(default_factory=StuckRule)
    ego_limits: EgoLimits = field(default_factory=driving_ego_limits)
    appearance_radius_m: float | None = math.inf
    pass_beyond_m: float = 30.0
    after_log_s: float = 20.0
    follower_gap_s: float = 1.0
    follower_min_gap_m: float = 3.0
    follower_slack_m: float = 0.5
    reason_clock: str = "ego"
    wait_speed_mps: float = 0.3
    wait_min_s: float = 1.0
    onset_scale: tuple[float, float] = (1.0, 1.0)
    ego_speed_scale: tuple[float, float] = (1.0, 1.0)
    driver_ranges: DriverParamRanges = field(default_factory=DriverParamRanges)
    vulnerable_ranges: VulnerableParamRanges = field(default_factory=VulnerableParamRanges)

    def __post_init__(self) -> None:
        parse_switch(self.switch)
        if self.decision_steps < 1:
            raise ConfigError(f"decision_steps must be >= 1, got {self.decision_steps!r}")
        if self.appearance_radius_m is not None and not self.appearance_radius_m > 0:
            raise ConfigError(f"appearance_radius_m must be > 0, got {self.appearance_radius_m!r}")
        if self.pass_beyond_m < 0 or self.after_log_s <= 0:
            raise ConfigError("pass_beyond_m must be >= 0 and after_log_s > 0")
        if self.reason_clock not in REASON_CLOCKS:
            raise ConfigError(f"reason_clock must be one of {REASON_CLOCKS}, got {self.reason_clock!r}")
        if self.wait_speed_mps < 0 or self.wait_min_s <= 0:
            raise ConfigError("wait_speed_mps must be >= 0 and wait_min_s > 0")
        for name in ("onset_scale", "ego_speed_scale"):
            object.__setattr__(self, name, _factor_range(name, getattr(self, name)))

    @classmethod
    def from_policy(
        cls, net: str, env_overrides: dict[str, Any] | None = None, **fields: Any
    ) -> ImaginationEnvConfig:
        """The config whose observation, action, decision period, reward, stuck rule and ego
        limits are those of the traffic env a policy was trained in (its ``env_overrides``)."""
        t = TrafficEnvConfig.from_overrides(net, env_overrides)
        unknown = set(fields) - set(cls.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"unknown ImaginationEnvConfig fields: {sorted(unknown)}")
        copied = {
            "decision_steps": t.decision_steps,
            "observation": t.observation,
            "action": t.action,
            "reward": t.reward,
            "stuck": t.stuck,
            "ego_limits": t.ego_limits,
        }
        return cls(net=net, **{**copied, **fields})


@dataclass(frozen=True)
class TrainingCase:
    """A case and its reason (None: no reasoning; every object is replayed)."""

    case: Case
    reason: ReasonRecord | None = None

    def __post_init__(self) -> None:
        if self.reason is None:
            return
        if self.reason.case_id != self.case.case_id:
            raise ConfigError(f"the reason is for case {self.reason.case_id!r}, not {self.case.case_id!r}")
        ids = set(self.case.objects.ids)
        for obj in self.reason.objects:
            if obj.id not in ids:
                raise ConfigError(f"case {self.case.case_id}: reason object {obj.id!r} is not in the case")

    @property
    def reason_ids(self) -> tuple[str, ...]:
        return tuple(o.id for o in self.reason.objects) if self.reason is not None else ()


class ImaginationEnv(DrivingEnv):
    """Gymnasium env built from training cases (see the module docstring).

    Args:
        config: the environment.
        cases: the training cases (all on ``config.net``); one is drawn per episode.
        on_episode_end: called with an :class:`~drarl_sumo.envs.base.EpisodeRecord` per episode.
    """

    def __init__(
        self,
        config: ImaginationEnvConfig,
        cases: Sequence[TrainingCase],
        on_episode_end: Callable[[EpisodeRecord], None] | None = None,
        render_mode: str | None = None,
    ) -> None:
        if not cases:
            raise ConfigError("the imagination env needs at least one training case")
        for c in cases:
            if c.case.net != config.net:
                raise ConfigError(f"case {c.case.case_id} is on net {c.case.net!r}, not {config.net!r}")
        self.config = config
        super().__init__(on_episode_end, render_mode)
        self.cases = tuple(cases)
        # per case: object speeds (N, T) and the rows of vehicles and cyclists (follower checks)
        self._inferred: list[dict[str, Any]] = [{} for _ in self.cases]  # LogReplay's per case
        self._case_speeds = [np.nan_to_num(c.case.objects.speed) for c in self.cases]
        self._case_movers = [
            np.array(
                [i for i, kd in enumerate(c.case.objects.kinds) if kd in ("vehicle", "cyclist")],
                dtype=np.int64,
            )
            for c in self.cases
        ]
        self._switch_kind, self._switch_s = parse_switch(config.switch)
        self._replay: LogReplay | None = None
        self._holds: dict[str, _Hold] = {}
        self.episode: dict[str, Any] = {}

    def _option_checks(self) -> dict[str, Any]:
        """``case``: the index of the training case (default: one drawn per episode); ``mode``: a
        switch (:func:`parse_switch`) for this episode instead of the config's."""

        def case(value: Any) -> None:
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ConfigError(f"reset option case = {value!r}: expected a case index")
            if not 0 <= int(value) < len(self.cases):
                raise ConfigError(
                    f"reset option case = {value!r}: there are {len(self.cases)} training cases"
                )

        def mode(value: Any) -> None:
            if not isinstance(value, str):
                raise ConfigError(f"reset option mode = {value!r}: expected a switch such as 'b' or 'd'")
            parse_switch(value)

        return {"case": case, "mode": mode}

    # ------------------------------------------------------------------ the world
    def _populate(self, sim: SumoSim, rng: np.random.Generator, options: dict[str, Any]) -> EpisodeStart:
        cfg = self.config
        index = options.get("case")
        if index is None:
            index = int(rng.integers(len(self.cases)))
        if not 0 <= int(index) < len(self.cases):
            raise ConfigError(f"options['case'] = {index!r}: there are {len(self.cases)} training cases")
        tc = self.cases[int(index)]
        case = tc.case
        T = case.num_frames
        kd = min(case.disengagement_frame, T - 1)
        k0 = min(max(self._appearance_frame(tc), 0), kd)
        mode, switch_at = self._switch_frames(tc, k0, kd, rng, options.get("mode"))
        self._case, self._k, self._k_end = case, k0, T - 1
        self._n = k0  # world frames since the log's first (runs on after the log ends)
        self._speeds = self._case_speeds[int(index)]
        self._movers = self._case_movers[int(index)]
        self._switch_at = switch_at
        self._rng = rng
        self._released_at: dict[str, int] = {}
        self._follower_releases = 0
        self._release_failures = 0
        self._log_over = False
        self._replay = LogReplay(
            sim,
            case,
            replay_ego=False,
            driver_ranges=cfg.driver_ranges,
            vulnerable_ranges=cfg.vulnerable_ranges,
            inferred=self._inferred[int(index)],
        )
        self._releases_due(k0, {})
        self._replay.apply(k0)
        route = tuple(case.ego_route)
        reference = route_reference_line(cfg.net, route)
        ex, ey = float(case.ego.x[k0]), float(case.ego.y[k0])
        s0, d0 = reference.project(ex, ey)
        lim = cfg.ego_limits
        speed_factor = _draw(cfg.ego_speed_scale, rng)
        v0 = float(min(case.ego.speed[k0] * speed_factor, lim.max_speed_mps))
        start = EgoState(s=s0, d=float(min(max(d0, lim.d_min_m), lim.d_max_m)), v_s=v0, v_d=0.0)
        ego = Ego(
            sim,
            route,
            reference,
            limits=lim,
            start=start,
            length_m=float(case.ego.length_m),
            width_m=float(case.ego.width_m),
        )
        ego.spawn()
        s_d, _ = reference.project(float(case.ego.x[kd]), float(case.ego.y[kd]))
        self._holds = self._waiting_holds(tc, k0, kd, mode, reference, _draw(cfg.onset_scale, rng), s_d)
        if self._holds:  # objects on the ego's clock are not where frame k has them
            held = [case.objects.ids[i] not in self._holds for i in self._movers.tolist()]
            self._movers = self._movers[np.asarray(held, dtype=bool)]
        pass_s = min(s_d + cfg.pass_beyond_m, reference.length_m - ego.length_m)
        self.episode = {
            "case": case.case_id,
            "case_index": int(index),
            "mode": mode,
            "k0": k0,
            "switch_frames": dict(switch_at),
            "pass_s": pass_s,
            "held": {oid: h.frame for oid, h in self._holds.items()},
            "onset_s": {oid: h.ego_s for oid, h in self._holds.items()},
            "start_speed_mps": v0,
        }
        return EpisodeStart(
            ego=ego,
            route=route,
            reference=reference,
            junctions=tuple(route_junction_spans(cfg.net, route)),
            turn=route_turn(reference),
            pass_s=pass_s,
            time_limit_s=(T - 1 - k0) * case.dt + cfg.after_log_s,
            info={
                "case": case.case_id,
                "mode": mode,
                "seed": self._episode_seed,
                "start_time": float(case.t[k0]),
            },
        )

    def _appearance_frame(self, tc: TrainingCase) -> int:
        """The first frame a reason object is within the appearance radius of the logged ego
        (0 without reason objects; its first frame in the log if it never comes that close)."""
        case = tc.case
        rows = [case.objects.index_of(oid) for oid in tc.reason_ids]
        if not rows:
            return 0
        obj = case.objects
        radius = self.config.appearance_radius_m
        if radius is None:
            radius = self.config.observation.radius_m
        if math.isinf(radius):  # the default: no distances to compute at every reset
            return int(obj.first_frames()[rows].min())
        dist = np.hypot(obj.x[rows] - case.ego.x[None, :], obj.y[rows] - case.ego.y[None, :])
        near = obj.valid[rows] & (np.nan_to_num(dist, nan=np.inf) <= radius)
        if near.any():
            return int(np.argmax(near.any(axis=0)))
        return int(obj.first_frames()[rows].min())

    def _waiting_holds(
        self,
        tc: TrainingCase,
        k0: int,
        kd: int,
        mode: str,
        reference: Any,
        onset_factor: float,
        s_d: float,
    ) -> dict[str, _Hold]:
        """The reason objects on the ego's clock: where each waits and where the ego sets it off
        (``onset_factor`` times the logged distance to ``s_d``, the logged ego's position at d)."""
        if self.config.reason_clock != "ego" or mode == "never":
            return {}
        case, cfg = tc.case, self.config
        obj = case.objects
        out: dict[str, _Hold] = {}
        for oid in tc.reason_ids:
            i = obj.index_of(oid)
            j = waiting_until(obj.speed[i], obj.valid[i], kd, case.dt, cfg.wait_speed_mps, cfg.wait_min_s)
            if j is None or j < k0:
                continue
            s_j, _ = reference.project(float(case.ego.x[j]), float(case.ego.y[j]))
            onset_s = s_j if onset_factor == 1.0 else s_d - onset_factor * (s_d - s_j)
            out[oid] = _Hold(frame=j, ego_s=float(onset_s))
        return out

    def _object_frames(self, n: int) -> dict[str, int]:
        """The log frame of every held reason object still replayed at world frame ``n``."""
        replay, ego = self._replay, self._ego
        assert replay is not None
        assert ego is not None
        out: dict[str, int] = {}
        for oid, h in self._holds.items():
            if h.trigger is None and ego.state.s >= h.ego_s:
                h.trigger = n
            if oid in replay.released:
                continue
            out[oid] = min(n, h.frame) if h.trigger is None else h.frame + n - h.trigger
        return out

    def _switch_frames(
        self, tc: TrainingCase, k0: int, kd: int, rng: np.random.Generator, forced: str | None
    ) -> tuple[str, dict[str, int]]:
        """The episode's mode and each reason object's release frame (absent: released at the log's end)."""
        case = tc.case
        kind = self._switch_kind
        if forced is not None:  # options["mode"]: a test or an evaluation may pin it
            kind, seconds = parse_switch(forced)
        else:
            seconds = self._switch_s
        if kind == "b|d":
            kind = "b" if rng.random() < 0.5 else "d"
        out: dict[str, int] = {}
        if tc.reason is None or kind in ("d", "never"):
            return kind, out
        if kind == "b":
            for obj in tc.reason.objects:
                out[obj.id] = min(max(_frame_at(case, obj.b_time), k0), kd)
        elif kind == "random":
            k = int(rng.integers(k0, kd + 1))
            out = dict.fromkeys(tc.reason_ids, k)
        else:  # fixed
            assert seconds is not None
            k = min(max(_frame_at(case, case.disengagement_time - seconds), k0), kd)
            out = dict.fromkeys(tc.reason_ids, k)
        return kind, out

    def _world_step(self) -> None:
        replay = self._replay
        assert replay is not None
        self._n += 1
        frames = self._object_frames(self._n)
        for oid, f in list(frames.items()):
            if f >= self._k_end:  # a held object at the end of its log: released there
                del frames[oid]
                if replay.can_release(oid, self._k_end):
                    self._release(oid, self._k_end)
        if self._log_over:
            if frames:
                replay.apply(self._k_end, frames)  # everything else is released or parked
            else:
                replay.hold_parked()
            return
        self._k = k = min(self._n, self._k_end)
        self._releases_due(k, frames)
        self._release_followers(k)
        if k >= self._k_end:
            self._end_of_log(k, frames)
            return
        replay.apply(k, frames)

    def _releases_due(self, k: int, frames: dict[str, int]) -> None:
        """Release the reason objects whose switch frame has come (and that are present)."""
        replay = self._replay
        assert replay is not None
        for oid, frame in self._switch_at.items():
            if oid in replay.released:
                continue
            ko = frames.get(oid, k)
            if frame <= ko and replay.can_release(oid, ko):
                self._release(oid, ko)

    def _release(self, oid: str, k: int) -> None:
        replay = self._replay
        assert replay is not None
        rng = np.random.default_rng([self._episode_seed, zlib.crc32(oid.encode())])
        try:
            replay.release(oid, k, rng=rng)
        except SimError:
            # SUMO cannot take it where the log has it: a person walking out of the net leaves
            # it; anything else (no route from there) stays parked where it is
            self._release_failures += 1
            if self._case.objects.kinds[self._case.objects.index_of(oid)] == "pedestrian":
                replay.retire(oid, k)
            else:
                replay.park(oid, k)
        self._released_at[oid] = k

    def _release_followers(self, k: int) -> None:
        """Release replayed vehicles and cyclists closing in on the ego from behind in its lane."""
        replay, ego, case = self._replay, self._ego, self._case
        assert replay is not None
        assert ego is not None
        obj = case.objects
        rows = self._movers[obj.valid[self._movers, k]]
        if len(rows) == 0:
            return
        x, y, yaw = ego.pose()
        rx, ry = to_pose_frame(obj.x[rows, k], obj.y[rows, k], x, y, yaw)
        gap = -rx - 0.5 * (ego.length_m + obj.length_m[rows])
        # the same follower's gap to the ego where the log has it
        lrx, _ = to_pose_frame(obj.x[rows, k], obj.y[rows, k], case.ego.x[k], case.ego.y[k], case.ego.yaw[k])
        logged_gap = -lrx - 0.5 * (ego.length_m + obj.length_m[rows])
        v = self._speeds[rows, k]
        cfg = self.config
        limit = np.maximum(cfg.follower_min_gap_m, cfg.follower_gap_s * v)
        close = (rx < 0.0) & (np.abs(ry) <= 0.5 * (ego.width_m + obj.width_m[rows])) & (v > ego.state.v_s)
        close &= (gap < limit) & (gap < logged_gap - cfg.follower_slack_m)
        for i in rows[close].tolist():
            oid = obj.ids[i]
            if oid not in replay.released:
                self._release(oid, k)
                self._follower_releases += 1

    def _end_of_log(self, k: int, frames: dict[str, int]) -> None:
        """The log's last frame: release every object still replayed (but those on the ego's
        clock with log left to play), park the static ones."""
        replay = self._replay
        assert replay is not None
        for i, oid in enumerate(self._case.objects.ids):
            if oid in replay.released or oid in frames or not replay.can_release(oid, k):
                continue
            if self._case.objects.kinds[i] == "static":
                replay.park(oid, k)
            else:
                self._release(oid, k)
        replay.apply(k, frames)  # whatever could not be released (absent now) stays out
        self._log_over = True

    # ------------------------------------------------------------------ outcome details
    def _step_info(self, outcome: str) -> dict[str, Any]:
        info = {
            "held_triggers": {oid: h.trigger for oid, h in self._holds.items()},
            "follower_releases": self._follower_releases,
            "release_failures": self._release_failures,
            "log_over": self._log_over,
            "collision_type": "",
            "collision_with": "",
        }
        if outcome == "collision" and self.last_hits:
            info["collision_with"] = self.last_hits[0]
            info["collision_type"] = self._collision_type(self.last_hits[0])
        return info

    def _collision_type(self, oid: str) -> str:
        """Who hit whom (see the module docstring)."""
        replay, ego, sim = self._replay, self._ego, self._sim
        assert replay is not None
        assert ego is not None
        assert sim is not None
        released = oid in replay.released
        snap = sim.snapshot()
        j = snap.index().get(oid)
        ahead = True
        if j is not None:
            x, y, yaw = ego.pose()
            ahead = bool(to_pose_frame(snap.x[j], snap.y[j], x, y, yaw)[0] > 0.0)
        if ahead:
            return "ego_hit_released" if released else "ego_hit_replayed"
        return "released_hit_ego" if released else "replayed_hit_ego"


@dataclass
class _Hold:
    """A reason object on the ego's clock: it waits at log ``frame`` until the ego's route
    position reaches ``ego_s`` (the logged ego's there), at world frame ``trigger``."""

    frame: int
    ego_s: float
    trigger: int | None = None


def waiting_until(
    speed: np.ndarray, valid: np.ndarray, k_end: int, dt: float, wait_speed_mps: float, wait_min_s: float
) -> int | None:
    """The last frame at or before ``k_end`` that ends a wait of ``wait_min_s`` at no more than
    ``wait_speed_mps`` (the moment an object that waited sets off; None: it never waited).

    >>> waiting_until(np.array([0, 0, 0, 0, 2.0, 3.0]), np.ones(6, bool), 5, 0.5, 0.3, 1.0)
    3
    """
    v = np.nan_to_num(np.asarray(speed, dtype=np.float64), nan=np.inf)
    still = np.asarray(valid, dtype=bool) & (v <= wait_speed_mps)
    n = max(1, round(wait_min_s / dt))
    for j in range(min(int(k_end), still.size - 1), n - 2, -1):
        if still[j - n + 1 : j + 1].all():
            return j
    return None


def _factor_range(name: str, scale: Any) -> tuple[float, float]:
    """A per-episode factor's ``(lo, hi)``, checked (``0 < lo <= hi``).

    Raises:
        ConfigError: anything else.
    """
    if not (
        isinstance(scale, list | tuple)
        and len(scale) == 2
        and all(isinstance(x, int | float) for x in scale)
        and 0 < scale[0] <= scale[1]
    ):
        raise ConfigError(f"{name} must be (lo, hi) with 0 < lo <= hi, got {scale!r}")
    return float(scale[0]), float(scale[1])


def _draw(scale: tuple[float, float], rng: np.random.Generator) -> float:
    """An episode's factor in ``[lo, hi]``; no draw when it is fixed, so that a config without it
    keeps the episode's other draws."""
    lo, hi = scale
    return lo if lo == hi else float(rng.uniform(lo, hi))


def _frame_at(case: Case, time_s: float) -> int:
    """The frame nearest to ``time_s``, clipped to the log."""
    return case.frame_index(min(max(float(time_s), float(case.t[0])), float(case.t[-1])))
