"""Training in one process: actor -> episode buffer -> learner, with evaluation and logging.

This is the whole algorithm loop in one place. The distributed service runs the same Actor,
EpisodeBuffer and Learner in separate Ray actors; only the plumbing between them differs.
The learner is held to ``samples_per_insert`` (episodes sampled per episode collected; 32 is
the reference code's one 32-episode batch per episode).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rode.actor import Actor, run_episodes
from rode.checkpoint import Checkpoint
from rode.config import Config
from rode.envs.base import EnvSpec
from rode.envs.registry import make_env
from rode.episode_buffer import Episode, EpisodeBuffer
from rode.learner import Learner
from rode.networks import RodeNetworks
from rode.reporting import (
    RunRecord,
    append_row,
    role_counts,
    run_metadata,
    say,
    summarize,
    write_run_plots,
)
from rode.role_action_spaces import Clusterer
from rode.value_estimates import value_estimates

CheckpointSink = Callable[[Checkpoint], str]
EVAL_SEED_OFFSET = 100_003
PROGRESS_SECONDS = 10.0  # a progress line at least this often, between metrics rows


def play(
    map_name: str, networks: RodeNetworks, config: Config, episodes: int, seed: int
) -> list[Episode]:
    """Greedy play (epsilon 0 for roles and actions) on env instances of its own."""
    env = make_env(map_name, min(config.num_envs, episodes), seed, **config.env_options())
    try:
        actor = Actor(env, networks, config.role_interval, seed)
        return run_episodes(actor, episodes, epsilon=0.0)
    finally:
        env.close()


def evaluate(
    map_name: str, networks: RodeNetworks, config: Config, episodes: int, seed: int
) -> dict[str, float | None]:
    """Greedy results, and how far Q_tot was off the return that followed (a rising gap is
    the value divergence that precedes a collapse, rode.value_estimates)."""
    played = play(map_name, networks, config, episodes, seed)
    results = summarize(played) | value_estimates(networks, played, config.gamma)
    return {f"test_{k}": v for k, v in results.items()}


def directory_sink(root: Path) -> CheckpointSink:
    """The default without a registry: ``root/<env_steps>/`` plus a ``latest`` pointer file."""
    from rode.checkpoint import write_checkpoint

    def save(ckpt: Checkpoint) -> str:
        path = root / f"{ckpt.metadata['env_steps']:09d}"
        write_checkpoint(path, ckpt)
        (root / "latest").write_text(path.name)
        return str(path)

    return save


@dataclass
class _Window:
    """What happened since the last metrics row."""

    start_steps: int
    start_time: float = field(default_factory=time.perf_counter)
    episodes: list[Episode] = field(default_factory=list)
    losses: dict[str, list[float]] = field(default_factory=dict)

    def steps_per_s(self, env_steps: int) -> float:
        return (env_steps - self.start_steps) / max(time.perf_counter() - self.start_time, 1e-9)


@dataclass
class Progress:
    """Counters of a run, checkpointed so ``--resume`` continues them."""

    env_steps: int = 0
    episodes: int = 0
    next_eval: int = 0
    next_log: int = 0
    next_checkpoint: int = 0
    restarts: int = 0  # rollout workers restarted (distributed runs)
    last_test: dict[str, float] = field(default_factory=dict)


class LocalTrainer:
    def __init__(
        self,
        config: Config,
        run_dir: str | Path,
        clusterer: Clusterer | None = None,
        sink: CheckpointSink | None = None,
        quiet: bool = False,
        name: str | None = None,
    ) -> None:
        self.config, self.run_dir, self.quiet = config, Path(run_dir), quiet
        self.run_dir.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(config.seed)
        if config.learner_threads:
            torch.set_num_threads(config.learner_threads)
        self.env = make_env(config.map, config.num_envs, config.seed, **config.env_options())
        self.spec: EnvSpec = self.env.spec
        self.learner = Learner(self.spec, config, clusterer)
        self.actor = Actor(self.env, self.learner.networks, config.role_interval, config.seed)
        self.buffer = EpisodeBuffer(config.buffer_size, config.seed, config.replay_float16)
        self.sink = sink or directory_sink(self.run_dir / "checkpoints")
        self.progress = Progress(
            next_eval=0, next_log=config.log_interval, next_checkpoint=config.checkpoint_interval
        )
        self.metrics_path = self.run_dir / "metrics.jsonl"
        self.record = RunRecord(self.run_dir, name or self.run_dir.name, config, self.spec)
        self.last_checkpoint: str | None = None
        self.stop_requested = False

    def request_stop(self) -> None:
        """End the loop at the next step with a checkpoint (safe from a signal handler)."""
        self.stop_requested = True

    # -- checkpoints -------------------------------------------------------------------------

    def checkpoint(self) -> Checkpoint:
        ckpt = self.learner.checkpoint()
        p = self.progress
        ckpt.metadata = run_metadata(
            self.config,
            self.spec,
            p.env_steps,
            self.learner.updates,
            self.learner.role_space_version,
            p.last_test,
        )
        ckpt.documents["progress"] = vars(p) | {"last_test": p.last_test}
        ckpt.tensors["rng"] = {"torch": torch.get_rng_state()}
        return ckpt

    def restore(self, ckpt: Checkpoint) -> None:
        self.learner.restore(ckpt)
        self.progress = Progress(**ckpt.documents["progress"])
        torch.set_rng_state(ckpt.tensors["rng"]["torch"])

    def save(self) -> str:
        self.last_checkpoint = self.sink(self.checkpoint())
        self.record.checkpoint_saved(self.last_checkpoint)
        return self.last_checkpoint

    # -- the loop ------------------------------------------------------------------------------

    def _say(self, row: dict[str, Any]) -> None:
        if not self.quiet:
            say(row, self.config.steps)

    def _row(self, window: _Window) -> dict[str, Any]:
        """One metrics.jsonl row for the episodes and learner steps since the last row."""
        p, cfg = self.progress, self.config
        row = {
            "env_steps": p.env_steps,
            "episodes": p.episodes,
            "learner_steps": self.learner.updates,
            "epsilon": cfg.epsilon_at(p.env_steps),
            "steps_per_s": window.steps_per_s(p.env_steps),
            "role_space_version": self.learner.role_space_version,
            "clustering_failures": self.learner.clustering_failures,
            **summarize(window.episodes),
            **p.last_test,
            **{k: float(np.mean(v)) for k, v in window.losses.items()},
        }
        if cfg.uses_roles:
            row["role_counts"] = role_counts(
                window.episodes, self.learner.networks.n_roles, cfg.role_interval
            )
        return row

    def run(self) -> dict[str, Any]:
        cfg, p, learner = self.config, self.progress, self.learner
        updates_per_episode = cfg.samples_per_insert / cfg.batch_size
        credit = 0.0
        window = _Window(p.env_steps)
        last_said = time.perf_counter()
        row: dict[str, Any] = {}
        while p.env_steps < cfg.steps and not self.stop_requested:
            finished = self.actor.step(cfg.epsilon_at(p.env_steps))
            p.env_steps += self.env.num_envs
            for ep in finished:
                self.buffer.add(ep)
                if len(self.buffer) >= cfg.batch_size:
                    credit += updates_per_episode
            p.episodes += len(finished)
            window.episodes.extend(finished)
            while credit >= 1.0:
                for key, value in learner.update(self.buffer.sample(cfg.batch_size)).items():
                    window.losses.setdefault(key, []).append(value)
                credit -= 1.0
            if learner.maybe_fit_roles(p.env_steps):
                self.record.role_fit(
                    p.env_steps,
                    learner.role_space_version,
                    learner.networks.action_repr,
                    learner.role_action_spaces,
                )
            last = p.env_steps >= cfg.steps
            if p.env_steps >= p.next_eval or last:
                p.last_test = evaluate(
                    cfg.map, learner.networks, cfg, cfg.eval_episodes, cfg.seed + EVAL_SEED_OFFSET
                )
                p.next_eval += cfg.eval_interval
            if p.env_steps >= p.next_log or last:
                row = self._row(window)
                append_row(self.metrics_path, row)
                self._say(row)
                window, last_said = _Window(p.env_steps), time.perf_counter()
                p.next_log += cfg.log_interval
            elif time.perf_counter() - last_said > PROGRESS_SECONDS:
                self._say(self._row(window))
                last_said = time.perf_counter()
            if p.env_steps >= p.next_checkpoint and not last:
                self.save()
                p.next_checkpoint += cfg.checkpoint_interval
        self.save()
        self.write_plots()
        return row | {"stopped": self.stop_requested}

    def write_plots(self) -> None:
        write_run_plots(
            self.run_dir,
            self.config,
            self.spec,
            self.learner.networks.action_repr,
            self.learner.role_action_spaces,
        )
