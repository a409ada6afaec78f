"""One trial of a sweep: ``rode train --local``'s loop in a Ray Tune trial.

The trial runs ``LocalTrainer`` (the one ``TrainingLoop``) with ``on_row`` reporting every
metrics row to Tune, and with it each checkpoint the loop saved since: our safetensors
checkpoint under ``model/`` beside a copy of the run files under ``run/``, so a trial resumed
from it also gets back its metrics exactly up to the checkpoint. The run dir itself
(metrics.jsonl, run.json, plots) lies in the trial's working directory, which Tune copies into
the trial's directory under the sweep's storage (``<trial>/run``). The checkpoint at the step
budget also goes to the registry, as ``rode train`` does, named after the trial's config.

A spec with ``run_dirs`` keeps each trial in its own run dir there instead, kept in git and
so carried to another machine: every checkpoint replaces the run dir's ``resume/`` (the
queue's memory, lost at most one checkpoint interval of), a trial continues from it, one at
its budget is not trained again, and at the sweep's deadline a trial stops with a checkpoint
there. Tune's own state is then scratch: the same ``rode sweep SPEC`` continues the grid.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ray import tune

from rode.checkpoint import Checkpoint, read_checkpoint, write_checkpoint
from rode.config import Config, apply
from rode.local_trainer import LocalTrainer
from rode.reporting import RUN_FILES, rotate_run_files, trim_run_files
from rode.training_loop import CheckpointSink, RowHook
from services.clustering import make_clusterer
from services.registry import Registry, open_registry
from services.sweep.spec import POINT, SweepSpec
from services.sweep.storage import LOCK, RESUME, RUN_DIR, last_row, run_dir_steps

MODEL_DIR = "model"  # in a reported checkpoint: the rode checkpoint


def _register(registry: Registry, name: str, ckpt: Checkpoint) -> str:
    """The final checkpoint into the registry; its reference."""
    win = ckpt.metadata.get("test_battle_won_mean")
    return f"{name}@{registry.save(name, ckpt, test_win_rate=win)}"


def _copy_run_files(src: Path, dest: Path) -> None:
    dest.mkdir(parents=True, exist_ok=True)
    for name in RUN_FILES:
        if (src / name).exists():
            shutil.copy2(src / name, dest / name)


class TuneReporter:
    """The loop's checkpoint sink and row hook. A checkpoint waits in a scratch directory until
    its row is reported, which hands it to Tune's storage; the one at the budget is also saved
    in the registry (a trial that Tune stops early has no final checkpoint there)."""

    def __init__(self, run_dir: Path, registry: Registry, name: str, steps: int) -> None:
        self.run_dir, self.registry, self.name, self.steps = run_dir, registry, name, steps
        self.pending: Path | None = None  # saved, not reported yet

    def save(self, ckpt: Checkpoint) -> str:
        """The scratch path, or at the budget the registry reference (run.json keeps it)."""
        self._discard()  # a later checkpoint before any row: only the newest is reported
        self.pending = Path(tempfile.mkdtemp(prefix="rode-trial-ckpt-"))
        write_checkpoint(self.pending / MODEL_DIR, ckpt)
        if ckpt.metadata["env_steps"] < self.steps:
            return str(self.pending)
        return _register(self.registry, self.name, ckpt)

    def report(self, row: dict[str, Any], saved: str | None) -> None:
        if saved is None or self.pending is None:
            tune.report(dict(row))
            return
        _copy_run_files(self.run_dir, self.pending / RUN_DIR)
        tune.report(dict(row), checkpoint=tune.Checkpoint.from_directory(self.pending))
        self._discard()  # Tune has copied it to storage

    def _discard(self) -> None:
        if self.pending is not None:
            shutil.rmtree(self.pending, ignore_errors=True)
            self.pending = None


class RunDirSink:
    """The checkpoint sink of a trial in a committed run dir: each checkpoint replaces
    ``resume/``; the one at the budget goes to the registry, and ``resume/`` goes unless
    ``keep`` (a run evaluated later keeps it)."""

    def __init__(self, run_dir: Path, registry: Registry, name: str, steps: int, keep: bool):
        self.kept, self.registry, self.name = run_dir / RESUME, registry, name
        self.steps, self.keep = steps, keep

    def save(self, ckpt: Checkpoint) -> str:
        """resume/'s path, or at the budget the registry reference (run.json keeps it)."""
        final = ckpt.metadata["env_steps"] >= self.steps
        if not final or self.keep:
            write_checkpoint(self.kept, ckpt)
        if not final:
            return str(self.kept)
        ref = _register(self.registry, self.name, ckpt)
        if not self.keep:
            shutil.rmtree(self.kept, ignore_errors=True)
        return ref


