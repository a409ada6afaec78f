"""The learner's GRU unroll on the CPU as one C++ op (``rode/csrc/gru.cpp``), forward and
backward, instead of ``nn.GRU``'s ten recorded operators a step.

Built on first use with torch's extension loader (about 20 s, then cached per checkout and
CPU capability); where it cannot be built (no C++ compiler) the unroll stays ``nn.GRU``'s, with
one warning. Off the CPU (cuDNN) it is always ``nn.GRU``. Same equations and parameters as
``nn.GRU``, so checkpoints and the actors' ``gru_cell`` steps are unchanged; the outputs agree
to float rounding (``tests/test_fused_gru.py``).
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import threading
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType
from typing import Any

import torch
from torch import nn
from torch.autograd.function import once_differentiable

SOURCE = Path(__file__).parent / "csrc" / "gru.cpp"


_BUILD = threading.Lock()  # the learner's two threads reach their first unroll together
_OFF = threading.Event()


@functools.cache
def _extension() -> ModuleType | None:
    from torch.utils.cpp_extension import load

    if shutil.which("ninja") is None:  # the ninja wheel's, from a venv that is not activated
        import ninja

        os.environ["PATH"] = os.pathsep.join([ninja.BIN_DIR, os.environ.get("PATH", "")])

    # The gate loops are vectorised for the ISA this CPU has. The name keeps builds for other
    # ISAs and other checkouts apart in the shared cache: ninja rebuilds when the source's
    # path in its command changes, so two checkouts in one cache would rebuild in turn.
    capability = torch.backends.cpu.get_cpu_capability()
    isa = ["-mavx2", "-mfma"] if capability in ("AVX2", "AVX512") else []
    flags = ["-O3", "-fno-trapping-math", "-fno-math-errno", *isa]
    key = hashlib.sha256(" ".join([str(SOURCE), *flags]).encode()).hexdigest()[:10]
    try:
        return load(
            name=f"rode_gru_{capability.lower()}_{key}",
            sources=[str(SOURCE)],
            extra_cflags=flags,
            verbose=False,
        )
    except (OSError, RuntimeError, ImportError) as exc:
        why = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
        warnings.warn(f"the fused GRU could not be built ({why}); using nn.GRU", stacklevel=3)
        return None


def extension() -> ModuleType | None:
    """The compiled op, or None (warned once) where it cannot be built."""
    with _BUILD:
        return _extension()


@contextmanager
def disabled() -> Iterator[None]:
    """``nn.GRU`` in place of the op while active, in every thread: torch's FLOP counter sees
    ``nn.GRU``'s matmuls but not the op's BLAS calls, so the benchmark counts an update's
    FLOPs this way."""
    _OFF.set()
    try:
        yield
    finally:
        _OFF.clear()


class _FusedGRU(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any, xp: torch.Tensor, w_hh: torch.Tensor, b_hh: torch.Tensor, ext: Any
    ) -> torch.Tensor:
        out, cache = ext.forward(xp, w_hh, b_hh, True)
        ctx.ext = ext
        ctx.save_for_backward(out, cache, w_hh)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        out, cache, w_hh = ctx.saved_tensors
        grad_xp, grad_w_hh, grad_b_hh = ctx.ext.backward(grad_out, out, cache, w_hh)
        return grad_xp, grad_w_hh, grad_b_hh, None


def gru_unroll(gru: nn.GRU, x: torch.Tensor) -> torch.Tensor:
    """``gru(x)[0]`` for a time-major [T, N, H] input from a zero state."""
    cpu_float = x.device.type == "cpu" and x.dtype == torch.float32
    ext = extension() if cpu_float and not _OFF.is_set() else None
    if ext is None or gru.num_layers != 1 or gru.bidirectional or not gru.bias:
        return gru(x)[0]
    w_ih, w_hh, b_ih, b_hh = gru.all_weights[0]
    t, n, _ = x.shape
    xp = torch.addmm(b_ih, x.reshape(t * n, -1), w_ih.t()).view(t, n, -1)
    if not torch.is_grad_enabled():  # the target networks' unroll: no gates kept
        out: torch.Tensor = ext.forward(xp, w_hh, b_hh, False)[0]
        return out
    return _FusedGRU.apply(xp, w_hh, b_hh, ext)
