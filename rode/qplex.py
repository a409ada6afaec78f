"""QPLEX's duplex dueling mixer (Wang et al., ICLR 2021), as its official SMAC code runs it
(``dmaq_qatten``; ../shared/reference/baselines.md section 1).

QMIX's monotonic Q_tot is one IGM function class; QPLEX writes every Q_tot whose greedy joint
action is the agents' greedy actions, as a value plus a positively weighted advantage:

  transformation  w_i(s) = sum_h alpha_{h,i}(s) + 1e-10 > 0,  b_i(s) = c(s) / n
                  (weighted heads: sum_h |g_h(s)| alpha_{h,i}(s) + 1e-10)
                  alpha_{h,i} = softmax_i(query_h(s) . key_h(u_i) / sqrt(d)),  u_i: agent i's
                  block of the state
                  Q'_i = w_i Q_i + b_i,  V'_i = w_i max Q_i + b_i,  A'_i = Q'_i - V'_i <= 0
  lambda          lambda_i(s, a) = sum_k upsilon_k(s) phi_{k,i}(s) psi_{k,i}(s, a) > 0
  dueling mixing  Q_tot = sum_i V'_i + sum_i lambda_i A'_i = sum_i Q'_i + sum_i (lambda_i - 1) A'_i

IGM holds by construction: A'_i is 0 at agent i's greedy choice and negative elsewhere, and
lambda_i > 0, so Q_tot = sum_i V'_i, its maximum, exactly when every agent is greedy. The
official code computes the last form with the advantage detached, sg(A'_i), so the agents,
the attention and c(s) learn through sum_i Q'_i alone (a Qatten mixer) and lambda through the
advantage term alone; that produced the published numbers and is the default here
(``qplex_stop_gradient``; false gives every term its gradient). The official SMAC config leaves
the heads unweighted and its comment suggests weighting them (an MLP g(s) -> one weight a head)
on MMM2 and 3s5z_vs_3s6z; that is ``qplex_weighted_head``. For MMM2 it also suggests
``nonlinear``: each key reads [u_i, Q_i], so the weights depend on the chosen values and Q_tot
is no longer linear in them (``qplex_nonlinear``; V'_i then moves with the joint action, so
IGM is no longer guaranteed, as in the official code).

The mixer is told the choices (actions, or RODE's roles) as a ``Choices``: each agent's best
value over what it could choose, and the joint choice one-hot that psi reads with the state.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn


class Choices(NamedTuple):
    """What QPLEX reads beyond (Q_i, s)."""

    q_max: torch.Tensor  # [..., n] max_c Q_i(c) over the agent's allowed choices, no gradient
    one_hot: torch.Tensor  # [..., n, C] the joint choice


def joint_choices(
    q: torch.Tensor, choice: torch.Tensor, allowed: torch.Tensor, drop: torch.Tensor | None = None
) -> Choices:
    """``Choices`` from the values of every choice q [..., n, C], the one taken [..., n] and
    the mask it was taken under [..., n, C] (so max Q_i >= Q_i(choice) and A'_i <= 0).

    The max is detached, as the official learner takes it from a copy. Agents in ``drop``
    [..., n] (dead, or holding a role that no longer exists) get 0 in both: no advantage, and
    no slot of psi's input, so choice slots nobody can hold stay 0 and add nothing.
    """
    q_max = q.detach().masked_fill(~allowed, float("-inf")).amax(-1)
    one_hot = F.one_hot(choice, q.shape[-1]).to(q.dtype)
    if drop is not None:
        q_max = q_max.masked_fill(drop, 0.0)
        one_hot = one_hot.masked_fill(drop.unsqueeze(-1), 0.0)
    return Choices(q_max, one_hot)


class QPLEXMixer(nn.Module):
    """Q_tot from chosen Q_i [..., n], the state [..., S] and ``Choices`` over C choices.

    Sizes follow the official SMAC config: ``embed_dim`` (32) is the query/key size and c's
    hidden layer, ``hypernet_dim`` (64) the queries' hidden layer; each lambda kernel's three
    maps are single linear layers. The state's first n * agent_state_dim entries are the
    agents' blocks u_i the keys read (with ``nonlinear``, [u_i, Q_i]).
    """

    def __init__(
        self,
        n_agents: int,
        state_dim: int,
        agent_state_dim: int,
        n_choices: int,
        embed_dim: int = 32,
        hypernet_dim: int = 64,
        heads: int = 4,
        kernels: int = 4,
        stop_gradient: bool = True,
        weighted_head: bool = False,
        nonlinear: bool = False,
    ) -> None:
        super().__init__()
        if not 0 < n_agents * agent_state_dim <= state_dim:
            raise ValueError(
                f"QPLEX needs {n_agents} agent blocks of {agent_state_dim} at the head of a"
                f" state of {state_dim}"
            )
        self.n_agents, self.agent_state_dim, self.embed_dim = n_agents, agent_state_dim, embed_dim
        self.heads, self.kernels, self.stop_gradient = heads, kernels, stop_gradient
        self.nonlinear = nonlinear
        # Transformation: attention weights w_i(s) and the bias c(s).
        self.queries = nn.ModuleList(
            nn.Sequential(
                nn.Linear(state_dim, hypernet_dim),
                nn.ReLU(),
                nn.Linear(hypernet_dim, embed_dim, bias=False),
            )
            for _ in range(heads)
        )
        key_dim = agent_state_dim + int(nonlinear)
        self.keys = nn.Linear(key_dim, heads * embed_dim, bias=False)  # every head's
        self.head_weights = (
            nn.Sequential(
                nn.Linear(state_dim, hypernet_dim), nn.ReLU(), nn.Linear(hypernet_dim, heads)
            )
            if weighted_head
            else None
        )
        self.c = nn.Sequential(nn.Linear(state_dim, embed_dim), nn.ReLU(), nn.Linear(embed_dim, 1))
        # Lambda: every kernel's upsilon_k(s), phi_k(s) and psi_k(s, a), one layer each.
        self.upsilon = nn.Linear(state_dim, kernels)
        self.phi = nn.Linear(state_dim, kernels * n_agents)
        self.psi = nn.Linear(state_dim + n_agents * n_choices, kernels * n_agents)

    def attention_logits(self, state: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """query_h(s) . key_h(u_i) [..., heads, n], before the 1/sqrt(d) scale (the official
        regulariser penalises these); the chosen values q [..., n] join u_i if nonlinear."""
        n, d = self.n_agents, self.agent_state_dim
        units = state[..., : n * d].unflatten(-1, (n, d))  # u_i [..., n, d]
        if self.nonlinear:
            units = torch.cat([units, q.unsqueeze(-1)], -1)
        keys = self.keys(units).unflatten(-1, (self.heads, self.embed_dim)).transpose(-2, -3)
        queries = torch.stack([query(state) for query in self.queries], dim=-2)  # [..., H, E]
        return (queries.unsqueeze(-2) * keys).sum(-1)

    def weights(self, state: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
        """w_i(s) = sum_h softmax_i(logit_{h,i} / sqrt(d)) + 1e-10 > 0, [..., n], from
        ``attention_logits``; with weighted heads each head's softmax is scaled by |g_h(s)|
        first."""
        alpha = torch.softmax(logits / math.sqrt(self.embed_dim), dim=-1)
        if self.head_weights is not None:
            alpha = alpha * self.head_weights(state).abs().unsqueeze(-1)
        return alpha.sum(-2) + 1e-10

    def lambdas(self, state: torch.Tensor, one_hot: torch.Tensor) -> torch.Tensor:
        """lambda_i(s, a) = sum_k upsilon_k(s) phi_{k,i}(s) psi_{k,i}(s, a) > 0, [..., n]."""
        k, n = self.kernels, self.n_agents
        upsilon = self.upsilon(state).abs() + 1e-10  # [..., K]
        phi = torch.sigmoid(self.phi(state)).unflatten(-1, (k, n))
        psi = torch.sigmoid(self.psi(torch.cat([state, one_hot.flatten(-2)], -1)))
        return (upsilon.unsqueeze(-1) * phi * psi.unflatten(-1, (k, n))).sum(-2)

    def forward(self, q: torch.Tensor, state: torch.Tensor, choices: Choices) -> torch.Tensor:
        """Q_tot = sum_i Q'_i + sum_i (lambda_i - 1) A'_i, with sg(A'_i) by default, [...]."""
        return self.mix(q, state, choices)[0]

    def mix(
        self, q: torch.Tensor, state: torch.Tensor, choices: Choices
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Q_tot [...] and the attention logits [..., heads, n] it was mixed with, which the
        learner's regulariser penalises (one computation for both, as in the official code)."""
        logits = self.attention_logits(state, q)
        w = self.weights(state, logits)
        b = self.c(state) / self.n_agents  # b_i(s) = c(s) / n, the same for every agent
        q_prime = w * q + b  # Q'_i
        advantage = w * (q - choices.q_max)  # A'_i = Q'_i - V'_i
        if self.stop_gradient:
            advantage = advantage.detach()
        lam = self.lambdas(state, choices.one_hot)
        return q_prime.sum(-1) + ((lam - 1) * advantage).sum(-1), logits
