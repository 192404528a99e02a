"""Soft Actor-Critic with TorchRL: the recipe that pretrains the original driving policy.

``main(cfg)`` reads as the algorithm: make the environments (SUMO in worker processes), the actor
and twin critics, the SAC loss with target critics, the replay buffer and the collector; then
collect a batch, store it, update ``utd * frames_per_batch`` times, log, checkpoint, repeat.

The environment comes from an *env factory* (worker index -> gymnasium env, picklable: the
workers are spawned processes): :class:`TrafficEnvFactory` for pretraining, the imagination env's
factory for fine-tuning (:mod:`drarl_sumo.rl.retrain`), which also warm-starts the whole SAC state
from a policy file and mixes the original's transitions into every batch.

A checkpoint (``ckpt.pt`` + the replay buffer in the folder it names, ``buffer-<frames>/``) holds
everything needed to resume: network and target weights, ``log_alpha``, the optimisers, the frame
and episode counters and the RNG states; ``config.json`` beside it is the resolved configuration.
The buffer is written to a new folder first and ``ckpt.pt`` is replaced atomically afterwards
(:mod:`drarl_sumo.durable`), so a crash at any moment leaves the previous pair or the new one,
never a checkpoint with another checkpoint's buffer. Checkpoints load with
``torch.load(..., weights_only=True)``.
"""

from __future__ import annotations

import functools
import io
import json
import logging
import random
import shutil
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from drarl_sumo.durable import fsync_tree, write_bytes_atomic, write_text_atomic
from drarl_sumo.envs.common import OUTCOMES, outcome_rates
from drarl_sumo.errors import ConfigError
from drarl_sumo.progress import bar_disable
from drarl_sumo.rl import checks
from drarl_sumo.rl.prior import PRIOR_VERSION

log = logging.getLogger(__name__)

#: Info keys copied from the gymnasium env into the TorchRL tensordicts.
INFO_KEYS = ("r_e", "r_p", "r_c", *OUTCOMES)


#: Options of earlier versions and the one value each may still hold (None: any; behaviour
#: cloning only ran with ``bc_updates > 0``, so its weight and decay are moot at 0).
_RETIRED_OPTIONS: dict[str, Any] = {
    "actor": "residual",
    "warmup_policy": "idm",
    "bc_updates": 0,
    "bc_weight": None,
    "bc_decay_frames": None,
}


