"""Build the shipped SUMO networks with netconvert and read their layout files.

Every net in ``sumo_nets/<name>/`` (see :mod:`drarl_sumo.nets`) is rebuilt from its plain-XML
sources by ``netconvert -c <name>.netccfg``; the ``.netccfg`` holds all options, so a rebuild
with the same SUMO version gives the same net (compared without netconvert's "generated on"
header, see :func:`nets_equal`).

Each net also has a ``net.toml`` that says how the scenarios use it::

    description = "..."
    crossings = [":C_c0", ...]            # optional: pedestrian crossing edge ids
    [ego_routes]                          # route name -> edge ids, in driving order
    straight = ["W2C", "C2E"]
    [spawn]
    vehicle_sources = ["W2C", ...]        # fringe edges where traffic enters
    vehicle_sinks = ["C2W", ...]          # fringe edges where traffic leaves
    pedestrian_edges = ["W2C", ...]       # edges with a sidewalk, for random walks
    parking_areas = ["pa_AB_0", ...]      # optional: parkingArea ids of the net's .add.xml

:func:`get_layout` turns it into a :class:`NetLayout`; :func:`check_layout` checks it against
the built net (routes connected for cars, sidewalks present, parking areas defined).
"""

from __future__ import annotations

import itertools
import logging
import os
import subprocess
import tempfile
import tomllib
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from types import MappingProxyType
from typing import Any

import sumolib

from drarl_sumo.errors import ConfigError, SimError
from drarl_sumo.nets import NETS_DIR, SYNTH_PREFIX, NetInfo, get_net, known_nets, normalized_net_bytes
from drarl_sumo.sim.tools import sumo_tool

__all__ = [
    "LAYOUT_FILE",
    "NetLayout",
    "build_net",
    "build_nets",
    "check_layout",
    "get_layout",
    "load_net_toml",
    "nets_equal",
]

log = logging.getLogger(__name__)

#: Name of the layout file in every net folder.
LAYOUT_FILE = "net.toml"

#: netconvert needs far less on these nets; the limit only stops a hung process.
_NETCONVERT_TIMEOUT_S = 300.0
_STDERR_TAIL_CHARS = 2000

_TOP_KEYS = frozenset({"description", "crossings", "ego_routes", "spawn"})
_SPAWN_KEYS = frozenset({"vehicle_sources", "vehicle_sinks", "pedestrian_edges", "parking_areas"})
_REQUIRED_SPAWN_KEYS = ("vehicle_sources", "vehicle_sinks", "pedestrian_edges")
_CAR = "passenger"  # the vehicle class routes and sources must carry


# ---------------------------------------------------------------------------------------------
# building


def _net_info(name: str) -> NetInfo:
    """The folder of a shipped net, which need not be built yet (unlike ``nets.get_net``)."""
    names = known_nets()
    if name not in names:
        raise ConfigError(f"unknown net {name!r}; known nets: {', '.join(names) or '(none)'}")
    return NetInfo(name=name, folder=NETS_DIR / name)


def build_net(name: str, out_dir: Path | None = None) -> Path:
    """Build one shipped net from its plain-XML sources with ``netconvert -c <name>.netccfg``.

    The net is written to a temporary file first and renamed into place only when netconvert
    succeeds, so a failed build never damages an existing ``.net.xml``.

    Args:
        name: net name (folder under ``sumo_nets/``).
        out_dir: folder for ``<name>.net.xml``; ``None`` rebuilds the checked-in net in place.

    Returns:
        The path of the written ``<name>.net.xml``.

    Raises:
        ConfigError: ``name`` is not a shipped net.
        SimError: netconvert is missing, fails or times out (the message ends with the tail
            of its stderr).
    """
    return build_net_at(_net_info(name), out_dir)


