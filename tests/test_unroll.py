"""The learner's whole-sequence unroll equals what the actor computes step by step."""

from __future__ import annotations

import itertools
from itertools import pairwise

import numpy as np
import pytest
import torch

from rode.actor import Actor
from rode.config import Config, ConfigError, map_preset
from rode.envs.registry import make_env
from rode.episode_buffer import collate
from rode.learner import Learner
from rode.networks import RodeNetworks
from rode.packing import (
    Packing,
    PaddedUnroll,
    SequenceEncoder,
    length_groups,
    pack,
    unroll,
    unroll_packed,
)
from rode.trajectory_encoder import FeedForwardEncoder, TrajectoryEncoder


def test_encoder_unroll_equals_step_loop() -> None:
    torch.manual_seed(0)
    enc = TrajectoryEncoder(7, 16)
    x = torch.randn(12, 5, 7)  # time-major, as nn.GRU reads it
    h = torch.zeros(5, 16)
    steps = []
    for t in range(x.shape[0]):
        h = enc.step(x[t], h)
        steps.append(h)
    diff = (enc.unroll(x) - torch.stack(steps)).abs().max().item()
    assert diff < 1e-5


def test_learner_unroll_equals_step_loop_with_agents() -> None:
    torch.manual_seed(1)
    enc = TrajectoryEncoder(6, 8)
    b, t, n = 3, 9, 4
    x = torch.randn(b, t, n, 6)
    h = torch.zeros(b * n, 8)
    steps = []
    for i in range(t):
        h = enc.step(x[:, i].reshape(b * n, -1), h)
        steps.append(h.view(b, n, -1))
    out = unroll(enc, x)
    assert out.shape == (b, t, n, 8)
    assert (out - torch.stack(steps, 1)).abs().max().item() < 1e-5
    ff = FeedForwardEncoder(6, 8)
    assert torch.allclose(unroll(ff, x)[:, 4], ff.step(x[:, 4], torch.zeros(1)), atol=1e-6)


