"""The action encoder f_e and the forward model that trains it (paper Eq. 1).

z_a = f_e(one_hot(a)). The forward model predicts agent i's next observation and the team
reward from [z_{a_i}, o_i, a_{-i}]:

    L_e = sum_i ||p_o(z_{a_i}, o_i, a_{-i}) - o_i'||^2 + lambda_e * sum_i (p_r(...) - r)^2

averaged over the alive agents of the filled steps (the authors' code does not mask).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rode.data_parallel import masked_mean


class ActionEncoder(nn.Module):
    def __init__(
        self, n_agents: int, n_actions: int, obs_dim: int, repr_dim: int, hidden_dim: int = 64
    ) -> None:
        super().__init__()
        self.n_agents, self.n_actions = n_agents, n_actions
        self.f_e = nn.Sequential(
            nn.Linear(n_actions, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, repr_dim)
        )
        context_dim = 32
        self.context = nn.Sequential(
            nn.Linear(obs_dim + (n_agents - 1) * n_actions, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, context_dim),
        )
        self.p_o = nn.Sequential(
            nn.Linear(context_dim + repr_dim, 32), nn.ReLU(), nn.Linear(32, obs_dim)
        )
        self.p_r = nn.Sequential(nn.Linear(context_dim + repr_dim, 32), nn.ReLU(), nn.Linear(32, 1))

    def representations(self) -> torch.Tensor:
        """z_a for every action, [n_actions, d]."""
        return self.f_e(torch.eye(self.n_actions, device=next(self.f_e.parameters()).device))

    def other_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """One-hot actions of the other agents, [..., n, (n-1)*A], without a Python loop."""
        n = self.n_agents
        one_hot = F.one_hot(actions, self.n_actions).float()  # [..., n, A]
        others = ~torch.eye(n, dtype=torch.bool, device=actions.device)  # [n, n]
        index = others.nonzero()[:, 1].view(n, n - 1)  # row i: every agent but i
        return one_hot[..., index, :].flatten(-2)

    def predict(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """p_o and p_r of [z_{a_i}, o_i, a_{-i}]: o_i' [..., n, o] and r per agent [..., n]."""
        z = self.representations()[actions]
        h = self.context(torch.cat([obs, self.other_actions(actions)], dim=-1))
        hz = torch.cat([h, z], dim=-1)
        return self.p_o(hz), self.p_r(hz).squeeze(-1)

    def loss(
        self,
        obs: torch.Tensor,  # [B, T, n, o]
        actions: torch.Tensor,  # [B, T, n]
        next_obs: torch.Tensor,  # [B, T, n, o]
        reward: torch.Tensor,  # [B, T]
        mask: torch.Tensor,  # [B, T, n] filled step and alive agent
        reward_weight: float,
    ) -> torch.Tensor:
        obs_pred, reward_pred = self.predict(obs, actions)
        obs_err = (obs_pred - next_obs).pow(2).sum(-1)
        reward_err = (reward_pred - reward.unsqueeze(-1)).pow(2)
        per_agent = obs_err + reward_weight * reward_err
        return masked_mean(per_agent, mask)
