"""Trajectory encoders: h_tau = GRU(ReLU(fc(o, a_prev, id))), paper Fig. 1 (b) and (c).

Acting steps one timestep at a time with the GRUCell equations; learning unrolls the whole
sequence, with one C++ op on the CPU (``rode.fused_gru``) and ``nn.GRU`` (cuDNN) on a GPU.
All read the same ``nn.GRU`` parameters, so what the learner trains is exactly what the actors
run. Sequences are time-major, nn.GRU's own layout: a contiguous [T, N, H] input lets every
step's input be projected in one matmul, where a batch-first one took a batched matmul over
T copies of the weights, and as many in the backward pass (a tenth of a T150 update).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rode.fused_gru import gru_unroll


class TrajectoryEncoder(nn.Module):
    def __init__(self, input_dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.fc = nn.Linear(input_dim, hidden_dim)
        self.gru = nn.GRU(hidden_dim, hidden_dim)

    def step(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """One timestep for [N, input_dim] inputs and [N, hidden] state."""
        w_ih, w_hh, b_ih, b_hh = self.gru.all_weights[0]
        return torch.gru_cell(F.relu(self.fc(x)), h, w_ih, w_hh, b_ih, b_hh)

    def unroll(self, x: torch.Tensor) -> torch.Tensor:
        """The whole sequence [T, N, input_dim] from a zero state, to [T, N, hidden]."""
        return gru_unroll(self.gru, F.relu(self.fc(x)))


class FeedForwardEncoder(nn.Module):
    """The RODE-FC ablation (appendix D): the role selector sees only the current input."""

    def __init__(self, input_dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.fc = nn.Linear(input_dim, hidden_dim)

    def step(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        return F.relu(self.fc(x))

    def unroll(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.fc(x))
