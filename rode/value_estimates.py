"""Are a checkpoint's values right? Q_tot of the actions played against the return that followed.

Q-learning with a max in the target can overestimate until training diverges; the TD loss
alone does not say so, since a learner can fit its own inflated targets. The direct check
(van Hasselt et al. 2016, the double-DQN paper) plays the greedy policy and compares, at every
step t, the mixed value Q_tot(s_t, a_t) with the discounted return G_t = sum_k gamma^k r_{t+k}
that actually followed. Only episodes that ended (a win or a loss) count: at the time limit
G_t is cut short while Q_tot rightly counts on more. HSD's low level mixes nothing: each
agent's Q_i is its own estimate of the return (of alpha r_t plus its intrinsic reward), so its
"Q_tot" is their mean.
"""

from __future__ import annotations

import torch

from rode.data_parallel import masked_mean
from rode.episode_buffer import Batch, Episode, collate
from rode.mixer import IndependentQ, mix
from rode.networks import RodeNetworks
from rode.packing import unroll
from rode.qplex import joint_choices


def returns_to_go(reward: torch.Tensor, gamma: float) -> torch.Tensor:
    """G_t = r_t + gamma G_{t+1} for rewards [B, T] (zero past each episode's end)."""
    g = torch.zeros_like(reward)
    later = torch.zeros_like(reward[:, 0])
    for t in reversed(range(reward.shape[1])):
        later = reward[:, t] + gamma * later
        g[:, t] = later
    return g


def played_values(networks: RodeNetworks, b: Batch) -> torch.Tensor:
    """Q_i(tau_t, .) [B, T, n, A] at the steps that act, under the roles the batch holds."""
    x = networks.batch_inputs(b)
    h = networks.features(x, unroll(networks.policy_encoder, x))[:, :-1]
    return networks.action_values(h, b.roles[:, :-1])


@torch.no_grad()
def value_estimates(
    networks: RodeNetworks, episodes: list[Episode], gamma: float
) -> dict[str, float | int | None]:
    """Mean Q_tot, mean G_t and their gap (the overestimate) over the steps of ended episodes,
    and the gap at t = 0 alone; None where no episode ended."""
    ended = [e for e in episodes if e.terminated]
    if not ended:
        keys = ("q_tot_mean", "return_to_go_mean", "overestimate", "overestimate_start")
        return {"value_episodes": 0} | dict.fromkeys(keys)
    b = collate(ended)
    q = played_values(networks, b)
    q_taken = q.gather(-1, b.actions.unsqueeze(-1)).squeeze(-1)
    allowed = networks.allowed_actions(b.avail[:, :-1], b.roles[:, :-1])
    # Padded steps allow no choice, and QPLEX's max over none would make them NaN.
    padded = (b.filled == 0).unsqueeze(-1).expand_as(q_taken)
    q_tot = mix(  # [B, T]
        networks.mixer,
        q_taken,
        b.state[:, :-1],
        lambda: joint_choices(q, b.actions, allowed, drop=padded),
    )
    if isinstance(networks.mixer, IndependentQ):
        q_tot = q_tot.mean(-1)
    g = returns_to_go(b.reward * b.filled, gamma)
    q_mean, g_mean = float(masked_mean(q_tot, b.filled)), float(masked_mean(g, b.filled))
    return {
        "value_episodes": len(ended),
        "q_tot_mean": q_mean,
        "return_to_go_mean": g_mean,
        "overestimate": q_mean - g_mean,  # the mean gap over steps: the means' difference
        "overestimate_start": float((q_tot[:, 0] - g[:, 0]).mean()),
    }
