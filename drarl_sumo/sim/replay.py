"""Log replay of a case in SUMO, and release of replayed objects to SUMO's own models.

Replay (the paper's ``V^r``): before every step, each replayed object is placed exactly at its
logged pose with ``moveToXY`` (``keepRoute=2``: exact position, any edge), so after the step SUMO
reports it where the log has it. The ego of the case is replayed the same way (keeping its route).

Release (the switch to ``V^m``): at a frame, the object is snapped onto the nearest lane running
in its direction, given a route from there through the edge where the log last saw it on to a
fringe edge of the net (so it never vanishes at an edge end), its speed and lane-change modes
are restored, and from the next step on SUMO's car-following / lane-change / pedestrian models
drive it. Static objects are never released (they stay where the log has them).
"""

from __future__ import annotations

import math
import time
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from drarl_sumo.cases import Case
from drarl_sumo.errors import SimError
from drarl_sumo.sim.control import (
    LANE_CHANGE_MODE_DEFAULT,  # noqa: F401 - re-exported: it was defined here before
    SPEED_MODE_DEFAULT,  # noqa: F401 - re-exported: it was defined here before
    add_controlled_person,
    add_controlled_vehicle,
    place_person,
    place_vehicle,
    release_person,
    release_vehicle,
)
from drarl_sumo.sim.netbuild import get_layout
from drarl_sumo.sim.netgeom import (
    LaneMatch,
    edge_nodes,
    extend_to_sink,
    infer_route,
    infer_walk,
    lane_points,
    nearest_lane,
    shortest_path,
)
from drarl_sumo.sim.session import EGO_ID, Backend, SimConfig, Snapshot, SumoSim
from drarl_sumo.sim.spawn import DriverParamRanges, DriverParams, VulnerableParamRanges

_VCLASS = {"vehicle": "passenger", "cyclist": "bicycle", "static": "passenger", "pedestrian": "pedestrian"}
_VTYPE = {"vehicle": "npc", "cyclist": "bike", "static": "parked"}

#: The replay promise: a replayed object's centre stays this close to its log [m].
REPLAY_TOLERANCE_M = 0.05


@dataclass
class ReplayErrors:
    """Position errors of replayed objects [m]: max per object, counts per kind.

    Attributes:
        max_by_object: largest error of each object over the frames it was replayed.
        ego_max_m: largest error of the ego.
        frames: frames measured.
        samples_by_kind: object-frames measured, per kind.
        over_by_kind: object-frames whose error exceeded :data:`REPLAY_TOLERANCE_M`, per kind.
    """

    max_by_object: dict[str, float] = field(default_factory=dict)
    ego_max_m: float = 0.0
    frames: int = 0
    samples_by_kind: dict[str, int] = field(default_factory=dict)
    over_by_kind: dict[str, int] = field(default_factory=dict)

    def add(self, obj_id: str, kind: str, err: float) -> None:
        """Record one object's error in one frame."""
        if err > self.max_by_object.get(obj_id, -1.0):
            self.max_by_object[obj_id] = err
        self.samples_by_kind[kind] = self.samples_by_kind.get(kind, 0) + 1
        if err > REPLAY_TOLERANCE_M:
            self.over_by_kind[kind] = self.over_by_kind.get(kind, 0) + 1

    @property
    def max_m(self) -> float:
        """Largest error of any replayed object or the ego [m]."""
        return max([self.ego_max_m, *self.max_by_object.values()])


