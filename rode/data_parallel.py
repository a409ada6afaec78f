"""Data-parallel learner ranks: one update computed by N processes on shares of one batch.

Every loss of the update is a masked mean over the whole batch, sum_i l_i m_i / sum_i m_i.
Split the batch's episodes over N ranks and let each divide its own sum by the count of
*every* rank (one small all-reduce per loss): the ranks' losses then add up to the
one-learner loss, so their gradients, summed by one more all-reduce, are its gradient. Each
rank then clips and steps the same optimiser on the same gradient, so the ranks stay equal
without ever sending parameters, and equal to one learner up to float summation order.

Everything here is a no-op without a ``torch.distributed`` process group, which is how one
learner runs: the same code path, nothing to switch. Who starts the group (Ray actors in
``services.distributed.learner_ranks``, or a test) is not this module's business.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
import torch.distributed as dist

from rode.episode_buffer import Batch


def world_size() -> int:
    """The ranks computing each update: 1 without a process group."""
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def total(x: torch.Tensor) -> torch.Tensor:
    """x summed over every rank (x itself for one rank); outside autograd, for counts."""
    if world_size() == 1:
        return x
    x = x.detach().clone()
    dist.all_reduce(x)
    return x


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The mean over the entries that exist in the whole batch, every rank's share counted;
    0, not NaN, when none does."""
    return (x * mask).sum() / total(mask.sum()).clamp(min=1)


def all_reduce_gradients(parameters: Iterable[torch.nn.Parameter]) -> None:
    """Sum the ranks' gradients in place, as one flat all-reduce (a call per tensor costs
    more in latency than the bytes do). A parameter no loss reached counts as zeros."""
    if world_size() == 1:
        return
    params = list(parameters)
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    offset = 0
    for p in params:
        n = p.numel()
        p.grad = flat[offset : offset + n].view_as(p).clone()
        offset += n


def shard_indices(lengths: torch.Tensor, world: int) -> list[torch.Tensor]:
    """Episode indices of each rank's share: dealt out longest first, so every rank unrolls
    about as many steps (the slowest rank sets the pace of the update)."""
    order = lengths.argsort(descending=True, stable=True)
    return [order[rank::world].sort().values for rank in range(world)]


def shard(b: Batch, indices: torch.Tensor) -> Batch:
    """The episodes ``indices`` of ``b`` (copies, by advanced indexing), cut to the longest
    of them."""
    t = int(b.lengths[indices].max())
    return Batch(
        **{
            name: value[indices, : t + 1 if value.shape[1] > b.max_t else t]
            if name != "lengths"
            else value[indices]
            for name, value in vars(b).items()
        }
    )
