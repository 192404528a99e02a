"""Checks of the SAC settings that pretraining (``SACConfig``) and fine-tuning (``RetrainConfig``)
both take, written once so that the two refuse the same values with the same words.

Torch-free (the CLI validates ``--set`` values before anything heavy is imported). Each check
raises :class:`~drarl_sumo.errors.ConfigError` naming the setting as ``prefix + name``.
"""

from __future__ import annotations

from typing import Any

from drarl_sumo.errors import ConfigError


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def exploration(scale: Any, drift: Any, rho: Any, prefix: str = "") -> tuple[float, float]:
    """``explore_scale`` > 0, ``explore_drift`` two numbers >= 0, ``explore_drift_rho`` in [0, 1);
    returns the drift as a tuple of floats."""
    if not (_is_number(scale) and scale > 0):
        raise ConfigError(f"{prefix}explore_scale must be > 0, got {scale!r}")
    if not (
        isinstance(drift, list | tuple) and len(drift) == 2 and all(_is_number(x) and x >= 0 for x in drift)
    ):
        raise ConfigError(f"{prefix}explore_drift must be two numbers >= 0, got {drift!r}")
    if not (_is_number(rho) and 0.0 <= rho < 1.0):
        raise ConfigError(f"{prefix}explore_drift_rho must be in [0, 1), got {rho!r}")
    return (float(drift[0]), float(drift[1]))


def n_step(value: Any, prefix: str = "") -> int:
    """``n_step``: an integer >= 1."""
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
        raise ConfigError(f"{prefix}n_step must be an integer >= 1, got {value!r}")
    return value
