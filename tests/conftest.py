"""Shared fixtures: one local Ray for the whole session (each init costs seconds), and real
episodes collected by a random policy."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

import services.distributed  # noqa: F401  (sets RAY_AUTH_MODE before ray is imported)
from rode.actor import Actor, run_episodes
from rode.config import build_config, map_preset
from rode.envs.registry import make_env
from rode.episode_buffer import Episode
from rode.networks import RodeNetworks


@pytest.fixture(scope="session")
def ray_session() -> Iterator[None]:
    import ray

    ray.init(
        num_cpus=2,
        include_dashboard=False,
        object_store_memory=256 * 1024 * 1024,
        log_to_driver=False,
    )
    yield
    ray.shutdown()


def _random_episodes(map_name: str, count: int, envs: int = 4) -> list[Episode]:
    config = build_config(map_name, map_preset(map_name))
    env = make_env(map_name, envs, seed=0)
    try:
        actor = Actor(env, RodeNetworks(env.spec, config), config.role_interval, seed=0)
        return run_episodes(actor, count, epsilon=1.0)
    finally:
        env.close()


@pytest.fixture
def random_episodes() -> Callable[..., list[Episode]]:
    """``random_episodes(map_name, count, envs=4)``: episodes of a uniformly random policy."""
    return _random_episodes
