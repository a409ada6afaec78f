"""``rode bench learner``: one full learner update (RODE's, or ``--set algo=...``'s), fused
versus a per-timestep loop.

The loop variant is the same update run the way the authors' code runs it (``LoopUnroll``):
both GRU encoders (and their targets) stepped one timestep at a time with GRUCell math over the
whole batch-longest sequence, and every role head evaluated at every step before the stored
role is picked. The padded variant is ours over the batch padded to its longest episode
(``PaddedUnroll``), so ``--lengths`` with a mix of short and long episodes shows what skipping
the padding saves; the loop variant pads the same way. All three are ``Learner``s that differ
only in the ``unroll`` they are given, so they compute the same loss on the same batch (checked
in the output) and the timing ratios are like-for-like figures.

On a small map an update is overhead more than arithmetic, so the output also counts the
operator (aten) calls of one fused update, forward, backward and optimiser step together.
Its FLOPs are counted with the C++ GRU switched off (``fused_gru.disabled``): torch's
counter does not see the op's own BLAS calls (it missed 5.7 of T150's 24.9 GFLOP).
The fused update is timed on one learner thread (``learner_unroll_threads`` 1) like the
others, and once more on two (``two_threads_ms``: the target unroll and the role level's
backward pass on the second), which needs a second core. ``device`` cuda times the
learner on a GPU (the batch is copied there once per update, as the distributed learner
does), synchronising before each clock read.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from rode import fused_gru
from rode.config import Config, apply
from rode.envs.base import EnvSpec
from rode.episode_buffer import Batch
from rode.learner import Learner
from rode.networks import RodeNetworks
from rode.packing import Packing, PaddedUnroll, SequenceEncoder


class LoopUnroll(PaddedUnroll):
    """The authors' style: a Python loop over timesteps, and all role heads computed."""

    def encode(self, encoder: SequenceEncoder, x: torch.Tensor, p: Packing) -> torch.Tensor:
        b, t, n, _ = x.shape
        h = torch.zeros(b * n, encoder.hidden_dim, device=x.device)
        out = []
        for step in range(t):
            h = encoder.step(x[:, step].reshape(b * n, -1), h)
            out.append(h.view(b, n, -1))
        return torch.stack(out, dim=1)[p.keep]

    def action_values(
        self, nets: RodeNetworks, h: torch.Tensor, roles: torch.Tensor
    ) -> torch.Tensor:
        """Q over all actions under every role head [..., K, A], then the stored role's row
        (ROMA's utility has no heads: its one is computed as the others compute it)."""
        if nets.roma is not None:
            return super().action_values(nets, h, roles)
        per_role = torch.stack(
            [
                nets.role_policies(h, torch.full_like(roles, j), nets.action_repr)
                for j in range(nets.n_roles)
            ],
            dim=-2,
        )
        index = roles[..., None, None].expand(*roles.shape, 1, per_role.shape[-1])
        return per_role.gather(-2, index).squeeze(-2)


