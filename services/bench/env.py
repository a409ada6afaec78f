"""``rode bench env``: how many skirmish env steps per second one core sustains.

Random legal actions (uniform over each agent's mask), the full ``BatchedEnv.step`` path
(validation, dynamics, AI, obs, state, masks, auto-reset); no torch involved.
"""

from __future__ import annotations

import os
import platform
import time

import numpy as np


def _pin_one_core() -> None:
    """Keep numpy (and any BLAS it calls) on one thread so the figure is per core."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def bench_env(map_name: str, batch: int, steps: int, seed: int) -> dict:
    """Step ``batch`` envs of ``map_name`` ``steps`` times; return rates and episode stats.

    Raises ValueError for an unknown map or non-positive batch/steps.
    """
    _pin_one_core()
    from rode.envs.skirmish import make_batched

    if batch < 1 or steps < 1:
        raise ValueError(f"batch and steps must be positive, got batch={batch} steps={steps}")
    env = make_batched(map_name, batch, seed)
    rng = np.random.default_rng(seed)
    sb = env.reset()
    warmup = min(10, steps)
    for _ in range(warmup):
        sb = env.step(_random_legal(sb.avail, rng))
    episodes = wins = 0
    act_time = 0.0
    t0 = time.perf_counter()
    for _ in range(steps):
        ta = time.perf_counter()
        actions = _random_legal(sb.avail, rng)
        act_time += time.perf_counter() - ta
        sb = env.step(actions)
        done = sb.done
        episodes += int(done.sum())
        wins += int(sb.battle_won.sum())
    elapsed = time.perf_counter() - t0
    env.close()
    env_steps = batch * steps
    sim_time = max(elapsed - act_time, 1e-9)
    return {
        "map": map_name,
        "batch": batch,
        "steps": steps,
        "seed": seed,
        "n_agents": env.spec.n_agents,
        "seconds": round(elapsed, 4),
        "env_steps_per_s": round(env_steps / elapsed, 1),
        "agent_steps_per_s": round(env_steps * env.spec.n_agents / elapsed, 1),
        "env_steps_per_s_sim_only": round(env_steps / sim_time, 1),
        "episodes": episodes,
        "random_win_rate": round(wins / episodes, 4) if episodes else None,
        "python": platform.python_version(),
        "numpy": np.__version__,
    }


def _random_legal(avail: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One uniformly random available action per agent, vectorised."""
    return (rng.random(avail.shape) * avail).argmax(axis=-1)


if __name__ == "__main__":
    import json
    import sys

    name = sys.argv[1] if len(sys.argv) > 1 else "3s5z"
    b = int(sys.argv[2]) if len(sys.argv) > 2 else 128
    n = int(sys.argv[3]) if len(sys.argv) > 3 else 200
    print(json.dumps(bench_env(name, b, n, 0), indent=2))
