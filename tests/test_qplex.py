"""QPLEX (rode/qplex.py): IGM, lambda > 0, the dueling sum, a hand-computed case, the official
stop-gradient; RODE's role-level mixer sized for more roles than it has; short learning runs
and a checkpoint round trip of a qplex run."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import cast

import numpy as np
import pytest
import torch
from resume_checks import assert_resumes_exactly, learner_and_batch
from short_runs import greedy_and_random, train_short
from torch import nn

from rode.config import ConfigError, build_config
from rode.envs.base import EnvSpec
from rode.envs.registry import make_env
from rode.learner import check_env_supports
from rode.qplex import Choices, QPLEXMixer, joint_choices

N, UNIT, C = 3, 2, 4
STATE = N * UNIT + 3  # the agents' blocks, then something else


def _mixer(
    seed: int, n_choices: int = C, stop_gradient: bool = True, weighted_head: bool = False
) -> QPLEXMixer:
    torch.manual_seed(seed)
    mixer = QPLEXMixer(
        N,
        STATE,
        UNIT,
        n_choices,
        embed_dim=8,
        hypernet_dim=16,
        heads=2,
        kernels=3,
        weighted_head=weighted_head,
    )
    mixer.stop_gradient = stop_gradient
    with torch.no_grad():  # larger weights than the default init: sharper attention and lambda
        for p in mixer.parameters():
            p.mul_(3.0)
    return mixer


def _weights(mixer: QPLEXMixer, state: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """w_i of the mix of q in ``state``."""
    return mixer.weights(state, mixer.attention_logits(state, q))


def test_parameter_count_is_the_official_mixers() -> None:
    """baselines.md section 5: n = 8, |A| = 14, S = 216, unit_dim 7 gives 89,957 parameters."""
    mixer = QPLEXMixer(8, 216, 7, 14)
    assert sum(p.numel() for p in mixer.parameters()) == 89_957
    weighted = QPLEXMixer(8, 216, 7, 14, weighted_head=True)  # and 104,105 with weighted_head
    assert sum(p.numel() for p in weighted.parameters()) == 104_105
    nonlinear = QPLEXMixer(8, 216, 7, 14, nonlinear=True)  # each head's key reads Q_i too
    assert sum(p.numel() for p in nonlinear.parameters()) == 89_957 + 4 * 32


@pytest.mark.parametrize(("seed", "weighted_head"), [(0, False), (1, False), (2, True), (3, True)])
def test_greedy_joint_action_is_the_agents_greedy_actions(seed: int, weighted_head: bool) -> None:
    """IGM: over every joint action within the masks, Q_tot peaks at the per-agent argmaxes."""
    mixer = _mixer(seed, weighted_head=weighted_head)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(5):
        state = torch.randn(STATE, generator=gen) * 2
        q = torch.randn(N, C, generator=gen) * 3
        allowed = torch.rand(N, C, generator=gen) < 0.7
        allowed[:, 0] = True
        options = [torch.nonzero(allowed[i]).flatten().tolist() for i in range(N)]
        joint = torch.tensor(list(itertools.product(*options)))  # [J, n]
        qs = q.expand(len(joint), N, C)
        q_taken = qs.gather(-1, joint.unsqueeze(-1)).squeeze(-1)
        choices = joint_choices(qs, joint, allowed.expand_as(qs))
        q_tot = mixer(q_taken, state.expand(len(joint), STATE), choices)
        greedy = q.masked_fill(~allowed, float("-inf")).argmax(-1)
        assert torch.equal(joint[q_tot.argmax()], greedy)
        # the greedy joint action's value is sum_i V'_i, above every other one's
        assert (q_tot < q_tot.max()).sum() == len(joint) - 1


def test_lambda_is_positive_and_q_tot_is_the_dueling_sum() -> None:
    """lambda > 0 and Q_tot = sum_i V'_i + sum_i lambda_i A'_i (the (lambda - 1) form's value)."""
    mixer = _mixer(5)
    gen = torch.Generator().manual_seed(5)
    state, q_all = torch.randn(64, STATE, generator=gen), torch.randn(64, N, C, generator=gen)
    action = torch.randint(0, C, (64, N), generator=gen)
    choices = joint_choices(q_all, action, torch.ones(64, N, C, dtype=torch.bool))
    q = q_all.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    lam = mixer.lambdas(state, choices.one_hot)
    assert (lam > 0).all()
    w, b = _weights(mixer, state, q), mixer.c(state) / N
    assert (w > 0).all()
    v_prime, a_prime = w * choices.q_max + b, w * (q - choices.q_max)
    assert (a_prime <= 0).all()
    expected = v_prime.sum(-1) + (lam * a_prime).sum(-1)
    torch.testing.assert_close(mixer(q, state, choices), expected)


def test_a_hand_computed_case() -> None:
    """Two agents, one head, one kernel, weights set by hand.

    query = ln 3 for every state, key_i = u_i, s = (1, 0): logits (ln 3, 0), so alpha = w =
    (3/4, 1/4); c(s) = 2, so b_i = 1; upsilon = 3, phi = psi = sigmoid(0) = 1/2, so lambda_i
    = 3/4. With Q = (2, -1) and max Q = (3, -1):
    Q' = (2.5, 0.75), A' = (-0.75, 0), Q_tot = 3.25 + (3/4 - 1)(-0.75) = 3.4375.
    """
    mixer = QPLEXMixer(2, 2, 1, 2, embed_dim=1, hypernet_dim=1, heads=1, kernels=1)
    with torch.no_grad():
        for p in mixer.parameters():
            p.zero_()
        hidden, _, out = cast(nn.Sequential, mixer.queries[0])
        cast(nn.Linear, hidden).bias.fill_(1.0)  # hidden = ReLU(1) = 1
        cast(nn.Linear, out).weight.fill_(math.log(3.0))
        mixer.keys.weight.fill_(1.0)
        cast(nn.Linear, mixer.c[2]).bias.fill_(2.0)
        mixer.upsilon.bias.fill_(3.0)
    state = torch.tensor([1.0, 0.0])
    choices = Choices(torch.tensor([3.0, -1.0]), torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
    q = torch.tensor([2.0, -1.0])
    torch.testing.assert_close(_weights(mixer, state, q), torch.tensor([0.75, 0.25]))
    torch.testing.assert_close(mixer.lambdas(state, choices.one_hot), torch.tensor([0.75, 0.75]))
    torch.testing.assert_close(mixer(q, state, choices), torch.tensor(3.4375))
    logits = mixer.attention_logits(state, q)  # the regulariser's sum_h mean_i logit^2
    torch.testing.assert_close(logits.pow(2).mean(-1).sum(), torch.tensor(math.log(3.0) ** 2 / 2))


def test_weighted_heads_scale_each_heads_attention_by_its_weight() -> None:
    """w_i = sum_h |g_h(s)| alpha_{h,i} + 1e-10: with g(s) = (-2, 0.5) the first head counts
    twice and the second half, so w = 2 alpha_1 + 0.5 alpha_2, and the weights stay positive."""
    mixer = _mixer(13, weighted_head=True)
    head_weights = cast(nn.Sequential, mixer.head_weights)
    with torch.no_grad():
        cast(nn.Linear, head_weights[2]).weight.zero_()
        cast(nn.Linear, head_weights[2]).bias.copy_(torch.tensor([-2.0, 0.5]))
    gen = torch.Generator().manual_seed(13)
    state, q = torch.randn(16, STATE, generator=gen), torch.randn(16, N, generator=gen)
    alpha = torch.softmax(mixer.attention_logits(state, q) / math.sqrt(mixer.embed_dim), dim=-1)
    expected = 2.0 * alpha[..., 0, :] + 0.5 * alpha[..., 1, :] + 1e-10
    torch.testing.assert_close(_weights(mixer, state, q), expected)
    torch.testing.assert_close(_weights(_mixer(13), state, q).sum(-1), torch.full((16,), 2.0))


def test_nonlinear_keys_read_each_agents_chosen_value() -> None:
    """nonlinear: key_h([u_i, Q_i]). With the keys' Q_i column at zero the mixer is the linear
    one; set, each logit moves by (query_h . k_h) Q_i, and Q_tot's gradient in Q_i is no longer
    w_i alone, since the weights depend on the values."""
    linear = _mixer(17)
    nonlinear = QPLEXMixer(
        N, STATE, UNIT, C, embed_dim=8, hypernet_dim=16, heads=2, kernels=3, nonlinear=True
    )
    state_dict = linear.state_dict()
    q_column = torch.zeros(len(state_dict["keys.weight"]), 1)
    state_dict["keys.weight"] = torch.cat([state_dict["keys.weight"], q_column], 1)
    nonlinear.load_state_dict(state_dict)
    gen = torch.Generator().manual_seed(17)
    state, q_all = torch.randn(32, STATE, generator=gen), torch.randn(32, N, C, generator=gen)
    action = torch.randint(0, C, (32, N), generator=gen)
    choices = joint_choices(q_all, action, torch.ones(32, N, C, dtype=torch.bool))
    q = q_all.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(nonlinear(q, state, choices), linear(q, state, choices))

    with torch.no_grad():
        nonlinear.keys.weight[:, -1] = torch.randn(2 * 8, generator=gen)
        k_q = nonlinear.keys.weight[:, -1].view(2, 8)  # [heads, embed]
        queries = torch.stack([query(state) for query in nonlinear.queries], dim=-2)
        moved = (queries * k_q).sum(-1).unsqueeze(-1) * q.unsqueeze(-2)  # [B, heads, n]
    expected = linear.attention_logits(state, q) + moved
    torch.testing.assert_close(nonlinear.attention_logits(state, q), expected)
    q = q.requires_grad_(True)
    (grad_q,) = torch.autograd.grad(nonlinear(q, state, choices).sum(), q)
    assert not torch.allclose(grad_q, _weights(nonlinear, state, q).detach())


@pytest.mark.parametrize("stop_gradient", [True, False])
def test_gradients_stop_where_the_official_code_stops_them(stop_gradient: bool) -> None:
    """With sg(A'): dQ_tot/dQ_i = w_i, and the attention and c learn as from sum_i Q'_i alone;
    without it, dQ_tot/dQ_i = lambda_i w_i. The max Q_i never takes a gradient."""
    mixer = _mixer(7, stop_gradient=stop_gradient)
    gen = torch.Generator().manual_seed(7)
    state = torch.randn(32, STATE, generator=gen)
    q_all = torch.randn(32, N, C, generator=gen).requires_grad_(True)
    action = torch.randint(0, C, (32, N), generator=gen)
    choices = joint_choices(q_all, action, torch.ones(32, N, C, dtype=torch.bool))
    assert not choices.q_max.requires_grad
    q = q_all.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    (grad_q,) = torch.autograd.grad(mixer(q, state, choices).sum(), q, retain_graph=True)
    with torch.no_grad():
        w, lam = _weights(mixer, state, q), mixer.lambdas(state, choices.one_hot)
    torch.testing.assert_close(grad_q, w if stop_gradient else lam * w)

    transform = [*mixer.queries.parameters(), *mixer.keys.parameters(), *mixer.c.parameters()]
    lambda_net = [*mixer.upsilon.parameters(), *mixer.phi.parameters(), *mixer.psi.parameters()]
    grads = torch.autograd.grad(mixer(q.detach(), state, choices).sum(), transform + lambda_net)
    q_prime_sum = (_weights(mixer, state, q) * q.detach() + mixer.c(state) / N).sum()
    through_q_prime = torch.autograd.grad(q_prime_sum, transform)
    same = [torch.allclose(g, ref) for g, ref in zip(grads, through_q_prime, strict=False)]
    assert all(same) if stop_gradient else not all(same)  # sg: the advantage misses them
    assert all(g.abs().sum() > 0 for g in grads[len(transform) :])  # lambda learns either way


def test_role_mixer_with_fewer_roles_than_its_maximum_is_exact() -> None:
    """A mixer sized for 5 role heads of which 3 have a role (0, 2, 3, as after a fit that
    masked heads 1 and 4) gives the values of a mixer built for exactly those 3 roles."""
    k_max, valid = 5, [0, 2, 3]
    big = _mixer(11, n_choices=k_max).double()
    small = QPLEXMixer(N, STATE, UNIT, len(valid), embed_dim=8, hypernet_dim=16, heads=2, kernels=3)
    small = small.double()
    state_dict = big.state_dict()
    columns = list(range(STATE)) + [STATE + i * k_max + j for i in range(N) for j in valid]
    state_dict["psi.weight"] = state_dict["psi.weight"][:, columns]
    small.load_state_dict(state_dict)

    gen = torch.Generator().manual_seed(11)
    b = 128
    state = torch.randn(b, STATE, generator=gen, dtype=torch.float64)
    q_valid = torch.randn(b, N, len(valid), generator=gen, dtype=torch.float64)
    # role_values' output: -inf for heads without a role
    q_big = torch.full((b, N, k_max), float("-inf"), dtype=torch.float64)
    q_big[..., valid] = q_valid
    allowed_small = torch.rand(b, N, len(valid), generator=gen) < 0.8
    allowed_small[..., 0] = True
    allowed_big = torch.zeros(b, N, k_max, dtype=torch.bool)
    allowed_big[..., valid] = allowed_small
    pick = torch.multinomial(allowed_small.flatten(0, 1).double(), 1, generator=gen)
    roles_small = pick.view(b, N)
    roles_big = torch.tensor(valid)[roles_small]
    dead = torch.rand(b, N, generator=gen) < 0.2

    def mixed(
        mixer: QPLEXMixer, q: torch.Tensor, roles: torch.Tensor, allowed: torch.Tensor
    ) -> torch.Tensor:
        q_taken = q.gather(-1, roles.unsqueeze(-1)).squeeze(-1).masked_fill(dead, 0.0)
        return mixer(q_taken, state, joint_choices(q, roles, allowed, drop=dead))

    out_big = mixed(big, q_big, roles_big, allowed_big)
    out_small = mixed(small, q_valid, roles_small, allowed_small)
    torch.testing.assert_close(out_big, out_small, rtol=0, atol=1e-12)


def test_an_env_without_agent_blocks_is_a_one_line_error() -> None:
    config = build_config("toy/rendezvous", {}, sets={"algo": "qplex"})
    spec = EnvSpec("pz", n_agents=2, obs_dim=3, state_dim=5, n_actions=4, episode_limit=10)
    with pytest.raises(ConfigError, match="agent_state_dim"):
        check_env_supports(config, spec)
    with pytest.raises(ConfigError, match="mixer=qplex"):
        build_config("toy/rendezvous", {}, sets={"algo": "qmix", "mixer": "qplex"})


def test_skirmish_state_gives_each_agent_its_ally_block() -> None:
    """3s5z's state opens with 8 ally blocks of hp, cooldown, x, y, shield, 2 type bits."""
    env = make_env("3s5z", 1, 0)
    assert env.spec.agent_state_dim == 7
    first = env.reset().state[0, :7]
    assert 0 < first[0] <= 1 and first[-2:].sum() == 1  # hp fraction; one unit type


# -- learning ----------------------------------------------------------------------------------


_train = train_short


def test_qplex_learns_the_toy_task_above_random(tmp_path: Path) -> None:
    trainer = _train("toy/rendezvous", tmp_path, algo="qplex", steps=4_000, eval_episodes=32)
    learned, rand = greedy_and_random(trainer, "qplex toy")
    assert learned >= 1.5 * rand, (learned, rand)


def test_rode_with_qplex_mixers_trains_through_a_role_fit(tmp_path: Path) -> None:
    """Both mixers QPLEX, the role-level one sized for n_roles heads before the fit; the run
    goes on past the fit (at 2,000 steps) with the fitted roles, losses finite."""
    trainer = _train("toy/rendezvous", tmp_path, mixer="qplex", steps=2_500, eval_episodes=8)
    assert trainer.learner.role_space_version == 1  # roles were fitted and then used
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    last = rows[-1]
    for key in ("td_loss", "role_td_loss", "attention_reg", "role_attention_reg"):
        assert np.isfinite(last[key]), key


def test_qplex_learns_3m_above_random(tmp_path: Path) -> None:
    sets = {"epsilon_anneal_steps": 2_000, "target_update_interval": 50, "eval_episodes": 16}
    trainer = _train("3m", tmp_path, algo="qplex", steps=3_000, eval_interval=3_000, **sets)
    learned, rand = greedy_and_random(trainer, "qplex 3m")
    assert learned >= 2.0 * rand, (learned, rand)


# -- checkpoints -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "sets",
    [
        {"algo": "qplex"},
        {"mixer": "qplex"},
        {"algo": "qplex", "qplex_weighted_head": "true"},
        {"mixer": "qplex", "qplex_nonlinear": "true"},
    ],
)
def test_a_qplex_checkpoint_resumes_exactly(sets: dict[str, str], tmp_path: Path) -> None:
    """The mixers' parameters are in the networks' state dict: a restored learner gives the
    same losses and, after one more update on both, the same weights."""
    learner, batch = learner_and_batch(sets)
    learner.update(batch, 0)
    if learner.config.uses_roles:
        assert learner.maybe_fit_roles(learner.config.clustering_start_steps)
    learner.update(batch, 0)
    keys = learner.networks.state_dict()
    assert any(k.startswith("mixer.psi") for k in keys)
    assert any(k.startswith("mixer.head_weights") for k in keys) == ("qplex_weighted_head" in sets)
    assert_resumes_exactly(learner, batch, 0, tmp_path / "ckpt")
