"""Acting with roles: roles change only every c steps; actions stay in A_role AND the mask."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rode.actor import Actor
from rode.config import Config, map_preset
from rode.envs.base import EnvSpec, StepBatch, first_step
from rode.envs.registry import make_env
from rode.episode_buffer import Episode
from rode.learner import Learner


def fitted_learner(env_spec: EnvSpec, groups: list[list[int]], **overrides: object) -> Learner:
    """A RODE learner whose role spaces came out of the real clustering of crafted z_a."""
    config = Config(**{**overrides, "algo": "rode", "n_roles": len(groups)}).validate()
    learner = Learner(env_spec, config)
    rng = np.random.default_rng(0)
    z = np.zeros((env_spec.n_actions, config.action_repr_dim), np.float32)
    centres = rng.normal(size=(len(groups), config.action_repr_dim)) * 3
    for c, group in enumerate(groups):
        z[group] = centres[c] + 0.01 * rng.normal(size=(len(group), config.action_repr_dim))
    learner.networks.action_repr.copy_(torch.from_numpy(z))
    assert learner.maybe_fit_roles(config.clustering_start_steps)
    spaces = learner.role_action_spaces
    assert all(len(s) < env_spec.n_actions for s in spaces), spaces  # really restricted
    return learner


def check_episode(ep: Episode, spaces: list[list[int]], c: int) -> int:
    """Assert the role and action rules on one episode; returns how many fallbacks it had."""
    t_len = ep.length
    assert (ep.roles[t_len] == ep.roles[t_len - 1]).all()
    for t in range(1, t_len):
        if t % c:
            assert (ep.roles[t] == ep.roles[t - 1]).all(), (t, ep.roles[:t_len])
    assert (ep.roles[:t_len] < len(spaces)).all()  # never a role without actions
    fallbacks = 0
    for t in range(t_len):
        for i in range(ep.actions.shape[1]):
            a, avail = int(ep.actions[t, i]), ep.avail[t, i]
            assert avail[a], (t, i, a)
            space = spaces[int(ep.roles[t, i])]
            if avail[space].any():
                assert a in space, (t, i, a, space)
            else:
                fallbacks += 1
    return fallbacks


def role_changes(episodes: list[Episode], c: int) -> int:
    return sum(
        int((ep.roles[t] != ep.roles[t - 1]).any())
        for ep in episodes
        for t in range(c, ep.length, c)
    )


def collect(actor: Actor, n_episodes: int, epsilon: float) -> list[Episode]:
    episodes: list[Episode] = []
    while len(episodes) < n_episodes:
        episodes.extend(actor.step(epsilon))
    return episodes


@pytest.mark.parametrize("epsilon", [1.0, 0.3, 0.0])
def test_roles_and_actions_on_rendezvous(epsilon: float) -> None:
    name = "toy/rendezvous"
    env = make_env(name, 4, seed=0)
    learner = fitted_learner(env.spec, [[0, 3, 6], [1, 4, 7], [2, 5, 8]], **map_preset(name))
    c = learner.config.role_interval
    actor = Actor(env, learner.networks, c, seed=1)
    episodes = collect(actor, 8, epsilon)
    for ep in episodes:
        check_episode(ep, learner.role_action_spaces, c)
    if epsilon > 0:
        assert role_changes(episodes, c) > 0  # roles do get re-chosen at boundaries


@pytest.mark.parametrize("epsilon", [1.0, 0.2])
def test_roles_and_actions_on_mpe2_through_adapter(epsilon: float) -> None:
    env = make_env("mpe2/simple_spread_v4", 2, seed=0)
    # 5 actions: clusters {0,1}, {2,3} and the outlier {4}, which joins both roles.
    learner = fitted_learner(env.spec, [[0, 1], [2, 3], [4]])
    assert sorted(learner.role_action_spaces) == [[0, 1, 4], [2, 3, 4]]
    assert learner.networks.role_valid.tolist() == [True, True, False]
    c = learner.config.role_interval
    actor = Actor(env, learner.networks, c, seed=2)
    episodes = collect(actor, 2, epsilon)
    assert all(ep.length == env.spec.episode_limit for ep in episodes)
    for ep in episodes:
        check_episode(ep, learner.role_action_spaces, c)
    assert role_changes(episodes, c) > 0
    env.close()


class MaskedEnv:
    """Random env masks that often exclude the whole current role space between boundaries."""

    def __init__(self, num_envs: int, seed: int) -> None:
        self.num_envs, self.n, self.a = num_envs, 2, 6
        self.spec = EnvSpec("masked", self.n, 3, 4, self.a, episode_limit=12)
        self.rng = np.random.default_rng(seed)
        self.t = np.zeros(num_envs, np.int64)

    def _obs(self) -> tuple[np.ndarray, ...]:
        b, n = self.num_envs, self.n
        avail = self.rng.random((b, n, self.a)) < 0.3
        single = self.rng.integers(0, self.a, size=(b, n))
        only_one = self.rng.random((b, n)) < 0.5  # a single action: often outside the role
        avail[only_one] = False
        avail[only_one, single[only_one]] = True
        avail[~avail.any(-1), 0] = True
        obs = self.rng.normal(size=(b, n, 3)).astype(np.float32)
        return obs, np.zeros((b, 4), np.float32), avail, np.ones((b, n), bool)

    def reset(self) -> StepBatch:
        self.t[:] = 0
        self._last = self._obs()
        return first_step(*self._last)

    def step(self, actions: np.ndarray) -> StepBatch:
        avail = self._last[2]
        rows, agents = np.indices(actions.shape)
        assert avail[rows, agents, actions].all(), "an unavailable action was sent to the env"
        self.t += 1
        done = self.t >= self.spec.episode_limit
        self.t[done] = 0
        self._last = nxt = self._obs()
        zeros = np.zeros(self.num_envs, bool)
        return StepBatch(*nxt, np.ones(self.num_envs, np.float32), done, zeros, zeros.copy(), *nxt)

    def close(self) -> None:
        pass


@pytest.mark.parametrize("epsilon", [1.0, 0.0])
def test_mask_alone_when_role_and_mask_are_disjoint(epsilon: float) -> None:
    env = MaskedEnv(4, seed=3)
    learner = fitted_learner(env.spec, [[0, 1], [2, 3], [4, 5]], role_interval=4)
    actor = Actor(env, learner.networks, 4, seed=4)
    episodes = collect(actor, 8, epsilon)
    fallbacks = sum(check_episode(ep, learner.role_action_spaces, 4) for ep in episodes)
    assert fallbacks > 0  # the empty-intersection case really happened (and was handled)


def test_allowed_actions_and_roles_directly() -> None:
    spec = EnvSpec("tiny", 1, 2, 2, 4, 5)
    learner = Learner(spec, Config(algo="rode", n_roles=3).validate())
    learner.set_role_action_spaces([[0, 1], [2, 3]])
    net = learner.networks
    avail = torch.tensor([[[True, False, True, False]], [[False, False, True, True]]])
    roles = torch.tensor([[1], [0]])
    allowed = net.allowed_actions(avail, roles)
    assert allowed.tolist() == [[[False, False, True, False]], [[False, False, True, True]]]
    assert net.allowed_roles(avail).tolist() == [[[True, True, False]], [[False, True, False]]]


@pytest.mark.parametrize("epsilon", [1.0, 0.0])
def test_roles_without_an_available_action_are_never_chosen(
    epsilon: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    """At every role boundary an agent whose env mask leaves role j no action does not take
    role j, explored or greedy, even when the selector values role j most."""
    env = MaskedEnv(8, seed=5)
    learner = fitted_learner(env.spec, [[0, 1], [2, 3], [4, 5]], role_interval=2)
    net = learner.networks
    spaces = learner.role_action_spaces
    favourite = next(j for j, s in enumerate(spaces) if 0 not in s)  # 0 is always available
    boost = torch.zeros(net.n_roles)
    boost[favourite] = 100.0
    real_values = net.role_values
    monkeypatch.setattr(net, "role_values", lambda h: real_values(h) + boost)
    actor = Actor(env, net, 2, seed=6)
    episodes = collect(actor, 32, epsilon)
    boundaries = unavailable = 0
    for ep in episodes:
        for t in range(0, ep.length, 2):
            for i in range(env.n):
                boundaries += 1
                role_space = spaces[int(ep.roles[t, i])]
                assert ep.avail[t, i, role_space].any(), (t, i, ep.roles[t, i])
                unavailable += not ep.avail[t, i, spaces[favourite]].any()
    assert unavailable > 0.1 * boundaries  # the favourite really was often out of reach
