"""Role action spaces: k-means on action representations (paper section 2.1).

Actions with similar effects get similar representations z_a, so clustering {z_a} factors the
action space. A cluster of a single action is an outlier and joins every other cluster, so no
role is left with one action. Unlike the authors' code nothing here knows SMAC's action indices.

Every move direction has an effect of its own, so plain k-means with the paper's k = 3 or 5
can spend all but one cluster on single moves, and the outlier rule then leaves one role with
every action (measured on MMM2 and 5m_vs_6m). ``outlier_rule="grow_k"`` (not the default)
keeps outliers from using up the role budget: k-means reruns with k+1, k+2, ... clusters until
k of them hold more than one action; the smallest such count wins, or the one with the most.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.optimize import linear_sum_assignment
from sklearn.cluster import KMeans
from sklearn.metrics import silhouette_score

from rode.config import OUTLIER_RULES


@dataclass(frozen=True)
class RoleFit:
    """The result of one clustering: ``roles[j]`` is the sorted action list of role j."""

    roles: list[list[int]]
    labels: np.ndarray  # [n_actions] cluster id of each action, after matching
    silhouette: float
    inertia: float


def _kmeans(z: np.ndarray, k: int, seed: int) -> tuple[np.ndarray, np.ndarray, float]:
    km = KMeans(n_clusters=k, n_init=10, random_state=seed).fit(z)
    return km.labels_.astype(np.int64), km.cluster_centers_, float(km.inertia_)


def _silhouette(z: np.ndarray, labels: np.ndarray) -> float:
    n_labels = len(np.unique(labels))
    if n_labels < 2 or n_labels >= len(z):
        return 0.0
    return float(silhouette_score(z, labels))


def _choose_k(z: np.ndarray, seed: int, k_max: int = 8) -> int:
    """``k: auto``: the k in 2..k_max with the best silhouette score."""
    best_k, best_score = 2, -np.inf
    for k in range(2, min(k_max, len(z) - 1) + 1):
        labels, _, _ = _kmeans(z, k, seed)
        score = _silhouette(z, labels)
        if score > best_score + 1e-9:
            best_k, best_score = k, score
    return best_k


def _multi_action_clusters(labels: np.ndarray) -> int:
    return int((np.bincount(labels) > 1).sum())


def _kmeans_roles(z: np.ndarray, k: int, seed: int) -> tuple[np.ndarray, float]:
    """k-means labels with k multi-action clusters (or as many as any count up to n-1 gives)."""
    labels, _, inertia = _kmeans(z, k, seed)
    best = (_multi_action_clusters(labels), labels, inertia)
    for clusters in range(k + 1, len(z)):
        if best[0] == k:
            break
        labels, _, inertia = _kmeans(z, clusters, seed)
        multi = _multi_action_clusters(labels)
        if best[0] < multi <= k:
            best = (multi, labels, inertia)
    return best[1], best[2]


def spaces_from_labels(labels: np.ndarray) -> list[list[int]]:
    """Clusters to role action spaces with the paper's outlier rule."""
    clusters = [np.flatnonzero(labels == c).tolist() for c in np.unique(labels)]
    outliers = [a for c in clusters if len(c) == 1 for a in c]
    roles = [c for c in clusters if len(c) > 1]
    if not roles:  # every action its own cluster: nothing to restrict
        return [sorted(outliers)]
    return [sorted(set(c) | set(outliers)) for c in roles]


def match_to_previous(roles: list[list[int]], previous: list[list[int]]) -> list[int]:
    """The order of ``roles`` that puts at slot j the role overlapping most with ``previous[j]``.

    Hungarian assignment on Jaccard overlap keeps role policy j attached to a similar action
    set across refits; roles beyond the previous count keep their relative order at the end.
    """
    if not previous:
        return list(range(len(roles)))
    overlap = np.array(
        [[len(set(r) & set(p)) / len(set(r) | set(p)) for p in previous] for r in roles]
    )
    rows, cols = linear_sum_assignment(-overlap)
    slot = dict(zip(rows.tolist(), cols.tolist(), strict=True))
    matched = sorted(slot, key=slot.__getitem__)
    return matched + [i for i in range(len(roles)) if i not in slot]


def fit_role_action_spaces(
    representations: np.ndarray,
    k: int,
    seed: int,
    previous: list[list[int]] | None = None,
    outlier_rule: str = "paper",
) -> RoleFit:
    """Cluster action representations [n_actions, d] into role action spaces.

    ``k == 0`` picks k by silhouette. ``previous`` (the current spaces) fixes the role order.
    ``outlier_rule`` is ``Config.outlier_rule``.
    ``labels[a]`` is the role an action's own cluster became; outliers get ids after the roles.
    """
    z = np.asarray(representations, dtype=np.float64)
    if z.ndim != 2 or len(z) < 2:
        raise ValueError(f"action_representations must be [n_actions>=2, d], got {z.shape}")
    if not np.isfinite(z).all():
        raise ValueError("action_representations contain NaN or infinite values")
    if k > len(z):
        raise ValueError(f"k={k} is larger than the number of actions ({len(z)})")
    if outlier_rule not in OUTLIER_RULES:
        raise ValueError(f"outlier_rule={outlier_rule!r}: must be one of {OUTLIER_RULES}")
    k = k or _choose_k(z, seed)
    if outlier_rule == "grow_k":
        raw, inertia = _kmeans_roles(z, k, seed)
    else:
        raw, _, inertia = _kmeans(z, k, seed)
    clusters = int(raw.max()) + 1
    sizes = np.bincount(raw, minlength=clusters)
    kept = [c for c in range(clusters) if sizes[c] > 1]
    roles = spaces_from_labels(raw)
    order = match_to_previous(roles, previous or [])
    new_id = {kept[i]: j for j, i in enumerate(order) if i < len(kept)}
    for c in range(clusters):
        new_id.setdefault(c, len(new_id))
    labels = np.array([new_id[c] for c in raw], dtype=np.int64)
    return RoleFit([roles[i] for i in order], labels, _silhouette(z, raw), inertia)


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
    outlier_rule: str = "paper"

    def run(self) -> RoleFit:
        return fit_role_action_spaces(
            self.representations, self.k, self.seed, self.previous, self.outlier_rule
        )


class Clusterer(Protocol):
    """Where the learner gets role action spaces from: in-process or the gRPC service."""

    def fit(self, request: FitRequest) -> RoleFit: ...


class LocalClusterer:
    """Fits in this process; the default when no clustering service is configured."""

    def fit(self, request: FitRequest) -> RoleFit:
        return request.run()