@dataclass(frozen=True)
class SACConfig:
    """Pretraining configuration (all budgets in env frames = decisions).

    Attributes:
        net: shipped network to train on.
        frames: total env frames to collect.
        seed: seed of torch, numpy and the env seeds.
        out: output folder (checkpoints, metrics, plots, history).
        num_envs: SUMO worker processes (TorchRL ParallelEnv).
        frames_per_batch: frames collected between update phases.
        init_random_frames: frames of warm-up before SAC acts: the behaviour prior of
            :mod:`drarl_sumo.rl.prior` drives them, with noise.
        utd: gradient updates per collected frame.
        batch_size: replay sample size.
        buffer_size: replay capacity [frames].
        hidden: MLP widths of actor and critics.
        lr: Adam learning rate of the critics and the temperature.
        gamma: discount per decision.
        n_step: decisions each critic target sums before it bootstraps (1: TD(0), as in
            pretraining; see :func:`n_step_transitions`).
        tau: target-critic soft update rate.
        alpha_init: initial entropy temperature.
        metrics_every: frames between metrics lines.
        checkpoint_every: frames between checkpoints.
        residual_l2: weight of the penalty on the actor's correction of its prior (the actor's mean
            action is the IDM prior's plus a learned correction,
            :class:`~drarl_sumo.rl.prior.PriorResidualNet`; see :func:`sac_update`).
        actor_lr: Adam learning rate of the actor (slower than the critics: the critic must learn
            the consequences of new actions before the actor follows it).
        critic_prefit_updates: critic-only gradient steps on the warm-up data before the actor
            learns (so the first actor updates follow a critic that has seen good drives).
        history: record every episode's trajectories (the paper's data D) under ``out/history``.
        torch_threads: intra-op threads of the learner.
        inline_env: run a single env (``num_envs = 1``) in the learner's process (TorchRL
            ``SerialEnv``) instead of a worker process: no worker start-up (tests), but SUMO and
            the learner then share one core.
        explore_scale: the actor's standard deviation is multiplied by this while frames are
            collected (the loss, the critics' targets and the saved policy use the actor as it
            is). 1 in pretraining; fine-tuning in a replayed case needs less: see
            :mod:`drarl_sumo.rl.retrain`.
        explore_drift: stationary standard deviation (pre-tanh, per action dimension) of a slowly
            varying offset added to the actor's mean while frames are collected, an AR(1)
            (discrete Ornstein-Uhlenbeck) process; (0, 0) = none, as in pretraining. Independent
            per-decision noise averages out within a second, so it never tries braking over
            several seconds; the drift does (fine-tuning, :mod:`drarl_sumo.rl.retrain`).
        explore_drift_rho: the drift's correlation from one decision to the next (0.9: about 3 s
            at 0.3 s per decision).
        env_overrides: TrafficEnvConfig fields to override (JSON-able).
    """

    net: str
    frames: int = 100_000
    seed: int = 0
    out: str = "runs/pretrain"
    num_envs: int = 1
    frames_per_batch: int = 200
    init_random_frames: int = 10_000
    utd: float = 0.5
    batch_size: int = 256
    buffer_size: int = 300_000
    hidden: tuple[int, ...] = (128, 128)
    lr: float = 3e-4
    gamma: float = 0.98
    n_step: int = 1
    tau: float = 0.005
    alpha_init: float = 0.02
    metrics_every: int = 3_000
    checkpoint_every: int = 15_000
    critic_prefit_updates: int = 3_000
    residual_l2: float = 10.0
    actor_lr: float = 1e-4
    history: bool = True
    torch_threads: int = 1
    inline_env: bool = False
    explore_scale: float = 1.0
    explore_drift: tuple[float, float] = (0.0, 0.0)
    explore_drift_rho: float = 0.9
    env_overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        drift = checks.exploration(
            self.explore_scale, self.explore_drift, self.explore_drift_rho, "SACConfig."
        )
        object.__setattr__(self, "explore_drift", drift)
        checks.n_step(self.n_step, "SACConfig.")
        for name in ("frames", "num_envs", "frames_per_batch", "batch_size", "buffer_size"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"SACConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.frames_per_batch % self.num_envs:
            raise ConfigError(f"frames_per_batch ({self.frames_per_batch}) must be a multiple of num_envs")
        if self.utd <= 0:
            raise ConfigError(f"SACConfig.utd must be > 0, got {self.utd!r}")
        if self.init_random_frames < 0 or self.critic_prefit_updates < 0:
            raise ConfigError("SACConfig.init_random_frames and critic_prefit_updates must be >= 0")

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        d["explore_drift"] = list(self.explore_drift)
        return d

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> SACConfig:
        """The config of a ``config.json``; files written before the unused options were dropped
        load as long as those options held the one behaviour that is left."""
        data = dict(data)
        for key, only in _RETIRED_OPTIONS.items():
            if key in data:
                value = data.pop(key)
                if only is not None and value != only:
                    raise ConfigError(
                        f"SACConfig.{key} = {value!r} is no longer supported (only {only!r} is left)"
                    )
        known = set(cls.__dataclass_fields__)
        unknown = set(data) - known
        if unknown:
            raise ConfigError(f"unknown SACConfig fields: {sorted(unknown)}")
        if "hidden" in data:
            data["hidden"] = tuple(data["hidden"])
        return cls(**data)


# ------------------------------------------------------------------------- environment
#: An env factory: worker index -> a fresh gymnasium env (picklable: it runs in spawned workers).
EnvFactory = Callable[[int], Any]


@dataclass(frozen=True)
class TrafficEnvFactory:
    """The pretraining traffic env of a worker (with its history sink when ``history_dir`` is set).

    Attributes:
        net: shipped network.
        env_overrides: TrafficEnvConfig fields (JSON-able).
        history_dir: where each worker writes the episodes' history (None: no history).
    """

    net: str
    env_overrides: dict[str, Any] = field(default_factory=dict)
    history_dir: str | None = None

    def __call__(self, worker: int) -> Any:
        from drarl_sumo.envs.traffic import TrafficEnv, TrafficEnvConfig

        sink = None
        if self.history_dir is not None:
            from drarl_sumo.envs.history_sink import HistorySink

            sink = HistorySink(Path(self.history_dir), worker=worker)
        return TrafficEnv(TrafficEnvConfig.from_overrides(self.net, self.env_overrides), on_episode_end=sink)


def traffic_factory(cfg: SACConfig, *, history: bool | None = None) -> TrafficEnvFactory:
    """The pretraining env factory of ``cfg`` (history under ``cfg.out/history`` if asked)."""
    keep = cfg.history if history is None else history
    return TrafficEnvFactory(
        cfg.net, dict(cfg.env_overrides), str(Path(cfg.out) / "history") if keep else None
    )


def make_torchrl_env(factory: EnvFactory, worker: int, seed: int | None = None):
    """One TorchRL env (GymWrapper + InitTracker + RewardSum), seeded; importable for spawn workers."""
    from torchrl.data import Unbounded
    from torchrl.envs import Compose, GymWrapper, InitTracker, RewardSum, TransformedEnv
    from torchrl.envs.gym_like import default_info_dict_reader

    env = GymWrapper(factory(worker))
    spec = {k: Unbounded((), dtype=torch.bool if k in OUTCOMES else torch.float32) for k in INFO_KEYS}
    reader = default_info_dict_reader(list(INFO_KEYS), spec=spec)
    env.set_info_dict_reader(reader)
    env = TransformedEnv(env, Compose(InitTracker(), RewardSum()))
    if seed is not None:
        env.set_seed(seed)
    return env


def make_environment(cfg: SACConfig, factory: EnvFactory, *, seed_offset: int = 0):
    """``cfg.num_envs`` SUMO worker processes behind a TorchRL ParallelEnv (or, with
    ``inline_env`` and one env, that env in this process)."""
    from torchrl.envs import ParallelEnv, SerialEnv

    factories = [
        functools.partial(make_torchrl_env, factory, w, cfg.seed * 1000 + seed_offset + w)
        for w in range(cfg.num_envs)
    ]
    if cfg.inline_env and cfg.num_envs == 1:
        return SerialEnv(1, factories)
    return ParallelEnv(cfg.num_envs, factories, mp_start_method="spawn")


# ---------------------------------------------------------------------------- networks
def make_sac_agent(
    obs_dim: int, action_spec: Any, hidden: tuple[int, ...], prior: nn.Module
) -> tuple[nn.Module, nn.Module]:
    """Actor ``pi(a|s)`` (tanh-Gaussian) and critic ``Q(s, a)`` as TorchRL modules.

    The actor's mean is the prior's action plus a learned correction
    (:class:`~drarl_sumo.rl.prior.PriorResidualNet`).
    """
    from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

    from drarl_sumo.rl.prior import PriorResidualNet

    actor_net = PriorResidualNet(obs_dim, action_spec.shape[-1], hidden, prior)
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=False,
    )
    qvalue = ValueOperator(
        MLP(
            in_features=obs_dim + action_spec.shape[-1],
            out_features=1,
            num_cells=list(hidden),
            activation_class=nn.ReLU,
        ),
        in_keys=["observation", "action"],
    )
    return actor, qvalue


