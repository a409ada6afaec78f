"""Data-parallel learner ranks on Ray: ranks 1..N-1 of the replay learner, and rank 0's
handle on them.

Rank 0 is the ``ReplayLearner``: it owns the replay, the rate limiter, sampling, publishing,
role fits and checkpoints. Each update it deals the sampled batch's episodes out
(``rode.data_parallel``), sends every other rank its share and computes its own; the ranks'
gradients meet in one all-reduce of a ``torch.distributed`` group (gloo on CPU, NCCL on GPU)
and every rank takes the same optimiser step. The other ranks only compute: they hold a copy
of the ``Learner`` that rank 0 overwrites at the start and at every restore, and follow its
role fits. Their calls run in order (one at a time per actor), so a role fit sent before the
next update is in force for it.
"""

from __future__ import annotations

import datetime
import socket
from typing import Any, NamedTuple

import ray
import torch
import torch.distributed as dist
from ray.exceptions import GetTimeoutError, RayActorError, RayError

from rode.checkpoint import Checkpoint
from rode.config import Config, apply
from rode.data_parallel import shard, shard_indices
from rode.envs.registry import env_spec
from rode.episode_buffer import Batch
from rode.learner import Learner

# The first collective waits for every rank's process to start and import torch.
GROUP_TIMEOUT_S = 300.0


class RankFailed(RuntimeError):
    """A learner rank died or stopped answering: the run ends, and ``--resume`` continues."""


def learner_device() -> str:
    """cuda when Ray gave this actor a GPU, else cpu."""
    return "cuda" if ray.get_gpu_ids() and torch.cuda.is_available() else "cpu"


def join_group(rank: int, world: int, address: str, device: str) -> None:
    """Join the process group of the ranks; blocks until all ``world`` have joined."""
    dist.init_process_group(
        "nccl" if device == "cuda" else "gloo",
        init_method=f"tcp://{address}",
        rank=rank,
        world_size=world,
        timeout=datetime.timedelta(seconds=GROUP_TIMEOUT_S),
    )


def free_address() -> str:
    """HOST:PORT on this node for the group's rendezvous (the port free when asked)."""
    host = ray.util.get_node_ip_address()
    with socket.socket() as s:
        s.bind((host, 0))
        return f"{host}:{s.getsockname()[1]}"


class LearnerRank:
    """Rank 1..N-1: a Learner that computes its share of each update."""

    def __init__(self, config: dict[str, Any], rank: int) -> None:
        cfg = apply(Config(), config).validate()
        if cfg.learner_threads:
            torch.set_num_threads(cfg.learner_threads)
        self.rank = rank
        self.device = learner_device()
        self.learner = Learner(env_spec(cfg.map, **cfg.env_options()), cfg, device=self.device)

    def join(self, world: int, address: str) -> None:
        join_group(self.rank, world, address, self.device)

    def restore(self, ckpt: Checkpoint) -> None:
        self.learner.restore(ckpt)

    def checkpoint(self) -> Checkpoint:
        """What this rank holds: equal to rank 0's after every update."""
        return self.learner.checkpoint()

    def update(self, share: Batch, env_steps: int) -> None:
        self.learner.update(share, env_steps)

    def apply_role_fit(self, spaces: list[list[int]] | None, env_steps: int) -> None:
        self.learner.apply_role_fit(spaces, env_steps)

    def stop(self) -> None:
        if dist.is_initialized():
            dist.destroy_process_group()


class Dealt(NamedTuple):
    """A batch dealt out: rank 0's share, and every other rank's in the object store."""

    own: Batch
    others: list[ray.ObjectRef]


class RankGroup:
    """Rank 0's side, for the ``ReplayLearner``: its learner and the other ranks as one. With
    no other ranks it is the learner alone, and joins no process group."""

    def __init__(self, ranks: list[Any], learner: Learner) -> None:
        """Join the group with ``ranks`` (Ray handles of ``LearnerRank``) and make them copies
        of ``learner``."""
        self.ranks, self.learner = ranks, learner
        self.world = len(ranks) + 1
        if ranks:
            address = free_address()
            joined = [r.join.remote(self.world, address) for r in ranks]
            join_group(0, self.world, address, str(learner.device))
            self._wait(joined, GROUP_TIMEOUT_S)
            self.sync()

    def _wait(self, refs: list[ray.ObjectRef], timeout: float = GROUP_TIMEOUT_S) -> None:
        """Every call's answer; RankFailed naming the first rank that died or hangs."""
        for rank, ref in enumerate(refs, start=1):
            try:
                ray.get(ref, timeout=timeout)
            except RayActorError:
                raise RankFailed(f"learner rank {rank} died") from None
            except GetTimeoutError:
                raise RankFailed(f"learner rank {rank} did not answer in {timeout:.0f} s") from None
            except RayError as exc:
                why = str(exc).strip().splitlines()[-1]
                raise RankFailed(f"learner rank {rank} failed: {why}") from None

    def sync(self) -> None:
        """Make every rank's learner rank 0's (at the start and after a restore)."""
        if self.ranks:
            ckpt = ray.put(self.learner.checkpoint())
            self._wait([r.restore.remote(ckpt) for r in self.ranks])

    def deal(self, batch: Batch) -> Dealt:
        """Cut ``batch`` into the ranks' shares and put the others' in the object store: the
        replay learner's prefetch thread does it while the current update runs, so copying
        the shares (6-21 ms on 3s5z) is off the update's path."""
        if not self.ranks:
            return Dealt(batch, [])
        own, *others = shard_indices(batch.lengths, self.world)
        return Dealt(shard(batch, own), [ray.put(shard(batch, i)) for i in others])

    def update(self, dealt: Dealt, env_steps: int) -> dict[str, float]:
        """One update of a dealt batch over all ranks; the whole batch's figures."""
        own, others = dealt
        calls = [r.update.remote(ref, env_steps) for r, ref in zip(self.ranks, others, strict=True)]
        try:
            result = self.learner.update(own, env_steps)
        except RuntimeError:  # the collective broke: say which rank took it down
            self._wait(calls, timeout=10.0)
            raise
        self._wait(calls)
        return result

    def apply_role_fit(self, spaces: list[list[int]] | None, env_steps: int) -> None:
        """The other ranks follow the fit rank 0's learner took."""
        self._wait([r.apply_role_fit.remote(spaces, env_steps) for r in self.ranks])

    def stop(self) -> None:
        for r in self.ranks:
            r.stop.remote()
        if dist.is_initialized():
            dist.destroy_process_group()


def cpu_shares(cpus: float, ranks: int, actors: int) -> tuple[float, float]:
    """Logical CPUs for each learner rank and each rollout worker so that all fit in ``cpus``:
    a core per rank and the rest shared by the workers, at least 0.1 each; where that does
    not fit, the ranks give up what the workers need (down to 0.1 each too)."""
    worker = max(0.1, min(1.0, (cpus - ranks) / max(1, actors)))
    rank = max(0.1, min(1.0, (cpus - worker * actors) / ranks))
    return rank, worker
