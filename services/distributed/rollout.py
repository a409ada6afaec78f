"""Rollout workers: Ray actors that run ``rode.actor.Actor`` on B batched envs.

A worker pulls weights only when the learner's version advanced (the version comes back with
every insert), tags each episode with (actor id, incarnation, seq, policy version) and pushes
the episodes a ``collect`` finished to the replay learner in one call, whose ``insert`` blocks
while the learner is behind.
"""

from __future__ import annotations

import time
from typing import Any

import ray
import torch

from rode.actor import Actor
from rode.config import Config, apply
from rode.envs.registry import env_spec, make_env
from rode.evaluation import evaluate
from rode.networks import RodeNetworks
from rode.reporting import role_counts
from services.distributed import metrics

SEED_STRIDE = 1_000


class RolloutWorker:
    def __init__(
        self, config: dict[str, Any], learner: Any, actor_id: int, incarnation: int, run: str
    ) -> None:
        torch.set_num_threads(1)
        self.config = cfg = apply(Config(), config).validate()
        seed = cfg.seed + SEED_STRIDE * (actor_id + 1) + 97 * incarnation
        torch.manual_seed(seed)
        self.env = make_env(cfg.map, cfg.num_envs, seed, **cfg.env_options())
        self.networks = RodeNetworks(self.env.spec, cfg)
        self.actor = Actor(
            self.env,
            self.networks,
            cfg.role_interval,
            seed,
            actor_id,
            incarnation,
            lockstep=cfg.lockstep_envs,
        )
        self.learner = learner
        self.tags = {"map": cfg.map, "run": run}
        self.version = 0
        self.epsilon = cfg.epsilon_start
        self._pull()  # never produce with stale (initial) weights

    def _pull(self) -> None:
        reply = ray.get(self.learner.weights.remote(self.version))
        if reply is None:
            return
        version, (ref,), self.epsilon = reply
        self.networks.load_state_dict(ray.get(ref))
        self.version = self.actor.policy_version = version

    def collect(self, steps: int) -> dict[str, Any]:
        """Step every env ``steps`` times, then push the finished episodes in one insert (a
        round trip per finished step cost a fifth to a half of a worker's time)."""
        start, before = time.perf_counter(), self.actor.env_steps
        finished = [ep for _ in range(steps) for ep in self.actor.step(self.epsilon)]
        if finished:
            status = ray.get(self.learner.insert.remote(finished))
            self.epsilon = status["epsilon"]
            if status["version"] > self.version:
                self._pull()
        if finished and self.config.uses_roles:
            counts = role_counts(finished, self.networks.n_roles, self.config.role_interval)
            for role, count in enumerate(counts):
                if count:
                    tags = {**self.tags, "role": str(role)}
                    metrics.counter("rode_role_selections").inc(count, tags=tags)
        env_steps = self.actor.env_steps - before
        metrics.counter("rode_env_steps").inc(env_steps, tags=self.tags)
        return {
            "env_steps": env_steps,
            "episodes": len(finished),
            "seconds": time.perf_counter() - start,
            "version": self.version,
        }


class EvalWorker:
    """Greedy episodes on env instances of its own; never inserts into replay."""

    def __init__(self, config: dict[str, Any], learner: Any, run: str) -> None:
        torch.set_num_threads(1)
        self.config = apply(Config(), config).validate()
        spec = env_spec(self.config.map, **self.config.env_options())
        self.networks = RodeNetworks(spec, self.config)
        self.learner = learner
        self.tags = {"map": self.config.map, "run": run}

    def evaluate(self, episodes: int, seed: int) -> dict[str, float]:
        version, (ref,), _ = ray.get(self.learner.weights.remote(-1))
        self.networks.load_state_dict(ray.get(ref))
        result = evaluate(self.config.map, self.networks, self.config, episodes, seed)
        metrics.gauge("rode_test_win_rate").set(result["test_battle_won_mean"], tags=self.tags)
        metrics.gauge("rode_test_return").set(result["test_return_mean"], tags=self.tags)
        if result["test_overestimate"] is not None:  # None: no greedy episode ended
            gauge = metrics.gauge("rode_test_overestimate")
            gauge.set(result["test_overestimate"], tags=self.tags)
        return {**result, "test_version": version}
