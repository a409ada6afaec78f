"""Data-parallel learner ranks (rode.data_parallel, services.distributed.learner_ranks) on the
session's real local Ray: two ranks compute the one-learner update, and a rank that dies ends
the run in one line that --resume continues from."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
import torch

from rode.checkpoint import Checkpoint
from rode.config import ConfigError, apply, build_config, map_preset
from rode.envs.registry import env_spec
from rode.learner import Learner
from services.bench.learner import synthetic_batch
from services.distributed.driver import DistributedOptions, DistributedTrainer
from services.distributed.learner_ranks import LearnerRank, RankGroup
from services.errors import RunFailed

MAP = "3m"
LENGTHS = [20, 5, 13, 2, 17, 9, 11, 3]  # uneven, so the ranks' shares differ in steps


def _updates(learner: Learner, update, apply_fit) -> list[dict[str, float]]:
    """Three updates with every role's action space full (phase 1: the forward model trains
    too), a role fit, three more with the fitted spaces."""
    spec, config = learner.spec, learner.config
    batches = [
        synthetic_batch(spec, config, len(LENGTHS), max(LENGTHS), seed=i, lengths=LENGTHS)
        for i in range(6)
    ]
    spaces = [[0, 1, 2], [3, 4, 5], list(range(6, spec.n_actions))]
    figures = [update(b, 0) for b in batches[:3]]
    apply_fit(spaces, 1000)
    return figures + [update(b, 0) for b in batches[3:]]


def _params(ckpt: Checkpoint) -> dict[str, torch.Tensor]:
    return {
        f"{blob}.{k}": v
        for blob in ("networks", "action_encoder")
        for k, v in ckpt.tensors[blob].items()
    }


def test_two_ranks_compute_the_one_learner_update(ray_session: None) -> None:
    import ray

    spec = env_spec(MAP)
    config = build_config(MAP, map_preset(MAP), sets={"batch_size": len(LENGTHS)})
    single = Learner(spec, config)
    start = single.checkpoint()
    alone = _updates(single, single.update, single.apply_role_fit)

    rank0 = Learner(spec, config)
    rank0.restore(start)
    other = ray.remote(LearnerRank).remote(config.to_dict(), 1)  # made a copy of rank 0
    group = RankGroup([other], rank0)
    # Bitwise equal ranks need equal reductions: the same thread count, as the ranks'
    # learner_threads gives them in a run.
    threads = torch.get_num_threads()
    torch.set_num_threads(config.learner_threads)
    try:

        def fit(spaces: list[list[int]], env_steps: int) -> None:
            rank0.apply_role_fit(spaces, env_steps)
            group.apply_role_fit(spaces, env_steps)

        together = _updates(rank0, lambda b, steps: group.update(group.deal(b), steps), fit)
        ranked = _params(rank0.checkpoint())
        mirrored = _params(ray.get(other.checkpoint.remote()))
    finally:
        torch.set_num_threads(threads)
        group.stop()
        ray.kill(other)
    reference, initial = _params(single.checkpoint()), _params(start)
    assert rank0.role_space_version == 1 and rank0.updates == 6
    assert all(not torch.equal(v, initial[k]) for k, v in reference.items() if "gru" in k)
    for key, value in reference.items():
        assert torch.equal(ranked[key], mirrored[key]), f"the ranks differ in {key}"
        assert torch.allclose(ranked[key], value, atol=1e-5, rtol=1e-4), f"{key} drifted"
    for a, b in zip(alone, together, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            assert b[key] == pytest.approx(a[key], rel=1e-4, abs=1e-5), key


def test_the_ranks_benchmark_times_the_same_update(ray_session: None) -> None:
    from services.bench.ranks import bench_ranks

    config = build_config(MAP, map_preset(MAP), sets={"batch_size": 4})
    result = bench_ranks(env_spec(MAP), config, 4, 10, 1, [1, 2], lengths=[10, 3])
    one, two = result["ranks"]
    assert (one["ranks"], two["ranks"]) == (1, 2)
    assert one["loss_abs_diff"] == 0.0 and two["loss_abs_diff"] < 1e-4
    assert one["all_reduce_ms"] < two["all_reduce_ms"]  # one rank: a return, no collective
    assert two["ms_per_update"] > 0 and one["speedup_vs_1"] == 1.0


def test_ranks_refuse_what_they_cannot_split() -> None:
    with pytest.raises(ConfigError, match="roma trains on one learner"):
        apply(build_config(MAP, map_preset(MAP)), {"algo": "roma", "learner_ranks": 2}).validate()
    with pytest.raises(ConfigError, match="more ranks than episodes"):
        apply(build_config(MAP, map_preset(MAP)), {"batch_size": 2, "learner_ranks": 3}).validate()


class _Sink:
    def __init__(self) -> None:
        self.saved: list[Checkpoint] = []

    def __call__(self, ckpt: Checkpoint) -> str:
        self.saved.append(ckpt)
        return f"ranks@{len(self.saved)}"


def _trainer(tmp_path: Path, steps: int, sink: _Sink) -> DistributedTrainer:
    config = build_config(
        "toy/rendezvous",
        map_preset("toy/rendezvous"),
        sets={"steps": steps, "log_interval": 500, "learner_ranks": 2, "checkpoint_interval": 500},
    )
    options = DistributedOptions(actors=1, run="test-ranks")
    return DistributedTrainer(config, tmp_path, options, sink, quiet=True)


def test_a_dead_rank_ends_the_run_in_one_line_and_resume_continues(
    ray_session: None, tmp_path: Path
) -> None:
    import ray

    sink = _Sink()
    trainer = _trainer(tmp_path, 100_000, sink)
    failure: list[BaseException] = []

    def run() -> None:
        try:
            trainer.run()
        except RunFailed as exc:
            failure.append(exc)

    thread = threading.Thread(target=run)
    thread.start()
    deadline = time.monotonic() + 240
    while not sink.saved and time.monotonic() < deadline:  # trained past a checkpoint
        time.sleep(0.5)
    assert sink.saved, "no checkpoint within 240 s"
    ray.kill(trainer.handle.ranks[0])
    thread.join(timeout=120)
    assert not thread.is_alive()
    assert failure, "the run went on without rank 1"
    message = str(failure[0])
    assert "\n" not in message and "learner rank 1" in message, message
    assert "last checkpoint: ranks@" in message, message
    saved = sink.saved[-1].metadata["env_steps"]

    resumed = _trainer(tmp_path, saved + 500, _Sink())
    resumed.restore(sink.saved[-1])
    final = resumed.run()
    assert final["env_steps"] >= saved + 500
    assert final["learner_steps"] > sink.saved[-1].documents["learner"]["updates"]
