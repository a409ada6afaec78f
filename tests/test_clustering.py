"""Role action spaces from k-means on action representations (paper section 2.1)."""

from __future__ import annotations

import numpy as np
import pytest

from rode.envs.base import ActionKind
from rode.envs.skirmish import get_map
from rode.envs.skirmish.batched import action_kinds
from rode.role_action_spaces import (
    fit_role_action_spaces,
    paper_roles,
    place_on_heads,
    random_role_action_spaces,
)

CORRIDOR_KINDS = action_kinds(get_map("corridor"))  # noop, stop, 4 moves, 24 attacks
NOOP, STOP, MOVES, ATTACKS = 0, 1, [2, 3, 4, 5], list(range(6, 30))


def grouped(groups: list[list[int]], d: int = 6, noise: float = 0.05, seed: int = 0) -> np.ndarray:
    """Representations where every action of a group sits near that group's own centre."""
    rng = np.random.default_rng(seed)
    n = 1 + max(a for g in groups for a in g)  # an action in no group stays at the origin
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
    assert paper_roles([[0, 1], [2], [3, 4], [5]]) == {0: [0, 1, 2, 5], 2: [2, 3, 4, 5]}
    assert paper_roles([[0], [1], [2]]) == {}  # all outliers: no role restricts anything
    z = grouped([[0], [1], [2]])
    assert fit_role_action_spaces(z, 3, seed=0).roles == [[0, 1, 2]]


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


def test_more_roles_than_before_take_fresh_heads() -> None:
    assert place_on_heads([[0, 1], [2, 3], [4, 5]], [[4, 5], [0, 1]], heads=3) == [2, 0, 1]


def test_fewer_roles_than_before_leave_their_heads_masked() -> None:
    # Head 1 was trained for [2, 3]; no new role is like it, so it is masked, and [4, 5, 6]
    # stays on head 2, the head that learned [4, 5].
    previous = [[0, 1], [2, 3], [4, 5]]
    assert place_on_heads([[4, 5, 6], [0, 1, 6]], previous, heads=3) == [1, None, 0]
    fit = fit_role_action_spaces(grouped([[0, 1, 2], [3, 4, 5]]), 2, 0, [[0, 1, 2], [3], [4, 5]])
    assert fit.roles == [[0, 1, 2], [], [3, 4, 5]]
    assert fit.labels.tolist() == [0, 0, 0, 2, 2, 2]
    # a masked head gets a role again only once every fresh head is taken
    assert place_on_heads([[0], [1], [2]], [[0], [], [2]], heads=3) == [0, 1, 2]
    assert place_on_heads([[0], [1], [2]], [[0], [], [2]], heads=4) == [0, None, 2, 1]


def noise_z(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, 4))


def corridor_like() -> np.ndarray:
    """z_a of corridor: the attacks together, move_s with move_w, move_n with move_e, stop
    near the attacks and no-op far from everything (nothing ever trains it)."""
    z = grouped([[1, *ATTACKS], [3, 5], [2, 4]], seed=4)
    z[NOOP] = 500.0
    return z


def test_authors_rule_lets_the_attack_role_move() -> None:
    fit = fit_role_action_spaces(corridor_like(), 3, 0, None, "authors", CORRIDOR_KINDS)
    assert as_sets(fit.roles) == {
        frozenset([NOOP, STOP, *MOVES, *ATTACKS]),  # >= 3 members: stop and moves forced in
        frozenset([NOOP, 3, 5]),  # 2 members: kept as it is, plus no-op
        frozenset([NOOP, 2, 4]),
    }
    paper = fit_role_action_spaces(corridor_like(), 3, 0, None, "paper", CORRIDOR_KINDS)
    assert as_sets(paper.roles) == {
        frozenset([NOOP, STOP, *ATTACKS]),  # the paper's rule: the attack role cannot move
        frozenset([NOOP, 3, 5]),
        frozenset([NOOP, 2, 4]),
    }


def test_noop_is_left_out_of_kmeans_and_joins_every_role() -> None:
    # Without kinds, no-op far away takes a cluster of its own and the paper's rule makes it
    # an outlier; with kinds it is not clustered, so all k clusters are real roles.
    blind = fit_role_action_spaces(corridor_like(), 3, 0, None, "paper")
    assert len(blind.roles) == 2
    fit = fit_role_action_spaces(corridor_like(), 3, 0, None, "paper", CORRIDOR_KINDS)
    assert len(fit.roles) == 3 and all(NOOP in r for r in fit.roles)
    assert fit.labels[NOOP] >= len(fit.roles)


def test_authors_rule_drops_small_clusters_but_keeps_their_actions() -> None:
    # Clusters: {stop, move_n} (1 member besides stop: dropped), {move_s, move_e, move_w}
    # (3: kept, with stop and the moves), {attacks}: kept with stop and moves too.
    z = grouped([[1, 2], [3, 4, 5], ATTACKS], seed=2)
    fit = fit_role_action_spaces(z, 3, 0, None, "authors", CORRIDOR_KINDS)
    walk = {NOOP, STOP, *MOVES}
    assert as_sets(fit.roles) == {frozenset(walk), frozenset(walk | set(ATTACKS))}
    # A lone attack in a cluster of its own is in no kept role: it joins every role, where
    # the released code would leave it unreachable.
    z = grouped([[2, 3], [4, 5], [1, *ATTACKS[1:]], [ATTACKS[0]]], seed=5)
    fit = fit_role_action_spaces(z, 4, 0, None, "authors", CORRIDOR_KINDS)
    assert len(fit.roles) == 3
    assert all(ATTACKS[0] in r and NOOP in r for r in fit.roles)


def test_authors_rule_grows_k_until_two_roles_survive() -> None:
    # 3s5z_vs_3s6z-like: four far-apart single moves, then the stalker attacks and the zealot
    # attacks close together (stop among them). k = 5 spends four clusters on the moves and
    # leaves the attacks one role; six clusters split the attack types into two roles.
    kinds = action_kinds(get_map("3s5z_vs_3s6z"))  # noop, stop, 4 moves, 3 stalkers, 6 zealots
    stalkers, zealots = [6, 7, 8], list(range(9, 15))
    z = np.zeros((15, 4))
    z[2:6] = 40 * np.eye(4)
    z[stalkers], z[[1, *zealots]] = (0, 0, 1, -1), (0, 0, -1, 1)
    z += 0.01 * np.random.default_rng(0).normal(size=z.shape)
    walk = {0, 1, 2, 3, 4, 5}
    fit = fit_role_action_spaces(z, 5, 0, None, "authors", kinds)
    assert as_sets(fit.roles) == {frozenset(walk | set(stalkers)), frozenset(walk | set(zealots))}
    # the paper's rule on the same z: one role holding every action
    assert fit_role_action_spaces(z, 5, 0, None, "paper", kinds).roles == [list(range(15))]


def test_authors_rule_with_no_surviving_cluster_restricts_nothing() -> None:
    kinds = (ActionKind.NOOP, ActionKind.STOP, ActionKind.MOVE, ActionKind.TARGET)
    fit = fit_role_action_spaces(noise_z(4), 3, 0, None, "authors", kinds)
    assert fit.roles == [[0, 1, 2, 3]]


def test_authors_rule_needs_action_kinds() -> None:
    with pytest.raises(ValueError, match="action kinds"):
        fit_role_action_spaces(noise_z(6), 2, 0, None, "authors")
    with pytest.raises(ValueError, match="action_kinds has 2 entries for 6"):
        fit_role_action_spaces(noise_z(6), 2, 0, None, "paper", CORRIDOR_KINDS[:2])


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
