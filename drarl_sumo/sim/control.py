"""Remote control of SUMO objects: the one place that drives an object from outside SUMO.

An *externally controlled* object is a SUMO vehicle or person whose pose the project writes
before every step (the ego, a log-replayed object, a scripted scenario actor), so that SUMO's own
agents see it and react to it. Its life has three parts, each a function here:

1. **add** (:func:`add_controlled_vehicle`, :func:`add_controlled_person`): insert it, size it,
   and for a vehicle switch SUMO's own control off (speed mode and lane-change mode 0);
2. **place** (:func:`place_vehicle`, :func:`place_person`), before every step: put its box centre
   at a pose in the project's convention (box centre, yaw CCW from +x; converted to SUMO's
   front bumper and compass heading by :func:`front_bumper_pose`);
3. **release** (:func:`release_vehicle`, :func:`release_person`), optional: hand it back to SUMO's
   car-following / lane-change / pedestrian models, with sampled driver parameters.

Pitfalls (VERIFIED-APIS.md 1b), each handled where it bites:

* ``moveToXY`` controls an object **only in the step it is called before**: stop calling it and
  SUMO's models drive it from the next step on, but with whatever speed mode and lane-change mode
  it was given. A vehicle left in speed mode 0 ignores every safe-speed check, so stopping
  :func:`place_vehicle` without :func:`release_vehicle` is never a hand-back.
* ``keepRoute`` is a bit set (1 = route edges only, 2 = exact x/y even off-road, 4 = ignore lane
  permissions) and every caller chooses it: ``2`` **replaces the route with the nearest edge**
  when that edge is not on the route (the vehicle then vanishes at that edge's end), ``3`` keeps
  the route, ``1`` snaps onto the route's lane centre.
* A lateral offset set by ``moveToXY`` **stays after hand-back**, so the release places the
  vehicle with ``keepRoute=1`` (lane centre) last.
* A vehicle left off-road when control stops drops out of ``vehicle.getIDList()`` (its getters
  return INVALID_DOUBLE); see :func:`vehicle_present`.
* An object placed with ``moveToXY`` before it departed never shows up among the departed, so
  the step's automatic subscription misses it: the add functions subscribe it when asked.
* A person handed back with a plain "stop calling moveToXY" can stay frozen for good at the edge
  of a walking area: :func:`release_person` gives it a fresh walking stage first.

Every function is a plain adapter over a running :class:`~drarl_sumo.sim.session.SumoSim`
(nothing happens at import), and every SUMO-level failure raises
:class:`~drarl_sumo.errors.SimError` naming the object and the value SUMO refused.
"""

from __future__ import annotations

import math

from drarl_sumo.errors import SimError
from drarl_sumo.sim.session import SumoSim
from drarl_sumo.sim.spawn import DriverParams, apply_driver_params

#: Speed mode while controlled: every check off, so the speed SUMO infers from the placements
#: (or one set with ``setSpeed``) is taken as it is.
SPEED_MODE_CONTROLLED = 0
#: Lane-change mode while controlled: SUMO never changes lanes (nor takes the opposite lane).
LANE_CHANGE_MODE_CONTROLLED = 0
#: Speed mode restored on release: all safe-speed checks on (SUMO's default).
SPEED_MODE_DEFAULT = 31
#: Lane-change mode restored on release: SUMO's default (LC2013 strategic, cooperative,
#: speed-gain and keep-right changes, respecting other drivers).
LANE_CHANGE_MODE_DEFAULT = 1621


def front_bumper_pose(x: float, y: float, yaw: float, length_m: float) -> tuple[float, float, float]:
    """Box centre and yaw -> SUMO front bumper and heading, for one object (scalar math).

    The scalar twin of :func:`drarl_sumo.sim.geometry.sumo_from_pose` (same formulas, same
    values): placing runs for every controlled object in every 0.1 s step, where numpy's
    per-call overhead costs more than the rest of the placement.

    Args:
        x, y: box centre [m].
        yaw: heading [rad], CCW from +x.
        length_m: box length [m].

    Returns:
        ``(x_front, y_front, angle_deg)``: front bumper [m] and heading [deg, clockwise from
        north, in [0, 360)].
    """
    half = 0.5 * length_m
    angle = (90.0 - math.degrees(yaw)) % 360.0
    if angle >= 360.0:  # the modulo of a tiny negative number rounds up to 360
        angle = 0.0
    return x + half * math.cos(yaw), y + half * math.sin(yaw), angle


