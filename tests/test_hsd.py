"""HSD (rode/hsd.py): skills held for k steps, the intrinsic reward is the decoder's probability
of the skill held, the alpha schedule, short learning runs on the toy task and 3m, and a
checkpoint round trip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from resume_checks import assert_resumes_exactly, learner_and_batch
from short_runs import greedy_and_random, train_short
from short_runs import metrics as _metrics

from rode.actor import Actor, run_episodes
from rode.config import Config, ConfigError, build_config, map_preset
from rode.envs.base import EnvSpec
from rode.envs.registry import make_env
from rode.episode_buffer import collate
from rode.hsd import alpha_at, low_level_rewards, segment_frames
from rode.learner import check_env_supports
from rode.local_trainer import LocalTrainer
from rode.mixer import IndependentQ
from rode.networks import RodeNetworks


def _config(**sets: object) -> Config:
    return build_config("toy/rendezvous", {}, sets={"algo": "hsd", **sets})


def test_the_networks_are_hsds() -> None:
    """K = 8 skill heads over every action, a feed-forward high level, QMIX over skills, no
    mixer below, and the decoder's BiLSTM of 128 per direction with forget bias 1."""
    env = make_env("toy/rendezvous", 2, seed=0)
    nets = RodeNetworks(env.spec, _config())
    assert nets.n_roles == 8 and nets.role_masks.all()
    assert isinstance(nets.mixer, IndependentQ)
    assert nets.skill_decoder is not None
    lstm = nets.skill_decoder.lstm
    assert lstm.bidirectional and lstm.hidden_size == 128
    assert lstm.input_size == env.spec.agent_state_dim
    biases = dict(lstm.named_parameters())
    forget = biases["bias_ih_l0"][128:256] + biases["bias_hh_l0"][128:256]
    assert torch.equal(forget, torch.ones(128))
    assert nets.skill_decoder.out.out_features == 8


def test_hsd_picks_skills_every_10_steps_as_its_official_config() -> None:
    """steps_per_assign = 10 in the official config.json, under the map preset and a --set;
    RODE keeps its own interval."""

    def interval(**sets: object) -> int:
        return build_config("corridor", map_preset("corridor"), sets=sets).role_interval

    assert interval(algo="hsd") == 10
    assert interval(algo="hsd", role_interval=6) == 6
    assert interval(algo="rode") == 5


def test_skills_change_only_every_k_steps() -> None:
    """Random skills (epsilon 1): constant inside each k-step block, and new ones drawn at the
    block starts."""
    k = 3
    env = make_env("toy/rendezvous", 4, seed=0)
    nets = RodeNetworks(env.spec, _config(role_interval=k))
    episodes = run_episodes(Actor(env, nets, k, seed=0), 8, epsilon=1.0)
    changed_at_boundary = 0
    for ep in episodes:
        skills = ep.roles[: ep.length]
        for t in range(1, ep.length):
            if t % k:
                assert np.array_equal(skills[t], skills[t - 1]), t
            else:
                changed_at_boundary += int(not np.array_equal(skills[t], skills[t - 1]))
    assert changed_at_boundary > 0


def test_the_intrinsic_reward_is_the_decoders_probability_of_the_skill_held() -> None:
    """With alpha = 0, r_low at each whole segment's last step is q_psi(z_held | its frames),
    computed here from the decoder directly; 0 at every other step and after the last whole
    segment, and the decoder loss is the mean of -log q_psi over those segments. With alpha = 1
    r_low is the team reward."""
    k = 4
    env = make_env("toy/rendezvous", 4, seed=0)
    cfg = _config(role_interval=k, hsd_intrinsic_start=0, hsd_alpha_anneal_steps=1, hsd_alpha_min=0)
    torch.manual_seed(0)
    nets = RodeNetworks(env.spec, cfg)
    b = collate(run_episodes(Actor(env, nets, k, seed=0), 4, epsilon=1.0))
    dec = nets.skill_decoder
    assert dec is not None
    reward, losses, _ = low_level_rewards(dec, b, cfg, env_steps=10)
    n, d = env.spec.n_agents, env.spec.agent_state_dim
    blocks = b.state[..., : n * d].unflatten(-1, (n, d))
    expected = torch.zeros_like(reward)
    log_probs = []
    for e in range(len(b.lengths)):
        for s in range(0, int(b.lengths[e]) - k + 1, k):
            for i in range(n):
                if not b.alive[e, s, i]:
                    continue
                frames = blocks[e, s : s + k : 2, i]
                z = int(b.roles[e, s, i])
                prob = dec((frames[1:] - frames[:-1]).unsqueeze(0)).softmax(-1)[0, z]
                expected[e, s + k - 1, i] = prob
                log_probs.append(prob.log())
    torch.testing.assert_close(reward, expected.detach())
    # L_dec: the mean over those segments (whole, agent alive at the start) of -log q_psi
    torch.testing.assert_close(losses["hsd_decoder_loss"], -torch.stack(log_probs).mean())
    assert (reward > 0).any() and torch.isfinite(losses["hsd_decoder_loss"])
    team, _, _ = low_level_rewards(dec, b, cfg, env_steps=0)
    torch.testing.assert_close(team, b.reward.unsqueeze(-1).expand_as(team))


