"""Spawning SUMO objects with typed, sampled behaviour parameters.

The default vehicle parameter ranges are the paper's (commented) IDM/MOBIL table: each
parameter is ``mean * N(1, rel_std^2)``, truncated to ``[low, high]`` so that no draw is
negative or absurd. SUMO's LC2013 stands in for MOBIL: politeness -> ``lcCooperative``,
the lane-change threshold ``Delta a`` -> ``lcSpeedGain = 0.1 / Delta a`` (a smaller threshold
makes speed-gain changes more eager).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from drarl_sumo.errors import ConfigError, SimError
from drarl_sumo.sim.session import SumoSim


@dataclass(frozen=True)
class ParamRange:
    """A scalar drawn as ``mean * N(1, rel_std^2)``, truncated to ``[low, high]`` (by redraw).

    Attributes:
        mean: the nominal value (units of the parameter).
        rel_std: relative standard deviation (0 = always ``mean``).
        low, high: truncation bounds.
    """

    mean: float
    rel_std: float = 0.0
    low: float = -np.inf
    high: float = np.inf

    def __post_init__(self) -> None:
        if self.rel_std < 0 or not self.low <= self.mean <= self.high:
            raise ConfigError(f"bad ParamRange {self}: need rel_std >= 0 and low <= mean <= high")

    def sample(self, rng: np.random.Generator) -> float:
        """One draw."""
        if self.rel_std == 0.0:
            return float(self.mean)
        for _ in range(64):
            v = self.mean * rng.normal(1.0, self.rel_std)
            if self.low <= v <= self.high:
                return float(v)
        return float(np.clip(self.mean * rng.normal(1.0, self.rel_std), self.low, self.high))


@dataclass(frozen=True)
class DriverParams:
    """One driver's IDM + lane-change parameters (the paper's notation in brackets).

    Attributes:
        desired_speed_mps: desired velocity [s_0 dot] [m/s].
        delta: exponent for velocity [theta].
        time_gap_s: desired time gap [T] [s].
        jam_distance_m: jam distance [g_0] [m].
        max_accel_mps2: maximum acceleration [a] [m/s^2].
        comfort_decel_mps2: desired deceleration [b] [m/s^2].
        politeness: MOBIL politeness [p] (-> LC2013 lcCooperative, clipped to [0, 1]).
        lc_threshold_mps2: MOBIL lane-change threshold [Delta a] [m/s^2].
    """

    desired_speed_mps: float
    delta: float
    time_gap_s: float
    jam_distance_m: float
    max_accel_mps2: float
    comfort_decel_mps2: float
    politeness: float
    lc_threshold_mps2: float


@dataclass(frozen=True)
class DriverParamRanges:
    """Ranges of :class:`DriverParams`; the defaults are the paper's table."""

    desired_speed_mps: ParamRange = field(default_factory=lambda: ParamRange(8.0, 0.5, 3.0, 13.0))
    delta: ParamRange = field(default_factory=lambda: ParamRange(4.0))
    time_gap_s: ParamRange = field(default_factory=lambda: ParamRange(1.5))
    jam_distance_m: ParamRange = field(default_factory=lambda: ParamRange(2.0, 0.5, 1.0, 4.0))
    max_accel_mps2: ParamRange = field(default_factory=lambda: ParamRange(1.4, 0.5, 0.6, 2.6))
    comfort_decel_mps2: ParamRange = field(default_factory=lambda: ParamRange(2.0))
    politeness: ParamRange = field(default_factory=lambda: ParamRange(0.5, 0.5, 0.0, 1.0))
    lc_threshold_mps2: ParamRange = field(default_factory=lambda: ParamRange(0.1))

    def sample(self, rng: np.random.Generator) -> DriverParams:
        """Draw one driver."""
        return DriverParams(**{f.name: getattr(self, f.name).sample(rng) for f in fields(self)})


@dataclass(frozen=True)
class PedestrianParams:
    """One pedestrian (or cyclist) speed [m/s]."""

    speed_mps: float


@dataclass(frozen=True)
class VulnerableParamRanges:
    """Speed ranges of pedestrians and cyclists."""

    pedestrian_speed_mps: ParamRange = field(default_factory=lambda: ParamRange(1.25, 0.15, 0.8, 1.8))
    cyclist_speed_mps: ParamRange = field(default_factory=lambda: ParamRange(4.5, 0.2, 2.5, 6.5))