# ---------------------------------------------------------------------------------------- add
def add_controlled_vehicle(
    sim: SumoSim,
    obj_id: str,
    route: tuple[str, ...] | list[str],
    *,
    vtype: str,
    kind: str | None,
    length_m: float | None = None,
    width_m: float | None = None,
    depart_speed_mps: float = 0.0,
    subscribe: bool = True,
) -> None:
    """Add a vehicle that the caller drives with :func:`place_vehicle` (effective next step).

    In this order: ``vehicle.add`` on the route, ``setLength``/``setWidth`` (when given), speed
    mode :data:`SPEED_MODE_CONTROLLED`, lane-change mode :data:`LANE_CHANGE_MODE_CONTROLLED`,
    then the snapshot subscription and the kind registration.

    Args:
        sim: the running simulation.
        obj_id: SUMO id.
        route: edge ids; with ``keepRoute=3`` placements keep it, so make it the one the object
            drives along.
        vtype: SUMO vehicle type (``vtypes.add.xml``).
        kind: project kind for the snapshot (``vehicle|cyclist|static``); None registers
            nothing (the ego, which the snapshot leaves out).
        length_m, width_m: box size [m]; None keeps the vtype's.
        depart_speed_mps: insertion speed [m/s].
        subscribe: subscribe it for the snapshot (a vehicle placed before it departed is never
            among the departed ones the step subscribes).

    Raises:
        SimError: SUMO refused the route, the vehicle or one of its settings.
    """
    vehicle = sim.ts.vehicle
    try:
        vehicle.add(obj_id, sim.route_id(route), typeID=vtype, departSpeed=repr(float(depart_speed_mps)))
        if length_m is not None:
            vehicle.setLength(obj_id, float(length_m))
        if width_m is not None:
            vehicle.setWidth(obj_id, float(width_m))
        vehicle.setSpeedMode(obj_id, SPEED_MODE_CONTROLLED)
        vehicle.setLaneChangeMode(obj_id, LANE_CHANGE_MODE_CONTROLLED)
        if subscribe:
            sim.subscribe(obj_id)
    except Exception as err:  # libsumo and traci raise different types
        raise SimError(
            f"cannot add controlled vehicle {obj_id!r} (vtype {vtype!r}, length {length_m!r} m, "
            f"width {width_m!r} m, depart speed {depart_speed_mps!r} m/s) on route {list(route)}: {err}"
        ) from err
    if kind is not None:
        sim.register(obj_id, kind)


def add_controlled_person(
    sim: SumoSim,
    obj_id: str,
    walk_edges: tuple[str, ...] | list[str],
    *,
    vtype: str,
    kind: str,
    arrival_pos_m: float = -1.0,
    subscribe: bool = True,
) -> None:
    """Add a person that the caller moves with :func:`place_person` (effective next step).

    The person gets one walking stage along ``walk_edges``. Inside a walking area SUMO places a
    controlled person on the path between the walk's previous and next edges, so make the walk
    the one the person really takes; SUMO 1.28 can crash when ``person.moveToXY`` puts a person
    onto a crossing its walk does not lead through.

    Args:
        sim: the running simulation.
        obj_id: SUMO id.
        walk_edges: pedestrian-accessible edges, in walking order (at least one).
        vtype: SUMO person type (``ped``, or a bike-sized type for a cyclist on foot paths).
        kind: project kind for the snapshot (``pedestrian|cyclist``).
        arrival_pos_m: arrival position on the last edge [m] (-1: its end).
        subscribe: subscribe it for the snapshot.

    Raises:
        SimError: an empty walk, or SUMO refused the person or its walk.
    """
    if not walk_edges:
        raise SimError(f"controlled person {obj_id!r} needs a non-empty walk, got {list(walk_edges)}")
    person = sim.ts.person
    try:
        person.add(obj_id, walk_edges[0], 0.0, typeID=vtype)
        person.appendWalkingStage(obj_id, list(walk_edges), float(arrival_pos_m))
        if subscribe:
            sim.subscribe(obj_id, person=True)
    except Exception as err:
        raise SimError(
            f"cannot add controlled person {obj_id!r} (type {vtype!r}) walking {list(walk_edges)}: {err}"
        ) from err
    sim.register(obj_id, kind)


