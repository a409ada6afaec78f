"""Where a batch's steps sit as rows, and how the learner runs the networks over them.

A replay batch is B episodes padded to the longest. Uniform sampling on corridor gives batches
where a few episodes run to the 400-step limit and most end near 35: padded to the longest,
78% of the unrolled steps would be padding. So the learner unrolls both trajectory encoders in
a few groups of episodes of similar length (``length_groups``), each only as far as its own
longest, and keeps every hidden state as one row per step that exists (``Packing``); the Q-heads
and mixers then see the rows that exist and nothing else. The encoders are causal, so the rows
are exactly what one unroll of the whole padded batch gives; only the speed differs.

How the update evaluates its networks over a batch is a strategy (``Unroll``), handed to the
learner: ``PackedUnroll`` (the default, above) or ``PaddedUnroll`` (the whole batch padded to its
longest, as the authors' code runs it), or the benchmark's per-timestep loop.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple, Protocol

import numpy as np
import torch

if TYPE_CHECKING:
    from rode.episode_buffer import Batch
    from rode.networks import RodeNetworks

Group = tuple[torch.Tensor, int]  # episode indices into the batch, and the steps they need
# More groups pad less but unroll in smaller pieces. In a GRU-only test on corridor-like
# lengths, 2, 3 and 4 groups took 0.47, 0.45 and 0.43 of one group's time; with 4 a whole
# update is 2.4x faster than with one (benchmarks/README.md).
LENGTH_GROUPS = 4
# What one more unrolled step costs beyond its rows, in rows (episodes x agents): a GRU step
# forward and backward at hidden 64 on one CPU core took 200 us plus 5.5 us per row. So 32
# episodes of 3m (96 rows, lengths 13-25) unroll in one group, not four of 8-36 rows each,
# and the whole update takes 0.7 of the time; 3s5z-like lengths take two groups (0.94).
STEP_OVERHEAD_ROWS = 36.0


class SequenceEncoder(Protocol):
    """A trajectory encoder as the learner runs it (``rode.trajectory_encoder``)."""

    hidden_dim: int

    def step(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor: ...

    def unroll(self, x: torch.Tensor) -> torch.Tensor: ...


def length_groups(steps: torch.Tensor, max_groups: int, overhead: float = 0.0) -> list[Group]:
    """At most ``max_groups`` groups of episodes, each padded only to its own longest.

    The cut of the length-sorted batch that costs least: each group unrolls as far as its
    longest, and each of its steps costs its episodes plus ``overhead`` (a step's fixed cost,
    in episodes); with none, the cut with the fewest padded steps. A small dynamic program over
    the distinct lengths of ``steps`` (on the CPU: it reads them all).
    """
    values, counts = torch.unique(steps, return_counts=True)  # sorted
    u, before = values.tolist(), [0, *np.cumsum(counts.tolist()).tolist()]
    m, k = len(u), min(max_groups, len(u))
    # cost[g][j]: the least cost for the j shortest lengths in g groups; cut: the last start
    cost = [[0.0] + [float("inf")] * m] + [[float("inf")] * (m + 1) for _ in range(k)]
    cut = [[0] * (m + 1) for _ in range(k + 1)]
    for g in range(1, k + 1):
        for j in range(g, m + 1):
            for i in range(g - 1, j):
                total = cost[g - 1][i] + (before[j] - before[i] + overhead) * u[j - 1]
                if total < cost[g][j]:
                    cost[g][j], cut[g][j] = total, i
    groups, j = [], m
    for g in range(min(range(1, k + 1), key=lambda g: cost[g][m]), 0, -1):
        i = cut[g][j]
        members = (steps > (u[i - 1] if i else 0)) & (steps <= u[j - 1])
        groups.append((members.nonzero().squeeze(1), u[j - 1]))
        j = i
    return groups


def unroll(encoder: SequenceEncoder, x: torch.Tensor) -> torch.Tensor:
    """Encoder outputs for inputs [B, T, n, in] as [B, T, n, H], agents folded into the batch."""
    b, t, n, _ = x.shape
    out = encoder.unroll(x.transpose(0, 1).reshape(t, b * n, -1))
    return out.view(t, b, n, -1).transpose(0, 1)


class Packing(NamedTuple):
    """Where a batch's steps sit as rows: every hidden state the learner keeps is [R, n, H].

    Episode e's obs steps s = 0 .. steps[e] - 1 are rows offsets[e] + s, in episode order
    (steps = length + 1, or the batch's T + 1 when padded), so no tensor is padded to the
    longest episode. ``rows`` [B, T] marks the transitions (t, t + 1) that exist, in the order
    that ``x[:, :T][rows]`` takes them from a batch tensor; ``now`` holds their rows at t, and
    the rows at t + 1 are ``now + 1``.
    """

    # The unroll's length groups: the flat (episode, s) index into [B * (T+1)] of each step a
    # group unrolls [steps * k], time-major as the GRU reads them, and its steps.
    groups: list[tuple[torch.Tensor, int]]
    keep: torch.Tensor  # [B, T+1] the (episode, s) that have a row
    order: torch.Tensor  # [R] each row's place among the groups' unrolled steps
    offsets: torch.Tensor  # [B] each episode's first row
    last: torch.Tensor  # [B] each episode's last step
    now: torch.Tensor  # [N] the rows at t of the transitions that exist

    @property
    def rows(self) -> torch.Tensor:
        """[B, T] the transitions (t, t + 1) that exist: those whose t + 1 has a row."""
        return self.keep[:, 1:]

    def at(self, h: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """Rows [R, ...] at per-episode steps s [B, K] (at most each one's last) -> [B, K, ...]."""
        index = self.offsets[:, None] + torch.minimum(s, self.last[:, None])
        return h.index_select(0, index.flatten()).unflatten(0, index.shape)


def pack(steps: torch.Tensor, t: int, max_groups: int, overhead: float = 0.0) -> Packing:
    """The packing of episodes with ``steps`` obs steps each, padded to ``t`` in the batch
    (``overhead``: see ``length_groups``).

    Worked out on the CPU from one copy of ``steps``, and sent to their device as index
    tensors: the update reads no other value back from a GPU to pack or unroll.
    """
    device, steps = steps.device, steps.cpu()
    s = torch.arange(t)
    keep = s < steps[:, None]
    groups = [
        ((idx * t + s[:n, None]).flatten(), n)
        for idx, n in length_groups(steps, max_groups, overhead)
    ]
    unrolled = torch.cat([flat for flat, _ in groups])  # the (episode, s) of each unrolled step
    kept = keep.flatten()[unrolled]
    order = kept.nonzero().squeeze(1)[unrolled[kept].argsort()]
    offsets = steps.cumsum(0) - steps
    now = (offsets[:, None] + s)[:, :-1][keep[:, 1:]]
    index = [i.to(device, non_blocking=True) for i in (keep, order, offsets, steps - 1, now)]
    return Packing([(flat.to(device, non_blocking=True), n) for flat, n in groups], *index)


def unroll_packed(encoder: SequenceEncoder, x: torch.Tensor, p: Packing) -> torch.Tensor:
    """Encoder outputs for inputs [B, T, n, in] as rows [R, n, H].

    Each length group is unrolled only as far as its longest episode, in one ``nn.GRU`` call
    (cuDNN's on a GPU) over a time-major copy of its steps; the rows kept are exactly what one
    unroll of the whole batch gives.
    """
    b, t, n, d = x.shape
    flat = x.reshape(b * t, n, d)  # a row per (episode, s)
    parts = []
    for index, steps in p.groups:
        h = encoder.unroll(flat.index_select(0, index).view(steps, -1, d))  # [steps, k * n, H]
        parts.append(h.view(-1, n, h.shape[-1]))
    return (torch.cat(parts) if len(parts) > 1 else parts[0]).index_select(0, p.order)


def gather_time(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x [B, T, ...] at per-episode time indices [B, K] -> [B, K, ...]."""
    shape = (*index.shape, *x.shape[2:])
    return x.gather(1, index.view(*index.shape, *([1] * (x.dim() - 2))).expand(shape))


class Unroll(ABC):
    """How the update runs its networks over a batch: which steps get rows, how the encoders
    produce them, and how Q-values are read off the role heads.

    Every strategy gives the same losses; they differ in speed only. This is the one seam the
    benchmark needs to time the authors' way of running the same update (a per-timestep loop,
    every role head evaluated then the stored role picked) through the learner's own losses,
    instead of a subclass that reaches into them. Q-value evaluation belongs here because it is
    the other half of that baseline and, like the unroll, changes how much is computed, not what.
    """

    @abstractmethod
    def packing(self, b: Batch) -> Packing:
        """The rows of ``b``'s steps."""

    def encode(self, encoder: SequenceEncoder, x: torch.Tensor, p: Packing) -> torch.Tensor:
        """Hidden states for inputs [B, T+1, n, in] as rows [R, n, H]."""
        return unroll_packed(encoder, x, p)

    def action_values(
        self, nets: RodeNetworks, h: torch.Tensor, roles: torch.Tensor
    ) -> torch.Tensor:
        """Q_i over all actions [..., A] under each agent's role: only that role's head."""
        return nets.action_values(h, roles)


@dataclass(frozen=True)
class PackedUnroll(Unroll):
    """Rows only for the steps that exist, unrolled in up to ``max_groups`` length groups: as
    many as pay for their steps' fixed cost (``step_overhead``)."""

    max_groups: int = LENGTH_GROUPS
    step_overhead: float = STEP_OVERHEAD_ROWS  # in rows: episodes x agents

    def packing(self, b: Batch) -> Packing:
        overhead = self.step_overhead / b.obs.shape[2]  # in episodes
        return pack(b.lengths + 1, b.obs.shape[1], self.max_groups, overhead)  # obs: length + 1


class PaddedUnroll(Unroll):
    """Every step of the batch padded to its longest episode, in one group: the authors' way,
    and the benchmarks' baseline for what skipping the padding saves."""

    def packing(self, b: Batch) -> Packing:
        t = b.obs.shape[1]
        return pack(torch.full_like(b.lengths, t), t, 1)
