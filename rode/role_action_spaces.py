"""Role action spaces: k-means on action representations (paper section 2.1).

Actions with similar effects get similar representations z_a, so clustering {z_a} factors the
action space. What becomes of the clusters is ``Config.outlier_rule``:

- ``authors`` (skirmish's default): the post-processing of the authors' released code, which
  made the paper's figures. Count each cluster's members other than no-op and stop: a cluster
  of 2 is a role as it is; a cluster of 3 or more is a role with stop and every move added (so
  a big attack role can still walk to its targets); a cluster of at most 1 is dropped. When
  fewer than two roles survive, k-means reruns with k+1, k+2, ... clusters until two do (the
  smallest such count): on skirmish every move direction has an effect of its own, k-means
  spends k-1 clusters on single moves, and the attack types only part at a larger k (on
  3s5z_vs_3s6z at 6 or 7, where the stalker attacks and the zealot attacks become two roles).
- ``paper``: the paper's text. A cluster of a single action is an outlier and joins every other
  cluster; on corridor this gave {stop, attack x24}, {move_s, move_w}, {move_n, move_e}, so a
  zealot in the attack role could not walk and one in a move role could not attack.
- ``grow_k``: the paper's rule, but outliers do not use up the role budget: k-means reruns with
  k+1, k+2, ... clusters until k of them hold more than one action.

Where the env names its action kinds (``EnvSpec.action_kinds``), no-op is left out of k-means
and joins every role. Only dead agents can take it, so the forward model never sees its effect
(its loss is masked on dead agents) and its z_a is wherever the encoder's initialisation put
it: it must not decide a cluster, and every role must hold it so a dead agent has an action
whatever role it holds. The ``authors`` rule needs the kinds; nothing here hard-codes SMAC's
action indices.

What the released code does and this does not copy: it drops the actions of dropped clusters
from every role (an action in a cluster of its own is then never taken greedily), and when
fewer than 3 roles survive it appends copies of the first two (or fails with none). Here
actions that no kept role holds join every role, as the paper's outliers do, k grows until two
roles survive (above), and when none ever does there is one role with every action.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Protocol

import numpy as np

from rode.config import AUTO_MAX_ROLES, OutlierRule, decode_choice
from rode.envs.base import ActionKind

# The authors' rule keeps growing k until this many roles survive (module docstring).
MIN_ROLES = 2


@dataclass(frozen=True)
class RoleFit:
    """The result of one clustering: ``roles[j]`` is the sorted action list of role head j
    (empty: the head has no role now and is masked)."""

    roles: list[list[int]]
    labels: np.ndarray  # [n_actions] the head each action's own cluster became, or an id after
    silhouette: float
    inertia: float


# sklearn and scipy are imported where a fit runs: every learner, rollout worker and driver
# imports this module, and sklearn alone took 1.4 s of each one's start-up.


def _kmeans(z: np.ndarray, k: int, seed: int) -> tuple[np.ndarray, np.ndarray, float]:
    from sklearn.cluster import KMeans

    km = KMeans(n_clusters=k, n_init=10, random_state=seed).fit(z)
    return km.labels_.astype(np.int64), km.cluster_centers_, float(km.inertia_)


def _silhouette(z: np.ndarray, labels: np.ndarray) -> float:
    n_labels = len(np.unique(labels))
    if n_labels < 2 or n_labels >= len(z):
        return 0.0
    from sklearn.metrics import silhouette_score

    return float(silhouette_score(z, labels))


def _choose_k(z: np.ndarray, seed: int, k_max: int = AUTO_MAX_ROLES) -> int:
    """``k: auto``: the k in 2..k_max with the best silhouette score."""
    best_k, best_score = 2, -np.inf
    for k in range(2, min(k_max, len(z) - 1) + 1):
        labels, _, _ = _kmeans(z, k, seed)
        score = _silhouette(z, labels)
        if score > best_score + 1e-9:
            best_k, best_score = k, score
    return best_k


def _grow_k(
    z: np.ndarray, k: int, seed: int, roles_of: Callable[[np.ndarray], int], target: int
) -> tuple[np.ndarray, float]:
    """k-means labels with k clusters, or with k+1, k+2, ... until ``target`` of them become
    roles (``roles_of(labels)``); never more roles than k. The smallest such count wins, else
    the one that gives the most roles."""
    labels, _, inertia = _kmeans(z, k, seed)
    best = (roles_of(labels), labels, inertia)
    for clusters in range(k + 1, len(z)):
        if best[0] >= target:
            break
        labels, _, inertia = _kmeans(z, clusters, seed)
        n = roles_of(labels)
        if best[0] < n <= k:
            best = (n, labels, inertia)
    return best[1], best[2]


def _clusters(labels: np.ndarray, actions: list[int]) -> list[list[int]]:
    """k-means labels over ``actions`` to each cluster's action list."""
    return [[actions[i] for i in np.flatnonzero(labels == c)] for c in range(int(labels.max()) + 1)]