class LogReplay:
    """Replays a case's objects (and optionally its ego) in a running simulation.

    Call :meth:`apply` with frame ``k`` before ``sim.step()``; after the step the snapshot shows
    frame ``k``. :meth:`release` hands an object to SUMO's models from frame ``k`` on.

    Args:
        sim: a running simulation on the case's net.
        case: the case.
        replay_ego: also drive the SUMO vehicle ``ego`` along the logged ego track.
    """

    def __init__(
        self,
        sim: SumoSim,
        case: Case,
        *,
        replay_ego: bool = True,
        driver_ranges: DriverParamRanges | None = None,
        vulnerable_ranges: VulnerableParamRanges | None = None,
        inferred: dict[str, Any] | None = None,
    ) -> None:
        if sim.config.net != case.net:
            raise SimError(f"case is on net {case.net!r} but the simulation runs {sim.config.net!r}")
        self.sim = sim
        self.case = case
        self.replay_ego = replay_ego
        self.objects = case.objects
        self._row = {oid: i for i, oid in enumerate(self.objects.ids)}
        self._present: set[str] = set()
        self.released: dict[str, int] = {}
        self._parked: dict[str, int] = {}
        self._coasting: dict[str, _Coast] = {}
        self._ego_present = False
        self.errors = ReplayErrors()
        self._routes: dict[str, tuple[str, ...]] = {}
        self._keep_route: dict[str, int] = {}
        # routes and walks inferred from the log depend on the case only: a caller replaying the
        # same case again (every episode of an imagination env) passes the same dict, and the
        # inference (most of a reset's time) runs once per object
        self._inferred: dict[str, Any] = {} if inferred is None else inferred
        self.driver_ranges = driver_ranges or DriverParamRanges()
        self.vulnerable_ranges = vulnerable_ranges or VulnerableParamRanges()

    # ------------------------------------------------------------------ control
    def apply(self, k: int, frames: Mapping[str, int] | None = None) -> None:
        """Place every replayed object at its frame-``k`` pose (effective after the next step).

        ``frames`` gives some objects a frame of their own (an imagination env replays a reason
        object on the ego's clock, not the log's); the logged ego always takes ``k``.
        """
        frames = frames or {}
        obj = self.objects
        # SUMO lets a vehicle arrive when it reaches the end of its (one-edge) route, possibly a
        # frame before the log loses it: forget it, and put it back below if the log still has it
        self._present.difference_update(self.sim.arrived_ids())
        if self._parked or self._coasting:
            self.hold_parked()
        for i, oid in enumerate(obj.ids):
            if oid in self.released:
                continue
            ki = frames.get(oid, k)
            if not obj.valid[i, ki]:
                if oid in self._present:
                    self._remove(oid, obj.kinds[i])
                continue
            if oid not in self._present:
                self._add(i, ki)
            self._move(i, ki)
        if self.replay_ego:
            self._move_ego(k)

    def release(
        self, obj_id: str, k: int, params: DriverParams | None = None, rng: np.random.Generator | None = None
    ) -> None:
        """Hand ``obj_id`` over to SUMO's models at frame ``k`` (instead of replaying it).

        Call it in place of :meth:`apply` for this object, i.e. before the step of frame ``k``;
        the object must be present (valid at ``k - 1`` or ``k``). Without ``params`` the
        object's behaviour is drawn from the replay's parameter ranges (the interactive models
        of random traffic), with a desired speed no lower than its logged speed; the draw comes
        from ``rng``, by default one seeded by the simulation seed and the object id.

        Raises:
            SimError: unknown id, object not in the simulation, or no route can be found.
        """
        if obj_id not in self._row:
            raise SimError(f"object {obj_id!r} is not in case {self.case.case_id!r}")
        i = self._row[obj_id]
        kind = self.objects.kinds[i]
        if kind == "static":
            return
        if obj_id not in self._present:
            if not self.objects.valid[i, k]:
                raise SimError(f"object {obj_id!r} is not present at frame {k}: cannot release it")
            self._add(i, k)
        self.released[obj_id] = k
        frame = k if self.objects.valid[i, k] else self._last_valid(i, k)
        rng = rng or np.random.default_rng([self.sim.config.seed, zlib.crc32(obj_id.encode())])
        logged_speed = float(np.nan_to_num(self.objects.speed[i, frame]))
        if kind == "pedestrian":
            speed = max(self.vulnerable_ranges.pedestrian_speed_mps.sample(rng), logged_speed)
            self._release_person(i, frame, speed)
            return
        if kind == "cyclist":
            speed = max(self.vulnerable_ranges.cyclist_speed_mps.sample(rng), logged_speed)
            self._release_vehicle(i, frame, None, speed)
            return
        if params is None:
            drawn = self.driver_ranges.sample(rng)
            params = replace(drawn, desired_speed_mps=max(drawn.desired_speed_mps, logged_speed))
        self._release_vehicle(i, frame, params, None)

    def can_release(self, obj_id: str, k: int) -> bool:
        """Whether :meth:`release` (or :meth:`park`) can take ``obj_id`` at frame ``k``: it is in
        the simulation, or the log has it at ``k``."""
        i = self._row.get(obj_id)
        if i is None:
            raise SimError(f"object {obj_id!r} is not in case {self.case.case_id!r}")
        return obj_id in self._present or bool(self.objects.valid[i, k])

    def park(self, obj_id: str, k: int) -> None:
        """Stop replaying ``obj_id``: hold it at rest where the log last had it (at or before ``k``).

        For static objects when the log ends (replay places objects only while it has frames: a
        static car left alone under speed mode 0 would drive off) and for an object whose
        release failed. :meth:`apply` and :meth:`hold_parked` keep it there every step.
        """
        i = self._row[obj_id]
        if obj_id not in self._present:
            if not self.objects.valid[i, k]:
                raise SimError(f"object {obj_id!r} is not present at frame {k}: cannot park it")
            self._add(i, k)
        self.released[obj_id] = k
        self._parked[obj_id] = k if self.objects.valid[i, k] else self._last_valid(i, k)
        self._hold(obj_id)

    def retire(self, obj_id: str, k: int) -> None:
        """Stop replaying ``obj_id`` and take it out of the simulation from frame ``k`` on (a person
        walking out of the net that cannot be handed to SUMO where it is)."""
        i = self._row[obj_id]
        self.released[obj_id] = k
        self._parked.pop(obj_id, None)
        self._coasting.pop(obj_id, None)
        if obj_id in self._present:
            self._remove(obj_id, self.objects.kinds[i])

    def hold_parked(self) -> None:
        """Keep every parked object where it was parked and move the coasting persons on (call
        before each step; :meth:`apply` does; after the log call it alone)."""
        for obj_id in self._parked:
            self._hold(obj_id)
        for obj_id in list(self._coasting):
            self._coast(obj_id)

    def _coast(self, obj_id: str) -> None:
        """One step of a person walking straight on to the nearest sidewalk (see _release_person)."""
        c = self._coasting[obj_id]
        i = self._row[obj_id]
        if not str(self.sim.ts.person.getRoadID(obj_id)).startswith(":"):
            del self._coasting[obj_id]
            try:
                edges, arrival = self._person_walk(i, self.released[obj_id], (c.x, c.y, c.yaw))
                self._hand_person(
                    i, obj_id, self._connected(edges), arrival, (c.x, c.y, c.yaw), c.walk_speed_mps, -1
                )
            except SimError:
                self.retire(obj_id, self.released[obj_id])  # no walk from there: it leaves
            return
        c.steps += 1
        if c.steps > MAX_COAST_STEPS:
            self.retire(obj_id, self.released[obj_id])
            return
        dt = self.sim.dt
        c.x += c.speed_mps * dt * math.cos(c.yaw)
        c.y += c.speed_mps * dt * math.sin(c.yaw)
        place_person(self.sim, obj_id, c.x, c.y, c.yaw, float(self.objects.length_m[i]), keep_route=2)

    def _hold(self, obj_id: str) -> None:
        i, k = self._row[obj_id], self._parked[obj_id]
        obj = self.objects
        x, y, yaw, length = (
            float(obj.x[i, k]),
            float(obj.y[i, k]),
            float(obj.yaw[i, k]),
            float(obj.length_m[i]),
        )
        if obj.kinds[i] == "pedestrian":
            place_person(self.sim, obj_id, x, y, yaw, length, keep_route=2)
        else:
            place_vehicle(self.sim, obj_id, x, y, yaw, length, keep_route=2, speed_mps=0.0)

    # ---------------------------------------------------------------- measuring
    def measure(self, k: int, snap: Snapshot) -> dict[str, float]:
        """Centre-position error [m] of every object replayed at frame ``k`` (after its step)."""
        obj = self.objects
        idx = snap.index()
        out: dict[str, float] = {}
        for i, oid in enumerate(obj.ids):
            if oid in self.released or not obj.valid[i, k]:
                continue
            j = idx.get(oid)
            if j is None:
                raise SimError(f"replayed object {oid!r} is missing from SUMO at frame {k}")
            err = float(np.hypot(snap.x[j] - obj.x[i, k], snap.y[j] - obj.y[i, k]))
            out[oid] = err
            self.errors.add(oid, obj.kinds[i], err)
        if self.replay_ego:
            pose = self.sim.ego_pose()
            if pose is None:
                raise SimError(f"replayed ego is missing from SUMO at frame {k}")
            e = float(np.hypot(pose.x - self.case.ego.x[k], pose.y - self.case.ego.y[k]))
            self.errors.ego_max_m = max(self.errors.ego_max_m, e)
        self.errors.frames += 1
        return out

    # ----------------------------------------------------------------- internals
    def _last_valid(self, i: int, k: int) -> int:
        frames = np.flatnonzero(self.objects.valid[i, : k + 1])
        if len(frames) == 0:
            raise SimError(f"object {self.objects.ids[i]!r} has no logged pose before frame {k}")
        return int(frames[-1])

    def _add(self, i: int, k: int) -> None:
        """Insert object row ``i`` at frame ``k`` (with its logged speed there)."""
        obj, oid, kind = self.objects, self.objects.ids[i], self.objects.kinds[i]
        k0 = int(np.argmax(obj.valid[i]))
        x, y = float(obj.x[i, k0]), float(obj.y[i, k0])
        try:
            if kind == "pedestrian":
                walk = self._log_walk(i)
                if not walk:
                    walk = (nearest_lane(self.case.net, x, y, "pedestrian", normal_only=True).edge_id,)
                add_controlled_person(self.sim, oid, walk, vtype="ped", kind=kind)
            else:
                route = self._routes.get(oid) or self._log_route(i)
                vtype = _VTYPE[kind]
                speed = float(np.nan_to_num(obj.speed[i, k])) if kind != "static" else 0.0
                speed = min(speed, float(self.sim.ts.vehicletype.getMaxSpeed(vtype)))
                add_controlled_vehicle(
                    self.sim,
                    oid,
                    route,
                    vtype=vtype,
                    kind=kind,
                    length_m=float(obj.length_m[i]),
                    width_m=float(obj.width_m[i]),
                    depart_speed_mps=speed,
                )
        except SimError:
            raise
        except Exception as err:
            raise SimError(f"cannot add replayed {kind} {oid!r}: {err}") from err
        self._present.add(oid)

    def _remove(self, oid: str, kind: str) -> None:
        self.sim.remove(oid, person=kind == "pedestrian")
        self._present.discard(oid)

    def _move(self, i: int, k: int) -> None:
        obj, oid = self.objects, self.objects.ids[i]
        x, y, yaw = float(obj.x[i, k]), float(obj.y[i, k]), float(obj.yaw[i, k])
        length = float(obj.length_m[i])
        if obj.kinds[i] == "pedestrian":
            place_person(self.sim, oid, x, y, yaw, length, keep_route=2)
        else:
            place_vehicle(self.sim, oid, x, y, yaw, length, keep_route=self._keep_route.get(oid, 2))

    def _move_ego(self, k: int) -> None:
        ego = self.case.ego
        if not self._ego_present:
            add_controlled_vehicle(
                self.sim,
                EGO_ID,
                self.case.ego_route,
                vtype="ego",
                kind=None,  # the snapshot leaves the ego out
                length_m=float(ego.length_m),
                width_m=float(ego.width_m),
                subscribe=False,
            )
            self._ego_present = True
        x, y, yaw = float(ego.x[k]), float(ego.y[k]), float(ego.yaw[k])
        place_vehicle(self.sim, EGO_ID, x, y, yaw, float(ego.length_m), keep_route=3)

    def _log_walk(self, i: int) -> tuple[str, ...]:
        """Walking stage of a replayed pedestrian: the sidewalk edges of its logged walk.

        Inside a walking area SUMO places a remote-controlled person on the path between the
        walk's previous and next edges, so those must be the ones the log walks (else the
        person lags behind its log); and SUMO 1.28 can crash when ``person.moveToXY`` puts a
        person onto a crossing its walk does not lead through.
        """
        key = ("walk", self.objects.ids[i])
        if key not in self._inferred:
            obj = self.objects
            v = obj.valid[i]
            self._inferred[key] = infer_walk(self.case.net, obj.x[i, v], obj.y[i, v])[1]
        return self._inferred[key]

    def _log_route(self, i: int) -> tuple[str, ...]:
        """Route of a replayed vehicle: the edges its logged track drives along, on to a sink.

        With it the vehicle is replayed with ``keepRoute=3`` (exact position, mapped onto its
        own route's lanes, junction lanes included), so SUMO's idea of where it is agrees with
        the log and a release can keep the route. A track that matches no connected route is
        replayed with ``keepRoute=2`` (nearest edge) and gets its route at release.
        """
        obj, oid = self.objects, self.objects.ids[i]
        key = ("route", oid)
        if key not in self._inferred:
            vclass = _VCLASS[obj.kinds[i]]
            v = obj.valid[i]
            route = infer_route(self.case.net, obj.x[i, v], obj.y[i, v], obj.yaw[i, v], vclass)
            if route:
                route = extend_to_sink(self.case.net, route, get_layout(self.case.net).sinks, vclass)
                keep = 3
            else:
                m = nearest_lane(
                    self.case.net, float(obj.x[i, v][0]), float(obj.y[i, v][0]), vclass, normal_only=True
                )
                route, keep = (m.edge_id,), 2
            self._inferred[key] = (route, keep)
        route, self._keep_route[oid] = self._inferred[key]
        self._routes[oid] = route
        return route

    def _release_vehicle(
        self, i: int, k: int, params: DriverParams | None, max_speed_mps: float | None
    ) -> None:
        """Hand vehicle row ``i`` to SUMO at its frame-``k`` pose (see :func:`release_vehicle`)."""
        obj, oid, kind = self.objects, self.objects.ids[i], self.objects.kinds[i]
        vclass = _VCLASS[kind]
        x, y, yaw = float(obj.x[i, k]), float(obj.y[i, k]), float(obj.yaw[i, k])
        route: tuple[str, ...] | None = None
        where = ""
        if self._keep_route.get(oid) != 3:
            # no route from the log: continue from the lane the vehicle is on now
            m = nearest_lane(self.case.net, x, y, vclass, yaw=yaw)
            route = extend_to_sink(self.case.net, m.route_head, get_layout(self.case.net).sinks, vclass)
            current = self.sim.ts.vehicle.getRoadID(oid)
            if current and not current.startswith(":") and current != route[0]:
                leg = shortest_path(self.case.net, current, route[0], vclass)
                route = (*leg[:-1], *route) if leg else route
            where = f", SUMO had it on edge {current!r}"
        try:
            release_vehicle(
                self.sim,
                oid,
                x,
                y,
                yaw,
                float(obj.length_m[i]),
                route=route,
                params=params,
                max_speed_mps=max_speed_mps,
            )
        except SimError as err:
            raise SimError(f"{err} (frame {k}{where})") from err

    def _release_person(self, i: int, k: int, speed_mps: float) -> None:
        """Hand pedestrian row ``i`` to SUMO at its frame-``k`` pose (see :func:`release_person`)."""
        obj, oid = self.objects, self.objects.ids[i]
        edges, arrival_pos = self._person_walk(i, k)
        edges = self._connected(edges)
        x, y, yaw = float(obj.x[i, k]), float(obj.y[i, k]), float(obj.yaw[i, k])
        if str(self.sim.ts.person.getRoadID(oid)).startswith(":"):
            # on a crossing or in a walking area: a fresh walking stage would start on an edge the
            # person is not on, and SUMO ends the run ("Disconnected walk") in the next step. It
            # walks on in a straight line at its speed (remote-controlled, see _coast) until it
            # reaches a sidewalk, and is handed over there.
            # A person standing there (waiting at a kerb) stays where it stands.
            v = float(np.nan_to_num(obj.speed[i, k]))
            if v < COAST_MIN_SPEED_MPS:
                self._parked[oid] = k
                self._hold(oid)
                return
            heading = math.atan2(float(obj.vy[i, k]), float(obj.vx[i, k]))
            self._coasting[oid] = _Coast(x=x, y=y, yaw=heading, speed_mps=v, walk_speed_mps=speed_mps)
            place_person(self.sim, oid, x, y, heading, float(obj.length_m[i]), keep_route=2)
            return
        self._hand_person(i, oid, edges, arrival_pos, (x, y, yaw), speed_mps, k)

    def _hand_person(
        self,
        i: int,
        oid: str,
        edges: tuple[str, ...],
        arrival_pos: float,
        pose: tuple[float, float, float],
        speed_mps: float,
        k: int,
    ) -> None:
        x, y, yaw = pose
        obj = self.objects
        try:
            release_person(
                self.sim, oid, edges, arrival_pos, x, y, yaw, float(obj.length_m[i]), speed_mps=speed_mps
            )
        except SimError as err:
            raise SimError(f"{err} (frame {k})") from err

    def _connected(self, edges: tuple[str, ...]) -> tuple[str, ...]:
        """``edges`` with SUMO's walking route spliced in wherever two of them do not meet (SUMO
        ends the simulation on a disconnected walk in the next step); cut where none exists."""
        out = [edges[0]]
        for nxt in edges[1:]:
            leg = self.sim.walking_route(out[-1], nxt)
            if len(leg) < 2 or leg[0] != out[-1] or leg[-1] != nxt:
                break
            out.extend(leg[1:])
        return tuple(out)

    def _person_walk(
        self, i: int, k: int, pose: tuple[float, float, float] | None = None
    ) -> tuple[tuple[str, ...], float]:
        """Where a released pedestrian walks: along its logged walk while the log has one, then
        on through the node it is heading for, on the longest walk from there (so it does not
        stop and vanish in the middle of the net).

        Returns:
            ``(edges, arrival_pos)`` of the new walking stage.
        """
        obj, net = self.objects, self.case.net
        logged: tuple[str, ...] = ()
        if pose is None:
            ahead = np.flatnonzero(obj.valid[i, k:]) + k
            if len(ahead) >= 2:
                _, logged = infer_walk(net, obj.x[i, ahead], obj.y[i, ahead])
            end = int(ahead[-1]) if len(ahead) else k
            x, y, yaw = float(obj.x[i, end]), float(obj.y[i, end]), float(obj.yaw[i, end])
            x0, y0 = float(obj.x[i, k]), float(obj.y[i, k])
            moving = bool(obj.speed[i, end] > 0.05)
        else:  # where a coasting person (see _release_person) reached a sidewalk
            x, y, yaw = pose
            x0, y0, moving = x, y, True
        here = nearest_lane(net, x, y, "pedestrian", normal_only=True)
        if _at_dead_end(net, nearest_lane(net, x0, y0, "pedestrian", normal_only=True), x0, y0):
            # at (or past) the end of a sidewalk at the net's border, walking out of the net:
            # SUMO 1.28 misplaces such a person on its new walking stage and crashes in the next
            # step (a segfault: nothing to catch), so refuse before SUMO is touched
            raise SimError(
                f"pedestrian {obj.ids[i]!r} is at the end of its sidewalk at the net's border at "
                f"frame {k} ({x0:.2f}, {y0:.2f}): it cannot be handed to SUMO there"
            )
        walk = logged if logged and logged[-1] == here.edge_id else (*logged, here.edge_id)
        # the node the walk leaves its last sidewalk through: ahead in the walking direction
        shape = lane_points(net, here.lane_id)
        forward = bool(np.cos(yaw - _polyline_yaw_at(shape, here.offset_m)) >= 0.0) if moving else True
        exit_node = edge_nodes(net, here.edge_id)[1 if forward else 0]
        best: tuple[str, ...] = ()
        for dest in get_layout(net).pedestrian_edges:
            if dest == here.edge_id:
                continue
            tail = self.sim.walking_route(here.edge_id, dest, depart_pos=here.offset_m)
            if len(tail) < 2 or exit_node not in edge_nodes(net, tail[1]):
                continue  # unreachable, or it turns back through the other end
            if edge_nodes(net, tail[1]) == edge_nodes(net, tail[0])[::-1]:
                # a U-turn onto the opposite sidewalk through a dead end's walking area: SUMO 1.28
                # crashes on such walks; the person walks to the end of its sidewalk instead
                continue
            if len(tail) > len(best):
                best = tail
        if best:
            return (*walk, *best[1:]), -1.0
        length = float(np.sum(np.linalg.norm(np.diff(shape, axis=0), axis=1)))
        return walk, (length - 0.1 if forward else 0.1)


