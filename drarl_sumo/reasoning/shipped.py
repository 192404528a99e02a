"""Where the shipped predictor lives and how it was made."""

from __future__ import annotations

from pathlib import Path

from drarl_sumo.errors import ConfigError

ASSETS_PREDICTOR = Path(__file__).resolve().parent.parent / "assets" / "predictor"
"""Folder of the shipped predictor (``predictor.pt`` + its training report)."""

SHIPPED_PREDICTOR_COMMAND = (
    "drarl predictor fit --history data/history/intersection --history data/history/two_lane_road "
    "--max-samples 200000 --epochs 12 --seed 0 --out drarl_sumo/assets/predictor"
)
"""The command that made the shipped predictor (histories from ``drarl history ... --seed 0``)."""


def resolve_predictor(spec: str | Path | None) -> Path:
    """``None`` / ``"original"`` → the shipped predictor; ``"nomap"`` → the map-less one (for cases
    on a synthesised net); a folder → its ``predictor.pt``; else the file.

    Raises:
        ConfigError: the path does not exist (named).
    """
    if str(spec) == "nomap":
        path = ASSETS_PREDICTOR.parent / "predictor_nomap" / "predictor.pt"
        if not path.is_file():
            raise ConfigError(f"the map-less predictor {path} is missing (its README says how it was made)")
        return path
    if spec is None or str(spec) == "original":
        path = ASSETS_PREDICTOR / "predictor.pt"
        if not path.is_file():
            raise ConfigError(
                f"the shipped predictor {path} is missing (make it with: {SHIPPED_PREDICTOR_COMMAND})"
            )
        return path
    path = Path(spec)
    if path.is_dir():
        path = path / "predictor.pt"
    if not path.is_file():
        raise ConfigError(f"--predictor {spec}: no such predictor file")
    return path