def apply_driver_params(sim: SumoSim, veh_id: str, p: DriverParams) -> None:
    """Set a driver's parameters on a vehicle already added to SUMO."""
    v = sim.ts.vehicle
    v.setMaxSpeed(veh_id, p.desired_speed_mps)
    v.setAccel(veh_id, p.max_accel_mps2)
    v.setDecel(veh_id, p.comfort_decel_mps2)
    v.setTau(veh_id, p.time_gap_s)
    v.setMinGap(veh_id, p.jam_distance_m)
    v.setParameter(veh_id, "laneChangeModel.lcCooperative", repr(float(np.clip(p.politeness, 0.0, 1.0))))
    v.setParameter(veh_id, "laneChangeModel.lcSpeedGain", repr(0.1 / max(p.lc_threshold_mps2, 1e-3)))


def spawn_vehicle(
    sim: SumoSim,
    veh_id: str,
    route: tuple[str, ...],
    params: DriverParams | None = None,
    *,
    vtype: str = "npc",
    kind: str = "vehicle",
    depart_pos: str | float = "base",
    depart_lane: str | int = "best",
    depart_speed: str | float = "desired",
) -> None:
    """Add a vehicle (or cyclist with ``vtype="bike"``) on a route, driven by SUMO's models."""
    try:
        sim.ts.vehicle.add(
            veh_id,
            sim.route_id(route),
            typeID=vtype,
            departLane=str(depart_lane),
            departPos=str(depart_pos),
            departSpeed=str(depart_speed),
        )
    except SimError:
        raise
    except Exception as err:
        raise SimError(f"cannot add vehicle {veh_id!r} on route {list(route)}: {err}") from err
    if params is not None:
        apply_driver_params(sim, veh_id, params)
    sim.register(veh_id, kind)


def spawn_cyclist(
    sim: SumoSim, bike_id: str, route: tuple[str, ...], speed_mps: float, **kwargs: object
) -> None:
    """Add a cyclist (a SUMO bicycle on the road lanes) with a desired speed."""
    spawn_vehicle(sim, bike_id, route, None, vtype="bike", kind="cyclist", **kwargs)  # type: ignore[arg-type]
    sim.ts.vehicle.setMaxSpeed(bike_id, speed_mps)


def spawn_pedestrian(
    sim: SumoSim,
    ped_id: str,
    edges: tuple[str, ...],
    speed_mps: float,
    *,
    depart_pos: float = 0.0,
    arrival_pos: float = -1.0,
) -> None:
    """Add a pedestrian walking along ``edges`` (a walking route from :meth:`SumoSim.walking_route`)."""
    if not edges:
        raise SimError(f"pedestrian {ped_id!r} needs a non-empty walking route")
    try:
        sim.ts.person.add(ped_id, edges[0], float(depart_pos), typeID="ped")
        sim.ts.person.appendWalkingStage(ped_id, list(edges), float(arrival_pos))
    except Exception as err:
        raise SimError(f"cannot add pedestrian {ped_id!r} on {list(edges)}: {err}") from err
    sim.ts.person.setSpeed(ped_id, speed_mps)
    sim.register(ped_id, "pedestrian")


def spawn_parked_car(sim: SumoSim, car_id: str, parking_area: str) -> None:
    """Park a car in a roadside (off-road) parking area; it starts there and never leaves."""
    ts = sim.ts
    lane = ts.parkingarea.getLaneID(parking_area)
    edge = ts.lane.getEdgeID(lane)
    try:
        ts.vehicle.add(car_id, sim.route_id((edge,)), typeID="parked", departPos="stop", departSpeed="0")
        ts.vehicle.setParkingAreaStop(car_id, parking_area, duration=1e6)
    except Exception as err:
        raise SimError(f"cannot park {car_id!r} in {parking_area!r}: {err}") from err
    sim.register(car_id, "static")


def spawn_debris(sim: SumoSim, debris_id: str, edge: str, lane_index: int, pos_m: float) -> None:
    """Put static debris (a small stopped obstacle that blocks the lane) at a lane position."""
    ts = sim.ts
    try:
        ts.vehicle.add(
            debris_id,
            sim.route_id((edge,)),
            typeID="debris",
            departLane=str(lane_index),
            departPos=repr(float(pos_m)),
            departSpeed="0",
        )
        ts.vehicle.setStop(debris_id, edge, pos=float(pos_m), laneIndex=lane_index, duration=1e6)
    except Exception as err:
        raise SimError(f"cannot place debris {debris_id!r} on {edge}_{lane_index}@{pos_m}: {err}") from err
    sim.register(debris_id, "static")
