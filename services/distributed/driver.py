"""The distributed wiring: the replay learner and rollout workers as Ray actors, run on the
schedule of ``rode.training_loop`` (the same as one process: the same rows, progress lines,
checkpoints and plots).

``RayLearner`` is the loop's learner handle: it starts the actors, restarts rollout workers
that die, and turns a learner that dies or stops answering into a one-line ``RunFailed``.
"""

from __future__ import annotations

import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import ray
from ray._private import ray_constants
from ray.exceptions import GetTimeoutError, RayActorError, RayError
from ray.util.placement_group import PlacementGroup, placement_group, remove_placement_group
from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

from rode.checkpoint import Checkpoint
from rode.config import Config
from rode.envs.registry import env_spec
from rode.learner import check_env_supports
from rode.training_loop import CheckpointSink, Clock, LearnerStats, Progress, TrainingLoop
from services.distributed import metrics
from services.distributed.learner_ranks import LearnerRank, cpu_shares
from services.distributed.replay_learner import ReplayLearner
from services.distributed.rollout import EvalWorker, RolloutWorker
from services.errors import RunFailed

COLLECT_STEPS = 25  # actor steps per collect call: a restart loses at most this much work
POLL_S = 1.0  # the longest advance() waits for a rollout worker
LEARNER_TIMEOUT_S = 60.0  # a learner that takes longer to answer a call is taken for dead
# ...except for its first answer, which waits for Ray to start the actor's process and for
# it to import torch: over 60 s on a 2-core machine with two busy processes beside it.
LEARNER_START_TIMEOUT_S = 300.0
LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"  # "1": a local Ray on every interface
# A local Ray whose raylet does not register in 30 s raises a bare Exception with this text.
# It happened in 2 of 16 back-to-back `make run`s beside a paused sweep (no raylet log at
# all); a second start went through each time it was tried.
RAY_START_TIMEOUT = "timed out during startup"
RAY_START_ATTEMPTS = 2


@dataclass
class DistributedOptions:
    actors: int
    run: str
    clustering: str | None = None
    learner_gpus: float = 0.0  # per learner rank
    clustering_token: str | None = None
    clustering_ca: str | None = None  # a PEM path readable where the learner runs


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
    if LOOPBACK_ENV not in os.environ:
        # Ray binds the node's address on every interface unless it takes the node for a
        # one-machine install (its default on macOS and Windows), and then uses loopback. A
        # local Ray is one machine: loopback, unless the variable asks otherwise. Ray reads it
        # on import, so this process's copy is set too; the processes Ray starts read the env.
        os.environ[LOOPBACK_ENV] = "0"
        ray_constants.ENABLE_RAY_CLUSTER = False
    if "RAY_TMPDIR" not in os.environ:
        kwargs["_temp_dir"] = str(private_temp_dir())
    for attempt in range(1, RAY_START_ATTEMPTS + 1):
        try:
            ray.init(
                num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False, **kwargs
            )
            return
        except Exception as exc:
            if RAY_START_TIMEOUT not in str(exc):
                raise
            # The failed node's processes are Ray's to end: it stops them when this one exits.
            ray.shutdown()
            if attempt == RAY_START_ATTEMPTS:
                raise RunFailed(
                    f"a local Ray did not start in {RAY_START_ATTEMPTS} tries: {exc}"
                ) from None
            print(f"a local Ray did not start ({exc}); starting another", file=sys.stderr)


def private_temp_dir() -> Path:
    """A dir for a local Ray's session dirs, inside a root that only this user can enter.

    Ray makes its temp dir and the session, log and socket dirs in it world-writable (0777),
    so on a shared machine anyone could plant files there; a 0700 parent closes that. A root
    of that name owned by someone else (or a link) is refused rather than used.
    """
    root = Path(tempfile.gettempdir()) / f"rode-ray-{os.getuid()}"
    root.mkdir(mode=0o700, exist_ok=True)
    if root.is_symlink() or root.stat().st_uid != os.getuid():
        raise RunFailed(f"{root} belongs to another user: set RAY_TMPDIR to a dir of your own")
    root.chmod(0o700)
    return root / "ray"


def default_actors(learner_ranks: int = 1) -> int:
    """One rollout worker per core beyond the learner ranks', at least one."""
    cpus = int(ray.cluster_resources().get("CPU", os.cpu_count() or 1))
    return max(1, cpus - learner_ranks)


