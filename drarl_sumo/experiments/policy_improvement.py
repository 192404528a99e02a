"""``drarl reproduce policy-improvement``: the paper's Table III and FRARL figure on SUMO (§VI-C/E).

Per family (``pedestrian_rush`` = Scenario 1, ``cut_in`` = Scenario 2):

1. training cases: ``train_cases`` (5, i.e. 5 %) of the family's suite, drawn with the seed,
   reasoned once with the shipped predictor (``reasons.jsonl``: every method reads the same);
2. runs: ``drarl``, ``sac-replay`` and ``random-reason`` with ``seeds`` training seeds each, and
   ``frarl:0|1|2|3`` with one; every run the same frames, SAC settings and forgetting guard
   (:mod:`drarl_sumo.rl.retrain`);
3. each policy (and the original) closed loop on: the family's suite (all its cases, the
   training ones included, as in the paper), the family's suite of another seed (cases no run
   saw), the mild variant's suite (over-conservativeness) and ``traffic_episodes`` episodes of
   normal traffic on the net (nothing forgotten).

Everything lands under ``out/<family>/``: a finished run or evaluation is never redone, an
unfinished retrain resumes from its checkpoint, so the command can be stopped and started again.
``out/table3.md``, ``out/results.json``, ``out/frarl.png`` and ``out/curves.png`` are rewritten
from whatever is finished.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drarl_sumo.durable import write_text_atomic
from drarl_sumo.errors import ConfigError

FAMILIES = {"pedestrian_rush": "intersection", "cut_in": "two_lane_road"}
SCENARIO = {"pedestrian_rush": "Scenario 1", "cut_in": "Scenario 2"}
TABLE_METHODS = ("sac-replay", "random-reason", "drarl")
FRARL_MOMENTS = (0.0, 1.0, 2.0, 3.0)

#: The paper's Table III (pass, collision) per scenario.
PAPER = {
    "pedestrian_rush": {"sac-replay": (0.55, 0.45), "random-reason": (0.49, 0.12), "drarl": (0.82, 0.0)},
    "cut_in": {"sac-replay": (0.58, 0.42), "random-reason": (0.50, 0.35), "drarl": (0.81, 0.06)},
}


@dataclass(frozen=True)
class ExperimentConfig:
    """The experiment.

    Attributes:
        out: output folder.
        families: which of :data:`FAMILIES`.
        seeds: training seeds per Table III method (``first_seed .. first_seed + seeds - 1``).
        first_seed: the first of them; the FRARL runs use it (the tuning runs used seed 0, the
            reported ones are seeds drawn after every choice was fixed, see README).
        frames: env frames per run.
        train_cases: training cases drawn from a family's suite.
        case_seed: seed of that draw.
        datasets: folder holding the suites: ``<family>``, ``<family>_seed2``, ``<family>_mild``.
        traffic_episodes: normal-traffic episodes per policy.
        traffic_seed: their seed (never a training seed).
        frarl: fixed switch moments (seconds before d) of the FRARL runs.
        only: ``"method:seed"`` runs to train (empty: all); the others are left as they are, so
            that two processes can share the runs (``--only``) on a machine with spare cores.
        train: False: train nothing, evaluate and report what is finished (``--no-train``).
    """

    out: str
    families: tuple[str, ...] = tuple(FAMILIES)
    seeds: int = 3
    first_seed: int = 0
    frames: int = 15_000
    train_cases: int = 5
    case_seed: int = 0
    datasets: str = "data/datasets"
    traffic_episodes: int = 200
    traffic_seed: int = 777
    frarl: tuple[float, ...] = FRARL_MOMENTS
    retrain: dict[str, Any] = field(default_factory=dict)
    only: tuple[str, ...] = ()
    train: bool = True

    def __post_init__(self) -> None:
        unknown = set(self.families) - set(FAMILIES)
        if unknown:
            raise ConfigError(f"--families: unknown {sorted(unknown)} (known: {', '.join(FAMILIES)})")
        if self.seeds < 1 or self.frames < 1 or self.train_cases < 1:
            raise ConfigError("seeds, frames and train cases must be >= 1")
        if self.first_seed < 0:
            raise ConfigError(f"first_seed must be >= 0, got {self.first_seed!r}")
        from drarl_sumo.rl.retrain import RetrainConfig

        RetrainConfig(method="drarl", **self.retrain)  # refused now, not after the first evaluation
        known = {f"{m}:{seed}" for _, m, seed in self.all_runs()}
        unknown = [r for r in self.only if r not in known]
        if unknown:
            raise ConfigError(
                f"--only {', '.join(unknown)}: not a run of this experiment (e.g. {sorted(known)[0]})"
            )

    def suites(self, family: str) -> dict[str, Path]:
        """The four evaluations' suites (traffic is not a folder)."""
        root = Path(self.datasets)
        return {
            "suite": root / family,
            "unseen": root / f"{family}_seed2",
            "mild": root / f"{family}_mild",
        }

    def runs(self) -> list[tuple[str, str, int]]:
        """``(family, method, seed)`` of every run to train, Table III methods first."""
        runs = self.all_runs()
        if self.only:
            runs = [r for r in runs if f"{r[1]}:{r[2]}" in self.only]
        return runs

    def all_runs(self) -> list[tuple[str, str, int]]:
        """Every run of the experiment (what the report tables), ``--only`` or not."""
        out = []
        for fam in self.families:
            for seed in range(self.first_seed, self.first_seed + self.seeds):
                out.extend((fam, m, seed) for m in TABLE_METHODS)
            out.extend((fam, f"frarl:{s:g}", self.first_seed) for s in self.frarl)
        return out


