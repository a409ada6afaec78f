"""The schedule of a training run, written once for both wirings.

A run alternates "make progress" with the bookkeeping that the run's clock triggers. The clock is
the learner's env steps (the lengths of the episodes it has taken in): the step budget, epsilon,
t_e and every interval here read it.
  - a greedy evaluation every ``eval_interval`` (it may run beside training; its results join
    the rows once they are in);
  - a metrics.jsonl row every ``log_interval``, and a progress line at least every
    ``PROGRESS_SECONDS`` in between;
  - the role fits into the run record (role_fits.jsonl, run.json) as they happen;
  - a checkpoint every ``checkpoint_interval`` and when a stop is requested; one the sink
    cannot take now (``SinkUnavailable``: the registry is down) is retried with backoff while
    training goes on, and after ``SAVE_RETRIES`` failed tries written to
    ``<run_dir>/fallback-checkpoints/<env_steps>`` instead, so a registry fault costs at most
    one checkpoint interval;
  - each row, with the checkpoint saved since, to ``on_row`` if given (a sweep's trial reports
    them to Ray Tune);
  - at the budget a final evaluation and row, then a checkpoint and the plots.

What "make progress" means is the ``LearnerHandle``'s business: one actor step and the updates
it earned in one process (``rode.local_trainer``); a wait for rollout work on Ray
(``services.distributed.driver``). Both report the same ``LearnerStats``, so both write the same
rows, in the manner of Acme's one experiment loop over a local or a distributed learner.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch

from rode.checkpoint import Checkpoint, CheckpointError, write_checkpoint
from rode.config import Config
from rode.envs.base import EnvSpec
from rode.evaluation import EVAL_SEED_OFFSET
from rode.learner import Learner
from rode.reporting import RunRecord, append_row, run_metadata, say, write_run_plots

CheckpointSink = Callable[[Checkpoint], str]
# Called with each metrics row once it is written, and the checkpoint saved since the last call
# (None if none was): what a Ray Tune trial reports (services/sweep).
RowHook = Callable[[dict[str, Any], str | None], None]
PROGRESS_SECONDS = 10.0  # a progress line at least this often, between metrics rows
# A checkpoint the sink refuses is tried again after 1, 2, 4, 8 s (training goes on meanwhile),
# then written to the run's fallback directory; once there, later ones go there at the first
# refusal, until the sink takes one again.
SAVE_RETRY_S = 1.0
SAVE_RETRIES = 4
FALLBACK_DIR = "fallback-checkpoints"


class SinkUnavailable(RuntimeError):
    """The sink cannot store a checkpoint now (e.g. the registry is down); worth retrying."""


@dataclass
class Progress:
    """The schedule's counters, checkpointed (document ``progress``) so ``--resume`` goes on."""

    env_steps: int = 0
    episodes: int = 0
    next_eval: int = 0
    next_log: int = 0
    next_checkpoint: int = 0
    restarts: int = 0  # rollout workers restarted (distributed runs)
    last_test: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Clock:
    """Where a run stands: cheap enough to read after every bit of progress."""

    env_steps: int
    episodes: int
    role_space_version: int
    restarts: int = 0


@dataclass
class LearnerStats:
    """The learner's side of a metrics row; crosses the Ray boundary as it is."""

    env_steps: int
    episodes: int
    learner_steps: int
    epsilon: float
    role_space_version: int
    clustering_failures: int
    # Means over the window since the last row: losses, training return and wins, role counts.
    window: dict[str, Any] = field(default_factory=dict)
    # What one wiring alone has: a distributed replay's size, samples per insert, restarts.
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def of(
        cls,
        learner: Learner,
        env_steps: int,
        episodes: int,
        window: dict[str, Any] | None = None,
        extra: dict[str, Any] | None = None,
    ) -> LearnerStats:
        """The counters of ``learner`` when it has taken in ``env_steps`` and ``episodes``."""
        return cls(
            env_steps,
            episodes,
            learner.updates,
            learner.config.epsilon_at(env_steps),
            learner.role_space_version,
            learner.clustering_failures,
            window or {},
            extra or {},
        )

    def row(self) -> dict[str, Any]:
        counters = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        del counters["window"], counters["extra"]
        return {**counters, **self.extra, **self.window}


