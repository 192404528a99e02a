"""Random background traffic that never runs dry: vehicles, cyclists, pedestrians, parked cars.

Every ``check_interval_s`` the generator tops each population up to its target count with
objects on random source -> sink routes (vehicles, cyclists) and random walks between sidewalk
edges (pedestrians). Parked cars are placed once, in the net's roadside parking areas.
Behaviour parameters are drawn from the typed ranges of :mod:`drarl_sumo.sim.spawn`; all draws
come from one seeded generator, so a seed gives the same traffic.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drarl_sumo.errors import ConfigError
from drarl_sumo.sim.netbuild import NetLayout, get_layout
from drarl_sumo.sim.session import SumoSim
from drarl_sumo.sim.spawn import (
    DriverParamRanges,
    VulnerableParamRanges,
    spawn_cyclist,
    spawn_parked_car,
    spawn_pedestrian,
    spawn_vehicle,
)


@dataclass(frozen=True)
class TrafficConfig:
    """Target populations of random traffic.

    Attributes:
        vehicles: moving vehicles kept in the net.
        cyclists: cyclists kept in the net.
        pedestrians: pedestrians kept in the net (0 on nets without sidewalks).
        parked_cars: cars parked once at start (only on nets with parking areas).
        check_interval_s: how often populations are topped up [s].
        max_new_per_check: most new objects of one population per top-up (avoids bursts).
        driver: vehicle driver parameter ranges.
        vulnerable: pedestrian and cyclist speed ranges.
    """

    vehicles: int = 10
    cyclists: int = 2
    pedestrians: int = 8
    parked_cars: int = 6
    check_interval_s: float = 1.0
    max_new_per_check: int = 2
    driver: DriverParamRanges = field(default_factory=DriverParamRanges)
    vulnerable: VulnerableParamRanges = field(default_factory=VulnerableParamRanges)

    def __post_init__(self) -> None:
        for name in ("vehicles", "cyclists", "pedestrians", "parked_cars", "max_new_per_check"):
            if getattr(self, name) < 0:
                raise ConfigError(f"TrafficConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.check_interval_s <= 0:
            raise ConfigError(f"TrafficConfig.check_interval_s must be > 0, got {self.check_interval_s!r}")


class RandomTraffic:
    """Keeps a simulation populated with random traffic.

    Args:
        sim: the running simulation.
        config: target populations.
        rng: the generator every draw comes from.
        prefix: id prefix of spawned objects.
        avoid_source_edges: edges where no vehicle is inserted (e.g. the ego's start edge).
    """

    def __init__(
        self,
        sim: SumoSim,
        config: TrafficConfig,
        rng: np.random.Generator,
        *,
        prefix: str = "bg",
        avoid_source_edges: tuple[str, ...] = (),
    ) -> None:
        self.sim = sim
        self.config = config
        self.rng = rng
        self.prefix = prefix
        self.layout: NetLayout = get_layout(sim.config.net)
        self.avoid_source_edges = frozenset(avoid_source_edges)
        self._count = 0
        self._next_check_s = -np.inf
        self._routes: dict[str, list[tuple[str, ...]]] = {}
        self._walks: list[tuple[str, ...]] | None = None
        self._mine: dict[str, tuple[str, float]] = {}  # id -> (population, time added)
        self._parked = False

    def new_id(self, what: str) -> str:
        """A fresh id of this generator's kind (``<prefix>_<what><n>``), e.g. for a scripted object
        that must look like the rest of the traffic."""
        self._count += 1
        return f"{self.prefix}_{what}{self._count}"

    def _vehicle_routes(self, vclass: str) -> list[tuple[str, ...]]:
        routes = self._routes.get(vclass)
        if routes is None:
            routes = []
            for src in self.layout.sources:
                if src in self.avoid_source_edges:
                    continue
                for dst in self.layout.sinks:
                    r = self.sim.find_route(src, dst, vclass)
                    if r:  # the nets have no turnarounds, so a found route never U-turns
                        routes.append(r)
            self._routes[vclass] = routes
        return routes

    def _walking_routes(self) -> list[tuple[str, ...]]:
        if self._walks is None:
            edges = self.layout.pedestrian_edges
            self._walks = [w for a in edges for b in edges if a != b and (w := self.sim.walking_route(a, b))]
        return self._walks

    def _forget_gone(self) -> None:
        """Drop the objects that left the simulation (one read of SUMO's id lists per top-up)."""
        ts = self.sim.ts
        present = (
            set(ts.vehicle.getIDList()) | set(ts.person.getIDList()) | set(ts.simulation.getPendingVehicles())
        )
        now = self.sim.time_s
        # objects added since the last step are in no list yet: keep them
        gone = [
            o
            for o, (pop, added) in self._mine.items()
            if pop != "parked" and added < now and o not in present
        ]
        for oid in gone:
            del self._mine[oid]

    def _alive(self, population: str) -> int:
        return sum(1 for pop, _ in self._mine.values() if pop == population)

    def step(self) -> None:
        """Top populations up when due; call once per simulation step (before ``sim.step()``)."""
        if not self._parked:
            self._park()
        now = self.sim.time_s
        if now < self._next_check_s:
            return
        self._next_check_s = now + self.config.check_interval_s
        cfg, rng = self.config, self.rng
        self._forget_gone()
        for _ in range(min(cfg.max_new_per_check, cfg.vehicles - self._alive("vehicle"))):
            routes = self._vehicle_routes("passenger")
            if routes:
                oid = self.new_id("veh")
                spawn_vehicle(self.sim, oid, routes[rng.integers(len(routes))], cfg.driver.sample(rng))
                self._mine[oid] = ("vehicle", self.sim.time_s)
        for _ in range(min(cfg.max_new_per_check, cfg.cyclists - self._alive("cyclist"))):
            routes = self._vehicle_routes("bicycle")
            if routes:
                oid = self.new_id("bike")
                spawn_cyclist(
                    self.sim,
                    oid,
                    routes[rng.integers(len(routes))],
                    cfg.vulnerable.cyclist_speed_mps.sample(rng),
                )
                self._mine[oid] = ("cyclist", self.sim.time_s)
        for _ in range(min(cfg.max_new_per_check, cfg.pedestrians - self._alive("pedestrian"))):
            walks = self._walking_routes()
            if walks:
                walk = walks[rng.integers(len(walks))]
                oid = self.new_id("ped")
                length = self.sim.edge_length(walk[0])
                spawn_pedestrian(
                    self.sim,
                    oid,
                    walk,
                    cfg.vulnerable.pedestrian_speed_mps.sample(rng),
                    depart_pos=float(rng.uniform(0.2, 0.8) * length),
                )
                self._mine[oid] = ("pedestrian", self.sim.time_s)

    def _park(self) -> None:
        self._parked = True
        areas = self.layout.parking_areas
        if not areas:
            return
        for _ in range(self.config.parked_cars):
            oid = self.new_id("parked")
            spawn_parked_car(self.sim, oid, areas[int(self.rng.integers(len(areas)))])
            self._mine[oid] = ("parked", self.sim.time_s)

    def clear_start(self, edge: str, clearance_m: float, max_wait_s: float = 60.0) -> bool:
        """Make room for the ego at the start of ``edge``.

        Stops inserting vehicles on ``edge``, drops the ones still waiting for insertion there,
        and steps the simulation (topping the other populations up) until no vehicle is within
        ``clearance_m`` of the edge's start. Insertion on ``edge`` resumes afterwards.

        Returns:
            Whether the start became clear within ``max_wait_s``.
        """
        ts = self.sim.ts
        saved = self.avoid_source_edges
        self.avoid_source_edges = saved | {edge}
        self._routes.clear()
        try:
            for vid in ts.simulation.getPendingVehicles():
                if ts.vehicle.getRoute(vid)[0] == edge:
                    ts.vehicle.remove(vid)
                    self._mine.pop(vid, None)
            for _ in range(round(max_wait_s / self.sim.dt)):
                blocked = any(
                    ts.vehicle.getLanePosition(v) - ts.vehicle.getLength(v) < clearance_m
                    for v in ts.edge.getLastStepVehicleIDs(edge)
                )
                if not blocked:
                    return True
                self.step()
                self.sim.step()
            return False
        finally:
            self.avoid_source_edges = saved
            self._routes.clear()
