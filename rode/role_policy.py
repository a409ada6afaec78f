"""Role policies (paper section 2.2): Q_i(tau, a_k) = z_tau . z_{a_k}, z_tau = W_j h_tau.

Each role j is one linear layer; all K layers are stored as one [hidden, K*d] matrix, applied
in one matmul (K small ones would cost more), of which each step keeps the head of the role
stored for it: the learner never re-selects roles.
"""

from __future__ import annotations

import torch
from torch import nn


def _select(out: torch.Tensor, roles: torch.Tensor, n_roles: int) -> torch.Tensor:
    """Pick role ``roles[...]``'s slice out of [..., K*m] head outputs, giving [..., m]."""
    out = out.unflatten(-1, (n_roles, -1))
    index = roles[..., None, None].expand(*roles.shape, 1, out.shape[-1])
    return out.gather(-2, index).squeeze(-2)


class DotRolePolicies(nn.Module):
    def __init__(self, hidden_dim: int, repr_dim: int, n_actions: int, n_roles: int) -> None:
        super().__init__()
        self.n_roles = n_roles
        self.heads = nn.Linear(hidden_dim, n_roles * repr_dim)

    def forward(
        self, h: torch.Tensor, roles: torch.Tensor, action_repr: torch.Tensor
    ) -> torch.Tensor:
        """Q-values over all actions [..., A] under each step's role ``roles[...]``."""
        return _select(self.heads(h), roles, self.n_roles) @ action_repr.T


class QRolePolicies(nn.Module):
    """Plain Q-heads (the no-representation ablation; with one role, the QMIX/VDN agent)."""

    def __init__(self, hidden_dim: int, repr_dim: int, n_actions: int, n_roles: int) -> None:
        super().__init__()
        self.n_roles = n_roles
        self.heads = nn.Linear(hidden_dim, n_roles * n_actions)

    def forward(
        self, h: torch.Tensor, roles: torch.Tensor, action_repr: torch.Tensor
    ) -> torch.Tensor:
        return _select(self.heads(h), roles, self.n_roles)
