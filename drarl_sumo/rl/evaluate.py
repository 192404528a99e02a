"""Closed-loop evaluation of a policy in random traffic: pass, collision and stuck rates.

Episode ``i`` of an evaluation with seed ``S`` resets the env with seed ``S + i``; the SUMO and
traffic seeds of training episodes are drawn from the training seed, so evaluation traffic is
traffic the policy has not trained on.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from drarl_sumo.envs.common import outcome_rates
from drarl_sumo.envs.traffic import TrafficEnv, TrafficEnvConfig
from drarl_sumo.progress import bar_disable


def evaluate_policy(
    policy: Callable[[np.ndarray], np.ndarray],
    net: str,
    episodes: int,
    seed: int,
    *,
    env_overrides: dict[str, Any] | None = None,
    progress: bool = False,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
    history_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Run ``episodes`` episodes and summarise them.

    Args:
        policy: observation -> action in [-1, 1]^2.
        net: shipped network.
        episodes: number of episodes.
        seed: evaluation seed.
        env_overrides: TrafficEnvConfig fields (usually the ones the policy was trained with).
        progress: show a tqdm bar.
        on_episode: called with each episode's record.
        history_dir: also write every episode's trajectories there (the history format of
            :mod:`drarl_sumo.history`): the same policy and seed give the same history.

    Returns:
        ``{pass_rate, collision_rate, stuck_rate, timeout_rate, mean_reward, episodes, net, seed,
        mean_progress, mean_pass_time_s, per_route}`` (``mean_pass_time_s``: time to pass over the
        passed episodes [s]).
    """
    from tqdm import tqdm

    cfg = TrafficEnvConfig.from_overrides(net, env_overrides)
    sink = None
    if history_dir is not None:
        from drarl_sumo.envs.history_sink import HistorySink

        sink = HistorySink(Path(history_dir))
    env = TrafficEnv(cfg, on_episode_end=sink)
    outcomes: list[str] = []
    rewards: list[float] = []
    progress_done: list[float] = []
    pass_times: list[float] = []
    per_route: dict[str, list[str]] = {}
    try:
        for i in tqdm(range(episodes), desc=f"evaluate {net}", unit="episode", disable=bar_disable(progress)):
            obs, info = env.reset(seed=seed + i)
            total, done, steps = 0.0, False, 0
            step_info: dict[str, Any] = {}
            while not done:
                obs, r, terminated, truncated, step_info = env.step(policy(obs))
                total += r
                steps += 1
                done = terminated or truncated
            outcome = str(step_info["outcome"])
            outcomes.append(outcome)
            rewards.append(total)
            if outcome == "passed":
                pass_times.append(steps * cfg.decision_steps * 0.1)
            progress_done.append(float(step_info["progress"]))
            per_route.setdefault(info["route"], []).append(outcome)
            if on_episode is not None:
                on_episode(
                    {
                        "episode": i,
                        "route": info["route"],
                        "outcome": outcome,
                        "reward": total,
                        "progress": float(step_info["progress"]),
                    }
                )
    finally:
        env.close()
    return {
        **outcome_rates(outcomes),
        "mean_reward": float(np.mean(rewards)) if rewards else float("nan"),
        "episodes": len(outcomes),
        "net": net,
        "seed": seed,
        "mean_progress": float(np.mean(progress_done)) if progress_done else float("nan"),
        "mean_pass_time_s": float(np.mean(pass_times)) if pass_times else float("nan"),
        "per_route": {k: outcome_rates(v) | {"episodes": len(v)} for k, v in sorted(per_route.items())},
    }
