"""The driver of a distributed run: starts the replay learner and rollout workers, restarts
workers that die, schedules evaluation and checkpoints, and writes the same metrics.jsonl,
progress lines and plots as the one-process trainer.

Learner env steps (lengths of inserted episodes) are the run's clock: the step budget, the
epsilon schedule, t_e and the evaluation interval all read it.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import ray
from ray.exceptions import GetTimeoutError, RayActorError, RayError

from rode.checkpoint import Checkpoint
from rode.config import Config
from rode.envs.registry import make_env
from rode.learner import check_env_supports
from rode.local_trainer import EVAL_SEED_OFFSET, PROGRESS_SECONDS, Progress
from rode.reporting import RunRecord, append_row, run_metadata, say, write_run_plots
from services.distributed import metrics
from services.distributed.replay_learner import ReplayLearner
from services.distributed.rollout import EvalWorker, RolloutWorker
from services.errors import RunFailed

COLLECT_STEPS = 25  # actor steps per collect call: a restart loses at most this much work
LEARNER_TIMEOUT_S = 60.0  # a learner that takes longer to answer a call is taken for dead
# ...except for its first answer, which waits for Ray to start the actor's process and for
# it to import torch: over 60 s on a 2-core machine with two busy processes beside it.
LEARNER_START_TIMEOUT_S = 300.0


@dataclass
class DistributedOptions:
    actors: int
    run: str
    clustering: str | None = None
    learner_gpus: float = 0.0


def connect_ray(address: str | None, metrics_export_port: int | None = None) -> None:
    """Join ``address`` (or RAY_ADDRESS), else start a local Ray sized to this machine."""
    if ray.is_initialized():
        return
    address = address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, log_to_driver=False)
        return
    kwargs: dict[str, Any] = (
        {"_metrics_export_port": metrics_export_port} if metrics_export_port else {}
    )
    ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False, **kwargs)


def default_actors() -> int:
    """One rollout worker per core beyond the learner's, at least one."""
    cpus = int(ray.cluster_resources().get("CPU", os.cpu_count() or 1))
    return max(1, cpus - 1)


