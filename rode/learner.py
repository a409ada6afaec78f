"""The learner: one update of RODE (or QMIX/VDN) from a batch of whole episodes.

Read top to bottom, the update is the paper's section 2:
  1. forward model (Eq. 1) while the action representations are still being learned;
  2. action TD (Eq. 6): y = r + gamma * Qbar_tot(s', argmax_{a' in A_role' & avail} Q(tau', a'));
     with ``td_lambda`` > 0 the TD(lambda) return of those 1-step targets (``lambda_returns``);
  3. role TD (Eq. 4):  y = sum_{t'<c} r_{t+t'} + gamma * Qbar^beta_tot(s_{t+c}, argmax_rho' Q^beta);
  4. one RMSprop step over everything but the forward model, which has its own.
QPLEX (``--algo qplex``, or RODE's ``mixer: qplex``) is a mixer like the others; it also reads
each agent's best value and the joint choice (``rode.mixer.mix``), and adds its attention
regulariser to the loss (``penalised_mix``). ROMA (``--algo roma``) is QMIX whose Q-heads
read a role sampled every step; its two regularisers (rode/roma.py) join the loss the same way.
HSD (``--algo hsd``) is the role level over skills plus an independent low level: step 2 with
a per-agent reward (``agent_reward``) and no mixer, and its decoder's loss joins the rest.
The losses are the functions below, in that order; ``Learner`` owns what they do not: the
optimisers, the target networks and the role action spaces. Roles are the ones stored in the
batch; the learner never re-selects them. Both trajectory encoders run over whole sequences at
once and every hidden state is one row per step that exists (``rode.packing``), so a batch with
one timed-out episode is not all padded to its length.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from rode import data_parallel
from rode.action_encoder import ActionEncoder
from rode.allocator import keep_freed_memory
from rode.checkpoint import Checkpoint, optimizer_from_blobs, optimizer_to_blobs
from rode.config import (
    Algo,
    Config,
    ConfigError,
    DecoderFeatures,
    Mixer,
    OutlierRule,
    RoleReturn,
    RoleSpaces,
)
from rode.data_parallel import masked_mean
from rode.envs.base import EnvSpec
from rode.episode_buffer import Batch
from rode.hsd import low_level_rewards
from rode.mixer import mix
from rode.networks import RodeNetworks
from rode.packing import PackedUnroll, Packing, Unroll, gather_time
from rode.packing import unroll as unroll_padded
from rode.qplex import Choices, QPLEXMixer, joint_choices
from rode.role_action_spaces import (
    Clusterer,
    ClusteringUnavailable,
    FitRequest,
    LocalClusterer,
    random_role_action_spaces,
)
from rode.roma import RomaSteps, regularisers


class Hidden(NamedTuple):
    """Trajectory-encoder outputs h_tau as packed rows [R, n, H]; ``role`` is None without
    roles. For ROMA ``policy`` is what its Q-heads read (``RodeNetworks.features``) and
    ``roma`` the padded batch its regularisers read."""

    policy: torch.Tensor
    role: torch.Tensor | None
    roma: RomaSteps | None = None


def hidden_states(nets: RodeNetworks, x: torch.Tensor, p: Packing, unroll: Unroll) -> Hidden:
    """Both trajectory encoders of ``nets`` over the whole sequence of inputs x [B, T+1, n, in].

    ROMA unrolls the whole padded batch, as its official code does: its batch norms take each
    step's statistics over every episode of the batch, padding included.
    """
    role = unroll.encode(nets.role_encoder, x, p) if nets.uses_roles else None
    if nets.roma is None:
        return Hidden(unroll.encode(nets.policy_encoder, x, p), role)
    h = unroll_padded(nets.policy_encoder, x)
    roles = nets.roma.roles(x)
    return Hidden(nets.roma.features(h, roles.rho)[p.keep], role, RomaSteps(h, roles))


# -- 1. forward model (Eq. 1) -----------------------------------------------------------------


def forward_model_loss(encoder: ActionEncoder, b: Batch, reward_weight: float) -> torch.Tensor:
    """L_e = ||o' - p_o(z_a, o)||^2 + lambda_e (r - p_r(z_a, o))^2 over the filled steps of
    living agents: a dead agent's next observation says nothing about its action."""
    t = b.max_t
    mask = b.filled.unsqueeze(-1) * b.alive[:, :t].float()
    return encoder.loss(b.obs[:, :t], b.actions, b.obs[:, 1:], b.reward, mask, reward_weight)


