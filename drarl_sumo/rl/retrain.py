"""``drarl retrain``: fine-tune a driving policy with SAC in the imagination env of its disengagement
cases (paper §V), or with one of the paper's baselines.

The methods differ only in the reason they use (everything else, frames, seed, SAC settings,
the forgetting guard, is the same):

- ``drarl``: the found reasons, each reason object released at ``b`` or at ``d`` (a coin per
  episode); cases reasoned ``casual`` are skipped (that is what the filter is for);
- ``sac-replay`` (the paper's "SAC"): no reasoning, every object log-replayed;
- ``random-reason``: the found reason objects, released at a moment drawn per episode;
- ``frarl:S``: the found reason objects, released at ``d - S`` seconds.

Start: the given policy *with its critics and entropy temperature* (the ``sac`` entry of its
policy file; TorchRL's ``SACLoss`` would re-initialise critics passed to it).

Forgetting guard (on for every method alike): ``offline_fraction`` of every SAC batch is drawn
from transitions of the starting policy driving in the normal traffic of the net (collected once
per run, ``offline_frames`` of them, kept in ``out/offline``), so normal driving stays in what the
critic and the actor are fitted to.

Output (``--out``): ``policy.pt`` (loads with ``drarl evaluate-policy --policy DIR``),
``config.json`` (method, policy, cases and their reasons, frames, seed, the SAC settings),
``metrics.jsonl``, ``learning_curve.png``, checkpoints for an exact ``--resume``.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from drarl_sumo.durable import fsync_tree
from drarl_sumo.errors import ConfigError
from drarl_sumo.progress import bar_disable
from drarl_sumo.rl import checks

METHODS = ("drarl", "sac-replay", "random-reason", "frarl:<seconds>")


def switch_of(method: str) -> str:
    """The imagination env's switch rule of a method.

    Raises:
        ConfigError: an unknown method.
    """
    if method == "drarl":
        return "b|d"
    if method == "sac-replay":
        return "never"
    if method == "random-reason":
        return "random"
    if method.startswith("frarl:"):
        from drarl_sumo.envs.imagination import parse_switch

        rule = "fixed:" + method.split(":", 1)[1]
        parse_switch(rule)
        return rule
    raise ConfigError(f"unknown --method {method!r} (one of {', '.join(METHODS)})")


@dataclass(frozen=True)
class RetrainConfig:
    """A fine-tuning run.

    Attributes:
        method: see :data:`METHODS`.
        frames: env frames (decisions) to collect.
        seed: seed of the run.
        out: output folder.
        policy: ``original`` or a policy file / folder to start from.
        offline_fraction: share of every batch from the starting policy's normal driving.
        offline_frames: how many such transitions are collected.
        anchor_l2: weight of the pull of the actor's correction towards the starting policy's on
            those normal-driving states (``TrainingSetup.anchor_l2``; 0: none). 1 by default: with
            5-step targets and no anchor, the fine-tuned actor went full throttle where the
            original did not and collided with the vehicle or cyclist ahead in 2-6.5 % of normal
            traffic episodes; with it, 0.5 % (tuning runs, README "The fourth round").
        frames_per_batch, utd, batch_size, buffer_size, actor_lr, lr: SAC settings of the
            fine-tuning (the buffer holds every frame of a default run).
        residual_l2: weight of the penalty on the actor's correction of its IDM prior (None:
            the starting policy's pretraining value, 10). 0.1 by default: at 10 the fine-tuned
            actions stayed within 0.07 of the original's, and at 1 the actor still accelerated
            where its fine-tuned critic asked for braking before a rush, the correction costing
            more than the critic's advantage (tuning runs, README "The third round").
        explore_scale: the actor's standard deviation is multiplied by this while frames are
            collected (``SACConfig.explore_scale``). 1 (the policy's own noise) since the reason
            objects that wait run on the ego's clock (``ImaginationEnvConfig.reason_clock``): on
            the log's clock a few tenths of a second of ego timing decided whether a replayed
            rush met the ego at all, and 0.1 was needed to keep the ego on the log's timing.
        explore_drift, explore_drift_rho: a slowly varying offset of the actor's mean while frames
            are collected (``SACConfig.explore_drift``: stationary std per action dimension,
            pre-tanh, and its correlation per decision).
        n_step: decisions each critic target sums before it bootstraps (``SACConfig.n_step``).
            5 (1.5 s) by default: a rush's collision comes 8-12 decisions after the approach that
            decides it, and one-step targets carried that back too weakly; 10 made the targets of
            older transitions too off-policy (normal traffic 13.5 % collisions), 3 helped less.
        metrics_every, checkpoint_every: frames between metrics rows / checkpoints.
        num_envs: imagination env worker processes.
        inline_env: one env in the learner's process instead (see ``SACConfig.inline_env``).
        env: ImaginationEnvConfig fields besides those copied from the policy (JSON-able).
    """

    method: str
    frames: int = 15_000
    seed: int = 0
    out: str = "runs/retrain"
    policy: str = "original"
    offline_fraction: float = 0.25
    offline_frames: int = 4_000
    anchor_l2: float = 1.0
    frames_per_batch: int = 100
    utd: float = 0.5
    batch_size: int = 256
    buffer_size: int = 100_000
    actor_lr: float = 1e-4
    lr: float = 3e-4
    residual_l2: float | None = 0.1
    explore_scale: float = 1.0
    explore_drift: tuple[float, float] = (0.0, 0.0)
    explore_drift_rho: float = 0.9
    n_step: int = 5
    metrics_every: int = 1_000
    checkpoint_every: int = 2_500
    num_envs: int = 1
    inline_env: bool = False
    env: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        switch_of(self.method)
        if self.frames <= 0 or self.offline_frames < 0:
            raise ConfigError("frames must be > 0 and offline_frames >= 0")
        if not 0.0 <= self.offline_fraction < 1.0:
            raise ConfigError(f"offline_fraction must be in [0, 1), got {self.offline_fraction!r}")
        if self.residual_l2 is not None and not (
            isinstance(self.residual_l2, int | float) and self.residual_l2 >= 0
        ):
            raise ConfigError(f"residual_l2 must be a number >= 0, got {self.residual_l2!r}")
        if not (isinstance(self.anchor_l2, int | float) and self.anchor_l2 >= 0):
            raise ConfigError(f"anchor_l2 must be a number >= 0, got {self.anchor_l2!r}")
        drift = checks.exploration(self.explore_scale, self.explore_drift, self.explore_drift_rho)
        object.__setattr__(self, "explore_drift", drift)
        checks.n_step(self.n_step)

    def to_json(self) -> dict[str, Any]:
        from dataclasses import asdict

        return asdict(self)


@dataclass(frozen=True)
class CaseSet:
    """The cases a run trains on (files, their reasons, what was skipped and why)."""

    net: str
    files: tuple[str, ...]
    training: tuple[Any, ...]  # TrainingCase
    skipped: tuple[tuple[str, str], ...] = ()  # (case_id, why)

    def describe(self) -> list[dict[str, Any]]:
        """JSON-able list of the cases used: id, file, sha256, reason."""
        out = []
        for path, tc in zip(self.files, self.training, strict=True):
            out.append(
                {
                    "case_id": tc.case.case_id,
                    "file": path,
                    "sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest(),
                    "reason": tc.reason.to_json() if tc.reason is not None else None,
                }
            )
        return out


def case_files(inputs: list[str]) -> list[Path]:
    """The ``.mcap`` files of files and folders (folders: their ``*.mcap``, sorted).

    Raises:
        ConfigError: a path that does not exist or a folder without cases.
    """
    out: list[Path] = []
    for raw in inputs:
        p = Path(raw)
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise ConfigError(f"--cases {raw}: no .mcap case in that folder")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise ConfigError(f"--cases {raw}: no such file or folder")
    return out


def load_cases(
    inputs: list[str],
    method: str,
    reasons_file: str | None = None,
    *,
    reasons: dict[str, Any] | None = None,
    predictor: str | None = None,
    progress: bool = False,
) -> CaseSet:
    """Read the cases and attach their reasons (from ``reasons_file``, ``reasons``, or the predictor).

    Raises:
        ConfigError: cases of two nets, a case without a reason in the reasons file, a reasons
            file for none of the cases, a reason naming an object the case does not have, or
            (``drarl``) no policy-failure case at all.
        CaseFormatError: an unreadable case (its path named).
    """
    from drarl_sumo.envs.imagination import TrainingCase
    from drarl_sumo.errors import DrarlError
    from drarl_sumo.mcap_io import read_case

    files = case_files(inputs)
    cases = []
    for p in files:
        try:
            cases.append(read_case(p))
        except DrarlError as err:
            raise type(err)(f"--cases {p}: {err}") from err
    nets = sorted({c.net for c in cases})
    if len(nets) > 1:
        raise ConfigError(
            f"--cases: the cases are on {len(nets)} nets ({', '.join(nets)}): give one net's cases"
        )
    ids = [c.case_id for c in cases]
    if len(set(ids)) != len(ids):
        raise ConfigError("--cases: a case is given twice")
    records = _records(method, ids, files, reasons, reasons_file, predictor, progress)
    training, kept_files, skipped = [], [], []
    for path, case in zip(files, cases, strict=True):
        rec = records.get(case.case_id)
        if method == "drarl" and rec is not None and rec.verdict == "casual":
            skipped.append((case.case_id, "reasoned casual: no policy failure to learn from"))
            continue
        try:
            training.append(TrainingCase(case, rec))
        except ConfigError as err:
            raise ConfigError(f"--reasons: {err}") from err
        kept_files.append(str(path))
    if not training:
        raise ConfigError("every given case was reasoned casual: there is nothing for drarl to learn from")
    return CaseSet(nets[0], tuple(kept_files), tuple(training), tuple(skipped))


def _records(
    method: str,
    ids: list[str],
    files: list[Path],
    reasons: dict[str, Any] | None,
    reasons_file: str | None,
    predictor: str | None,
    progress: bool,
) -> dict[str, Any]:
    """case_id -> ReasonRecord of the given cases (none for ``sac-replay``: it uses no reasoning)."""
    from drarl_sumo.reasons import read_reasons

    if method == "sac-replay":
        return {}
    if reasons is not None:
        return reasons
    if reasons_file is None:
        return reason_with_predictor(files, predictor, progress=progress)
    records = read_reasons(reasons_file)
    missing = [i for i in ids if i not in records]
    if len(missing) == len(ids):
        raise ConfigError(f"--reasons {reasons_file} holds none of the given cases (e.g. {ids[0]})")
    if missing:
        raise ConfigError(f"--reasons {reasons_file} has no reason for case {missing[0]}")
    return records


def reason_with_predictor(
    files: list[Path], predictor: str | None, *, progress: bool = False
) -> dict[str, Any]:
    """Reason case files with the shipped (or given) predictor: case_id -> ReasonRecord."""
    from tqdm import tqdm

    from drarl_sumo.reasoning.cvae import load_predictor
    from drarl_sumo.reasoning.reason import reason_files
    from drarl_sumo.reasoning.shipped import resolve_predictor

    model = load_predictor(resolve_predictor(predictor))
    out: dict[str, Any] = {}
    for path, result, _ in tqdm(
        reason_files(files, model),
        total=len(files),
        desc="reasoning",
        unit="case",
        disable=bar_disable(progress),
    ):
        if isinstance(result, Exception):
            raise ConfigError(f"--cases {path}: {result}")
        out[result.case_id] = result.record()
    return out


# ------------------------------------------------------------------------------ env factory
@dataclass(frozen=True)
class ImaginationEnvFactory:
    """The imagination env of a worker: case files, their reasons as JSON, the env config as JSON
    (picklable, so that spawned workers rebuild it)."""

    net: str
    files: tuple[str, ...]
    reasons: tuple[dict[str, Any] | None, ...]
    env_overrides: dict[str, Any]
    env: dict[str, Any]

    def __call__(self, worker: int) -> Any:
        from drarl_sumo.envs.imagination import ImaginationEnv, ImaginationEnvConfig, TrainingCase
        from drarl_sumo.mcap_io import read_case
        from drarl_sumo.reasons import ReasonRecord

        cfg = ImaginationEnvConfig.from_policy(self.net, self.env_overrides, **self.env)
        cases = [
            TrainingCase(read_case(f), ReasonRecord.from_json(r) if r is not None else None)
            for f, r in zip(self.files, self.reasons, strict=True)
        ]
        return ImaginationEnv(cfg, cases)


def _base_sac_config(policy_path: Path) -> dict[str, Any]:
    """The SAC settings the policy was trained with (its folder's ``config.json``), or {}."""
    cfg_file = policy_path.parent / "config.json"
    if not cfg_file.is_file():
        return {}
    data = json.loads(cfg_file.read_text())
    return dict(data.get("sac", data))


# ------------------------------------------------------------------------------ the run
def retrain(
    cfg: RetrainConfig,
    cases: CaseSet,
    *,
    resume: bool = False,
    progress: bool = True,
    on_metrics: Callable[[dict[str, Any]], None] | None = None,
    on_checkpoint: Callable[[int], None] | None = None,
) -> Path:
    """Fine-tune ``cfg.policy`` in the imagination env of ``cases``; returns the output folder.

    ``on_metrics`` / ``on_checkpoint``: as :func:`drarl_sumo.rl.sac.main`'s (a trainer reports
    progress and hands every checkpoint in with them).

    Raises:
        ConfigError: a policy of another net, a policy file without its SAC state, a resume
            whose configuration differs.
    """
    from drarl_sumo.rl.policy import load_policy
    from drarl_sumo.rl.sac import SACConfig, TrainingSetup
    from drarl_sumo.rl.sac import main as sac_main

    policy = load_policy(cfg.policy, cases.net)
    if policy.sac_state is None:
        raise ConfigError(
            f"policy {policy.path} carries no SAC state (critics, log_alpha): it cannot be fine-tuned; "
            "re-make it with drarl pretrain"
        )
    base = _base_sac_config(policy.path)
    sac_cfg = SACConfig(
        net=cases.net,
        frames=cfg.frames,
        seed=cfg.seed,
        out=cfg.out,
        num_envs=cfg.num_envs,
        inline_env=cfg.inline_env,
        frames_per_batch=cfg.frames_per_batch,
        init_random_frames=0,
        critic_prefit_updates=0,
        utd=cfg.utd,
        batch_size=cfg.batch_size,
        buffer_size=cfg.buffer_size,
        hidden=tuple(policy.meta["hidden"]),
        lr=cfg.lr,
        actor_lr=cfg.actor_lr,
        gamma=float(base.get("gamma", 0.98)),
        tau=float(base.get("tau", 0.005)),
        residual_l2=float(base.get("residual_l2", 10.0)) if cfg.residual_l2 is None else cfg.residual_l2,
        metrics_every=cfg.metrics_every,
        checkpoint_every=cfg.checkpoint_every,
        history=False,
        env_overrides=policy.env_overrides,
        explore_scale=cfg.explore_scale,
        explore_drift=cfg.explore_drift,
        explore_drift_rho=cfg.explore_drift_rho,
        n_step=cfg.n_step,
    )
    factory = ImaginationEnvFactory(
        net=cases.net,
        files=cases.files,
        reasons=tuple(tc.reason.to_json() if tc.reason is not None else None for tc in cases.training),
        env_overrides=policy.env_overrides,
        env={**cfg.env, "switch": switch_of(cfg.method)},
    )
    run_config = {
        **cfg.to_json(),
        "policy_file": str(policy.path),
        "net": cases.net,
        "switch": switch_of(cfg.method),
        "cases": cases.describe(),
        "skipped": [{"case_id": c, "why": w} for c, w in cases.skipped],
        "sac": sac_cfg.to_json(),
    }
    out = Path(cfg.out)
    if not resume and (out / "ckpt.pt").exists():
        raise ConfigError(f"{out} already holds a training run: use --resume or another --out")
    out.mkdir(parents=True, exist_ok=True)
    offline = None
    if cfg.offline_fraction > 0 and cfg.offline_frames > 0:
        offline = normal_driving(
            sac_cfg, policy.sac_state, cfg.offline_frames, out / "offline", progress=progress
        )
    setup = TrainingSetup(
        env_factory=factory,
        warm_start=policy.sac_state,
        offline=offline,
        offline_fraction=cfg.offline_fraction,
        anchor_l2=cfg.anchor_l2,
        run_config=run_config,
        title=f"retrain {cfg.method} ({cases.net}, {len(cases.training)} cases)",
    )
    return sac_main(
        sac_cfg,
        setup=setup,
        resume=resume,
        progress=progress,
        on_metrics=on_metrics,
        on_checkpoint=on_checkpoint,
    )


def normal_driving(
    sac_cfg: Any, sac_state: dict[str, Any], frames: int, folder: Path, *, progress: bool
) -> Any:
    """A replay buffer of ``frames`` transitions of the starting policy (stochastic, as SAC collects)
    in the net's normal traffic; collected once and kept in ``folder`` (written whole or not at all)."""
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from drarl_sumo.rl.sac import (
        TrafficEnvFactory,
        build_learner,
        make_collector,
        make_environment,
        n_step_transitions,
        transition_keys,
    )

    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(frames))  # sampled with explicit sizes
    if (folder / "DONE").is_file():
        rb.loads(folder)
        return rb
    factory = TrafficEnvFactory(sac_cfg.net, dict(sac_cfg.env_overrides))
    actor, loss, *_ = build_learner(sac_cfg, factory)
    loss.load_state_dict(sac_state)
    # the normal traffic's seeds are apart from the run's imagination seeds
    env_cfg = replace(sac_cfg, seed=sac_cfg.seed + 7_000_000)
    collector = make_collector(make_environment(env_cfg, factory), actor, sac_cfg.frames_per_batch, frames)
    from tqdm import tqdm

    bar = tqdm(total=frames, unit="frame", desc="normal driving", disable=bar_disable(progress))
    try:
        for batch in collector:
            stored = n_step_transitions(batch, sac_cfg.n_step, sac_cfg.gamma).reshape(-1)
            rb.extend(stored.select(*transition_keys(sac_cfg.n_step)))
            bar.update(batch.numel())
    finally:
        bar.close()
        collector.shutdown()
    tmp = folder.with_name(folder.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    rb.dumps(tmp)
    (tmp / "DONE").write_text(f"{len(rb)}\n")
    fsync_tree(tmp)
    if folder.exists():
        shutil.rmtree(folder)
    tmp.rename(folder)
    return rb
