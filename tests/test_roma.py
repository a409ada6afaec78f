"""ROMA (rode/roma.py): the official sizes, both regularisers on hand-computed cases, the weight
schedule, where each loss's gradient goes, a reproducible role sample, the official runner's
lockstep envs and update rate, short learning runs on the toy task and 3m, and a checkpoint
round trip."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from resume_checks import assert_resumes_exactly, learner_and_batch
from short_runs import greedy_and_random, train_short
from short_runs import metrics as _metrics

from rode.actor import Actor, TeamPolicy, run_episodes
from rode.config import Config, build_config, map_preset
from rode.envs.base import EnvSpec
from rode.envs.registry import make_env
from rode.episode_buffer import collate
from rode.local_trainer import LocalTrainer
from rode.networks import RodeNetworks, one_hot_last_actions
from rode.packing import unroll
from rode.roma import (
    RoleSample,
    RomaSteps,
    StepBatchNorm,
    dissimilarities,
    identifiability_loss,
    regularisers,
    role_likelihoods,
    specialisation_loss,
    specialisation_weight,
)

H_NORMAL = 0.5 * (math.log(2 * math.pi) + 1)  # the entropy of N(0, 1): 1.4189...


def _config(**sets: object) -> Config:
    return build_config("toy/rendezvous", {}, sets={"algo": "roma", **sets})


def test_parameter_counts_are_the_official_ones() -> None:
    """baselines.md section 5: n = 8, |A| = 14, obs 128, state 216."""
    spec = EnvSpec("x", n_agents=8, obs_dim=128, state_dim=216, n_actions=14, episode_limit=10)
    nets = RodeNetworks(spec, _config())
    assert nets.roma is not None
    count = {name: sum(p.numel() for p in m.parameters()) for name, m in nets.named_children()}
    assert count == {"policy_encoder": 34_624, "roma": 21_851, "mixer": 76_417}
    assert count["policy_encoder"] + count["roma"] == 56_475  # the ROMA agent
    parts = {name: sum(p.numel() for p in m.parameters()) for name, m in nets.roma.named_children()}
    assert parts == {
        "encoder": 2_550,
        "inference": 3_574,
        "decoder": 96,
        "w": 15_232,
        "c": 238,
        "dissimilarity": 161,
    }
    paper = RodeNetworks(spec, _config(roma_role_from_obs=True)).roma
    assert paper is not None
    first = next(m for m in paper.encoder.modules() if isinstance(m, torch.nn.Linear))
    assert first.in_features == 128  # o_t, not x_t


def test_the_utility_is_h_times_the_hypernetworks_layer() -> None:
    """Q_i = h_t W(e) + c(e), with W(e) the hypernetwork's output as an [H x A] layer: the
    contraction that never builds W gives the values and gradients of building it."""
    spec = EnvSpec("x", n_agents=3, obs_dim=6, state_dim=9, n_actions=5, episode_limit=10)
    nets = RodeNetworks(spec, _config()).double()  # float64: the two orders agree to 1e-7
    roma = nets.roma
    assert roma is not None
    gen = torch.Generator().manual_seed(0)
    shape = (4, 7, 3, roma.gru_dim + 16)
    features = torch.randn(shape, generator=gen, dtype=torch.float64, requires_grad=True)
    h, e = features.split([roma.gru_dim, 16], dim=-1)
    w = roma.w(e).unflatten(-1, (roma.gru_dim, 5))  # W(e) [..., H, A]
    built = (h.unsqueeze(-2) @ w).squeeze(-2) + roma.c(e)
    torch.testing.assert_close(roma.utility(features), built)
    inputs = [features, *roma.w.parameters()]
    ours = torch.autograd.grad(roma.utility(features).pow(2).sum(), inputs)
    theirs = torch.autograd.grad(built.pow(2).sum(), inputs)
    for a, b in zip(ours, theirs, strict=True):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("shape", [(5, 4, 3, 6), (5, 4, 3, 3, 6)])
def test_step_batch_norm_is_the_textbook_one_per_step(shape: tuple[int, ...]) -> None:
    """Each step's (and pair shift's) features normalised over the episodes and agents: the
    one-pass statistics and fused affine give the values and gradients of
    (x - mean) / sqrt(var + eps) * weight + bias, with the biased variance."""
    gen = torch.Generator().manual_seed(0)
    norm = StepBatchNorm(shape[-1]).double()
    with torch.no_grad():
        norm.weight.uniform_(0.5, 2.0, generator=gen)
        norm.bias.uniform_(-1.0, 1.0, generator=gen)
    x = (torch.randn(shape, generator=gen, dtype=torch.float64) * 3 + 1).requires_grad_()
    dims = (0, x.dim() - 2)
    mean = x.mean(dims, keepdim=True)
    var = (x - mean).pow(2).mean(dims, keepdim=True)
    textbook = (x - mean) / (var + norm.eps).sqrt() * norm.weight + norm.bias
    ours = norm(x)
    torch.testing.assert_close(ours, textbook)
    # Per step the normalised features have mean bias and std weight (up to eps).
    moved = (ours - norm.bias) / norm.weight
    torch.testing.assert_close(moved.mean(dims), torch.zeros_like(moved.mean(dims)))
    g = torch.randn(shape, generator=gen, dtype=torch.float64)
    inputs = [x, norm.weight, norm.bias]
    for a, b in zip(
        torch.autograd.grad(ours, inputs, g), torch.autograd.grad(textbook, inputs, g), strict=True
    ):
        torch.testing.assert_close(a, b)


def test_identifiability_loss_by_hand() -> None:
    """One episode, one step, two agents, L = 1: roles N(0, 1); q_xi N(1, 1) and N(0, 2).
    KL = (0 + (1 + 1) / 1 - 1) / 2 = 0.5 and (ln 2 + 1/2 - 1) / 2 = 0.0966; H = 1.4189 each.
    w_H = 0.5, w_KL = 0.2: sum = 1.4189 + 0.2 * 0.5966 = 1.5383, / (B n) = 0.7691, and the
    softplus gives ln(1 + e^0.7691) = 1.1499. With w_KL = 1 the sum (2.0155) is clamped at 1."""
    zeros, ones = torch.zeros(1, 1, 2, 1), torch.ones(1, 1, 2, 1)
    roles = RoleSample(zeros, ones, zeros)
    mu_q, var_q = (
        torch.tensor([1.0, 0.0]).view(1, 1, 2, 1),
        torch.tensor([1.0, 2.0]).view(1, 1, 2, 1),
    )
    kl = 0.5 + 0.5 * (math.log(2) - 0.5)
    raw = (2 * 0.5 * H_NORMAL + 0.2 * kl) / 2
    assert raw == pytest.approx(0.76913, abs=1e-5)
    got = identifiability_loss(roles, mu_q, var_q, h_weight=0.5, kl_weight=0.2)
    torch.testing.assert_close(got, torch.tensor([math.log1p(math.exp(raw))]))
    assert got.item() == pytest.approx(1.1499, abs=1e-4)
    plain = identifiability_loss(roles, mu_q, var_q, 0.5, 0.2, softplus=False)
    torch.testing.assert_close(plain, torch.tensor([raw]))
    clamped = identifiability_loss(roles, mu_q, var_q, h_weight=0.5, kl_weight=1.0)
    torch.testing.assert_close(clamped, torch.tensor([math.log1p(math.exp(1.0 / 2))]))


def test_specialisation_loss_by_hand() -> None:
    """Two agents, L = 1, both N(0, 1), roles rho = (0, 8). Pairs in order (k, i), j = i - k:
    (1, 0) j=1, (1, 1) j=0, (2, 0) j=0, (2, 1) j=1.
    log N(0) + 13.9 = 12.9811; log N(8) + 13.9 = -19.02, floored at -13.9; so
    m = (-13.9, 12.98, 12.98, -13.9) and m^ = (0, 1, 1, 0). With d_phi(a, b) = a - b,
    d = |rho_i - rho_j| = (8, 8, 0, 0). Given d = (0.2, 0.6, 1.0, 0.4) instead: d^ = (0, 0.5,
    1, 0.25), sum |d^| = 1.75, sum min(m^ + d^, 1) = 0 + 1 + 1 + 0.25 = 2.25, and
    L_D = w (1.75 - 1 * 2.25) / (1 * 2) / 2 = -0.125 w."""
    mu, var = torch.zeros(1, 1, 2, 1), torch.ones(1, 1, 2, 1)
    rho = torch.tensor([0.0, 8.0]).view(1, 1, 2, 1)
    m = role_likelihoods(RoleSample(mu, var, rho))
    log_n0 = -0.5 * math.log(2 * math.pi)
    assert log_n0 + 13.9 == pytest.approx(12.9811, abs=1e-4)
    expected_m = torch.tensor([[-13.9, log_n0 + 13.9], [log_n0 + 13.9, -13.9]]).view(1, 1, 2, 2)
    torch.testing.assert_close(m, expected_m)
    d = dissimilarities(lambda pair: pair[..., :1] - pair[..., 1:], rho)
    torch.testing.assert_close(d, torch.tensor([[8.0, 8.0], [0.0, 0.0]]).view(1, 1, 2, 2))
    d_given = torch.tensor([[0.2, 0.6], [1.0, 0.4]]).view(1, 1, 2, 2)
    loss = specialisation_loss(m, d_given, weight=2.0, soft_weight=1.0)
    torch.testing.assert_close(loss, torch.tensor([-0.25]))
    no_soft = specialisation_loss(m, d_given, weight=2.0, soft_weight=0.0)  # 2 * 1.75 / 4
    torch.testing.assert_close(no_soft, torch.tensor([0.875]))


def test_the_weight_schedule() -> None:
    """Official: w_D from the first step on; roma_dis_time delays it; the sigmoid ramp is
    half-way at 10M steps."""
    assert specialisation_weight(_config(), 1) == 0.001
    assert specialisation_weight(_config(roma_dis_time=100), 100) == 0.0
    assert specialisation_weight(_config(roma_dis_time=100), 101) == 0.001
    ramp = _config(roma_dis_sigmoid=True)
    assert specialisation_weight(ramp, 10_000_000) == pytest.approx(0.0005)
    assert specialisation_weight(ramp, 0) == pytest.approx(0.001 / (1 + math.exp(5)))


def _batch_and_networks(**sets: object) -> tuple[RodeNetworks, torch.Tensor, RomaSteps]:
    env = make_env("toy/rendezvous", 4, seed=0)
    torch.manual_seed(0)
    nets = RodeNetworks(env.spec, _config(**sets))
    b = collate(run_episodes(Actor(env, nets, 5, seed=0), 4, epsilon=1.0))
    x = nets.batch_inputs(b)
    assert nets.roma is not None
    h = unroll(nets.policy_encoder, x)
    return nets, x, RomaSteps(h, nets.roma.roles(x))


def test_each_regulariser_reaches_what_the_official_code_trains() -> None:
    """L_CE trains the role encoder and q_xi but not the GRU (h is detached); L_D trains the
    role encoder and d_phi; neither touches the decoder to the last layer."""
    nets, x, steps = _batch_and_networks()
    assert nets.roma is not None
    losses = regularisers(nets.roma, x, steps, _config(), env_steps=1)
    roma = nets.roma
    groups = {
        "encoder": roma.encoder,
        "inference": roma.inference,
        "dissimilarity": roma.dissimilarity,
        "decoder": roma.decoder,
        "gru": nets.policy_encoder,
    }
    reaches = {}
    for key in ("roma_ce_loss", "roma_dis_loss"):
        params = {name: list(m.parameters()) for name, m in groups.items()}
        flat = [p for ps in params.values() for p in ps]
        grads = torch.autograd.grad(losses[key], flat, retain_graph=True, allow_unused=True)
        it = iter(grads)
        reaches[key] = {
            name
            for name, ps in params.items()
            if any(g is not None and g.abs().sum() > 0 for g in [next(it) for _ in ps])
        }
    assert reaches["roma_ce_loss"] == {"encoder", "inference"}
    assert reaches["roma_dis_loss"] == {"encoder", "dissimilarity"}


def test_the_role_sample_is_reproducible_under_a_seed() -> None:
    """The same seed draws the same roles and actions, step after step; another seed does not."""
    env = make_env("toy/rendezvous", 4, seed=0)
    nets = RodeNetworks(env.spec, _config())
    assert nets.roma is not None
    x = torch.randn(4, env.spec.n_agents, nets.input_dim)
    draw = [nets.roma.roles(x, torch.Generator().manual_seed(s)).rho for s in (3, 3, 4)]
    assert torch.equal(draw[0], draw[1]) and not torch.equal(draw[0], draw[2])

    def greedy_actions(seed: int) -> np.ndarray:
        policy = TeamPolicy(nets, 4, 5, torch.Generator().manual_seed(seed))
        batch = make_env("toy/rendezvous", 4, seed=0).reset()
        return np.stack([policy.act(batch.obs, batch.avail, 0.0) for _ in range(6)])

    assert np.array_equal(greedy_actions(7), greedy_actions(7))
    # greedy at test, yet a new role every step: another seed acts otherwise
    assert not np.array_equal(greedy_actions(7), greedy_actions(8))


# -- the official runner -----------------------------------------------------------------------


def test_roma_runs_with_its_official_runner_and_readme_weights() -> None:
    """8 envs in lockstep, one update per 8 episodes, the target every 25 updates (200
    episodes); off MMM2 the README's entropy weight and variance floor. A --set keeps its own;
    QPLEX's official runner has two updates per episode, QMIX's one."""
    corridor = build_config("corridor", map_preset("corridor"), sets={"algo": "roma"})
    assert (corridor.lockstep_envs, corridor.num_envs) == (True, 8)
    assert (corridor.samples_per_insert, corridor.target_update_interval) == (4.0, 25)
    assert (corridor.roma_h_loss_weight, corridor.roma_var_floor) == (0.05, 1e-4)
    mmm2 = build_config("MMM2", map_preset("MMM2"), sets={"algo": "roma"})
    assert (mmm2.roma_h_loss_weight, mmm2.roma_var_floor) == (0.0001, 0.002)
    assert mmm2.samples_per_insert == 4.0
    mine = build_config("3m", {}, sets={"algo": "roma", "samples_per_insert": "32"})
    assert (mine.samples_per_insert, mine.target_update_interval) == (32.0, 25)
    qplex = build_config("corridor", map_preset("corridor"), sets={"algo": "qplex"})
    assert (qplex.samples_per_insert, qplex.target_update_interval) == (64.0, 200)
    qmix = build_config("corridor", map_preset("corridor"), sets={"algo": "qmix"})
    assert (qmix.lockstep_envs, qmix.samples_per_insert, qmix.target_update_interval) == (
        False,
        32.0,
        200,
    )


def test_padded_steps_have_no_last_action() -> None:
    """ROMA's batch norms read the padding: its last action is zero after the padding's first
    step (which holds the episode's last action), as in the official batches."""
    actions = torch.tensor([[[2], [1], [0], [0]], [[1], [2], [1], [2]]])  # [B=2, T=4, n=1]
    filled = torch.tensor([[1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0]])
    one_hot = one_hot_last_actions(actions, 3, filled)  # [2, 5, 1, 3]
    assert one_hot[0, :, 0].argmax(-1)[1:3].tolist() == [2, 1]  # steps 1, 2: actions 0, 1
    assert one_hot[0, 3:].sum() == 0 and one_hot[:, 0].sum() == 0
    assert one_hot[1, 1:, 0].argmax(-1).tolist() == [1, 2, 1, 2]


def test_lockstep_envs_begin_together_and_wait_on_zero_inputs() -> None:
    """Every env's k-th episode starts on the same step, the one after the longest (k-1)-th
    ended; a waiting env acts on a zero observation and, after its first waiting step, a zero
    last action (what the official runner feeds a finished env); only recorded steps count."""
    config = _config()
    env = make_env("3m", 4, seed=0)
    nets = RodeNetworks(env.spec, config)
    inputs: list[tuple[torch.Tensor, torch.Tensor]] = []
    build = nets.inputs

    def spy(obs: torch.Tensor, last_action: torch.Tensor) -> torch.Tensor:
        inputs.append((obs.clone(), last_action.clone()))
        return build(obs, last_action)

    nets.inputs = spy  # type: ignore[method-assign]
    actor = Actor(env, nets, config.role_interval, seed=0, lockstep=True)
    rounds: list[list[tuple[int, int]]] = []  # per round: (slot, length)
    step = start = 0
    while len(rounds) < 3 or len(rounds[-1]) < 4:
        done = actor.step(1.0)
        step += 1
        if done:
            rounds.append(rounds.pop() if rounds and len(rounds[-1]) < 4 else [])
            rounds[-1].extend((ep.slot, ep.length) for ep in done)
            if len(rounds[-1]) == 4:
                lengths = dict(rounds[-1])
                assert step - start == max(lengths.values())  # the round ends with its longest
                for slot, length in lengths.items():
                    for s in range(start + length, step):
                        obs, last = inputs[s]
                        assert not obs[slot].any(), (slot, s)
                        assert last[slot].sum() == (env.spec.n_agents if s == start + length else 0)
                    assert obs.shape[0] == 4
                start = step
    assert len({slot for r in rounds for slot, _ in r}) == 4
    assert actor.env_steps == sum(length for r in rounds for _, length in r) < 4 * step
    free = Actor(make_env("3m", 4, seed=0), RodeNetworks(env.spec, config), 5, seed=0)
    for _ in range(30):
        free.step(1.0)
    assert free.env_steps == 4 * 30


# -- learning ----------------------------------------------------------------------------------


def _train(name: str, tmp_path: Path, **sets: object) -> LocalTrainer:
    """A short run with an update every episode: at the official one per 8 these few thousand
    steps would hold a few dozen updates."""
    return train_short(name, tmp_path, algo="roma", samples_per_insert=32, **sets)


def test_roma_learns_the_toy_task_above_random(tmp_path: Path) -> None:
    sets = {"epsilon_anneal_steps": 1_500, "eval_episodes": 32}  # the preset's 4,000: too slow
    trainer = _train("toy/rendezvous", tmp_path, steps=3_000, **sets)
    learned, rand = greedy_and_random(trainer, "roma toy")
    last = _metrics(tmp_path)[-1]
    assert np.isfinite(last["roma_ce_loss"]) and np.isfinite(last["roma_dis_loss"])
    assert last["roma_dis_loss"] != 0  # on from the start, as in the official config
    assert learned >= 1.5 * rand, (learned, rand)


def test_roma_learns_3m_above_random(tmp_path: Path) -> None:
    sets = {"epsilon_anneal_steps": 1_500, "target_update_interval": 50, "eval_episodes": 16}
    trainer = _train("3m", tmp_path, steps=2_000, eval_interval=2_000, **sets)
    learned, rand = greedy_and_random(trainer, "roma 3m")
    assert learned >= 2.0 * rand, (learned, rand)


# -- checkpoints -------------------------------------------------------------------------------


def test_a_roma_checkpoint_resumes_exactly(tmp_path: Path) -> None:
    """ROMA's networks are in the state dict: a restored learner, told the same env-step clock
    (which w_D's schedule reads) and with the same global RNG state for the role noise, gives
    the same losses and the same weights after one more update."""
    learner, batch = learner_and_batch({"algo": "roma", "roma_dis_sigmoid": True})
    learner.update(batch, 0)
    learner.update(batch, 123_456)
    assert any(k.startswith("roma.w.") for k in learner.networks.state_dict())
    assert_resumes_exactly(learner, batch, 123_456, tmp_path / "ckpt")
