"""The scripted actors of the scenario families: who behaves abnormally, how, and when.

Every actor is a SUMO object (a person or a vehicle, so SUMO's own agents see it) whose pose the
script writes with ``moveToXY`` before each SUMO step, through :mod:`drarl_sumo.sim.control` (no
actor calls SUMO itself). Its abnormal behaviour starts at an *onset* triggered by the ego, as in
reality: the ego's distance to the conflict point (a rush; the older time-to-arrival trigger is
kept for specs without ``judged_speed_mps``) or the ego's position on its route (a cut-in).
``onset_time`` is the simulation time of that trigger: the ground truth a label carries.

- :class:`RushActor`: a pedestrian or cyclist waiting at the kerb of a crossing on the ego's path.
  ``rush``: at the onset it accelerates across against priority. It judges the gap by distance
  (as one who misjudges a fast car's speed does): it starts when the ego is as far from the
  conflict point as a car at ``judged_speed_mps`` would be ``t_reach + arrival_offset_s``
  before it (``t_reach``: its own time to reach the ego's path), so an ego near that speed
  arrives with it, and a slower one has the time to brake or to let it pass. ``mild``: a
  slight start (a step or two towards the kerb), then it waits until the ego is past the
  crossing and crosses normally.
- :class:`OvertakeActor`: a vehicle following the ego on the two-lane road. ``cut_in``: at the
  onset it swings out into the opposite lane, passes the ego and, with an oncoming car on its
  way, cuts back in sharply ``cut_gap_m`` in front of it. ``mild``: it closes up and drifts a
  little towards the centre line inside its own lane, then drops back.
- :func:`place_debris`: static debris on the ego's route (the non-policy family).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from drarl_sumo.errors import ConfigError, SimError
from drarl_sumo.sim.control import (
    add_controlled_person,
    add_controlled_vehicle,
    place_person,
    place_vehicle,
    release_vehicle,
    vehicle_present,
)
from drarl_sumo.sim.ego import Ego, ReferenceLine
from drarl_sumo.sim.netgeom import lane_points, load_net, nearest_lane
from drarl_sumo.sim.session import SumoSim
from drarl_sumo.sim.spawn import DriverParamRanges, spawn_vehicle

#: Scripted actors take their ids from the background traffic generator
#: (:meth:`~drarl_sumo.sim.traffic.RandomTraffic.new_id`, with these kind words): an id must not
#: tell the reasoning which object is abnormal.
ID_WORDS = {"pedestrian": "ped", "cyclist": "bike", "vehicle": "veh", "debris": "debris"}

_WALK_SPEED = {"pedestrian": 1.2, "cyclist": 3.5}
#: How far a rusher goes on along the far kerb after crossing [m].
WALK_ON_M = 40.0
_SIZE = {"pedestrian": (0.3, 0.5), "cyclist": (1.8, 0.65)}  # the vtypes "ped" and "bike"


def _smooth(u: float) -> float:
    """0 -> 1 cosine ramp for ``u`` in [0, 1] (clipped)."""
    u = min(max(u, 0.0), 1.0)
    return 0.5 - 0.5 * math.cos(math.pi * u)


def time_to_cover(distance_m: float, accel_mps2: float, top_speed_mps: float) -> float:
    """Time to cover ``distance_m`` from rest, accelerating at ``accel_mps2`` up to ``top_speed_mps`` [s]."""
    if distance_m <= 0:
        return 0.0
    d_acc = top_speed_mps**2 / (2.0 * accel_mps2)
    if distance_m <= d_acc:
        return math.sqrt(2.0 * distance_m / accel_mps2)
    return top_speed_mps / accel_mps2 + (distance_m - d_acc) / top_speed_mps


class RushActor:
    """A pedestrian or cyclist at a crossing of the ego's route (see the module docstring).

    Args:
        sim: the running simulation.
        net: the net (``intersection``).
        ego: the ego (its reference line and state are read every step).
        params: the case's parameters: ``kind`` (pedestrian|cyclist), ``crossing`` (a crossing
            lane id), ``side`` (near|far: the ego's right or left kerb), ``lateral_m`` (offset
            along the road inside the crossing's width), ``curb_offset_m`` (how far back from the
            kerb it waits), ``rush_speed_mps``, ``rush_accel_mps2``, ``arrival_offset_s``,
            ``judged_speed_mps`` (optional: without it the onset is the old time-to-arrival
            trigger, which adapts to the ego's speed, so that braking early buys nothing);
            mild only: ``nudge_speed_mps``, ``nudge_s``.
        mild: the mild variant.
    """

    def __init__(
        self,
        sim: SumoSim,
        net: str,
        ego: Ego,
        params: dict[str, Any],
        new_id: Callable[[str], str],
        *,
        mild: bool,
    ) -> None:
        self.sim, self.ego, self.mild = sim, ego, mild
        self.kind = str(params["kind"])
        if self.kind not in ("pedestrian", "cyclist"):
            raise ConfigError(f"rush kind must be pedestrian or cyclist, got {self.kind!r}")
        self.id = new_id(ID_WORDS[self.kind])
        self.p = params
        a, b = (np.asarray(q, dtype=np.float64) for q in lane_points(net, str(params["crossing"]))[[0, -1]])
        ref = ego.reference
        (sa, da), (sb, db) = ref.project(*a), ref.project(*b)
        if da * db >= 0:
            raise ConfigError(f"crossing {params['crossing']!r} does not cross the ego's route")
        near, far = (a, b) if da < 0 else (b, a)  # near: the ego's right-hand kerb
        start_end, other_end = (near, far) if params["side"] == "near" else (far, near)
        across = (other_end - start_end) / np.linalg.norm(other_end - start_end)
        along = np.array([-across[1], across[0]])
        lateral = float(params["lateral_m"]) * along
        # it waits with its front `curb_offset_m` back from the kerb
        start = start_end - across * (float(params["curb_offset_m"]) + 0.5 * _SIZE[self.kind][0]) + lateral
        kerb_far = other_end + across * 1.0 + lateral
        # after crossing: walk on along the far kerb, away from the junction, for WALK_ON_M (then
        # stand: the arms are longer, and a person moved off the network crashes SUMO)
        junction = str(params["crossing"]).lstrip(":").split("_")[0]  # ":C_c3_0" -> node C
        centre = np.asarray(load_net(net).getNode(junction).getCoord(), dtype=np.float64)
        away = along if np.dot(along, kerb_far - centre) >= 0 else -along
        self.path = ReferenceLine(np.stack([start, kerb_far, kerb_far + WALK_ON_M * away]))
        # the conflict point: where the crossing line meets the ego's path
        s_c = sa + (sb - sa) * (0.0 - da) / (db - da)
        path_yaw = ref.pose_at(float(s_c))[2]
        self.s_conflict = float(s_c + np.dot(lateral, (math.cos(path_yaw), math.sin(path_yaw))))
        d_start = ref.project(*start)[1]
        half = 0.5 * ego.width_m + 0.5 * _SIZE[self.kind][1]
        self.reach_m = max(abs(d_start) - half, 0.0)
        self.t_reach = time_to_cover(
            self.reach_m, float(params["rush_accel_mps2"]), float(params["rush_speed_mps"])
        )
        judged = params.get("judged_speed_mps")
        #: how long before the ego it means to reach the ego's path [s]
        self.lead_s = self.t_reach + float(params["arrival_offset_s"])
        #: the ego front's distance to the conflict point at the onset [m] (None: time-to-arrival)
        self.onset_gap_m = None if judged is None else max(float(judged) * self.lead_s, 0.0)
        self.u = 0.0  # arc length along the path
        self.v = 0.0
        self.phase = "waiting"
        self.onset_time: float | None = None
        self._phase_t0 = 0.0
        self._spawn()

    def _spawn(self) -> None:
        sim = self.sim
        x, y, _ = self.path.pose_at(0.0)
        x1, y1, _ = self.path.pose_at(self.path.length_m - 1.0)
        try:
            # both kinds are SUMO persons (a cyclist with a bike-sized type): a vehicle placed on
            # the kerb would be mapped onto the road lane next to it and stop the cars there
            e0 = nearest_lane(sim.config.net, x, y, "pedestrian", normal_only=True).edge_id
            e1 = nearest_lane(sim.config.net, x1, y1, "pedestrian", normal_only=True).edge_id
            walk = sim.walking_route(e0, e1) or (e0, e1)
            vtype = "ped" if self.kind == "pedestrian" else "crossing_bike"
            add_controlled_person(sim, self.id, walk, vtype=vtype, kind=self.kind)
        except Exception as err:
            raise SimError(f"cannot add the scenario's {self.kind} {self.id!r}: {err}") from err
        self._push()

    def _push(self) -> None:
        x, y, yaw = self.path.pose_at(self.u)
        place_person(self.sim, self.id, x, y, yaw, _SIZE[self.kind][0], keep_route=2)

    def ego_gap(self) -> float:
        """The ego front's distance along its route to the conflict point [m] (< 0: passed)."""
        st = self.ego.state
        return self.s_conflict - (st.s + 0.5 * self.ego.length_m)

    def ego_time_to_arrival(self) -> float:
        """The ego front's time to reach the conflict point at its current speed [s] (inf: passed)."""
        gap = self.ego_gap()
        if gap < 0:
            return math.inf
        return gap / max(self.ego.state.v_s, 0.1)

    def onset_due(self) -> bool:
        """Whether the ego is close enough for the onset (by distance, or by time-to-arrival)."""
        if self.onset_gap_m is not None:
            return 0.0 <= self.ego_gap() <= self.onset_gap_m
        return self.ego_time_to_arrival() <= self.lead_s

    def _ego_cleared(self) -> bool:
        """Whether the ego's rear bumper is past the crossing (half its 4 m width plus 1 m)."""
        return self.ego.state.s - 0.5 * self.ego.length_m > self.s_conflict + 3.0

    def _target_speed(self, now: float) -> tuple[float, float]:
        """(target speed, acceleration limit) of the current phase."""
        p = self.p
        walk = _WALK_SPEED[self.kind]
        if self.phase == "waiting":
            return 0.0, 3.0
        if self.phase == "rush":
            return float(p["rush_speed_mps"]), float(p["rush_accel_mps2"])
        if self.phase == "nudge":
            if now - self._phase_t0 < float(p["nudge_s"]):
                return float(p["nudge_speed_mps"]), 2.0
            return 0.0, 3.0
        if self.u >= self.path.length_m - 1.0:
            return 0.0, 3.0  # the end of its path: it stands
        return walk, 1.5  # "walk": crossing normally, or walking on after the crossing

    def step(self) -> None:
        """Advance one SUMO step (call before ``sim.step()``)."""
        now, dt = self.sim.time_s, self.sim.dt
        if self.phase == "waiting" and self.onset_due():
            self.phase = "nudge" if self.mild else "rush"
            self.onset_time = now + dt  # takes effect in the coming step
            self._phase_t0 = now
        elif self.phase == "nudge" and self._ego_cleared():
            # the ego's rear is past the crossing: wait a moment, then cross as usual
            if now - self._phase_t0 > float(self.p["nudge_s"]) + 1.0:
                self.phase = "walk"
        elif self.phase == "rush" and self.u > np.linalg.norm(self.path.points[1] - self.path.points[0]):
            self.phase = "walk"
        target, accel = self._target_speed(now)
        dv = target - self.v
        self.v += max(min(dv, accel * dt), -3.0 * dt)
        self.u += self.v * dt
        self._push()

    def events(self) -> dict[str, Any]:
        """What happened (for the scenario's record)."""
        return {
            "onset_time": self.onset_time,
            "t_reach_s": self.t_reach,
            "s_conflict_m": self.s_conflict,
            "onset_gap_m": self.onset_gap_m,
        }


@dataclass
class _Frenet:
    s: float
    d: float
    v: float


class OvertakeActor:
    """A vehicle behind the ego on a two-lane road (see the module docstring).

    Args:
        sim, ego: the simulation and the ego.
        new_id: makes an id like the background traffic's (``new_id("veh")``).
        params: ``follow_gap_m`` (bumper gap behind the ego), ``onset_s_m`` (the ego's route
            position that triggers the onset), cut_in: ``pass_speed_gain_mps``, ``swing_out_s``,
            ``cut_gap_m``, ``cut_in_s``, ``after_speed_gain_mps``, ``oncoming_speed_mps``;
            mild: ``close_gap_m``, ``drift_m``, ``drift_s``, ``hold_s``.
        rng: draws of the oncoming car's driver.
        mild: the mild variant.
    """

    LANE_OFFSET_M = 3.2  # opposite lane centre, left of the ego's

    def __init__(
        self,
        sim: SumoSim,
        ego: Ego,
        params: dict[str, Any],
        rng: np.random.Generator,
        new_id: Callable[[str], str],
        *,
        mild: bool,
    ) -> None:
        self.sim, self.ego, self.p, self.mild, self.rng = sim, ego, params, mild, rng
        self.new_id = new_id
        self.id = new_id(ID_WORDS["vehicle"])
        self.length_m, self.width_m = 4.5, 1.8
        st = ego.state
        gap = float(params["follow_gap_m"])
        self.f = _Frenet(s=st.s - 0.5 * (ego.length_m + self.length_m) - gap, d=0.0, v=st.v_s)
        if self.f.s < 0.5 * self.length_m:
            raise ConfigError(f"the ego starts too early on its route for a follower {gap} m behind it")
        self.phase = "follow"
        self.onset_time: float | None = None
        self._t0 = 0.0
        self._released = False
        self._v_after = 0.0
        try:
            # the npc vtype's size (4.5 m x 1.8 m), subscribed when it departs
            add_controlled_vehicle(sim, self.id, ego.route, vtype="npc", kind="vehicle", subscribe=False)
        except Exception as err:
            raise SimError(f"cannot add the scenario's vehicle {self.id!r}: {err}") from err
        self._push()

    def _push(self) -> None:
        x, y, yaw = self.ego.reference.pose_at(self.f.s, self.f.d)
        # keepRoute=2: it leaves its lane for the opposite one
        place_vehicle(self.sim, self.id, x, y, yaw, self.length_m, keep_route=2, speed_mps=max(self.f.v, 0.0))

    def _gap_ahead_m(self) -> float:
        """Bumper gap from the ego's front to this vehicle's rear (negative: not yet ahead)."""
        return self.f.s - self.ego.state.s - 0.5 * (self.ego.length_m + self.length_m)

    def _spawn_oncoming(self) -> None:
        """An oncoming car timed to meet the overtaker about 1.5 s after its cut-in."""
        p, st = self.p, self.ego.state
        v_pass = st.v_s + float(p["pass_speed_gain_mps"])
        rel = float(p["pass_speed_gain_mps"])
        to_pass = -self._gap_ahead_m() + float(p["cut_gap_m"])
        t_cut = float(p["swing_out_s"]) + max(to_pass, 0.0) / max(rel, 0.5) + float(p["cut_in_s"])
        v_on = float(p["oncoming_speed_mps"])
        s_meet = self.f.s + v_pass * t_cut
        s_on = s_meet + v_on * (t_cut + 1.5)
        ref = self.ego.reference
        if not 5.0 < s_on < ref.length_m - 5.0:
            return  # the road ends first: traffic there is what it is
        x, y, _ = ref.pose_at(s_on, self.LANE_OFFSET_M)
        lane = nearest_lane(self.sim.config.net, x, y, "passenger", normal_only=True)
        try:
            spawn_vehicle(
                self.sim,
                self.new_id(ID_WORDS["vehicle"]),
                (lane.edge_id,),
                replace(DriverParamRanges().sample(self.rng), desired_speed_mps=v_on),
                depart_pos=float(lane.offset_m),
                depart_lane=int(lane.lane_id.rsplit("_", 1)[1]),
                depart_speed=v_on,
            )
        except SimError:
            return  # the spot is taken by background traffic: it provides the oncoming car

    def _follow_speed(self, gap_m: float) -> float:
        """Speed that holds a bumper gap ``gap_m`` behind the ego."""
        st = self.ego.state
        desired = st.s - 0.5 * (self.ego.length_m + self.length_m) - gap_m
        return st.v_s + 0.5 * (desired - self.f.s)

    def _phase_speed(self, now: float) -> float | None:
        """Advance the phase, set the lateral offset; the target speed (None: released)."""
        p, st, f, dt = self.p, self.ego.state, self.f, self.sim.dt
        t = now - self._t0
        if self.phase == "follow":
            if st.s >= float(p["onset_s_m"]):
                self.phase = "drift" if self.mild else "swing"
                self.onset_time, self._t0 = now + dt, now
                if not self.mild:
                    self._spawn_oncoming()
            return self._follow_speed(float(p["follow_gap_m"]))
        if self.phase == "swing":  # out into the opposite lane, speeding up
            f.d = self.LANE_OFFSET_M * _smooth(t / float(p["swing_out_s"]))
            if t >= float(p["swing_out_s"]) and self._gap_ahead_m() >= float(p["cut_gap_m"]):
                self.phase, self._t0 = "cut", now
                self._v_after = max(st.v_s + float(p["after_speed_gain_mps"]), 0.0)
            return st.v_s + float(p["pass_speed_gain_mps"])
        if self.phase == "cut":  # sharply back in front of the ego
            f.d = self.LANE_OFFSET_M * (1.0 - _smooth(t / float(p["cut_in_s"])))
            if t >= float(p["cut_in_s"]) + 3.0:
                self._release()
                return None
            return self._v_after  # relative to the ego's speed when the cut-in began
        if self.phase == "drift":  # mild: close up, drift towards the centre line, drop back
            drift_s, hold_s = float(p["drift_s"]), float(p["hold_s"])
            if t < drift_s + hold_s:
                f.d = float(p["drift_m"]) * _smooth(t / drift_s)
                return self._follow_speed(float(p["close_gap_m"]))
            f.d = float(p["drift_m"]) * (1.0 - _smooth((t - drift_s - hold_s) / drift_s))
            if t > 2 * drift_s + hold_s:
                self.phase = "follow_after"
        f.d = 0.0 if self.phase == "follow_after" else f.d
        return self._follow_speed(float(p["follow_gap_m"]))

    def step(self) -> None:
        """Advance one SUMO step (call before ``sim.step()``)."""
        if self._released:
            return
        target_v = self._phase_speed(self.sim.time_s)
        if target_v is None:
            return
        f, dt = self.f, self.sim.dt
        brake = 6.0 if self.phase == "cut" else 4.0  # the emergency cut-in brakes hard
        f.v = max(f.v + max(min(target_v - f.v, 3.0 * dt), -brake * dt), 0.0)
        f.s += f.v * dt
        self._push()

    def _release(self) -> None:
        """Hand the vehicle to SUMO's car-following and lane-change models on its lane."""
        x, y, yaw = self.ego.reference.pose_at(self.f.s, 0.0)
        release_vehicle(self.sim, self.id, x, y, yaw, self.length_m)
        self._released = True

    def events(self) -> dict[str, Any]:
        return {"onset_time": self.onset_time, "phase": self.phase}


class DebrisActor:
    """Debris that falls onto the ego's lane ``appear_ahead_m`` ahead of it (e.g. off a truck).

    It appears only then, and never beyond the ego's leader (it lands between the two when the
    leader is more than 8 m ahead, else later): SUMO's cars cannot drive around it on a single
    lane, and a car stopped at it ahead of the ego would leave nothing for the driver to do.

    Args:
        sim, ego: the simulation and the ego.
        params: ``debris_s_m`` (route arc length of the debris) and ``appear_ahead_m``.
    """

    def __init__(self, sim: SumoSim, ego: Ego, params: dict[str, Any], new_id: Callable[[str], str]) -> None:
        self.sim, self.ego = sim, ego
        self.s_m = float(params["debris_s_m"])
        self.appear_ahead_m = float(params["appear_ahead_m"])
        self.id = new_id(ID_WORDS["debris"])
        self.placed = False
        self.onset_time: float | None = None  # not a reason: debris is no policy failure

    def step(self) -> None:
        if self.placed:
            if vehicle_present(self.sim, self.id):
                pin_debris(self.sim, self.ego, self.s_m, self.id)
            return
        front = self.ego.state.s + 0.5 * self.ego.length_m
        if front < self.s_m - self.appear_ahead_m:
            return
        lead = self._leader_s(front)
        if lead is not None and lead < self.s_m + 10.0:
            if lead - front > 8.0:
                self.s_m = front + 0.5 * (lead - front)  # between the ego and its leader
            else:
                # a car between the ego and the spot would stop there instead of the ego: try
                # further on
                self.s_m += 20.0
                if self.s_m > self.ego.reference.length_m - 30.0:
                    self.placed = True  # the road ends first: no debris this time
                return
        try:
            place_debris(self.sim, self.ego, self.s_m, self.id)
        except ConfigError:  # the spot is inside a junction: a little further on
            self.s_m += 5.0
            if self.s_m > self.ego.reference.length_m - 30.0:
                self.placed = True
            return
        self.placed = True

    def _leader_s(self, front: float) -> float | None:
        """Route arc length of the nearest vehicle ahead of the ego on its lane (None: none)."""
        snap = self.sim.snapshot()
        ref = self.ego.reference
        best = None
        for j in range(len(snap)):
            if snap.kinds[j] not in ("vehicle", "cyclist"):
                continue
            s, d = ref.project(float(snap.x[j]), float(snap.y[j]))
            rear = s - 0.5 * float(snap.length[j])
            if rear > front and abs(d) < 1.6 and (best is None or rear < best):
                best = rear
        return best


def place_debris(sim: SumoSim, ego: Ego, s_m: float, obj_id: str) -> str:
    """Static debris ``obj_id`` on the ego's lane at route arc length ``s_m``; returns its id.

    It is put there with ``moveToXY`` (SUMO would delay a plain insertion next to moving cars)
    and must be pinned with :func:`pin_debris` before every step.
    """
    x, y, _ = ego.reference.pose_at(s_m, 0.0)
    lane = nearest_lane(sim.config.net, x, y, "passenger", normal_only=True)
    if lane.edge_id not in ego.route:
        raise ConfigError(f"debris at s = {s_m} m is not on a normal lane of the ego's route")
    try:
        add_controlled_vehicle(sim, obj_id, (lane.edge_id,), vtype="debris", kind="static")
    except SimError as err:
        raise SimError(f"cannot place debris {obj_id!r} at s = {s_m} m: {err}") from err
    pin_debris(sim, ego, s_m, obj_id)
    return obj_id


def pin_debris(sim: SumoSim, ego: Ego, s_m: float, obj_id: str) -> None:
    """Hold the debris in place (at rest) for the coming step."""
    x, y, yaw = ego.reference.pose_at(s_m, 0.0)
    # the "debris" vtype is 0.8 m long
    place_vehicle(sim, obj_id, x, y, yaw, 0.8, keep_route=2, speed_mps=0.0)