def _run_dir(cfg: ExperimentConfig, family: str, method: str, seed: int) -> Path:
    return Path(cfg.out) / family / method.replace(":", "_") / f"seed{seed}"


def suite_complete(folder: Path) -> bool:
    """Whether ``drarl generate`` finished the suite in ``folder`` (all ``n`` cases accepted)."""
    report = folder / "generate.json"
    if not report.is_file():
        return False
    data = json.loads(report.read_text())
    return int(data.get("accepted", 0)) >= int(data.get("n") or 0) > 0


def check_datasets(cfg: ExperimentConfig, only: tuple[str, ...] = ("suite", "unseen", "mild")) -> None:
    """The suites the experiment needs exist (with the command that makes a missing one)."""
    for fam in cfg.families:
        for name, folder in cfg.suites(fam).items():
            if name not in only:
                continue
            if not suite_complete(folder):
                gen = fam + ("_mild" if name == "mild" else "")
                seed = 2 if name == "unseen" else 1
                command = f"drarl generate {gen} --n 100 --seed {seed} --out {folder}"
                raise ConfigError(f"missing suite {folder}: make it with `{command}`")


def training_cases(cfg: ExperimentConfig, family: str) -> list[str]:
    """The family's training case files: ``train_cases`` drawn from its suite with ``case_seed``."""
    from drarl_sumo.scenarios.labels import read_labels

    suite = cfg.suites(family)["suite"]
    labels = read_labels(suite / "labels.jsonl")
    files = sorted(str(suite / lab.file) for lab in labels)
    rng = np.random.default_rng(cfg.case_seed)
    pick = rng.choice(len(files), size=min(cfg.train_cases, len(files)), replace=False)
    return [files[i] for i in sorted(pick.tolist())]


def reasons_file(cfg: ExperimentConfig, family: str, files: list[str], progress: bool) -> Path:
    """The training cases reasoned with the shipped predictor, once (``out/<family>/reasons.jsonl``)."""
    from drarl_sumo.rl.retrain import reason_with_predictor

    path = Path(cfg.out) / family / "reasons.jsonl"
    if path.is_file():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    records = reason_with_predictor([Path(f) for f in files], None, progress=progress)
    write_text_atomic(path, "".join(json.dumps(r.to_json()) + "\n" for r in records.values()))
    return path


