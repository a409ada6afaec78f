"""The replay learner: a Ray actor holding the episode buffer, the rate limiter and the Learner.

Rollout workers call ``insert`` (which blocks while the learner is behind, by the rate
limiter) and pull weights with ``weights(known_version)``. Three background threads keep the
update busy: one samples and collates the next batch while another runs the current update
(a queue of one batch between them), and a third puts the weights in the object store while
the next update runs. Weights, role action spaces and action representations travel together
as the networks' state dict, snapshotted under the network lock every publish interval and at
every role fit, and published in that order (a snapshot not yet put when a newer one comes is
dropped). A role fit runs on the update thread outside the network lock (on a copy of {z_a};
the new spaces switch in under the lock), so a slow clustering service never holds up a
checkpoint or a weight pull. With ``learner_ranks`` > 1 this actor is rank 0 of the
data-parallel update (``services.distributed.learner_ranks``).
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import ray
import torch

from rode.checkpoint import Checkpoint
from rode.config import Config, apply
from rode.envs.registry import env_spec
from rode.episode_buffer import (
    Episode,
    EpisodeBuffer,
    replay_from_checkpoint,
    replay_to_checkpoint,
)
from rode.learner import Learner
from rode.rate_limiter import RateLimiter
from rode.reporting import role_counts
from rode.training_loop import LearnerStats
from services.clustering import make_clusterer
from services.distributed import metrics
from services.distributed.learner_ranks import Dealt, RankGroup, learner_device

RECENT_EPISODES = 100


class ReplayLearner:
    def __init__(
        self,
        config: dict[str, Any],
        clustering: str | None,
        run: str,
        clustering_token: str | None = None,
        clustering_ca: str | None = None,
        ranks: list[Any] | None = None,
    ) -> None:
        """``ranks``: Ray handles of the other learner ranks (``LearnerRank``), if any."""
        self.config = cfg = apply(Config(), config).validate()
        if cfg.learner_threads:
            torch.set_num_threads(cfg.learner_threads)
        torch.manual_seed(cfg.seed)
        self.spec = env_spec(cfg.map, **cfg.env_options())
        self.tags = {"map": cfg.map, "run": run}
        device = learner_device()
        clusterer = make_clusterer(clustering, clustering_token, clustering_ca)
        self.learner = Learner(self.spec, cfg, clusterer, device)
        self.ranks = RankGroup(ranks or [], self.learner)
        self._pin = device == "cuda"  # page-locked batches copy to the GPU asynchronously
        self.buffer = EpisodeBuffer(cfg.buffer_size, cfg.seed, cfg.replay_float16)
        self.limiter = RateLimiter(cfg.samples_per_insert, cfg.batch_size, cfg.batch_size)
        self.env_steps = 0
        self.episodes = 0
        self.duplicates = 0
        self._published: tuple[int, ray.ObjectRef | None] = (0, None)  # (version, weights)
        self._last_seq: dict[tuple[int, int], int] = {}
        self._recent: deque[tuple[float, bool]] = deque(maxlen=RECENT_EPISODES)
        self._losses: dict[str, list[float]] = {}
        self._lags: list[int] = []
        self._role_counts = np.zeros(self.learner.networks.n_roles, dtype=np.int64)
        # actor id -> [episodes, first policy version, last policy version, last incarnation]
        self._sources: dict[int, list[int]] = {}
        self._lock = threading.Lock()  # the buffer and the counters
        self._net_lock = threading.Lock()  # the networks: updates vs. checkpoints
        self._stop = threading.Event()
        self._error: str | None = None
        self._batches: queue.Queue[tuple[Dealt, int]] = queue.Queue(maxsize=1)
        self._outbox: queue.Queue[dict[str, torch.Tensor]] = queue.Queue(maxsize=1)
        self._threads = [
            threading.Thread(target=self._guarded(loop), daemon=True)
            for loop in (self._sample_loop, self._train_loop, self._publish_loop)
        ]
        self._publish(self._snapshot())

    # -- called by rollout workers -----------------------------------------------------------

    def insert(self, episodes: list[Episode]) -> dict[str, Any]:
        """Add episodes (dropping ones already seen), blocking while the learner is behind."""
        cfg = self.config
        inserted = 0
        for ep in episodes:
            key = (ep.actor_id, ep.incarnation)
            if ep.seq <= self._last_seq.get(key, -1):
                self.duplicates += 1
                continue
            if not self.limiter.await_insert():
                break
            with self._lock:
                self.buffer.add(ep)
                self._last_seq[key] = ep.seq
                self.env_steps += ep.length
                self.episodes += 1
                self._recent.append((ep.episode_return, ep.battle_won))
                lag = self.version - ep.policy_version
                src = self._sources.setdefault(ep.actor_id, [0, ep.policy_version, 0, 0])
                src[0] += 1
                src[2:] = [ep.policy_version, ep.incarnation]
                self._lags.append(lag)
                if cfg.uses_roles:
                    self._role_counts += role_counts(
                        [ep], len(self._role_counts), cfg.role_interval
                    )
            self.limiter.commit_insert()
            metrics.policy_lag().observe(lag, tags=self.tags)
            inserted += 1
        if inserted:  # duplicates and episodes refused at shutdown are not counted
            metrics.counter("rode_episodes").inc(inserted, tags=self.tags)
        return self.status()

    def status(self) -> dict[str, Any]:
        return {
            "version": self.version,
            "env_steps": self.env_steps,
            "epsilon": self.config.epsilon_at(self.env_steps),
        }

    @property
    def version(self) -> int:
        """The published weights' version, 1 from the start (the initial weights)."""
        return self._published[0]

    def weights(self, known_version: int) -> tuple[int, tuple[ray.ObjectRef], float] | None:
        """The latest weights if newer than ``known_version`` (the ref is wrapped, not resolved)."""
        version, ref = self._published
        if known_version >= version or ref is None:
            return None
        return version, (ref,), self.config.epsilon_at(self.env_steps)

    # -- the training thread -----------------------------------------------------------------

    def start(self) -> None:
        for thread in self._threads:
            thread.start()

    def _snapshot(self) -> dict[str, torch.Tensor]:
        """The networks' state on the CPU (under the network lock: a consistent one)."""
        return {k: v.detach().cpu().clone() for k, v in self.learner.networks.state_dict().items()}

    def _publish(self, state: dict[str, torch.Tensor]) -> None:
        """``state`` in the object store as the next version (the version and its weights
        change as one, for ``weights``)."""
        self._published = (self.version + 1, ray.put(state))
        metrics.gauge("rode_weight_version").set(self.version, tags=self.tags)

    def _offer(self, state: dict[str, torch.Tensor]) -> None:
        """Hand ``state`` to the publishing thread, in place of one it has not taken yet
        (only the update thread offers, so the slot is free after the drain)."""
        with contextlib.suppress(queue.Empty):
            self._outbox.get_nowait()
        self._outbox.put_nowait(state)

    def _publish_loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._publish(self._outbox.get(timeout=0.2))
            except queue.Empty:
                continue

    def _guarded(self, loop: Callable[[], None]) -> Callable[[], None]:
        """``loop`` with its exception kept for ``stats()`` to raise to the driver."""

        def run() -> None:
            try:
                loop()
            except Exception:
                self._error = traceback.format_exc(limit=5)
                self._stop.set()

        return run

    def _sample_loop(self) -> None:
        """Draw the next batch while the current update runs."""
        cfg = self.config
        while not self._stop.is_set():
            if not self.limiter.await_sample(timeout=0.2):
                continue
            with self._lock:
                sampled = self.buffer.sample(cfg.batch_size)
                env_steps = self.env_steps
            if self._pin:
                sampled = sampled.pin_memory()
            batch = self.ranks.deal(sampled)
            while not self._stop.is_set():
                try:
                    self._batches.put((batch, env_steps), timeout=0.2)
                    break
                except queue.Full:
                    continue

    def _train_loop(self) -> None:
        while not self._stop.is_set():
            try:
                batch, env_steps = self._batches.get(timeout=0.2)
            except queue.Empty:
                continue
            self._update_once(batch, env_steps)

    def _update_once(self, batch: Dealt, env_steps: int) -> None:
        cfg, learner = self.config, self.learner
        start = time.perf_counter()
        with self._net_lock:
            result = self.ranks.update(batch, env_steps)
            request = learner.role_fit_request(env_steps)
            if request is None and learner.updates % cfg.publish_interval == 0:
                self._offer(self._snapshot())
        metrics.update_latency().observe(time.perf_counter() - start, tags=self.tags)
        metrics.counter("rode_learner_updates").inc(1, tags=self.tags)
        if request is not None:
            # k-means, maybe over gRPC with retries: outside the network lock, so checkpoints
            # and weight pulls answer meanwhile; the new spaces switch in under it.
            spaces = learner.fit_roles(request)
            with self._net_lock:
                learner.apply_role_fit(spaces, env_steps)
                self.ranks.apply_role_fit(spaces, env_steps)
                self._offer(self._snapshot())
        for key, value in result.items():
            self._losses.setdefault(key, []).append(value)

    # -- called by the driver ----------------------------------------------------------------

    def stats(self, new_window: bool = False) -> LearnerStats:
        """Counters plus means over the current window (losses, policy lag, role counts);
        ``new_window`` starts the next one. Raises if the training thread crashed."""
        if self._error:
            raise RuntimeError(f"learner thread failed: {self._error}")
        cfg, learner = self.config, self.learner
        with self._lock:
            losses, lags, counts = dict(self._losses), list(self._lags), self._role_counts.copy()
            if new_window:
                self._losses, self._lags = {}, []
                self._role_counts = np.zeros_like(self._role_counts)
            recent = list(self._recent)
            stats = LearnerStats.of(
                learner,
                self.env_steps,
                self.episodes,
                extra={
                    "version": self.version,
                    "replay_size": len(self.buffer),
                    "replay_bytes": self.buffer.nbytes,
                    "samples_per_insert": self.limiter.actual(),
                    "samples_per_insert_target": cfg.samples_per_insert,
                    "duplicates": self.duplicates,
                },
            )
        window = stats.window
        if cfg.uses_roles:
            window["role_counts"] = counts.tolist()
        window |= {k: float(np.mean(v)) for k, v in losses.items()}
        if lags:
            window["policy_lag"] = float(np.mean(lags))
        if recent:
            window["return_mean"] = float(np.mean([r for r, _ in recent]))
            window["battle_won_mean"] = float(np.mean([w for _, w in recent]))
        self._report(stats.row())
        return stats

    def _report(self, row: dict[str, Any]) -> None:
        for name, key in [
            ("rode_replay_size", "replay_size"),
            ("rode_samples_per_insert", "samples_per_insert"),
            ("rode_samples_per_insert_target", "samples_per_insert_target"),
            ("rode_epsilon", "epsilon"),
            ("rode_role_space_version", "role_space_version"),
            ("rode_clustering_failures", "clustering_failures"),
            ("rode_train_win_rate", "battle_won_mean"),
            ("rode_train_return", "return_mean"),
            ("rode_td_loss", "td_loss"),
            ("rode_role_td_loss", "role_td_loss"),
            ("rode_encoder_loss", "encoder_loss"),
        ]:
            if row.get(key) is not None:
                metrics.gauge(name).set(float(row[key]), tags=self.tags)

    def clustering_failure_kinds(self) -> dict[str, int]:
        """Failed role fits by status code (a gRPC clusterer's; none fitting in process)."""
        return dict(getattr(self.learner.clusterer, "failure_kinds", {}))

    def sources(self) -> dict[str, list[int]]:
        """Per rollout worker id: [episodes, first policy version, last one, last incarnation]."""
        with self._lock:
            return {str(k): list(v) for k, v in self._sources.items()}

    def checkpoint(self) -> Checkpoint:
        with self._net_lock, self._lock:
            ckpt = self.learner.checkpoint()
            ckpt.documents["replay_learner"] = {
                "env_steps": self.env_steps,
                "episodes": self.episodes,
                "inserts": self.limiter.inserts,
                "samples": self.limiter.samples,
            }
            if self.config.save_replay:  # the rollout workers' RNGs are theirs: not here
                replay_to_checkpoint(ckpt, self.buffer, self.limiter)
            return ckpt

    def restore(self, ckpt: Checkpoint) -> None:
        with self._net_lock, self._lock:
            self.learner.restore(ckpt)
            state = ckpt.documents["replay_learner"]
            self.env_steps, self.episodes = state["env_steps"], state["episodes"]
            replay_from_checkpoint(ckpt, self.buffer, self.limiter, self.spec)
            self.ranks.sync()
            self._publish(self._snapshot())  # before start(): the workers' first pull

    def action_repr(self) -> tuple[torch.Tensor, list[list[int]]]:
        with self._net_lock:
            return self.learner.networks.action_repr.cpu().clone(), self.learner.role_action_spaces

    def stop(self) -> None:
        self._stop.set()
        self.limiter.close()
        for thread in self._threads:
            if thread.is_alive():
                thread.join(timeout=30)
        self.ranks.stop()