# -------------------------------------------------------------------------------------- place
def place_vehicle(
    sim: SumoSim,
    obj_id: str,
    x: float,
    y: float,
    yaw: float,
    length_m: float,
    *,
    keep_route: int,
    speed_mps: float | None = None,
) -> None:
    """Put a controlled vehicle's box centre at ``(x, y)`` heading ``yaw`` for the coming step.

    Runs every step for every controlled vehicle (the ego's included): plain floats in, scalar
    math, one ``moveToXY`` (and a ``setSpeed`` when ``speed_mps`` is given).

    Args:
        sim: the running simulation.
        obj_id: SUMO id.
        x, y: box centre [m].
        yaw: heading [rad], CCW from +x.
        length_m: box length [m] (SUMO positions the front bumper).
        keep_route: ``moveToXY``'s bit set: 3 keeps the vehicle's route (the ego, a replayed
            vehicle with a route from its log), 2 allows any edge and replaces the route with the
            nearest one (an object without a matching route, a scripted actor leaving its lane),
            1 snaps onto the route's lane centre.
        speed_mps: also fix its speed with ``setSpeed`` [m/s] (None: SUMO infers the speed from
            the displacement between placements).

    Raises:
        SimError: SUMO refused the placement (unknown id, no lane near enough for the bits).
    """
    # front_bumper_pose, inlined: this is the ego's hot path, where the call alone would add a
    # tenth of the placement's cost (tests/test_control.py checks that both agree)
    half = 0.5 * length_m
    angle = (90.0 - math.degrees(yaw)) % 360.0
    if angle >= 360.0:
        angle = 0.0
    vehicle = sim.ts.vehicle
    try:
        vehicle.moveToXY(
            obj_id,
            "",
            -1,
            x + half * math.cos(yaw),
            y + half * math.sin(yaw),
            angle=angle,
            keepRoute=keep_route,
        )
        if speed_mps is not None:
            vehicle.setSpeed(obj_id, speed_mps)
    except Exception as err:
        raise SimError(
            f"cannot place vehicle {obj_id!r} at ({x!r}, {y!r}) yaw {yaw!r} rad "
            f"(keepRoute={keep_route}, speed {speed_mps!r} m/s): {err}"
        ) from err


def place_person(
    sim: SumoSim,
    obj_id: str,
    x: float,
    y: float,
    yaw: float,
    length_m: float,
    *,
    keep_route: int,
    edge_id: str = "",
) -> None:
    """Put a controlled person's box centre at ``(x, y)`` heading ``yaw`` for the coming step.

    Args:
        sim: the running simulation.
        obj_id: SUMO id.
        x, y: box centre [m].
        yaw: heading [rad], CCW from +x.
        length_m: box length [m] (SUMO positions the front).
        keep_route: ``moveToXY``'s bit set; 2 (exact position, any walkable edge) for replayed
            and scripted persons.
        edge_id: edge to map the person onto (``""``: let SUMO choose).

    Raises:
        SimError: SUMO refused the placement.
    """
    xf, yf, angle = front_bumper_pose(x, y, yaw, length_m)
    try:
        sim.ts.person.moveToXY(obj_id, edge_id, xf, yf, angle=angle, keepRoute=keep_route)
    except Exception as err:
        raise SimError(
            f"cannot place person {obj_id!r} at ({x!r}, {y!r}) yaw {yaw!r} rad on edge {edge_id!r} "
            f"(keepRoute={keep_route}): {err}"
        ) from err


def vehicle_present(sim: SumoSim, obj_id: str) -> bool:
    """Whether a vehicle is in SUMO's vehicle list now.

    A controlled vehicle left off-road (no lane) drops out of the list although SUMO still holds
    it: placing it onto a lane brings it back.
    """
    return obj_id in sim.ts.vehicle.getIDList()