#: A person released on a crossing or in a walking area slower than this stays where it is [m/s].
COAST_MIN_SPEED_MPS = 0.3

#: Longest a released person walks on remote-controlled to reach a sidewalk [steps of 0.1 s].
MAX_COAST_STEPS = 100


@dataclass
class _Coast:
    """A released person walking straight on from a crossing or walking area (see _release_person)."""

    x: float
    y: float
    yaw: float
    speed_mps: float
    walk_speed_mps: float
    steps: int = 0


#: A person this close to a sidewalk's end at a dead end is not released [m].
DEAD_END_MARGIN_M = 1.0


def _at_dead_end(net: str, here: LaneMatch, x: float, y: float) -> bool:
    """Whether ``(x, y)`` is within :data:`DEAD_END_MARGIN_M` of (or past) an end of the sidewalk
    ``here`` whose node is a dead end of the walking network (its sidewalks lead to one node)."""
    points = lane_points(net, here.lane_id)
    p = np.array([x, y])
    d0, d1 = points[1] - points[0], points[-1] - points[-2]
    from_start = float(np.dot(p - points[0], d0) / max(np.linalg.norm(d0), 1e-9))
    to_end = float(np.dot(points[-1] - p, d1) / max(np.linalg.norm(d1), 1e-9))
    nodes = edge_nodes(net, here.edge_id)
    for node, gap in ((nodes[0], from_start), (nodes[1], to_end)):
        if gap > DEAD_END_MARGIN_M:
            continue
        neighbours = set()
        for edge in get_layout(net).pedestrian_edges:
            a, b = edge_nodes(net, edge)
            if node in (a, b):
                neighbours.add(b if a == node else a)
        if len(neighbours) <= 1:
            return True
    return False


