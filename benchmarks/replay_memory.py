"""Replay memory on 27m_vs_30m: bytes per stored episode and what 5,000 episodes take.

Real episodes come from ``rode.actor.Actor`` with a uniformly random policy (epsilon 1) and go
through ``EpisodeBuffer(compact=True)``, the storage the learners use. Compared against the
previous float16-only scheme (``Episode.compacted``), float32 unpadded, and float32 padded to
the episode limit (what a PyMARL-style EpisodeBatch holds). Random episodes are short (agents
die fast), so the worst case, every agent alive for the whole episode limit, is projected too.

    .venv/bin/python benchmarks/replay_memory.py
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from rode.actor import Actor, run_episodes
from rode.config import build_config, map_preset
from rode.envs.registry import make_env
from rode.episode_buffer import EpisodeBuffer
from rode.networks import RodeNetworks

RESULTS = Path(__file__).resolve().parent / "results" / "distributed"
TARGET_BYTES = 8e9
CAPACITY = 5_000


def _bytes_per_step_packed_worst(n: int, obs: int, state: int, actions: int) -> float:
    """Packed bytes per step with every agent alive (no obs row is skipped)."""
    bits = -(-n // 8)
    per_obs_step = bits + n * obs * 2 + state * 2 + n * -(-actions // 8) + bits + n  # + roles
    return per_obs_step + n * 1 + 4  # actions int8 and reward float32 per transition


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--map", default="27m_vs_30m")
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--out", default=str(RESULTS / "replay_memory.json"))
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    config = build_config(args.map, map_preset(args.map))
    env = make_env(args.map, args.envs, seed=0)
    spec = env.spec
    actor = Actor(env, RodeNetworks(spec, config), config.role_interval, seed=0)
    episodes = run_episodes(actor, args.episodes, epsilon=1.0)
    env.close()
    buf = EpisodeBuffer(CAPACITY, seed=0, compact=True)
    for ep in episodes:
        buf.add(ep)
    n, o, s, a, limit = (
        spec.n_agents,
        spec.obs_dim,
        spec.state_dim,
        spec.n_actions,
        spec.episode_limit,
    )
    lengths = [e.length for e in episodes]
    mean_len = statistics.fmean(lengths)
    packed = buf.nbytes / len(buf)
    f16 = statistics.fmean(e.compacted().nbytes for e in episodes)
    f32 = statistics.fmean(e.nbytes for e in episodes)
    # PyMARL-style: every field float32, padded to limit + 1 steps.
    padded = (limit + 1) * (n * o + s + n * a + n + n) * 4 + limit * (n + 1) * 4
    padded_obs_state = (limit + 1) * (n * o + s) * 4
    worst_step = _bytes_per_step_packed_worst(n, o, s, a)
    worst = worst_step * limit
    t0 = time.perf_counter()
    for _ in range(10):
        buf.sample(32)
    sample_ms = (time.perf_counter() - t0) * 100
    f16_buf = EpisodeBuffer(CAPACITY, seed=0, compact=False)
    for ep in episodes:
        f16_buf.add(ep.compacted())
    t0 = time.perf_counter()
    for _ in range(10):
        f16_buf.sample(32)
    f16_sample_ms = (time.perf_counter() - t0) * 100

    def gb(per_episode: float) -> float:
        return round(per_episode * CAPACITY / 1e9, 2)

    result = {
        "command": "python benchmarks/replay_memory.py " + " ".join(argv or sys.argv[1:]),
        "map": args.map,
        "spec": {"n_agents": n, "obs_dim": o, "state_dim": s, "n_actions": a, "limit": limit},
        "episodes": len(episodes),
        "policy": "uniform random (epsilon 1)",
        "mean_length": round(mean_len, 1),
        "min_length": min(lengths),
        "max_length": max(lengths),
        "alive_fraction": round(float(np.mean([e.alive.mean() for e in episodes])), 3),
        "bytes_per_episode": {
            "packed (EpisodeBuffer compact=True)": round(packed),
            "float16 only (previous compact)": round(f16),
            "float32 unpadded": round(f32),
            "float32 padded to limit, all fields": padded,
            "float32 padded to limit, obs+state": padded_obs_state,
            "packed, worst case (limit, all alive)": round(worst),
        },
        "gb_for_5000_episodes": {
            "packed at measured length": gb(packed),
            "float16 only at measured length": gb(f16),
            "float32 padded to limit, all fields": gb(padded),
            "float32 padded to limit, obs+state": gb(padded_obs_state),
            "packed, worst case": gb(worst),
        },
        "target_gb": TARGET_BYTES / 1e9,
        "meets_target_at_measured_length": packed * CAPACITY <= TARGET_BYTES,
        "meets_target_worst_case": worst * CAPACITY <= TARGET_BYTES,
        "break_even_mean_length_all_alive": round(TARGET_BYTES / CAPACITY / worst_step, 1),
        "sample_32_ms": {"packed": round(sample_ms, 2), "float16 only": round(f16_sample_ms, 2)},
        "load_avg_1m": round(os.getloadavg()[0], 2),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
