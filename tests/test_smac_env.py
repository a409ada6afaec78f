"""SMAC-style ``StarCraft2Env``: SMAC sizes, pymarl episode loop, lockstep with the batched env."""

from __future__ import annotations

import numpy as np
import pytest
from test_skirmish_maps import SMAC_SIZES

from rode.envs.skirmish import make_batched
from rode.envs.skirmish.policies import focus_fire
from rode.envs.smac import StarCraft2Env


@pytest.mark.parametrize("name", ["3m", "2s3z", "MMM2", "2c_vs_64zg", "27m_vs_30m"])
def test_sizes_are_smacs(name: str) -> None:
    env = StarCraft2Env(map_name=name, seed=0)
    n, n_actions, obs, state, limit = SMAC_SIZES[name]
    assert env.get_env_info() == {
        "state_shape": state,
        "obs_shape": obs,
        "n_actions": n_actions,
        "n_agents": n,
        "episode_limit": limit,
    }
    spec = make_batched(name, 1, 0).spec
    assert (env.n_agents, env.episode_limit, env.get_total_actions()) == (
        spec.n_agents,
        spec.episode_limit,
        spec.n_actions,
    )
    assert env.n_enemies == n_actions - 6
    obs0, state0 = env.reset()
    assert len(obs0) == n and all(o.shape == (obs,) and o.dtype == np.float32 for o in obs0)
    assert state0.shape == (state,) and state0.dtype == np.float32
    avail = env.get_avail_actions()
    assert avail == [env.get_avail_agent_actions(i) for i in range(n)]
    assert all(len(a) == n_actions and set(a) <= {0, 1} for a in avail)
    np.testing.assert_array_equal(np.stack(env.get_obs()), np.stack(obs0))
    np.testing.assert_array_equal(env.get_obs_agent(n - 1), obs0[n - 1])


@pytest.mark.parametrize("policy", ["random", "focus_fire"])
def test_pymarl_loop_matches_batched_env(policy: str) -> None:
    """pymarl's EpisodeRunner loop, stepped beside the batched env on the same seed."""
    env = StarCraft2Env(map_name="3m", seed=5)
    ref = make_batched("3m", 1, 5)
    sb = ref.reset()
    rng = np.random.default_rng(0)
    wins = 0
    for _ in range(4):
        env.reset()
        np.testing.assert_array_equal(np.stack(env.get_obs()), sb.obs[0])
        np.testing.assert_array_equal(env.get_state(), sb.state[0])
        terminated, ret, ret_ref, t = False, 0.0, 0.0, 0
        while not terminated:
            state, avail, obs = env.get_state(), env.get_avail_actions(), env.get_obs()
            assert len(obs) == env.n_agents and state.shape == (env.get_state_size(),)
            np.testing.assert_array_equal(np.asarray(avail, dtype=bool), sb.avail[0])
            if policy == "random":
                actions = [int(rng.choice(np.flatnonzero(a))) for a in avail]
            else:
                actions = focus_fire(ref, sb.avail)[0].tolist()
            reward, terminated, info = env.step(actions)
            sb = ref.step(np.array([actions]))
            t += 1
            ret += reward
            ret_ref += float(sb.reward[0])
            assert isinstance(reward, float) and isinstance(terminated, bool)
            assert reward == float(sb.reward[0]) and terminated == bool(sb.done[0])
            assert info["battle_won"] == bool(sb.battle_won[0])
            assert info.get("episode_limit", False) == bool(sb.truncated[0])
        # The finished battle stays visible until reset, as SMAC's runner expects.
        np.testing.assert_array_equal(np.stack(env.get_obs()), sb.final_obs[0])
        np.testing.assert_array_equal(env.get_state(), sb.final_state[0])
        assert env.get_avail_actions() == sb.final_avail[0].astype(int).tolist()
        with pytest.raises(RuntimeError, match="call reset"):
            env.step([1] * env.n_agents)
        assert ret == pytest.approx(ret_ref) and t <= env.episode_limit
        wins += info["battle_won"]
    stats = env.get_stats()
    assert stats["battles_game"] == 4 and stats["battles_won"] == wins
    assert stats["win_rate"] == wins / 4
    if policy == "focus_fire":
        assert wins > 0


def test_episode_limit_sets_info_and_stats() -> None:
    """Stalkers that only stop never reach the spine crawler: the limit ends the battle."""
    env = StarCraft2Env(map_name="2s_vs_1sc", seed=0)
    env.reset()
    steps, terminated = 0, False
    while not terminated:
        _, terminated, info = env.step([1] * env.n_agents)
        steps += 1
        assert info.get("episode_limit", False) == (steps == env.episode_limit)
    assert steps == env.episode_limit and info == {"battle_won": False, "episode_limit": True}
    assert env.get_stats()["timeouts"] == env.get_stats()["battles_draw"] == 1


def test_unavailable_action_and_early_calls_refused() -> None:
    env = StarCraft2Env(map_name="3m", seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        env.get_obs()
    with pytest.raises(RuntimeError, match="reset"):
        env.step([1, 1, 1])
    env.reset()
    with pytest.raises(ValueError, match="agent 0: action 0 is not available"):
        env.step([0, 1, 1])


def test_seed_repeats_battles() -> None:
    a, b = StarCraft2Env("8m", seed=3), StarCraft2Env("8m")
    assert a.seed() == 3 and isinstance(b.seed(), int)
    np.testing.assert_array_equal(a.reset()[1], StarCraft2Env("8m", seed=a.seed()).reset()[1])
    c = StarCraft2Env("8m", seed=b.seed())
    np.testing.assert_array_equal(b.reset()[1], c.reset()[1])


def test_wrong_map_and_option_refused() -> None:
    with pytest.raises(ValueError, match=r"^unknown map 'nope'; valid maps: 3m, ") as e:
        StarCraft2Env(map_name="nope")
    assert "\n" not in str(e.value)
    with pytest.raises(TypeError, match="unknown skirmish option"):
        StarCraft2Env(map_name="3m", difficulty="7")


def test_options_pass_through_and_replay_refused() -> None:
    env = StarCraft2Env(map_name="3m", seed=0, obs_last_action=True)
    assert env.get_obs_size() == make_batched("3m", 1, 0, obs_last_action=True).spec.obs_dim > 30
    with pytest.raises(NotImplementedError, match="rode plot"):
        env.save_replay()
    env.close()