# -- 2. action TD (Eq. 6) ---------------------------------------------------------------------


def lambda_returns(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    v_next: torch.Tensor,
    exists: torch.Tensor,
    gamma: float,
    lam: float,
) -> torch.Tensor:
    """TD(lambda) targets [B, T]: G_t = r_t + gamma (1 - d_t) ((1 - lam) V_{t+1} + lam G_{t+1}).

    V_{t+1} is the 1-step bootstrap of Eq. 6, so lam = 0 gives Eq. 6's target and lam = 1 the
    discounted return to the episode's end. ``exists`` [B, T] marks each episode's transitions;
    the last one bootstraps on V alone, which at the time limit is all there is. Fewer
    bootstrapped maxes in a target leave less room for overestimation to feed on itself
    (pymarl2 trains QMIX with lam 0.6, and 0.3 on 6h_vs_8z).

    Unrolled within an episode, G_t = sum_{k >= t} (gamma lam)^(k - t) a_k, where a_k is
    step k's own part; as one matmul it costs 1.3 ms at B = 32, T = 150, against 26 ms for the
    loop over t (one busy core).
    """
    t = reward.shape[1]
    has_next = F.pad(exists[:, 1:], (0, 1)).float()
    own = (reward + gamma * (1 - terminated) * (1 - lam * has_next) * v_next) * exists  # a_k
    step = torch.arange(t, device=reward.device, dtype=reward.dtype)
    weights = ((gamma * lam) ** (step[None, :] - step[:, None]).clamp(min=0)).triu()  # [t, k]
    return own @ weights.T


@torch.no_grad()
def bootstrap_roles(
    nets: RodeNetworks, b: Batch, p: Packing, h_role: torch.Tensor | None, role_interval: int
) -> torch.Tensor:
    """The roles [B, T+1, n] that Eq. 6's target max is taken under: the batch's, but at each
    episode's last step the one the agents would hold there. A truncated episode that ends on a
    role boundary has no stored role for its final observation (the actor stops before
    choosing), so the greedy role selector picks it, as it would have; elsewhere the last step
    keeps the role it was in. Without roles (``h_role`` None) the stored ones."""
    if h_role is None:
        return b.roles
    last = b.lengths[:, None]  # [B, 1]
    q = nets.role_values(p.at(h_role, last))  # [B, 1, n, K]
    allowed = nets.allowed_roles(gather_time(b.avail, last))
    greedy = q.masked_fill(~allowed, float("-inf")).argmax(-1)  # [B, 1, n]
    boundary = (last % role_interval == 0).unsqueeze(-1)
    roles = b.roles.clone()
    roles.scatter_(
        1,
        last.unsqueeze(-1).expand(-1, -1, roles.shape[-1]),
        greedy.where(boundary, gather_time(b.roles, last)),
    )
    return roles