def synthetic_batch(
    spec: EnvSpec, config: Config, batch: int, t: int, seed: int, lengths: list[int] | None = None
) -> Batch:
    """Episodes with random contents, ``lengths`` (cycled over the batch; default all ``t``)
    steps long and padded to ``t``; roles constant within blocks of c steps."""
    g = torch.Generator().manual_seed(seed)
    n, a, k, c = spec.n_agents, spec.n_actions, config.role_heads, config.role_interval
    block_roles = torch.randint(0, k, (batch, -(-(t + 1) // c), n), generator=g)
    cycle = lengths or [t]
    ends = torch.tensor([cycle[i % len(cycle)] for i in range(batch)])
    filled = (torch.arange(t)[None] < ends[:, None]).float()
    return Batch(
        obs=torch.rand(batch, t + 1, n, spec.obs_dim, generator=g),
        state=torch.rand(batch, t + 1, spec.state_dim, generator=g),
        avail=torch.ones(batch, t + 1, n, a, dtype=torch.bool),
        alive=torch.ones(batch, t + 1, n, dtype=torch.bool),
        actions=torch.randint(0, a, (batch, t, n), generator=g),
        roles=block_roles.repeat_interleave(c, dim=1)[:, : t + 1],
        reward=torch.rand(batch, t, generator=g) * filled,
        terminated=torch.zeros(batch, t),
        filled=filled,
        lengths=ends,
    )


def phase_two(learner: Learner, spec: EnvSpec, config: Config) -> None:
    """Role spaces fitted (encoder frozen): the update that runs for most of RODE's training
    (the other algorithms fit none)."""
    if not config.uses_roles:
        return
    rng = np.random.default_rng(0)
    labels = rng.integers(0, config.max_roles, spec.n_actions)
    labels[: config.max_roles] = np.arange(config.max_roles)
    spaces = [np.flatnonzero(labels == j).tolist() for j in range(config.max_roles)]
    learner.apply_role_fit(spaces, env_steps=config.clustering_start_steps)


class OpCounter(TorchDispatchMode):
    """Counts the aten operator calls made while active (autograd's backward ones included)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def __torch_dispatch__(
        self, func: Any, types: Any, args: tuple[Any, ...] = (), kwargs: Any = None
    ) -> Any:
        self.calls += 1
        return func(*args, **(kwargs or {}))


def _time(fn: Callable[[], Any], repeats: int, device: torch.device) -> float:
    """Milliseconds per call of ``fn`` after one warm-up call, the device's queue drained."""

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    fn()
    sync()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    sync()
    return (time.perf_counter() - start) / repeats * 1000


def peak_gflops(device: torch.device, size: int = 1024, repeats: int = 10) -> float:
    a, b = torch.rand(size, size, device=device), torch.rand(size, size, device=device)
    ms = _time(lambda: a @ b, repeats, device)
    return 2 * size**3 / (ms / 1000) / 1e9


def bench_learner(
    spec: EnvSpec,
    config: Config,
    batch: int,
    t: int,
    repeats: int,
    lengths: list[int] | None = None,
    device: str = "cpu",
) -> dict[str, Any]:
    torch.manual_seed(0)
    one = apply(config, {"learner_unroll_threads": 1})
    fused = Learner(spec, one, device=device)
    padded = Learner(spec, one, device=device, unroll=PaddedUnroll())
    loop = Learner(spec, one, device=device, unroll=LoopUnroll())
    two = Learner(spec, apply(config, {"learner_unroll_threads": 2}), device=device)
    for learner in (padded, loop, two):
        learner.networks.load_state_dict(fused.networks.state_dict())
        learner.target.load_state_dict(fused.target.state_dict())
    for learner in (fused, padded, loop, two):
        phase_two(learner, spec, config)
    b = synthetic_batch(spec, config, batch, t, seed=0, lengths=lengths)
    x_loss = _loss_difference([fused, padded, loop, two], b)
    with fused_gru.disabled(), FlopCounterMode(display=False) as counter:
        fused.update(b, 0)
    with OpCounter() as ops:
        fused.update(b, 0)
    gflop = counter.get_total_flops() / 1e9
    on = fused.device
    fused_ms = _time(lambda: fused.update(b, 0), repeats, on)
    padded_ms = _time(lambda: padded.update(b, 0), repeats, on)
    two_ms = _time(lambda: two.update(b, 0), repeats, on)
    loop_ms = _time(lambda: loop.update(b, 0), max(1, repeats // 2), on)
    peak = peak_gflops(on)
    achieved = gflop / (fused_ms / 1000)
    return {
        "agents": spec.n_agents,
        "actions": spec.n_actions,
        "obs": spec.obs_dim,
        "state": spec.state_dim,
        "T": t,
        "batch": batch,
        "filled": round(float(b.filled.mean()), 4),
        "roles": config.role_heads,
        "threads": torch.get_num_threads(),
        "device": str(on),
        "gru": "fused" if on.type == "cpu" and fused_gru.extension() is not None else "nn.GRU",
        "fused_ms": round(fused_ms, 2),
        "padded_ms": round(padded_ms, 2),
        "loop_ms": round(loop_ms, 2),
        "updates_per_s": round(1000 / fused_ms, 2),
        "speedup": round(loop_ms / fused_ms, 3),
        "skip_padding_speedup": round(padded_ms / fused_ms, 3),
        "two_threads_ms": round(two_ms, 2),
        "two_threads_speedup": round(fused_ms / two_ms, 3),
        "gflop_per_update": round(gflop, 3),
        "gflops_per_s": round(achieved, 2),
        "peak_gflops_per_s": round(peak, 2),
        "efficiency": round(achieved / peak, 4),
        "aten_calls_per_update": ops.calls,
        "loss_abs_diff": x_loss,
    }


def _loss_difference(learners: list[Learner], b: Batch) -> float:
    """The largest |loss - first loss| on the same weights: the variants compute one update
    (each from the same seed, so ROMA samples the same roles)."""
    losses = []
    with torch.no_grad():
        for learner in learners:
            torch.manual_seed(0)
            losses.append(float(learner.td_losses(b, 0)[0]))
    return max(abs(x - losses[0]) for x in losses)