# ---------------------------------------------------------------------------------- evaluation
def evaluate(cfg: ExperimentConfig, family: str, policy: str, folder: Path, progress: bool) -> dict[str, Any]:
    """The four evaluations of one policy, cached in ``folder/evaluation.json`` (each part once)."""
    from drarl_sumo.rl.evaluate import evaluate_policy
    from drarl_sumo.rl.policy import load_policy
    from drarl_sumo.scenarios.generate import evaluate_suite

    folder.mkdir(parents=True, exist_ok=True)
    file = folder / "evaluation.json"
    done: dict[str, Any] = json.loads(file.read_text()) if file.is_file() else {}
    for name, suite in cfg.suites(family).items():
        if name not in done and not suite_complete(suite):
            continue  # not generated yet: evaluated on a later run of the command
        if name not in done:
            t0 = time.perf_counter()
            done[name] = evaluate_suite(policy, suite, progress=progress)
            done[name]["wall_s"] = time.perf_counter() - t0
            write_text_atomic(file, json.dumps(done, indent=1))
    if "traffic" not in done:
        net = FAMILIES[family]
        pol = load_policy(policy, net)
        t0 = time.perf_counter()
        done["traffic"] = evaluate_policy(
            pol,
            net,
            cfg.traffic_episodes,
            cfg.traffic_seed,
            env_overrides=pol.env_overrides,
            progress=progress,
        )
        done["traffic"]["wall_s"] = time.perf_counter() - t0
        write_text_atomic(file, json.dumps(done, indent=1))
    return done


