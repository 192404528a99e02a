"""Recording cases from a running simulation.

:class:`TrackRecorder` turns per-step snapshots into a :class:`~drarl_sumo.cases.Case`;
:func:`record_random_traffic` is ``drarl record``: random SUMO traffic, a simple lane-following
ego (IDM on its SUMO leader, lateral P-control back to the centre line), disengagement at the
end of the recording.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np

from drarl_sumo.cases import Case, EgoTrack, ObjectTracks
from drarl_sumo.errors import ConfigError, SimError
from drarl_sumo.nets import get_net
from drarl_sumo.sim.ego import Ego, EgoState, idm_accel
from drarl_sumo.sim.netbuild import get_layout
from drarl_sumo.sim.netgeom import route_reference_line
from drarl_sumo.sim.session import SimConfig, Snapshot, SumoSim
from drarl_sumo.sim.traffic import RandomTraffic, TrafficConfig


def created_at_now() -> str:
    """ISO-8601 UTC creation stamp; honours ``SOURCE_DATE_EPOCH`` for reproducible files."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    stamp = datetime.fromtimestamp(int(epoch), tz=UTC) if epoch else datetime.now(UTC)
    return stamp.isoformat(timespec="seconds")


@dataclass
class TrackRecorder:
    """Accumulates ego and object states frame by frame."""

    t: list[float] = field(default_factory=list)
    ego_rows: list[tuple[float, float, float, float, float]] = field(default_factory=list)
    _rows: dict[str, dict[int, tuple[float, float, float, float, float]]] = field(default_factory=dict)
    _kind: dict[str, str] = field(default_factory=dict)
    _size: dict[str, tuple[float, float]] = field(default_factory=dict)

    def add(self, time_s: float, ego: tuple[float, float, float, float, float], snap: Snapshot) -> None:
        """Record one frame: ego ``(x, y, yaw, vx, vy)`` and every object of the snapshot."""
        k = len(self.t)
        self.t.append(float(time_s))
        self.ego_rows.append(ego)
        for j, oid in enumerate(snap.ids):
            if oid not in self._rows:
                self._rows[oid] = {}
                self._kind[oid] = snap.kinds[j]
                self._size[oid] = (float(snap.length[j]), float(snap.width[j]))
            self._rows[oid][k] = (snap.x[j], snap.y[j], snap.yaw[j], snap.vx[j], snap.vy[j])

    def __len__(self) -> int:
        return len(self.t)

    def objects(self) -> ObjectTracks:
        """Object tracks ``(N, T)`` in order of first appearance."""
        T = len(self.t)
        ids = list(self._rows)
        arr = np.full((5, len(ids), T), np.nan)
        valid = np.zeros((len(ids), T), dtype=bool)
        for i, oid in enumerate(ids):
            for k, row in self._rows[oid].items():
                arr[:, i, k] = row
                valid[i, k] = True
        return ObjectTracks(
            ids=tuple(ids),
            kinds=tuple(self._kind[o] for o in ids),
            x=arr[0],
            y=arr[1],
            yaw=arr[2],
            vx=arr[3],
            vy=arr[4],
            length_m=np.array([self._size[o][0] for o in ids], dtype=np.float64),
            width_m=np.array([self._size[o][1] for o in ids], dtype=np.float64),
            valid=valid,
        )

    def to_case(
        self,
        *,
        case_id: str,
        vehicle_id: str,
        net: str,
        dt: float,
        ego_route: tuple[str, ...],
        disengagement_time: float,
        source: str,
        ego_size_m: tuple[float, float],
        created_at: str | None = None,
    ) -> Case:
        """Build (and validate) the case."""
        e = np.asarray(self.ego_rows, dtype=np.float64).reshape(-1, 5)
        case = Case(
            case_id=case_id,
            vehicle_id=vehicle_id,
            net=net,
            net_sha256=get_net(net).sha256,
            dt=dt,
            t=np.asarray(self.t, dtype=np.float64),
            ego_route=tuple(ego_route),
            disengagement_time=float(disengagement_time),
            source=source,
            created_at=created_at or created_at_now(),
            ego=EgoTrack(
                x=e[:, 0],
                y=e[:, 1],
                yaw=e[:, 2],
                vx=e[:, 3],
                vy=e[:, 4],
                length_m=ego_size_m[0],
                width_m=ego_size_m[1],
            ),
            objects=self.objects(),
        )
        return case.validate()


