"""Environment and learner throughput: the SUMO traffic env, SAC updates, and highway-env for scale.

Prints one JSON line per measurement on stdout and nothing else there (SUMO's and everyone's
chatter, including the worker processes', goes to stderr):

* ``env_single`` (one per net): :class:`~drarl_sumo.envs.traffic.TrafficEnv` with
  ``decision_steps=1`` (one 0.1 s SUMO step per env step) in this process, uniformly random
  actions (drawn before timing, as for highway-env), ``--steps`` steps including the resets
  they lead to.
* ``env_decision`` (one per net): the same with the env's own decision period
  (``decision_steps=3``: 0.3 s per env step, the layout pretraining collects in).
* ``env_torchrl_single`` (one per net): the same env through
  :func:`~drarl_sumo.rl.sac.make_torchrl_env` in this process, the rollout below on one env, to
  tell the TorchRL wrapper's cost from the worker processes'.
* ``env_parallel`` (one per net): a TorchRL ``ParallelEnv`` of 2 spawn workers of
  :func:`~drarl_sumo.rl.sac.make_torchrl_env` (``decision_steps=1``), random-action
  ``rollout(break_when_any_done=False)`` of ``--steps`` env steps in total.
* ``imagination_single`` (per switch rule): :class:`~drarl_sumo.envs.imagination.ImaginationEnv`
  on the shipped cut-in sample (25 objects, 20 s), ``decision_steps=1``, random actions, the
  same timing as ``env_single`` (resets inside the loop); ``imagination_decision`` the same with
  the policy's decision period.
* ``sac_updates``: SAC gradient updates per second (loss, backward, three Adam steps, target
  update, replay sampling included) on random data of the real observation size, for hidden
  (256, 256) and (128, 128), batch 256, with 1 and 2 torch threads.
* ``highway_fast`` (single and 2-worker) and ``env_vs_highway`` (one per net and layout):
  gymnasium's ``highway-fast-v0`` in the same two layouts, and the ratio of simulated seconds per
  wall second, ``drarl / highway``, for ``single`` (0.1 s steps), ``decision`` (0.3 s steps; both
  against single-process highway) and ``parallel``. Without highway-env (or with ``--skip-highway``) one
  ``{"benchmark": "highway_fast", "highway_fast": "not installed" | "skipped"}`` line is printed.

Every rate excludes start-up (process spawn, SUMO start, the first reset); later resets are
inside the timed loop. ``sim_s_per_wall_s`` counts only the simulated time the agent steps
through; the drarl rows also give ``sumo_s_per_wall_s``, which adds the traffic warm-up that
every reset simulates before the ego enters. ``load_avg_1min`` is taken just before each
measurement: above ~0.5 the machine was busy and the rates are lower bounds.

Run: ``make bench``, or ``.venv/bin/python benchmarks/bench_env.py [--steps N] [--skip-highway]``
(highway-env comes with ``pip install -e ".[bench]"``).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import IO, Any

NETS = ("intersection", "two_lane_road")
WORKERS = 2
SEED = 7
HIGHWAY_ID = "highway-fast-v0"
SAC_SETTINGS = (((256, 256), 256), ((128, 128), 256))
SAC_THREADS = (1, 2)
SAC_WARMUP_UPDATES = 5
#: Overrides of the drarl env under test: one SUMO step per decision.
DRARL_OVERRIDES: dict[str, Any] = {"decision_steps": 1}


def log(msg: str) -> None:
    """Progress goes to stderr."""
    print(f"[bench_env] {msg}", file=sys.stderr, flush=True)


def _common() -> dict[str, Any]:
    return {"load_avg_1min": round(os.getloadavg()[0], 2), "python": platform.python_version()}


# ---------------------------------------------------------------------------- drarl env
def _drarl_step_s(net: str, overrides: dict[str, Any] | None = None) -> tuple[float, float]:
    """Simulated seconds per env step and per reset warm-up of the env under test [s]."""
    from drarl_sumo.envs.traffic import TrafficEnvConfig
    from drarl_sumo.sim.session import SimConfig

    cfg = TrafficEnvConfig.from_overrides(net, DRARL_OVERRIDES if overrides is None else overrides)
    dt = SimConfig(net=net).step_length_s  # TrafficEnv starts SUMO with the default step
    return cfg.decision_steps * dt, round(cfg.warmup_s / dt) * dt


def _timed_steps(env: Any, actions: list[Any]) -> dict[str, Any]:
    """Reset (untimed: start-up), then one ``env.step`` per action, resetting when an episode ends.

    The actions are drawn before timing, so the action sampler's cost is nobody's.
    """
    t0 = time.perf_counter()
    env.reset(seed=SEED)
    startup_s = time.perf_counter() - t0
    resets, reset_wall_s = 0, 0.0
    t0 = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            r0 = time.perf_counter()
            env.reset()
            reset_wall_s += time.perf_counter() - r0
            resets += 1
    wall_s = time.perf_counter() - t0
    steps = len(actions)
    return {
        "steps": steps,
        "resets": resets,
        "wall_s": round(wall_s, 3),
        "reset_wall_s": round(reset_wall_s, 3),
        "startup_s": round(startup_s, 3),
        "env_steps_per_s": round(steps / wall_s, 1),
        "env_steps_per_s_without_resets": round(steps / max(wall_s - reset_wall_s, 1e-9), 1),
    }


def _sampled_actions(space: Any, steps: int) -> list[Any]:
    space.seed(SEED)
    return [space.sample() for _ in range(steps)]


def bench_env_single(net: str, steps: int, overrides: dict[str, Any], name: str) -> dict[str, Any]:
    """Random actions on one TrafficEnv in this process."""
    from drarl_sumo.envs.traffic import TrafficEnv, TrafficEnvConfig

    step_s, warmup_s = _drarl_step_s(net, overrides)
    env = TrafficEnv(TrafficEnvConfig.from_overrides(net, overrides))
    row = {"benchmark": name, "net": net, "decision_steps": env.config.decision_steps, **_common()}
    try:
        timed = _timed_steps(env, _sampled_actions(env.action_space, steps))
    finally:
        env.close()
    sim_s = steps * step_s
    wall_s = timed["wall_s"]
    return {
        **row,
        **timed,
        "sim_s_per_step": step_s,
        "sim_s_per_wall_s": round(sim_s / wall_s, 2),
        "sumo_s_per_wall_s": round((sim_s + timed["resets"] * warmup_s) / wall_s, 2),
    }


SAMPLE_CASE = Path(__file__).resolve().parent.parent / "scenarios" / "samples" / "cut_in"


def bench_imagination(steps: int, switch: str, decision_steps: int) -> dict[str, Any]:
    """Random actions on one ImaginationEnv built from the cut-in sample, in this process."""
    from drarl_sumo.envs.imagination import ImaginationEnv, ImaginationEnvConfig, TrainingCase
    from drarl_sumo.mcap_io import read_case
    from drarl_sumo.reasons import ObjectReason, ReasonRecord

    label = json.loads((SAMPLE_CASE / "labels.jsonl").read_text().splitlines()[0])
    case = read_case(SAMPLE_CASE / label["file"])
    obj = label["reason_objects"][0]
    d = case.disengagement_time
    kind = case.objects.kinds[case.objects.index_of(obj["id"])]
    reason = ReasonRecord(
        case.case_id,
        "",
        "policy_failure",
        d,
        (ObjectReason(obj["id"], kind, obj["onset_time"], d, 0.0, 0.0),),
    )
    cfg = ImaginationEnvConfig.from_policy(case.net, switch=switch, decision_steps=decision_steps)
    env = ImaginationEnv(cfg, [TrainingCase(case, reason)])
    name = "imagination_single" if decision_steps == 1 else "imagination_decision"
    row = {
        "benchmark": name,
        "net": case.net,
        "switch": switch,
        "objects": case.objects.num_objects,
        "decision_steps": decision_steps,
        **_common(),
    }
    try:
        timed = _timed_steps(env, _sampled_actions(env.action_space, steps))
    finally:
        env.close()
    return {**row, **timed, "sim_s_per_wall_s": round(steps * decision_steps * 0.1 / timed["wall_s"], 2)}


def _rollout_rates(env: Any, steps_per_worker: int) -> tuple[int, int, float]:
    """Reset (untimed), then a random rollout; returns (total steps, episodes ended, wall s)."""
    td = env.reset()
    t0 = time.perf_counter()
    rollout = env.rollout(steps_per_worker, auto_reset=False, tensordict=td, break_when_any_done=False)
    wall_s = time.perf_counter() - t0
    return rollout.numel(), int(rollout["next", "done"].sum()), wall_s


def bench_env_torchrl(net: str, steps: int) -> dict[str, Any]:
    """The same random rollout as ``env_parallel`` on one in-process TorchRL env: the wrapper's cost."""
    from drarl_sumo.rl.sac import TrafficEnvFactory, make_torchrl_env

    step_s, warmup_s = _drarl_step_s(net)
    row = {"benchmark": "env_torchrl_single", "net": net, **_common()}
    t0 = time.perf_counter()
    env = make_torchrl_env(TrafficEnvFactory(net, dict(DRARL_OVERRIDES)), 0, SEED)
    try:
        startup_s = time.perf_counter() - t0
        total, resets, wall_s = _rollout_rates(env, steps)
    finally:
        env.close()
    sim_s = total * step_s
    return {
        **row,
        "steps": total,
        "resets": resets,
        "wall_s": round(wall_s, 3),
        "startup_s": round(startup_s, 3),
        "env_steps_per_s": round(total / wall_s, 1),
        "sim_s_per_step": step_s,
        "sim_s_per_wall_s": round(sim_s / wall_s, 2),
        "sumo_s_per_wall_s": round((sim_s + resets * warmup_s) / wall_s, 2),
    }