def _resume(run_dir: Path) -> Checkpoint | None:
    """The trial's last checkpoint, with the run files as they were at it; None on a first
    start (a failed try's files then move aside, as ``rode train`` does)."""
    reported = tune.get_checkpoint()
    if reported is None:
        rotate_run_files(run_dir)
        return None
    with reported.as_directory() as where:
        ckpt = read_checkpoint(Path(where) / MODEL_DIR)
        _copy_run_files(Path(where) / RUN_DIR, run_dir)
    trim_run_files(run_dir, ckpt.metadata["env_steps"])
    return ckpt


def _kept(run_dir: Path) -> Checkpoint | None:
    """A committed run dir's resume/ checkpoint, its rows trimmed to it (a killed trial may
    have logged past it); None on a first start, which moves an older try's files aside."""
    if not (run_dir / RESUME).is_dir():
        rotate_run_files(run_dir)
        return None
    ckpt = read_checkpoint(run_dir / RESUME)
    trim_run_files(run_dir, ckpt.metadata["env_steps"])
    return ckpt


@contextmanager
def call_after(seconds: float | None, call: Callable[[], object]) -> Iterator[None]:
    """``call()`` on a timer thread after ``seconds`` (never if None) unless the block ends
    first: the sweep's time budget and each trial's deadline."""
    if seconds is None:
        yield
        return
    timer = threading.Timer(max(0.0, seconds), call)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()


def _train(
    config: Config,
    run_dir: Path,
    name: str,
    ckpt: Checkpoint | None,
    sink: CheckpointSink,
    on_row: RowHook,
    deadline: float | None = None,
) -> None:
    """``rode train --local``'s loop, continued from ``ckpt`` if given."""
    trainer = LocalTrainer(
        config,
        run_dir,
        make_clusterer(None),  # fit roles in the trial's process: no service per trial
        sink=sink,
        quiet=True,
        name=name,
        on_row=on_row,
    )
    if ckpt is not None:
        trainer.restore(ckpt)
    # At the deadline (a time.time()) the loop stops at its next step with a checkpoint, as
    # ``rode train`` does on SIGTERM.
    with call_after(None if deadline is None else deadline - time.time(), trainer.request_stop):
        trainer.run()


def _resumed(spec: SweepSpec, point: dict[str, Any], ckpt: Checkpoint | None) -> Config:
    """The trial's config, on the checkpoint's config when it continues from one; a second
    unroll thread only for a trial given two cores (trials share the machine's)."""
    config = spec.config(point, ckpt.metadata["config"] if ckpt else None)
    threads = min(config.learner_unroll_threads, max(1, int(spec.cpus_per_trial)))
    return apply(config, {"learner_unroll_threads": threads}).validate()


def _in_run_dir(spec: SweepSpec, point: dict[str, Any], deadline: float | None) -> None:
    """The trial in its committed run dir: left for later once the deadline is past, skipped
    if another sweep holds the dir, done if at its budget, else continued from resume/."""
    assert spec.run_dirs is not None
    if deadline is not None and time.time() >= deadline:
        return
    run_dir = Path(spec.run_dirs) / spec.run_path(point)
    run_dir.mkdir(parents=True, exist_ok=True)
    with (run_dir / LOCK).open("a") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"skip {run_dir}: another sweep is training it", file=sys.stderr)
            return
        if run_dir_steps(run_dir) >= spec.config(point).steps:
            tune.report(last_row(run_dir) or {})  # its result, for Tune's table
            return
        ckpt = _kept(run_dir)
        config, name = _resumed(spec, point, ckpt), spec.trial_name(point)
        registry = open_registry(spec.registry, spec.artifacts)
        sink = RunDirSink(run_dir, registry, name, config.steps, spec.keep_resume)
        report: RowHook = lambda row, _saved: tune.report(dict(row))  # noqa: E731
        _train(config, run_dir, name, ckpt, sink.save, report, deadline)


def train_trial(params: dict[str, Any], spec: SweepSpec, deadline: float | None = None) -> None:
    """The trainable: ``params`` hold the trial's point and its values of the search keys;
    ``deadline`` ends a trial in a committed run dir (Tune's own trials are interrupted)."""
    point = {**params[POINT], **{k: v for k, v in params.items() if k != POINT}}
    if spec.run_dirs is not None:
        _in_run_dir(spec, point, deadline)
        return
    # Tune runs each trial in its own working directory and copies that into the trial's
    # directory in storage (get_trial_dir() names another place for an actor's first trial).
    if os.environ.get("RAY_CHDIR_TO_TRIAL_DIR", "1") == "0":
        raise RuntimeError("rode sweep needs RAY_CHDIR_TO_TRIAL_DIR=1 (each trial its own dir)")
    run_dir = Path.cwd() / RUN_DIR
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt = _resume(run_dir)
    config, name = _resumed(spec, point, ckpt), spec.trial_name(point)
    registry = open_registry(spec.registry, spec.artifacts)
    reporter = TuneReporter(run_dir, registry, name, config.steps)
    _train(config, run_dir, name, ckpt, reporter.save, reporter.report)
