"""``rode bench learner --ranks 1,2``: ms per update with N data-parallel learner ranks.

Every N runs the same updates of the same batch from the same weights, this process as rank
0 of a ``RankGroup`` with N - 1 ``LearnerRank`` actors on a local Ray (none, and no Ray, for
N = 1). The first update's figures are compared with one
learner's (``loss_abs_diff``: they are the same update), and rank 0's time in the gradient
all-reduce is reported on its own; it includes waiting for the slowest rank's share.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import Any

import torch

from rode import data_parallel
from rode.checkpoint import Checkpoint
from rode.config import Config
from rode.envs.base import EnvSpec
from rode.episode_buffer import Batch
from rode.learner import Learner
from services.bench.learner import phase_two, synthetic_batch


@contextmanager
def timed_all_reduce() -> Iterator[list[float]]:
    """Seconds spent in ``data_parallel.all_reduce_gradients`` while inside, in [0]."""
    inner, spent = data_parallel.all_reduce_gradients, [0.0]

    def timed(parameters: Iterable[torch.nn.Parameter]) -> None:
        begin = time.perf_counter()
        inner(parameters)
        spent[0] += time.perf_counter() - begin

    data_parallel.all_reduce_gradients = timed
    try:
        yield spent
    finally:
        data_parallel.all_reduce_gradients = inner


def _time_ranks(
    n: int, spec: EnvSpec, config: Config, initial: Checkpoint, b: Batch, repeats: int
) -> tuple[dict[str, float], float, float]:
    """(the first update's figures, ms per update, ms of it in the all-reduce) with n ranks."""
    from services.distributed.driver import connect_ray
    from services.distributed.learner_ranks import LearnerRank, RankGroup

    # isort: split
    import ray  # after services.distributed, which sets RAY_AUTH_MODE for ray's import

    learner = Learner(spec, config)
    learner.restore(initial)
    others: list[Any] = []
    if n > 1:
        connect_ray(None)
        others = [ray.remote(LearnerRank).remote(config.to_dict(), r) for r in range(1, n)]
    group = RankGroup(others, learner)
    try:
        with timed_all_reduce() as spent:
            first = group.update(group.deal(b), 0)
            spent[0] = 0.0
            begin = time.perf_counter()
            for _ in range(repeats):
                group.update(group.deal(b), 0)
            seconds = time.perf_counter() - begin
    finally:
        group.stop()
        for actor in others:
            ray.kill(actor)
    return first, seconds / repeats * 1000, spent[0] / repeats * 1000


def bench_ranks(
    spec: EnvSpec,
    config: Config,
    batch: int,
    t: int,
    repeats: int,
    ranks: list[int],
    lengths: list[int] | None = None,
) -> dict[str, Any]:
    b = synthetic_batch(spec, config, batch, t, seed=0, lengths=lengths)
    torch.manual_seed(0)
    start = Learner(spec, config)
    phase_two(start, spec, config)
    initial = start.checkpoint()
    reference = start.update(b, 0)
    rows = []
    for n in ranks:
        first, ms, reduce_ms = _time_ranks(n, spec, config, initial, b, repeats)
        rows.append(
            {
                "ranks": n,
                "ms_per_update": round(ms, 2),
                "all_reduce_ms": round(reduce_ms, 2),
                "loss_abs_diff": max(abs(first[k] - reference[k]) for k in reference),
            }
        )
    one = next((r["ms_per_update"] for r in rows if r["ranks"] == 1), None)
    if one:
        for row in rows:
            row["speedup_vs_1"] = round(one / row["ms_per_update"], 3)
    return {
        "agents": spec.n_agents,
        "T": t,
        "batch": batch,
        "threads": torch.get_num_threads(),
        "parameters": sum(p.numel() for p in start.networks.parameters()),
        "ranks": rows,
    }