class _CollectionNoise(nn.Module):
    """An actor network whose ``scale`` output is multiplied by ``factor`` and whose ``loc`` gets
    an AR(1) drift of stationary std ``drift`` (same parameters; the drift's state lives here, one
    row per env of the batch, and carries across episodes: harmless for off-policy SAC)."""

    def __init__(
        self,
        net: nn.Module,
        factor: float,
        drift: tuple[float, float] = (0.0, 0.0),
        rho: float = 0.9,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.net, self.factor = net, float(factor)
        self.drift_std = torch.tensor(drift, dtype=torch.float32)
        self.drifts = bool((self.drift_std > 0).any())
        self.rho = float(rho)
        self._gen = torch.Generator().manual_seed(int(seed))
        self._drift: torch.Tensor | None = None

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, scale = self.net(observation)
        if self.drifts:
            loc = loc + self._next_drift(loc.shape).to(loc.dtype)
        return loc, scale * self.factor

    def _next_drift(self, shape: torch.Size) -> torch.Tensor:
        noise = torch.randn(shape, generator=self._gen) * self.drift_std
        if self._drift is None or self._drift.shape != shape:
            self._drift = noise  # start in the stationary distribution
        else:
            self._drift = self.rho * self._drift + (1.0 - self.rho**2) ** 0.5 * noise
        return self._drift


def collection_actor(
    actor: nn.Module,
    factor: float,
    drift: tuple[float, float] = (0.0, 0.0),
    rho: float = 0.9,
    seed: int = 0,
) -> nn.Module:
    """The policy that collects frames: ``actor`` itself, or (``factor != 1`` or a drift) the
    same network with its standard deviation times ``factor`` and its mean offset by the
    drift (sharing the parameters, so it follows every update of ``actor``)."""
    if factor == 1.0 and not any(d > 0 for d in drift):
        return actor
    from torchrl.modules import ProbabilisticActor, TanhNormal

    net = actor.module[0].module  # ProbabilisticActor > TensorDictModule > PriorResidualNet
    spec = actor.spec.get("action", actor.spec)
    explorer = _CollectionNoise(net, factor, drift, rho, seed)
    return ProbabilisticActor(
        TensorDictModule(explorer, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
        return_log_prob=False,
    )


def make_loss_module(cfg: SACConfig, actor: nn.Module, qvalue: nn.Module):
    """SAC loss (twin critics, delayed targets) and its soft target updater."""
    from torchrl.objectives import SACLoss, SoftUpdate

    loss = SACLoss(
        actor_network=actor,
        qvalue_network=qvalue,
        num_qvalue_nets=2,
        loss_function="l2",
        delay_actor=False,
        delay_qvalue=True,
        alpha_init=cfg.alpha_init,
    )
    loss.make_value_estimator(gamma=cfg.gamma)
    return loss, SoftUpdate(loss, tau=cfg.tau)


def make_optimizers(cfg: SACConfig, loss: nn.Module) -> dict[str, torch.optim.Optimizer]:
    """One Adam each for actor, critics and temperature."""
    return {
        "actor": torch.optim.Adam(list(loss.actor_network_params.flatten_keys().values()), lr=cfg.actor_lr),
        "critic": torch.optim.Adam(list(loss.qvalue_network_params.flatten_keys().values()), lr=cfg.lr),
        "alpha": torch.optim.Adam([loss.log_alpha], lr=cfg.lr),
    }


def make_replay_buffer(cfg: SACConfig):
    """Uniform replay over the most recent ``buffer_size`` frames.

    No batch size is fixed here: every ``sample`` names its own (a mixed batch draws two sizes,
    and a size given at both places makes TorchRL warn at every draw).
    """
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    return TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size))


def make_collector(
    env: Any, policy: nn.Module, frames_per_batch: int, frames: int, init_random_frames: int = 0
):
    """TorchRL 0.15 ``Collector`` of ``frames`` frames from ``env`` with ``policy``."""
    from torchrl.collectors import Collector

    return Collector(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=frames,
        init_random_frames=init_random_frames,
    )


def make_prior(
    net: str, env_overrides: dict[str, Any], noise_std: float = 0.0, version: str = PRIOR_VERSION
) -> nn.Module:
    """The IDM behaviour prior (of a given behaviour version) for an env configuration."""
    from drarl_sumo.envs.traffic import TrafficEnvConfig
    from drarl_sumo.rl.prior import IDMPrior

    env_cfg = TrafficEnvConfig.from_overrides(net, env_overrides)
    return IDMPrior(env_cfg.observation, env_cfg.action, noise_std=noise_std, version=version)


def make_warmup_policy(cfg: SACConfig) -> nn.Module:
    """The policy that fills the buffer before SAC acts: the IDM prior with exploration noise."""
    from drarl_sumo.rl.prior import IDMPrior

    prior = make_prior(cfg.net, cfg.env_overrides, noise_std=IDMPrior().noise_std)
    return TensorDictModule(prior, in_keys=["observation"], out_keys=["action"])


# ------------------------------------------------------------------------ checkpoints
def _rng_state() -> dict[str, Any]:
    return {
        "torch": torch.get_rng_state(),
        "numpy": json.dumps(_np_state_to_json(np.random.get_state())),  # noqa: NPY002 - the global RNG is what we save
        "python": json.dumps(_py_state_to_json(random.getstate())),
    }


def _np_state_to_json(state: tuple) -> list:
    return [state[0], state[1].tolist(), int(state[2]), int(state[3]), float(state[4])]