def paper_roles(clusters: list[list[int]]) -> dict[int, list[int]]:
    """The paper's rule: cluster id -> role; singletons join every other cluster."""
    outliers = [a for c in clusters if len(c) == 1 for a in c]
    return {i: sorted(set(c) | set(outliers)) for i, c in enumerate(clusters) if len(c) > 1}


def authors_roles(clusters: list[list[int]], kinds: Sequence[ActionKind]) -> dict[int, list[int]]:
    """The released code's rule by action kind: cluster id -> role (see the module docstring)."""
    walk = {a for a, kind in enumerate(kinds) if kind in (ActionKind.STOP, ActionKind.MOVE)}
    roles = {}
    for i, c in enumerate(clusters):
        members = [a for a in c if kinds[a] not in (ActionKind.NOOP, ActionKind.STOP)]
        if len(members) == 2:
            roles[i] = sorted(c)
        elif len(members) >= 3:
            roles[i] = sorted(set(c) | walk)
    return roles


def place_on_heads(
    roles: list[list[int]], previous: list[list[int]], heads: int
) -> list[int | None]:
    """Which role each head gets: ``slots[j]`` indexes ``roles``, None leaves head j masked.

    A head keeps its meaning across refits: Hungarian assignment on the Jaccard overlap of
    action sets puts on head j the new role most like the one it was trained for. Overlap of
    action sets, not distance between centroids: with refits the encoder keeps training, so
    two fits' centroids live in different embeddings, while "the attack role" stays the same
    set of actions. A head whose role found no match is masked, not handed a different role;
    roles left over take fresh heads (beyond ``previous``), and only once those run out the
    masked ones.
    """
    from scipy.optimize import linear_sum_assignment

    used = [j for j, p in enumerate(previous) if p]
    slots: list[int | None] = [None] * max(heads, len(previous))
    if used and roles:
        overlap = np.array(
            [
                [len(set(r) & set(previous[j])) / len(set(r) | set(previous[j])) for j in used]
                for r in roles
            ]
        )
        for role, col in zip(*linear_sum_assignment(-overlap), strict=True):
            slots[used[col]] = int(role)
    left = [i for i in range(len(roles)) if i not in slots]
    masked = [j for j in range(len(previous)) if slots[j] is None]
    free = [*range(len(previous), len(slots)), *masked]
    for i, j in zip(left, free, strict=False):
        slots[j] = i
    while slots and slots[-1] is None and len(slots) > len(previous):
        slots.pop()
    return slots


