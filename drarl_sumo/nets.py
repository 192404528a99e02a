"""Registry of the SUMO networks shipped in ``sumo_nets/`` (pure: no sumolib, no libsumo).

Each network lives in ``sumo_nets/<name>/`` with its plain-XML sources, its netconvert
configuration ``<name>.netccfg`` and the built ``<name>.net.xml``. A case names its net and
the net's content hash; :func:`net_sha256` hashes the net with netconvert's
"generated on" header comment removed, so a rebuild with the same sources and the same
SUMO version gives the same hash.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from drarl_sumo.errors import ConfigError

#: Root folder of the shipped networks (top level of the repository).
NETS_DIR = Path(__file__).resolve().parent.parent / "sumo_nets"

#: Name prefix of the nets synthesised for imported cases (``drarl import dcarl``): folders
#: ``<synth nets dir>/synth-<hash of their sources>``, found by :func:`get_net` like a shipped one.
SYNTH_PREFIX = "synth-"
#: The whole name of a synthesised net: the prefix and 12 hex digits of its sources' hash.
SYNTH_NAME = re.compile(r"synth-[0-9a-f]{12}\Z")
#: Environment variable naming the folder of the synthesised nets (default ``data/nets``).
SYNTH_NETS_ENV = "DRARL_SYNTH_NETS"


def synth_nets_dir() -> Path:
    """The folder of the synthesised nets (``$DRARL_SYNTH_NETS``, default ``data/nets``)."""
    return Path(os.environ.get(SYNTH_NETS_ENV) or "data/nets")


_HEADER_COMMENT = re.compile(rb"\A(<\?xml[^>]*\?>\s*)?<!--.*?-->\s*", re.DOTALL)


@dataclass(frozen=True)
class NetInfo:
    """Where one shipped network's files are.

    Attributes:
        name: folder name under ``sumo_nets/`` (e.g. ``"intersection"``).
        folder: the network's folder.
    """

    name: str
    folder: Path

    @property
    def net_file(self) -> Path:
        """The built SUMO network ``<name>.net.xml``."""
        return self.folder / f"{self.name}.net.xml"

    @property
    def netccfg_file(self) -> Path:
        """The netconvert configuration that builds :attr:`net_file` from the plain XML."""
        return self.folder / f"{self.name}.netccfg"

    @property
    def additional_files(self) -> tuple[Path, ...]:
        """SUMO additional files (parking areas, ...) loaded with the net, sorted by name."""
        return tuple(sorted(self.folder.glob(f"{self.name}*.add.xml")))

    @property
    def sha256(self) -> str:
        """Content hash of the built net (see :func:`net_sha256`)."""
        return net_sha256(self.net_file)


def normalized_net_bytes(data: bytes) -> bytes:
    """Net XML bytes without netconvert's leading "generated on ..." comment."""
    return _HEADER_COMMENT.sub(b"", data, count=1)


def net_sha256(path: Path) -> str:
    """sha256 (hex) of a ``.net.xml`` file, ignoring its generated header comment."""
    return _hash_cached(str(Path(path).resolve()), Path(path).stat().st_mtime_ns)


@cache
def _hash_cached(path: str, mtime_ns: int) -> str:
    del mtime_ns  # part of the cache key only
    return hashlib.sha256(normalized_net_bytes(Path(path).read_bytes())).hexdigest()


def known_nets() -> tuple[str, ...]:
    """Names of the shipped networks (folders of ``sumo_nets/`` that hold a ``.netccfg``)."""
    if not NETS_DIR.is_dir():
        return ()
    return tuple(sorted(p.name for p in NETS_DIR.iterdir() if (p / f"{p.name}.netccfg").is_file()))


def get_net(name: str) -> NetInfo:
    """Look a shipped network up by name.

    Raises:
        ConfigError: ``name`` is not a shipped network, or its ``.net.xml`` was never built.
    """
    if name.startswith(SYNTH_PREFIX):
        if not SYNTH_NAME.match(name):
            raise ConfigError(f"{name[:40]!r} is not a synthesised net's name (synth- and 12 hex digits)")
        info = NetInfo(name=name, folder=synth_nets_dir() / name)
        if not info.net_file.is_file():
            raise ConfigError(
                f"synthesised net {name!r} not found: {info.net_file} is missing (the net is made by "
                f"`drarl import`; point {SYNTH_NETS_ENV} at the folder that holds it)"
            )
        return info
    names = known_nets()
    if name not in names:
        raise ConfigError(f"unknown net {name!r}; known nets: {', '.join(names) or '(none)'}")
    info = NetInfo(name=name, folder=NETS_DIR / name)
    if not info.net_file.is_file():
        raise ConfigError(f"net {name!r} is not built: {info.net_file} missing (run `make nets`)")
    return info