def _py_state_to_json(state: tuple) -> list:
    return [state[0], list(state[1]), state[2]]


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = json.loads(state["numpy"])
    np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))  # noqa: NPY002
    p = json.loads(state["python"])
    random.setstate((p[0], tuple(p[1]), p[2]))


@dataclass
class TrainState:
    """Counters that a checkpoint carries (``collect_s`` / ``update_s``: wall time spent waiting
    for the collector's batches / in SAC updates)."""

    frames: int = 0
    episodes: int = 0
    updates: int = 0
    wall_s: float = 0.0
    collect_s: float = 0.0
    update_s: float = 0.0


def save_checkpoint(
    out: Path, loss: nn.Module, optims: dict[str, torch.optim.Optimizer], rb: Any, state: TrainState
) -> Path:
    """Write ``out/ckpt.pt`` and the replay buffer it names (see the module docstring).

    The buffer goes to a folder of its own (``buffer-<frames>``), fsynced, before ``ckpt.pt``
    is replaced atomically; the previous buffer is removed only after that.
    """
    out.mkdir(parents=True, exist_ok=True)
    name = f"buffer-{state.frames:09d}"
    folder = out / name
    if folder.exists():  # left by a crash before its checkpoint landed
        shutil.rmtree(folder)
    rb.dumps(folder)
    fsync_tree(folder)
    payload = {
        "loss": loss.state_dict(),
        "optimizers": {k: o.state_dict() for k, o in optims.items()},
        "counters": asdict(state),
        "rng": _rng_state(),
        "buffer": name,
    }
    blob = io.BytesIO()
    torch.save(payload, blob)
    write_bytes_atomic(out / "ckpt.pt", blob.getvalue())
    for old in out.glob("buffer*"):
        if old.name != name and old.is_dir():
            shutil.rmtree(old)
    return out / "ckpt.pt"


def load_checkpoint(
    out: Path, loss: nn.Module, optims: dict[str, torch.optim.Optimizer], rb: Any
) -> TrainState:
    """Restore everything :func:`save_checkpoint` wrote."""
    payload = torch.load(out / "ckpt.pt", weights_only=True)
    loss.load_state_dict(payload["loss"])
    for k, o in optims.items():
        o.load_state_dict(payload["optimizers"][k])
    rb.loads(out / str(payload.get("buffer", "buffer")))  # "buffer": checkpoints of earlier versions
    _set_rng_state(payload["rng"])
    return TrainState(**payload["counters"])


# ----------------------------------------------------------------------------- policy
def actor_state(actor: nn.Module) -> dict[str, torch.Tensor]:
    """The actor's weights (for shipping)."""
    return {k: v.detach().clone() for k, v in actor.state_dict().items()}


