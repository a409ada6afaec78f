"""SMAC's ``StarCraft2Env`` interface over one skirmish battle, for pymarl / EPyMARL runners.

pymarl (the authors' code) and EPyMARL drive an env through SMAC's methods: ``reset()``, then
``get_state``/``get_avail_actions``/``get_obs`` and ``step(actions) -> (reward, terminated,
info)`` until ``terminated``, then the same getters once more for the last transition. The
sizes already equal SMAC's on every map, so this class only maps that call pattern onto
``SkirmishBatchedEnv`` with ``num_envs=1``.

Two differences from the batched env follow from SMAC's contract: a finished battle stays
visible (its post-step view, ``StepBatch.final_*``) until ``reset()``, and it cannot be stepped
again. The batched env has already begun the next battle at that point, so ``reset()`` after a
finished battle takes that one instead of drawing another: same seed, same battles and rewards
as the batched env stepped with the same actions.

Skirmish treats the episode limit as a truncation (it bootstraps), which is SMAC's
``continuing_episode=True``; so ``info["episode_limit"]`` is set whenever the limit ends an
episode, and pymarl's runner stores such a step as not terminated.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, SupportsInt

import numpy as np

from rode.envs.base import StepBatch
from rode.envs.skirmish.batched import make_batched


class StarCraft2Env:
    """``StarCraft2Env(map_name, seed=None, **options)``; ``options`` are skirmish's
    (``obs_last_action``, ``state_last_action``, ``obs_allies``, ``obs_enemies``).

    ``seed=None`` draws one, as SMAC lets the game pick; ``seed()`` returns it either way so
    that a run can be repeated.
    """

    def __init__(self, map_name: str = "8m", seed: int | None = None, **options: Any) -> None:
        self._seed = int(np.random.default_rng().integers(2**63)) if seed is None else seed
        self._env = make_batched(map_name, 1, self._seed, **options)
        m = self._env.map
        self.map_name = map_name
        self.n_agents = m.n_agents
        self.n_enemies = m.n_enemies
        self.n_actions = m.n_actions
        self.episode_limit = m.episode_limit
        self.battles_won = 0
        self.battles_game = 0
        self.timeouts = 0
        # What the getters report: the running battle, or a finished one's post-step view.
        self._view: StepBatch | None = None
        # Set once a battle ends: the batch whose ``obs``/``state``/... begin the next one.
        self._next: StepBatch | None = None

    # -- episode ----------------------------------------------------------------------------
    def reset(self) -> tuple[list[np.ndarray], np.ndarray]:
        """Begin a battle; returns (obs, state) as SMAC does (pymarl's runner ignores it)."""
        self._view = self._next if self._next is not None else self._env.reset()
        self._next = None
        return self.get_obs(), self.get_state()

    def step(self, actions: Iterable[SupportsInt]) -> tuple[float, bool, dict[str, bool]]:
        """One step of the battle; unavailable actions raise ValueError (SMAC asserts)."""
        if self._view is None or self._next is not None:
            raise RuntimeError(f"{self.map_name}: no battle running; call reset() first")
        b = self._env.step(np.array([[int(a) for a in actions]], dtype=np.int64))
        terminated = bool(b.done[0])
        info = {"battle_won": bool(b.battle_won[0])}
        if b.truncated[0]:
            info["episode_limit"] = True
            self.timeouts += 1
        if terminated:
            self.battles_game += 1
            self.battles_won += int(info["battle_won"])
            self._view, self._next = b.final_view(), b
        else:
            self._view = b
        return float(b.reward[0]), terminated, info

    # -- observations -----------------------------------------------------------------------
    def get_obs(self) -> list[np.ndarray]:
        return [self.get_obs_agent(i) for i in range(self.n_agents)]

    def get_obs_agent(self, agent_id: int) -> np.ndarray:
        return self._current().obs[0, agent_id].copy()

    def get_obs_size(self) -> int:
        return self._env.spec.obs_dim

    def get_state(self) -> np.ndarray:
        return self._current().state[0].copy()

    def get_state_size(self) -> int:
        return self._env.spec.state_dim

    def get_avail_actions(self) -> list[list[int]]:
        return [self.get_avail_agent_actions(i) for i in range(self.n_agents)]

    def get_avail_agent_actions(self, agent_id: int) -> list[int]:
        """SMAC's 0/1 list: only the no-op for a dead unit."""
        return self._current().avail[0, agent_id].astype(int).tolist()

    def get_total_actions(self) -> int:
        return self.n_actions

    def get_env_info(self) -> dict[str, int]:
        """What pymarl's ``run.py`` reads to build its buffers and networks."""
        return {
            "state_shape": self.get_state_size(),
            "obs_shape": self.get_obs_size(),
            "n_actions": self.get_total_actions(),
            "n_agents": self.n_agents,
            "episode_limit": self.episode_limit,
        }

    # -- bookkeeping ------------------------------------------------------------------------
    def get_stats(self) -> dict[str, float]:
        """SMAC's keys; there are no game restarts to count, and no battles means a 0 win rate."""
        return {
            "battles_won": self.battles_won,
            "battles_game": self.battles_game,
            "battles_draw": self.timeouts,
            "win_rate": self.battles_won / self.battles_game if self.battles_game else 0.0,
            "timeouts": self.timeouts,
            "restarts": 0,
        }

    def seed(self) -> int:
        return self._seed

    def save_replay(self) -> None:
        """No SC2 replay exists; ``rode plot --render`` draws skirmish episodes instead."""
        raise NotImplementedError(
            "skirmish writes no SC2 replays; `rode plot RUN_DIR --render` draws an episode"
        )

    def close(self) -> None:
        self._env.close()

    def _current(self) -> StepBatch:
        if self._view is None:
            raise RuntimeError(f"{self.map_name}: call reset() before reading the battle")
        return self._view


__all__ = ["StarCraft2Env"]
