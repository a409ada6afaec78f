"""ROMA's stochastic roles (Wang et al., ICML 2020), as its official SMAC code runs them
(``latent_ce_dis_rnn_agent.py``; ../shared/reference/baselines.md section 2).

Every step each agent draws a Gaussian role from its input, and a hypernetwork turns the role
into the last layer of the agent's Q-network, so agents with similar roles act alike. Two
regularisers make the roles identifiable from the trajectory and specialised; QMIX (pymarl's
one-layer hypernetworks) mixes the utilities and everything trains under one loss:

  role              mu, log var = f(x_t),  var = max(exp(log var), var_floor),
                    rho = mu + sqrt(var) eps,  eps ~ N(0, I), redrawn every step, test included
  utility           e = block(rho),  Q_i(tau_i, .) = h_t W(e) + c(e),  W(e): [H x A]
  identifiability   L_CE = softplus(min(1/w_KL, sum_{b,i} w_H H[N(mu, var)] + w_KL KL[N(mu, var)
                    || q_xi]) / (B n)),  q_xi = N(g(sg(h_{t-1}), x_t)), the learner's inference net
  specialisation    m_ij = (1/L) sum_d max(log N(rho_jd; mu_id, var_id) + 13.9, -13.9),
                    d_ij = |d_phi(rho_i, rho_j)|, both min-max normalised over the n^2 pairs of
                    each episode (m^, d^):
                    L_D = w_D (sum |d^| - w_soft sum min(m^ + d^, 1)) / (B n) / n
  total             L = L_TD + mean_t (L_CE,t + L_D,t) over every step of the padded batch

baselines.md numbers none of these with the paper's equations. Where the code departs from the
paper, this follows the code, which produced the published numbers: the role comes from the
agent's whole input x_t = (o_t, a_{t-1}, id) (the paper's o_t: ``roma_role_from_obs``), L_CE is
wrapped in a softplus (``roma_ce_softplus=false`` drops it), d_phi scores sampled roles and the
"MI" term is the likelihood of j's role under i's distribution (the paper's use trajectories;
not offered), and w_D is divided by n (the paper's: ``roma_dis_loss_weight`` times n). As in
the code, padded steps and dead agents are not masked out of the regularisers, and every
batch norm normalises with the statistics of the batch at hand, never running ones. So the
envs act as the official parallel runner steps them (``ROMA_PRESET`` in rode/config.py): 8 in
lockstep, an env whose episode ended waiting on zero inputs until all have, so each step's
batch norms see what the learner's see at that step; and one update per 8 episodes, the
target copied every 200 episodes. Off MMM2 the entropy weight and variance floor are the
README's for other maps. Epsilon anneals as for every algorithm here, as the RODE paper ran
its baselines (the official config's 50 steps is ``--set epsilon_anneal_steps=50``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from rode.config import AlgoConfig

LOG_2PI = math.log(2 * math.pi)
LIKELIHOOD_SHIFT = 13.9  # the official m_ij's shift and floor (about -log 1e-6)


class StepBatchNorm(nn.Module):
    """Batch norm over the first dim (envs or episodes) and the agents of x [B, ..., n, F],
    separately for every index in between (time, pair shift).

    The official code runs its batch norms in train mode throughout, one timestep at a time,
    so acting normalises over the envs x agents of the step and learning over the episodes x
    agents of each step; running statistics are never read, so none are kept.
    """

    def __init__(self, features: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(features))
        self.bias = nn.Parameter(torch.zeros(features))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(x - mean) / sqrt(var + eps) * weight + bias as x * scale + shift: one pass for
        both statistics and one fused op over x, where four elementwise ops each made a copy
        of it (forward and backward 224 -> 146 ms on the specialisation loss's pairs at
        corridor's shape, one core)."""
        var, mean = torch.var_mean(x, (0, x.dim() - 2), keepdim=True, correction=0)
        scale = torch.rsqrt(var + self.eps) * self.weight
        return torch.addcmul(self.bias - mean * scale, x, scale)


def block(in_dim: int, out_dim: int) -> nn.Sequential:
    """The official small network's unit: Linear -> batch norm -> LeakyReLU(0.01)."""
    return nn.Sequential(nn.Linear(in_dim, out_dim), StepBatchNorm(out_dim), nn.LeakyReLU(0.01))


class RoleSample(NamedTuple):
    """Each agent's role distribution N(mu, var) and the role drawn from it, [..., n, L]."""

    mu: torch.Tensor
    var: torch.Tensor
    rho: torch.Tensor


class RomaSteps(NamedTuple):
    """What the regularisers read of a padded batch: GRU states h_t [B, T+1, n, H] and roles."""

    h: torch.Tensor
    roles: RoleSample


