"""The SUMO session: one simulation, its start command, subscriptions and per-step snapshots.

libsumo is a process-wide singleton: a second ``libsumo.start`` silently replaces the running
simulation. :class:`SumoSim` therefore refuses to open a second libsumo session in the same
process (use one process per environment: TorchRL ``ParallelEnv``). The ``traci`` backend
(socket to a ``sumo`` subprocess) has the same API and is used by the replay benchmark.

Everything is read through subscriptions: one ``getAllSubscriptionResults()`` per domain and
step, turned into a :class:`Snapshot` of numpy arrays in the project's conventions (box centre,
yaw CCW from +x; see :mod:`drarl_sumo.sim.geometry`).
"""

from __future__ import annotations

import contextlib
import importlib
import os
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from types import ModuleType
from typing import Any, Literal

import numpy as np

from drarl_sumo.errors import ConfigError, SimError
from drarl_sumo.nets import NetInfo, get_net
from drarl_sumo.sim.geometry import FloatArray, pose_from_sumo, yaw_from_sumo_angle
from drarl_sumo.sim.tools import sumo_tool

#: Shipped vehicle and person types, loaded into every simulation.
VTYPES_FILE = Path(__file__).with_name("vtypes.add.xml")

#: Id of the ego vehicle inside SUMO.
EGO_ID = "ego"

_ACTIVE_LIBSUMO: SumoSim | None = None

Backend = Literal["libsumo", "traci"]


@dataclass(frozen=True)
class SimConfig:
    """How to start SUMO.

    Attributes:
        net: name of a shipped network (``sumo_nets/<net>``).
        seed: SUMO's random seed.
        step_length_s: simulation step [s]; the project's native ``dt``.
        backend: ``"libsumo"`` (in-process, fast; one per process) or ``"traci"`` (subprocess).
        collision_action: SUMO ``--collision.action``; ``warn`` keeps both parties in the
            simulation so the environment decides what a collision means.
        check_junction_collisions: detect collisions inside junctions (needed for pedestrians).
        collision_mingap_factor: 0 = only real overlaps count as collisions.
        time_to_teleport_s: SUMO's jam teleport; negative disables it (objects never jump).
        pedestrian_model: SUMO ``--pedestrian.model``.
        additional_files: extra SUMO additional files (the net's own ones are always loaded).
        extra_args: further SUMO options as argv tokens.
    """

    net: str
    seed: int = 0
    step_length_s: float = 0.1
    backend: Backend = "libsumo"
    collision_action: str = "warn"
    check_junction_collisions: bool = True
    collision_mingap_factor: float = 0.0
    time_to_teleport_s: float = -1.0
    pedestrian_model: str = "striping"
    additional_files: tuple[str, ...] = ()
    extra_args: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.backend not in ("libsumo", "traci"):
            raise ConfigError(f"backend must be 'libsumo' or 'traci', got {self.backend!r}")
        if not 0.0 < self.step_length_s <= 1.0:
            raise ConfigError(f"step_length_s must be in (0, 1], got {self.step_length_s!r}")
        if self.collision_action not in ("none", "warn", "teleport", "remove"):
            raise ConfigError(
                f"collision_action must be none|warn|teleport|remove, got {self.collision_action!r}"
            )

    @property
    def net_info(self) -> NetInfo:
        """The shipped network (raises ConfigError when unknown)."""
        return get_net(self.net)

    def argv(self) -> list[str]:
        """The SUMO start command as argv tokens (binary first)."""
        info = self.net_info
        additional = [str(VTYPES_FILE), *(str(p) for p in info.additional_files), *self.additional_files]
        return [
            sumo_binary(),
            "--net-file",
            str(info.net_file),
            "--additional-files",
            ",".join(additional),
            "--step-length",
            repr(float(self.step_length_s)),
            "--seed",
            str(int(self.seed)),
            "--collision.action",
            self.collision_action,
            "--collision.check-junctions",
            str(self.check_junction_collisions).lower(),
            "--collision.mingap-factor",
            repr(float(self.collision_mingap_factor)),
            "--time-to-teleport",
            repr(float(self.time_to_teleport_s)),
            "--pedestrian.model",
            self.pedestrian_model,
            "--no-step-log",
            "true",
            "--no-warnings",
            "true",
            "--duration-log.disable",
            "true",
            *self.extra_args,
        ]


