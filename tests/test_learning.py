"""QMIX and RODE learn toy/rendezvous clearly above a random policy within about a minute.

Reference numbers on toy/rendezvous (3 agents, 10 steps): a uniformly random policy scores
about 1.4; the best policy whose actions stay inside RODE's one-direction roles (c = 5) about
4.7; the unrestricted optimum about 7.7.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from rode.actor import Actor, run_episodes
from rode.config import build_config, map_preset
from rode.envs.registry import make_env
from rode.evaluation import EVAL_SEED_OFFSET
from rode.local_trainer import LocalTrainer

NAME = "toy/rendezvous"
STEPS = {"qmix": 5_000, "rode": 10_000}
RATIO = 1.5  # "clearly above random": the greedy return at least 1.5x the random return


def random_return(trainer: LocalTrainer, episodes: int, seed: int) -> float:
    env = make_env(NAME, trainer.config.num_envs, seed)
    actor = Actor(env, trainer.learner.networks, trainer.config.role_interval, seed)
    return float(np.mean([e.episode_return for e in run_episodes(actor, episodes, 1.0)]))


@pytest.mark.parametrize("algo", ["qmix", "rode"])
def test_learns_clearly_above_random(algo: str, tmp_path: Path) -> None:
    sets = {"algo": algo, "steps": STEPS[algo], "seed": 0, "eval_episodes": 32}
    config = build_config(NAME, map_preset(NAME), sets=sets)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # shared machine; one thread is also the fastest at this size
    try:
        trainer = LocalTrainer(config, tmp_path, quiet=True, sink=lambda ckpt: "unsaved")
        trainer.run()
    finally:
        torch.set_num_threads(threads)
    learned = trainer.progress.last_test["test_return_mean"]
    rand = random_return(trainer, 32, config.seed + EVAL_SEED_OFFSET)
    print(f"{algo}: greedy test return {learned:.3f}, random {rand:.3f}")
    if algo == "rode":
        assert trainer.learner.role_space_version == 1  # roles were fitted and used
    assert 1.0 < rand < 2.0  # the baseline itself is sane
    assert learned >= RATIO * rand, (learned, rand)
