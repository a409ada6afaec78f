"""Run RODE on any PettingZoo ``ParallelEnv`` that has ``state()``.

Agents that are absent (dead, or not yet spawned) are padded: zero observation, only action 0
available, not alive. Observations of different sizes are zero-padded to the largest, action
spaces of different sizes are padded with unavailable actions. Masks come from an
``action_mask`` observation key when the env provides one.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces

from rode.envs.base import EnvSpec, Observation, StepBatch, first_step

REWARD_REDUCTIONS: dict[str, Callable[[list[float]], np.floating]] = {
    "mean": np.mean,
    "sum": np.sum,
}


def _obs_size(space: spaces.Space, agent: str) -> int:
    """Features in one flat observation, under the ``observation`` key of a masked env."""
    inner = space["observation"] if isinstance(space, spaces.Dict) else space
    if inner.shape is None:
        raise ValueError(f"agent {agent} has an observation space without a shape: {inner}")
    return int(np.prod(inner.shape))


class PettingZooBatchedEnv:
    """``num_envs`` instances of one ParallelEnv behind the ``BatchedEnv`` interface."""

    def __init__(
        self,
        factory: Callable[..., Any],
        num_envs: int,
        seed: int,
        name: str,
        reward: str = "mean",
        **env_kwargs: Any,
    ) -> None:
        if reward not in REWARD_REDUCTIONS:
            raise ValueError(f"reward must be one of {sorted(REWARD_REDUCTIONS)}, got {reward!r}")
        self._reduce = REWARD_REDUCTIONS[reward]
        try:
            self.envs = [factory(**env_kwargs) for _ in range(num_envs)]
        except TypeError as exc:
            raise ValueError(f"bad option for {name}: {exc}") from None
        self.num_envs = num_envs
        self._seed = seed
        env = self.envs[0]
        self.agents: list[str] = list(env.possible_agents)
        for agent in self.agents:
            if not isinstance(env.action_space(agent), spaces.Discrete):
                raise ValueError(f"{name}: agent {agent} has a non-discrete action space")
        self._n_actions = [int(env.action_space(a).n) for a in self.agents]
        obs_dims = [_obs_size(env.observation_space(a), a) for a in self.agents]
        env.reset(seed=seed)
        limit = getattr(env.unwrapped, "max_cycles", None) or getattr(env, "max_cycles", 0)
        self.spec = EnvSpec(
            name=name,
            n_agents=len(self.agents),
            obs_dim=max(obs_dims),
            state_dim=int(np.asarray(env.state()).size),
            n_actions=max(self._n_actions),
            episode_limit=int(limit) or 1000,
        )
        self._episode = 0

    def _fill(self, i: int, observations: dict[str, Any], out: tuple[np.ndarray, ...]) -> None:
        obs, state, avail, alive = out
        state[i] = np.asarray(self.envs[i].state(), dtype=np.float32).ravel()
        for j, agent in enumerate(self.agents):
            if agent not in observations:
                avail[i, j, 0] = True
                continue
            o = observations[agent]
            mask = None
            if isinstance(o, dict):
                mask = o.get("action_mask")
                o = o["observation"]
            o = np.asarray(o, dtype=np.float32).ravel()
            obs[i, j, : o.size] = o
            avail[i, j, : self._n_actions[j]] = True if mask is None else np.asarray(mask, bool)
            alive[i, j] = True

    def _empty(self) -> Observation:
        b, n, s = self.num_envs, self.spec.n_agents, self.spec
        return (
            np.zeros((b, n, s.obs_dim), np.float32),
            np.zeros((b, s.state_dim), np.float32),
            np.zeros((b, n, s.n_actions), bool),
            np.zeros((b, n), bool),
        )

    def _reset_one(self, i: int, out: tuple[np.ndarray, ...]) -> None:
        observations, _ = self.envs[i].reset(seed=self._seed + self._episode * self.num_envs + i)
        self._fill(i, observations, out)

    def reset(self) -> StepBatch:
        out = self._empty()
        for i in range(self.num_envs):
            self._reset_one(i, out)
        self._episode += 1
        return first_step(*out)

    def step(self, actions: np.ndarray) -> StepBatch:
        actions = np.asarray(actions)
        expected = (self.num_envs, self.spec.n_agents)
        if actions.shape != expected:
            raise ValueError(f"actions must have shape {expected}, got {actions.shape}")
        final = self._empty()
        reward = np.zeros(self.num_envs, np.float32)
        terminated = np.zeros(self.num_envs, bool)
        truncated = np.zeros(self.num_envs, bool)
        won = np.zeros(self.num_envs, bool)
        for i, env in enumerate(self.envs):
            live = list(env.agents)
            acts = {a: int(actions[i, self.agents.index(a)]) for a in live}
            observations, rewards, terms, truncs, infos = env.step(acts)
            reward[i] = self._reduce([rewards[a] for a in live]) if live else 0.0
            won[i] = any(bool(info.get("battle_won", False)) for info in infos.values())
            self._fill(i, observations, final)
            if not env.agents or all(terms.get(a) or truncs.get(a) for a in live):
                terminated[i] = any(terms.get(a, False) for a in live)
                truncated[i] = not terminated[i]
        batch = StepBatch.with_resets(final, reward, terminated, truncated, won, self._restart)
        if batch.done.any():
            self._episode += 1
        return batch

    def _restart(self, idx: np.ndarray) -> Observation:
        fresh = self._empty()
        for i in idx:
            self._reset_one(int(i), fresh)
        return fresh[0][idx], fresh[1][idx], fresh[2][idx], fresh[3][idx]

    def close(self) -> None:
        for env in self.envs:
            env.close()