def fit_role_action_spaces(
    representations: np.ndarray,
    k: int,
    seed: int,
    previous: list[list[int]] | None = None,
    outlier_rule: OutlierRule = OutlierRule.PAPER,
    action_kinds: Sequence[ActionKind] = (),
) -> RoleFit:
    """Cluster action representations [n_actions, d] into role action spaces, one per head.

    ``k == 0`` picks k by silhouette. ``previous`` (the current spaces, per head) fixes which
    head each role goes to. ``outlier_rule`` is ``Config.outlier_rule``; ``action_kinds`` is
    ``EnvSpec.action_kinds`` (required by ``authors``).
    """
    z = np.asarray(representations, dtype=np.float64)
    n = len(z)
    if z.ndim != 2 or n < 2:
        raise ValueError(f"action_representations must be [n_actions>=2, d], got {z.shape}")
    if not np.isfinite(z).all():
        raise ValueError("action_representations contain NaN or infinite values")
    # The worker (from JSON) and scripts may pass the plain string.
    outlier_rule = decode_choice(OutlierRule, "outlier_rule", outlier_rule)
    kinds = [ActionKind(kind) for kind in action_kinds]
    if kinds and len(kinds) != n:
        raise ValueError(f"action_kinds has {len(kinds)} entries for {n} actions")
    if outlier_rule == OutlierRule.AUTHORS and not kinds:
        raise ValueError(
            "outlier_rule='authors' needs the env's action kinds, and this env has none"
        )
    noop = [a for a, kind in enumerate(kinds) if kind == ActionKind.NOOP]
    clustered = [a for a in range(n) if a not in noop]
    if k > len(clustered):
        raise ValueError(f"k={k} is larger than the number of actions clustered ({len(clustered)})")
    zc = z[clustered]
    requested_k, k = k, k or _choose_k(zc, seed)
    rule: Callable[[list[list[int]]], dict[int, list[int]]]
    if outlier_rule == OutlierRule.AUTHORS:
        rule, target = partial(authors_roles, kinds=kinds), MIN_ROLES
    else:
        rule, target = paper_roles, k if outlier_rule == OutlierRule.GROW_K else 0
    raw, inertia = _grow_k(
        zc, k, seed, lambda labels: len(rule(_clusters(labels, clustered))), target
    )
    clusters = _clusters(raw, clustered)
    by_cluster = rule(clusters)
    roles = list(by_cluster.values()) or [list(range(n))]
    covered = set().union(*roles)
    spare = [a for a in range(n) if a not in covered]  # noop, and actions no kept role holds
    roles = [sorted(set(r) | set(spare)) for r in roles]
    slots = place_on_heads(roles, previous or [], requested_k or AUTO_MAX_ROLES)
    head_of_role = {i: j for j, i in enumerate(slots) if i is not None}
    label = {c: head_of_role[i] for i, c in enumerate(by_cluster)}
    unplaced = [c for c in range(len(clusters)) if c not in label]
    label |= {c: len(slots) + extra for extra, c in enumerate(unplaced)}
    labels = np.full(n, len(slots) + len(unplaced), dtype=np.int64)  # no-op's, if left out
    for c, members in enumerate(clusters):
        labels[members] = label[c]
    spaces = [roles[i] if i is not None else [] for i in slots]
    return RoleFit(spaces, labels, _silhouette(zc, raw), inertia)


def random_role_action_spaces(sizes: list[int], n_actions: int, seed: int) -> list[list[int]]:
    """The ``random_spaces`` ablation: random spaces of the given sizes covering every action."""
    rng = np.random.default_rng(seed)
    spaces: list[set[int]] = [set() for _ in sizes]
    for a in rng.permutation(n_actions).tolist():
        room = [size - len(s) for size, s in zip(sizes, spaces, strict=True)]
        spaces[int(np.argmax(room))].add(a)
    for size, space in zip(sizes, spaces, strict=True):
        others = [a for a in range(n_actions) if a not in space]
        space.update(rng.choice(others, size=max(0, size - len(space)), replace=False).tolist())
    return [sorted(s) for s in spaces]


class ClusteringUnavailable(RuntimeError):
    """The clusterer could not answer (e.g. the service is down); keep the current spaces."""


@dataclass(frozen=True)
class FitRequest:
    """One clustering job, as every clusterer (in-process, gRPC, service worker) takes it:
    the arguments of ``fit_role_action_spaces``."""

    representations: np.ndarray
    k: int
    seed: int
    previous: list[list[int]] | None = None
    outlier_rule: OutlierRule = OutlierRule.PAPER
    action_kinds: tuple[ActionKind, ...] = ()

    def run(self) -> RoleFit:
        return fit_role_action_spaces(
            self.representations,
            self.k,
            self.seed,
            self.previous,
            self.outlier_rule,
            self.action_kinds,
        )


class Clusterer(Protocol):
    """Where the learner gets role action spaces from: in-process or the gRPC service."""

    def fit(self, request: FitRequest) -> RoleFit: ...


class LocalClusterer:
    """Fits in this process; the default when no clustering service is configured."""

    def fit(self, request: FitRequest) -> RoleFit:
        return request.run()
