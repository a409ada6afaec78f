"""A learner on the toy task with a batch of its own episodes, and the check that its
checkpoint resumes exactly: the baselines' checkpoint tests share them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from rode.actor import Actor, run_episodes
from rode.checkpoint import read_checkpoint, write_checkpoint
from rode.config import build_config, map_preset
from rode.envs.registry import make_env
from rode.episode_buffer import Batch, collate
from rode.learner import Learner

NAME = "toy/rendezvous"


def learner_and_batch(sets: dict[str, Any]) -> tuple[Learner, Batch]:
    """A fresh learner for ``sets`` and 8 episodes its networks played at epsilon 1."""
    config = build_config(NAME, map_preset(NAME), sets={"batch_size": 8, **sets})
    env = make_env(NAME, 8, seed=0)
    torch.manual_seed(0)
    learner = Learner(env.spec, config)
    batch = collate(run_episodes(Actor(env, learner.networks, 5, seed=0), 8, epsilon=1.0))
    return learner, batch


def assert_resumes_exactly(learner: Learner, batch: Batch, env_steps: int, path: Path) -> None:
    """A fresh learner (other initial weights) restored from ``learner``'s checkpoint gives
    the same figures for one more update at ``env_steps``, and the same weights after it.
    Both draw from the same global RNG state (ROMA's role noise does)."""
    write_checkpoint(path, learner.checkpoint())
    torch.manual_seed(1)
    fresh = Learner(learner.spec, learner.config)
    fresh.restore(read_checkpoint(path))
    rng = torch.get_rng_state()
    ours = learner.update(batch, env_steps)
    torch.set_rng_state(rng)
    assert ours == fresh.update(batch, env_steps)
    theirs = fresh.networks.state_dict()
    for key, value in learner.networks.state_dict().items():
        assert torch.equal(value, theirs[key]), key