class LearnerHandle(Protocol):
    """The learner as the schedule sees it: in this process, or a Ray actor and its workers."""

    def start(self) -> None: ...

    def advance(self) -> Clock:
        """Make some progress (collect, insert, update, fit roles when due)."""
        ...

    def stats(self, new_window: bool = False) -> LearnerStats:
        """Counters and the current window's means; ``new_window`` starts the next window."""
        ...

    def action_repr(self) -> tuple[torch.Tensor, list[list[int]]]:
        """The action representations and role action spaces in use."""
        ...

    def start_evaluation(self, episodes: int, seed: int) -> None: ...

    def evaluation(self, wait: bool = False) -> dict[str, Any] | None:
        """The results of the evaluation started last, once they are in (None before)."""
        ...

    def checkpoint(self) -> Checkpoint: ...

    def restore(self, ckpt: Checkpoint, progress: Progress) -> None: ...

    def stop(self) -> None:
        """No more progress; checkpoints, evaluations and ``action_repr`` still answer."""
        ...

    def close(self) -> None: ...


class TrainingLoop:
    """One run: the handle, its schedule, and what the run writes (rows, record, checkpoints)."""

    def __init__(
        self,
        config: Config,
        spec: EnvSpec,
        handle: LearnerHandle,
        run_dir: str | Path,
        name: str,
        sink: CheckpointSink,
        quiet: bool = False,
        on_row: RowHook | None = None,
    ) -> None:
        self.config, self.spec, self.handle, self.sink = config, spec, handle, sink
        self.name, self.on_row = name, on_row
        self._new_row: dict[str, Any] | None = None  # logged since on_row last ran
        self._handed_checkpoint: str | None = None  # the checkpoint on_row was last given
        self.run_dir, self.quiet = Path(run_dir), quiet
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.metrics_path = self.run_dir / "metrics.jsonl"
        self.record = RunRecord(self.run_dir, name, config, spec)
        self.progress = Progress(
            next_log=config.log_interval, next_checkpoint=config.checkpoint_interval
        )
        self.last_checkpoint: str | None = None
        self.fallback_checkpoints: list[str] = []  # what the sink never took, written locally
        self._unsaved: Checkpoint | None = None  # refused by the sink, to be tried again
        self._save_failures = 0  # consecutive refusals
        self._retry_at = 0.0
        self.stop_requested = False

    def request_stop(self) -> None:
        """End the run at its next step with a checkpoint (safe from a signal handler)."""
        self.stop_requested = True

    # -- checkpoints -------------------------------------------------------------------------

    def restore(self, ckpt: Checkpoint) -> None:
        # Distributed checkpoints before 0.2.0 named the progress document "driver".
        doc = ckpt.documents.get("progress") or ckpt.documents.get("driver")
        if doc is None:
            raise CheckpointError("checkpoint has no progress document: not a training run's")
        self.progress = p = Progress(**doc)
        # The checkpoint was the save due at its step, though the stored next_checkpoint may
        # still point there (it was stored before being advanced): the next is an interval on.
        if p.next_checkpoint <= p.env_steps:
            p.next_checkpoint = p.env_steps + self.config.checkpoint_interval
        self.handle.restore(ckpt, p)

    def save(self) -> str | None:
        """Checkpoint now; the reference it was stored under, None while the sink refuses it
        (it is then tried again from ``run``, and a newer checkpoint takes its place)."""
        stats = self.handle.stats()
        ckpt = self.handle.checkpoint()
        ckpt.metadata = run_metadata(
            self.name,
            self.config,
            self.spec,
            stats.env_steps,
            stats.learner_steps,
            stats.role_space_version,
            self.progress.last_test,
        )
        ckpt.documents["progress"] = dataclasses.asdict(self.progress)
        self._unsaved = ckpt
        return self._store()

    def _store(self) -> str | None:
        """Hand the unsaved checkpoint to the sink; on a refusal schedule the next try, or
        after ``SAVE_RETRIES`` of them write it to the fallback directory."""
        ckpt = self._unsaved
        assert ckpt is not None
        steps = ckpt.metadata["env_steps"]
        try:
            ref = self.sink(ckpt)
        except SinkUnavailable as exc:
            self._save_failures += 1
            if self._save_failures <= SAVE_RETRIES:
                delay = SAVE_RETRY_S * 2 ** (self._save_failures - 1)
                self._retry_at = time.monotonic() + delay
                if self._save_failures == 1:
                    print(
                        f"checkpoint at step {steps} not saved ({exc}); retrying with backoff"
                        " while training goes on",
                        file=sys.stderr,
                    )
                return None
            ref = str(self.run_dir / FALLBACK_DIR / str(steps))
            write_checkpoint(ref, ckpt)
            self.fallback_checkpoints.append(ref)
            print(
                f"checkpoint at step {steps} not saved ({exc}); written to {ref}", file=sys.stderr
            )
        else:
            self._save_failures = 0
        self._unsaved = None
        self.last_checkpoint = ref
        self.record.checkpoint_saved(ref)
        return ref

    def _retry_save(self, wait: bool = False) -> None:
        """Try the unsaved checkpoint again when its backoff is over (``wait``: until then)."""
        while self._unsaved is not None:
            delay = self._retry_at - time.monotonic()
            if delay > 0 and not wait:
                return
            time.sleep(max(0.0, delay))
            self._store()
            if not wait:
                return

    # -- the schedule ------------------------------------------------------------------------

    def _row(self, stats: LearnerStats, since: tuple[float, int]) -> dict[str, Any]:
        """A metrics row: the learner's stats, the rate since ``since`` (time, env steps), and
        the latest evaluation."""
        rate = (stats.env_steps - since[1]) / max(time.perf_counter() - since[0], 1e-9)
        return {**stats.row(), "steps_per_s": rate, **self.progress.last_test}

    def _log(self, since: tuple[float, int]) -> dict[str, Any]:
        row = self._row(self.handle.stats(new_window=True), since)
        append_row(self.metrics_path, row)
        self._say(row)
        self._new_row = row
        return row

    def _hand_on(self) -> None:
        """Give ``on_row`` the row logged since its last call and the checkpoint saved since,
        after both are written, so that a reported checkpoint is never older than its row's
        bookkeeping."""
        if self.on_row is None or self._new_row is None:
            return
        saved = self.last_checkpoint
        self.on_row(self._new_row, saved if saved != self._handed_checkpoint else None)
        self._new_row, self._handed_checkpoint = None, saved

    def _say(self, row: dict[str, Any]) -> None:
        if not self.quiet:
            say(row, self.config.steps, self.spec.reports_wins)

    def run(self) -> dict[str, Any]:
        cfg, p, handle = self.config, self.progress, self.handle
        handle.start()
        p.env_steps = handle.stats().env_steps
        since = (time.perf_counter(), p.env_steps)  # the current window's start
        last_said, evaluating = time.perf_counter(), False
        row: dict[str, Any] = {}
        while p.env_steps < cfg.steps and not self.stop_requested:
            clock = handle.advance()
            p.env_steps, p.episodes, p.restarts = clock.env_steps, clock.episodes, clock.restarts
            if clock.role_space_version > self.record.fit_version:
                self.record.role_fit(p.env_steps, clock.role_space_version, *handle.action_repr())
            if p.env_steps >= cfg.steps:
                break  # the budget's evaluation and row follow the loop
            if p.env_steps >= p.next_eval and not evaluating:
                handle.start_evaluation(cfg.eval_episodes, cfg.seed + EVAL_SEED_OFFSET)
                evaluating, p.next_eval = True, p.next_eval + cfg.eval_interval
            if evaluating and (result := handle.evaluation()) is not None:
                p.last_test, evaluating = result, False
            if p.env_steps >= p.next_log:
                row = self._log(since)
                now = time.perf_counter()
                since, last_said = (now, p.env_steps), now
                p.next_log += cfg.log_interval
            elif time.perf_counter() - last_said > PROGRESS_SECONDS:
                self._say(self._row(handle.stats(), since))
                last_said = time.perf_counter()
            if p.env_steps >= p.next_checkpoint:
                self.save()
                p.next_checkpoint += cfg.checkpoint_interval
            else:
                self._retry_save()
            self._hand_on()
        handle.stop()
        if not self.stop_requested:
            handle.start_evaluation(cfg.eval_episodes, cfg.seed + EVAL_SEED_OFFSET)
            p.last_test = handle.evaluation(wait=True) or {}
            if p.env_steps >= p.next_eval:  # as a scheduled one would: a longer budget goes on
                p.next_eval += cfg.eval_interval
            row = self._log(since)
            if p.env_steps >= p.next_log:
                p.next_log += cfg.log_interval
        self.save()
        self._retry_save(wait=True)
        self._hand_on()
        self.write_plots()
        handle.close()
        return row | {"stopped": self.stop_requested}

    def write_plots(self) -> None:
        write_run_plots(self.run_dir, self.config, self.spec, *self.handle.action_repr())
