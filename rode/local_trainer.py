"""Training in one process: actor -> episode buffer -> learner, on the schedule of
``rode.training_loop``.

The distributed service runs the same Actor, EpisodeBuffer, RateLimiter and Learner in
separate Ray actors on the same schedule; only the wiring differs. Here nothing waits: after
each actor step the learner draws the batches the rate limiter says it owes
(``samples_per_insert`` episodes sampled per episode collected; 32 is the reference code's one
32-episode batch per episode), so the ratio is held exactly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from rode.actor import Actor
from rode.checkpoint import Checkpoint, write_checkpoint
from rode.config import Config, ConfigError
from rode.envs.registry import make_env
from rode.episode_buffer import (
    Episode,
    EpisodeBuffer,
    replay_from_checkpoint,
    replay_to_checkpoint,
)
from rode.evaluation import evaluate
from rode.learner import Learner
from rode.rate_limiter import RateLimiter
from rode.reporting import role_counts, summarize
from rode.role_action_spaces import Clusterer
from rode.training_loop import (
    CheckpointSink,
    Clock,
    LearnerStats,
    Progress,
    RowHook,
    TrainingLoop,
)


def directory_sink(root: Path) -> CheckpointSink:
    """The default without a registry: ``root/<env_steps>/`` plus a ``latest`` pointer file."""

    def save(ckpt: Checkpoint) -> str:
        path = root / f"{ckpt.metadata['env_steps']:09d}"
        write_checkpoint(path, ckpt)
        (root / "latest").write_text(path.name)
        return str(path)

    return save


class InProcessLearner:
    """The ``LearnerHandle`` of a one-process run: the actor, the buffer and the learner."""

    def __init__(self, config: Config, clusterer: Clusterer | None = None) -> None:
        if config.samples_per_insert <= 0:
            raise ConfigError(
                f"samples_per_insert={config.samples_per_insert}: unlimited sampling needs the"
                " distributed trainer (in one process the learner would never hand back)"
            )
        self.config = config
        self.env = make_env(config.map, config.num_envs, config.seed, **config.env_options())
        self.learner = Learner(self.env.spec, config, clusterer)
        self.actor = Actor(
            self.env,
            self.learner.networks,
            config.role_interval,
            config.seed,
            lockstep=config.lockstep_envs,
        )
        self.buffer = EpisodeBuffer(config.buffer_size, config.seed, config.replay_float16)
        bs = config.batch_size
        self.limiter = RateLimiter(config.samples_per_insert, bs, min_size=bs, error_buffer=0)
        self.env_steps = self.episodes = 0
        self._episodes: list[Episode] = []  # the current window's
        self._losses: dict[str, list[float]] = {}
        self._evaluation: dict[str, Any] | None = None

    def start(self) -> None:
        pass

    def advance(self) -> Clock:
        cfg, learner = self.config, self.learner
        before = self.actor.env_steps
        finished = self.actor.step(cfg.epsilon_at(self.env_steps))
        self.env_steps += self.actor.env_steps - before
        for ep in finished:
            self.buffer.add(ep)
            self.limiter.insert()
        self.episodes += len(finished)
        self._episodes.extend(finished)
        while self.limiter.try_sample():
            batch = self.buffer.sample(cfg.batch_size)
            for key, value in learner.update(batch, self.env_steps).items():
                self._losses.setdefault(key, []).append(value)
        learner.maybe_fit_roles(self.env_steps)
        return Clock(self.env_steps, self.episodes, learner.role_space_version)

    def stats(self, new_window: bool = False) -> LearnerStats:
        cfg, learner = self.config, self.learner
        window: dict[str, Any] = summarize(self._episodes)
        window |= {k: float(np.mean(v)) for k, v in self._losses.items()}
        if cfg.uses_roles:
            n_roles = learner.networks.n_roles
            window["role_counts"] = role_counts(self._episodes, n_roles, cfg.role_interval)
        if new_window:
            self._episodes, self._losses = [], {}
        return LearnerStats.of(learner, self.env_steps, self.episodes, window)

    def action_repr(self) -> tuple[torch.Tensor, list[list[int]]]:
        return self.learner.networks.action_repr, self.learner.role_action_spaces

    def start_evaluation(self, episodes: int, seed: int) -> None:
        self._evaluation = evaluate(
            self.config.map, self.learner.networks, self.config, episodes, seed
        )

    def evaluation(self, wait: bool = False) -> dict[str, Any] | None:
        result, self._evaluation = self._evaluation, None
        return result

    def checkpoint(self) -> Checkpoint:
        ckpt = self.learner.checkpoint()
        ckpt.tensors["rng"] = {"torch": torch.get_rng_state()}
        if self.config.save_replay:
            replay_to_checkpoint(ckpt, self.buffer, self.limiter)
            ckpt.tensors["rng"]["actor"] = self.actor.rng.get_state()
        return ckpt

    def restore(self, ckpt: Checkpoint, progress: Progress) -> None:
        """The learner, counters and RNGs, and the replay where the checkpoint has one (the
        envs start new episodes either way: their state is not checkpointed)."""
        self.learner.restore(ckpt)
        self.env_steps, self.episodes = progress.env_steps, progress.episodes
        torch.set_rng_state(ckpt.tensors["rng"]["torch"])
        if replay_from_checkpoint(ckpt, self.buffer, self.limiter, self.env.spec):
            self.actor.rng.set_state(ckpt.tensors["rng"]["actor"])

    def stop(self) -> None:
        pass

    def close(self) -> None:
        self.env.close()


class LocalTrainer(TrainingLoop):
    """A one-process run: ``TrainingLoop`` over an ``InProcessLearner``."""

    def __init__(
        self,
        config: Config,
        run_dir: str | Path,
        clusterer: Clusterer | None = None,
        sink: CheckpointSink | None = None,
        quiet: bool = False,
        name: str | None = None,
        on_row: RowHook | None = None,
    ) -> None:
        torch.manual_seed(config.seed)
        if config.learner_threads:
            torch.set_num_threads(config.learner_threads)
        run_dir = Path(run_dir)
        handle = InProcessLearner(config, clusterer)
        self.learner = handle.learner
        sink = sink or directory_sink(run_dir / "checkpoints")
        super().__init__(
            config, handle.learner.spec, handle, run_dir, name or run_dir.name, sink, quiet, on_row
        )