def build_net_at(info: NetInfo, out_dir: Path | None = None) -> Path:
    """:func:`build_net` of a net folder that need not be shipped (a synthesised one)."""
    name = info.name
    binary, home = sumo_tool("netconvert")
    target_dir = info.folder if out_dir is None else Path(out_dir)
    target_dir.mkdir(parents=True, exist_ok=True)
    target = (target_dir / f"{name}.net.xml").resolve()

    env = dict(os.environ)
    if home is not None:
        # netconvert reads its XML schemas and type maps from SUMO_HOME (without it, it turns
        # validation off); use the ones of the binary being run
        env["SUMO_HOME"] = str(home)
    # netconvert writes into a fresh folder next to the target, under the final file name and
    # given relative to its working directory, so the net's header comment names no temp path
    with tempfile.TemporaryDirectory(prefix=f".{name}.build-", dir=target.parent) as tmp_dir:
        tmp = Path(tmp_dir) / target.name
        cmd = [str(binary), "-c", str(info.netccfg_file.resolve()), "--output-file", target.name]
        try:
            proc = subprocess.run(
                cmd,
                cwd=tmp_dir,
                env=env,
                capture_output=True,
                text=True,
                timeout=_NETCONVERT_TIMEOUT_S,
                check=False,
            )
        except subprocess.TimeoutExpired as exc:
            raise SimError(f"netconvert for net {name!r} timed out after {exc.timeout:.0f} s") from exc
        except OSError as exc:
            raise SimError(f"cannot run netconvert {binary} for net {name!r}: {exc}") from exc
        if proc.returncode != 0 or not tmp.is_file() or tmp.stat().st_size == 0:
            tail = (proc.stderr or proc.stdout or "").strip()[-_STDERR_TAIL_CHARS:]
            raise SimError(
                f"netconvert failed for net {name!r} (exit code {proc.returncode}) "
                f"with {info.netccfg_file}: {tail or '(no output)'}"
            )
        if proc.stderr.strip():
            log.debug("netconvert %s: %s", name, proc.stderr.strip())
        if target.is_file() and nets_equal(tmp, target):
            # same net: keep the file as it is (only netconvert's date line would change)
            log.info("net %s unchanged: %s", name, target)
            return target
        with tmp.open("rb") as fh:
            os.fsync(fh.fileno())
        tmp.replace(target)
    log.info("built net %s -> %s", name, target)
    return target


def build_nets(names: Iterable[str] | None = None, out_dir: Path | None = None) -> list[Path]:
    """Build several shipped nets (all of them by default); see :func:`build_net`."""
    return [build_net(n, out_dir) for n in (known_nets() if names is None else names)]


def nets_equal(a: Path, b: Path) -> bool:
    """Whether two ``.net.xml`` files are the same net, ignoring netconvert's header comment."""
    return normalized_net_bytes(Path(a).read_bytes()) == normalized_net_bytes(Path(b).read_bytes())


# ---------------------------------------------------------------------------------------------
# layout


def load_net_toml(name: str) -> dict[str, Any]:
    """The raw contents of ``sumo_nets/<name>/net.toml``.

    Raises:
        ConfigError: unknown net, missing file or invalid TOML.
    """
    folder = get_net(name).folder if name.startswith(SYNTH_PREFIX) else _net_info(name).folder
    path = folder / LAYOUT_FILE
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"net {name!r} has no layout file {path}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from exc


def _str_tuple(value: object, where: str, *, allow_empty: bool = True) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise ConfigError(f"{where} must be a list of non-empty strings, got {value!r}")
    if not value and not allow_empty:
        raise ConfigError(f"{where} must not be empty")
    if len(set(value)) != len(value):
        raise ConfigError(f"{where} lists an id twice: {value!r}")
    return tuple(value)


