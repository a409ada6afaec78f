"""HSD, hierarchical learning with skill discovery (Yang et al., AAMAS 2020), as
../shared/reference/baselines.md section 3 describes its official code, on our GRU agents.

Every k steps (``role_interval``: 10, the official config's steps_per_assign, in
``HSD_PRESET``) each agent picks one of K skills z with a high-level Q over skills, mixed by
QMIX and trained on the team reward of the k-step segment: this is RODE's role level as it
stands (role encoder, a plain Q-selector, role mixer, ``role_td_loss``), with K
skills that every action may serve instead of clustered roles. In between, a skill-conditioned
low level (the shared GRU, one Q-head per skill) learns by independent Q-learning on

  low-level reward   r_low_{t,i} = alpha r_t + (1 - alpha) q_psi(z_i | segment_i)   (t: the
                     segment's last step), y_i = r_low_i + gamma (1 - d) Qbar_i(tau', z_i, a*),
                     a* = argmax_{a' avail} Q_i(tau', z_i, a'), the same z_i (as the official
                     code), dead agents left out
  decoder            q_psi(z | segment) = softmax(W mean_t BiLSTM(f_{s}, f_{s+skip}, ...)),
                     f: per-step features, differenced frame to frame (hsd_state_difference)
  decoder loss       L_dec = mean over complete segments of living agents of -log q_psi(z | seg)
  total              L = L_TD(low) + L_TD(skills) + L_dec, one optimiser step

Choices for skirmish (the official code targets STS2, whose first 10 observation entries are
the puck and the agent itself; ours are move flags and enemies):
- Decoder features: the agent's own ally block of the state (health, cooldown, position,
  shield, type; ``hsd_decoder_features=state_block``), differenced, so the decoder reads where
  the agent went and what it lost over the segment: what a skill is meant to decide, in the
  same frame for every agent and whatever it sees. ``obs`` gives it the whole observation
  (egocentric, noisier across slots).
- Intrinsic-reward schedule: alpha = 1 (no intrinsic reward) for the first
  ``hsd_intrinsic_start`` env steps (50K: the paper's epsilon anneal on most maps, so skills
  are first learnt on the team reward; on its slow-anneal maps, 3s5z_vs_3s6z among them, it
  comes while epsilon is still near 0.9), then linear to 0.6 over ``hsd_alpha_anneal_steps``
  (200K, about the official 40 drops of 0.01 at 100 episodes each at SMAC episode lengths). The
  official gate, a drop of 0.01 after each evaluation won >= 70% of the time, is not used: on
  hard maps it may never open, a distributed learner sees no evaluations, and a schedule of the
  env steps the checkpoint carries resumes exactly.
- The intrinsic reward lands on the segment's last transition, whose Q-head is the skill that
  earned it (the official code stores it on the next transition, under the new skill); the
  episode's last, incomplete segment gets none, as in the official code.
- Exploration: the paper's epsilon for every method (1.0 to 0.05 over 50K steps, 500K on
  its three slow maps, "for both RODE and all the baselines"), where the official code anneals
  one epsilon from 0.5 over 1000 episodes.
Departures from the official code, to share the learner of the other algorithms: a GRU low
level over (o, a_prev, id) where it has an MLP over [o, z]; a high level on the current input
with a_prev and id (64 units, RODE's two-layer QMIX hypernetworks with a 32-wide mixing layer,
where it has 128 units over o and one-layer ones 64 wide); the segment's plain reward sum
without the official extra gamma^k (``role_return=smdp`` discounts within it); double Q,
RMSprop and hard target updates; and the decoder trained on every batch's segments inside the
one update, scoring the intrinsic reward of replayed segments it has trained on before, where
the official one takes one step per 1000 fresh segments and scores each segment before it
trains on it (at 1M steps on 3s5z_vs_3s6z with k = 5 its loss was 1.92, near ln 8 = 2.08: no
sign of it memorising the replay).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from rode.config import AlgoConfig, DecoderFeatures
from rode.envs.base import EnvSpec
from rode.episode_buffer import Batch


class SkillDecoder(nn.Module):
    """q_psi(z | segment): a bidirectional LSTM (forget-gate bias 1, as the official one), its
    outputs mean-pooled over the segment's frames, then a linear layer to skill logits."""

    def __init__(self, spec: EnvSpec, config: AlgoConfig) -> None:
        super().__init__()
        self.n_agents, self.agent_state_dim = spec.n_agents, spec.agent_state_dim
        self.features = config.hsd_decoder_features
        self.skip, self.difference = config.hsd_traj_skip, config.hsd_state_difference
        in_dim = (
            spec.agent_state_dim if self.features == DecoderFeatures.STATE_BLOCK else spec.obs_dim
        )
        hidden = config.hsd_decoder_hidden
        self.lstm = nn.LSTM(in_dim, hidden, batch_first=True, bidirectional=True)
        with torch.no_grad():
            for name, bias in self.lstm.named_parameters():
                if name.startswith("bias_ih"):
                    bias[hidden : 2 * hidden] = 1.0  # PyTorch's gate order: i, f, g, o
                elif name.startswith("bias_hh"):
                    bias[hidden : 2 * hidden] = 0.0
        self.out = nn.Linear(2 * hidden, config.hsd_skills)

    def step_features(self, b: Batch) -> torch.Tensor:
        """f_t [B, T+1, n, F]: each agent's block of the state, or its observation."""
        if self.features == DecoderFeatures.OBS:
            return b.obs
        n, d = self.n_agents, self.agent_state_dim
        return b.state[..., : n * d].unflatten(-1, (n, d))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """Skill logits [N, K] for segments of frames [N, L, F]."""
        out, _ = self.lstm(frames)
        return self.out(out.mean(1))


