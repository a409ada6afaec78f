"""All networks an agent team runs, plus the two mixers; the learner keeps a target copy.

RODE: a role encoder + role selector pick roles every c steps, a policy encoder + the chosen
role's policy pick actions. QMIX, VDN and QPLEX are the same code with one role whose action
space is everything and plain Q-heads (no action representations), and no role selector; they
differ in their mixer, which RODE chooses with ``mixer``. ROMA keeps the GRU and the QMIX mixer
but replaces the Q-head with one whose weights come from a role sampled every step
(rode/roma.py). HSD keeps RODE's high level, with skills that hold every action and a plain
Q-selector, and a skill decoder; its low level learns independently (rode/hsd.py).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import nn

from rode.config import Algo, AlgoConfig, Mixer
from rode.envs.base import EnvSpec
from rode.hsd import SkillDecoder
from rode.mixer import IndependentQ, QMixer, VDNMixer
from rode.qplex import QPLEXMixer
from rode.role_policy import DotRolePolicies, QRolePolicies
from rode.role_selector import DotRoleSelector, QRoleSelector, role_representations
from rode.roma import Roma
from rode.trajectory_encoder import FeedForwardEncoder, TrajectoryEncoder

if TYPE_CHECKING:
    from rode.episode_buffer import Batch


class RodeNetworks(nn.Module):
    # Buffers, not parameters: the learner writes them at each fit (z_a and the role spaces).
    action_repr: torch.Tensor
    role_masks: torch.Tensor

    def __init__(self, spec: EnvSpec, config: AlgoConfig) -> None:
        super().__init__()
        self.n_agents, self.n_actions = spec.n_agents, spec.n_actions
        self.agent_id_input, self.last_action_input = (
            config.agent_id_input,
            config.last_action_input,
        )
        self.input_dim = (
            spec.obs_dim
            + spec.n_actions * config.last_action_input
            + spec.n_agents * config.agent_id_input
        )
        h, d = config.hidden_dim, config.action_repr_dim
        self.n_roles = config.role_heads
        self.uses_roles = config.has_high_level  # a role (HSD: skill) encoder and selector
        self.policy_encoder = TrajectoryEncoder(self.input_dim, h)
        self.roma: Roma | None = None
        if config.algo == Algo.ROMA:
            self.roma = Roma(self.input_dim, spec.obs_dim, h, spec.n_actions, config)
        else:
            policies = DotRolePolicies if config.uses_action_repr else QRolePolicies
            self.role_policies = policies(h, d, spec.n_actions, self.n_roles)

        def mixer(n_choices: int) -> nn.Module:
            """A mixer of ``config.mixing``; QPLEX's psi reads a one-hot over ``n_choices``."""
            if config.mixing == Mixer.VDN:
                return VDNMixer()
            if config.mixing == Mixer.QPLEX:
                return QPLEXMixer(
                    spec.n_agents,
                    spec.state_dim,
                    spec.agent_state_dim,
                    n_choices,
                    config.mixer_embed_dim,
                    config.hypernet_hidden_dim,
                    config.qplex_heads,
                    config.qplex_kernels,
                    config.qplex_stop_gradient,
                    config.qplex_weighted_head,
                    config.qplex_nonlinear,
                )
            return QMixer(
                spec.n_agents,
                spec.state_dim,
                config.mixer_embed_dim,
                config.hypernet_hidden_dim,
                config.hypernet_layers,
            )

        self.skill_decoder: SkillDecoder | None = None
        if config.algo == Algo.HSD:
            self.mixer: nn.Module = IndependentQ()
            self.skill_decoder = SkillDecoder(spec, config)
        else:
            self.mixer = mixer(spec.n_actions)
        if self.uses_roles:
            # HSD's high level reads the current input only, as its official MLP over o_i.
            fc = config.ablation_flags.fc_selector or config.algo == Algo.HSD
            encoder = FeedForwardEncoder if fc else TrajectoryEncoder
            self.role_encoder = encoder(self.input_dim, h)
            selector = DotRoleSelector if config.uses_action_repr else QRoleSelector
            self.role_selector = selector(h, d, self.n_roles)
            # Over roles, sized for the most heads a run can have (the count is known only
            # after the fit): a head without a role is never chosen and adds nothing.
            self.role_mixer = mixer(self.n_roles)
        # Phase 1 of the paper: every role has the full action space.
        self.register_buffer("action_repr", torch.zeros(spec.n_actions, d))
        self.register_buffer(
            "role_masks", torch.ones(self.n_roles, spec.n_actions, dtype=torch.bool)
        )

    @property
    def role_valid(self) -> torch.Tensor:
        """[K] roles that own at least one action (fewer than K after clustering)."""
        return self.role_masks.any(-1)

    def inputs(self, obs: torch.Tensor, last_action: torch.Tensor) -> torch.Tensor:
        """[..., n, obs] and one-hot last actions [..., n, A] to encoder inputs [..., n, in]."""
        parts = [obs]
        if self.last_action_input:
            parts.append(last_action)
        if self.agent_id_input:
            eye = torch.eye(self.n_agents, device=obs.device)
            parts.append(eye.expand(*obs.shape[:-1], self.n_agents))
        return torch.cat(parts, dim=-1)

    def batch_inputs(self, b: Batch) -> torch.Tensor:
        """Encoder inputs [B, T+1, n, in] of every step of a learner batch, each with the
        action taken before it."""
        return self.inputs(b.obs, one_hot_last_actions(b.actions, self.n_actions, b.filled))

    def role_values(self, h_role: torch.Tensor) -> torch.Tensor:
        """Q_beta over roles [..., K]; roles that own no action get -inf."""
        z_rho = role_representations(self.action_repr, self.role_masks)
        q = self.role_selector(h_role, z_rho)
        return q.masked_fill(~self.role_valid, float("-inf"))

    def features(
        self, x: torch.Tensor, h: torch.Tensor, gen: torch.Generator | None = None
    ) -> torch.Tensor:
        """What the Q-heads read for inputs x [B, ..., n, in] and hidden states h: h itself,
        or for ROMA h and the embedding of a role drawn from x (``gen``: the noise's source)."""
        if self.roma is None:
            return h
        return self.roma.features(h, self.roma.roles(x, gen).rho)

    def action_values(self, h: torch.Tensor, roles: torch.Tensor) -> torch.Tensor:
        """Q_i over all actions [..., A] under each agent's role (``features`` for ROMA)."""
        if self.roma is not None:
            return self.roma.utility(h)
        return self.role_policies(h, roles, self.action_repr)

    def allowed_actions(self, avail: torch.Tensor, roles: torch.Tensor) -> torch.Tensor:
        """A_role AND the env mask; the env mask alone where that intersection is empty."""
        allowed = self.role_masks[roles] & avail
        return torch.where(allowed.any(-1, keepdim=True), allowed, avail)

    def allowed_roles(self, avail: torch.Tensor) -> torch.Tensor:
        """[..., K] roles with at least one available action (all valid roles if none has)."""
        ok = (self.role_masks & avail.unsqueeze(-2)).any(-1)
        return torch.where(ok.any(-1, keepdim=True), ok, self.role_valid.expand_as(ok))


def one_hot_last_actions(
    actions: torch.Tensor, n_actions: int, filled: torch.Tensor
) -> torch.Tensor:
    """Actions [B, T, n] to the one-hot previous action of every step 0..T, [B, T+1, n, A];
    zero after the padding's first step (``filled`` [B, T]: the actions that were taken), as
    in the official batches. Only ROMA's batch norms read padded steps.

    A scatter, not ``F.one_hot``, which reads the actions' range back to the host to check
    it: a sync per update on a GPU."""
    b, t, n = actions.shape
    one_hot = torch.zeros(b, t + 1, n, n_actions, device=actions.device)
    one_hot[:, 1:].scatter_(-1, actions.unsqueeze(-1), filled[..., None, None].expand(b, t, n, 1))
    return one_hot
