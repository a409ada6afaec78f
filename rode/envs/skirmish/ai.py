"""The enemy's scripted AI, standing in for SC2's built-in AI in SMAC.

Enemies attack-move toward the allies' spawn. Each step a unit keeps its target while that
target is alive and within leash range; otherwise it takes the nearest ally in scan range,
preferring allies that are attacking it (so kiting draws pursuit). Scan range is measured
centre to centre, so an enemy acquires a target slightly inside its weapon reach. Banelings
scan further and pick the ally with the most company in burst range. Enemies march in their
spawn formation; once at the attack point they hunt the nearest ally anywhere. An enemy
medivac heals the most damaged biological unit near it and otherwise follows its army.

Enemy ground units split away from an ally baneling that is attacking within SPLIT_RADIUS,
as SC2 players split against banelings. Without it a random policy wins bane_vs_bane 75% of
the time: the enemy marches clumped onto the allies' banelings, so any baneling that attacks
at all bursts several zerglings (benchmarks/skirmish_calibration.py).
"""

from __future__ import annotations

import numpy as np

from rode.envs.skirmish.core import ATTACK, HEAL, MOVE, Battles
from rode.envs.skirmish.maps import SIGHT_RANGE

LEASH = 2.0  # extra distance beyond scan range before a target is dropped
ARRIVED = 3.0  # distance to the attack point at which the enemy starts to hunt
ATTACKER_BONUS = 100.0  # score advantage of an ally that is attacking this unit
CLUSTER_RADIUS = 2.2  # baneling burst radius: how "crowded" a target is
CROWD_BONUS = 1.0  # distance a baneling will trade for one more unit in its burst
SPLIT_RADIUS = 3.5  # an attacking ally baneling this close makes enemy ground units run
SPLIT_STEP = 3.0  # how far away from that baneling they run before reconsidering


def enemy_orders(bt: Battles) -> None:
    """Write this step's orders for every enemy unit into ``bt`` (vectorised over [B, E])."""
    A, E = bt.A, bt.E
    pa, pe = bt.pos[:, :A], bt.pos[:, A:]
    rel = pa[:, None, :, :] - pe[:, :, None, :]  # [B, E, A, 2]
    centre = np.sqrt(rel[..., 0] ** 2 + rel[..., 1] ** 2)
    edge = centre - bt.radius[A:][None, :, None] - bt.radius[:A][None, None, :]

    valid = bt.alive[:, None, :A] & bt.can_hit[A:, :A][None]  # [B, E, A]
    ally_attacks = (bt.kind[:, :A] == ATTACK) & bt.alive[:, :A]
    attacked_by = ally_attacks[:, None, :] & (
        bt.target[:, None, :A] == (A + np.arange(E))[None, :, None]
    )
    scan = bt.scan[A:][None, :, None]
    to_point = bt.enemy_goal[None] - pe
    arrived = np.sqrt(to_point[..., 0] ** 2 + to_point[..., 1] ** 2) < ARRIVED

    cand = valid & ((centre <= scan) | attacked_by | arrived[..., None])
    score = edge - ATTACKER_BONUS * attacked_by
    if bt.bane_idx.size:  # banelings go for the ally with the most company in burst range
        kam = bt.is_kamikaze[A:]
        if kam.any():
            pa_ = bt.pos[:, :A]
            gap = np.sqrt(((pa_[:, :, None, :] - pa_[:, None, :, :]) ** 2).sum(-1))
            crowd = ((gap <= CLUSTER_RADIUS) & bt.alive[:, None, :A]).sum(-1)  # [B, A]
            score = np.where(kam[None, :, None], edge - CROWD_BONUS * crowd[:, None, :], score)
    score = np.where(cand, score, np.inf)
    best = score.argmin(axis=-1)
    found = np.isfinite(score.min(axis=-1))

    cur = bt.target[:, A:]
    cur_ally = np.clip(cur, 0, A - 1)
    b = np.arange(bt.B)[:, None]
    e = np.arange(E)[None, :]
    keep = (
        (bt.kind[:, A:] == ATTACK)
        & (cur < A)
        & valid[b, e, cur_ally]
        & (edge[b, e, cur_ally] <= bt.scan[A:][None, :] + LEASH)
    )
    engage = keep | found
    kind = np.where(engage, ATTACK, MOVE)
    tgt = np.where(keep, cur, np.where(found, best, A + np.arange(E)[None, :]))
    goal = np.broadcast_to(bt.enemy_goal, pe.shape)
    if bt.is_medivac[A:].any():
        kind, tgt, goal = _medivac_orders(bt, kind, tgt, goal)
    if bt.is_kamikaze[:A].any():
        kind, tgt, goal = _split_from_banelings(bt, rel, centre, kind, tgt, goal)

    bt.kind[:, A:] = kind
    bt.target[:, A:] = tgt
    bt.goal[:, A:] = goal