@dataclass(frozen=True)
class RecordConfig:
    """``drarl record``.

    Attributes:
        net: shipped network.
        seconds: length of the recording [s].
        seed: seed of SUMO and of every random draw.
        ego_route: named ego route of the net (None: the first one).
        warmup_s: traffic-only time before the ego enters and recording starts [s].
        ego_desired_speed_mps: the lane-following ego's IDM desired speed [m/s].
        traffic: background traffic.
    """

    net: str
    seconds: float = 20.0
    seed: int = 0
    ego_route: str | None = None
    warmup_s: float = 30.0
    ego_desired_speed_mps: float = 10.0
    traffic: TrafficConfig = field(default_factory=TrafficConfig)

    def __post_init__(self) -> None:
        if not 0.5 <= self.seconds <= 3600:
            raise ConfigError(f"seconds must be in [0.5, 3600], got {self.seconds!r}")
        if self.warmup_s < 0:
            raise ConfigError(f"warmup_s must be >= 0, got {self.warmup_s!r}")


def record_random_traffic(cfg: RecordConfig, progress: Callable[[int, int], None] | None = None) -> Case:
    """Record a case of random traffic around a lane-following ego (``drarl record``).

    The recording stops early when the ego reaches the end of its route. The disengagement is at
    the last frame.
    """
    layout = get_layout(cfg.net)
    route_name = cfg.ego_route or next(iter(layout.ego_routes))
    route = layout.ego_route(route_name)
    rng = np.random.default_rng(cfg.seed)
    sim_cfg = SimConfig(net=cfg.net, seed=cfg.seed)
    rec = TrackRecorder()
    with SumoSim(sim_cfg) as sim:
        traffic = RandomTraffic(sim, cfg.traffic, rng)
        dt = sim.dt
        for _ in range(round(cfg.warmup_s / dt)):
            traffic.step()
            sim.step()
        reference = route_reference_line(cfg.net, route)
        start = EgoState(s=5.0, d=0.0, v_s=cfg.ego_desired_speed_mps * 0.5, v_d=0.0)
        ego = Ego(sim, route, reference, start=start)
        # never spawn the ego on top of a background car: the start must be clear by a safe gap
        if not traffic.clear_start(route[0], start.s + ego.length_m + 10.0):
            raise SimError(f"the start of ego route {route_name!r} on {cfg.net} never became clear")
        ego.spawn()
        n_frames = round(cfg.seconds / dt)
        for k in range(n_frames):
            traffic.step()
            sim.step()
            x, y, yaw = ego.pose()
            vx, vy = ego.velocity()
            rec.add(sim.time_s, (x, y, yaw, vx, vy), sim.snapshot())
            if progress is not None:
                progress(k + 1, n_frames)
            if ego.state.s >= reference.length_m - ego.length_m:
                break
            lead = ego.leader(80.0)
            lead_speed = sim.ts.vehicle.getSpeed(lead[0]) if lead else 0.0
            a_lon = idm_accel(
                ego.state.v_s,
                cfg.ego_desired_speed_mps,
                lead[1] if lead else None,
                lead_speed,
                max_accel_mps2=1.5,
                comfort_decel_mps2=2.5,
            )
            a_lat = -1.0 * ego.state.d - 1.5 * ego.state.v_d
            ego.apply(a_lon, a_lat)
    return rec.to_case(
        case_id=f"rec-{cfg.net}-{route_name}-s{cfg.seed}",
        vehicle_id="sim-recorder",
        net=cfg.net,
        dt=dt,
        ego_route=route,
        disengagement_time=rec.t[-1],
        source="record",
        ego_size_m=(ego.length_m, ego.width_m),
    )
