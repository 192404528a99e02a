"""Scenario families (TOML files in ``scenarios/``) and the concrete scenario of one case.

A family file has the header keys ``family``, ``actor`` (rush | overtake | debris | none),
``mild``, ``record_s``, optional ``[env]`` (TrafficEnvConfig overrides) and ``[driver]``
(:class:`~drarl_sumo.scenarios.driver.DriverConfig` overrides), a ``[params]`` table of
parameter ranges, and ``[by.<param>.<value>]`` tables of ranges that apply when an earlier
parameter took that value (``by.kind.cyclist``, ``by.net.intersection``). A range is
``[lo, hi]`` (two numbers: uniform), a list of strings (uniform choice) or a scalar (fixed).

Sampling draws the parameters in file order, then the ``by`` tables of the values drawn, from
one generator: the same seed gives the same scenarios. A :class:`ScenarioSpec` is everything
needed to re-run the case (it is stored next to the case, never inside it: it holds ground truth).
"""

from __future__ import annotations

import json
import os
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drarl_sumo.errors import ConfigError

#: The folder of the family TOML files (top-level ``scenarios/`` of the repository).
SCENARIOS_DIR = Path(__file__).resolve().parents[2] / "scenarios"
ACTORS = ("rush", "overtake", "debris", "none")
#: Parameters each actor reads (beyond ``net`` and ``ego_route``), by (actor, mild).
REQUIRED_PARAMS: dict[tuple[str, bool], frozenset[str]] = {
    ("rush", False): frozenset(
        {
            "kind",
            "crossing",
            "side",
            "lateral_m",
            "curb_offset_m",
            "rush_speed_mps",
            "rush_accel_mps2",
            "arrival_offset_s",
        }
    ),
    ("overtake", False): frozenset(
        {
            "follow_gap_m",
            "onset_s_m",
            "pass_speed_gain_mps",
            "swing_out_s",
            "cut_gap_m",
            "cut_in_s",
            "after_speed_gain_mps",
            "oncoming_speed_mps",
        }
    ),
    ("overtake", True): frozenset(
        {"follow_gap_m", "onset_s_m", "close_gap_m", "drift_m", "drift_s", "hold_s"}
    ),
    ("debris", False): frozenset({"debris_s_m", "appear_ahead_m"}),
    ("none", False): frozenset({"casual_after_s"}),
}
REQUIRED_PARAMS[("rush", True)] = REQUIRED_PARAMS[("rush", False)] | {"nudge_speed_mps", "nudge_s"}
SPEC_VERSION = "drarl.scenario/1"


def family_names() -> tuple[str, ...]:
    """The shipped families (one TOML file each)."""
    return tuple(sorted(p.stem for p in SCENARIOS_DIR.glob("*.toml")))


@dataclass(frozen=True)
class FamilySpec:
    """A scenario family: fixed settings plus parameter ranges."""

    name: str
    actor: str
    mild: bool
    record_s: float
    params: dict[str, Any]
    by: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)
    env: dict[str, Any] = field(default_factory=dict)
    driver: dict[str, Any] = field(default_factory=dict)

    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        """One draw of every parameter (JSON-able values)."""
        out: dict[str, Any] = {}
        for key, rng_spec in self.params.items():
            out[key] = _draw(f"{self.name}.params.{key}", rng_spec, rng)
        for key, values in self.by.items():
            chosen = out.get(key)
            extra = values.get(str(chosen), {})
            for sub, rng_spec in extra.items():
                out[sub] = _draw(f"{self.name}.by.{key}.{chosen}.{sub}", rng_spec, rng)
        for required in ("net", "ego_route"):
            if required not in out:
                raise ConfigError(f"family {self.name!r} draws no {required!r} (add it to [params] or [by])")
        missing = REQUIRED_PARAMS.get((self.actor, self.mild), frozenset()) - set(out)
        if missing:
            raise ConfigError(
                f"family {self.name!r} ({self.actor} actor{', mild' if self.mild else ''}) draws no "
                f"{sorted(missing)} (add them to [params] or [by])"
            )
        return out


def _draw(where: str, spec: Any, rng: np.random.Generator) -> Any:
    if isinstance(spec, bool | str):
        return spec
    if isinstance(spec, int | float):
        return float(spec)
    if isinstance(spec, list) and spec and all(isinstance(v, str) for v in spec):
        return spec[int(rng.integers(len(spec)))]
    if (
        isinstance(spec, list)
        and len(spec) == 2
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in spec)
    ):
        lo, hi = float(spec[0]), float(spec[1])
        if hi < lo:
            raise ConfigError(f"{where}: range [lo, hi] needs lo <= hi, got {spec!r}")
        return float(rng.uniform(lo, hi))
    raise ConfigError(f"{where}: a range must be [lo, hi], a list of strings or a scalar, got {spec!r}")


