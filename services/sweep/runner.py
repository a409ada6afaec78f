"""Running a sweep on Ray Tune, and continuing one that was stopped.

The time budget is not Tune's ``time_budget_s``: that ends the running trials as finished, so
``Tuner.restore`` would never continue them. Instead the budget interrupts the run the way
Ctrl-C does (Tune stops on SIGUSR1 as on SIGINT), which keeps unfinished trials resumable.

A sweep over committed run dirs (``run_dirs``) keeps its state in them, not in Tune: each
``rode sweep SPEC`` starts Tune afresh and every trial continues from its run dir, and the
time budget is a deadline the trials keep themselves, each stopping with a checkpoint there
(``services.sweep.trial``), as the reproduction queue's runs did on SIGTERM.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import signal
import sys
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from services.distributed.driver import connect_ray  # first: it sets RAY_AUTH_MODE for ray

# isort: split
from ray import tune
from ray.tune.schedulers import ASHAScheduler
from ray.tune.schedulers.trial_scheduler import TrialScheduler

from services.sweep.report import write_report
from services.sweep.spec import POINT, SpecError, SweepSpec, absolute, trial_points
from services.sweep.storage import read_spec, run_dir_steps, write_spec
from services.sweep.trial import call_after, train_trial

KEEP_CHECKPOINTS = 2  # per trial: the newest ones; the final one is in the registry as well
# Keeping few checkpoints makes Tune snapshot its state whenever a trial has saved that many,
# which is what keeps a killed sweep resumable; Tune warns of it at each one, which is noise.
os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
# A trial over a committed run dir may end with no row (its run dir held by another sweep, the
# deadline past before it started), and any trial's first rows may come before its first
# evaluation: neither has the metric, which Tune would otherwise take for a broken trainable.
os.environ.setdefault("TUNE_DISABLE_STRICT_METRIC_CHECKING", "1")


def _param_space(spec: SweepSpec) -> dict[str, Any]:
    space: dict[str, Any] = {POINT: tune.grid_search(spec.points())}  # in the spec's order
    for key, dist in spec.search.items():
        ((kind, args),) = dist.items()
        space[key] = tune.choice(args) if kind == "choice" else getattr(tune, kind)(*args)
    return space


def _scheduler(spec: SweepSpec) -> TrialScheduler | None:
    """ASHA on env steps: the budget is the largest of the trials' (a grid may vary it)."""
    if spec.scheduler is None:
        return None
    budget = max(spec.config(p).steps for p in trial_points(spec))
    return ASHAScheduler(
        time_attr="env_steps",
        max_t=budget,
        grace_period=spec.scheduler.grace_period,
        reduction_factor=spec.scheduler.reduction_factor,
    )


def _callbacks(spec: SweepSpec) -> list[tune.Callback]:
    """MLflow or W&B loggers on request (the spec check made sure they are installed);
    Tune adds its JSON, CSV and TensorBoard loggers by itself."""
    callbacks: list[tune.Callback] = []
    if "mlflow" in spec.callbacks:
        from ray.air.integrations.mlflow import MLflowLoggerCallback

        callbacks.append(MLflowLoggerCallback(experiment_name=spec.name))
    if "wandb" in spec.callbacks:
        from ray.air.integrations.wandb import WandbLoggerCallback

        callbacks.append(WandbLoggerCallback(project=spec.name))
    return callbacks


def _trial_dirname(trial: Any) -> str:
    """Trial directories named by Tune's trial id: short, and unique within the sweep."""
    return str(trial.trial_id)


def _trainable(spec: SweepSpec, deadline: float | None = None) -> Any:
    fn = tune.with_parameters(train_trial, spec=spec, deadline=deadline)
    return tune.with_resources(fn, {"cpu": spec.cpus_per_trial})


@contextmanager
def _time_budget(seconds: float | None) -> Iterator[None]:
    """Interrupt ``Tuner.fit`` after ``seconds`` as Ctrl-C would (see the module docstring).
    SIGUSR1 is ignored until Tune installs its handler, and again once the fit is over."""
    if seconds is None:
        yield
        return
    previous = signal.signal(signal.SIGUSR1, signal.SIG_IGN)
    try:
        with call_after(seconds, lambda: os.kill(os.getpid(), signal.SIGUSR1)):
            yield
    finally:
        signal.signal(signal.SIGUSR1, previous)