def save_policy(
    path: Path,
    cfg: SACConfig,
    actor: nn.Module,
    obs_dim: int,
    extra: dict[str, Any] | None = None,
    loss: nn.Module | None = None,
) -> Path:
    """A small deployable policy file: actor weights + what is needed to rebuild it.

    With ``loss`` the file also carries the whole SAC state (``sac``: actor, twin critics, target
    critics and ``log_alpha``), so that it can be fine-tuned: TorchRL's ``SACLoss`` re-initialises
    the critics it is given, so an actor-only file cannot warm-start SAC.
    """
    meta = {
        "net": cfg.net,
        "hidden": list(cfg.hidden),
        "obs_dim": obs_dim,
        "env_overrides": dict(cfg.env_overrides),
        "actor": "residual",
        "prior": PRIOR_VERSION,
        **(extra or {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    payload: dict[str, Any] = {"actor": actor_state(actor), "meta": json.dumps(meta)}
    if loss is not None:
        payload["sac"] = {k: v.detach().clone() for k, v in loss.state_dict().items()}
    blob = io.BytesIO()
    torch.save(payload, blob)
    return write_bytes_atomic(path, blob.getvalue())


# ------------------------------------------------------------------------------ metrics
def plot_learning_curve(metrics_file: Path, out_png: Path, title: str | None = None) -> None:
    """Episode reward and outcome rates over frames, from ``metrics.jsonl``."""
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in metrics_file.read_text().splitlines() if line.strip()]
    if not rows:
        return
    f = [r["frames"] for r in rows]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    a1.plot(f, [r["episode_reward"] for r in rows], color="tab:blue")
    a1.set_ylabel("mean episode reward")
    a1.grid(alpha=0.3)
    for key, colour in (
        ("pass_rate", "tab:green"),
        ("collision_rate", "tab:red"),
        ("stuck_rate", "tab:orange"),
        ("timeout_rate", "tab:gray"),
    ):
        a2.plot(f, [r[key] for r in rows], label=key, color=colour)
    a2.set_ylabel("rate (recent episodes)")
    a2.set_xlabel("env frames")
    a2.set_ylim(-0.02, 1.02)
    a2.legend(fontsize=8)
    a2.grid(alpha=0.3)
    fig.suptitle(title or f"SAC pretraining: {rows[-1].get('net', '')}")
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)


def _episode_stats(batch: TensorDict) -> tuple[list[float], list[str]]:
    """Rewards and outcomes of the episodes that ended in a collected batch."""
    nxt = batch["next"]
    done = nxt["done"].reshape(-1)
    if not bool(done.any()):
        return [], []
    rewards = nxt["episode_reward"].reshape(-1)[done].tolist()
    flags = {k: nxt[k].reshape(-1)[done] for k in OUTCOMES}
    return rewards, [next((k for k in OUTCOMES if bool(flags[k][j])), "timeout") for j in range(len(rewards))]


class MetricsLog:
    """Recent-episode statistics, one ``metrics.jsonl`` row per call, and the learning curve."""

    def __init__(
        self, out: Path, net: str, state: TrainState, window: int = 50, title: str | None = None
    ) -> None:
        self.title = title
        self.file = out / "metrics.jsonl"
        self.png = out / "learning_curve.png"
        self.net = net
        self.rewards: deque[float] = deque(maxlen=window)
        self.outcomes: deque[str] = deque(maxlen=window)
        self.losses: dict[str, list[float]] = {"loss_actor": [], "loss_qvalue": [], "loss_alpha": []}
        self._t, self._frames = time.perf_counter(), state.frames

    def add_batch(self, batch: TensorDict) -> int:
        """Count the episodes that ended in ``batch``; returns how many."""
        rewards, outcomes = _episode_stats(batch)
        self.rewards.extend(rewards)
        self.outcomes.extend(outcomes)
        return len(outcomes)

    def add_losses(self, ld: TensorDict) -> None:
        for key, values in self.losses.items():
            values.append(float(ld[key].detach()))

    def write(self, state: TrainState, alpha: float, elapsed_s: float) -> dict[str, Any]:
        """Append one row, redraw the curve, reset the loss accumulators."""
        now = time.perf_counter()
        row = {
            "frames": state.frames,
            "episodes": state.episodes,
            "updates": state.updates,
            "net": self.net,
            "episode_reward": float(np.mean(self.rewards)) if self.rewards else float("nan"),
            **outcome_rates(list(self.outcomes)),
            **{k: float(np.mean(v)) if v else float("nan") for k, v in self.losses.items()},
            "alpha": alpha,
            "frames_per_s": (state.frames - self._frames) / max(now - self._t, 1e-9),
            "elapsed_s": elapsed_s,
            "collect_s": state.collect_s,
            "update_s": state.update_s,
        }
        with self.file.open("a") as fh:
            fh.write(json.dumps(row) + "\n")
        plot_learning_curve(self.file, self.png, self.title)
        for values in self.losses.values():
            values.clear()
        self._t, self._frames = now, state.frames
        return row


def residual_penalty(actor: Any, batch: TensorDict) -> torch.Tensor:
    """Mean squared correction ``delta(s)`` of a residual actor (0 for a plain MLP actor)."""
    net = residual_net(actor)
    return torch.zeros(()) if net is None else net.delta(batch["observation"]).pow(2).mean()


def residual_net(actor: Any) -> Any:
    """The :class:`~drarl_sumo.rl.prior.PriorResidualNet` inside an actor (None for a plain MLP)."""
    from drarl_sumo.rl.prior import PriorResidualNet

    return next((m for m in actor.modules() if isinstance(m, PriorResidualNet)), None)


class AnchorPenalty:
    """The pull of the actor's correction towards a fixed (starting) actor's on the states of the
    offline rows of a mixed batch: ``weight * mean((delta(s) - delta_0(s))^2)`` over the last
    ``rows`` of the batch (:func:`sample_batch` puts the offline part last).

    A forgetting guard on the actor itself: the offline transitions keep the critic fitted to
    normal driving, this keeps the actor's normal driving where it was while it changes freely in
    the imagination states. (The residual penalty pulls towards the IDM prior, not towards the
    starting policy.)
    """

    def __init__(self, start: Any, weight: float, rows: int) -> None:
        import copy

        self.start = copy.deepcopy(residual_net(start)).requires_grad_(False)
        self.weight, self.rows = float(weight), int(rows)

    @classmethod
    def of(cls, setup: TrainingSetup, batch_size: int, actor: Any) -> AnchorPenalty | None:
        """The anchor a run's setup asks for (None: no offline rows or no weight)."""
        rows = round(batch_size * setup.offline_fraction)
        if not (setup.mixing and setup.anchor_l2 > 0 and rows > 0):
            return None
        return cls(actor, setup.anchor_l2, rows)

    def __call__(self, actor: Any, batch: TensorDict) -> torch.Tensor:
        obs = batch["observation"][-self.rows :]
        with torch.no_grad():
            anchor = self.start.delta(obs)
        return self.weight * (residual_net(actor).delta(obs) - anchor).pow(2).mean()


def sac_update(
    loss: Any,
    target: Any,
    optims: dict[str, torch.optim.Optimizer],
    batch: TensorDict,
    residual_l2: float = 0.0,
    anchor: AnchorPenalty | None = None,
) -> TensorDict:
    """One SAC gradient step on actor, critics and temperature, then the target-critic update.

    ``residual_l2 > 0`` adds ``residual_l2 * mean(delta^2)`` (keeps the residual actor near its
    prior unless the critic finds a clearly better action); ``anchor`` adds its penalty
    (:class:`AnchorPenalty`).
    """
    ld = loss(batch)
    total = ld["loss_actor"] + ld["loss_qvalue"] + ld["loss_alpha"]
    if residual_l2 > 0:
        total = total + residual_l2 * residual_penalty(loss.actor_network, batch)
    if anchor is not None:
        total = total + anchor(loss.actor_network, batch)
    for opt in optims.values():
        opt.zero_grad()
    total.backward()
    for opt in optims.values():
        opt.step()
    target.step()
    return ld


def pretrain_from_buffer(
    cfg: SACConfig, loss: Any, target: Any, optims: dict[str, torch.optim.Optimizer], rb: Any
) -> None:
    """Fit the critics to the warm-up data (targets from the current actor; actor and temperature
    are left alone)."""
    for _ in range(cfg.critic_prefit_updates):
        ld = loss(rb.sample(cfg.batch_size))
        optims["critic"].zero_grad()
        ld["loss_qvalue"].backward()
        optims["critic"].step()
        target.step()


#: The transition keys SAC learns from (what a mixed batch keeps of every source).
SAC_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
)
#: How many decisions an n-step transition spans (TorchRL's TD(0) estimator raises ``gamma`` to it).
STEPS_KEY = "steps_to_next_obs"