def load_family(name_or_path: str | os.PathLike[str]) -> FamilySpec:
    """A family by name (``scenarios/<name>.toml``) or from a TOML file.

    Raises:
        ConfigError: an unknown family, an unreadable file, or a bad key (the message names it).
    """
    p = Path(name_or_path)
    if p.suffix != ".toml":
        p = SCENARIOS_DIR / f"{name_or_path}.toml"
        if not p.is_file():
            raise ConfigError(
                f"unknown scenario family {str(name_or_path)!r}; known: {', '.join(family_names())}"
            )
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise ConfigError(f"cannot read scenario family {p}: {err}") from err
    unknown = set(raw) - {"family", "actor", "mild", "record_s", "params", "by", "env", "driver"}
    if unknown:
        raise ConfigError(f"{p}: unknown keys {sorted(unknown)}")
    actor = raw.get("actor")
    if actor not in ACTORS:
        raise ConfigError(f"{p}: actor must be one of {ACTORS}, got {actor!r}")
    if not isinstance(raw.get("mild", False), bool):
        raise ConfigError(f"{p}: mild must be true or false, got {raw['mild']!r}")
    record_s = raw.get("record_s", 20.0)
    if not isinstance(record_s, int | float) or record_s <= 0:
        raise ConfigError(f"{p}: record_s must be a positive number, got {record_s!r}")
    if not isinstance(raw.get("params"), dict):
        raise ConfigError(f"{p}: a [params] table is required")
    return FamilySpec(
        name=str(raw.get("family", p.stem)),
        actor=actor,
        mild=bool(raw.get("mild", False)),
        record_s=float(record_s),
        params=dict(raw["params"]),
        by={k: dict(v) for k, v in raw.get("by", {}).items()},
        env=dict(raw.get("env", {})),
        driver=dict(raw.get("driver", {})),
    )


@dataclass(frozen=True)
class ScenarioSpec:
    """One concrete scenario: re-running it with the same policy gives the same case.

    Attributes:
        case_id: id of the case it produced.
        family, actor, mild, record_s: from the family.
        net, ego_route: where the ego drives (a named ego route of the net).
        seed: the env seed (SUMO and background traffic).
        params: the drawn parameters.
        env, driver: TrafficEnvConfig and DriverConfig overrides.
    """

    case_id: str
    family: str
    actor: str
    mild: bool
    record_s: float
    net: str
    ego_route: str
    seed: int
    params: dict[str, Any]
    env: dict[str, Any] = field(default_factory=dict)
    driver: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def draw(cls, family: FamilySpec, rng: np.random.Generator, case_id: str) -> ScenarioSpec:
        params = family.sample(rng)
        return cls(
            case_id=case_id,
            family=family.name,
            actor=family.actor,
            mild=family.mild,
            record_s=family.record_s,
            net=str(params.pop("net")),
            ego_route=str(params.pop("ego_route")),
            seed=int(rng.integers(0, 2**31 - 1)),
            params=params,
            env=dict(family.env),
            driver=dict(family.driver),
        )

    def to_json(self) -> dict[str, Any]:
        return {"schema": SPEC_VERSION, **asdict(self)}

    @classmethod
    def from_json(cls, obj: dict[str, Any], where: str = "spec") -> ScenarioSpec:
        if not isinstance(obj, dict) or obj.get("schema") != SPEC_VERSION:
            raise ConfigError(f"{where}: not a {SPEC_VERSION} scenario spec")
        fields = set(cls.__dataclass_fields__)
        missing = fields - set(obj)
        if missing:
            raise ConfigError(f"{where}: missing fields {sorted(missing)}")
        return cls(**{k: obj[k] for k in fields})

    def write(self, path: str | os.PathLike[str]) -> Path:
        """Write as JSON (atomically)."""
        from drarl_sumo.durable import write_text_atomic

        return write_text_atomic(Path(path), json.dumps(self.to_json(), indent=1, sort_keys=True) + "\n")

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> ScenarioSpec:
        try:
            obj = json.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as err:
            raise ConfigError(f"cannot read scenario spec {path}: {err}") from err
        return cls.from_json(obj, str(path))