class Segments(NamedTuple):
    """Every k-step segment of a batch, [B, S, n]: the skill held, and whether it counts (whole,
    its agent alive at its start)."""

    skills: torch.Tensor
    valid: torch.Tensor


def segment_frames(f: torch.Tensor, c: int, skip: int, difference: bool) -> torch.Tensor:
    """f [B, T, n, F] to the decoder's input [B, S, n, L, F], S = ceil(T / c): of each
    segment's c frames every skip-th, then with ``difference`` f_{j+1} - f_j."""
    t = f.shape[1]
    blocks = F.pad(f, (0, 0, 0, 0, 0, -t % c)).unflatten(1, (-1, c))[:, :, ::skip]
    if difference:
        blocks = blocks[:, :, 1:] - blocks[:, :, :-1]
    return blocks.permute(0, 1, 3, 2, 4)  # [B, S, n, L, F]


def segments(b: Batch, c: int) -> Segments:
    """The skills and validity of the segments starting at t = 0, c, 2c, ..."""
    starts = torch.arange(0, b.max_t, c, device=b.reward.device)
    whole = (starts[None, :] + c <= b.lengths[:, None]).unsqueeze(-1)  # [B, S, 1]
    return Segments(b.roles[:, starts], whole & b.alive[:, starts])


def decoder_outputs(
    decoder: SkillDecoder, b: Batch, c: int
) -> tuple[torch.Tensor, torch.Tensor, Segments]:
    """L_dec = mean over valid segments of -log q_psi(z | seg), and q_psi(z | seg) [B, S, n]
    of the skill held (detached; 0 for invalid segments). The decoder reads the valid
    segments only: the padding and the dead make up much of a batch's, and each segment's
    value is its own."""
    frames = segment_frames(
        decoder.step_features(b)[:, : b.max_t], c, decoder.skip, decoder.difference
    )
    seg = segments(b, c)
    logits = decoder(frames[seg.valid])  # [V, K]
    log_q = logits.log_softmax(-1).gather(-1, seg.skills[seg.valid].unsqueeze(-1)).squeeze(-1)
    loss = -log_q.sum() / seg.valid.sum().clamp(min=1)
    prob = torch.zeros(seg.skills.shape, dtype=log_q.dtype, device=log_q.device)
    return loss, prob.masked_scatter(seg.valid, log_q.detach().exp()), seg


def intrinsic_rewards(prob: torch.Tensor, c: int, t: int) -> torch.Tensor:
    """Each segment's q_psi(z | seg) [B, S, n] at its last step, [B, T, n] (0 elsewhere)."""
    b, s, n = prob.shape
    out = prob.new_zeros(b, s, c, n)
    out[:, :, -1] = prob
    return out.flatten(1, 2)[:, :t]


def alpha_at(config: AlgoConfig, env_steps: int) -> float:
    """alpha: 1 until ``hsd_intrinsic_start``, then linear to ``hsd_alpha_min`` over
    ``hsd_alpha_anneal_steps`` env steps, then constant."""
    frac = (env_steps - config.hsd_intrinsic_start) / max(1, config.hsd_alpha_anneal_steps)
    return 1.0 - min(1.0, max(0.0, frac)) * (1.0 - config.hsd_alpha_min)


def low_level_rewards(
    decoder: SkillDecoder, b: Batch, config: AlgoConfig, env_steps: int
) -> tuple[torch.Tensor, dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """r_low [B, T, n] = alpha r + (1 - alpha) q_psi(z | seg), the decoder loss (to train)
    and what to log of the intrinsic reward."""
    c = config.role_interval
    loss, prob, seg = decoder_outputs(decoder, b, c)
    alpha = alpha_at(config, env_steps)
    intrinsic = intrinsic_rewards(prob, c, b.max_t)
    reward = alpha * b.reward.unsqueeze(-1) + (1 - alpha) * intrinsic
    mean_prob = prob.sum() / seg.valid.sum().clamp(min=1)
    logged = {"hsd_intrinsic_mean": mean_prob, "hsd_alpha": torch.tensor(alpha)}
    return reward, {"hsd_decoder_loss": loss}, logged
