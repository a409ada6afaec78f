"""The samples-per-insert rate limiter, driven by real threads."""

from __future__ import annotations

import threading
import time

import pytest

from rode.rate_limiter import RateLimiter


def _insert(lim: RateLimiter, timeout: float | None = 0) -> bool:
    """One insert as the replay learner does it: reserve, store, commit."""
    if not lim.await_insert(timeout=timeout):
        return False
    lim.commit_insert()
    return True


def test_no_sampling_before_min_size_and_inserts_free_until_then() -> None:
    lim = RateLimiter(samples_per_insert=32, batch_size=32, min_size=4)
    for _ in range(4):
        assert not lim.await_sample(timeout=0)
        assert _insert(lim)
    assert lim.await_sample(timeout=0)


def test_insert_blocks_when_learner_is_behind_and_sample_when_actors_are() -> None:
    lim = RateLimiter(samples_per_insert=32, batch_size=32, min_size=1)
    assert _insert(lim)
    inserted = 0
    while _insert(lim):
        inserted += 1
    assert inserted >= 1  # within the error buffer
    assert not _insert(lim, timeout=0.05)  # learner too far behind: insert waits
    while lim.await_sample(timeout=0):
        pass
    assert not lim.await_sample(timeout=0.05)  # actors too far behind: sample waits
    assert _insert(lim)


def test_reserved_inserts_are_not_sampled_until_committed() -> None:
    """A sampler must not count an episode the buffer does not hold yet (CI once crashed
    sampling 32 episodes from a buffer of 31); the reservation still counts against inserters."""
    lim = RateLimiter(samples_per_insert=32, batch_size=32, min_size=4)
    for _ in range(4):
        assert lim.await_insert(timeout=0)
    assert not lim.await_sample(timeout=0.05)
    for _ in range(3):
        lim.commit_insert()
    assert not lim.await_sample(timeout=0)
    lim.commit_insert()
    assert lim.await_sample(timeout=0)
    granted = sum(lim.await_insert(timeout=0) for _ in range(1000))
    assert 0 < granted < 1000  # uncommitted reservations already hold inserters back


def test_unlimited_never_blocks() -> None:
    lim = RateLimiter(samples_per_insert=0, batch_size=32, min_size=1)
    for _ in range(100):
        assert _insert(lim)
    for _ in range(100):
        assert lim.await_sample(timeout=0)


@pytest.mark.parametrize("spi", [8.0, 32.0, 64.0])
def test_ratio_held_with_a_fast_inserter_and_a_fast_sampler(spi: float) -> None:
    """Both sides run flat out in threads; the ratio converges to the target anyway."""
    lim = RateLimiter(samples_per_insert=spi, batch_size=32, min_size=32)
    stop = threading.Event()

    def inserter() -> None:
        while not stop.is_set():
            _insert(lim, timeout=0.01)

    def sampler() -> None:
        while not stop.is_set():
            lim.await_sample(timeout=0.01)

    threads = [threading.Thread(target=f) for f in (inserter, inserter, sampler)]
    for t in threads:
        t.start()
    time.sleep(0.5)
    stop.set()
    lim.close()
    for t in threads:
        t.join()
    assert lim.inserts > 200
    bound = lim.error_buffer / (lim.inserts - lim.min_size + 1)
    assert abs(lim.actual() - spi) <= bound + 1e-9


@pytest.mark.parametrize(("spi", "per_episode"), [(32.0, 1.0), (16.0, 0.5), (64.0, 2.0)])
def test_one_process_samples_exactly_what_is_owed(spi: float, per_episode: float) -> None:
    """Without a band the learner draws floor((I - min_size + 1) * rho / batch) batches: the
    episode that fills the buffer to a batch is the first one owed any."""
    lim = RateLimiter(samples_per_insert=spi, batch_size=32, min_size=32, error_buffer=0)
    batches = 0
    for inserted in range(1, 101):
        lim.insert()
        while lim.try_sample():
            batches += 1
        owed = max(0, inserted - 31) * per_episode
        assert batches == int(owed), inserted
    assert lim.actual() == pytest.approx(spi, rel=0.02)


def test_close_releases_waiters() -> None:
    lim = RateLimiter(samples_per_insert=32, batch_size=32, min_size=1)
    result: list[bool] = []
    t = threading.Thread(target=lambda: result.append(lim.await_sample()))
    t.start()
    time.sleep(0.05)
    lim.close()
    t.join(timeout=2)
    assert result == [False]
