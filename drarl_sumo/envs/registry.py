"""The gymnasium ids of the project's envs, and the factories behind them.

``import drarl_sumo.envs`` registers (gymnasium 1.x loads no plugins by itself):

- ``drarl/Traffic-v0``: :class:`~drarl_sumo.envs.traffic.TrafficEnv`, the pretraining env.
  ``gymnasium.make("drarl/Traffic-v0", net="two_lane_road", ego_routes=("straight",))``: every
  keyword but ``net`` and ``render_mode`` is a :class:`~drarl_sumo.envs.traffic.TrafficEnvConfig`
  field.
- ``drarl/Imagination-v0``: :class:`~drarl_sumo.envs.imagination.ImaginationEnv` over cases:
  ``gymnasium.make("drarl/Imagination-v0", cases=["runs/x/cases"], reasons="reasons.jsonl")``;
  every other keyword but ``env_overrides`` and ``render_mode`` is an
  :class:`~drarl_sumo.envs.imagination.ImaginationEnvConfig` field (``switch="b|d"`` ...).

Pitfall: an unknown keyword raises ``TypeError`` worded as Python's own ("got an unexpected
keyword argument 'x'"): that is gymnasium's convention, and TorchRL's ``GymEnv`` depends on
the exact words (it passes ``frameskip=`` and drops it only on that message). Without a
``max_episode_steps``: every env ends its episodes itself (``timeout`` truncates).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

TRAFFIC_ID = "drarl/Traffic-v0"
IMAGINATION_ID = "drarl/Imagination-v0"


def _unexpected(env_id: str, fields: dict[str, Any], known: Sequence[str]) -> None:
    """Raise Python's ``TypeError`` for the first keyword not in ``known``."""
    for name in fields:
        if name not in known:
            raise TypeError(
                f"{env_id}: got an unexpected keyword argument {name!r} (known: {', '.join(sorted(known))})"
            )


def make_traffic(net: str = "intersection", render_mode: str | None = None, **fields: Any):
    """``drarl/Traffic-v0``: a :class:`~drarl_sumo.envs.traffic.TrafficEnv` of ``net``.

    Raises:
        TypeError: a keyword that is not a config field.
        ConfigError: a bad value (an unknown net or route, ...).
    """
    from drarl_sumo.envs.traffic import TrafficEnv, TrafficEnvConfig
    from drarl_sumo.nets import get_net

    known = [f for f in TrafficEnvConfig.__dataclass_fields__ if f != "net"]
    _unexpected(TRAFFIC_ID, fields, [*known, "net", "render_mode"])
    get_net(net)  # an unknown net: ConfigError naming it, before anything is built
    return TrafficEnv(TrafficEnvConfig.from_overrides(net, fields), render_mode=render_mode)


def make_imagination(
    cases: Sequence[str | Path] | str | Path,
    reasons: str | Path | None = None,
    env_overrides: dict[str, Any] | None = None,
    render_mode: str | None = None,
    **fields: Any,
):
    """``drarl/Imagination-v0``: an :class:`~drarl_sumo.envs.imagination.ImaginationEnv`.

    Args:
        cases: case files or folders of them (one net).
        reasons: a ``drarl reason --json`` file for the cases; None: no reasons (every object
            is replayed, as for ``sac-replay``).
        env_overrides: the traffic-env settings of the policy that will drive (its
            ``policy.env_overrides``): observation, action, reward, decision period.
        render_mode: None or ``"rgb_array"``.
        fields: :class:`~drarl_sumo.envs.imagination.ImaginationEnvConfig` fields.

    Raises:
        TypeError: a keyword that is not a config field.
        ConfigError / CaseFormatError: bad cases, reasons or values.
    """
    from drarl_sumo.envs.imagination import ImaginationEnv, ImaginationEnvConfig
    from drarl_sumo.rl.retrain import load_cases

    known = [f for f in ImaginationEnvConfig.__dataclass_fields__ if f != "net"]
    _unexpected(IMAGINATION_ID, fields, [*known, "cases", "reasons", "env_overrides", "render_mode"])
    inputs = [cases] if isinstance(cases, (str, Path)) else list(cases)
    method = "drarl" if reasons is not None else "sac-replay"
    found = load_cases([str(p) for p in inputs], method, None if reasons is None else str(reasons))
    config = ImaginationEnvConfig.from_policy(found.net, env_overrides, **fields)
    return ImaginationEnv(config, found.training, render_mode=render_mode)


def register_envs() -> None:
    """Register the ids with gymnasium (again is a no-op)."""
    import gymnasium as gym

    for env_id, factory in ((TRAFFIC_ID, "make_traffic"), (IMAGINATION_ID, "make_imagination")):
        if env_id not in gym.registry:
            # gymnasium's passive checker wrapper is off: after a first reset() that raised (a bad
            # option) it fails every later step() on its own bookkeeping (gymnasium 1.4), so the
            # env would not stay usable. The env passes gymnasium's full check_env in the tests.
            gym.register(id=env_id, entry_point=f"{__name__}:{factory}", disable_env_checker=True)
