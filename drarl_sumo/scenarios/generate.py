"""``drarl generate``: evaluation datasets the way a fleet produces them, and closed-loop suites.

A dataset folder::

    DIR/
      labels.jsonl          one ground-truth line per case (drarl_sumo.scenarios.labels)
      cases/<case_id>.mcap  the case (drarl.case/2): the last record_s seconds up to the takeover
      specs/<case_id>.json  the scenario that produced it (drarl.scenario/1), to re-run it
      generate.json         what was asked for and what it took (attempts per accepted case)

Scenario ``i`` of a run is drawn from one generator seeded with the run's seed; a draw whose run
does not give a case of its family (:func:`~drarl_sumo.scenarios.runner.accept`: e.g. the policy
coped with a rush, or the debris could not drop) is skipped and the next one is drawn, so the same
seed gives the same cases. The casual and non-policy sets of the paper count *frames*
(disengagement moments): here one case per frame.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drarl_sumo.durable import write_text_atomic
from drarl_sumo.envs.common import outcome_rates
from drarl_sumo.errors import ConfigError, SimError
from drarl_sumo.mcap_io import write_case
from drarl_sumo.progress import bar_disable
from drarl_sumo.scenarios.labels import LABELS_FILE, CaseLabel, write_labels
from drarl_sumo.scenarios.runner import ScenarioEnv, accept, case_of, run_scenario, with_file
from drarl_sumo.scenarios.spec import ScenarioSpec, load_family

#: The paper's dataset sizes (§VI-A), the default ``--n`` of each family.
PAPER_SIZES = {
    "pedestrian_rush": 100,
    "cut_in": 100,
    "casual": 2400,
    "non_policy": 600,
    "pedestrian_rush_mild": 100,
    "cut_in_mild": 100,
}


@dataclass
class GenerateReport:
    """What a generation run did."""

    family: str
    n: int
    seed: int
    policy: str
    attempts: int = 0
    accepted: int = 0
    rejected_outcomes: dict[str, int] = field(default_factory=dict)
    driver: str = "instant"

    def reject(self, why: str) -> None:
        self.rejected_outcomes[why] = self.rejected_outcomes.get(why, 0) + 1

    def to_json(self) -> dict[str, Any]:
        return {
            "family": self.family,
            "n": self.n,
            "seed": self.seed,
            "policy": self.policy,
            "driver": self.driver,
            "attempts": self.attempts,
            "accepted": self.accepted,
            "acceptance_rate": round(self.accepted / max(self.attempts, 1), 4),
            "rejected_outcomes": dict(sorted(self.rejected_outcomes.items())),
        }


def opaque_case_id(
    family: str, seed: int, index: int, policy: str = "original", driver: str = "instant"
) -> str:
    """A case id that says nothing about the family (ground truth stays in ``labels.jsonl``), unique
    across families, seeds, generating policies and safety drivers."""
    key = f"{family}/{seed}/{index}" if policy == "original" else f"{family}/{seed}/{index}/{policy}"
    if driver != "instant":
        key += f"/driver={driver}"
    digest = hashlib.sha256(key.encode()).hexdigest()
    return f"case-{digest[:16]}"


def _with_driver(fam: Any, driver: str | None) -> Any:
    """The family with its safety driver's reaction (``DriverConfig.reaction``) set, if given
    (checked here, before any draw)."""
    if driver is None:
        return fam
    from dataclasses import replace

    from drarl_sumo.scenarios.driver import DriverConfig

    DriverConfig(**{**fam.driver, "reaction": driver})
    return replace(fam, driver={**fam.driver, "reaction": driver})


def _policies(policy: str) -> Callable[[str], Any]:
    from drarl_sumo.rl.policy import load_policy

    cache: dict[str, Any] = {}

    def get(net: str) -> Any:
        if net not in cache:
            cache[net] = load_policy(policy, net)
        return cache[net]

    return get


def generate(
    family: str,
    n: int,
    seed: int,
    out: str | Path,
    *,
    policy: str = "original",
    max_attempts_per_case: int = 20,
    progress: bool = True,
    force: bool = False,
    driver: str | None = None,
) -> GenerateReport:
    """Generate ``n`` cases of ``family`` into ``out`` (see the module docstring).

    ``labels.jsonl`` and ``generate.json`` are rewritten (atomically) after every accepted case,
    so an interrupted run leaves a consistent, smaller dataset. A draw whose simulation fails is
    counted as a rejection (``error:<type>``) and the next one is drawn on a fresh SUMO.

    Raises:
        ConfigError: an unknown family, ``n < 1``, a non-empty ``out`` without ``force``, or too
            many draws without a case.
    """
    from tqdm import tqdm

    fam = _with_driver(load_family(family), driver)
    reaction = str(fam.driver.get("reaction", "instant"))
    if n < 1:
        raise ConfigError(f"n must be >= 1, got {n!r}")
    out = _prepare_out(Path(out), force)
    rng = np.random.default_rng(seed)
    get_policy = _policies(policy)
    report = GenerateReport(fam.name, n, seed, policy, driver=reaction)
    labels: list[CaseLabel] = []
    envs: dict[tuple[str, str], ScenarioEnv] = {}
    bar = tqdm(total=n, desc=f"generate {fam.name}", unit="case", disable=bar_disable(progress))
    try:
        while len(labels) < n:
            if report.attempts >= max_attempts_per_case * n:
                raise ConfigError(
                    f"{fam.name}: only {len(labels)} cases from {report.attempts} draws "
                    f"(rejections: {report.rejected_outcomes}); the scenario does not make this "
                    "policy disengage"
                )
            case_id = opaque_case_id(fam.name, seed, len(labels), policy, reaction)
            spec = ScenarioSpec.draw(fam, rng, case_id)
            pol = get_policy(spec.net)
            # one SUMO per process: reuse one env per (net, route); only one is open at a time
            key = (spec.net, spec.ego_route)
            if key not in envs:
                for other in envs.values():
                    other.close()
                envs = {key: ScenarioEnv(spec, pol.env_overrides, "generate")}
            report.attempts += 1
            try:
                result = run_scenario(spec, pol, pol.env_overrides, "generate", env=envs[key])
            except SimError as err:  # a broken draw must not end a long run: next one, fresh SUMO
                report.reject(f"error:{type(err).__name__}")
                envs.pop(key).close()
                continue
            if not accept(result):
                report.reject(result.takeover.kind if result.takeover is not None else result.outcome)
                continue
            case, label = case_of(result, vehicle_id=vehicle_id(policy))
            rel = f"cases/{case_id}.mcap"
            write_case(case, out / rel)
            spec.write(out / "specs" / f"{case_id}.json")
            labels.append(with_file(label, rel))
            report.accepted += 1
            write_labels(out / LABELS_FILE, labels)
            write_text_atomic(out / "generate.json", json.dumps(report.to_json(), indent=1) + "\n")
            bar.update(1)
    finally:
        bar.close()
        for env in envs.values():
            env.close()
    return report


def _prepare_out(out: Path, force: bool) -> Path:
    """The output folder, empty but for what ``force`` allows to be replaced."""
    if out.exists() and any(out.iterdir()):
        if not force:
            raise ConfigError(f"--out {out} is not empty (use --force to replace its dataset)")
        for sub in ("cases", "specs"):
            for f in (out / sub).glob("*"):
                f.unlink()
    (out / "cases").mkdir(parents=True, exist_ok=True)
    (out / "specs").mkdir(parents=True, exist_ok=True)
    return out


def vehicle_id(policy: str) -> str:
    """The ``vehicle_id`` of cases a policy generated (a safe key segment, no path)."""
    name = "original" if policy == "original" else Path(policy).stem
    return "drarl-" + re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def read_specs(folder: str | Path) -> list[ScenarioSpec]:
    """The scenario specs of a dataset folder: those of the cases in ``labels.jsonl``, in its order
    (else every ``specs/*.json``, in name order).

    Raises:
        ConfigError: no specs there.
    """
    folder = Path(folder)
    if (folder / LABELS_FILE).is_file():
        from drarl_sumo.scenarios.labels import read_labels

        files = [folder / "specs" / f"{lab.case_id}.json" for lab in read_labels(folder)]
    else:
        files = sorted((folder / "specs").glob("*.json"))
    if not files:
        raise ConfigError(f"{folder} has no scenario specs (specs/*.json): not a `drarl generate` folder")
    return [ScenarioSpec.read(f) for f in files]


def evaluate_suite(
    policy: str,
    folder: str | Path,
    *,
    progress: bool = True,
    on_case: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Re-run every case of a folder from its spec with ``policy`` as the ego (closed loop).

    The pseudo safety driver only watches (``evaluate`` mode). Returns the rates of
    :func:`drarl_sumo.envs.common.outcome_rates` plus ``mean_reward``, ``episodes``,
    ``takeover_rate`` (runs where the driver would have taken over for a policy failure),
    ``failure_rate`` (collision or such a takeover), ``mean_pass_time_s`` (time to pass over the
    passed runs: a policy that creeps past passes too, but slower) and ``per_family``.
    """
    from tqdm import tqdm

    specs = read_specs(folder)
    get_policy = _policies(policy)
    rows: list[dict[str, Any]] = []
    env: ScenarioEnv | None = None
    key: tuple[str, str] | None = None
    try:
        for spec in tqdm(
            specs, desc=f"suite {Path(folder).name}", unit="case", disable=bar_disable(progress)
        ):
            pol = get_policy(spec.net)
            if key != (spec.net, spec.ego_route):
                if env is not None:
                    env.close()
                env, key = ScenarioEnv(spec, pol.env_overrides, "evaluate"), (spec.net, spec.ego_route)
            result = run_scenario(spec, pol, pol.env_overrides, "evaluate", env=env)
            tk = result.takeover
            row = {
                "case_id": spec.case_id,
                "family": spec.family,
                "outcome": result.outcome,
                "reward": result.reward,
                "takeover": tk is not None and tk.kind == "policy_failure",
                "failed": result.failed,
                "time_s": result.steps * env.config.decision_steps * 0.1,
            }
            rows.append(row)
            if on_case is not None:
                on_case(row)
    finally:
        if env is not None:
            env.close()
    return summarise(rows)


def _mean_pass_time(rows: list[dict[str, Any]]) -> float:
    """Mean time from the first decision to passing, over the passed runs [s] (NaN: none passed)."""
    times = [r["time_s"] for r in rows if r["outcome"] == "passed" and "time_s" in r]
    return float(np.mean(times)) if times else float("nan")


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Suite metrics of per-case rows (see :func:`evaluate_suite`)."""
    n = max(len(rows), 1)
    out: dict[str, Any] = {
        **outcome_rates([r["outcome"] for r in rows]),
        "mean_reward": float(np.mean([r["reward"] for r in rows])) if rows else 0.0,
        "episodes": len(rows),
        "takeover_rate": sum(r["takeover"] for r in rows) / n,
        "failure_rate": sum(r["failed"] for r in rows) / n,
        "mean_pass_time_s": _mean_pass_time(rows),
    }
    families = sorted({r["family"] for r in rows})
    out["per_family"] = {
        f: {
            **outcome_rates([r["outcome"] for r in rows if r["family"] == f]),
            "failure_rate": float(np.mean([r["failed"] for r in rows if r["family"] == f])),
            "episodes": sum(1 for r in rows if r["family"] == f),
        }
        for f in families
    }
    return out
