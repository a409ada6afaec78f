"""Role fitting in three steps (request, fit, apply), as the distributed learner runs it around
its network lock, and ``maybe_fit_roles`` composed of them."""

from __future__ import annotations

import pytest
import torch

from rode.config import Config
from rode.envs.base import EnvSpec
from rode.learner import Learner
from rode.role_action_spaces import ClusteringUnavailable, FitRequest, RoleFit

SPEC = EnvSpec("tiny", n_agents=2, obs_dim=3, state_dim=4, n_actions=6, episode_limit=5)
T_E = 100


def _config(**overrides: object) -> Config:
    return Config(n_roles=2, clustering_start_steps=T_E, log_interval=40, **overrides).validate()


class _Down:
    """A clustering service that is down."""

    def __init__(self) -> None:
        self.calls = 0

    def fit(self, request: FitRequest) -> RoleFit:
        self.calls += 1
        raise ClusteringUnavailable("down")


def test_no_fit_is_due_before_t_e_nor_without_roles() -> None:
    assert Learner(SPEC, _config()).role_fit_request(T_E - 1) is None
    assert Learner(SPEC, _config(algo="qmix")).role_fit_request(T_E) is None


def test_the_request_holds_a_copy_of_the_representations() -> None:
    """Updates go on while the fit runs; the request must not see them."""
    learner = Learner(SPEC, _config())
    request = learner.role_fit_request(T_E)
    assert request is not None and request.previous is None
    before = request.representations.copy()
    with torch.no_grad():
        learner.networks.action_repr.add_(1.0)
    assert (request.representations == before).all()


def test_the_three_steps_are_maybe_fit_roles() -> None:
    torch.manual_seed(0)
    whole = Learner(SPEC, _config())
    torch.manual_seed(0)
    split = Learner(SPEC, _config())
    assert whole.maybe_fit_roles(T_E)
    request = split.role_fit_request(T_E)
    assert request is not None
    assert split.apply_role_fit(split.fit_roles(request), T_E)
    assert split.role_action_spaces == whole.role_action_spaces != []
    assert split.role_space_version == whole.role_space_version == 1
    assert split.role_fit_request(10 * T_E) is None  # one fit only without refits


def test_applying_a_fit_syncs_the_targets() -> None:
    learner = Learner(SPEC, _config())
    request = learner.role_fit_request(T_E)
    assert request is not None
    spaces = learner.fit_roles(request)
    with torch.no_grad():  # an update lands while the fit runs
        for p in learner.networks.parameters():
            p.add_(0.5)
    assert learner.apply_role_fit(spaces, T_E)
    for p, q in zip(learner.networks.parameters(), learner.target.parameters(), strict=True):
        assert torch.equal(p, q)
    masks = learner.target.role_masks
    assert [masks[j].nonzero().flatten().tolist() for j in range(2)] == spaces


def test_an_unavailable_clusterer_counts_a_failure_and_retries_later() -> None:
    down = _Down()
    learner = Learner(SPEC, _config(), clusterer=down)
    assert not learner.maybe_fit_roles(T_E)
    assert (learner.clustering_failures, learner.role_space_version) == (1, 0)
    assert learner.next_fit_step == T_E + 40  # log_interval without refits
    assert learner.role_fit_request(T_E + 39) is None
    assert learner.role_fit_request(T_E + 40) is not None
    assert down.calls == 1


@pytest.mark.parametrize("ablation", ["full_spaces", "full_no_repr"])
def test_full_space_ablations_ask_no_clusterer(ablation: str) -> None:
    down = _Down()
    learner = Learner(SPEC, _config(ablation=ablation), clusterer=down)
    assert learner.maybe_fit_roles(T_E)
    assert down.calls == 0 and learner.clustering_failures == 0
    assert learner.role_action_spaces == [list(range(6))] * 2