def test_segment_frames_skip_and_difference() -> None:
    f = torch.arange(10.0).view(1, 10, 1, 1)  # T = 10, k = 5: segments 0-4 and 5-9
    out = segment_frames(f, 5, 2, difference=True)
    assert out.shape == (1, 2, 1, 2, 1)
    torch.testing.assert_close(out.flatten(), torch.full((4,), 2.0))
    plain = segment_frames(f, 5, 2, difference=False)
    torch.testing.assert_close(plain.flatten(), torch.tensor([0.0, 2, 4, 5, 7, 9]))


def test_the_alpha_schedule_and_config_checks() -> None:
    cfg = _config(hsd_intrinsic_start=100, hsd_alpha_anneal_steps=200)
    assert alpha_at(cfg, 0) == 1.0 and alpha_at(cfg, 100) == 1.0
    assert alpha_at(cfg, 200) == pytest.approx(0.8) and alpha_at(cfg, 10_000) == pytest.approx(0.6)
    with pytest.raises(ConfigError, match="hsd_traj_skip"):
        _config(role_interval=2)  # one frame kept: nothing to difference
    with pytest.raises(ConfigError, match="td_lambda"):
        _config(td_lambda=0.5)
    bare = EnvSpec("x", n_agents=2, obs_dim=4, state_dim=6, n_actions=3, episode_limit=10)
    with pytest.raises(ConfigError, match="hsd_decoder_features=obs"):
        check_env_supports(_config(), bare)
    check_env_supports(_config(hsd_decoder_features="obs"), bare)


# -- learning ----------------------------------------------------------------------------------


def _train(name: str, tmp_path: Path, **sets: object) -> LocalTrainer:
    return train_short(name, tmp_path, algo="hsd", **sets)


def test_hsd_learns_the_toy_task_above_random(tmp_path: Path) -> None:
    """The intrinsic reward is switched on half-way, so both phases of the schedule run."""
    sets = {"epsilon_anneal_steps": 1_500, "eval_episodes": 32, "hsd_intrinsic_start": 1_500}
    trainer = _train("toy/rendezvous", tmp_path, steps=3_000, **sets)
    learned, rand = greedy_and_random(trainer, "hsd toy")
    last = _metrics(tmp_path)[-1]
    assert np.isfinite(last["hsd_decoder_loss"]) and np.isfinite(last["role_td_loss"])
    assert last["hsd_alpha"] < 1.0 and last["hsd_intrinsic_mean"] > 0
    assert learned >= 1.5 * rand, (learned, rand)


def test_hsd_learns_3m_above_random(tmp_path: Path) -> None:
    """3,000 steps and 32 test episodes: at 2,000 and 16 the greedy return of one seed swung
    from 7.9 to 3.1 with a float-rounding change to the unroll (the same update to 6 digits).
    Skills every 5 steps: at the official 10 a 3m episode holds two or three skill choices, too
    few for the high level to learn from in 3,000 steps (greedy 2.7 against random 2.1)."""
    sets = {"epsilon_anneal_steps": 2_000, "target_update_interval": 50, "eval_episodes": 32}
    sets |= {"role_interval": 5}
    trainer = _train("3m", tmp_path, steps=3_000, eval_interval=3_000, **sets)
    learned, rand = greedy_and_random(trainer, "hsd 3m")
    assert learned >= 2.0 * rand, (learned, rand)


# -- checkpoints -------------------------------------------------------------------------------


def test_an_hsd_checkpoint_resumes_exactly(tmp_path: Path) -> None:
    """The decoder is in the state dict: a restored learner, told the same env-step clock
    (which alpha reads), gives the same losses and weights after one more update."""
    learner, batch = learner_and_batch({"algo": "hsd", "hsd_intrinsic_start": 0})
    first = learner.update(batch, 0)
    ours = learner.update(batch, 123_456)
    assert first["hsd_alpha"] == 1.0 > ours["hsd_alpha"]
    assert any(k.startswith("skill_decoder.lstm.") for k in learner.networks.state_dict())
    assert_resumes_exactly(learner, batch, 123_456, tmp_path / "ckpt")