@pytest.mark.parametrize("algo", ["rode", "qmix"])
def test_actor_q_values_equal_learner_q_values(algo: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Record the Q-values the actor acts on and recompute them the learner's way."""
    torch.manual_seed(2)
    name = "toy/rendezvous"
    config = Config(**map_preset(name), algo=algo, map=name).validate()
    env = make_env(name, 3, seed=0)
    learner = Learner(env.spec, config)
    net = learner.networks
    if algo == "rode":
        learner.set_role_action_spaces([[0, 3, 6], [1, 4, 7], [2, 5, 8]])
    acted: list[torch.Tensor] = []
    role_q: list[torch.Tensor] = []
    action_values, role_values = net.action_values, net.role_values
    monkeypatch.setattr(
        net, "action_values", lambda h, r: acted.append(action_values(h, r)) or acted[-1]
    )
    if algo == "rode":
        monkeypatch.setattr(
            net, "role_values", lambda h: role_q.append(role_values(h)) or role_q[-1]
        )
    actor = Actor(env, net, config.role_interval, seed=0)
    episodes = []
    while not episodes:
        episodes = actor.step(epsilon=0.5)
    monkeypatch.undo()
    assert len(episodes) == 3  # fixed-length episodes all end together
    episodes.sort(key=lambda e: e.slot)
    b = collate(episodes)
    x = net.batch_inputs(b)
    with torch.no_grad():
        q = net.action_values(unroll(net.policy_encoder, x), b.roles)[:, : b.max_t]
    stepped = torch.stack(acted, 1)  # [B, T, n, A]
    assert stepped.shape == q.shape
    assert (q - stepped).abs().max().item() < 1e-5
    # the actions taken by a greedy step are argmaxes of these values
    assert np.isfinite(q.numpy()).all()
    if algo == "rode":
        with torch.no_grad():
            rq = net.role_values(unroll(net.role_encoder, x))
        boundaries = list(range(0, b.max_t, config.role_interval))
        assert len(role_q) == len(boundaries)
        for k, t in enumerate(boundaries):
            assert (rq[:, t] - role_q[k]).abs().max().item() < 1e-5


def _padded_steps(groups: list[tuple[torch.Tensor, int]]) -> int:
    return sum(len(idx) * steps for idx, steps in groups)


def _cost(groups: list[tuple[torch.Tensor, int]], overhead: float) -> float:
    return sum((len(idx) + overhead) * steps for idx, steps in groups)


@pytest.mark.parametrize("max_groups", [1, 2, 4])
@pytest.mark.parametrize("overhead", [0.0, 3.0, 12.0])
def test_length_groups_cover_the_batch_at_the_least_cost(max_groups: int, overhead: float) -> None:
    rng = np.random.default_rng(max_groups)
    for _ in range(20):
        steps = torch.as_tensor(rng.choice([5, 9, 30, 31, 401], size=12))
        groups = length_groups(steps, max_groups, overhead)
        members = torch.cat([idx for idx, _ in groups]).sort().values
        assert members.tolist() == list(range(12))
        assert len(groups) <= max_groups
        for idx, longest in groups:
            assert int(steps[idx].max()) == longest
        # brute force: every way to cut the distinct sorted lengths into at most max_groups runs
        u = sorted(set(steps.tolist()))
        best = min(
            sum(
                (int((steps <= hi).sum() - (steps <= lo).sum()) + overhead) * hi
                for lo, hi in pairwise((0, *cut))
            )
            for k in range(1, max_groups + 1)
            for cut in ((*c, u[-1]) for c in itertools.combinations(u[:-1], k - 1))
        )
        assert _cost(groups, overhead) == best


def test_a_step_overhead_keeps_similar_lengths_in_one_group() -> None:
    """3m-like lengths unroll in one group of 25 steps, not four; one long episode among short
    ones still gets its own (corridor)."""
    short = torch.tensor([13, 15, 17, 19, 19, 21, 23, 25] * 4)
    assert [s for _, s in length_groups(short, 4, overhead=12.0)] == [25]
    assert len(length_groups(short, 4)) == 4
    mixed = torch.tensor([28, 30, 32, 34, 35, 39, 46, 401] * 4)
    assert max(s for _, s in length_groups(mixed, 4, overhead=6.0)) == 401
    assert len(length_groups(mixed, 4, overhead=6.0)) > 1


def test_packed_unroll_equals_one_unroll_where_episodes_have_steps() -> None:
    torch.manual_seed(3)
    enc = TrajectoryEncoder(6, 8)
    steps = torch.tensor([3, 12, 4, 12, 5])
    x = torch.randn(5, 12, 2, 6)
    whole = unroll(enc, x)
    p = pack(steps, 12, 2)
    assert sorted(longest for _, longest in p.groups) == [5, 12]
    assert [len(flat) for flat, longest in sorted(p.groups, key=lambda g: g[1])] == [15, 24]
    packed = unroll_packed(enc, x, p)
    assert packed.shape == (int(steps.sum()), 2, 8)
    for e, n in enumerate(steps.tolist()):  # episode e's steps are rows offsets[e] + s
        rows = packed[p.offsets[e] : p.offsets[e] + n]
        assert (rows - whole[e, :n]).abs().max().item() < 1e-6
    # The indexing is exact, so it is checked on the packed rows themselves: the unrolls above
    # run in other batch shapes than ``whole`` and may differ from it in the last bits.
    # The transitions (t, t + 1) of every episode, in batch order:
    assert p.rows.sum().item() == int((steps - 1).sum())
    starts = list(zip(p.offsets.tolist(), steps.tolist(), strict=True))
    assert torch.equal(packed[p.now], torch.cat([packed[o : o + n - 1] for o, n in starts]))
    assert torch.equal(packed[p.now + 1], torch.cat([packed[o + 1 : o + n] for o, n in starts]))
    # steps past an episode's last read its last step
    at = p.at(packed, torch.tensor([[0, 2, 11]] * 5))
    assert torch.equal(at[0, 2], packed[p.offsets[0] + 2])
    assert torch.equal(at[4, 2], packed[p.offsets[4] + 4])


def test_learner_update_is_the_same_with_and_without_padding() -> None:
    """Skipping the padding leaves the losses and the weights after a step as they were."""
    from services.bench.learner import synthetic_batch

    name = "toy/rendezvous"
    config = Config(**map_preset(name), map=name).validate()
    spec = make_env(name, 1, seed=0).spec
    torch.manual_seed(4)
    grouped, padded = Learner(spec, config), Learner(spec, config, unroll=PaddedUnroll())
    padded.networks.load_state_dict(grouped.networks.state_dict())
    padded.target.load_state_dict(grouped.target.state_dict())
    for learner in (grouped, padded):
        learner.apply_role_fit([[0, 3, 6], [1, 4, 7], [2, 5, 8]], env_steps=0)
    b = synthetic_batch(spec, config, batch=6, t=20, seed=0, lengths=[3, 20, 8])
    metrics = [learner.update(b, 0) for learner in (grouped, padded)]
    for key in ("td_loss", "role_td_loss", "grad_norm"):
        assert metrics[0][key] == pytest.approx(metrics[1][key], rel=1e-5)
    for p, q in zip(grouped.networks.parameters(), padded.networks.parameters(), strict=True):
        assert torch.allclose(p, q, atol=1e-6)


def test_the_learner_runs_its_networks_through_the_unroll_it_is_given() -> None:
    """The benchmark's baselines are strategies: every encoder pass and every Q-value the
    update reads go through the ``unroll`` handed to the learner."""
    from services.bench.learner import synthetic_batch

    calls: list[str] = []

    class Counting(PaddedUnroll):
        def encode(self, encoder: SequenceEncoder, x: torch.Tensor, p: Packing) -> torch.Tensor:
            calls.append("encode")
            return super().encode(encoder, x, p)

        def action_values(
            self, nets: RodeNetworks, h: torch.Tensor, roles: torch.Tensor
        ) -> torch.Tensor:
            calls.append("action_values")
            return super().action_values(nets, h, roles)

    name = "toy/rendezvous"
    config = Config(**map_preset(name), map=name).validate()
    spec = make_env(name, 1, seed=0).spec
    learner = Learner(spec, config, unroll=Counting())
    learner.td_losses(synthetic_batch(spec, config, batch=2, t=6, seed=0), 0)
    # both encoders, online and target; Q of the taken, the online next and the target next
    assert sorted(calls) == ["action_values"] * 3 + ["encode"] * 4


@pytest.mark.parametrize(
    ("algo", "mixer"),
    [
        ("rode", "qmix"),
        ("rode", "qplex"),
        ("qmix", "qmix"),
        ("qplex", "qmix"),
        ("roma", "qmix"),
        ("hsd", "qmix"),
    ],
)
def test_the_second_learner_thread_changes_no_number(algo: str, mixer: str) -> None:
    """``learner_unroll_threads`` 2 runs the target networks' unroll, and the role level's
    backward pass, on a second thread: the weights (the forward model's too) and the figures
    after updates on either side of the role fit are bitwise those of one thread (ROMA, whose
    roles draw from the global generator, keeps one so that a seed gives one run). RODE with
    QPLEX has an attention penalty on each level's mixer."""
    from services.bench.learner import synthetic_batch

    name = "toy/rendezvous"
    base = Config(**map_preset(name), map=name, algo=algo, mixer=mixer).validate()
    spec = make_env(name, 1, seed=0).spec
    runs = []
    for threads in (1, 2):
        torch.manual_seed(4)
        config = Config(**{**base.to_dict(), "learner_unroll_threads": threads}).validate()
        learner = Learner(spec, config)
        assert (learner._second is not None) == (threads == 2 and algo != "roma")
        losses = []
        for seed in range(5):
            if seed == 2 and config.uses_roles:
                learner.apply_role_fit([[0, 3, 6], [1, 4, 7], [2, 5, 8]], env_steps=0)
            b = synthetic_batch(spec, config, batch=6, t=20, seed=seed, lengths=[3, 20])
            if not config.uses_roles:
                b.roles.zero_()  # one role: its whole action space
            losses.append(learner.update(b, 0))
        assert ("encoder_loss" in losses[0]) == config.uses_roles
        state = learner.networks.state_dict()
        if learner.action_encoder is not None:
            state |= {f"encoder.{k}": v for k, v in learner.action_encoder.state_dict().items()}
        runs.append((state, losses))
    assert runs[0][1] == runs[1][1]
    for key, value in runs[0][0].items():
        assert torch.equal(value, runs[1][0][key]), key


def test_learner_unroll_threads_is_one_or_two() -> None:
    with pytest.raises(ConfigError, match="learner_unroll_threads=3"):
        Config(learner_unroll_threads=3).validate()
