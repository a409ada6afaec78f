"""Greedy evaluation: epsilon 0 for roles and actions, on env instances of its own.

Used by both trainers, by the distributed evaluation worker and by ``rode eval``; the episodes
never reach the replay buffer.
"""

from __future__ import annotations

from rode.actor import Actor, run_episodes
from rode.config import Config
from rode.envs.registry import make_env
from rode.episode_buffer import Episode
from rode.networks import RodeNetworks
from rode.reporting import summarize
from rode.value_estimates import value_estimates

# Evaluation seeds sit this far from the training seed, so test battles never replay training ones.
EVAL_SEED_OFFSET = 100_003


def play(
    map_name: str, networks: RodeNetworks, config: Config, episodes: int, seed: int
) -> list[Episode]:
    """``episodes`` greedy episodes of ``map_name``, on min(num_envs, episodes) envs at once."""
    env = make_env(map_name, min(config.num_envs, episodes), seed, **config.env_options())
    try:
        actor = Actor(env, networks, config.role_interval, seed, lockstep=config.lockstep_envs)
        return run_episodes(actor, episodes, epsilon=0.0)
    finally:
        env.close()


def evaluate(
    map_name: str, networks: RodeNetworks, config: Config, episodes: int, seed: int
) -> dict[str, float | None]:
    """Greedy results, and how far Q_tot was off the return that followed (a rising gap is
    the value divergence that precedes a collapse, rode.value_estimates)."""
    played = play(map_name, networks, config, episodes, seed)
    results = summarize(played) | value_estimates(networks, played, config.gamma)
    return {f"test_{k}": v for k, v in results.items()}