def gaussian(out: torch.Tensor, var_floor: float) -> tuple[torch.Tensor, torch.Tensor]:
    """mu and var = max(exp(second half), var_floor) from a [..., 2L] output."""
    mu, log_var = out.chunk(2, dim=-1)
    return mu, log_var.exp().clamp(min=var_floor)


class Roma(nn.Module):
    """ROMA's networks around the agents' GRU (``RodeNetworks.policy_encoder``, the trunk):
    the role encoder f, the inference net q_xi, the decoder to the last layer, and d_phi."""

    def __init__(
        self, input_dim: int, obs_dim: int, gru_dim: int, n_actions: int, config: AlgoConfig
    ) -> None:
        super().__init__()
        latent, hidden = config.roma_latent_dim, config.roma_hidden_dim
        self.gru_dim, self.n_actions, self.var_floor = gru_dim, n_actions, config.roma_var_floor
        # Our inputs open with the observation, so the paper's o_t is the first obs_dim.
        self.role_input_dim = obs_dim if config.roma_role_from_obs else input_dim
        self.encoder = nn.Sequential(
            block(self.role_input_dim, hidden), nn.Linear(hidden, 2 * latent)
        )
        self.inference = nn.Sequential(
            block(gru_dim + input_dim, hidden), nn.Linear(hidden, 2 * latent)
        )
        self.decoder = block(latent, hidden)
        self.w = nn.Linear(hidden, gru_dim * n_actions)
        self.c = nn.Linear(hidden, n_actions)
        self.dissimilarity = nn.Sequential(block(2 * latent, hidden), nn.Linear(hidden, 1))

    def roles(self, x: torch.Tensor, gen: torch.Generator | None = None) -> RoleSample:
        """rho = mu + sqrt(var) eps for inputs x [B, ..., n, in], reparameterised; the noise
        comes from ``gen`` (an actor's) or the global generator (the learner's)."""
        mu, var = gaussian(self.encoder(x[..., : self.role_input_dim]), self.var_floor)
        eps = torch.randn(mu.shape, generator=gen, device=mu.device, dtype=mu.dtype)
        return RoleSample(mu, var, mu + var.sqrt() * eps)

    def features(self, h: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
        """[h_t, e] with e = block(rho): what ``utility`` reads, row by row. The decoder's
        batch norm needs the whole step, so it runs here, before the learner picks rows."""
        return torch.cat([h, self.decoder(rho)], dim=-1)

    def utility(self, features: torch.Tensor) -> torch.Tensor:
        """Q_i = h_t W(e) + c(e) over all actions, [..., A].

        W(e) = M e + m is linear in e, so h_t W(e) = (h_t M) e + h_t m: contracting h_t with
        M first never builds each row's [H x A] layer, a tensor of H * A per row that made up
        most of ROMA's update time (the same values, summed in another order).
        """
        h, e = features.split([self.gru_dim, features.shape[-1] - self.gru_dim], dim=-1)
        hidden, actions = e.shape[-1], self.n_actions
        h_m = h @ self.w.weight.view(self.gru_dim, actions * hidden)  # h_t M, [..., A * E]
        h_m_e = (h_m.unflatten(-1, (actions, hidden)) * e.unsqueeze(-2)).sum(-1)
        return h_m_e + h @ self.w.bias.view(self.gru_dim, actions) + self.c(e)

    def inferred(self, steps: RomaSteps, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """q_xi(rho | tau) = N(g(sg(h_{t-1}), x_t)) over a padded batch, h_{-1} = 0: the
        learner's estimate of the role from the trajectory so far, which trains f but not the
        GRU."""
        h_prev = torch.cat([torch.zeros_like(steps.h[:, :1]), steps.h[:, :-1]], dim=1).detach()
        return gaussian(self.inference(torch.cat([h_prev, x], dim=-1)), self.var_floor)


# -- the regularisers, per step of a padded batch [B, T, n, L] ---------------------------------


def identifiability_loss(
    roles: RoleSample,
    mu_q: torch.Tensor,
    var_q: torch.Tensor,
    h_weight: float,
    kl_weight: float,
    softplus: bool = True,
) -> torch.Tensor:
    """L_CE,t [T] = softplus(min(1/w_KL, sum_{b,i,d} w_H H + w_KL KL) / (B n)), where
    H = log(2 pi e var) / 2 and KL[N(mu, var) || N(mu_q, var_q)] =
    (log(var_q / var) + (var + (mu - mu_q)^2) / var_q - 1) / 2."""
    mu, var = roles.mu, roles.var
    entropy = 0.5 * (LOG_2PI + 1 + var.log())
    kl = 0.5 * ((var_q / var).log() + (var + (mu - mu_q).pow(2)) / var_q - 1)
    total = (h_weight * entropy + kl_weight * kl).sum((0, 2, 3)).clamp(max=1 / kl_weight)
    loss = total / (mu.shape[0] * mu.shape[2])
    return F.softplus(loss) if softplus else loss


def role_pairs(x: torch.Tensor) -> torch.Tensor:
    """x [..., n, L] of agent j = (i - k) mod n at [..., k - 1, i, :], k = 1..n (k = n: i
    itself): [..., n, n, L], every ordered pair once."""
    n = x.shape[-2]
    return torch.stack([x.roll(k, dims=-2) for k in range(1, n + 1)], dim=-3)


def role_likelihoods(roles: RoleSample) -> torch.Tensor:
    """m_ij [..., n, n] = (1/L) sum_d max(log N(rho_jd; mu_id, var_id) + 13.9, -13.9), j as in
    ``role_pairs``."""
    rho_j = role_pairs(roles.rho)
    mu, var = roles.mu.unsqueeze(-3), roles.var.unsqueeze(-3)
    log_prob = -0.5 * ((rho_j - mu).pow(2) / var + var.log() + LOG_2PI)
    return (log_prob + LIKELIHOOD_SHIFT).clamp(min=-LIKELIHOOD_SHIFT).mean(-1)


def dissimilarities(
    d_phi: Callable[[torch.Tensor], torch.Tensor], rho: torch.Tensor
) -> torch.Tensor:
    """d_ij [..., n, n] = |d_phi(rho_i, rho_j)|, j as in ``role_pairs``."""
    rho_i = rho.unsqueeze(-3).expand(*rho.shape[:-2], rho.shape[-2], *rho.shape[-2:])
    return d_phi(torch.cat([rho_i, role_pairs(rho)], dim=-1)).squeeze(-1).abs()


def min_max(x: torch.Tensor) -> torch.Tensor:
    """x [B, T, n, n] scaled to [0, 1] over each (episode, step)'s n^2 pairs."""
    low, high = x.amin((-2, -1), keepdim=True), x.amax((-2, -1), keepdim=True)
    return (x - low) / (high - low + 1e-12)


def specialisation_loss(
    m: torch.Tensor, d: torch.Tensor, weight: float, soft_weight: float
) -> torch.Tensor:
    """L_D,t [T] = w_D (sum_{b,ij} |d^| - w_soft sum_{b,ij} min(m^ + d^, 1)) / (B n) / n from
    m_ij and d_ij [B, T, n, n]: roles far apart in likelihood may be alike in behaviour only as
    far as d_phi allows, and the sum of |d^| keeps d_phi from calling everything dissimilar."""
    b, n = m.shape[0], m.shape[-1]
    m_hat, d_hat = min_max(m), min_max(d)
    close = (m_hat + d_hat).clamp(max=1.0).sum((0, 2, 3))
    return weight * (d_hat.abs().sum((0, 2, 3)) - soft_weight * close) / (b * n) / n


def specialisation_weight(config: AlgoConfig, env_steps: int) -> float:
    """w_D at ``env_steps``: a step on after ``roma_dis_time`` (the official config, from the
    start), or with ``roma_dis_sigmoid`` the official ramp w_D / (1 + e^((1e7 - t) / 2e6))."""
    w = config.roma_dis_loss_weight
    if config.roma_dis_sigmoid:
        return w / (1 + math.exp((1e7 - env_steps) / 2e6))
    return w if env_steps > config.roma_dis_time else 0.0


def regularisers(
    roma: Roma, x: torch.Tensor, steps: RomaSteps, config: AlgoConfig, env_steps: int
) -> dict[str, torch.Tensor]:
    """mean_t L_CE,t and mean_t L_D,t over every step of a padded batch with inputs x
    [B, T+1, n, in]; L_D is not computed while its weight is 0."""
    mu_q, var_q = roma.inferred(steps, x)
    ce = identifiability_loss(
        steps.roles,
        mu_q,
        var_q,
        config.roma_h_loss_weight,
        config.roma_kl_loss_weight,
        config.roma_ce_softplus,
    )
    weight = specialisation_weight(config, env_steps)
    if weight > 0:
        m = role_likelihoods(steps.roles)
        d = dissimilarities(roma.dissimilarity, steps.roles.rho)
        dis = specialisation_loss(m, d, weight, config.roma_soft_constraint_weight).mean()
    else:
        dis = torch.zeros((), device=x.device)
    return {"roma_ce_loss": ce.mean(), "roma_dis_loss": dis}