def transition_keys(n_step: int) -> tuple[Any, ...]:
    """The keys a stored transition keeps: :data:`SAC_KEYS`, and the step count when ``n_step > 1``."""
    return SAC_KEYS if n_step == 1 else (*SAC_KEYS, STEPS_KEY)


def n_step_transitions(batch: TensorDict, n: int, gamma: float) -> TensorDict:
    """The collected ``batch`` as ``n``-step transitions (``n = 1``: the batch itself).

    The last dimension of ``batch`` is time (a collector's ``[T]`` or ``[envs, T]``). Each transition
    keeps its observation and action; its reward becomes the discounted sum of the next ``k``
    rewards, its ``next`` entries (observation, done, terminated) those of the ``k``-th decision,
    and :data:`STEPS_KEY` holds ``k``: ``n``, or fewer where the episode ends (a done is never
    crossed: the entry after it is the next episode's reset) or the batch does (the rest of that
    episode is in the next batch, so its transitions there bootstrap earlier). Rewards and
    outcomes for the metrics must be read off the batch as collected, not off this.
    """
    if checks.n_step(n) == 1:
        return batch
    flat = batch.unsqueeze(0) if batch.ndim == 1 else batch.reshape(-1, batch.shape[-1])
    envs, horizon = flat.shape
    nxt = flat["next"]
    reward = nxt["reward"]
    done = nxt["done"].reshape(envs, horizon)
    t = torch.arange(horizon)
    last = t.expand(envs, horizon).clone()
    total = torch.zeros_like(reward)
    steps = torch.zeros(envs, horizon, dtype=torch.long)
    alive = torch.ones(envs, horizon, dtype=torch.bool)
    for j in range(n):
        src = (t + j).clamp(max=horizon - 1).expand(envs, horizon)
        take = alive & (t + j < horizon)
        step_reward = (gamma**j) * reward.gather(1, _bcast(src, reward))
        total = total + torch.where(_bcast(take, reward), step_reward, 0.0)
        last = torch.where(take, src, last)
        steps = steps + take.long()
        alive = take & ~done.gather(1, src)
    rows = torch.arange(envs).unsqueeze(1).expand(envs, horizon)
    out = flat.clone(False)
    out.set("next", nxt[rows, last].clone(False))
    out.set(("next", "reward"), total)
    out.set(STEPS_KEY, steps.view(envs, horizon, 1).to(reward.dtype))
    return out.reshape(batch.shape)


def _bcast(index: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """A ``[envs, T]`` time index expanded to ``like``'s trailing dims, for ``gather`` along time."""
    return index.view(*index.shape, *([1] * (like.ndim - 2))).expand(*index.shape, *like.shape[2:])


@dataclass
class TrainingSetup:
    """What a run trains in and starts from; the defaults are pretraining's.

    Attributes:
        env_factory: the env of each worker (None: :func:`traffic_factory` of the config).
        warm_start: a whole SAC state to start from (a policy file's ``sac`` entry: actor,
            critics, target critics, ``log_alpha``); None starts fresh.
        offline: a replay buffer of fixed transitions mixed into every batch (e.g. the original
            policy driving in normal traffic); None mixes nothing.
        offline_fraction: share of every batch drawn from ``offline``.
        anchor_l2: weight of :class:`AnchorPenalty` on those offline rows (the actor's correction
            pulled towards the starting actor's; 0: none).
        run_config: what ``config.json`` holds (None: the SAC config); a resume must match it,
            ``frames`` aside.
        title: the progress bar's and the learning curve's title.
    """

    env_factory: EnvFactory | None = None
    warm_start: dict[str, torch.Tensor] | None = None
    offline: Any | None = None
    offline_fraction: float = 0.0
    anchor_l2: float = 0.0
    run_config: dict[str, Any] | None = None
    title: str | None = None

    @property
    def mixing(self) -> bool:
        return self.offline is not None and self.offline_fraction > 0


def _frames_aside(config: dict[str, Any]) -> dict[str, Any]:
    """``config`` with every ``frames`` entry (top level and one level down) set to 0."""
    out = {k: ({**v, "frames": 0} if isinstance(v, dict) and "frames" in v else v) for k, v in config.items()}
    return {**out, "frames": 0}


def _prepare_output(cfg: SACConfig, resume: bool, run_config: dict[str, Any] | None) -> Path:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg_file = out / "config.json"
    wanted = cfg.to_json() if run_config is None else run_config
    if resume:
        if not (out / "ckpt.pt").is_file():
            raise ConfigError(f"--resume: no checkpoint in {out}")
        saved = json.loads(cfg_file.read_text())
        if run_config is None:
            saved = SACConfig.from_json(saved).to_json()  # files of earlier versions
        if _frames_aside(saved) != _frames_aside(json.loads(json.dumps(wanted))):
            raise ConfigError(f"--resume: the configuration differs from the one saved in {cfg_file}")
    elif (out / "ckpt.pt").exists():
        raise ConfigError(f"{out} already holds a training run: use --resume or another --out")
    write_text_atomic(cfg_file, json.dumps(wanted, indent=2))
    return out


def build_learner(
    cfg: SACConfig, factory: EnvFactory | None = None
) -> tuple[Any, Any, Any, Any, dict[str, torch.optim.Optimizer], int]:
    """``(actor, loss, target_updater, replay_buffer, optimisers, obs_dim)`` for ``cfg``.

    The observation size and action spec are read off one env of ``factory`` (no SUMO starts:
    an env starts SUMO on its first reset).
    """
    probe = make_torchrl_env(factory or traffic_factory(cfg, history=False), 0)
    obs_dim = int(probe.observation_spec["observation"].shape[-1])
    action_spec = probe.action_spec
    probe.close()
    actor, qvalue = make_sac_agent(obs_dim, action_spec, cfg.hidden, make_prior(cfg.net, cfg.env_overrides))
    with torch.no_grad():  # materialise lazy parameters
        td = TensorDict({"observation": torch.zeros(1, obs_dim), "action": torch.zeros(1, 2)}, [1])
        actor(td.clone())
        qvalue(td.clone())
    loss, target = make_loss_module(cfg, actor, qvalue)
    return actor, loss, target, make_replay_buffer(cfg), make_optimizers(cfg, loss), obs_dim


def _seed_everything(cfg: SACConfig) -> None:
    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)  # noqa: NPY002 - seeds third-party code that uses the global RNG
    random.seed(cfg.seed)