def sumo_binary() -> str:
    """Path of the ``sumo`` binary (see :func:`drarl_sumo.sim.tools.sumo_tool`)."""
    return str(sumo_tool("sumo")[0])


@dataclass(frozen=True)
class Snapshot:
    """Every object in the simulation at one time (ego excluded), in project conventions.

    Attributes:
        time_s: simulation time of the snapshot [s].
        ids: object ids ``(N,)``.
        kinds: object kinds ``(N,)`` (``vehicle|pedestrian|cyclist|static``).
        x, y: box centres ``(N,)`` [m].
        yaw: heading ``(N,)`` [rad].
        vx, vy: world-frame velocity ``(N,)`` [m/s].
        speed: ``(N,)`` [m/s].
        length, width: box size ``(N,)`` [m].
    """

    time_s: float
    ids: tuple[str, ...]
    kinds: tuple[str, ...]
    x: FloatArray
    y: FloatArray
    yaw: FloatArray
    vx: FloatArray
    vy: FloatArray
    speed: FloatArray
    length: FloatArray
    width: FloatArray

    def index(self) -> dict[str, int]:
        """Map object id -> row."""
        return {oid: i for i, oid in enumerate(self.ids)}

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True)
class EgoPose:
    """The ego as SUMO sees it (box centre, yaw, speed, lane)."""

    x: float
    y: float
    yaw: float
    speed: float
    lane_id: str
    road_id: str
    lane_position: float


@dataclass(frozen=True)
class Collision:
    """One collision reported by SUMO in the last step."""

    collider: str
    victim: str
    type: str
    lane: str


def _constants(module: ModuleType) -> Any:
    return module.constants if hasattr(module, "constants") else module