def _polyline_yaw_at(points: np.ndarray, offset_m: float) -> float:
    """Direction [rad] of a polyline at an arc length."""
    seg = np.diff(points, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    j = int(np.clip(np.searchsorted(cum, offset_m, side="right") - 1, 0, len(seg) - 1))
    return float(np.arctan2(seg[j, 1], seg[j, 0]))


@dataclass(frozen=True)
class ReplayResult:
    """Outcome of :func:`replay_case`.

    Attributes:
        case_id: the case.
        frames: frames replayed.
        objects: objects in the case.
        max_position_error_m: largest centre error of any replayed object or the ego [m].
        ego_max_position_error_m: largest centre error of the ego [m].
        steps_per_s: replayed frames per wall-clock second (control + step + snapshot + measure).
        collisions: ``(collider, victim)`` pairs SUMO reported over the replay.
        teleports: objects SUMO teleported (should be empty).
        released: object id -> release frame.
        max_error_by_kind_m: largest error per object kind [m].
        frames_over_tolerance_by_kind: object-frames beyond :data:`REPLAY_TOLERANCE_M`, per kind.
        frames_measured_by_kind: object-frames measured, per kind.
    """

    case_id: str
    frames: int
    objects: int
    max_position_error_m: float
    ego_max_position_error_m: float
    steps_per_s: float
    collisions: tuple[tuple[str, str], ...]
    teleports: tuple[str, ...]
    released: dict[str, int]
    max_error_by_kind_m: dict[str, float] = field(default_factory=dict)
    frames_over_tolerance_by_kind: dict[str, int] = field(default_factory=dict)
    frames_measured_by_kind: dict[str, int] = field(default_factory=dict)

    def to_json(self) -> dict[str, object]:
        """JSON-able dict."""
        return {
            "case_id": self.case_id,
            "frames": self.frames,
            "objects": self.objects,
            "max_position_error_m": self.max_position_error_m,
            "ego_max_position_error_m": self.ego_max_position_error_m,
            "steps_per_s": self.steps_per_s,
            "collisions": [list(c) for c in self.collisions],
            "teleports": list(self.teleports),
            "released": self.released,
            "max_error_by_kind_m": self.max_error_by_kind_m,
            "frames_over_tolerance_by_kind": self.frames_over_tolerance_by_kind,
            "frames_measured_by_kind": self.frames_measured_by_kind,
        }


def replay_case(
    case: Case, *, seed: int = 0, backend: Backend = "libsumo", release_at: dict[str, int] | None = None
) -> ReplayResult:
    """Replay a whole case in a fresh simulation (``drarl sim replay``).

    Args:
        case: the case.
        seed: SUMO seed.
        backend: ``libsumo`` or ``traci``.
        release_at: objects to hand over to SUMO's models, id -> frame.
    """
    release_at = dict(release_at or {})
    collisions: set[tuple[str, str]] = set()
    teleports: set[str] = set()
    with SumoSim(SimConfig(net=case.net, seed=seed, backend=backend)) as sim:
        replay = LogReplay(sim, case)
        t0 = time.perf_counter()
        for k in range(case.num_frames):
            for oid, frame in release_at.items():
                if frame == k:
                    replay.release(oid, k)
            replay.apply(k)
            sim.step()
            replay.measure(k, sim.snapshot())
            collisions.update((c.collider, c.victim) for c in sim.collisions())
            teleports.update(sim.teleported_ids())
        elapsed = time.perf_counter() - t0
    by_kind: dict[str, float] = {}
    for oid, err in replay.errors.max_by_object.items():
        kind = case.objects.kinds[case.objects.index_of(oid)]
        by_kind[kind] = max(by_kind.get(kind, 0.0), err)
    return ReplayResult(
        case_id=case.case_id,
        frames=case.num_frames,
        objects=case.objects.num_objects,
        max_position_error_m=replay.errors.max_m,
        ego_max_position_error_m=replay.errors.ego_max_m,
        steps_per_s=case.num_frames / max(elapsed, 1e-9),
        collisions=tuple(sorted(collisions)),
        teleports=tuple(sorted(teleports)),
        released=dict(replay.released),
        max_error_by_kind_m=by_kind,
        frames_over_tolerance_by_kind=dict(replay.errors.over_by_kind),
        frames_measured_by_kind=dict(replay.errors.samples_by_kind),
    )