def action_td_loss(
    nets: RodeNetworks,
    target: RodeNetworks,
    b: Batch,
    p: Packing,
    h: Hidden,
    h_target: Hidden,
    config: Config,
    unroll: Unroll,
    agent_reward: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """Eq. 6 with double Q, the mean Q of the taken actions (to log) and QPLEX's attention
    penalty on this mix ({} for other mixers).

    y = r + gamma * Qbar_tot(s', argmax_{a' in A_role' & avail} Q(tau', a')): the online
    networks pick a', the target networks value it, and the max is over the action space of the
    role at t + 1 AND the env mask. With ``td_lambda`` > 0 the target is the TD(lambda) return
    of those 1-step targets. Evaluated on the transitions that exist only (N rows, one per
    filled (episode, t)), so the padding of a batch costs no Q-head or mixer work.

    HSD's low level gives ``agent_reward`` [B, T, n]: y_i = r_i + gamma (1 - d) Qbar_i(tau',
    z_i, a*_i), one TD per living agent (the mixer is ``IndependentQ``), bootstrapped under the
    skill z_i held at t, as its official code does.
    """
    t = b.max_t

    def steps(x: torch.Tensor, shift: int = 0) -> torch.Tensor:
        """Batch tensor x [B, T(+1), ...] at steps t + shift of the transitions, [N, ...]."""
        return x[:, shift : shift + t][p.rows]

    q = unroll.action_values(nets, h.policy.index_select(0, p.now), steps(b.roles))  # [N, n, A]
    q_taken = q.gather(-1, steps(b.actions).unsqueeze(-1)).squeeze(-1)
    with torch.no_grad():
        if agent_reward is None:
            roles_next = steps(bootstrap_roles(nets, b, p, h.role, config.role_interval), 1)
        else:
            roles_next = steps(b.roles)
        allowed = nets.allowed_actions(steps(b.avail, 1), roles_next)
        q_online = unroll.action_values(nets, h.policy.index_select(0, p.now + 1), roles_next)
        best = q_online.masked_fill(~allowed, float("-inf")).argmax(-1, keepdim=True)
        h_next = h_target.policy.index_select(0, p.now + 1)
        q_next_all = unroll.action_values(target, h_next, roles_next)
        q_next = q_next_all.gather(-1, best).squeeze(-1)
        v_next = mix(
            target.mixer,
            q_next,
            steps(b.state, 1),
            lambda: joint_choices(q_next_all, best.squeeze(-1), allowed),
        )
        gamma, lam = config.gamma, config.td_lambda
        if agent_reward is not None:
            y = steps(agent_reward) + gamma * (1 - steps(b.terminated)[:, None]) * v_next
        elif lam == 0:
            y = steps(b.reward) + gamma * (1 - steps(b.terminated)) * v_next
        else:
            v = torch.zeros_like(b.reward).masked_scatter(p.rows, v_next)  # [B, T]
            y = lambda_returns(b.reward, b.terminated, v, b.filled.bool(), gamma, lam)[p.rows]
    # QPLEX's best value is over the set the agent acted in: A_role AND the env mask, the
    # set the target's max is over too.
    filled = steps(b.filled)
    q_tot, penalty = penalised_mix(
        "attention_reg",
        nets.mixer,
        q_taken,
        steps(b.state),
        lambda: joint_choices(
            q, steps(b.actions), nets.allowed_actions(steps(b.avail), steps(b.roles))
        ),
        filled,
        config,
    )
    exists = filled if agent_reward is None else filled[:, None] * steps(b.alive)
    return masked_mean((q_tot - y).pow(2), exists), masked_mean(q_taken.mean(-1), filled), penalty


# -- 3. role TD (Eq. 4) -----------------------------------------------------------------------


def block_sums(x: torch.Tensor, c: int, weights: torch.Tensor | None = None) -> torch.Tensor:
    """[B, T] -> [B, ceil(T/c)] sums over blocks of c steps (zero-padded at the end)."""
    t = x.shape[1]
    blocks = F.pad(x, (0, -t % c)).unflatten(1, (-1, c))
    return (blocks * weights if weights is not None else blocks).sum(-1)


def role_td_loss(
    nets: RodeNetworks,
    target: RodeNetworks,
    b: Batch,
    p: Packing,
    h_role: torch.Tensor,
    h_role_target: torch.Tensor,
    config: Config,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Eq. 4 on blocks of c steps, starting at t = 0, c, 2c, ...; double Q over roles. With
    QPLEX's attention penalty on this mix ({} for other mixers).

    y = sum_{t'<c} r_{t+t'} + gamma * Qbar^beta_tot(s_{t+c}, argmax_rho' Q^beta(tau_{t+c}, rho')),
    or with ``role_return`` smdp the discounted sum and gamma^c. A dead agent's role is no
    choice at all (it can only no-op), so its Q^beta enters neither mixer: it is 0 in
    Q^beta_tot and in the target.
    """
    c, t = config.role_interval, b.max_t
    starts = torch.arange(0, t, c, device=b.reward.device)
    start_idx = starts.expand(len(b.lengths), -1)
    next_idx = torch.minimum(start_idx + c, b.lengths[:, None])  # [B, blocks]
    valid = (start_idx < b.lengths[:, None]).float()

    q_start = nets.role_values(p.at(h_role, start_idx))  # [B, blocks, n, K]
    roles = b.roles[:, starts]
    # Episodes from before a (re)fit may hold roles that no longer exist: leave them out.
    stale = ~nets.role_valid[roles]
    valid = valid * (~stale.any(-1)).float()
    dead = ~b.alive[:, starts]
    q_taken = q_start.gather(-1, roles.unsqueeze(-1)).squeeze(-1).masked_fill(stale | dead, 0.0)
    with torch.no_grad():
        allowed = nets.allowed_roles(gather_time(b.avail, next_idx))
        q_online = nets.role_values(p.at(h_role, next_idx))
        best = q_online.masked_fill(~allowed, float("-inf")).argmax(-1, keepdim=True)
        q_next_all = target.role_values(p.at(h_role_target, next_idx))
        dead_next = ~gather_time(b.alive, next_idx)
        q_next = q_next_all.gather(-1, best).squeeze(-1).masked_fill(dead_next, 0.0)
        v_next = mix(
            target.role_mixer,
            q_next,
            gather_time(b.state, next_idx),
            lambda: joint_choices(q_next_all, best.squeeze(-1), allowed, drop=dead_next),
        )
        reward = b.reward * b.filled
        discount: torch.Tensor | float
        if config.role_return == RoleReturn.SMDP:
            powers = torch.arange(c, dtype=torch.float32, device=reward.device)
            ret = block_sums(reward, c, config.gamma**powers)
            discount = config.gamma ** (next_idx - start_idx).float()
        else:
            ret, discount = block_sums(reward, c), config.gamma
        ended = block_sums(b.terminated, c).clamp(max=1)
        y = ret + discount * (1 - ended) * v_next
    # QPLEX: the best role among those the agent chose from; heads without a role are never
    # chosen, so a mixer sized for the most roles gives the values of one sized for these.
    q_tot, penalty = penalised_mix(
        "role_attention_reg",
        nets.role_mixer,
        q_taken,
        b.state[:, starts],
        lambda: joint_choices(
            q_start, roles, nets.allowed_roles(b.avail[:, starts]), drop=stale | dead
        ),
        valid,
        config,
    )
    return masked_mean((q_tot - y).pow(2), valid), penalty


# -- QPLEX's attention regulariser (baselines.md 1.3) -----------------------------------------


def penalised_mix(
    key: str,
    mixer: torch.nn.Module,
    q: torch.Tensor,
    state: torch.Tensor,
    choices: Callable[[], Choices],
    exists: torch.Tensor,
    config: Config,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The online networks' Q_tot (``rode.mixer.mix``) and, for a QPLEX mixer, {key:
    qplex_attention_reg * sum_h mean_i (query_h(s) . key_h(u_i))^2} over the steps that exist
    ({} for the others). The official code keeps the raw attention logits small, so the softmax
    over agents does not saturate, and takes them from the mix itself, as here."""
    if not isinstance(mixer, QPLEXMixer):
        return mix(mixer, q, state, choices), {}
    q_tot, logits = mixer.mix(q, state, choices())  # logits [..., heads, n]
    penalty = config.qplex_attention_reg * masked_mean(logits.pow(2).mean(-1).sum(-1), exists)
    return q_tot, {key: penalty}


def check_env_supports(config: Config, spec: EnvSpec) -> None:
    """A ConfigError, before any training, for choices this env cannot serve."""
    if config.uses_roles and config.outlier_rule == OutlierRule.AUTHORS and not spec.action_kinds:
        raise ConfigError(
            f"outlier_rule='authors': {spec.name} does not say which actions are no-op, stop,"
            " move or target; use outlier_rule=paper or grow_k"
        )
    if config.mixing == Mixer.QPLEX and not spec.agent_state_dim:
        raise ConfigError(
            f"qplex: {spec.name} does not say which part of its state is each agent's"
            " (EnvSpec.agent_state_dim), which QPLEX's attention reads; use qmix or vdn"
        )
    if (
        config.algo == Algo.HSD
        and config.hsd_decoder_features == DecoderFeatures.STATE_BLOCK
        and not spec.agent_state_dim
    ):
        raise ConfigError(
            f"hsd_decoder_features=state_block: {spec.name} does not say which part of its"
            " state is each agent's (EnvSpec.agent_state_dim); use hsd_decoder_features=obs"
        )


def rmsprop(params: Iterable[torch.nn.Parameter], lr: float, config: Config) -> torch.optim.RMSprop:
    """The authors' optimiser. foreach: one batched step over all tensors (bitwise the same as
    a loop over them; 1.45 -> 1.06 ms on 30 tensors, one thread), which torch picks by itself
    on cuda only."""
    return torch.optim.RMSprop(
        params, lr=lr, alpha=config.rms_alpha, eps=config.rms_eps, foreach=True
    )


class Learner:
    """Runs the losses above as one update, and owns what they do not: the optimisers, the
    target networks (synced every ``target_update_interval`` updates and at every role fit) and
    the role action spaces.

    ``unroll`` is how the networks run over a batch (``rode.packing``): the default skips the
    padding; the benchmarks hand in the authors' ways of running the same update.
    """

    def __init__(
        self,
        spec: EnvSpec,
        config: Config,
        clusterer: Clusterer | None = None,
        device: str = "cpu",
        unroll: Unroll | None = None,
    ) -> None:
        self.spec, self.config, self.device = spec, config, torch.device(device)
        check_env_supports(config, spec)
        keep_freed_memory()  # each update's activations reuse the last one's memory
        self.clusterer = clusterer or LocalClusterer()
        self.unroll = unroll or PackedUnroll()
        self.networks = RodeNetworks(spec, config).to(self.device)
        self.target = copy.deepcopy(self.networks).requires_grad_(False)
        for module in self.target.modules():  # cuDNN wants each GRU's weights in one chunk,
            if isinstance(module, torch.nn.RNNBase):  # which a deep copy does not keep
                module.flatten_parameters()
        self.optimizer = rmsprop(self.networks.parameters(), config.lr, config)
        # ROMA draws its roles from the global generator in both unrolls: in turn, so that
        # a seed gives one run.
        second = config.learner_unroll_threads > 1 and config.algo != Algo.ROMA
        self._second = ThreadPoolExecutor(1, "learner-2") if second else None
        self.action_encoder: ActionEncoder | None = None
        self.encoder_optimizer: torch.optim.Optimizer | None = None
        if config.uses_roles:
            self.action_encoder = ActionEncoder(
                spec.n_agents, spec.n_actions, spec.obs_dim, config.action_repr_dim
            ).to(self.device)
            self.encoder_optimizer = rmsprop(
                self.action_encoder.parameters(), config.forward_model_lr, config
            )
            self._publish_action_repr(self.action_encoder)
        self.updates = 0
        self.role_space_version = 0
        self.role_action_spaces: list[list[int]] = []
        self.clustering_failures = 0
        self.next_fit_step = config.clustering_start_steps

    # -- action representations and role action spaces ---------------------------------------

    @property
    def trains_action_encoder(self) -> bool:
        """Phase 1 only (paper), or throughout when periodic refits are on."""
        return self.action_encoder is not None and (
            self.role_space_version == 0 or self.config.refit_interval > 0
        )

    @torch.no_grad()
    def _publish_action_repr(self, encoder: ActionEncoder) -> None:
        z = encoder.representations()
        self.networks.action_repr.copy_(z)
        self.target.action_repr.copy_(z)

    def set_role_action_spaces(self, spaces: list[list[int]]) -> None:
        """Role j may take the actions ``spaces[j]`` (none: head j has no role), in both the
        online and the target networks."""
        masks = torch.zeros_like(self.networks.role_masks)
        for j, actions in enumerate(spaces):
            masks[j, actions] = True
        self.networks.role_masks.copy_(masks)
        self.target.role_masks.copy_(masks)
        self.role_action_spaces = [list(s) for s in spaces]

    # A role fit is three steps so that the distributed learner can run the slow middle one
    # (k-means, over gRPC with the clustering service) outside its network lock while updates
    # go on; ``maybe_fit_roles`` runs them in a row.

    def role_fit_request(self, env_steps: int) -> FitRequest | None:
        """The clustering job due at ``env_steps`` (t_e, then every refit interval), or None.

        It holds a copy of {z_a}, so the networks may keep training during the fit. Until
        ``apply_role_fit`` runs, the same fit stays due.
        """
        cfg = self.config
        if not cfg.uses_roles or env_steps < self.next_fit_step:
            return None
        if self.role_space_version > 0 and cfg.refit_interval <= 0:
            return None
        z = self.networks.action_repr.detach().cpu().numpy().copy()
        previous = [list(s) for s in self.role_action_spaces] or None
        return FitRequest(
            z, cfg.n_roles, cfg.seed, previous, cfg.outlier_rule, self.spec.action_kinds
        )

    def fit_roles(self, request: FitRequest) -> list[list[int]] | None:
        """The role action spaces for ``request``, None if the clusterer is unavailable.

        The slow, possibly remote part; it reads nothing the updates change, so it may run on
        another thread. The full-space ablations give every role every action and ask no
        clusterer.
        """
        if self.config.ablation_flags.role_spaces == RoleSpaces.FULL:
            return [list(range(self.spec.n_actions))] * self.networks.n_roles
        try:
            return self.clusterer.fit(request).roles
        except ClusteringUnavailable:
            return None

    def apply_role_fit(self, spaces: list[list[int]] | None, env_steps: int) -> bool:
        """Switch to the fitted role action spaces; False (retried later) if there were none.

        Bumps ``role_space_version`` and syncs the target networks, so no target reads the old
        spaces. The ``random_spaces`` ablation keeps the fitted sizes but draws the actions.
        """
        cfg = self.config
        retry = cfg.refit_interval or cfg.log_interval
        if spaces is None:
            self.clustering_failures += 1
            self.next_fit_step = env_steps + retry
            return False
        if cfg.ablation_flags.role_spaces == RoleSpaces.RANDOM:
            sizes = [len(s) for s in spaces if s]
            spaces = random_role_action_spaces(sizes, self.spec.n_actions, cfg.seed)
        self.set_role_action_spaces(spaces)
        self.role_space_version += 1
        self.next_fit_step = env_steps + retry if cfg.refit_interval > 0 else np.iinfo(np.int64).max
        self.target.load_state_dict(self.networks.state_dict())
        return True

    def maybe_fit_roles(self, env_steps: int) -> bool:
        """Cluster {z_a} into role action spaces at t_e (and every refit interval after), in
        this process; True if the spaces changed."""
        request = self.role_fit_request(env_steps)
        return request is not None and self.apply_role_fit(self.fit_roles(request), env_steps)

    # -- the update --------------------------------------------------------------------------

    def train_forward_model(self, b: Batch) -> torch.Tensor:
        """Step 1: one step of the forward model on its own optimiser; the new {z_a} go to the
        role policies and the role selector at once. Returns the loss, still on the device."""
        encoder, optimizer = self.action_encoder, self.encoder_optimizer
        assert encoder is not None and optimizer is not None, "only RODE has a forward model"
        loss = forward_model_loss(encoder, b, self.config.forward_model_reward_weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        data_parallel.all_reduce_gradients(encoder.parameters())
        torch.nn.utils.clip_grad_norm_(encoder.parameters(), self.config.grad_clip)
        optimizer.step()
        self._publish_action_repr(encoder)
        return loss.detach()

    def td_losses(self, b: Batch, env_steps: int) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The loss of steps 2-3 (action TD, plus role TD with roles) and the figures to log."""
        action, role, logged = self.td_loss_parts(b, env_steps)
        return (action if role is None else action + role), logged

    def td_loss_parts(
        self, b: Batch, env_steps: int
    ) -> tuple[torch.Tensor, torch.Tensor | None, dict[str, torch.Tensor]]:
        """Steps 2-3 as the action level's loss and the role level's (None without roles),
        which no parameter shares: the action TD's reads the roles' hidden states without a
        gradient. Then the figures to log. HSD's alpha and ROMA's w_D follow ``env_steps``."""
        nets, target, cfg = self.networks, self.target, self.config
        x = nets.batch_inputs(b)
        p = self.unroll.packing(b)

        def target_hidden() -> Hidden:
            with torch.no_grad():  # grad mode is per thread
                return hidden_states(target, x, p, self.unroll)

        # The target unroll on the second thread (``learner_unroll_threads``) while this one
        # unrolls the online encoders.
        pending = self._second.submit(target_hidden) if self._second else None
        h = hidden_states(nets, x, p, self.unroll)
        h_target = pending.result() if pending else target_hidden()
        agent_reward: torch.Tensor | None = None
        hsd_losses: dict[str, torch.Tensor] = {}
        hsd_logged: dict[str, torch.Tensor] = {}
        if nets.skill_decoder is not None:
            agent_reward, hsd_losses, hsd_logged = low_level_rewards(
                nets.skill_decoder, b, cfg, env_steps
            )
        td_loss, q_taken, penalties = action_td_loss(
            nets, target, b, p, h, h_target, cfg, self.unroll, agent_reward
        )
        penalties |= hsd_losses
        if nets.roma is not None and h.roma is not None:
            penalties |= regularisers(nets.roma, x, h.roma, cfg, env_steps)
        logged = {"td_loss": td_loss, "q_taken_mean": q_taken, **penalties, **hsd_logged}
        loss = td_loss + sum(penalties.values()) if penalties else td_loss
        if h.role is None or h_target.role is None:  # QMIX/VDN/QPLEX: no roles, no role TD
            return loss, None, logged
        role_loss, role_penalties = role_td_loss(nets, target, b, p, h.role, h_target.role, cfg)
        logged |= {"role_td_loss": role_loss, **role_penalties}
        return (
            loss,
            role_loss + sum(role_penalties.values()) if role_penalties else role_loss,
            logged,
        )

    def update(self, b: Batch, env_steps: int) -> dict[str, float]:
        """One learner step on ``b``, sampled when ``env_steps`` env steps had been taken (the
        clock of HSD's and ROMA's schedules); returns the losses for logging.

        With data-parallel ranks (``rode.data_parallel``) ``b`` is this rank's share of the
        batch: the gradients are summed before the clip, and the logged figures are summed
        over the ranks too, so every rank returns the whole batch's. They reach the host in
        one copy: a read per figure would wait for the device once per figure.
        """
        b = b.to(self.device)
        logged: dict[str, torch.Tensor] = {}
        if self.trains_action_encoder:
            logged["encoder_loss"] = self.train_forward_model(b)
        action_loss, role_loss, td_logged = self.td_loss_parts(b, env_steps)
        logged |= td_logged
        self.optimizer.zero_grad(set_to_none=True)
        if role_loss is None:
            action_loss.backward()
        elif self._second is not None:
            # The two levels' backward passes share no parameter, so each gradient is the
            # one backward of their sum would give, bitwise; the role level's on the second
            # thread (the autograd engine runs a CPU graph on the thread that calls it).
            pending = self._second.submit(role_loss.backward)
            action_loss.backward()
            pending.result()
        else:
            (action_loss + role_loss).backward()
        data_parallel.all_reduce_gradients(self.networks.parameters())
        grad_norm = torch.nn.utils.clip_grad_norm_(
            self.networks.parameters(), self.config.grad_clip
        )
        self.optimizer.step()
        summed = data_parallel.total(torch.stack([v.detach() for v in logged.values()]))
        figures = torch.cat([summed, grad_norm.detach().reshape(1)]).tolist()
        metrics = dict(zip([*logged, "grad_norm"], figures, strict=True))
        self.updates += 1
        if self.updates % self.config.target_update_interval == 0:
            self.target.load_state_dict(self.networks.state_dict())
        return metrics

    # -- checkpoints -------------------------------------------------------------------------

    def checkpoint(self) -> Checkpoint:
        """Everything needed to continue exactly (the env-side state is the trainer's), on the
        CPU whatever device the learner uses."""
        opt_tensors, opt_doc = optimizer_to_blobs(self.optimizer.state_dict())
        ckpt = Checkpoint(
            metadata={},
            tensors={
                "networks": self.networks.state_dict(),
                "target_networks": self.target.state_dict(),
                "optimizer": opt_tensors,
            },
            documents={
                "optimizer": opt_doc,
                "role_action_spaces": {
                    "version": self.role_space_version,
                    "spaces": self.role_action_spaces,
                },
                "learner": {
                    "updates": self.updates,
                    "clustering_failures": self.clustering_failures,
                    "next_fit_step": int(self.next_fit_step),
                },
            },
        )
        if self.action_encoder is not None and self.encoder_optimizer is not None:
            enc_tensors, enc_doc = optimizer_to_blobs(self.encoder_optimizer.state_dict())
            ckpt.tensors["action_encoder"] = self.action_encoder.state_dict()
            ckpt.tensors["encoder_optimizer"] = enc_tensors
            ckpt.documents["encoder_optimizer"] = enc_doc
        ckpt.tensors = {
            blob: {k: v.detach().cpu().clone() for k, v in tensors.items()}
            for blob, tensors in ckpt.tensors.items()
        }
        return ckpt

    def restore(self, ckpt: Checkpoint) -> None:
        self.networks.load_state_dict(ckpt.tensors["networks"])
        self.target.load_state_dict(ckpt.tensors["target_networks"])
        self.optimizer.load_state_dict(
            optimizer_from_blobs(ckpt.tensors["optimizer"], ckpt.documents["optimizer"])
        )
        if self.action_encoder is not None and self.encoder_optimizer is not None:
            self.action_encoder.load_state_dict(ckpt.tensors["action_encoder"])
            self.encoder_optimizer.load_state_dict(
                optimizer_from_blobs(
                    ckpt.tensors["encoder_optimizer"], ckpt.documents["encoder_optimizer"]
                )
            )
        spaces: dict[str, Any] = ckpt.documents["role_action_spaces"]
        self.role_space_version = spaces["version"]
        self.role_action_spaces = spaces["spaces"]
        state = ckpt.documents["learner"]
        self.updates = state["updates"]
        self.clustering_failures = state["clustering_failures"]
        self.next_fit_step = state["next_fit_step"]