class SumoSim:
    """A context-managed SUMO simulation.

    Example::

        with SumoSim(SimConfig(net="intersection", seed=3)) as sim:
            sim.step()
            snap = sim.snapshot()

    Raises:
        SimError: on entering while another libsumo simulation is open in this process.
    """

    def __init__(self, config: SimConfig) -> None:
        self.config = config
        self.net_info = config.net_info
        self._ts: Any = None
        self._c: Any = None
        self._kinds: dict[str, str] = {}  # kinds declared by register()
        self._static: dict[str, tuple[str, float, float]] = {}  # id -> (kind, length, width)
        self._snapshot: Snapshot | None = None
        self._time_s = 0.0
        self._ego_present = False
        self._route_ids: dict[tuple[str, ...], str] = {}
        self._veh_vars: list[int] = []
        self._per_vars: list[int] = []

    # ----------------------------------------------------------------- lifecycle
    def __enter__(self) -> SumoSim:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        """Start SUMO with :meth:`SimConfig.argv`."""
        global _ACTIVE_LIBSUMO  # noqa: PLW0603 - libsumo itself is a process-wide singleton
        if self._ts is not None:
            raise SimError("this SumoSim is already running")
        if self.config.backend == "libsumo":
            if _ACTIVE_LIBSUMO is not None:
                raise SimError(
                    "a libsumo simulation is already open in this process (pid "
                    f"{os.getpid()}); libsumo runs one simulation per process: close it first "
                    "or run the second one in a subprocess (ParallelEnv)"
                )
            module = importlib.import_module("libsumo")
        else:
            module = importlib.import_module("traci")
        argv = self.config.argv()
        try:
            # traci prints connection retries on stdout: keep stdout clean for --json output
            with contextlib.redirect_stdout(sys.stderr):
                module.start(argv)
        except Exception as err:  # SUMO's own exception types differ per backend
            raise SimError(f"SUMO failed to start with {' '.join(argv)}: {err}") from err
        if self.config.backend == "libsumo":
            _ACTIVE_LIBSUMO = self
        self._ts = module
        c = self._c = _constants(module)
        # only what changes every step is subscribed; kind and size are read once per object
        # (see _static_of): fewer variables make every step's subscription results cheaper
        self._veh_vars = [c.VAR_POSITION, c.VAR_ANGLE, c.VAR_SPEED]
        self._per_vars = [c.VAR_POSITION, c.VAR_ANGLE, c.VAR_SPEED]
        self._fresh_state()

    def _fresh_state(self) -> None:
        """Forget everything about the previous run (after start or reload)."""
        c = self._c
        self._kinds = {}
        self._static = {}
        self._route_ids = {}
        self._time_s = float(self._ts.simulation.getTime())
        self._ts.simulation.subscribe(
            [
                c.VAR_DEPARTED_VEHICLES_IDS,
                c.VAR_DEPARTED_PERSONS_IDS,
                c.VAR_ARRIVED_VEHICLES_IDS,
                c.VAR_ARRIVED_PERSONS_IDS,
            ]
        )
        self._snapshot = None
        self._arrived: frozenset[str] = frozenset()

    def reload(self, seed: int | None = None) -> None:
        """Restart the simulation from time 0 in the same process (cheap: no new SUMO).

        Args:
            seed: new SUMO seed (default: the configured one).
        """
        if seed is not None:
            self.config = replace(self.config, seed=int(seed))
        argv = self.config.argv()
        try:
            self.ts.load(argv[1:])
        except Exception as err:
            raise SimError(f"SUMO failed to reload with {' '.join(argv)}: {err}") from err
        self._fresh_state()

    def close(self) -> None:
        """Close SUMO (idempotent)."""
        global _ACTIVE_LIBSUMO  # noqa: PLW0603
        if self._ts is None:
            return
        try:
            self._ts.close()
        finally:
            if _ACTIVE_LIBSUMO is self:
                _ACTIVE_LIBSUMO = None
            self._ts = None

    @property
    def ts(self) -> Any:
        """The backend module (libsumo or traci); only for code inside ``drarl_sumo.sim``."""
        if self._ts is None:
            raise SimError("the simulation is not running (use `with SumoSim(...) as sim:`)")
        return self._ts

    @property
    def constants(self) -> Any:
        """TraCI constants of the backend."""
        self.ts  # noqa: B018 - raises when closed
        return self._c

    # ------------------------------------------------------------------- stepping
    @property
    def time_s(self) -> float:
        """Current simulation time [s]."""
        self.ts  # noqa: B018 - raises when closed
        return self._time_s

    @property
    def dt(self) -> float:
        """Step length [s]."""
        return self.config.step_length_s

    def step(self) -> None:
        """Advance one step and subscribe the objects that departed in it."""
        ts = self.ts
        ts.simulationStep()
        self._time_s = float(ts.simulation.getTime())
        self._snapshot = None
        res = ts.simulation.getSubscriptionResults()
        c = self._c
        for vid in res.get(c.VAR_DEPARTED_VEHICLES_IDS, ()):
            ts.vehicle.subscribe(vid, self._veh_vars)
        for pid in res.get(c.VAR_DEPARTED_PERSONS_IDS, ()):
            ts.person.subscribe(pid, self._per_vars)
        self._arrived = frozenset(res.get(c.VAR_ARRIVED_VEHICLES_IDS, ())) | frozenset(
            res.get(c.VAR_ARRIVED_PERSONS_IDS, ())
        )

    def arrived_ids(self) -> frozenset[str]:
        """Vehicles and persons that left the simulation (reached their route's end) in the last step."""
        return self._arrived

    def register(self, obj_id: str, kind: str) -> None:
        """Declare the kind of an object the project spawns (SUMO does not know kinds)."""
        self._kinds[obj_id] = kind
        self._static.pop(obj_id, None)

    def subscribe(self, obj_id: str, *, person: bool = False) -> None:
        """Subscribe an object the snapshot would otherwise miss.

        Objects that depart on their own are subscribed when they depart; a person or vehicle
        placed with ``moveToXY`` before it departed never shows up among the departed.
        """
        domain = self.ts.person if person else self.ts.vehicle
        domain.subscribe(obj_id, self._per_vars if person else self._veh_vars)

    def remove(self, obj_id: str, *, person: bool = False) -> None:
        """Take a vehicle (or person) out of the simulation.

        Unsubscribes first: libsumo raises "not known" in the next step for a removed object
        whose subscription is still active.
        """
        domain = self.ts.person if person else self.ts.vehicle
        try:
            domain.unsubscribe(obj_id)
            domain.remove(obj_id)
        except Exception as err:
            raise SimError(f"cannot remove {obj_id!r}: {err}") from err

    def kind_of(self, obj_id: str, vclass: str = "passenger") -> str:
        """Kind of an object: the registered one, else inferred from its SUMO vehicle class."""
        kind = self._kinds.get(obj_id)
        if kind is not None:
            return kind
        return "cyclist" if vclass == "bicycle" else "vehicle"

    def _static_of(self, obj_id: str, person: bool) -> tuple[str, float, float]:
        """``(kind, length, width)`` of an object, read from SUMO on first sight and cached."""
        ts = self.ts
        if person:
            kind = self._kinds.get(obj_id, "pedestrian")
            st = (kind, float(ts.person.getLength(obj_id)), float(ts.person.getWidth(obj_id)))
        else:
            kind = self.kind_of(obj_id, ts.vehicle.getVehicleClass(obj_id))
            st = (kind, float(ts.vehicle.getLength(obj_id)), float(ts.vehicle.getWidth(obj_id)))
        self._static[obj_id] = st
        return st

    def snapshot(self) -> Snapshot:
        """All objects after the last step (cached until the next step)."""
        if self._snapshot is not None:
            return self._snapshot
        c = self._c
        pos_key, angle_key, speed_key = c.VAR_POSITION, c.VAR_ANGLE, c.VAR_SPEED
        static = self._static
        ids: list[str] = []
        kinds: list[str] = []
        rows: list[tuple[float, float, float, float, float, float]] = []
        for person, results in (
            (False, self.ts.vehicle.getAllSubscriptionResults()),
            (True, self.ts.person.getAllSubscriptionResults()),
        ):
            for oid, r in results.items():
                pos = r.get(pos_key)
                # no position: a type entry; x < -1e9: not yet inserted / walking
                if pos is None or pos[0] < -1e9 or oid == EGO_ID:
                    continue
                kind, length, width = static.get(oid) or self._static_of(oid, person)
                ids.append(oid)
                kinds.append(kind)
                rows.append((pos[0], pos[1], r[angle_key], r[speed_key], length, width))
        arr = np.asarray(rows, dtype=np.float64).reshape(-1, 6)
        yaw = yaw_from_sumo_angle(arr[:, 2])
        cos, sin = np.cos(yaw), np.sin(yaw)
        half = 0.5 * arr[:, 4]
        speed = arr[:, 3]
        self._snapshot = Snapshot(
            time_s=self._time_s,
            ids=tuple(ids),
            kinds=tuple(kinds),
            x=arr[:, 0] - half * cos,  # SUMO's position is the front bumper: box centre
            y=arr[:, 1] - half * sin,
            yaw=yaw,
            vx=speed * cos,
            vy=speed * sin,
            speed=speed,
            length=arr[:, 4],
            width=arr[:, 5],
        )
        return self._snapshot

    def poses_of(self, objects: list[tuple[str, bool]]) -> tuple[FloatArray, FloatArray, FloatArray] | None:
        """Box centres and yaws of a few objects, read one by one: ``(x, y, yaw)`` arrays.

        Args:
            objects: ``(id, is_person)`` pairs.

        Returns:
            The arrays, or None when one of the objects is no longer in the simulation.
        """
        ts = self.ts
        rows = []
        try:
            for oid, person in objects:
                dom = ts.person if person else ts.vehicle
                xf, yf = dom.getPosition(oid)
                rows.append((xf, yf, dom.getAngle(oid), dom.getLength(oid)))
        except Exception:
            return None
        arr = np.asarray(rows, dtype=np.float64).reshape(-1, 4)
        if (arr[:, 0] < -1e9).any():
            return None
        return pose_from_sumo(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3])

    def ego_pose(self) -> EgoPose | None:
        """The ego vehicle as SUMO has it, or None when it is not in the simulation."""
        ts = self.ts
        if EGO_ID not in ts.vehicle.getIDList():
            return None
        xf, yf = ts.vehicle.getPosition(EGO_ID)
        length = ts.vehicle.getLength(EGO_ID)
        x, y, yaw = pose_from_sumo(xf, yf, ts.vehicle.getAngle(EGO_ID), length)
        return EgoPose(
            x=float(x),
            y=float(y),
            yaw=float(yaw),
            speed=ts.vehicle.getSpeed(EGO_ID),
            lane_id=ts.vehicle.getLaneID(EGO_ID),
            road_id=ts.vehicle.getRoadID(EGO_ID),
            lane_position=ts.vehicle.getLanePosition(EGO_ID),
        )

    def collisions(self) -> list[Collision]:
        """Collisions SUMO detected in the last step."""
        return [
            Collision(collider=k.collider, victim=k.victim, type=k.type, lane=k.lane)
            for k in self.ts.simulation.getCollisions()
        ]

    def teleported_ids(self) -> tuple[str, ...]:
        """Vehicles SUMO started to teleport in the last step (should stay empty)."""
        return tuple(self.ts.simulation.getStartingTeleportIDList())

    # --------------------------------------------------------------------- routes
    def route_id(self, edges: tuple[str, ...] | list[str]) -> str:
        """Id of a SUMO route over ``edges`` (declared once, then reused)."""
        key = tuple(edges)
        if not key:
            raise SimError("a route needs at least one edge")
        rid = self._route_ids.get(key)
        if rid is None:
            rid = f"r{len(self._route_ids)}"
            try:
                self.ts.route.add(rid, list(key))
            except Exception as err:
                raise SimError(f"cannot add route {list(key)}: {err}") from err
            self._route_ids[key] = rid
        return rid

    def find_route(self, from_edge: str, to_edge: str, vclass: str = "passenger") -> tuple[str, ...]:
        """Shortest route between two edges for a vehicle class; ``()`` when unreachable."""
        try:
            stage = self.ts.simulation.findRoute(from_edge, to_edge, vType=_VTYPE_OF_CLASS.get(vclass, ""))
        except Exception:
            return ()
        return tuple(stage.edges)

    def walking_route(self, from_edge: str, to_edge: str, depart_pos: float = 0.0) -> tuple[str, ...]:
        """Walking edges between two pedestrian-accessible edges; ``()`` when unreachable."""
        try:
            stages = self.ts.simulation.findIntermodalRoute(
                from_edge, to_edge, modes="", pType="ped", departPos=float(depart_pos)
            )
        except Exception:
            return ()
        edges: list[str] = []
        for st in stages:
            edges.extend(e for e in st.edges if not edges or e != edges[-1])
        return tuple(edges)

    def convert_road(self, x: float, y: float, vclass: str = "passenger") -> tuple[str, float, int]:
        """Nearest ``(edge_id, lane_position, lane_index)`` for a position and vehicle class."""
        edge, pos, lane = self.ts.simulation.convertRoad(float(x), float(y), False, vclass)
        return str(edge), float(pos), int(lane)

    def edge_length(self, edge_id: str) -> float:
        """Length of an edge's first lane [m]."""
        return float(self.ts.lane.getLength(f"{edge_id}_0"))


#: vType used when asking SUMO for routes of a vehicle class (see vtypes.add.xml).
_VTYPE_OF_CLASS = {"passenger": "npc", "bicycle": "bike"}