def sample_batch(cfg: SACConfig, rb: Any, setup: TrainingSetup) -> TensorDict:
    """One training batch: from ``rb``, or ``offline_fraction`` of it from ``setup.offline``."""
    if not setup.mixing:
        return rb.sample(cfg.batch_size)
    n_off = round(cfg.batch_size * setup.offline_fraction)
    parts = [rb.sample(cfg.batch_size - n_off)] if n_off < cfg.batch_size else []
    if n_off:
        parts.append(setup.offline.sample(n_off))
    return torch.cat(parts, 0)


def _update_phase(
    cfg: SACConfig,
    setup: TrainingSetup,
    loss: Any,
    target: Any,
    optims: dict[str, torch.optim.Optimizer],
    rb: Any,
    state: TrainState,
    metrics: MetricsLog,
    new_frames: int,
    anchor: AnchorPenalty | None = None,
) -> None:
    """``utd * new_frames`` SAC updates on replay samples."""
    t0 = time.perf_counter()
    for _ in range(max(1, round(new_frames * cfg.utd))):
        batch = sample_batch(cfg, rb, setup)
        metrics.add_losses(sac_update(loss, target, optims, batch, cfg.residual_l2, anchor))
        state.updates += 1
    state.update_s += time.perf_counter() - t0


def _timed(batches: Any, state: TrainState) -> Iterator[TensorDict]:
    """The collector's batches, the wait for each added to ``state.collect_s``."""
    it = iter(batches)
    while True:
        t0 = time.perf_counter()
        try:
            batch = next(it)
        except StopIteration:
            return
        state.collect_s += time.perf_counter() - t0
        yield batch


def _warm_up(
    cfg: SACConfig, factory: EnvFactory, rb: Any, state: TrainState, on_batch: Callable[[TensorDict], None]
) -> None:
    """Fill the replay buffer with the behaviour prior up to ``init_random_frames``."""
    warm = make_collector(
        make_environment(cfg, factory, seed_offset=state.episodes),
        make_warmup_policy(cfg),
        cfg.frames_per_batch,
        cfg.init_random_frames - state.frames,
    )
    try:
        for batch in warm:
            rb.extend(batch.reshape(-1))
            state.frames += batch.numel()
            on_batch(batch)
    finally:
        warm.shutdown()


def _stored(batch: TensorDict, cfg: SACConfig, mixing: bool) -> TensorDict:
    """What the replay buffer keeps of a collected batch: its (n-step) transitions, flat; only the
    keys SAC learns from when it is mixed with another source (both must have the same keys)."""
    stored = n_step_transitions(batch, cfg.n_step, cfg.gamma).reshape(-1)
    return stored.select(*transition_keys(cfg.n_step)) if mixing else stored


def _report(row: dict[str, Any], bar: Any, on_metrics: Callable[[dict[str, Any]], None] | None) -> None:
    """A metrics row to the caller and the progress bar."""
    if on_metrics is not None:
        on_metrics(row)
    bar.set_postfix(
        reward=f"{row['episode_reward']:.2f}",
        passed=f"{row['pass_rate']:.2f}",
        collided=f"{row['collision_rate']:.2f}",
    )


def _save_all(
    out: Path,
    cfg: SACConfig,
    actor: Any,
    loss: Any,
    optims: dict[str, torch.optim.Optimizer],
    rb: Any,
    state: TrainState,
    obs_dim: int,
    on_checkpoint: Callable[[int], None] | None = None,
) -> None:
    """The checkpoint, the current policy (with its SAC state) and a numbered copy of the actor;
    then ``on_checkpoint(frames)``."""
    save_checkpoint(out, loss, optims, rb, state)
    save_policy(out / "policy.pt", cfg, actor, obs_dim, {"frames": state.frames}, loss)
    numbered = out / "policies" / f"policy-{state.frames:07d}.pt"
    save_policy(numbered, cfg, actor, obs_dim, {"frames": state.frames})
    if on_checkpoint is not None:
        on_checkpoint(state.frames)


