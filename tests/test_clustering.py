"""Role action spaces from k-means on action representations (paper section 2.1)."""

from __future__ import annotations

import numpy as np
import pytest

from rode.role_action_spaces import (
    fit_role_action_spaces,
    match_to_previous,
    random_role_action_spaces,
    spaces_from_labels,
)


def grouped(groups: list[list[int]], d: int = 6, noise: float = 0.05, seed: int = 0) -> np.ndarray:
    """Representations where every action of a group sits near that group's own centre."""
    rng = np.random.default_rng(seed)
    n = sum(len(g) for g in groups)
    centres = rng.normal(size=(len(groups), d)) * 3
    z = np.zeros((n, d))
    for c, group in enumerate(groups):
        z[group] = centres[c] + noise * rng.normal(size=(len(group), d))
    return z


def as_sets(roles: list[list[int]]) -> set[frozenset[int]]:
    return {frozenset(r) for r in roles}


def test_known_clusters_are_recovered() -> None:
    groups = [[0, 4, 7], [1, 3, 8], [2, 5, 6]]
    fit = fit_role_action_spaces(grouped(groups), 3, seed=0)
    assert as_sets(fit.roles) == as_sets(groups)
    assert all(r == sorted(r) for r in fit.roles)
    # labels[a] is the role index each action ended up in
    for j, role in enumerate(fit.roles):
        assert (fit.labels[role] == j).all()
    assert fit.silhouette > 0.9


def test_singleton_joins_every_other_cluster() -> None:
    groups = [[0, 1, 2], [3, 4, 5], [6]]
    fit = fit_role_action_spaces(grouped(groups, seed=3), 3, seed=0)
    assert as_sets(fit.roles) == {frozenset({0, 1, 2, 6}), frozenset({3, 4, 5, 6})}
    # the outlier gets an id after the roles
    assert fit.labels[6] == 2


def test_two_singletons_join_every_remaining_cluster() -> None:
    labels = np.array([0, 0, 1, 2, 2, 3])
    assert spaces_from_labels(labels) == [[0, 1, 2, 5], [2, 3, 4, 5]]
    assert spaces_from_labels(np.arange(4)) == [[0, 1, 2, 3]]  # all outliers: no restriction


@pytest.mark.parametrize("true_k", [2, 4])
def test_auto_k_by_silhouette(true_k: int) -> None:
    groups = [list(range(3 * c, 3 * c + 3)) for c in range(true_k)]
    fit = fit_role_action_spaces(grouped(groups, seed=true_k), 0, seed=0)
    assert len(fit.roles) == true_k
    assert as_sets(fit.roles) == as_sets(groups)


def test_hungarian_matching_keeps_role_order() -> None:
    groups = [[0, 1, 2], [3, 4, 5], [6, 7, 8]]
    z = grouped(groups)
    previous = [[6, 7, 8], [0, 1, 2], [3, 4, 5]]
    for seed in range(4):  # whatever order k-means finds, the result follows ``previous``
        assert fit_role_action_spaces(z, 3, seed=seed, previous=previous).roles == previous
    # partly changed previous spaces: each new role goes to the slot it overlaps most
    drifted = [[5, 6, 7, 8], [0, 1], [2, 3, 4]]
    fit = fit_role_action_spaces(z, 3, seed=0, previous=drifted)
    assert fit.roles == [[6, 7, 8], [0, 1, 2], [3, 4, 5]]
    for j, role in enumerate(fit.roles):
        assert (fit.labels[role] == j).all()


def test_match_to_previous_with_more_roles_than_before() -> None:
    roles = [[0, 1], [2, 3], [4, 5]]
    order = match_to_previous(roles, [[4, 5], [0, 1]])
    assert order == [2, 0, 1]


@pytest.mark.parametrize(
    ("sizes", "n_actions"), [([3, 3, 3], 9), ([4, 3, 2], 9), ([4, 4], 7), ([5, 5, 5], 9)]
)
def test_random_spaces_keep_sizes_and_cover_all_actions(sizes: list[int], n_actions: int) -> None:
    for seed in range(5):
        spaces = random_role_action_spaces(sizes, n_actions, seed)
        assert [len(s) for s in spaces] == sizes
        assert set().union(*map(set, spaces)) == set(range(n_actions))
        assert all(len(set(s)) == len(s) for s in spaces)
    assert random_role_action_spaces(sizes, n_actions, 0) == random_role_action_spaces(
        sizes, n_actions, 0
    )


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ValueError, match="larger than"):
        fit_role_action_spaces(np.zeros((3, 2)), 4, seed=0)
    bad = np.ones((4, 2))
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fit_role_action_spaces(bad, 2, seed=0)


def test_grow_k_keeps_outliers_from_using_up_the_role_budget() -> None:
    # Three groups plus two far-away single actions (like lone move directions): k-means with
    # k=3 spends two clusters on the singles, and the paper's rule leaves one role.
    z = grouped([[0, 1, 2], [3, 4, 5], [6, 7, 8]], noise=0.05, seed=1)
    z = np.vstack([z, np.full((1, 6), 60.0), np.full((1, 6), -60.0)])
    assert fit_role_action_spaces(z, 3, seed=0).roles == [list(range(11))]
    fit = fit_role_action_spaces(z, 3, seed=0, outlier_rule="grow_k")
    groups = ([0, 1, 2], [3, 4, 5], [6, 7, 8])
    assert as_sets(fit.roles) == {frozenset(g) | {9, 10} for g in groups}
    assert set(fit.labels[[9, 10]].tolist()) == {3, 4}  # outliers get ids after the roles
    with pytest.raises(ValueError, match="outlier_rule='grow'"):
        fit_role_action_spaces(z, 3, seed=0, outlier_rule="grow")
