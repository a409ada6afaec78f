"""RLlib both ways: skirmish passes RLlib's env checker, and the PPO peer
(``benchmarks/rllib_peer.py``) trains on skirmish 3m, stops on its budget and continues from its
run dir; RODE trains on an RLlib ``MultiAgentEnv`` through ``rllib:`` names
(``rode.envs.rllib``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from gymnasium import spaces
from ray.rllib.env.multi_agent_env import MultiAgentEnv
from ray.rllib.utils.pre_checks.env import check_multiagent_environments

from rode.config import build_config, map_preset
from rode.envs.registry import UnknownEnvError, make_env
from rode.envs.rllib import RLlibParallelEnv, SkirmishMultiAgentEnv, register_skirmish_envs
from rode.local_trainer import LocalTrainer

SKIRMISH_3M = "rllib:rode.envs.rllib:SkirmishMultiAgentEnv:map_name=3m"


@pytest.mark.parametrize("map_name", ["3m", "2s3z", "3s5z_vs_3s6z"])
def test_rllib_env_checker_passes(map_name: str) -> None:
    env = SkirmishMultiAgentEnv({"map_name": map_name, "agent_id_input": True})
    check_multiagent_environments(env)
    obs, _ = env.reset(seed=1)
    space = env.observation_spaces[env.possible_agents[0]]
    assert set(obs) == set(env.possible_agents)
    assert all(space.contains(o) for o in obs.values())
    ids = np.stack([o["observations"][-len(obs) :] for o in obs.values()])
    np.testing.assert_array_equal(ids, np.eye(len(obs)))


def test_dead_agents_terminate_once_then_vanish() -> None:
    env = SkirmishMultiAgentEnv({"map_name": "3m"})
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    done: set[str] = set()
    for _ in range(env.episode_limit):
        acts = {a: int(rng.choice(np.flatnonzero(o["action_mask"]))) for a, o in obs.items()}
        obs, _, terms, truncs, infos = env.step({a: acts[a] for a in env.agents})
        assert not done & set(obs), "an agent that was done got another observation"
        done |= {a for a in obs if terms[a] or truncs[a]}
        assert set(obs) - done == set(env.agents)
        if terms["__all__"] or truncs["__all__"]:
            break
    assert not env.agents and "battle_won" in next(iter(infos.values()))
    assert env.state().shape == (48,)


class TwoAgentEnv(MultiAgentEnv):
    """Agent ``a`` (3 features, a mask of 3) lasts 3 steps, ``b`` (2 features, no mask) dies
    at step 1; no state(), and "__all__" alone ends the episode."""

    def __init__(self, config: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.possible_agents = ["a", "b"]
        self.observation_spaces = {
            "a": spaces.Dict(
                {
                    "observations": spaces.Box(-1, 1, (3,), np.float32),
                    "action_mask": spaces.Box(0, 1, (3,), np.float32),
                }
            ),
            "b": spaces.Box(-1, 1, (2,), np.float32),
        }
        self.action_spaces = {"a": spaces.Discrete(3), "b": spaces.Discrete(2)}
        self.max_cycles = 3

    def _obs(self, agents: list[str]) -> dict[str, Any]:
        full = {
            "a": {"observations": np.full(3, 0.5, np.float32), "action_mask": np.array([0, 1, 1])},
            "b": np.full(2, -0.5, np.float32),
        }
        return {k: full[k] for k in agents}

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[Any, Any], dict[Any, Any]]:
        self.t = 0
        return self._obs(["a", "b"]), {}

    def step(  # type: ignore[override]
        self, action_dict: dict[Any, Any]
    ) -> tuple[dict[Any, Any], dict[Any, Any], dict[Any, Any], dict[Any, Any], dict[Any, Any]]:
        self.t += 1
        live = ["a", "b"] if self.t == 1 else ["a"]
        terms = {"b": True} if self.t == 1 else {}
        end = self.t == 3
        return self._obs(live), dict.fromkeys(live, 1.0), terms | {"__all__": end}, {}, {}


def test_parallel_view_pads_and_concatenates_observations_as_state() -> None:
    env = RLlibParallelEnv(TwoAgentEnv())
    assert env.observation_space("a")["observation"].shape == (3,)
    obs, _ = env.reset(seed=0)
    assert set(obs["a"]) == {"observation", "action_mask"} and env.agents == ["a", "b"]
    np.testing.assert_array_equal(env.state(), [0.5, 0.5, 0.5, -0.5, -0.5, 0])
    _, rewards, terms, truncs, _ = env.step({"a": 1, "b": 0})
    assert terms == {"a": False, "b": True} and env.agents == ["a"]
    env.step({"a": 1})
    _, rewards, terms, truncs, _ = env.step({"a": 1})
    assert terms == {"a": True} and truncs == {"a": False} and rewards == {"a": 1.0}
    assert env.agents == []


def test_batched_env_from_an_rllib_name() -> None:
    env = make_env(SKIRMISH_3M, 2, seed=0)
    native = make_env("3m", 1, seed=0).spec
    s = env.spec
    assert (s.n_agents, s.obs_dim, s.state_dim, s.n_actions, s.episode_limit) == (
        native.n_agents,
        native.obs_dim,
        native.state_dim,
        native.n_actions,
        native.episode_limit,
    )
    b = env.reset()
    assert b.avail[:, :, 0].sum() == 0 and b.alive.all()  # live units never get the no-op
    for name in ("rllib:rode.envs.rllib", "rllib:no_such_module:Env", "rllib:rode.envs.rllib:X"):
        with pytest.raises(UnknownEnvError):
            make_env(name, 1, seed=0)
    with pytest.raises(UnknownEnvError, match="bad option"):
        make_env(SKIRMISH_3M + ",colour=red", 1, seed=0)


def test_rode_trains_on_an_rllib_env(tmp_path: Path) -> None:
    """A few hundred steps, past a role fit, so every part of RODE runs on the RLlib env."""
    sets = {
        "steps": 600,
        "num_envs": 4,
        "batch_size": 4,
        "samples_per_insert": 4.0,  # one update per episode
        "clustering_start_steps": 300,
        "eval_interval": 600,
        "eval_episodes": 2,
        "log_interval": 300,
    }
    config = build_config(SKIRMISH_3M, map_preset(SKIRMISH_3M), sets=sets)
    trainer = LocalTrainer(config, tmp_path, quiet=True, sink=lambda ckpt: "unsaved")
    final = trainer.run()
    assert final["env_steps"] >= 600 and trainer.learner.role_space_version == 1
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["test_battle_won_mean"] is not None


def test_the_ppo_peer_stops_on_its_budget_and_continues_from_its_run_dir(
    ray_session: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "benchmarks"))
    from rllib_peer import main

    assert "skirmish/3m" in register_skirmish_envs()  # the name the peer's PPOConfig uses
    monkeypatch.chdir(tmp_path)
    runs, out = Path("runs"), tmp_path / "peer.json"  # a relative run root, as users write it
    argv = ["--maps", "3m", "--steps", "400", "--batch", "200", "--epochs", "1", "--envs", "2"]
    argv += ["--eval-episodes", "2", "--run-root", str(runs), "--out", str(out)]
    run = runs / "ppo-3m-s0"
    assert main([*argv, "--hours", "1e-9"]) == 0  # one iteration, then the budget is spent
    progress = json.loads((run / "resume" / "progress.json").read_text())
    assert progress["env_steps"] == 200 and not (run / "result.json").exists()
    assert not out.exists()
    assert main(argv) == 0  # continued from the checkpoint: 200 more steps, not 400
    result = json.loads((run / "result.json").read_text())
    assert result["env_steps"] == 400 and not (run / "resume").exists()
    assert [(s["env_steps_from"], s["env_steps_to"]) for s in result["sittings"]] == [
        (0, 200),
        (200, 400),
    ]
    assert set(result["test_win_at"]) == {"80", "200", "400"}
    assert "| 3m | RLlib PPO |" in json.loads(out.read_text())["table"]
    assert main([*argv, "--lr", "0.001"]) == 2  # a finished run is not another's either


def test_the_ppo_peer_counts_its_batch_as_rllib_or_as_mappo_does(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """RLlib's counting by default; --minibatches N: --batch env steps x n_agents agent steps,
    split into N."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "benchmarks"))
    from rllib_peer import main_parser, ppo_config

    def config(*argv: str) -> tuple[int, int, str]:
        c = ppo_config(main_parser().parse_args(["--batch", "100", *argv]), "2s3z", 0)
        return c.train_batch_size_per_learner, c.minibatch_size, c.count_steps_by

    assert config() == (100, 100, "env_steps")
    assert config("--minibatches", "1") == (500, 500, "agent_steps")
    assert config("--minibatches", "2") == (500, 250, "agent_steps")