class DistributedTrainer:
    def __init__(
        self,
        config: Config,
        run_dir: str | Path,
        options: DistributedOptions,
        sink: Callable[[Checkpoint], str],
        quiet: bool = False,
    ) -> None:
        self.config, self.options, self.sink, self.quiet = config, options, sink, quiet
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.metrics_path = self.run_dir / "metrics.jsonl"
        env = make_env(config.map, 1, config.seed, **config.env_options())
        self.spec = env.spec
        env.close()
        check_env_supports(config, self.spec)
        self.tags = {"map": config.map, "run": options.run}
        self.progress = Progress(
            next_log=config.log_interval, next_checkpoint=config.checkpoint_interval
        )
        self.record = RunRecord(self.run_dir, options.run, config, self.spec)
        self.stop_requested = False
        self.last_checkpoint: str | None = None
        self.last_sources: dict[str, list[int]] = {}
        self.saved_versions = 0
        cfg = config.to_dict()
        cpus = float(ray.cluster_resources().get("CPU", 1))
        worker_cpus = max(0.1, min(1.0, (cpus - 1) / max(1, options.actors)))
        self._learner = (
            ray.remote(ReplayLearner)
            .options(
                num_cpus=1,
                num_gpus=options.learner_gpus,
                max_concurrency=options.actors + 8,
            )
            .remote(cfg, options.clustering, options.run)
        )
        self._worker_cls = ray.remote(RolloutWorker).options(num_cpus=worker_cpus)
        self._eval = (
            ray.remote(EvalWorker).options(num_cpus=0).remote(cfg, self._learner, options.run)
        )
        self._learner_answered = False
        self.incarnations = dict.fromkeys(range(options.actors), 0)
        self.workers: dict[int, Any] = {}

    def request_stop(self) -> None:
        """End the run at the next poll with a checkpoint (safe from a signal handler)."""
        self.stop_requested = True

    # -- the learner, guarded: its death ends the run with a one-line message ----------------

    def _learner_call(self, method: str, *args: Any) -> Any:
        timeout = LEARNER_TIMEOUT_S if self._learner_answered else LEARNER_START_TIMEOUT_S
        try:
            answer = ray.get(getattr(self._learner, method).remote(*args), timeout=timeout)
            self._learner_answered = True
            return answer
        except RayActorError:
            why = "died"
        except GetTimeoutError:
            why = f"did not answer {method}() within {timeout:.0f} s"
        except RayError as exc:
            why = f"failed: {str(exc).strip().splitlines()[-1]}"
        last = self.last_checkpoint or "none"
        raise RunFailed(f"the replay learner {why}; last checkpoint: {last}") from None

    def restore(self, ckpt: Checkpoint) -> None:
        self._learner_call("restore", ckpt)
        p = ckpt.documents.get("driver")
        if p:
            self.progress = Progress(**p)

    # -- rollout workers ---------------------------------------------------------------------

    def _start_worker(self, actor_id: int) -> Any:
        worker = self._worker_cls.remote(
            self.config.to_dict(),
            self._learner,
            actor_id,
            self.incarnations[actor_id],
            self.options.run,
        )
        self.workers[actor_id] = worker
        return worker

    def _restart_worker(self, actor_id: int) -> Any:
        self.incarnations[actor_id] += 1
        self.progress.restarts += 1
        metrics.counter("rode_actor_restarts").inc(1, tags=self.tags)
        return self._start_worker(actor_id)

    # -- checkpoints -------------------------------------------------------------------------

    def save(self, stats: dict[str, Any]) -> str:
        ckpt: Checkpoint = self._learner_call("checkpoint")
        ckpt.metadata = run_metadata(
            self.config,
            self.spec,
            stats["env_steps"],
            stats["learner_steps"],
            stats["role_space_version"],
            self.progress.last_test,
        )
        ckpt.documents["driver"] = vars(self.progress)
        self.last_checkpoint = self.sink(ckpt)
        self.record.checkpoint_saved(self.last_checkpoint)
        self.saved_versions += 1
        metrics.gauge("rode_registry_versions").set(self.saved_versions, tags=self.tags)
        metrics.gauge("rode_checkpoint_env_steps").set(stats["env_steps"], tags=self.tags)
        return self.last_checkpoint

    # -- the loop ------------------------------------------------------------------------------

    def _row(self, stats: dict[str, Any], steps_per_s: float, rollout: dict[str, float]) -> dict:
        row = {
            **{k: v for k, v in stats.items() if k not in ("role_action_spaces", "sources")},
            "steps_per_s": steps_per_s,
            "actor_restarts": self.progress.restarts,
            "actor_env_steps": rollout["env_steps"],
            **self.progress.last_test,
        }
        return row

    def run(self) -> dict[str, Any]:
        cfg, p = self.config, self.progress
        self._learner_call("start")
        self._started = time.perf_counter()
        inflight: dict[ray.ObjectRef, int] = {}
        for actor_id in self.incarnations:
            inflight[self._start_worker(actor_id).collect.remote(COLLECT_STEPS)] = actor_id
        rollout = {"env_steps": 0.0}
        eval_ref: ray.ObjectRef | None = None
        stats = self._learner_call("stats")
        clock = (time.perf_counter(), stats["env_steps"])
        last_said = time.perf_counter()
        row: dict[str, Any] = {}
        while stats["env_steps"] < cfg.steps and not self.stop_requested:
            ready, _ = ray.wait(list(inflight), num_returns=1, timeout=1.0)
            for ref in ready:
                actor_id = inflight.pop(ref)
                try:
                    rollout["env_steps"] += ray.get(ref)["env_steps"]
                    worker = self.workers[actor_id]
                except RayActorError:
                    self._learner_call("status")  # a dead learner ends the run instead
                    worker = self._restart_worker(actor_id)
                inflight[worker.collect.remote(COLLECT_STEPS)] = actor_id
            if eval_ref is not None and ray.wait([eval_ref], timeout=0)[0]:
                p.last_test = ray.get(eval_ref)
                eval_ref = None
            stats = self._learner_call("stats")
            if stats["role_space_version"] > self.record.fit_version:
                self.record.role_fit(
                    stats["env_steps"],
                    stats["role_space_version"],
                    *self._learner_call("action_repr"),
                )
            if stats["env_steps"] >= p.next_eval and eval_ref is None:
                eval_ref = self._eval.evaluate.remote(
                    cfg.eval_episodes, cfg.seed + EVAL_SEED_OFFSET
                )
                p.next_eval += cfg.eval_interval
            now = time.perf_counter()
            rate = (stats["env_steps"] - clock[1]) / max(now - clock[0], 1e-9)
            # The row at the budget is written by _finish, after the final evaluation.
            if p.next_log <= stats["env_steps"] < cfg.steps:
                row = self._row(self._learner_call("stats", True), rate, rollout)
                append_row(self.metrics_path, row)
                self._say(row)
                clock, last_said = (now, stats["env_steps"]), now
                p.next_log += cfg.log_interval
            elif now - last_said > PROGRESS_SECONDS:
                self._say(self._row(stats, rate, rollout))
                last_said = now
            if stats["env_steps"] >= p.next_checkpoint:
                self.save(stats)
                p.next_checkpoint += cfg.checkpoint_interval
        return self._finish(inflight, stats, rollout)

    def _finish(
        self, inflight: dict[ray.ObjectRef, int], stats: dict[str, Any], rollout: dict
    ) -> dict[str, Any]:
        for worker in self.workers.values():
            ray.kill(worker)
        self._learner_call("stop")
        cfg = self.config
        self.progress.last_test = ray.get(
            self._eval.evaluate.remote(cfg.eval_episodes, cfg.seed + EVAL_SEED_OFFSET)
        )
        stats = self._learner_call("stats", True)
        self.last_sources = stats["sources"]
        row = self._row(
            stats, rollout["env_steps"] / (time.perf_counter() - self._started), rollout
        )
        append_row(self.metrics_path, row)
        self.save(stats)
        action_repr, spaces = self._learner_call("action_repr")
        write_run_plots(self.run_dir, cfg, self.spec, action_repr, spaces)
        ray.kill(self._eval)
        ray.kill(self._learner)
        return row | {"stopped": self.stop_requested}

    def _say(self, row: dict[str, Any]) -> None:
        if not self.quiet:
            say(row, self.config.steps)
