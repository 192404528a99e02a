"""Deployable driving policies: load a policy file, act deterministically on observations.

A policy file (``policy.pt``, written by :func:`drarl_sumo.rl.sac.save_policy`) holds the actor
weights and a JSON ``meta`` record (net, hidden sizes, observation size, env overrides). The name
``original`` resolves to the shipped original policy of a net under ``drarl_sumo/assets/``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from drarl_sumo.errors import ConfigError

ASSETS_DIR = Path(__file__).resolve().parent.parent / "assets"
ORIGINAL = "original"


def original_policy_path(net: str) -> Path:
    """Where the shipped original policy of ``net`` lives."""
    return ASSETS_DIR / "original" / net / "policy.pt"


@dataclass
class Policy:
    """A deterministic policy ``a = tanh(mu(s))`` built from a policy file.

    Attributes:
        path: the file it was loaded from.
        meta: the file's meta record.
        sac_state: the whole SAC state (actor, critics, target critics, ``log_alpha``) when the
            file carries it (what fine-tuning starts from), else None.
    """

    path: Path
    meta: dict[str, Any]
    _actor: Any
    sac_state: dict[str, torch.Tensor] | None = None

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Action ``(2,)`` in [-1, 1] for one observation, or ``(B, 2)`` for a batch."""
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        x = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        single = x.ndim == 1
        if single:
            x = x[None]
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = self._actor(TensorDict({"observation": x}, [x.shape[0]]))
        a = td["action"].numpy()
        return a[0] if single else a

    @property
    def env_overrides(self) -> dict[str, Any]:
        """TrafficEnvConfig overrides the policy was trained with."""
        return dict(self.meta.get("env_overrides", {}))


def load_policy(spec: str | Path, net: str | None = None) -> Policy:
    """Load ``original`` (the shipped policy of ``net``) or a ``policy.pt`` / run folder.

    Raises:
        ConfigError: missing or unreadable file, or a policy trained on another net.
    """
    from torchrl.data import Bounded

    from drarl_sumo.rl.sac import make_prior, make_sac_agent

    if str(spec) == ORIGINAL:
        if net is None:
            raise ConfigError("the original policy is per net: pass --net")
        path = original_policy_path(net)
    else:
        path = Path(spec)
        if path.is_dir():
            path = path / "policy.pt"
    if not path.is_file():
        raise ConfigError(f"no policy file at {path}")
    try:
        payload = torch.load(path, weights_only=True)
        meta = json.loads(payload["meta"])
    except Exception as err:
        raise ConfigError(f"cannot read policy {path}: {err}") from err
    if net is not None and meta.get("net") != net:
        raise ConfigError(f"policy {path} was trained on net {meta.get('net')!r}, not {net!r}")
    if meta.get("actor", "mlp") != "residual":
        raise ConfigError(
            f"policy {path} has a {meta.get('actor', 'mlp')!r} actor: only residual actors are built"
        )
    from drarl_sumo.rl.prior import PRIOR_VERSIONS

    recorded = meta.get("prior") or "idm/1"  # files older than the field used the first prior
    if recorded not in PRIOR_VERSIONS:
        raise ConfigError(
            f"policy {path} was trained around prior {recorded!r}, which this code cannot rebuild "
            f"(known: {', '.join(PRIOR_VERSIONS)})"
        )
    prior = make_prior(meta["net"], dict(meta.get("env_overrides", {})), version=recorded)
    actor, _ = make_sac_agent(int(meta["obs_dim"]), Bounded(-1.0, 1.0, (2,)), tuple(meta["hidden"]), prior)
    with torch.no_grad():
        actor(TensorDict({"observation": torch.zeros(1, int(meta["obs_dim"]))}, [1]))
    actor.load_state_dict(payload["actor"])
    actor.eval()
    # one small forward pass per decision: extra intra-op threads only fight each other (6x slower)
    torch.set_num_threads(1)
    return Policy(path=path, meta=meta, _actor=actor, sac_state=payload.get("sac"))
