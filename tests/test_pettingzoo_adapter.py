"""The PettingZoo adapter: mpe2 shapes, reset semantics, dead-agent padding, action masks."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from gymnasium import spaces

from rode.envs.pettingzoo_adapter import PettingZooBatchedEnv
from rode.envs.registry import UnknownEnvError, make_env


@pytest.mark.parametrize(
    ("name", "n", "obs", "state", "actions"),
    [("mpe2/simple_spread_v4", 3, 18, 54, 5), ("mpe2/simple_reference_v3", 2, 21, 42, 50)],
)
def test_mpe2_shapes(name: str, n: int, obs: int, state: int, actions: int) -> None:
    env = make_env(name, 2, seed=0)
    s = env.spec
    assert (s.n_agents, s.obs_dim, s.state_dim, s.n_actions, s.episode_limit) == (
        n,
        obs,
        state,
        actions,
        25,
    )
    b = env.reset()
    assert b.obs.shape == (2, n, obs) and b.obs.dtype == np.float32
    assert b.state.shape == (2, state)
    assert b.avail.shape == (2, n, actions) and b.avail.all()
    assert b.alive.all() and not b.done.any()
    nb = env.step(np.zeros((2, n), np.int64))
    assert nb.reward.shape == (2,) and nb.obs.shape == (2, n, obs)
    env.close()


def test_mpe2_reset_semantics() -> None:
    """Until the limit obs == final_obs; on done, final_* is the last step, obs the new episode."""
    env = make_env("mpe2/simple_spread_v4", 2, seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    for t in range(25):
        nb = env.step(rng.integers(0, 5, size=(2, 3)))
        if t < 24:
            assert not nb.done.any()
            np.testing.assert_array_equal(nb.final_obs, nb.obs)
            np.testing.assert_array_equal(nb.final_state, nb.state)
    assert nb.truncated.all() and not nb.terminated.any()  # mpe ends by max_cycles
    assert not np.allclose(nb.final_obs, nb.obs)
    assert nb.alive.all() and nb.final_alive.all()
    # the next step belongs to the new episode and is not done
    nb2 = env.step(np.zeros((2, 3), np.int64))
    assert not nb2.done.any()
    env.close()


def test_mpe2_same_seed_same_episode() -> None:
    a, b = make_env("mpe2/simple_spread_v4", 2, seed=5), make_env("mpe2/simple_spread_v4", 2, 5)
    np.testing.assert_array_equal(a.reset().obs, b.reset().obs)


class FakeParallelEnv:
    """Two agents with different sizes and masks; agent "b" dies at step ``death``."""

    def __init__(self, death: int = 2, limit: int = 5, a_death: int = 0) -> None:
        self.possible_agents = ["a", "b"]
        self.death, self.max_cycles, self.a_death = death, limit, a_death
        self._obs = {
            "a": spaces.Dict(
                {
                    "observation": spaces.Box(-1, 1, (3,)),
                    "action_mask": spaces.Box(0, 1, (3,), np.int8),
                }
            ),
            "b": spaces.Dict(
                {
                    "observation": spaces.Box(-1, 1, (2,)),
                    "action_mask": spaces.Box(0, 1, (4,), np.int8),
                }
            ),
        }
        self._act = {"a": spaces.Discrete(3), "b": spaces.Discrete(4)}
        self.received: list[dict[str, int]] = []

    @property
    def unwrapped(self) -> FakeParallelEnv:
        return self

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._act[agent]

    def state(self) -> np.ndarray:
        return np.array([self.t, len(self.agents)], np.float32)

    def _observe(self) -> dict[str, dict[str, np.ndarray]]:
        out = {}
        for agent in self.agents:
            size = 3 if agent == "a" else 2
            mask = np.zeros(3 if agent == "a" else 4, np.int8)
            mask[(self.t + (agent == "b")) % len(mask)] = 1
            mask[-1] = 1
            obs = np.full(size, 0.1 * (self.t + 1), np.float32)
            out[agent] = {"observation": obs, "action_mask": mask}
        return out

    def reset(self, seed: int | None = None, options: Any = None) -> tuple[dict, dict]:
        self.t = 0
        self.agents = list(self.possible_agents)
        return self._observe(), {a: {} for a in self.agents}

    def step(self, actions: dict[str, int]) -> tuple[dict, ...]:
        assert set(actions) == set(self.agents), "actions sent for absent agents"
        self.received.append(dict(actions))
        self.t += 1
        dies = {"a": self.a_death or self.max_cycles + 1, "b": self.death}
        terms = {a: self.t >= dies[a] for a in self.agents}
        truncs = {a: self.t >= self.max_cycles for a in self.agents}
        obs = self._observe()
        rewards = {a: 1.0 if a == "a" else 3.0 for a in self.agents}
        infos = {a: {} for a in self.agents}
        self.agents = [a for a in self.agents if not (terms[a] or truncs[a])]
        return obs, rewards, terms, truncs, infos

    def close(self) -> None:
        pass


def test_padding_of_absent_agent_and_action_masks() -> None:
    env = PettingZooBatchedEnv(FakeParallelEnv, 1, seed=0, name="fake")
    s = env.spec
    assert (s.n_agents, s.obs_dim, s.n_actions, s.state_dim, s.episode_limit) == (2, 3, 4, 2, 5)
    b = env.reset()
    # masks come from the action_mask key; b's smaller obs and a's smaller action set are padded
    assert b.avail[0].tolist() == [[True, False, True, False], [False, True, False, True]]
    np.testing.assert_allclose(b.obs[0, 1], [0.1, 0.1, 0.0])
    assert b.alive[0].tolist() == [True, True]

    nb = env.step(np.array([[2, 3]]))  # t = 1
    assert nb.reward[0] == pytest.approx(2.0)  # mean over live agents
    nb = env.step(np.array([[2, 3]]))  # t = 2: b terminates now, still observed this step
    assert nb.alive[0].tolist() == [True, True] and not nb.done[0]
    assert nb.reward[0] == pytest.approx(2.0)
    nb = env.step(np.array([[2, 0]]))  # t = 3: b is gone
    assert env.envs[0].received[-1] == {"a": 2}  # no action sent for the absent agent
    assert nb.alive[0].tolist() == [True, False]
    np.testing.assert_array_equal(nb.obs[0, 1], 0.0)
    assert nb.avail[0, 1].tolist() == [True, False, False, False]  # only the no-op
    assert nb.reward[0] == pytest.approx(1.0)  # only a's reward
    nb = env.step(np.array([[2, 0]]))  # t = 4
    nb = env.step(np.array([[2, 0]]))  # t = 5: a is truncated at the limit
    assert nb.truncated[0] and not nb.terminated[0]
    assert nb.final_alive[0].tolist() == [True, False]
    assert nb.alive[0].tolist() == [True, True]  # the new episode has both agents again
    np.testing.assert_allclose(nb.final_obs[0, 0], 0.6)
    np.testing.assert_allclose(nb.obs[0, 0], 0.1)
    np.testing.assert_array_equal(nb.final_state[0], [5.0, 0.0])  # state() after the last step


def test_all_agents_terminated_is_terminated() -> None:
    env = PettingZooBatchedEnv(lambda: FakeParallelEnv(death=1, a_death=3), 1, seed=0, name="fake")
    env.reset()
    for _ in range(2):
        assert not env.step(np.array([[2, 0]])).done[0]
    nb = env.step(np.array([[2, 0]]))  # a dies too: a true end, no bootstrap
    assert nb.terminated[0] and not nb.truncated[0]
    assert nb.alive[0].all()  # already the next episode


def test_unknown_pettingzoo_module() -> None:
    with pytest.raises(UnknownEnvError, match="no_such_pkg"):
        make_env("no_such_pkg/env_v0", 1, seed=0)
    with pytest.raises(UnknownEnvError, match="not_a_map"):
        make_env("not_a_map", 1, seed=0)


def test_env_kwargs_in_the_name_reach_the_env() -> None:
    """``NAME:key=value,...`` passes parallel_env arguments (it used to be dropped silently)."""
    short = make_env("mpe2/simple_spread_v4:max_cycles=7,N=2", 1, seed=0)
    assert short.spec.episode_limit == 7 and short.spec.n_agents == 2
    default = make_env("mpe2/simple_spread_v4", 1, seed=0)
    assert default.spec.episode_limit == 25 and default.spec.n_agents == 3


@pytest.mark.parametrize(
    ("name", "named"),
    [
        ("mpe2/simple_spread_v4:max_cycles", "'max_cycles' is not key=value"),
        ("mpe2/simple_spread_v4:=3", "'=3' is not key=value"),
        ("mpe2/simple_spread_v4:no_such_option=1", "no_such_option"),
    ],
)
def test_malformed_or_unknown_env_kwargs_are_refused(name: str, named: str) -> None:
    with pytest.raises(UnknownEnvError, match=named):
        make_env(name, 1, seed=0)
