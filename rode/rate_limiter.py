"""Samples-per-insert rate limiting (the Reverb SampleToInsertRatio idea), counted in episodes.

With target ratio rho, inserts I and sampled episodes S, the learner owes
``diff = (I - min_size + 1) * rho - S`` samples: the episode that lets a first batch be drawn
(the ``min_size``-th) is the first one owed any, as in the reference code's one batch per
episode once the buffer holds a batch. The learned policy then depends on rho, not on how fast
the actors run or how many there are.

Both wirings use this one class:
- In one process (``rode.local_trainer``) nothing waits: the actor ``insert``s what it
  collected and the learner draws batches while ``try_sample`` says one is owed
  (``error_buffer=0``: the ratio is held exactly).
- On Ray (``services.distributed``) actors and learner run concurrently and block: an insert
  waits while the learner is more than ``error_buffer`` behind, a sample while the actors are.
  There an insert is two steps: ``await_insert`` reserves a slot (so concurrent inserters cannot
  overshoot the band) and ``commit_insert`` makes it visible to samplers once the episode is in
  the buffer, so a sampler never counts an episode the buffer does not hold yet.
"""

from __future__ import annotations

import threading


class RateLimiter:
    def __init__(
        self,
        samples_per_insert: float,
        batch_size: int,
        min_size: int,
        error_buffer: float | None = None,
    ) -> None:
        """``samples_per_insert <= 0`` means unlimited: nobody ever waits on the ratio.

        ``error_buffer`` (default two batches or two episodes' samples, whichever is more) is
        how far either side may run ahead of the ratio before it waits.
        """
        self.rho, self.batch_size, self.min_size = samples_per_insert, batch_size, min_size
        self.error_buffer = (
            2.0 * max(samples_per_insert, batch_size) if error_buffer is None else error_buffer
        )
        self.inserts = 0  # committed: their episodes are in the buffer
        self.reserved = 0  # granted by await_insert, not committed yet
        self.samples = 0
        self._cond = threading.Condition()
        self._closed = False

    @property
    def unlimited(self) -> bool:
        return self.rho <= 0

    def _diff(self, inserts: int) -> float:
        return (inserts - self.min_size + 1) * self.rho - self.samples

    def _can_insert(self) -> bool:
        claimed = self.inserts + self.reserved
        return (
            self.unlimited
            or claimed < self.min_size
            or self._diff(claimed) + self.rho <= self.error_buffer
        )

    def _can_sample(self) -> bool:
        if self.inserts < self.min_size:
            return False
        return self.unlimited or self._diff(self.inserts) - self.batch_size >= -self.error_buffer

    def insert(self) -> None:
        """One episode is in the buffer, without waiting (one process: the learner catches
        up right after, by ``try_sample``)."""
        with self._cond:
            self.inserts += 1
            self._cond.notify_all()

    def await_insert(self, timeout: float | None = None) -> bool:
        """Block until one episode may be inserted; reserves its slot. False on timeout or close.

        Every True must be followed by ``commit_insert`` once the episode is stored.
        """
        with self._cond:
            if not self._cond.wait_for(lambda: self._closed or self._can_insert(), timeout):
                return False
            if self._closed:
                return False
            self.reserved += 1
            return True

    def commit_insert(self) -> None:
        """The reserved episode is in the buffer: samplers may count it now."""
        with self._cond:
            self.reserved -= 1
            self.inserts += 1
            self._cond.notify_all()

    def await_sample(self, timeout: float | None = None) -> bool:
        """Block until one batch may be sampled; records it. False on timeout or close."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._closed or self._can_sample(), timeout):
                return False
            if self._closed:
                return False
            self.samples += self.batch_size
            self._cond.notify_all()
            return True

    def try_sample(self) -> bool:
        """Whether one batch is owed now (and if so, records it); never waits."""
        return self.await_sample(timeout=0)

    def counts(self) -> dict[str, int]:
        """The committed inserts and the samples drawn: what a checkpoint with the replay keeps."""
        with self._cond:
            return {"inserts": self.inserts, "samples": self.samples}

    def restore_counts(self, inserts: int, samples: int) -> None:
        """Take up the counts of a restored replay, so the ratio goes on where it stood."""
        with self._cond:
            self.inserts, self.samples = inserts, samples
            self._cond.notify_all()

    def actual(self) -> float:
        """Samples per insert so far, counting the inserts that were owed samples."""
        return self.samples / max(1, self.inserts - self.min_size + 1)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
