"""Semantics of the batched skirmish env: masks, reward, dynamics, ids, resets, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from rode.envs.base import StepBatch
from rode.envs.skirmish import make_batched
from rode.envs.skirmish.policies import focus_fire, random_legal

FAR = np.array([30.0, 22.0])  # a walkable corner of the "simple" strip, out of everyone's sight


def _park(env, units, where=FAR) -> None:
    """Move units out of the way (all envs)."""
    env.core.pos[:, units] = where


def test_determinism_for_a_seed() -> None:
    def rollout(seed: int) -> list[StepBatch]:
        env = make_batched("3s5z", 3, seed)
        rng = np.random.default_rng(7)
        out = [env.reset()]
        for _ in range(40):
            out.append(env.step(random_legal(out[-1].avail, rng)))
        return out

    a, b = rollout(1), rollout(1)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.obs, y.obs)
        np.testing.assert_array_equal(x.state, y.state)
        np.testing.assert_array_equal(x.reward, y.reward)
        np.testing.assert_array_equal(x.done, y.done)
    c = rollout(2)
    assert not np.array_equal(a[0].state, c[0].state)


def test_dead_units_only_noop() -> None:
    env = make_batched("3m", 2, 0)
    env.reset()
    env.core.alive[1, 0] = False
    env.core.hp[1, 0] = 0.0
    sb = env.refresh()
    assert sb.avail[1, 0].tolist() == [True] + [False] * 8
    assert not sb.avail[1, 1, 0] and sb.avail[1, 1, 1]
    assert not sb.avail[0, 0, 0]
    assert not sb.obs[1, 0].any()  # a dead agent sees nothing
    with pytest.raises(ValueError, match=r"env 1, agent 0: action 1 is not available"):
        env.step(np.ones((2, 3), dtype=np.int64))


def test_attack_only_in_shoot_range() -> None:
    env = make_batched("3m", 1, 0)
    env.reset()
    c = env.core
    c.pos[0, 0] = (10.0, 16.0)
    c.pos[0, 1:3] = (10.0, 12.0), (10.0, 20.0)
    c.pos[0, 3] = (15.9, 16.0)  # enemy 0 at 5.9
    c.pos[0, 4] = (16.1, 16.0)  # enemy 1 at 6.1
    c.pos[0, 5] = (10.0, 24.5 - 0.6)  # enemy 2 beyond range (7.9), in sight
    sb = env.refresh()
    assert sb.avail[0, 0, 6] and not sb.avail[0, 0, 7] and not sb.avail[0, 0, 8]
    # attackable flag in the observation mirrors the mask
    fe = 5
    assert sb.obs[0, 0, 4] == 1.0 and sb.obs[0, 0, 4 + fe] == 0.0


def test_moves_blocked_by_terrain() -> None:
    env = make_batched("3m", 1, 0)  # walkable strip 8 <= y < 24
    env.reset()
    env.core.pos[0, 0] = (16.0, 8.6)
    _park(env, [3, 4, 5])
    sb = env.refresh()
    assert not sb.avail[0, 0, 3]  # south is a wall
    assert sb.avail[0, 0, 2] and sb.avail[0, 0, 4] and sb.avail[0, 0, 5]
    # moving into the wall via dynamics is impossible too: order south-moves anyway (unchecked)
    for _ in range(5):
        env._step(np.array([[3, 1, 1]]))
        assert env.core.pos[0, 0, 1] >= 8.0

    cor = make_batched("corridor", 1, 0)
    cor.reset()
    cor.core.pos[0, 0] = (25.0, 30.3)  # top row of the corridor's upper room
    sb = cor.refresh()
    assert not sb.avail[0, 0, 2] and sb.avail[0, 0, 3]


def test_corridor_units_path_through_choke() -> None:
    env = make_batched("corridor", 1, 0)
    env.reset()
    c = env.core
    c.alive[0, 1:] = False  # one zealot, walking to the lower room via the choke
    c.hp[0, 1:] = 0.0
    c.kind[0, 0] = 1
    c.goal[0, 0] = (6.0, 6.0)
    start = c.pos[0, 0].copy()
    for _ in range(30):
        c.advance()
    assert np.linalg.norm(c.pos[0, 0] - (6.0, 6.0)) < 1.0, (start, c.pos[0, 0])


def test_reward_scale_and_sum() -> None:
    env = make_batched("3m", 8, 3)
    sb = env.reset()
    c = env.core
    A = c.A
    total = c.hp_max[A:].sum()
    ret = np.zeros(8)
    won_returns: list[float] = []
    checked_mid = False
    for _ in range(60):
        sb = env.step(focus_fire(env, sb.avail))
        ret += sb.reward
        live = ~sb.done
        if live.any() and not checked_mid:
            b = int(np.flatnonzero(live)[0])
            kills = int((~c.alive[b, A:]).sum())
            damage = total - c.hp[b, A:].sum()
            assert ret[b] * env.reward_scale == pytest.approx(damage + 10 * kills, rel=1e-5)
            checked_mid = damage > 0
        for b in np.flatnonzero(sb.done):
            if sb.battle_won[b]:
                won_returns.append(float(ret[b]))
                # damage + kills + win = everything there is: exactly the cap of 20
                assert ret[b] * env.reward_scale == pytest.approx(total + 30 + 200, rel=1e-5)
            ret[b] = 0
        if won_returns and checked_mid:
            break
    assert won_returns and checked_mid
    assert max(won_returns) <= 20.0 + 1e-4


def test_attack_j_hits_enemy_j_and_ids_stay_fixed() -> None:
    env = make_batched("2s3z", 2, 0)
    types = list(env.map.enemy_types)
    assert types == sorted(types)
    spawns = []
    for _ in range(3):
        env.reset()
        spawns.append(env.core.pos[:, env.core.A :].copy())
    template = env.map.enemy_spawn
    for s in spawns:
        assert np.abs(s - template[None]).max() <= 0.31  # jitter only: ids never reshuffle
    c = env.core
    A = c.A
    c.pos[0, :A] = [(10.0, 14.0 + i) for i in range(A)]
    c.pos[0, A:] = [(14.0, 14.0 + i) for i in range(c.E)]
    sb = env.refresh()
    hp0 = (c.hp + c.shield)[0, A:].copy()
    j = 3
    actions = np.ones((2, A), dtype=np.int64)
    actions[0, :2] = 6 + j  # the two stalkers shoot enemy 3
    env.step(np.where(sb.avail[np.arange(2)[:, None], np.arange(A), actions], actions, 1))
    lost = hp0 - (c.hp + c.shield)[0, A:]
    assert lost[j] > 0
    # enemies get hit only where allies fought back; the stalkers' target took the most
    assert lost.argmax() == j


def test_medivac_heals() -> None:
    env = make_batched("MMM2", 1, 0)
    env.reset()
    c = env.core
    A = c.A
    med = int(np.flatnonzero(c.is_medivac[:A])[0])
    patient = 3
    assert env.map.ally_types[patient] == "marine"
    _park(env, np.arange(A, c.N))
    c.pos[0, patient] = (10.0, 16.0)
    c.pos[0, med] = (11.0, 16.0)
    c.hp[0, patient] = 10.0
    sb = env.refresh()
    assert sb.avail[0, med, 6 + patient]
    assert not sb.avail[0, med, 6 + med]  # medivacs cannot heal medivacs
    energy = c.energy[0, med]
    actions = np.ones((1, A), dtype=np.int64)
    actions[0, med] = 6 + patient
    env.step(actions)
    assert c.hp[0, patient] == pytest.approx(10.0 + 9.0 * 0.5, abs=0.01)
    assert c.energy[0, med] < energy


def test_colossus_line_splash_hits_several() -> None:
    env = make_batched("1c3s5z", 1, 0)
    env.reset()
    c = env.core
    A = c.A
    assert env.map.ally_types[0] == "colossus"
    zealots = [i for i in range(A, c.N) if env.map.enemy_types[i - A] == "zealot"][:3]
    _park(env, [i for i in range(1, c.N) if i not in zealots], FAR)
    c.pos[0, 0] = (10.0, 16.0)
    for k, z in enumerate(zealots):
        c.pos[0, z] = (16.0, 16.0 + 1.05 * (k - 1))  # a line across the beam
    sb = env.refresh()
    target = zealots[1] - A
    actions = np.ones((1, A), dtype=np.int64)
    actions[0, 0] = 6 + target
    assert sb.avail[0, 0, 6 + target]
    before = c.shield[0, zealots].copy()
    env.step(actions)
    hit = before - c.shield[0, zealots]
    assert (hit > 0).sum() == 3  # the target and both neighbours
    # another enemy far off the line is untouched
    assert c.shield[0, [i for i in range(A, c.N) if i not in zealots]].min() > 0


def test_baneling_burst_hits_several_and_kills_itself() -> None:
    env = make_batched("bane_vs_bane", 1, 0)
    env.reset()
    c = env.core
    A = c.A
    bane, reserve = 0, 4
    assert env.map.ally_types[bane] == "baneling"
    assert env.map.ally_types[reserve] == "zergling"
    lings = [i for i in range(A, c.N) if env.map.enemy_types[i - A] == "zergling"][:4]
    others = [i for i in range(1, c.N) if i not in lings and i != reserve]
    c.alive[0, others] = False
    c.hp[0, others] = 0.0
    c.pos[0, reserve] = (16.0, 25.5)  # a survivor far away so the battle can be won
    c.pos[0, bane] = (15.2, 16.0)  # in contact: it bursts before the zerglings can split
    for k, z in enumerate(lings):
        c.pos[0, z] = (16.0 + 0.8 * (k % 2), 15.6 + 0.8 * (k // 2))
    sb = env.refresh()
    actions = np.zeros((1, A), dtype=np.int64)
    actions[0, reserve] = 1
    actions[0, bane] = 6 + (lings[0] - A)
    assert sb.avail[0, bane, actions[0, bane]]
    sb = env.step(actions)
    # 16 (+19 vs light) in a 2.2 radius kills all four 35-hp zerglings; the baneling is spent
    assert sb.terminated[0] and sb.battle_won[0]
    assert not sb.final_alive[0, bane] and sb.final_alive[0, reserve]
    assert sb.reward[0] * env.reward_scale > 4 * 35


def test_enemy_splits_from_an_attacking_baneling_only() -> None:
    """An attacking ally baneling 3 away makes enemy zerglings run; an idle one does not."""
    env = make_batched("bane_vs_bane", 2, 0)
    env.reset()
    c = env.core
    A = c.A
    bane = 0
    ling = next(i for i in range(A, c.N) if env.map.enemy_types[i - A] == "zergling")
    others = [i for i in range(1, c.N) if i != ling]
    c.alive[:, others] = False
    c.hp[:, others] = 0.0
    c.pos[:, bane] = (16.0, 13.0)
    c.pos[:, ling] = (16.0, 16.0)
    sb = env.refresh()
    actions = np.zeros((2, A), dtype=np.int64)
    actions[0, bane] = 6 + (ling - A)  # env 0: attack the zergling
    actions[1, bane] = 1  # env 1: stop
    assert sb.avail[0, bane, actions[0, bane]]
    sb = env.step(actions)
    assert not sb.terminated.any() and c.alive[:, [bane, ling]].all()  # nobody burst
    gap = np.linalg.norm(c.pos[:, ling] - c.pos[:, bane], axis=-1)
    assert gap[0] > 3.0  # ran faster (4.13) than the baneling chased (3.15)
    assert gap[1] < 3.0  # attacked the idle baneling instead


def test_auto_reset_and_truncation() -> None:
    env = make_batched("2s_vs_1sc", 2, 0)  # allies that stop never reach the spine crawler
    sb = env.reset()
    stop = np.ones((2, 2), dtype=np.int64)
    for t in range(env.spec.episode_limit):
        sb = env.step(stop)
        if t < env.spec.episode_limit - 1:
            assert not sb.done.any()
    assert sb.truncated.all() and not sb.terminated.any() and not sb.battle_won.any()
    assert (env.core.t == 0).all()
    # obs/state are the new episode's, final_* the old one's (with last actions in the state)
    assert not np.array_equal(sb.state, sb.final_state)
    assert sb.state[:, -2 * env.spec.n_actions :].sum() == 0
    assert sb.final_state[:, -2 * env.spec.n_actions :].sum() == 4
    assert sb.reward.dtype == np.float32 and sb.obs.dtype == np.float32


def test_terminated_episode_resets_inside_step() -> None:
    env = make_batched("3m", 4, 1)
    sb = env.reset()
    for _ in range(60):
        sb = env.step(focus_fire(env, sb.avail))
        if sb.terminated.any():
            break
    b = int(np.flatnonzero(sb.terminated)[0])
    assert sb.alive[b].all()
    assert not sb.final_alive[b].all() or sb.battle_won[b]
    assert not np.array_equal(sb.obs[b], sb.final_obs[b])


def test_bad_actions() -> None:
    env = make_batched("3m", 2, 0)
    env.reset()
    with pytest.raises(ValueError, match=r"shape \(2, 3\)"):
        env.step(np.ones((2, 4), dtype=np.int64))
    with pytest.raises(ValueError, match=r"env 0, agent 0: action 0 is not available"):
        env.step(np.zeros((2, 3), dtype=np.int64))
    bad = np.ones((2, 3), dtype=np.int64)
    bad[1, 2] = 99
    with pytest.raises(ValueError, match=r"env 1, agent 2: action 99 is out of range"):
        env.step(bad)
    with pytest.raises(ValueError, match="integers"):
        env.step(np.ones((2, 3)))


def test_transfer_observation_sorted_by_distance() -> None:
    env = make_batched("corridor_2x", 1, 0, obs_allies=5, obs_enemies=24)
    sb = env.reset()
    assert sb.obs.shape == (1, 12, 156)
    c = env.core
    A = c.A
    c.pos[0, A:] = FAR + np.array([-10.0, 0.0])
    c.pos[0, A + 7] = c.pos[0, 0] + (3.0, 0.0)
    c.pos[0, A + 9] = c.pos[0, 0] + (0.0, 2.0)
    sb = env.refresh()
    fe = env.map.enemy_feat_size()
    d0 = sb.obs[0, 0, 4 + 1]
    d1 = sb.obs[0, 0, 4 + fe + 1]
    assert d0 == pytest.approx(2.0 / 9, abs=1e-5) and d1 == pytest.approx(3.0 / 9, abs=1e-5)


def test_random_policy_legal_on_big_map() -> None:
    env = make_batched("27m_vs_30m", 2, 0)
    rng = np.random.default_rng(0)
    sb = env.reset()
    for _ in range(10):
        sb = env.step(random_legal(sb.avail, rng))
    assert np.isfinite(sb.obs).all() and np.isfinite(sb.state).all()