def _reject_unknown(table: Mapping[str, object], allowed: frozenset[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")


@dataclass(frozen=True)
class NetLayout:
    """How scenarios use one shipped net (from its ``net.toml``). Ids are SUMO edge ids.

    Attributes:
        name: net name.
        description: one paragraph for people.
        ego_routes: route name -> edge ids in driving order (read-only mapping).
        sources: fringe edges where vehicles enter the net.
        sinks: fringe edges where vehicles leave the net.
        pedestrian_edges: edges with a sidewalk, for pedestrian random walks.
        parking_areas: ids of the ``parkingArea``s in the net's ``.add.xml`` (may be empty).
        crossings: ids of the pedestrian crossing edges (may be empty).
    """

    name: str
    description: str
    ego_routes: Mapping[str, tuple[str, ...]]
    sources: tuple[str, ...]
    sinks: tuple[str, ...]
    pedestrian_edges: tuple[str, ...]
    parking_areas: tuple[str, ...] = ()
    crossings: tuple[str, ...] = ()

    @classmethod
    def from_dict(cls, name: str, data: Mapping[str, Any]) -> NetLayout:
        """Validate the parsed ``net.toml`` of net ``name``.

        Raises:
            ConfigError: a key is missing, unknown or of the wrong type (the message names it).
        """
        where = f"net {name!r} {LAYOUT_FILE}"
        _reject_unknown(data, _TOP_KEYS, where)
        description = data.get("description", "")
        if not isinstance(description, str):
            raise ConfigError(f"{where}: description must be a string, got {description!r}")
        routes = data.get("ego_routes")
        if not isinstance(routes, dict) or not routes:
            raise ConfigError(f"{where}: [ego_routes] must be a non-empty table, got {routes!r}")
        ego_routes = {
            str(k): _str_tuple(v, f"{where}: ego_routes.{k}", allow_empty=False) for k, v in routes.items()
        }
        spawn = data.get("spawn")
        if not isinstance(spawn, dict):
            raise ConfigError(f"{where}: [spawn] table missing")
        _reject_unknown(spawn, _SPAWN_KEYS, f"{where} [spawn]")
        for key in _REQUIRED_SPAWN_KEYS:
            if key not in spawn:
                raise ConfigError(f"{where}: spawn.{key} missing")
        return cls(
            name=name,
            description=description,
            ego_routes=MappingProxyType(ego_routes),
            sources=_str_tuple(
                spawn["vehicle_sources"], f"{where}: spawn.vehicle_sources", allow_empty=False
            ),
            sinks=_str_tuple(spawn["vehicle_sinks"], f"{where}: spawn.vehicle_sinks", allow_empty=False),
            pedestrian_edges=_str_tuple(spawn["pedestrian_edges"], f"{where}: spawn.pedestrian_edges"),
            parking_areas=_str_tuple(spawn.get("parking_areas", []), f"{where}: spawn.parking_areas"),
            crossings=_str_tuple(data.get("crossings", []), f"{where}: crossings"),
        )

    def ego_route(self, route: str) -> tuple[str, ...]:
        """Edge ids of the named ego route.

        Raises:
            ConfigError: no such route in this net.
        """
        try:
            return self.ego_routes[route]
        except KeyError:
            raise ConfigError(
                f"net {self.name!r} has no ego route {route!r}; known: {', '.join(self.ego_routes)}"
            ) from None


@cache
def get_layout(name: str) -> NetLayout:
    """The validated layout of a shipped net (cached; :class:`NetLayout` is immutable)."""
    return NetLayout.from_dict(name, load_net_toml(name))


def _parking_areas(additional_files: Iterable[Path]) -> dict[str, str]:
    """parkingArea id -> lane id, over the given SUMO additional files."""
    areas: dict[str, str] = {}
    for path in additional_files:
        for elem in ET.parse(path).getroot().iter("parkingArea"):
            areas[elem.get("id", "")] = elem.get("lane", "")
    return areas


def _has_lane(net: Any, lane_id: str) -> bool:
    edge_id, _, index = lane_id.rpartition("_")
    if not index.isdigit() or not net.hasEdge(edge_id):
        return False
    return int(index) < len(net.getEdge(edge_id).getLanes())


def _route_problems(net: Any, layout: NetLayout) -> list[str]:
    problems = []
    for route, edge_ids in layout.ego_routes.items():
        missing = [e for e in edge_ids if not net.hasEdge(e)]
        if missing:
            problems.append(f"ego route {route!r}: unknown edge(s) {missing}")
            continue
        for a, b in itertools.pairwise(net.getEdge(e) for e in edge_ids):
            links = a.getOutgoing().get(b, [])
            if not any(c.getFromLane().allows(_CAR) and c.getToLane().allows(_CAR) for c in links):
                problems.append(f"ego route {route!r}: no {_CAR} connection {a.getID()} -> {b.getID()}")
    return problems


def _edge_problems(net: Any, layout: NetLayout) -> list[str]:
    """Problems of the listed single edges: each must exist and have the right kind of lane."""
    wanted = [
        *((e, "source", _CAR) for e in layout.sources),
        *((e, "sink", _CAR) for e in layout.sinks),
        *((e, "pedestrian edge", "pedestrian") for e in layout.pedestrian_edges),
    ]
    problems = []
    for edge_id, role, vclass in wanted:
        if not net.hasEdge(edge_id):
            problems.append(f"{role} {edge_id!r}: unknown edge")
        elif not any(lane.allows(vclass) for lane in net.getEdge(edge_id).getLanes()):
            problems.append(f"{role} {edge_id!r}: no lane allows {vclass}")
    for edge_id in layout.crossings:
        function = net.getEdge(edge_id).getFunction() if net.hasEdge(edge_id) else None
        if function != "crossing":
            problems.append(
                f"crossing {edge_id!r}: {'unknown edge' if function is None else 'not a crossing'}"
            )
    return problems


def check_layout(layout: NetLayout, net_file: Path, additional_files: Iterable[Path] = ()) -> None:
    """Check a layout against a built net.

    Checks that every ego route is a chain of edges connected for passenger cars, that sources
    and sinks have a passenger lane, that pedestrian edges have a sidewalk, that crossings are
    crossing edges and that parking areas exist (in ``additional_files``) on lanes of the net.

    Args:
        layout: the layout to check.
        net_file: the built ``.net.xml``.
        additional_files: SUMO additional files that define the parking areas.

    Raises:
        SimError: listing every problem found.
    """
    net = sumolib.net.readNet(str(net_file), withInternal=True, withPedestrianConnections=True)
    problems = _route_problems(net, layout) + _edge_problems(net, layout)
    areas = _parking_areas(additional_files)
    for pa in layout.parking_areas:
        if pa not in areas:
            problems.append(f"parking area {pa!r}: not defined in the additional files")
        elif not _has_lane(net, areas[pa]):
            problems.append(f"parking area {pa!r}: on unknown lane {areas[pa]!r}")
    if problems:
        raise SimError(f"net {layout.name!r} layout does not match {net_file}: " + "; ".join(problems))
