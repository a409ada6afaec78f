"""TD targets against hand-computed values: the role TD (paper Eq. 4) in both return forms,
and the action TD's max over the next role's action space (Eq. 6)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

import rode.learner as learner_mod
from rode.config import Config
from rode.envs.base import EnvSpec
from rode.episode_buffer import Episode, collate
from rode.learner import Hidden, Learner, action_td_loss, block_sums, role_td_loss
from rode.packing import gather_time

SPEC = EnvSpec("tiny", n_agents=1, obs_dim=1, state_dim=1, n_actions=2, episode_limit=5)
GAMMA, C = 0.5, 2


def test_block_sums() -> None:
    x = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0]])
    assert block_sums(x, 2).tolist() == [[3.0, 7.0, 5.0]]
    assert block_sums(x, 5).tolist() == [[15.0]]
    w = torch.tensor([1.0, 0.5])
    assert block_sums(x, 2, w).tolist() == [[2.0, 5.0, 5.0]]


def test_gather_time() -> None:
    x = torch.arange(2 * 4 * 3).view(2, 4, 3)
    idx = torch.tensor([[0, 3], [2, 2]])
    out = gather_time(x, idx)
    assert out.shape == (2, 2, 3)
    assert torch.equal(out[0, 1], x[0, 3]) and torch.equal(out[1, 0], x[1, 2])


def _episode(rewards: list[float], terminated: bool, unavailable: dict[int, int]) -> Episode:
    t = len(rewards)
    avail = np.ones((t + 1, 1, 2), bool)
    for step, action in unavailable.items():
        avail[step, 0, action] = False
    return Episode(
        obs=np.zeros((t + 1, 1, 1), np.float32),
        state=np.zeros((t + 1, 1), np.float32),
        avail=avail,
        alive=np.ones((t + 1, 1), bool),
        actions=np.zeros((t, 1), np.int64),
        roles=np.zeros((t + 1, 1), np.int64),
        reward=np.array(rewards, np.float32),
        terminated=terminated,
        battle_won=False,
    )


class _SumMixer(nn.Module):
    """Q_tot = sum_i Q_i * scale: known values in, known values out."""

    def __init__(self, scale: float) -> None:
        super().__init__()
        self.scale = scale

    def forward(self, q: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return q.sum(-1) * self.scale


def _role_td_targets(
    role_return: str, terminated: bool, monkeypatch: pytest.MonkeyPatch
) -> tuple[torch.Tensor, torch.Tensor]:
    """Run ``role_td_loss`` with known role values and return (targets, valid mask).

    Hidden state at time t is t; the online selector values the roles [0, 1] (it prefers
    role 1), the target selector [100, t]. Double Q therefore bootstraps from the target's
    value of role 1 (= t), unless role 1 has no available action at s_{t+c}; then role 0's
    (= 100). The online mixer outputs 0, so each squared error is y^2.
    """
    config = Config(
        algo="rode", n_roles=2, role_interval=C, gamma=GAMMA, role_return=role_return
    ).validate()
    learner = Learner(SPEC, config)
    learner.set_role_action_spaces([[0], [1]])
    # Episode 1: 5 steps; action 1 (role 1's only action) unavailable at t = 4.
    # Episode 2: 3 steps, always terminated, padded to 5.
    batch = collate(
        [
            _episode([1, 2, 3, 4, 5], terminated, {4: 1}),
            _episode([1, 1, 1], True, {}),
        ]
    )
    t1 = batch.max_t + 1
    h = torch.arange(t1, dtype=torch.float32).view(1, t1, 1, 1).expand(2, t1, 1, 4)
    net, tgt = learner.networks, learner.target
    monkeypatch.setattr(
        net, "role_values", lambda hh: torch.stack([hh[..., 0] * 0, hh[..., 0] * 0 + 1], -1)
    )
    monkeypatch.setattr(
        tgt, "role_values", lambda hh: torch.stack([hh[..., 0] * 0 + 100, hh[..., 0]], -1)
    )
    net.role_mixer = _SumMixer(0.0)
    tgt.role_mixer = _SumMixer(1.0)
    seen: list[tuple[torch.Tensor, torch.Tensor]] = []
    real = learner_mod.masked_mean

    def capture(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        seen.append((x.detach().clone(), mask.clone()))
        return real(x, mask)

    monkeypatch.setattr(learner_mod, "masked_mean", capture)
    p = learner.unroll.packing(batch)
    rows = h[p.keep]
    role_td_loss(net, tgt, batch, p, rows, rows, config)
    ((squared, valid),) = seen
    return squared.sqrt(), valid


@pytest.mark.parametrize("terminated", [True, False])
def test_paper_role_target(terminated: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    y, valid = _role_td_targets("paper", terminated, monkeypatch)
    assert valid.tolist() == [[1, 1, 1], [1, 1, 0]]
    # episode 1, blocks starting 0, 2, 4 bootstrap at s_2, s_4 (role 1 masked: 100), s_5
    last = 5.0 if terminated else 5 + GAMMA * 5
    expected1 = [1 + 2 + GAMMA * 2, 3 + 4 + GAMMA * 100, last]
    # episode 2 (length 3): blocks at 0 and 2; the second ends the episode
    expected2 = [1 + 1 + GAMMA * 2, 1.0]
    assert y[0].tolist() == pytest.approx(expected1)
    assert y[1, :2].tolist() == pytest.approx(expected2)


@pytest.mark.parametrize("terminated", [True, False])
def test_smdp_role_target(terminated: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    y, valid = _role_td_targets("smdp", terminated, monkeypatch)
    assert valid.tolist() == [[1, 1, 1], [1, 1, 0]]
    g = GAMMA
    last = 5.0 if terminated else 5 + g * 5  # a 1-step block discounts by gamma^1
    expected1 = [1 + g * 2 + g**2 * 2, 3 + g * 4 + g**2 * 100, last]
    expected2 = [1 + g * 1 + g**2 * 2, 1.0]
    assert y[0].tolist() == pytest.approx(expected1)
    assert y[1, :2].tolist() == pytest.approx(expected2)


def test_action_target_max_is_over_the_next_roles_space(monkeypatch: pytest.MonkeyPatch) -> None:
    """One agent, actions {0, 1}, role 0 = {0} and role 1 = {1}, both always available. Every
    Q-value is known: the online net prefers action 1 and values the taken action 0 at 0; the
    target values action 0 at 10 and action 1 at 20; Q_tot is the sum. An agent in role 0 at
    t + 1 may only bootstrap from action 0 (10), one in role 1 from action 1 (20)."""
    config = Config(algo="rode", n_roles=2, role_interval=5, gamma=0.5).validate()
    learner = Learner(SPEC, config)
    learner.set_role_action_spaces([[0], [1]])
    batch = collate([_episode([1.0, 1.0], False, {}), _episode([1.0, 1.0], False, {})])
    batch.roles[1] = 1  # episode 1 holds role 1 throughout
    net, tgt = learner.networks, learner.target
    monkeypatch.setattr(net, "action_values", lambda h, roles: h[..., :2] * 0 + ONLINE_Q)
    monkeypatch.setattr(tgt, "action_values", lambda h, roles: h[..., :2] * 0 + TARGET_Q)
    net.mixer = tgt.mixer = _SumMixer(1.0)
    p = learner.unroll.packing(batch)
    rows = torch.zeros(int(p.keep.sum()), 1, config.hidden_dim)
    seen: list[torch.Tensor] = []
    real = learner_mod.masked_mean
    monkeypatch.setattr(learner_mod, "masked_mean", lambda x, m: seen.append(x) or real(x, m))
    action_td_loss(
        net, tgt, batch, p, Hidden(rows, rows), Hidden(rows, rows), config, learner.unroll
    )
    y = seen[0].sqrt()  # Q_tot of the taken action is 0, so each squared error is y^2
    assert y.tolist() == pytest.approx([1 + 0.5 * 10] * 2 + [1 + 0.5 * 20] * 2)


ONLINE_Q, TARGET_Q = torch.tensor([0.0, 1.0]), torch.tensor([10.0, 20.0])


def test_dead_agents_roles_do_not_enter_the_role_td() -> None:
    """Agent 1 is dead from the start: whatever its role encoder says, the role TD is the same
    (its Q^beta is 0 in Q^beta_tot and in the target); agent 0's does change it."""
    spec = EnvSpec("pair", n_agents=2, obs_dim=1, state_dim=1, n_actions=2, episode_limit=6)
    torch.manual_seed(0)
    learner = Learner(spec, Config(algo="rode", n_roles=2, role_interval=C).validate())
    learner.set_role_action_spaces([[0, 1], [1]])
    t = 6
    episode = Episode(
        obs=np.zeros((t + 1, 2, 1), np.float32),
        state=np.arange(t + 1, dtype=np.float32)[:, None],
        avail=np.ones((t + 1, 2, 2), bool),
        alive=np.tile([True, False], (t + 1, 1)),
        actions=np.zeros((t, 2), np.int64),
        roles=np.tile([0, 1], (t + 1, 1)),
        reward=np.ones(t, np.float32),
        terminated=False,
        battle_won=False,
    )
    batch = collate([episode])
    p = learner.unroll.packing(batch)
    h = torch.randn(t + 1, 2, learner.config.hidden_dim)

    def loss(hidden: torch.Tensor) -> float:
        with torch.no_grad():
            nets, target = learner.networks, learner.target
            td, _ = role_td_loss(nets, target, batch, p, hidden, hidden, learner.config)
            return td.item()

    base = loss(h)
    other = h.clone()
    other[:, 1] = torch.randn(t + 1, learner.config.hidden_dim)
    assert loss(other) == pytest.approx(base, rel=1e-6)
    other[:, 0] = torch.randn(t + 1, learner.config.hidden_dim)
    assert loss(other) != pytest.approx(base, rel=1e-3)