def _fit(tuner: tune.Tuner, spec: SweepSpec, sweep_dir: str) -> None:
    """Run ``tuner`` within the time budget; say how to go on if trials are left."""
    with _time_budget(None if spec.run_dirs else spec.time_budget_s):
        tuner.fit()
    # The saved state, not the fit's results: Tune ends the trials of an interrupted run in
    # memory, while the state keeps them unfinished for Tuner.restore.
    status = Counter(t.status for t in tune.ExperimentAnalysis(sweep_dir).trials)
    if spec.run_dirs is not None:
        budgets = {spec.run_path(p): spec.config(p).steps for p in spec.points()}
        left = sum(run_dir_steps(Path(spec.run_dirs) / r) < n for r, n in budgets.items())
        again, retry = f"the same command continues them from {spec.run_dirs}", "the same command"
    else:
        left = len(spec.points()) * spec.num_samples - status["TERMINATED"] - status["ERROR"]
        again = f"continue with rode sweep --resume {sweep_dir}"
        retry = "--resume"
    if left:
        print(f"rode sweep: {left} trial(s) unfinished; {again}", file=sys.stderr)
    if failed := status["ERROR"]:
        print(f"rode sweep: {failed} trial(s) failed; {retry} retries them", file=sys.stderr)


@contextmanager
def _sole_driver(spec: SweepSpec) -> Iterator[None]:
    """A sweep over run dirs clears its Tune state when it starts: not while another driver
    of the same sweep is using it (a lock beside the sweep dir)."""
    if spec.run_dirs is None:
        yield
        return
    Path(spec.storage).mkdir(parents=True, exist_ok=True)
    with open(f"{spec.sweep_dir}.lock", "a") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SpecError(f"another rode sweep is running {spec.name} ({lock.name})") from None
        yield


def run_sweep(
    spec: SweepSpec, ray_address: str | None = None, quiet: bool = False
) -> list[dict[str, Any]]:
    """Run every trial of ``spec``; returns the report's rows (also written to the sweep dir)."""
    if spec.run_dirs is not None and not Path(spec.run_dirs).is_dir():
        # a relative one read from another directory, say: the grid would start over there
        raise SpecError(f"run_dirs: no directory {spec.run_dirs} (run from the repo root?)")
    if spec.run_dirs is None and tune.Tuner.can_restore(spec.sweep_dir):
        raise SpecError(
            f"{spec.sweep_dir} already holds sweep {spec.name!r}: continue it with"
            f" --resume {spec.sweep_dir}, or give the spec another name or storage"
        )
    with _sole_driver(spec):
        return _run(spec, ray_address, quiet)


def _run(spec: SweepSpec, ray_address: str | None, quiet: bool) -> list[dict[str, Any]]:
    started = time.time()
    connect_ray(ray_address)
    if spec.run_dirs is not None:  # Tune's state is scratch: the run dirs hold the trials'
        shutil.rmtree(spec.sweep_dir, ignore_errors=True)
    write_spec(spec)
    budget = spec.time_budget_s if spec.run_dirs is not None else None
    tuner = tune.Tuner(
        _trainable(spec, budget and started + budget),
        param_space=_param_space(spec),
        tune_config=tune.TuneConfig(
            metric=spec.metric,
            mode=spec.mode,
            scheduler=_scheduler(spec),
            num_samples=spec.num_samples,
            max_concurrent_trials=spec.max_concurrent,
            trial_dirname_creator=_trial_dirname,
            reuse_actors=True,  # a trial's process keeps torch loaded for the next trial
        ),
        run_config=tune.RunConfig(
            name=spec.name,
            storage_path=spec.storage,
            callbacks=_callbacks(spec),
            failure_config=tune.FailureConfig(max_failures=spec.max_failures),
            checkpoint_config=tune.CheckpointConfig(num_to_keep=KEEP_CHECKPOINTS),
            sync_config=tune.SyncConfig(sync_artifacts=True),
            verbose=0 if quiet else None,
        ),
    )
    _fit(tuner, spec, spec.sweep_dir)
    return write_report(spec.sweep_dir, quiet=quiet)


def resume_sweep(
    sweep_dir: str, ray_address: str | None = None, quiet: bool = False
) -> list[dict[str, Any]]:
    """Continue a stopped sweep: finished trials stay as they are, unfinished and failed ones
    go on from their last checkpoint, trials never started start."""
    sweep_dir = absolute(sweep_dir)
    spec = read_spec(sweep_dir)
    if spec.run_dirs is not None:
        return run_sweep(spec, ray_address, quiet)
    if not tune.Tuner.can_restore(sweep_dir):
        raise SpecError(f"{sweep_dir}: no Tune experiment to resume (was it ever started?)")
    connect_ray(ray_address)
    tuner = tune.Tuner.restore(
        sweep_dir, trainable=_trainable(spec), resume_unfinished=True, resume_errored=True
    )
    _fit(tuner, spec, sweep_dir)
    return write_report(sweep_dir, quiet=quiet)