def bench_env_parallel(net: str, steps: int) -> dict[str, Any]:
    """Random rollout of a 2-worker TorchRL ParallelEnv of the training env factory."""
    from torchrl.envs import ParallelEnv

    from drarl_sumo.rl.sac import TrafficEnvFactory, make_torchrl_env

    step_s, warmup_s = _drarl_step_s(net)
    factories = [
        functools.partial(make_torchrl_env, TrafficEnvFactory(net, dict(DRARL_OVERRIDES)), w, SEED + w)
        for w in range(WORKERS)
    ]
    row = {"benchmark": "env_parallel", "net": net, "workers": WORKERS, **_common()}
    t0 = time.perf_counter()
    env = ParallelEnv(WORKERS, factories, mp_start_method="spawn")
    try:
        env.start()
        startup_s = time.perf_counter() - t0
        total, resets, wall_s = _rollout_rates(env, max(1, steps // WORKERS))
    finally:
        env.close()
    sim_s = total * step_s
    return {
        **row,
        "steps": total,
        "resets": resets,
        "wall_s": round(wall_s, 3),
        "startup_s": round(startup_s, 3),
        "env_steps_per_s": round(total / wall_s, 1),
        "sim_s_per_step": step_s,
        "sim_s_per_wall_s": round(sim_s / wall_s, 2),
        "sumo_s_per_wall_s": round((sim_s + resets * warmup_s) / wall_s, 2),
    }


# --------------------------------------------------------------------------------- SAC
def bench_sac(hidden: tuple[int, ...], batch_size: int, threads: int, updates: int) -> dict[str, Any]:
    """SAC updates per second on random transitions of the real observation size."""
    import torch
    from tensordict import TensorDict
    from torchrl.data import Bounded

    from drarl_sumo.envs.common import ObservationConfig, observation_size
    from drarl_sumo.rl.sac import (
        SACConfig,
        make_loss_module,
        make_optimizers,
        make_replay_buffer,
        make_sac_agent,
    )

    torch.set_num_threads(threads)
    torch.manual_seed(SEED)
    obs_dim = observation_size(ObservationConfig())
    n_act = 2
    action_spec = Bounded(low=-1.0, high=1.0, shape=(n_act,))
    cfg = SACConfig(net=NETS[0], hidden=hidden, batch_size=batch_size, buffer_size=20_000)
    actor, qvalue = make_sac_agent(obs_dim, action_spec, hidden)
    with torch.no_grad():  # materialise lazy parameters, as main() does
        td = TensorDict({"observation": torch.zeros(1, obs_dim), "action": torch.zeros(1, n_act)}, [1])
        actor(td.clone())
        qvalue(td.clone())
    loss, target = make_loss_module(cfg, actor, qvalue)
    optims = make_optimizers(cfg, loss)
    rb = make_replay_buffer(cfg)
    n = cfg.buffer_size
    done = torch.rand(n, 1) < 0.01
    rb.extend(
        TensorDict(
            {
                "observation": torch.rand(n, obs_dim) * 2 - 1,
                "action": torch.rand(n, n_act) * 2 - 1,
                "next": {
                    "observation": torch.rand(n, obs_dim) * 2 - 1,
                    "reward": torch.randn(n, 1),
                    "done": done,
                    "terminated": done.clone(),
                    "truncated": torch.zeros(n, 1, dtype=torch.bool),
                },
            },
            [n],
        )
    )

    def update() -> None:
        ld = loss(rb.sample())
        for opt in optims.values():
            opt.zero_grad()
        (ld["loss_actor"] + ld["loss_qvalue"] + ld["loss_alpha"]).backward()
        for opt in optims.values():
            opt.step()
        target.step()

    row = {
        "benchmark": "sac_updates",
        "hidden": list(hidden),
        "batch_size": batch_size,
        "obs_dim": obs_dim,
        "torch_threads": threads,
        **_common(),
    }
    for _ in range(SAC_WARMUP_UPDATES):
        update()
    t0 = time.perf_counter()
    for _ in range(updates):
        update()
    wall_s = time.perf_counter() - t0
    return {
        **row,
        "updates": updates,
        "wall_s": round(wall_s, 3),
        "updates_per_s": round(updates / wall_s, 1),
    }


# ----------------------------------------------------------------------------- highway
def highway_available() -> bool:
    """Whether highway-env can be imported (it registers ``highway-fast-v0`` on import)."""
    try:
        import highway_env  # noqa: F401
    except ImportError:
        return False
    return True


def make_highway_gym_env() -> Any:
    """``highway-fast-v0`` with its default config."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    import gymnasium as gym
    import highway_env  # noqa: F401 - registers the env ids

    return gym.make(HIGHWAY_ID)


def make_highway_torchrl_env(seed: int) -> Any:
    """One TorchRL env of ``highway-fast-v0``, seeded; top-level so spawn workers can import it."""
    from torchrl.envs import GymWrapper

    env = GymWrapper(make_highway_gym_env())
    env.set_seed(seed)
    return env


def _highway_step_s(env: Any) -> float:
    """Simulated seconds per step: ``1 / policy_frequency`` of the env's own config [s]."""
    return 1.0 / float(env.unwrapped.config["policy_frequency"])


def bench_highway_single(steps: int) -> dict[str, Any]:
    """Random actions on ``highway-fast-v0`` in this process."""
    env = make_highway_gym_env()
    step_s = _highway_step_s(env)
    row = {
        "benchmark": "highway_fast",
        "layout": "single",
        "env_id": HIGHWAY_ID,
        "highway_env": _version(),
        **_common(),
    }
    try:
        timed = _timed_steps(env, _sampled_actions(env.action_space, steps))
    finally:
        env.close()
    return {
        **row,
        **timed,
        "sim_s_per_step": step_s,
        "sim_s_per_wall_s": round(steps * step_s / timed["wall_s"], 2),
    }


def bench_highway_parallel(steps: int) -> dict[str, Any]:
    """The same 2-worker ParallelEnv rollout as ``env_parallel``, on ``highway-fast-v0``."""
    from torchrl.envs import ParallelEnv

    probe = make_highway_gym_env()
    step_s = _highway_step_s(probe)
    probe.close()
    factories = [functools.partial(make_highway_torchrl_env, SEED + w) for w in range(WORKERS)]
    row = {
        "benchmark": "highway_fast",
        "layout": "parallel",
        "env_id": HIGHWAY_ID,
        "workers": WORKERS,
        "highway_env": _version(),
        **_common(),
    }
    t0 = time.perf_counter()
    env = ParallelEnv(WORKERS, factories, mp_start_method="spawn")
    try:
        env.start()
        startup_s = time.perf_counter() - t0
        total, resets, wall_s = _rollout_rates(env, max(1, steps // WORKERS))
    finally:
        env.close()
    return {
        **row,
        "steps": total,
        "resets": resets,
        "wall_s": round(wall_s, 3),
        "startup_s": round(startup_s, 3),
        "env_steps_per_s": round(total / wall_s, 1),
        "sim_s_per_step": step_s,
        "sim_s_per_wall_s": round(total * step_s / wall_s, 2),
    }


def _version() -> str:
    from importlib.metadata import version

    return version("highway-env")


# -------------------------------------------------------------------------------- main
def _claim_stdout() -> IO[str]:
    """A private handle on the real stdout; fd 1 (and so every child's) then points to stderr.

    SUMO and pygame write to the C-level stdout, which ``contextlib.redirect_stdout`` cannot catch.
    """
    sys.stdout.flush()
    results = os.fdopen(os.dup(1), "w", buffering=1)  # os.dup fds are not inherited
    os.dup2(2, 1)
    return results


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--steps", type=int, default=5000, help="env steps per env measurement")
    parser.add_argument(
        "--updates", type=int, default=None, help="SAC updates per setting (default: steps // 5)"
    )
    parser.add_argument("--skip-highway", action="store_true", help="leave out the highway-env rows")
    parser.add_argument("--nets", nargs="+", default=list(NETS), choices=NETS)
    args = parser.parse_args(argv)
    if args.steps < WORKERS:
        parser.error(f"--steps must be >= {WORKERS}")
    if args.updates is None:
        args.updates = max(10, args.steps // 5)
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    results = _claim_stdout()

    def emit(row: dict[str, Any]) -> None:
        results.write(json.dumps(row) + "\n")
        log(f"done: {row['benchmark']} {row.get('net', row.get('layout', ''))}")

    drarl: dict[tuple[str, str], float] = {}
    for net in args.nets:
        log(f"env_single {net}, {args.steps} steps")
        row = bench_env_single(net, args.steps, DRARL_OVERRIDES, "env_single")
        drarl[net, "single"] = row["sim_s_per_wall_s"]
        emit(row)
        log(f"env_decision {net}, {args.steps} steps")
        row = bench_env_single(net, args.steps, {}, "env_decision")
        drarl[net, "decision"] = row["sim_s_per_wall_s"]
        emit(row)
    for net in args.nets:
        log(f"env_torchrl_single {net}, {args.steps} steps")
        emit(bench_env_torchrl(net, args.steps))
    for net in args.nets:
        log(f"env_parallel {net}, {args.steps} steps over {WORKERS} workers")
        row = bench_env_parallel(net, args.steps)
        drarl[net, "parallel"] = row["sim_s_per_wall_s"]
        emit(row)
    for switch in ("never", "b|d"):
        log(f"imagination_single switch={switch}, {args.steps} steps")
        emit(bench_imagination(args.steps, switch, 1))
    log(f"imagination_decision switch=b|d, {args.steps} steps")
    emit(bench_imagination(args.steps, "b|d", 3))
    for hidden, batch in SAC_SETTINGS:
        for threads in SAC_THREADS:
            log(f"sac_updates hidden={hidden} batch={batch} threads={threads}, {args.updates} updates")
            emit(bench_sac(hidden, batch, threads, args.updates))

    if args.skip_highway or not highway_available():
        state = "skipped" if args.skip_highway else "not installed"
        emit({"benchmark": "highway_fast", "highway_fast": state})
        return 0
    log(f"highway_fast single, {args.steps} steps")
    single = bench_highway_single(args.steps)
    emit(single)
    log(f"highway_fast parallel, {args.steps} steps over {WORKERS} workers")
    parallel = bench_highway_parallel(args.steps)
    emit(parallel)
    highway = {
        "single": single["sim_s_per_wall_s"],
        "decision": single["sim_s_per_wall_s"],
        "parallel": parallel["sim_s_per_wall_s"],
    }
    for (net, layout), sim_rate in drarl.items():
        emit(
            {
                "benchmark": "env_vs_highway",
                "net": net,
                "layout": layout,
                "workers": WORKERS if layout == "parallel" else 1,
                "drarl_sim_s_per_wall_s": sim_rate,
                "highway_sim_s_per_wall_s": highway[layout],
                "ratio_drarl_over_highway": round(sim_rate / highway[layout], 4),
            }
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
