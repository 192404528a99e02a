"""Where SUMO's command-line tools are: the pinned eclipse-sumo package, $SUMO_HOME, then PATH."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from drarl_sumo.errors import SimError


def sumo_homes() -> list[Path]:
    """Candidate SUMO installations: the pinned ``eclipse-sumo`` pip package, then $SUMO_HOME."""
    homes = []
    try:
        import sumo  # the eclipse-sumo package; sets SUMO_HOME when unset
    except ImportError:
        sumo = None
    if sumo is not None:
        homes.append(Path(sumo.SUMO_HOME))
    if os.environ.get("SUMO_HOME"):
        homes.append(Path(os.environ["SUMO_HOME"]))
    return homes


def sumo_tool(name: str) -> tuple[Path, Path | None]:
    """``(executable, its SUMO_HOME or None)`` of a SUMO tool (``sumo``, ``netconvert``, ...).

    Looks in ``<home>/bin`` of :func:`sumo_homes`, then on ``PATH``.

    Raises:
        SimError: the tool cannot be found.
    """
    homes = sumo_homes()
    for home in homes:
        found = shutil.which(name, path=str(home / "bin"))
        if found:
            return Path(found), home
    found = shutil.which(name)
    if found is None:
        where = ", ".join(str(h / "bin") for h in homes) or "(no SUMO_HOME)"
        raise SimError(f"{name} not found in {where} nor on PATH; install eclipse-sumo==1.28.0 (make setup)")
    return Path(found), None
