"""``rode bench actor``: env steps/s of one rollout actor (env + inference) on one core.

It runs ``rode.actor.Actor`` exactly as a rollout worker does (torch on one thread, numpy/BLAS
on one thread, RODE networks built from the map's preset), so the figure is what one Ray
rollout worker can feed the learner. ``env.step`` is timed separately so the split between
simulation and inference + bookkeeping is visible without a profiler.
"""

from __future__ import annotations

import os
import platform
import time
from typing import Any


def _pin_one_core() -> None:
    """One thread for numpy/BLAS and torch, so the figure is per core (as a worker runs)."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def bench_actor(
    map_name: str,
    envs: int,
    steps: int,
    seed: int = 0,
    epsilon: float = 0.05,
    algo: str = "rode",
    warmup: int = 20,
) -> dict[str, Any]:
    """Step ``envs`` envs of ``map_name`` through an Actor ``steps`` times; rates and split.

    Raises ValueError for non-positive ``envs``/``steps`` and UnknownEnvError for a bad map.
    """
    _pin_one_core()
    import torch

    if envs < 1 or steps < 1:
        raise ValueError(f"envs and steps must be positive, got envs={envs} steps={steps}")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run(map_name, envs, steps, seed, epsilon, algo, warmup)
    finally:
        torch.set_num_threads(threads)  # callers in the same process keep their setting


def _run(
    map_name: str, envs: int, steps: int, seed: int, epsilon: float, algo: str, warmup: int
) -> dict[str, Any]:
    import numpy as np
    import torch

    from rode.actor import Actor
    from rode.config import build_config, map_preset
    from rode.envs.registry import make_env
    from rode.networks import RodeNetworks

    torch.manual_seed(seed)
    config = build_config(map_name, map_preset(map_name), sets={"algo": algo, "seed": seed})
    env = make_env(map_name, envs, seed)
    net = RodeNetworks(env.spec, config)
    actor = Actor(env, net, config.role_interval, seed)
    env_time = [0.0]
    inner_step = env.step

    def timed_step(actions: np.ndarray) -> Any:
        t = time.perf_counter()
        out = inner_step(actions)
        env_time[0] += time.perf_counter() - t
        return out

    env.step = timed_step  # type: ignore[method-assign]
    for _ in range(warmup):
        actor.step(epsilon)
    env_time[0] = 0.0
    episodes = wins = 0
    cpu0, t0 = time.process_time(), time.perf_counter()
    for _ in range(steps):
        for ep in actor.step(epsilon):
            episodes += 1
            wins += ep.battle_won
    elapsed = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    env.close()
    env_steps = envs * steps
    return {
        "map": map_name,
        "algo": algo,
        "envs": envs,
        "steps": steps,
        "epsilon": epsilon,
        "n_agents": env.spec.n_agents,
        "seconds": round(elapsed, 3),
        "cpu_seconds": round(cpu, 3),
        "env_steps_per_s": round(env_steps / elapsed, 1),
        "agent_steps_per_s": round(env_steps * env.spec.n_agents / elapsed, 1),
        "env_share": round(env_time[0] / elapsed, 3),
        "env_only_steps_per_s": round(env_steps / max(env_time[0], 1e-9), 1),
        "inference_ms_per_step": round(1000 * (elapsed - env_time[0]) / steps, 3),
        "episodes": episodes,
        "win_rate": round(wins / episodes, 4) if episodes else None,
        "torch_threads": torch.get_num_threads(),
        "load_avg_1m": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
        "torch": torch.__version__,
    }
