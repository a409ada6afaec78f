"""The action TD (paper Eq. 6, and its TD(lambda) form) on the packed rows equals it step by
step over episodes."""

from __future__ import annotations

import pytest
import torch

from rode.config import Config, map_preset
from rode.envs.registry import make_env
from rode.episode_buffer import Batch
from rode.learner import Hidden, Learner, action_td_loss, lambda_returns
from rode.packing import PackedUnroll, PaddedUnroll, Unroll
from rode.value_estimates import returns_to_go
from services.bench.learner import synthetic_batch


def _next_role(learner: Learner, b: Batch, h: Hidden, i: int, s: int) -> torch.Tensor:
    """The role at s + 1: the stored one, but at the end of an episode that ends on a role
    boundary (no role was chosen there) the greedy selector's pick."""
    length, net = int(b.lengths[i]), learner.networks
    if s + 1 < length or length % learner.config.role_interval:
        return b.roles[i, s + 1]
    q = net.role_values(h.role[i, length]).masked_fill(
        ~net.allowed_roles(b.avail[i, length]), float("-inf")
    )
    return q.argmax(-1)


def _step_by_step(learner: Learner, b: Batch, h: Hidden, h_tgt: Hidden) -> torch.Tensor:
    """Eq. 6 one (episode, t) at a time, looping over each episode's own length."""
    net, tgt, gamma = learner.networks, learner.target, learner.config.gamma
    lam = learner.config.td_lambda
    errors = []
    for i, length in enumerate(b.lengths.tolist()):
        q_tots, targets = [], []
        for s in range(length):
            q = net.action_values(h.policy[i, s], b.roles[i, s])
            q_a = q.gather(-1, b.actions[i, s, :, None]).squeeze(-1)
            role_next = _next_role(learner, b, h, i, s)
            allowed = net.allowed_actions(b.avail[i, s + 1], role_next)
            online = net.action_values(h.policy[i, s + 1], role_next)
            a_next = online.masked_fill(~allowed, float("-inf")).argmax(-1, keepdim=True)
            q_next = tgt.action_values(h_tgt.policy[i, s + 1], role_next)
            v_next = tgt.mixer(q_next.gather(-1, a_next).squeeze(-1), b.state[i, s + 1])
            targets.append((b.reward[i, s], 1 - b.terminated[i, s], v_next))
            q_tots.append(net.mixer(q_a, b.state[i, s]))
        later = None  # G_{s+1}: the lambda-return from the next step, none after the last
        for s in reversed(range(length)):
            r, alive, v_next = targets[s]
            blend = v_next if later is None else (1 - lam) * v_next + lam * later
            later = r + gamma * alive * blend
            errors.append((q_tots[s] - later) ** 2)
    return torch.stack(errors).mean()


@pytest.mark.parametrize(
    ("td_lambda", "unroll"), [(0.0, PackedUnroll()), (0.6, PackedUnroll()), (0.6, PaddedUnroll())]
)
def test_action_td_on_filled_steps_equals_the_per_step_loop(
    td_lambda: float, unroll: Unroll
) -> None:
    name = "toy/rendezvous"
    config = Config(**map_preset(name), map=name, td_lambda=td_lambda).validate()
    spec = make_env(name, 1, seed=0).spec
    torch.manual_seed(5)
    learner = Learner(spec, config, unroll=unroll)
    learner.set_role_action_spaces([[0, 3, 6], [1, 4, 7], [2, 5, 8]])
    learner.target.load_state_dict(learner.networks.state_dict())
    for p in learner.target.parameters():
        p.data.add_(0.1 * torch.randn_like(p))  # a target that differs from the online nets
    # Episode 3 (length 5 = c) times out on a role boundary: its last bootstrap needs a role
    # that was never stored.
    b = synthetic_batch(spec, config, batch=4, t=9, seed=1, lengths=[2, 9, 5, 5])
    b.terminated[0, 1] = b.terminated[2, 4] = 1.0  # two episodes end in a terminal state
    b.avail[1, 3, :, [0, 3, 6]] = False  # role 0's actions unavailable at one step
    b.roles[3, 5] = b.roles[3, 4]  # what the actor records there: the previous role, copied

    def hidden() -> Hidden:
        return Hidden(*(torch.randn(4, 10, spec.n_agents, config.hidden_dim) for _ in "pr"))

    h, h_tgt = hidden(), hidden()
    p = unroll.packing(b)
    with torch.no_grad():
        td, _, _ = action_td_loss(
            learner.networks,
            learner.target,
            b,
            p,
            Hidden(h.policy[p.keep], h.role[p.keep]),
            Hidden(h_tgt.policy[p.keep], None),
            config,
            unroll,
        )
        expected = _step_by_step(learner, b, h, h_tgt)
    assert abs(td.item() - expected.item()) < 1e-5 * max(1.0, expected.item())


def test_lambda_one_is_the_return_to_the_end_and_lambda_zero_the_one_step_target() -> None:
    reward = torch.tensor([[1.0, 0.0, 2.0, 0.0], [0.5, 1.0, 0.0, 0.0]])
    terminated = torch.tensor([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    exists = torch.tensor([[True, True, True, False], [True, True, False, False]])
    v_next = torch.tensor([[3.0, 4.0, 9.0, 0.0], [6.0, 8.0, 0.0, 0.0]])
    gamma = 0.9
    full = lambda_returns(reward, terminated, v_next, exists, gamma, 1.0)
    # Episode 0 ended in a terminal state: the return to its end, no bootstrap at all.
    assert torch.allclose(full[0, :3], returns_to_go(reward[:1, :3], gamma)[0])
    # Episode 1 hit the time limit after 2 steps: it bootstraps on V once, at its last step.
    cut_short = [0.5 + gamma * (1.0 + gamma * 8.0), 1.0 + gamma * 8.0]
    assert torch.allclose(full[1, :2], torch.tensor(cut_short))
    one_step = lambda_returns(reward, terminated, v_next, exists, gamma, 0.0)
    expected = reward + gamma * (1 - terminated) * v_next
    assert torch.allclose(one_step[exists], expected[exists])