def learner_placement(ranks: int, cpus: float, gpus: float) -> PlacementGroup:
    """The learner ranks' bundles, packed onto as few nodes as hold them (the all-reduce is
    cheapest within a node); RunFailed if the cluster cannot hold them."""
    bundle = {"CPU": cpus, **({"GPU": gpus} if gpus else {})}
    group = placement_group([bundle] * ranks, strategy="PACK")
    try:
        ray.get(group.ready(), timeout=LEARNER_START_TIMEOUT_S)
    except GetTimeoutError:
        remove_placement_group(group)
        raise RunFailed(
            f"the cluster cannot hold {ranks} learner ranks of {bundle} within"
            f" {LEARNER_START_TIMEOUT_S:.0f} s"
        ) from None
    return group


class RayLearner:
    """The ``LearnerHandle`` of a distributed run: the replay learner actor, the rollout
    workers that feed it and the evaluation worker."""

    def __init__(
        self,
        config: Config,
        options: DistributedOptions,
        learner_cls: type[ReplayLearner] = ReplayLearner,
        worker_cls: type[RolloutWorker] = RolloutWorker,
    ) -> None:
        """``learner_cls`` and ``worker_cls`` let a benchmark run instrumented subclasses."""
        self.config, self.options = config, options
        cfg = config.to_dict()
        cpus = float(ray.cluster_resources().get("CPU", 1))
        ranks = config.learner_ranks
        if ranks > 1:  # a core per rank: a second unroll thread would take another rank's
            cfg["learner_unroll_threads"] = 1
        rank_cpus, worker_cpus = cpu_shares(cpus, ranks, options.actors)
        resources = {"num_cpus": rank_cpus, "num_gpus": options.learner_gpus}
        self._placement: PlacementGroup | None = None
        placed: list[dict[str, Any]] = [{}]
        if ranks > 1:
            self._placement = learner_placement(ranks, rank_cpus, options.learner_gpus)
            placed = [
                {
                    "scheduling_strategy": PlacementGroupSchedulingStrategy(
                        self._placement, placement_group_bundle_index=i
                    )
                }
                for i in range(ranks)
            ]
        self.ranks: list[Any] = [
            ray.remote(LearnerRank).options(**resources, **placed[i]).remote(cfg, i)
            for i in range(1, ranks)
        ]
        # Actor handles are Any: Ray's stubs do not type ``handle.method.remote``.
        self.learner: Any = (
            ray.remote(learner_cls)
            .options(**resources, **placed[0], max_concurrency=options.actors + 8)
            .remote(
                cfg,
                options.clustering,
                options.run,
                options.clustering_token,
                options.clustering_ca,
                self.ranks,
            )
        )
        self._worker_cls: Any = ray.remote(worker_cls).options(num_cpus=worker_cpus)
        self._eval: Any = (
            ray.remote(EvalWorker).options(num_cpus=0).remote(cfg, self.learner, options.run)
        )
        self._eval_ref: ray.ObjectRef | None = None
        self._answered = False
        self.tags = {"map": config.map, "run": options.run}
        self.incarnations = dict.fromkeys(range(options.actors), 0)
        self.workers: dict[int, Any] = {}
        self._inflight: dict[ray.ObjectRef, int] = {}  # collect calls -> the worker's id
        self.restarts = 0
        self.actor_env_steps = 0
        self._checkpoints = 0  # taken by this process, for the registry versions gauge
        self.last_sources: dict[str, list[int]] = {}
        self.clustering_failure_kinds: dict[str, int] = {}
        self._clustering_failures = 0

    def _answer(self, call: ray.ObjectRef, what: str) -> Any:
        """The learner's answer to ``call``; if it died or hangs, RunFailed naming ``what``."""
        timeout = LEARNER_TIMEOUT_S if self._answered else LEARNER_START_TIMEOUT_S
        try:
            answer = ray.get(call, timeout=timeout)
            self._answered = True
            return answer
        except RayActorError:
            why = "died"
        except GetTimeoutError:
            why = f"did not answer {what} within {timeout:.0f} s"
        except RayError as exc:
            why = f"failed: {str(exc).strip().splitlines()[-1]}"
        raise RunFailed(f"the replay learner {why}") from None

    # -- rollout workers ---------------------------------------------------------------------

    def _start_worker(self, actor_id: int) -> None:
        worker = self._worker_cls.remote(
            self.config.to_dict(),
            self.learner,
            actor_id,
            self.incarnations[actor_id],
            self.options.run,
        )
        self.workers[actor_id] = worker
        self._inflight[worker.collect.remote(COLLECT_STEPS)] = actor_id

    def _restart_worker(self, actor_id: int) -> None:
        self.incarnations[actor_id] += 1
        self.restarts += 1
        metrics.counter("rode_actor_restarts").inc(1, tags=self.tags)
        self._start_worker(actor_id)

    # -- the handle --------------------------------------------------------------------------

    def start(self) -> None:
        self._answer(self.learner.start.remote(), "start()")
        for actor_id in self.incarnations:
            self._start_worker(actor_id)

    def advance(self) -> Clock:
        """Hand back finished collect calls and issue the next; restart workers that died."""
        ready, _ = ray.wait(list(self._inflight), num_returns=1, timeout=POLL_S)
        for ref in ready:
            actor_id = self._inflight.pop(ref)
            try:
                self.actor_env_steps += ray.get(ref)["env_steps"]
            except RayActorError:
                self._answer(self.learner.status.remote(), "status()")  # a dead learner ends it
                self._restart_worker(actor_id)
                continue
            self._inflight[self.workers[actor_id].collect.remote(COLLECT_STEPS)] = actor_id
        stats = self.stats()  # also refreshes the learner's gauges, about once a second
        return Clock(stats.env_steps, stats.episodes, stats.role_space_version, self.restarts)

    def stats(self, new_window: bool = False) -> LearnerStats:
        stats: LearnerStats = self._answer(self.learner.stats.remote(new_window), "stats()")
        stats.extra |= {"actor_restarts": self.restarts, "actor_env_steps": self.actor_env_steps}
        if stats.clustering_failures > self._clustering_failures:
            self._clustering_failures = stats.clustering_failures
            self._note_clustering_failures()
        return stats

    def _note_clustering_failures(self) -> None:
        """A line for each kind of failed role fit seen first (the learner's own lines go to
        its Ray log only)."""
        kinds = self._answer(self.learner.clustering_failure_kinds.remote(), "failures")
        for kind in kinds.keys() - self.clustering_failure_kinds.keys():
            print(
                f"role fit failed, the first {kind} from {self.options.clustering}; role spaces"
                " kept, retried at the next fit point",
                file=sys.stderr,
            )
        self.clustering_failure_kinds = kinds

    def action_repr(self) -> Any:
        return self._answer(self.learner.action_repr.remote(), "action_repr()")

    def start_evaluation(self, episodes: int, seed: int) -> None:
        self._eval_ref = self._eval.evaluate.remote(episodes, seed)

    def evaluation(self, wait: bool = False) -> dict[str, Any] | None:
        if self._eval_ref is None or not (wait or ray.wait([self._eval_ref], timeout=0)[0]):
            return None
        result, self._eval_ref = ray.get(self._eval_ref), None
        return result

    def checkpoint(self) -> Checkpoint:
        ckpt: Checkpoint = self._answer(self.learner.checkpoint.remote(), "checkpoint()")
        self._checkpoints += 1
        metrics.gauge("rode_registry_versions").set(self._checkpoints, tags=self.tags)
        env_steps = ckpt.documents["replay_learner"]["env_steps"]
        metrics.gauge("rode_checkpoint_env_steps").set(env_steps, tags=self.tags)
        return ckpt

    def restore(self, ckpt: Checkpoint, progress: Progress) -> None:
        self._answer(self.learner.restore.remote(ckpt), "restore()")
        self.restarts = progress.restarts

    def stop(self) -> None:
        for worker in self.workers.values():
            ray.kill(worker)
        self._answer(self.learner.stop.remote(), "stop()")
        self.last_sources = self._answer(self.learner.sources.remote(), "sources()")

    def close(self) -> None:
        """Every actor of the run, gone (after ``stop`` or after a failure)."""
        for actor in [*self.workers.values(), self._eval, self.learner, *self.ranks]:
            ray.kill(actor)
        if self._placement is not None:
            remove_placement_group(self._placement)


class DistributedTrainer(TrainingLoop):
    """A distributed run: ``TrainingLoop`` over a ``RayLearner``."""

    def __init__(
        self,
        config: Config,
        run_dir: str | Path,
        options: DistributedOptions,
        sink: CheckpointSink,
        quiet: bool = False,
    ) -> None:
        spec = env_spec(config.map, **config.env_options())
        check_env_supports(config, spec)
        self._learner = RayLearner(config, options)
        super().__init__(config, spec, self._learner, run_dir, options.run, sink, quiet)

    @property
    def clustering_failure_kinds(self) -> dict[str, int]:
        """Failed role fits by status code, as the learner last reported them."""
        return self._learner.clustering_failure_kinds

    def run(self) -> dict[str, Any]:
        try:
            return super().run()
        except RunFailed as exc:
            self._learner.close()  # what is left of the run would hold its CPUs
            raise RunFailed(f"{exc}; last checkpoint: {self.last_checkpoint or 'none'}") from None
