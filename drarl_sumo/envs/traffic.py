"""The pretraining environment: the ego on a random route of a net, in random SUMO traffic.

The step order, observation, reward and outcomes are those of every env
(:class:`~drarl_sumo.envs.base.DrivingEnv`); this env fills the world with random traffic and a
warm-up before the ego enters, and tops the traffic up before every SUMO step.

Decision period: ``decision_steps = 3`` SUMO steps of 0.1 s, i.e. the policy acts every 0.3 s
(SUMO and the ego kinematics still advance at 0.1 s). The ego has passed when its centre is one
car length short of its route's end.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from drarl_sumo.envs.base import DrivingEnv, EpisodeRecord, EpisodeStart, driving_ego_limits, route_turn
from drarl_sumo.envs.common import ActionConfig, ObservationConfig, RewardConfig, StuckRule
from drarl_sumo.errors import ConfigError, SimError
from drarl_sumo.sim.ego import Ego, EgoLimits, EgoState
from drarl_sumo.sim.netbuild import get_layout
from drarl_sumo.sim.netgeom import route_junction_spans, route_reference_line
from drarl_sumo.sim.session import SumoSim
from drarl_sumo.sim.traffic import RandomTraffic, TrafficConfig

__all__ = ["DEFAULT_TRAFFIC", "EpisodeRecord", "TrafficEnv", "TrafficEnvConfig", "make_traffic_env"]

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
    ego_limits: EgoLimits = field(default_factory=driving_ego_limits)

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


class TrafficEnv(DrivingEnv):
    """Gymnasium env: drive the ego along a random route through random SUMO traffic.

    Args:
        config: the environment.
        on_episode_end: called with an :class:`EpisodeRecord` after every finished episode
            (e.g. to write the history); None records nothing.
        render_mode: None or ``"rgb_array"``.

    Reset options: ``route`` (one of :attr:`routes`; default a random one per episode).
    """

    def __init__(
        self,
        config: TrafficEnvConfig,
        on_episode_end: Callable[[EpisodeRecord], None] | None = None,
        render_mode: str | None = None,
    ) -> None:
        self.config = config
        super().__init__(on_episode_end, render_mode)
        self.layout = get_layout(config.net)
        names = config.ego_routes or tuple(self.layout.ego_routes)
        unknown = [n for n in names if n not in self.layout.ego_routes]
        if unknown:
            raise ConfigError(
                f"unknown ego route(s) {unknown} for net {config.net!r} "
                f"(known: {', '.join(self.layout.ego_routes)})"
            )
        self.routes = {n: self.layout.ego_route(n) for n in names}

    def _option_checks(self) -> dict[str, Any]:
        def route(value: Any) -> None:
            if value not in self.routes:
                raise ConfigError(
                    f"reset option route = {value!r}: not an ego route of this env "
                    f"(net {self.config.net!r}: {', '.join(self.routes)})"
                )

        return {"route": route}

    # ------------------------------------------------------------------ the world
    def _populate(self, sim: SumoSim, rng: np.random.Generator, options: dict[str, Any]) -> EpisodeStart:
        """Random traffic, a warm-up, the ego on a random route (then the scenario's hook)."""
        cfg = self.config
        route_name = options.get("route") or list(self.routes)[int(rng.integers(len(self.routes)))]
        if route_name not in self.routes:
            raise ConfigError(f"unknown ego route {route_name!r} for net {cfg.net!r}")
        self._route_name = route_name
        route = self.routes[route_name]
        self._traffic = RandomTraffic(sim, cfg.resolved_traffic(), rng)
        for _ in range(round(cfg.warmup_s / sim.dt)):
            self._traffic.step()
            sim.step()
        reference = route_reference_line(cfg.net, route)
        start = EgoState(s=cfg.ego_start_s, d=0.0, v_s=float(rng.uniform(*cfg.ego_start_speed_mps)), v_d=0.0)
        ego = Ego(sim, route, reference, limits=cfg.ego_limits, start=start)
        if not self._traffic.clear_start(route[0], start.s + ego.length_m + 10.0):
            raise SimError(f"the start of route {route_name!r} on {cfg.net} never became clear")
        ego.spawn()
        # the scenario hook sees the episode's ego and route
        self._ego, self._route, self._reference = ego, route, reference
        self._start_scenario(rng, options)
        return EpisodeStart(
            ego=ego,
            route=route,
            reference=reference,
            junctions=tuple(route_junction_spans(cfg.net, route)),
            turn=route_turn(reference),
            pass_s=reference.length_m - ego.length_m,
            time_limit_s=cfg.time_limit_s or reference.length_m / 3.0 + 20.0,
            info={"route": route_name, "seed": self._episode_seed},
        )

    def _world_step(self) -> None:
        self._traffic.step()

    # ------------------------------------------------------- scenario hooks
    # The pretraining env has no scenario: this does nothing. Scenario envs
    # (drarl_sumo.scenarios.runner) override it and the other hooks of DrivingEnv.
    def _start_scenario(self, rng: np.random.Generator, options: dict[str, Any]) -> None:
        """Called once per episode, after the ego is spawned and before its first step."""


def make_traffic_env(net: str, **overrides: Any) -> TrafficEnv:
    """A :class:`TrafficEnv` for ``net`` with config fields overridden by keyword."""
    return TrafficEnv(replace(TrafficEnvConfig(net=net), **overrides))
