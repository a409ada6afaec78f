"""Short training runs: the baselines' learning tests (train, then compare with random play) and
the sweeps' tiny trials."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rode.actor import Actor, run_episodes
from rode.config import build_config, map_preset
from rode.envs.registry import make_env
from rode.evaluation import EVAL_SEED_OFFSET
from rode.local_trainer import LocalTrainer

# Trials of a few seconds: QMIX on the toy task, small batches, a row and a checkpoint often.
TINY: dict[str, Any] = {
    "map": "toy/rendezvous",
    "algo": "qmix",
    "num_envs": 4,
    "batch_size": 8,
    "samples_per_insert": 4,
    "eval_episodes": 2,
    "log_interval": 200,
    "checkpoint_interval": 200,
}


def train_short(name: str, tmp_path: Path, **sets: object) -> LocalTrainer:
    """A one-thread local run on ``name`` with ``sets`` over the map preset, seed 0."""
    config = build_config(name, map_preset(name), sets={"seed": 0, **sets})
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        trainer = LocalTrainer(config, tmp_path, quiet=True, sink=lambda ckpt: "unsaved")
        trainer.run()
    finally:
        torch.set_num_threads(threads)
    return trainer


def random_return(trainer: LocalTrainer, episodes: int) -> float:
    """The mean return of uniform random play on the trainer's env, at its test seeds."""
    cfg = trainer.config
    env = make_env(cfg.map, cfg.num_envs, cfg.seed + EVAL_SEED_OFFSET, **cfg.env_options())
    actor = Actor(env, trainer.learner.networks, cfg.role_interval, cfg.seed + EVAL_SEED_OFFSET)
    return float(np.mean([e.episode_return for e in run_episodes(actor, episodes, 1.0)]))


def greedy_and_random(trainer: LocalTrainer, label: str) -> tuple[float, float]:
    """The trainer's last greedy test return and that of random play (32 episodes), printed."""
    learned = float(trainer.progress.last_test["test_return_mean"])
    rand = random_return(trainer, 32)
    print(f"{label}: greedy test return {learned:.3f}, random {rand:.3f}")
    return learned, rand


def metrics(run_dir: Path) -> list[dict[str, float]]:
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
