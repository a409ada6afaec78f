"""The forward model (paper Eq. 1) clusters actions with identical effects together."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sklearn.cluster import KMeans
from sklearn.metrics import adjusted_rand_score

from rode.action_encoder import ActionEncoder
from rode.actor import Actor, run_episodes
from rode.config import Config, map_preset
from rode.envs.registry import make_env
from rode.envs.toy import MOVES
from rode.episode_buffer import EpisodeBuffer
from rode.learner import Learner

NAME = "toy/rendezvous"


def test_forward_model_representations_cluster_by_effect() -> None:
    """toy/rendezvous: action a moves by MOVES[a % 3], so the groups are a % 3."""
    torch.manual_seed(0)
    config = Config(**map_preset(NAME), map=NAME, batch_size=16).validate()
    env = make_env(NAME, 8, seed=0)
    learner = Learner(env.spec, config)
    buffer = EpisodeBuffer(200, seed=0)
    for ep in run_episodes(Actor(env, learner.networks, 5, seed=0), 64, epsilon=1.0):
        buffer.add(ep)
    losses = [learner.train_forward_model(buffer.sample(16)) for _ in range(300)]
    assert np.mean(losses[-20:]) < 0.5 * np.mean(losses[:20])
    z = learner.networks.action_repr.numpy()  # what the policies and the clustering read
    labels = KMeans(n_clusters=3, n_init=10, random_state=0).fit_predict(z)
    groups = np.arange(env.spec.n_actions) % len(MOVES)
    assert adjusted_rand_score(groups, labels) >= 0.9
    # the role clustering the learner runs at t_e finds the same groups
    assert learner.maybe_fit_roles(config.clustering_start_steps)
    assert sorted(learner.role_action_spaces) == [[0, 3, 6], [1, 4, 7], [2, 5, 8]]


def test_other_actions_layout() -> None:
    enc = ActionEncoder(n_agents=3, n_actions=4, obs_dim=2, repr_dim=5)
    actions = torch.tensor([[1, 2, 3]])
    others = enc.other_actions(actions)  # [1, 3, 2*4]
    assert others.shape == (1, 3, 8)
    eye = torch.eye(4)
    assert torch.equal(others[0, 0], torch.cat([eye[2], eye[3]]))
    assert torch.equal(others[0, 1], torch.cat([eye[1], eye[3]]))
    assert torch.equal(others[0, 2], torch.cat([eye[1], eye[2]]))


def test_loss_ignores_masked_steps_and_agents() -> None:
    torch.manual_seed(0)
    enc = ActionEncoder(n_agents=2, n_actions=3, obs_dim=4, repr_dim=5)
    obs, next_obs = torch.randn(1, 3, 2, 4), torch.randn(1, 3, 2, 4)
    actions, reward = torch.randint(0, 3, (1, 3, 2)), torch.randn(1, 3)
    mask = torch.tensor([[[1.0, 1.0], [1.0, 0.0], [0.0, 0.0]]])
    base = enc.loss(obs, actions, next_obs, reward, mask, 10.0)
    garbage = next_obs.clone()
    garbage[0, 1, 1] = 1e6  # a dead agent's target
    garbage[0, 2] = -1e6  # a padded step
    assert torch.allclose(enc.loss(obs, actions, garbage, reward, mask, 10.0), base)


def test_reward_weight_lambda_e_scales_the_reward_term() -> None:
    """L_e = obs error + lambda_e * reward error, as the learner trains it: linear in lambda_e
    (``forward_model_reward_weight``) with the reward error as its slope."""
    env = make_env(NAME, 4, seed=1)
    probe = Learner(env.spec, Config(**map_preset(NAME), map=NAME).validate())
    buffer = EpisodeBuffer(50, seed=1)
    for ep in run_episodes(Actor(env, probe.networks, 5, seed=1), 16, epsilon=1.0):
        buffer.add(ep)
    batch = buffer.sample(8)
    losses = {}
    for weight in (0.0, 1.0, 10.0):
        torch.manual_seed(3)  # the same initial forward model for every weight
        config = Config(**map_preset(NAME), map=NAME, forward_model_reward_weight=weight)
        losses[weight] = float(Learner(env.spec, config.validate()).train_forward_model(batch))
    slope = losses[1.0] - losses[0.0]
    assert slope > 1e-4
    assert losses[10.0] - losses[0.0] == pytest.approx(10 * slope, rel=1e-4)
