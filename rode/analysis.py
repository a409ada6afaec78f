"""Numbers behind the paper's figures, kept apart from the drawing so scripts can reuse them.

Seed aggregation (median and 25-75% band over seeds on a shared step grid), the labels that
group runs into curves, the 2-D PCA of action representations, and two adjusted Rand indices
that say whether z_a separates actions by effect: attacks by target unit type, and moves from
attacks.
"""

from __future__ import annotations

import warnings
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np

from rode.config import Ablation, Algo, Mixer, OutlierRule, keeps_algo_preset

TARGET_PREFIXES = ("attack:", "heal:")


def target_type(label: str) -> str | None:
    """The unit type an attack or heal action aims at ("attack:zealot" -> "zealot")."""
    for prefix in TARGET_PREFIXES:
        if label.startswith(prefix):
            return label[len(prefix) :]
    return None


def _kmeans_ari(z: np.ndarray, truth: Sequence[Any]) -> float:
    """ARI between k-means of ``z`` (k = distinct truths) and ``truth``."""
    from sklearn.cluster import KMeans
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.metrics import adjusted_rand_score

    k = len(set(truth))
    with warnings.catch_warnings():
        # Identical representations (e.g. before the encoder trains) give fewer distinct
        # clusters than k; the ARI is still defined and says exactly that.
        warnings.simplefilter("ignore", ConvergenceWarning)
        clusters = KMeans(n_clusters=k, n_init=10, random_state=0).fit_predict(z)
    return float(adjusted_rand_score(list(truth), clusters))


def attack_type_ari(action_repr: Sequence[Sequence[float]], labels: Sequence[str]) -> float | None:
    """How well k-means on the attack actions' z_a recovers their target unit types.

    None when the attacks aim at fewer than two types (nothing to separate).
    """
    z = np.asarray(action_repr, dtype=float)
    attacks = [(a, t) for a, label in enumerate(labels) if (t := target_type(label)) is not None]
    if len({t for _, t in attacks}) < 2:
        return None
    return _kmeans_ari(z[[a for a, _ in attacks]], [t for _, t in attacks])


def moves_attacks_ari(
    action_repr: Sequence[Sequence[float]], labels: Sequence[str]
) -> float | None:
    """How well 2-means on every non-noop z_a splits move/stop actions from attack actions.

    None when one of the two sides is empty.
    """
    z = np.asarray(action_repr, dtype=float)
    kept = [a for a, label in enumerate(labels) if label != "noop"]
    is_attack = [target_type(labels[a]) is not None for a in kept]
    if all(is_attack) or not any(is_attack):
        return None
    return _kmeans_ari(z[kept], is_attack)


def pca_2d(z: np.ndarray) -> np.ndarray:
    """[n, 2] projection on the first two principal axes (second axis 0 when d or n is 1)."""
    centred = z - z.mean(0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    if vt.shape[0] >= 2:
        return centred @ vt[:2].T
    return np.c_[centred @ vt[:1].T, np.zeros(len(z))]


def series(rows: Sequence[dict[str, Any]], key: str) -> tuple[np.ndarray, np.ndarray]:
    """(env_steps, value) of the rows that have ``key``, sorted by step; a step logged twice
    keeps its last value, so np.interp gets increasing x."""
    by_step = {int(r["env_steps"]): float(r[key]) for r in rows if r.get(key) is not None}
    steps = np.array(sorted(by_step), dtype=float)
    return steps, np.array([by_step[int(s)] for s in steps], dtype=float)


def seed_band(curves: Sequence[tuple[np.ndarray, np.ndarray]]) -> dict[str, np.ndarray]:
    """Median and 25/75th percentiles across seeds (the paper's curves and shaded band).

    Seeds log at different steps, so each is linearly interpolated onto the union of their
    step grids, cut to the range every seed covers (no extrapolation past a seed's end).
    """
    if not curves or any(len(x) == 0 for x, _ in curves):
        raise ValueError("seed_band needs at least one curve, each with at least one point")
    lo = max(float(x[0]) for x, _ in curves)
    hi = min(float(x[-1]) for x, _ in curves)
    grid = np.unique(np.concatenate([x for x, _ in curves]))
    grid = grid[(grid >= lo) & (grid <= hi)]
    ys = np.stack([np.interp(grid, x, y) for x, y in curves])
    q25, median, q75 = np.percentile(ys, [25, 50, 75], axis=0)
    return {"steps": grid, "median": median, "q25": q25, "q75": q75}


def role_shares(rows: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(env_steps, [T, n_roles] share of each role) of the rows that counted role picks."""
    pts = [(r["env_steps"], r["role_counts"]) for r in rows if r.get("role_counts")]
    if not pts:
        return np.array([]), np.zeros((0, 0))
    counts = np.array([p[1] for p in pts], dtype=float)
    return np.array([p[0] for p in pts]), counts / counts.sum(1, keepdims=True).clip(min=1)


def curve_labels(runs: Sequence[dict[str, Any]]) -> list[str]:
    """The curve each run (a run.json dict) belongs to within its map: the algorithm (RODE's
    with ``+<mixer>`` when its mixers are not QMIX's), plus the ablation when there is one,
    the outlier rule when it is not the paper's,
    ``c=<role_interval>`` when the role-based runs of that map use different intervals
    (QMIX and VDN have no roles, so no c), ROMA's mixer when it is not its official one-layer
    QMIX, ``first port`` for a QPLEX, ROMA or HSD run without its official code's preset
    (``rode.config.keeps_algo_preset``), and ``TD(lambda)`` when the targets are not
    1-step."""
    intervals: dict[str, set[int]] = defaultdict(set)
    for run in runs:
        if run["algo"] == Algo.RODE:
            intervals[run["map"]].add(int(run["config"]["role_interval"]))
    labels = []
    for run in runs:
        label = run["algo"]
        mixer = run["config"].get("mixer", Mixer.QMIX)
        if run["algo"] == Algo.RODE and mixer != Mixer.QMIX:
            label += f"+{mixer}"
        if run.get("ablation", Ablation.NONE) != Ablation.NONE:
            label += f"/{run['ablation']}"
        rule = run["config"].get("outlier_rule", OutlierRule.PAPER)
        if run["algo"] == Algo.RODE and rule != OutlierRule.PAPER:
            label += f" {rule}"
        if run["algo"] == Algo.RODE and len(intervals[run["map"]]) > 1:
            label += f" c={run['config']['role_interval']}"
        if run["algo"] == Algo.ROMA and run["config"].get("roma_hypernet_layers", 1) != 1:
            label += " 2-layer mixer"
        if not keeps_algo_preset(Algo(run["algo"]), run["map"], run["config"]):
            label += " first port"
        if run["config"].get("td_lambda", 0):
            label += f" TD({run['config']['td_lambda']:g})"
        labels.append(label)
    return labels