# ------------------------------------------------------------------------------------ release
def release_vehicle(
    sim: SumoSim,
    obj_id: str,
    x: float,
    y: float,
    yaw: float,
    length_m: float,
    *,
    route: tuple[str, ...] | list[str] | None = None,
    params: DriverParams | None = None,
    max_speed_mps: float | None = None,
) -> None:
    """Hand a controlled vehicle to SUMO's car-following and lane-change models.

    Call it instead of :func:`place_vehicle` before the step in which SUMO takes over. In this
    order: the new route (when given), a last placement at the pose with ``keepRoute=1`` (onto
    the route's lane centre: a lateral offset would stay for good), speed mode
    :data:`SPEED_MODE_DEFAULT`, lane-change mode :data:`LANE_CHANGE_MODE_DEFAULT`,
    ``setSpeed(-1)`` (no fixed speed), then the driver parameters and the top speed.

    Args:
        sim: the running simulation.
        obj_id: SUMO id of a vehicle added with :func:`add_controlled_vehicle`.
        x, y: box centre at the hand-back [m].
        yaw: heading [rad], CCW from +x.
        length_m: box length [m].
        route: edge ids to drive on (``setRoute``; it must start at the vehicle's current edge);
            None keeps its route.
        params: sampled driver (IDM + lane change) to apply; None keeps the vtype's.
        max_speed_mps: top speed [m/s] (e.g. a cyclist's), set after ``params``; None: leave it.

    Raises:
        SimError: SUMO refused the route, the placement or a parameter.
    """
    vehicle = sim.ts.vehicle
    if route is not None:
        try:
            vehicle.setRoute(obj_id, list(route))
        except Exception as err:
            raise SimError(
                f"cannot release vehicle {obj_id!r}: SUMO rejected route {list(route)}: {err}"
            ) from err
    xf, yf, angle = front_bumper_pose(x, y, yaw, length_m)
    try:
        vehicle.moveToXY(obj_id, "", -1, xf, yf, angle=angle, keepRoute=1)
        vehicle.setSpeedMode(obj_id, SPEED_MODE_DEFAULT)
        vehicle.setLaneChangeMode(obj_id, LANE_CHANGE_MODE_DEFAULT)
        vehicle.setSpeed(obj_id, -1)
    except Exception as err:
        raise SimError(
            f"cannot release vehicle {obj_id!r} at ({x!r}, {y!r}) yaw {yaw!r} rad onto its lane: {err}"
        ) from err
    try:
        if params is not None:
            apply_driver_params(sim, obj_id, params)
        if max_speed_mps is not None:
            vehicle.setMaxSpeed(obj_id, float(max_speed_mps))
    except Exception as err:
        raise SimError(
            f"cannot release vehicle {obj_id!r} with driver {params!r}, "
            f"top speed {max_speed_mps!r} m/s: {err}"
        ) from err


def release_person(
    sim: SumoSim,
    obj_id: str,
    walk_edges: tuple[str, ...] | list[str],
    arrival_pos_m: float,
    x: float,
    y: float,
    yaw: float,
    length_m: float,
    *,
    speed_mps: float | None = None,
) -> None:
    """Hand a controlled person to SUMO's pedestrian model, walking on along ``walk_edges``.

    A plain hand-back (no more ``moveToXY``) can leave a person frozen for good at the edge of a
    walking area (VERIFIED-APIS.md 1b), so the person gets a fresh walking stage from where it is
    (``appendWalkingStage`` + ``removeStage(0)``), a last placement onto the walk's first edge
    (``keepRoute=2``) and, when given, its walking speed. Watch the progress of released persons.

    Args:
        sim: the running simulation.
        obj_id: SUMO id of a person added with :func:`add_controlled_person`.
        walk_edges: edges of the new walk, starting where the person is (at least one).
        arrival_pos_m: arrival position on the last edge [m] (-1: its end).
        x, y: box centre at the hand-back [m].
        yaw: heading [rad], CCW from +x.
        length_m: box length [m].
        speed_mps: walking speed [m/s]; None keeps the type's.

    Raises:
        SimError: an empty walk, or SUMO refused the walk, the placement or the speed.
    """
    if not walk_edges:
        raise SimError(f"cannot release person {obj_id!r}: empty walk {list(walk_edges)}")
    person = sim.ts.person
    try:
        person.appendWalkingStage(obj_id, list(walk_edges), float(arrival_pos_m))
        person.removeStage(obj_id, 0)
    except Exception as err:
        raise SimError(
            f"cannot release person {obj_id!r} onto {list(walk_edges)} (arrival {arrival_pos_m!r} m): {err}"
        ) from err
    xf, yf, angle = front_bumper_pose(x, y, yaw, length_m)
    try:
        person.moveToXY(obj_id, walk_edges[0], xf, yf, angle=angle, keepRoute=2)
        if speed_mps is not None:
            person.setSpeed(obj_id, float(speed_mps))
    except Exception as err:
        raise SimError(
            f"cannot release person {obj_id!r} at ({x!r}, {y!r}) on edge {walk_edges[0]!r}, "
            f"speed {speed_mps!r} m/s: {err}"
        ) from err