def _medivac_orders(
    bt: Battles, kind: np.ndarray, tgt: np.ndarray, goal: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Enemy medivacs: heal the lowest-hp damaged bio unit in sight, else follow the army."""
    A = bt.A
    pe = bt.pos[:, A:]
    rel = pe[:, None, :, :] - pe[:, :, None, :]  # [B, E(medic), E(patient), 2]
    dist = np.sqrt(rel[..., 0] ** 2 + rel[..., 1] ** 2)
    hp, hp_max = bt.hp[:, A:], bt.hp_max[A:]
    patient = bt.alive[:, A:] & bt.is_bio[A:][None, :] & (hp < hp_max[None, :])
    ok = patient[:, None, :] & (dist <= SIGHT_RANGE)
    frac = np.where(ok, hp[:, None, :] / hp_max[None, None, :], np.inf)
    best = frac.argmin(axis=-1)
    found = np.isfinite(frac.min(axis=-1))
    med = bt.is_medivac[A:][None, :]
    fighters = bt.alive[:, A:] & ~bt.is_medivac[A:][None, :]
    count = np.maximum(fighters.sum(axis=1, keepdims=True), 1)
    centroid = (pe * fighters[..., None]).sum(axis=1, keepdims=True) / count[..., None]
    heal_now = med & found
    kind = np.where(med, np.where(found, HEAL, MOVE), kind)
    tgt = np.where(heal_now, A + best, np.where(med, A + np.arange(bt.E)[None, :], tgt))
    goal = np.where(med[..., None], np.broadcast_to(centroid, pe.shape), goal)
    return kind, tgt, goal


def _split_from_banelings(
    bt: Battles,
    rel: np.ndarray,
    centre: np.ndarray,
    kind: np.ndarray,
    tgt: np.ndarray,
    goal: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Enemy ground units move straight away from the nearest attacking ally baneling."""
    A = bt.A
    threat = bt.alive[:, :A] & bt.is_kamikaze[:A][None] & (bt.kind[:, :A] == ATTACK)
    dist = np.where(threat[:, None, :], centre, np.inf)  # [B, E, A]
    nearest = dist.argmin(axis=-1)
    runs = (dist.min(axis=-1) < SPLIT_RADIUS) & ~(bt.is_kamikaze | bt.is_air)[A:][None]
    if not runs.any():
        return kind, tgt, goal
    toward = np.take_along_axis(rel, nearest[..., None, None], axis=2)[:, :, 0]  # [B, E, 2]
    away = -toward / np.maximum(np.linalg.norm(toward, axis=-1, keepdims=True), 1e-9)
    flee_to = bt.pos[:, A:] + SPLIT_STEP * away
    kind = np.where(runs, MOVE, kind)
    tgt = np.where(runs, A + np.arange(bt.E)[None, :], tgt)
    goal = np.where(runs[..., None], flee_to, goal)
    return kind, tgt, goal
