"""The learner's fused CPU GRU (rode/fused_gru.py, rode/csrc/gru.cpp) against nn.GRU: the same
outputs and the same gradients for every parameter and the input, with and without autograd,
and nn.GRU's own result wherever the fused op does not apply."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch
from torch import nn

from rode import fused_gru
from rode.fused_gru import extension, gru_unroll


def test_the_fused_op_builds_here() -> None:
    """CI's machine can build it: a silent fallback to nn.GRU would hide a 1.3x slower learner."""
    assert extension() is not None


def _grads(gru: nn.GRU, x: torch.Tensor, w: torch.Tensor, unroll) -> list[torch.Tensor]:
    x = x.clone().requires_grad_(True)
    gru.zero_grad()
    out = unroll(gru, x)
    (out * w).sum().backward()
    return [out.detach(), x.grad, *(p.grad.clone() for p in gru.parameters())]


def test_steps_call_blas_directly_here() -> None:
    """The x86 torch builds CI installs carry sgemm_; without it each step pays addmm's
    dispatch (3m's update about 8% slower)."""
    ext = extension()
    assert ext is not None and ext.use_direct_blas(True)


@pytest.fixture(params=["sgemm", "addmm"])
def step_matmul(request: pytest.FixtureRequest) -> Iterator[str]:
    """Both ways a step's matmul can run: straight through BLAS, or at::addmm."""
    ext = extension()
    assert ext is not None
    ext.use_direct_blas(request.param == "sgemm")
    yield request.param
    ext.use_direct_blas(True)


@pytest.mark.parametrize(("t", "n", "h"), [(1, 1, 4), (7, 5, 8), (60, 30, 64)])
def test_outputs_and_gradients_are_nn_grus(t: int, n: int, h: int, step_matmul: str) -> None:
    torch.manual_seed(t)
    gru = nn.GRU(h, h)
    x, w = torch.randn(t, n, h), torch.randn(t, n, h)
    ours = _grads(gru, x, w, gru_unroll)
    theirs = _grads(gru, x, w, lambda g, inp: g(inp)[0])
    names = ["output", "input", *(name for name, _ in gru.named_parameters())]
    for name, a, b in zip(names, ours, theirs, strict=True):
        scale = b.abs().max().clamp(min=1.0)
        assert (a - b).abs().max() <= 2e-6 * scale, name
        if t > 1:  # at one step from the zero state W_hh gets no gradient, rightly
            assert not torch.equal(a, torch.zeros_like(a)), f"{name}: no gradient at all"


def test_without_autograd_the_outputs_are_the_same() -> None:
    torch.manual_seed(0)
    gru = nn.GRU(16, 16)
    x = torch.randn(12, 9, 16)
    with torch.no_grad():
        plain = gru_unroll(gru, x)
    assert torch.equal(plain, gru_unroll(gru, x).detach())


def test_other_dtypes_and_a_missing_build_use_nn_gru(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    gru = nn.GRU(8, 8).double()
    x = torch.randn(5, 3, 8, dtype=torch.float64)
    assert torch.equal(gru_unroll(gru, x), gru(x)[0])

    def no_compiler(**_: object) -> None:
        raise RuntimeError("Error building extension 'rode_gru': no c++")

    monkeypatch.setattr("torch.utils.cpp_extension.load", no_compiler)
    fused_gru._extension.cache_clear()
    try:
        with pytest.warns(UserWarning, match="could not be built.*no c\\+\\+"):
            assert extension() is None
        gru = nn.GRU(8, 8)
        x = torch.randn(5, 3, 8)
        assert torch.equal(gru_unroll(gru, x), gru(x)[0])
    finally:
        fused_gru._extension.cache_clear()


def test_disabled_runs_nn_gru_whose_matmuls_the_flop_counter_sees() -> None:
    """The learner benchmark counts an update's FLOPs inside ``disabled()``: the op's own BLAS
    calls are invisible to torch's counter, so counted outside it T150 lost 5.7 GFLOP."""
    from torch.utils.flop_counter import FlopCounterMode

    torch.manual_seed(0)
    t, n, i, h = 6, 4, 8, 16
    gru, x = nn.GRU(i, h), torch.randn(t, n, i)

    def counted() -> int:
        with FlopCounterMode(display=False) as counter:
            gru_unroll(gru, x)
        return counter.get_total_flops()

    hidden_matmuls = 2 * t * n * h * 3 * h
    fused = counted()
    with fused_gru.disabled():
        plain = counted()
    assert plain >= fused + hidden_matmuls
    assert counted() == fused  # the op again once the block ends
