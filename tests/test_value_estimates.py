"""``rode.value_estimates``: Q_tot of the actions played against the return that followed."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from rode.config import Config, build_config, map_preset
from rode.envs.registry import make_env
from rode.evaluation import play
from rode.networks import RodeNetworks
from rode.value_estimates import returns_to_go, value_estimates

MAP = "toy/rendezvous"


def test_returns_to_go_discounts_each_episode_from_its_own_end() -> None:
    reward = torch.tensor([[1.0, 2.0, 3.0, 0.0], [4.0, 0.0, 0.0, 0.0]])
    g = returns_to_go(reward, gamma=0.5)
    assert torch.allclose(g, torch.tensor([[2.75, 3.5, 3.0, 0.0], [4.0, 0.0, 0.0, 0.0]]))


@pytest.fixture(scope="module")
def played() -> tuple[RodeNetworks, Config, list]:
    config = Config(**map_preset(MAP), map=MAP).validate()
    spec = make_env(MAP, 1, seed=0).spec
    torch.manual_seed(3)
    networks = RodeNetworks(spec, config)
    networks.action_repr.normal_(std=3.0)  # z_a as after phase 1: Q differs between actions
    episodes = play(MAP, networks, config, 6, seed=1)
    assert all(e.terminated for e in episodes)
    return networks, config, episodes


def _first_step_q_tot(networks: RodeNetworks, episode) -> float:
    """Q_tot(s_0, a_0) the way the actor reaches it: one encoder step from a zero state."""
    obs = torch.from_numpy(episode.obs[0]).float()
    x = networks.inputs(obs, torch.zeros(networks.n_agents, networks.n_actions))
    encoder = networks.policy_encoder
    h = encoder.step(x, torch.zeros(networks.n_agents, encoder.hidden_dim))
    roles = torch.from_numpy(episode.roles[0])
    q = networks.action_values(h, roles)
    q_a = q.gather(-1, torch.from_numpy(episode.actions[0])[:, None]).squeeze(-1)
    return float(networks.mixer(q_a, torch.from_numpy(episode.state[0]).float()))


def test_the_gap_at_the_first_step_is_q_tot_minus_the_discounted_return(played) -> None:
    networks, config, episodes = played
    with torch.no_grad():
        got = value_estimates(networks, episodes, config.gamma)
        expected = [
            _first_step_q_tot(networks, e)
            - sum(config.gamma**t * float(r) for t, r in enumerate(e.reward))
            for e in episodes
        ]
    assert got["value_episodes"] == len(episodes)
    assert got["overestimate_start"] == pytest.approx(sum(expected) / len(expected), abs=1e-4)
    assert got["overestimate"] == pytest.approx(got["q_tot_mean"] - got["return_to_go_mean"])


def test_a_value_offset_shows_up_as_the_same_overestimate(played) -> None:
    networks, config, episodes = played
    before = value_estimates(networks, episodes, config.gamma)
    biased = RodeNetworks(make_env(MAP, 1, seed=0).spec, config)
    biased.load_state_dict(networks.state_dict())
    with torch.no_grad():
        biased.mixer.v[-1].bias.add_(3.0)  # V(s) + 3 everywhere: Q_tot overestimates by 3 more
    after = value_estimates(biased, episodes, config.gamma)
    assert after["return_to_go_mean"] == pytest.approx(before["return_to_go_mean"])
    assert after["overestimate"] - before["overestimate"] == pytest.approx(3.0, abs=1e-4)
    assert after["overestimate_start"] - before["overestimate_start"] == pytest.approx(
        3.0, abs=1e-4
    )


def test_episodes_cut_off_by_the_time_limit_are_left_out(played) -> None:
    networks, config, episodes = played
    cut = [dataclasses.replace(e, terminated=False) for e in episodes]
    got = value_estimates(networks, cut, config.gamma)
    assert got["value_episodes"] == 0 and got["overestimate"] is None
    some = value_estimates(networks, cut[:2] + episodes[2:], config.gamma)
    assert some["value_episodes"] == len(episodes) - 2


def test_qplex_values_of_episodes_of_different_lengths_are_each_episodes_own() -> None:
    """Padded together, each episode's steps give what they give alone (QPLEX's max over the
    padded steps' empty choice sets once made the whole mean NaN)."""
    config = build_config("3m", map_preset("3m"), sets={"algo": "qplex"})
    torch.manual_seed(3)
    networks = RodeNetworks(make_env("3m", 1, seed=0).spec, config)
    ended = [e for e in play("3m", networks, config, 6, seed=1) if e.terminated]
    assert len({len(e.reward) for e in ended}) > 1  # so the batch has padding
    with torch.no_grad():
        together = value_estimates(networks, ended, config.gamma)
        alone = [value_estimates(networks, [e], config.gamma)["q_tot_mean"] for e in ended]
    steps = [len(e.reward) for e in ended]
    expected = sum(q * n for q, n in zip(alone, steps, strict=True)) / sum(steps)
    assert together["q_tot_mean"] == pytest.approx(expected, abs=1e-5)