# --------------------------------------------------------------------------------- main
def main(
    cfg: SACConfig,
    *,
    setup: TrainingSetup | None = None,
    resume: bool = False,
    progress: bool = True,
    on_metrics: Callable[[dict[str, Any]], None] | None = None,
    on_checkpoint: Callable[[int], None] | None = None,
) -> Path:
    """Train SAC (pretraining on ``cfg.net`` unless ``setup`` says otherwise); returns the output folder.

    Args:
        cfg: configuration.
        setup: the env, the starting state and the mixed-in transitions (None: pretraining).
        resume: continue from ``cfg.out/ckpt.pt`` (the saved config must match, frames aside).
        progress: show a tqdm bar.
        on_metrics: called with every metrics row.
        on_checkpoint: called with the frame count once a checkpoint (and ``policy.pt``) is on disk.
    """
    from tqdm import tqdm

    setup = setup or TrainingSetup()
    factory = setup.env_factory or traffic_factory(cfg)
    out = _prepare_output(cfg, resume, setup.run_config)
    _seed_everything(cfg)
    actor, loss, target, rb, optims, obs_dim = build_learner(cfg, factory)
    if setup.warm_start is not None:
        loss.load_state_dict(setup.warm_start)
    anchor = AnchorPenalty.of(setup, cfg.batch_size, actor)  # of the actor as it starts
    state = load_checkpoint(out, loss, optims, rb) if resume else TrainState()
    if state.frames >= cfg.frames:
        return out
    title = setup.title or f"SAC {cfg.net}"
    metrics = MetricsLog(out, cfg.net, state, title=title)
    next_metrics = (state.frames // cfg.metrics_every + 1) * cfg.metrics_every
    t0 = time.perf_counter() - state.wall_s

    def count_warmup(batch: TensorDict) -> None:
        nonlocal next_metrics
        state.episodes += metrics.add_batch(batch)
        if state.frames >= next_metrics:
            metrics.write(state, float(loss.log_alpha.detach().exp()), time.perf_counter() - t0)
            next_metrics += cfg.metrics_every

    if state.frames < cfg.init_random_frames:
        _warm_up(cfg, factory, rb, state, count_warmup)
        pretrain_from_buffer(cfg, loss, target, optims, rb)
    collector = make_collector(
        make_environment(cfg, factory, seed_offset=state.episodes),
        collection_actor(
            actor,
            cfg.explore_scale,
            cfg.explore_drift,
            cfg.explore_drift_rho,
            seed=cfg.seed * 7919 + state.frames,  # a resumed run does not repeat the drift it had
        ),
        cfg.frames_per_batch,
        cfg.frames - state.frames,
    )
    next_ckpt = (state.frames // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    bar = tqdm(
        total=cfg.frames, initial=state.frames, unit="frame", desc=title, disable=bar_disable(progress)
    )
    try:
        for batch in _timed(collector, state):
            n = batch.numel()
            rb.extend(_stored(batch, cfg, setup.mixing))
            state.frames += n
            state.episodes += metrics.add_batch(batch)
            bar.update(n)
            if state.frames >= cfg.init_random_frames and len(rb) >= cfg.batch_size:
                _update_phase(cfg, setup, loss, target, optims, rb, state, metrics, n, anchor)
                collector.update_policy_weights_()
            last = state.frames >= cfg.frames
            if state.frames >= next_metrics or last:
                row = metrics.write(state, float(loss.log_alpha.detach().exp()), time.perf_counter() - t0)
                _report(row, bar, on_metrics)
                next_metrics += cfg.metrics_every
            if state.frames >= next_ckpt or last:
                state.wall_s = time.perf_counter() - t0
                _save_all(out, cfg, actor, loss, optims, rb, state, obs_dim, on_checkpoint)
                next_ckpt += cfg.checkpoint_every
    finally:
        bar.close()
        collector.shutdown()
    return out


# ------------------------------------------------------------------------------ critics
def fit_critics(
    policy_spec: str,
    net: str,
    *,
    frames: int,
    updates: int,
    seed: int,
    out: Path,
    progress: bool = True,
) -> Path:
    """Twin critics, target critics and temperature for a trained actor that has none.

    Policy evaluation with SAC's own losses: ``frames`` transitions of the (stochastic) actor in
    the net's normal traffic, then ``updates`` steps of the critic loss (targets from the frozen
    actor) and the temperature loss; the actor is not changed. Writes ``out/policy.pt`` with the
    same actor weights and the whole SAC state, so that it can be fine-tuned.
    """
    from tqdm import tqdm

    from drarl_sumo.rl.policy import load_policy

    policy = load_policy(policy_spec, net)
    payload = torch.load(policy.path, weights_only=True)
    cfg_file = policy.path.parent / "config.json"
    base = SACConfig.from_json(json.loads(cfg_file.read_text())) if cfg_file.is_file() else SACConfig(net=net)
    cfg = SACConfig(
        **{
            **base.to_json(),
            "hidden": tuple(policy.meta["hidden"]),
            "env_overrides": policy.env_overrides,
            "frames": frames,
            "seed": seed,
            "out": str(out),
            "num_envs": 1,
            "history": False,
            "buffer_size": max(frames, base.batch_size),
            "frames_per_batch": min(base.frames_per_batch, frames),
        }
    )
    _seed_everything(cfg)
    factory = TrafficEnvFactory(net, dict(cfg.env_overrides))
    actor, loss, target, rb, optims, obs_dim = build_learner(cfg, factory)
    actor.load_state_dict(payload["actor"])  # in place: the loss holds the same tensors
    collector = make_collector(make_environment(cfg, factory), actor, cfg.frames_per_batch, frames)
    bar = tqdm(total=frames + updates, unit="step", desc=f"critics {net}", disable=bar_disable(progress))
    try:
        for batch in collector:
            rb.extend(batch.reshape(-1).select(*SAC_KEYS))
            bar.update(batch.numel())
    finally:
        collector.shutdown()
    for _ in range(updates):
        ld = loss(rb.sample(cfg.batch_size))
        optims["critic"].zero_grad()
        optims["alpha"].zero_grad()
        (ld["loss_qvalue"] + ld["loss_alpha"]).backward()
        optims["critic"].step()
        optims["alpha"].step()
        target.step()
        bar.update(1)
    bar.close()
    extra = {k: v for k, v in policy.meta.items() if k not in ("net", "hidden", "obs_dim", "env_overrides")}
    extra["critics"] = {
        "frames": frames,
        "updates": updates,
        "seed": seed,
        "alpha": float(loss.log_alpha.detach().exp()),
    }
    out.mkdir(parents=True, exist_ok=True)
    return save_policy(out / "policy.pt", cfg, actor, obs_dim, extra, loss)
