"""A calibrated tail: the OOD score ``e`` turned into a false-alarm rate measured on normal driving.

The KDE test's ``e`` is the predictor's own tail probability. If the predictor were calibrated,
a normal (object, frame) pair would have ``e < e_o`` with probability ``e_o``; ours is not: it
is too sharp in the far tail (0.12 % of held-out normal pairs lie below 1e-8, README
"Calibration"), and by a different amount for each kind of object and each prediction step.
:class:`TailCalibration` replaces ``e`` by its conformal p-value among normal pairs of the same
kind and step that the predictor never trained on::

    p(e) = (1 + #{normal pairs with e_i <= e}) / (n + 1)

so ``p < e_o`` flags a share ``e_o`` of normal pairs (exchangeability: the new pair is one more
draw of the same distribution), whatever the predictor's sharpness, and ``e_o`` means what the
paper wants it to mean: the per-pair false-alarm rate. The order of pairs within a kind and
step is unchanged, so calibration cannot find a rusher the raw score ranks as normal; what it
changes is the threshold of each kind and step relative to the others.

Pitfalls where they bite:

* ``p`` never goes below ``1 / (n + 1)``: a pair more extreme than every normal one is "as
  unusual as n normal pairs can tell", so a threshold below that flags nothing. Fit with at
  least ``10 / e_o`` pairs per group for a threshold ``e_o`` to be resolved.
* ``e`` depends on the test's settings (samples, importance draws, the kernel floors): a
  calibration fitted with other settings would be wrong, so :meth:`apply` refuses it.
* The pairs must be normal driving the predictor never saw, and no evaluation set may be
  among them (``drarl predictor calibrate --fit`` takes history folders of their own seed).

Only the quantiles the p-value needs are stored: the ``exact`` lowest scores of each group (the
tail, where ``e_o`` lives) and log-spaced quantiles above them; between stored points ``p`` is
interpolated linearly in ``log10 e``. No torch here: readers of a calibration need numpy only.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drarl_sumo.errors import ConfigError

CALIBRATION_FORMAT = "drarl.tail-calibration/1"
CALIBRATION_FILE = "calibration.json"  # next to predictor.pt: load_predictor attaches it
LOG10_E_FLOOR = -300.0  # e of exactly 0 (no mass at all) is stored as 1e-300
SETTINGS = ("samples", "n_draws", "min_kernel_std_m", "vehicle_min_kernel_std_m")


def group_key(kind: str, step: int) -> str:
    """The name of a (kind, prediction step) group, e.g. ``pedestrian@2``."""
    return f"{kind}@{int(step)}"


@dataclass(frozen=True)
class TailGroup:
    """The stored quantiles of one (kind, step) group.

    Attributes:
        pairs: ``n``, the normal pairs the group was fitted on.
        log10_e: ascending ``log10 e`` knots (the lowest scores exactly, then quantiles).
        count: the number of fitted pairs with a score at or below each knot (ascending).
    """

    pairs: int
    log10_e: tuple[float, ...]
    count: tuple[float, ...]

    def p_value(self, e: np.ndarray) -> np.ndarray:
        """``(1 + #{e_i <= e}) / (n + 1)`` for scores ``e`` (interpolated between knots)."""
        x = np.log10(np.maximum(np.asarray(e, dtype=np.float64), 10.0**LOG10_E_FLOOR))
        below = np.interp(x, self.log10_e, self.count, left=0.0, right=float(self.pairs))
        return (1.0 + below) / (self.pairs + 1.0)

    @staticmethod
    def fit(e: np.ndarray, exact: int = 2000, quantiles: int = 400) -> TailGroup:
        """The knots of one group's scores ``e``: the ``exact`` lowest, then log-spaced ranks."""
        values = np.sort(np.log10(np.maximum(np.asarray(e, dtype=np.float64), 10.0**LOG10_E_FLOOR)))
        n = values.size
        if n == 0:
            raise ConfigError("a tail group needs at least one normal pair")
        head = np.arange(min(exact, n))
        rest = np.unique(np.geomspace(max(exact, 1), n, quantiles).astype(np.int64) - 1) if n > exact else []
        ranks = np.unique(np.concatenate([head, np.asarray(rest, dtype=np.int64), [n - 1]]))
        # ties: the count at a value is the number of pairs <= it, i.e. its last rank + 1
        knots = values[ranks]
        counts = np.searchsorted(values, knots, side="right").astype(np.float64)
        knots, first = np.unique(knots, return_index=True)
        return TailGroup(
            pairs=int(n),
            log10_e=tuple(float(v) for v in knots),
            count=tuple(float(c) for c in counts[first]),
        )


@dataclass(frozen=True, eq=False)
class TailCalibration:
    """Per (kind, step) p-values of the OOD score on normal pairs (see the module docstring).

    Attributes:
        groups: ``{group_key(kind, step): TailGroup}``; a pair of a group not listed keeps its
            raw ``e`` (too few normal pairs of it to calibrate).
        settings: the test settings ``e`` was computed with (:data:`SETTINGS`).
        source: where the normal pairs came from (history folders, seeds), for the record.
    """

    groups: Mapping[str, TailGroup]
    settings: Mapping[str, float | int | None]
    source: Mapping[str, Any] = field(default_factory=dict)

    def check_settings(self, settings: Mapping[str, Any]) -> None:
        """Raise ConfigError if ``e`` would be computed otherwise than the calibration's was."""
        for name in SETTINGS:
            mine, theirs = self.settings.get(name), settings.get(name)
            same = (mine is None and theirs is None) or (
                mine is not None and theirs is not None and math.isclose(float(mine), float(theirs))
            )
            if not same:
                raise ConfigError(
                    f"the predictor's tail calibration was fitted with {name} = {mine}, the test uses "
                    f"{theirs}: fit it again with these settings, or turn it off (--no-calibration)"
                )

    def apply(
        self, e: np.ndarray, kinds: np.ndarray, steps: np.ndarray, kind_names: tuple[str, ...]
    ) -> np.ndarray:
        """Calibrated scores of pairs with raw scores ``e``, kind indices ``kinds`` into
        ``kind_names`` and prediction steps ``steps`` (all (P,))."""
        e = np.asarray(e, dtype=np.float64)
        out = e.copy()
        kinds, steps = np.asarray(kinds), np.asarray(steps)
        for k in np.unique(kinds).tolist():
            for s in np.unique(steps[kinds == k]).tolist():
                group = self.groups.get(group_key(kind_names[k], s))
                if group is not None:
                    mask = (kinds == k) & (steps == s)
                    out[mask] = group.p_value(e[mask])
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "format": CALIBRATION_FORMAT,
            "settings": dict(self.settings),
            "source": dict(self.source),
            "groups": {
                # 9 decimals of log10 e (a relative 2e-9 in e), whole counts: a file of a few 100 kB
                k: {
                    "pairs": g.pairs,
                    "log10_e": [round(v, 9) for v in g.log10_e],
                    "count": [int(c) for c in g.count],
                }
                for k, g in sorted(self.groups.items())
            },
        }

    @staticmethod
    def from_json(data: Mapping[str, Any], where: str = "calibration") -> TailCalibration:
        if not isinstance(data, Mapping) or data.get("format") != CALIBRATION_FORMAT:
            got = data.get("format") if isinstance(data, Mapping) else type(data).__name__
            raise ConfigError(f"{where}: format = {got!r} (expected {CALIBRATION_FORMAT!r})")
        try:
            groups = {}
            for key, g in data["groups"].items():
                x, c = tuple(float(v) for v in g["log10_e"]), tuple(float(v) for v in g["count"])
                if len(x) != len(c) or not x or any(b < a for a, b in itertools.pairwise(x)):
                    raise ValueError(f"group {key}: knots not ascending or of unequal length")
                groups[str(key)] = TailGroup(pairs=int(g["pairs"]), log10_e=x, count=c)
            settings = {name: data["settings"][name] for name in SETTINGS}
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: not a valid tail calibration ({exc})") from None
        return TailCalibration(groups=groups, settings=settings, source=dict(data.get("source", {})))

    def save(self, path: Path | str) -> Path:
        from drarl_sumo.durable import write_text_atomic

        path = Path(path)
        write_text_atomic(path, json.dumps(self.to_json(), separators=(",", ":")) + "\n")
        return path

    @staticmethod
    def load(path: Path | str) -> TailCalibration:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{path}: not JSON ({exc})") from None
        return TailCalibration.from_json(data, where=str(path))


def fit_tail(
    e: np.ndarray,
    kinds: np.ndarray,
    steps: np.ndarray,
    kind_names: tuple[str, ...],
    settings: Mapping[str, Any],
    *,
    min_pairs: int = 1000,
    source: Mapping[str, Any] | None = None,
) -> TailCalibration:
    """A calibration from the raw scores of normal pairs; groups with fewer than ``min_pairs``
    pairs are left out (their pairs keep the raw score)."""
    e, kinds, steps = np.asarray(e), np.asarray(kinds), np.asarray(steps)
    groups = {}
    for k in np.unique(kinds).tolist():
        for s in np.unique(steps[kinds == k]).tolist():
            mask = (kinds == k) & (steps == s)
            if int(mask.sum()) >= min_pairs:
                groups[group_key(kind_names[k], s)] = TailGroup.fit(e[mask])
    return TailCalibration(
        groups=groups,
        settings={name: settings.get(name) for name in SETTINGS},
        source=dict(source or {}),
    )
