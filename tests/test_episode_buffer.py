"""Packed replay storage: what the learner samples is what was collected, up to float16."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import torch

from rode.episode_buffer import Episode, EpisodeBuffer, collate


def _synthetic(t: int, n: int, obs: int, a: int, seed: int) -> Episode:
    """Random episode where agent 0 dies halfway (zero obs) and agent 1 is dead but still
    observes something, as a non-skirmish env may do: that row must survive packing."""
    rng = np.random.default_rng(seed)
    alive = np.ones((t + 1, n), bool)
    alive[t // 2 :, 0] = False
    alive[:, 1] = False
    o = rng.normal(size=(t + 1, n, obs)).astype(np.float32)
    o[t // 2 :, 0] = 0.0
    return Episode(
        obs=o,
        state=rng.normal(size=(t + 1, 7)).astype(np.float32),
        avail=rng.random((t + 1, n, a)) < 0.5,
        alive=alive,
        actions=rng.integers(0, a, (t, n)),
        roles=rng.integers(0, 3, (t + 1, n)),
        reward=rng.normal(size=t).astype(np.float32),
        terminated=bool(seed % 2),
        battle_won=False,
        seq=seed,
    )


def _assert_batches(a, b, atol: float) -> None:
    for name, x in vars(a).items():
        y = getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert torch.allclose(x.double(), y.double(), atol=atol, rtol=atol), name


@pytest.mark.parametrize("source", ["synthetic", "3m"])
def test_packed_collates_like_compacted_and_original(
    source: str, random_episodes: Callable[..., list[Episode]]
) -> None:
    if source == "synthetic":
        episodes = [_synthetic(t, 4, 13, 11, seed) for seed, t in enumerate([5, 9, 12])]
    else:  # real skirmish episodes: dead agents see zeros, so their rows are not stored
        episodes = random_episodes(source, 6)
        assert not all(e.alive.all() for e in episodes)
    packed = [e.packed() for e in episodes]
    for p, e in zip(packed, episodes, strict=True):
        assert p.length == e.length and p.seq == e.seq and p.terminated == e.terminated
        assert p.nbytes < e.compacted().nbytes
    unpacked = collate([p.unpacked() for p in packed])
    _assert_batches(unpacked, collate([e.compacted() for e in episodes]), atol=0.0)
    _assert_batches(unpacked, collate(episodes), atol=1e-3)  # float16: 3 significant digits


def test_buffer_samples_unpacked_episodes() -> None:
    episodes = [_synthetic(6 + i, 3, 5, 9, i) for i in range(6)]
    buf = EpisodeBuffer(capacity=4, seed=0, compact=True)
    for e in episodes:
        buf.add(e)
    assert len(buf) == 4 and buf.nbytes == sum(e.packed().nbytes for e in episodes[2:])
    batch = buf.sample(4)
    kept = sorted(episodes[2:], key=lambda e: e.length)
    order = batch.lengths.argsort()
    ref = collate([e.compacted() for e in kept])
    assert torch.equal(batch.obs[order], ref.obs)
    assert torch.equal(batch.avail[order], ref.avail)
    assert torch.equal(batch.alive[order], ref.alive)