def run_all(
    cfg: ExperimentConfig, *, progress: bool = True, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Every run and evaluation not yet done, then the tables and figures."""
    from dataclasses import replace

    from drarl_sumo.rl.retrain import RetrainConfig, load_cases, retrain

    check_datasets(cfg, only=("suite",))  # the training cases; the other suites when they exist
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "experiment.json", json.dumps(_cfg_json(cfg), indent=1))
    for fam in cfg.families:
        evaluate(cfg, fam, "original", out / fam / "original", progress)
        log(f"{fam}: the original policy evaluated")
    for fam, method, seed in cfg.runs():
        folder = _run_dir(cfg, fam, method, seed)
        files = training_cases(cfg, fam)
        reasons = reasons_file(cfg, fam, files, progress)
        if not (folder / "DONE").is_file():
            if not cfg.train:
                continue  # --no-train: reported when it is finished
            cases = load_cases(files, method, str(reasons))
            rcfg = RetrainConfig(method=method, frames=cfg.frames, seed=seed, out=str(folder), **cfg.retrain)
            t0 = time.perf_counter()
            resume = (folder / "ckpt.pt").is_file()
            retrain(rcfg, cases, resume=resume, progress=progress)
            write_text_atomic(
                folder / "DONE", json.dumps({"wall_s": time.perf_counter() - t0, "resumed": resume})
            )
            log(f"{fam} {method} seed {seed}: trained in {time.perf_counter() - t0:.0f} s")
        evaluate(cfg, fam, str(folder), folder, progress)
        log(f"{fam} {method} seed {seed}: evaluated")
        write_report(replace(cfg))
    return write_report(cfg)


def _cfg_json(cfg: ExperimentConfig) -> dict[str, Any]:
    from dataclasses import asdict

    return asdict(cfg)


# ---------------------------------------------------------------------------------- report
def _metrics(ev: dict[str, Any]) -> dict[str, float]:
    """The columns of one policy's evaluation."""
    s, u, m, t = ev.get("suite"), ev.get("unseen"), ev.get("mild"), ev.get("traffic")
    row: dict[str, float] = {}
    if s:
        row |= {
            "pass": s["pass_rate"],
            "collision": s["collision_rate"],
            "stuck": s["stuck_rate"],
            "timeout": s["timeout_rate"],
            "reward": s["mean_reward"],
        }
    if u:
        row |= {"unseen_pass": u["pass_rate"], "unseen_collision": u["collision_rate"]}
    if m:
        row |= {
            "mild_pass": m["pass_rate"],
            "mild_stuck": m["stuck_rate"],
            "mild_time_s": m.get("mean_pass_time_s", math.nan),
        }
    if t:
        row |= {
            "traffic_pass": t["pass_rate"],
            "traffic_collision": t["collision_rate"],
            "traffic_time_s": t.get("mean_pass_time_s", math.nan),
        }
    return row


def collect(cfg: ExperimentConfig) -> dict[str, Any]:
    """Per family: the original's metrics and each method's per-seed metrics (finished runs only)."""
    out: dict[str, Any] = {}
    root = Path(cfg.out)
    for fam in cfg.families:
        fam_out: dict[str, Any] = {"original": None, "methods": {}}
        orig = root / fam / "original" / "evaluation.json"
        if orig.is_file():
            fam_out["original"] = _metrics(json.loads(orig.read_text()))
        for _, method, seed in [r for r in cfg.all_runs() if r[0] == fam]:
            ev = _run_dir(cfg, fam, method, seed) / "evaluation.json"
            if ev.is_file():
                data = json.loads(ev.read_text())
                if {"suite", "unseen", "mild", "traffic"} <= set(data):
                    fam_out["methods"].setdefault(method, {})[str(seed)] = _metrics(data)
        out[fam] = fam_out
    return out


def _ms(values: list[float], pct: bool = True) -> str:
    vals = [v for v in values if v is not None and not math.isnan(v)]
    if not vals:
        return "-"
    k = 100.0 if pct else 1.0
    mean = float(np.mean(vals)) * k
    if len(vals) == 1:
        return f"{mean:.0f}%" if pct else f"{mean:.2f}"
    sd = float(np.std(vals, ddof=1)) * k
    return f"{mean:.0f} ± {sd:.0f}%" if pct else f"{mean:.2f} ± {sd:.2f}"


COLUMNS = (
    ("pass", True),
    ("collision", True),
    ("stuck", True),
    ("timeout", True),
    ("reward", False),
    ("unseen_pass", True),
    ("unseen_collision", True),
    ("mild_pass", True),
    ("mild_stuck", True),
    ("mild_time_s", False),
    ("traffic_pass", True),
    ("traffic_collision", True),
    ("traffic_time_s", False),
)


def table3(results: dict[str, Any]) -> str:
    """The Markdown tables: one per family, a row per method (mean ± sd over seeds)."""
    lines = []
    for fam, data in results.items():
        lines += [
            f"### {SCENARIO[fam]} (`{fam}`)",
            "",
            "| method | seeds | " + " | ".join(c for c, _ in COLUMNS) + " | paper pass / collision |",
            "|---|---|" + "---|" * len(COLUMNS) + "---|",
        ]
        if data["original"] is not None:
            o = data["original"]
            lines.append(
                "| original | - | " + " | ".join(_ms([o.get(c, math.nan)], p) for c, p in COLUMNS) + " | - |"
            )
        for method, seeds in data["methods"].items():
            rows = list(seeds.values())
            cells = [_ms([r.get(c, math.nan) for r in rows], p) for c, p in COLUMNS]
            paper = PAPER[fam].get(method)
            ptxt = f"{paper[0] * 100:.0f}% / {paper[1] * 100:.0f}%" if paper else "-"
            lines.append(f"| {method} | {len(rows)} | " + " | ".join(cells) + f" | {ptxt} |")
        lines.append("")
    return "\n".join(lines)


def median_seed(results: dict[str, Any], family: str, method: str = "drarl") -> str | None:
    """The training seed of ``method`` whose suite pass rate is the median of the finished seeds
    (the lower median for an even count; ties by seed), or None when none finished."""
    seeds = results.get(family, {}).get("methods", {}).get(method, {})
    if not seeds:
        return None
    ranked = sorted(seeds, key=lambda s: (seeds[s].get("pass", math.nan), int(s)))
    return ranked[(len(ranked) - 1) // 2]


#: What a shipped policy folder holds (copied from the run), besides COMMAND.md.
SHIPPED_FILES = ("policy.pt", "config.json", "evaluation.json", "metrics.jsonl", "learning_curve.png")

#: The issue's over-conservativeness and safety targets a shipped policy is checked against:
#: (results key, at least / at most, bound, what it means).
ROAD_CHECKS = (
    ("mild_pass", ">=", 0.95, "mild-variant pass at least 95 %"),
    ("traffic_pass", ">=", 0.98, "normal-traffic pass at least 98 %"),
    ("traffic_collision", "<=", 0.01, "normal-traffic collision at most 1 %"),
)


def _pct(value: float | None) -> str:
    """A rate as COMMAND.md writes it ("-": not measured)."""
    return "-" if value is None else f"{100 * value:.1f} %"


def _row_line(row: dict[str, Any]) -> str:
    """A results row in one line (what COMMAND.md shows)."""

    def pct(key: str) -> str:
        return _pct(row.get(key))

    return (
        f"suite pass {pct('pass')} / collision {pct('collision')}; unseen-seed suite pass "
        f"{pct('unseen_pass')}; mild pass {pct('mild_pass')} / stuck {pct('mild_stuck')}; normal "
        f"traffic pass {pct('traffic_pass')} / collision {pct('traffic_collision')}"
    )


def road_misses(row: dict[str, Any]) -> list[str]:
    """The :data:`ROAD_CHECKS` a results row misses (a missing figure counts as missed)."""
    misses = []
    for key, op, bound, text in ROAD_CHECKS:
        value = row.get(key)
        # rates are ratios of counts: a tolerance keeps 1 - 0.99 within "at most 1 %"
        ok = value is not None and (value >= bound - 1e-9 if op == ">=" else value <= bound + 1e-9)
        if not ok:
            misses.append(f"{text} (measured {_pct(value)})")
    return misses


def ship_policies(cfg: ExperimentConfig, dest: str | Path) -> dict[str, str]:
    """Copy each family's median DRARL run to ``dest/<family>/`` (what :data:`SHIPPED_FILES` lists,
    written atomically per file) with ``COMMAND.md``; returns family -> shipped seed."""
    from drarl_sumo.durable import write_bytes_atomic

    results = collect(cfg)
    shipped: dict[str, str] = {}
    for fam in cfg.families:
        seed = median_seed(results, fam)
        if seed is None:
            continue
        src = _run_dir(cfg, fam, "drarl", int(seed))
        folder = Path(dest) / fam
        folder.mkdir(parents=True, exist_ok=True)
        for name in SHIPPED_FILES:
            write_bytes_atomic(folder / name, (src / name).read_bytes())
        seeds = sorted(results[fam]["methods"]["drarl"], key=int)
        row = results[fam]["methods"]["drarl"][seed]
        command = (
            f"drarl reproduce policy-improvement --families {fam} --seeds {cfg.seeds} "
            f"--first-seed {cfg.first_seed} --frames {cfg.frames} --out {cfg.out}"
        )
        original = results[fam].get("original")
        misses = road_misses(row)
        verdict = (
            "It meets the over-conservativeness and safety targets of issue 13."
            if not misses
            else "**Not for the road**: it misses " + "; ".join(misses) + "."
        )
        write_text_atomic(
            folder / "COMMAND.md",
            f"# DRARL policy, {SCENARIO[fam]} (`{fam}`)\n\n"
            f"The median of the DRARL training seeds {', '.join(seeds)} by suite pass rate: seed {seed} "
            f"(suite pass {row.get('pass', math.nan):.2f}, collision {row.get('collision', math.nan):.2f}).\n"
            f"Made by (copied from `{src}`):\n\n    {command}\n\n"
            f"- this policy: {_row_line(row)}\n"
            + (f"- the original: {_row_line(original)}\n" if original else "")
            + f"\n{verdict}\n\n"
            f"Reproduce its row on a suite: `drarl evaluate-policy --policy drarl_sumo/assets/drarl/{fam} "
            f"--suite {cfg.suites(fam)['suite']}`\n",
        )
        shipped[fam] = seed
    return shipped


def write_report(cfg: ExperimentConfig) -> dict[str, Any]:
    """``table3.md``, ``results.json``, ``frarl.png`` and ``curves.png`` from what is finished."""
    results = collect(cfg)
    out = Path(cfg.out)
    write_text_atomic(out / "results.json", json.dumps(results, indent=1))
    write_text_atomic(out / "table3.md", table3(results))
    _plot_frarl(cfg, results, out / "frarl.png")
    _plot_curves(cfg, out / "curves.png")
    return results


def frarl_points(
    cfg: ExperimentConfig, results: dict[str, Any], family: str
) -> tuple[list[float], list[float], list[float]]:
    """The FRARL figure's points of a family: (moments before d, mean rewards, pass rates) of the
    finished fixed-moment runs (their seed is ``first_seed``)."""
    methods = results.get(family, {}).get("methods", {})
    xs, reward, passed = [], [], []
    for s in cfg.frarl:
        r = methods.get(f"frarl:{s:g}", {}).get(str(cfg.first_seed))
        if r:
            xs.append(s)
            reward.append(r["reward"])
            passed.append(r["pass"])
    return xs, reward, passed


def _plot_frarl(cfg: ExperimentConfig, results: dict[str, Any], png: Path) -> None:
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    fams = [f for f in cfg.families if results.get(f, {}).get("methods")]
    if not fams:
        return
    fig, axes = plt.subplots(2, len(fams), figsize=(5 * len(fams), 6), squeeze=False)
    for j, fam in enumerate(fams):
        methods = results[fam]["methods"]
        xs, reward, passed = frarl_points(cfg, results, fam)
        d = list(methods.get("drarl", {}).values())
        for i, (vals, key, label) in enumerate(
            ((reward, "reward", "mean reward"), (passed, "pass", "pass rate"))
        ):
            ax = axes[i, j]
            ax.plot(xs, vals, "o-", color="tab:blue", label="FRARL (fixed moment)")
            if d:
                ax.axhline(float(np.mean([r[key] for r in d])), color="tab:green", label="DRARL (found b)")
            ax.set_xlabel("fixed switch moment: seconds before d")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(f"{SCENARIO[fam]} ({fam})")
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def _plot_curves(cfg: ExperimentConfig, png: Path) -> None:
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(cfg.families), figsize=(6 * len(cfg.families), 4), squeeze=False)
    colours = {"drarl": "tab:green", "sac-replay": "tab:red", "random-reason": "tab:orange"}
    any_curve = False
    for j, fam in enumerate(cfg.families):
        ax = axes[0, j]
        for _, method, seed in [r for r in cfg.all_runs() if r[0] == fam]:
            mfile = _run_dir(cfg, fam, method, seed) / "metrics.jsonl"
            if not mfile.is_file():
                continue
            rows = [json.loads(x) for x in mfile.read_text().splitlines() if x.strip()]
            if not rows:
                continue
            any_curve = True
            colour = colours.get(method, "tab:blue")
            label = method if seed == cfg.first_seed else None
            ax.plot(
                [r["frames"] for r in rows],
                [r["pass_rate"] for r in rows],
                color=colour,
                alpha=0.7,
                label=label,
            )
        ax.set_title(f"{SCENARIO[fam]}: training episodes passed (imagination env)")
        ax.set_xlabel("env frames")
        ax.set_ylabel("pass rate (last 50 episodes)")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    if any_curve:
        fig.tight_layout()
        fig.savefig(png, dpi=100)
    plt.close(fig)
