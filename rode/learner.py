"""The learner: one update of RODE (or QMIX/VDN) from a batch of whole episodes.

Read top to bottom, the update is the paper's section 2:
  1. forward model (Eq. 1) while the action representations are still being learned;
  2. action TD (Eq. 6): y = r + gamma * Qbar_tot(s', argmax_{a' in A_role' & avail} Q(tau', a'));
     with ``td_lambda`` > 0 the TD(lambda) return of those 1-step targets (``lambda_returns``);
  3. role TD (Eq. 4):  y = sum_{t'<c} r_{t+t'} + gamma * Qbar^beta_tot(s_{t+c}, argmax_rho' Q^beta);
  4. one RMSprop step over everything but the forward model, which has its own.
Roles are the ones stored in the batch; the learner never re-selects them. Both trajectory
encoders are unrolled over whole sequences at once, in groups of episodes of similar length
(``length_groups``), and every hidden state is kept as one row per step that exists
(``Packing``), so a batch with one timed-out episode is not all padded to its length.
"""

from __future__ import annotations

import copy
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from rode.action_encoder import ActionEncoder
from rode.checkpoint import Checkpoint, optimizer_from_blobs, optimizer_to_blobs
from rode.config import Config, ConfigError, OutlierRule
from rode.envs.base import EnvSpec
from rode.episode_buffer import Batch
from rode.networks import RodeNetworks, one_hot_last_actions
from rode.role_action_spaces import (
    Clusterer,
    ClusteringUnavailable,
    FitRequest,
    LocalClusterer,
    random_role_action_spaces,
)

FULL_SPACE_ABLATIONS = ("full_spaces", "full_no_repr")


class Hidden(NamedTuple):
    """Trajectory-encoder outputs as packed rows [R, n, H] (``Packing``); ``role`` is None
    without roles."""

    policy: torch.Tensor
    role: torch.Tensor | None


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp(min=1)


Group = tuple[torch.Tensor, int]  # episode indices into the batch, and the steps they need
# More groups pad less but unroll in smaller pieces. In a GRU-only test on corridor-like
# lengths, 2, 3 and 4 groups took 0.47, 0.45 and 0.43 of one group's time; with 4 a whole
# update is 2.4x faster than with one (benchmarks/README.md).
LENGTH_GROUPS = 4


def length_groups(steps: torch.Tensor, max_groups: int) -> list[Group]:
    """At most ``max_groups`` groups of episodes, each padded only to its own longest.

    The cut of the length-sorted batch that leaves the fewest padded steps (a small dynamic
    program over the distinct lengths). Uniform sampling on corridor gives batches where a few
    episodes run to the 400-step limit and most end near 35: padded to the longest, 78% of the
    unrolled steps would be padding.
    """
    values, counts = torch.unique(steps, return_counts=True)  # sorted
    u, before = values.tolist(), [0, *np.cumsum(counts.tolist()).tolist()]
    m, k = len(u), min(max_groups, len(u))
    # cost[g][j]: fewest padded steps for the j shortest lengths in g groups; cut: the last start
    cost = [[0.0] + [float("inf")] * m] + [[float("inf")] * (m + 1) for _ in range(k)]
    cut = [[0] * (m + 1) for _ in range(k + 1)]
    for g in range(1, k + 1):
        for j in range(g, m + 1):
            for i in range(g - 1, j):
                total = cost[g - 1][i] + (before[j] - before[i]) * u[j - 1]
                if total < cost[g][j]:
                    cost[g][j], cut[g][j] = total, i
    groups, j = [], m
    for g in range(k, 0, -1):
        i = cut[g][j]
        members = (steps > (u[i - 1] if i else 0)) & (steps <= u[j - 1])
        groups.append((members.nonzero().squeeze(1), u[j - 1]))
        j = i
    return groups


def unroll(encoder: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Encoder outputs for inputs [B, T, n, in] as [B, T, n, H], agents folded into the batch."""
    b, t, n, _ = x.shape
    out = encoder.unroll(x.transpose(1, 2).reshape(b * n, t, -1))
    return out.view(b, n, t, -1).transpose(1, 2)


class Packing(NamedTuple):
    """Where a batch's steps sit as rows: every hidden state the learner keeps is [R, n, H].

    Episode e's obs steps s = 0 .. steps[e] - 1 are rows offsets[e] + s, in episode order
    (steps = length + 1, or the batch's T + 1 with ``skip_padding`` off), so no tensor is padded
    to the longest episode. ``rows`` [B, T] marks the transitions (t, t + 1) that exist, in the
    order that ``x[:, :T][rows]`` takes them from a batch tensor; ``now`` holds their rows at t,
    and the rows at t + 1 are ``now + 1``.
    """

    groups: list[Group]  # the unroll's length groups
    keep: torch.Tensor  # [B, T+1] the (episode, s) that have a row
    order: torch.Tensor  # [R] puts the groups' rows in episode order
    offsets: torch.Tensor  # [B] each episode's first row
    last: torch.Tensor  # [B] each episode's last step
    now: torch.Tensor  # [N] the rows at t of the transitions that exist

    @property
    def rows(self) -> torch.Tensor:
        """[B, T] the transitions (t, t + 1) that exist: those whose t + 1 has a row."""
        return self.keep[:, 1:]

    def at(self, h: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """Rows [R, ...] at per-episode steps s [B, K] (at most each one's last) -> [B, K, ...]."""
        index = self.offsets[:, None] + torch.minimum(s, self.last[:, None])
        return h.index_select(0, index.flatten()).unflatten(0, index.shape)


def pack(steps: torch.Tensor, t: int, max_groups: int) -> Packing:
    """The packing of episodes with ``steps`` obs steps each, padded to ``t`` in the batch."""
    groups = length_groups(steps, max_groups)
    keep = torch.arange(t, device=steps.device) < steps[:, None]
    offsets = steps.cumsum(0) - steps
    row = offsets[:, None] + torch.arange(t, device=steps.device)  # the row each step would get
    order = torch.cat([row[idx, :s][keep[idx, :s]] for idx, s in groups]).argsort()
    return Packing(groups, keep, order, offsets, steps - 1, row[:, :-1][keep[:, 1:]])


def unroll_packed(encoder: torch.nn.Module, x: torch.Tensor, p: Packing) -> torch.Tensor:
    """Encoder outputs for inputs [B, T, n, in] as rows [R, n, H].

    Each length group is unrolled only as far as its longest episode. The encoders are causal,
    so the rows kept are exactly what one unroll of the whole batch gives.
    """
    parts = [unroll(encoder, x[idx, :s])[p.keep[idx, :s]] for idx, s in p.groups]
    return torch.cat(parts).index_select(0, p.order)


def gather_time(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x [B, T, ...] at per-episode time indices [B, K] -> [B, K, ...]."""
    shape = (*index.shape, *x.shape[2:])
    return x.gather(1, index.view(*index.shape, *([1] * (x.dim() - 2))).expand(shape))


def block_sums(x: torch.Tensor, c: int, weights: torch.Tensor | None = None) -> torch.Tensor:
    """[B, T] -> [B, ceil(T/c)] sums over blocks of c steps (zero-padded at the end)."""
    t = x.shape[1]
    blocks = F.pad(x, (0, -t % c)).unflatten(1, (-1, c))
    return (blocks * weights if weights is not None else blocks).sum(-1)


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


def check_env_supports(config: Config, spec: EnvSpec) -> None:
    """A ConfigError, before any training, for choices this env cannot serve."""
    if config.uses_roles and config.outlier_rule == OutlierRule.AUTHORS and not spec.action_kinds:
        raise ConfigError(
            f"outlier_rule='authors': {spec.name} does not say which actions are no-op, stop,"
            " move or target; use outlier_rule=paper or grow_k"
        )


class Learner:
    # False runs the update the authors' way, over the whole batch padded to its longest episode
    # (the benchmarks' baseline). The losses are the same either way.
    skip_padding = True

    def __init__(
        self,
        spec: EnvSpec,
        config: Config,
        clusterer: Clusterer | None = None,
        device: str = "cpu",
    ) -> None:
        self.spec, self.config, self.device = spec, config, torch.device(device)
        check_env_supports(config, spec)
        self.clusterer = clusterer or LocalClusterer()
        self.networks = RodeNetworks(spec, config).to(self.device)
        self.target = copy.deepcopy(self.networks).requires_grad_(False)
        self.optimizer = torch.optim.RMSprop(
            self.networks.parameters(), lr=config.lr, alpha=config.rms_alpha, eps=config.rms_eps
        )
        self.action_encoder: ActionEncoder | None = None
        self.encoder_optimizer: torch.optim.Optimizer | None = None
        if config.uses_roles:
            self.action_encoder = ActionEncoder(
                spec.n_agents, spec.n_actions, spec.obs_dim, config.action_repr_dim
            ).to(self.device)
            self.encoder_optimizer = torch.optim.RMSprop(
                self.action_encoder.parameters(),
                lr=config.forward_model_lr,
                alpha=config.rms_alpha,
                eps=config.rms_eps,
            )
            self._publish_action_repr()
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
    def _publish_action_repr(self) -> None:
        z = self.action_encoder.representations()
        self.networks.action_repr.copy_(z)
        self.target.action_repr.copy_(z)

    def _set_role_masks(self, spaces: list[list[int]]) -> None:
        masks = torch.zeros_like(self.networks.role_masks)
        for j, actions in enumerate(spaces):
            masks[j, actions] = True
        self.networks.role_masks.copy_(masks)
        self.target.role_masks.copy_(masks)
        self.role_action_spaces = [list(s) for s in spaces]

    def maybe_fit_roles(self, env_steps: int) -> bool:
        """Cluster {z_a} into role action spaces at t_e (and every refit interval after)."""
        cfg = self.config
        if not cfg.uses_roles or env_steps < self.next_fit_step:
            return False
        if self.role_space_version > 0 and cfg.refit_interval <= 0:
            return False
        retry = cfg.refit_interval or cfg.log_interval
        if cfg.ablation in FULL_SPACE_ABLATIONS:
            spaces = [list(range(self.spec.n_actions))] * self.networks.n_roles
        else:
            z = self.networks.action_repr.cpu().numpy()
            previous = self.role_action_spaces or None
            request = FitRequest(
                z, cfg.n_roles, cfg.seed, previous, cfg.outlier_rule, self.spec.action_kinds
            )
            try:
                fit = self.clusterer.fit(request)
            except ClusteringUnavailable:
                self.clustering_failures += 1
                self.next_fit_step = env_steps + retry
                return False
            spaces = fit.roles
            if cfg.ablation == "random_spaces":
                sizes = [len(s) for s in spaces if s]
                spaces = random_role_action_spaces(sizes, self.spec.n_actions, cfg.seed)
        self._set_role_masks(spaces)
        self.role_space_version += 1
        self.next_fit_step = env_steps + retry if cfg.refit_interval > 0 else np.iinfo(np.int64).max
        self.target.load_state_dict(self.networks.state_dict())
        return True

    def _train_forward_model(self, b: Batch) -> float:
        t = b.max_t
        mask = b.filled.unsqueeze(-1) * b.alive[:, :t].float()
        loss = self.action_encoder.loss(
            b.obs[:, :t],
            b.actions,
            b.obs[:, 1:],
            b.reward,
            mask,
            self.config.forward_model_reward_weight,
        )
        self.encoder_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.action_encoder.parameters(), self.config.grad_clip)
        self.encoder_optimizer.step()
        self._publish_action_repr()
        return loss.item()

    # -- TD losses -----------------------------------------------------------------------------

    def packing(self, b: Batch) -> Packing:
        """Rows for the steps that exist, or for every step of the padded batch (the authors')."""
        t = b.obs.shape[1]
        if self.skip_padding:
            return pack(b.lengths + 1, t, LENGTH_GROUPS)  # obs steps: length + 1
        return pack(torch.full_like(b.lengths, t), t, 1)

    def _encode(self, encoder: torch.nn.Module, x: torch.Tensor, p: Packing) -> torch.Tensor:
        """Hidden states for the whole sequence; a hook so benchmarks can swap in a loop."""
        return unroll_packed(encoder, x, p)

    def _unroll_all(self, nets: RodeNetworks, x: torch.Tensor, p: Packing) -> Hidden:
        """Both trajectory encoders of ``nets`` over the whole sequence."""
        role = self._encode(nets.role_encoder, x, p) if self.config.uses_roles else None
        return Hidden(self._encode(nets.policy_encoder, x, p), role)

    @torch.no_grad()
    def _target_hidden(self, x: torch.Tensor, p: Packing) -> Hidden:
        return self._unroll_all(self.target, x, p)

    def _action_td(
        self, b: Batch, p: Packing, h: Hidden, h_tgt: Hidden
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Eq. 6 with double Q; the target max is over A_{role at t+1} AND the env mask.
        With ``td_lambda`` > 0 the target is the TD(lambda) return of those 1-step targets.

        Evaluated on the transitions that exist only (N rows, one per filled (episode, t)), so
        the padding of a batch costs no Q-head or mixer work (unless ``skip_padding`` is off).
        """
        net, tgt, t = self.networks, self.target, b.max_t

        def steps(x: torch.Tensor, shift: int = 0) -> torch.Tensor:
            """Batch tensor x [B, T(+1), ...] at steps t + shift of the transitions, [N, ...]."""
            return x[:, shift : shift + t][p.rows]

        q = net.action_values(h.policy.index_select(0, p.now), steps(b.roles))  # [N, n, A]
        q_taken = q.gather(-1, steps(b.actions).unsqueeze(-1)).squeeze(-1)
        with torch.no_grad():
            roles_next = steps(self._bootstrap_roles(b, p, h), 1)
            allowed = net.allowed_actions(steps(b.avail, 1), roles_next)
            q_online = net.action_values(h.policy.index_select(0, p.now + 1), roles_next)
            best = q_online.masked_fill(~allowed, float("-inf")).argmax(-1, keepdim=True)
            q_next = tgt.action_values(h_tgt.policy.index_select(0, p.now + 1), roles_next)
            q_next = q_next.gather(-1, best).squeeze(-1)
            v_next = tgt.mixer(q_next, steps(b.state, 1))
            gamma, lam = self.config.gamma, self.config.td_lambda
            if lam == 0:
                y = steps(b.reward) + gamma * (1 - steps(b.terminated)) * v_next
            else:
                v = torch.zeros_like(b.reward).masked_scatter(p.rows, v_next)  # [B, T]
                y = lambda_returns(b.reward, b.terminated, v, b.filled.bool(), gamma, lam)[p.rows]
        q_tot = net.mixer(q_taken, steps(b.state))
        filled = steps(b.filled)
        return masked_mean((q_tot - y).pow(2), filled), masked_mean(q_taken.mean(-1), filled)

    @torch.no_grad()
    def _bootstrap_roles(self, b: Batch, p: Packing, h: Hidden) -> torch.Tensor:
        """The batch's roles [B, T+1, n], at each episode's last step the one the agents would
        hold there: a truncated episode that ends on a role boundary has no stored role for its
        final observation (the actor stops before choosing), so the greedy role selector picks
        it, as it would have; elsewhere the last step keeps the role it was in."""
        if not self.config.uses_roles:
            return b.roles
        last = b.lengths[:, None]  # [B, 1]
        q = self.networks.role_values(p.at(h.role, last))  # [B, 1, n, K]
        allowed = self.networks.allowed_roles(gather_time(b.avail, last))
        greedy = q.masked_fill(~allowed, float("-inf")).argmax(-1)  # [B, 1, n]
        boundary = (last % self.config.role_interval == 0).unsqueeze(-1)
        roles = b.roles.clone()
        roles.scatter_(
            1,
            last.unsqueeze(-1).expand(-1, -1, roles.shape[-1]),
            greedy.where(boundary, gather_time(b.roles, last)),
        )
        return roles

    def _role_td(self, b: Batch, p: Packing, h: Hidden, h_tgt: Hidden) -> torch.Tensor:
        """Eq. 4 on blocks of c steps, starting at t = 0, c, 2c, ...; double Q over roles.

        A dead agent's role is no choice at all (it can only no-op), so its Q^beta enters
        neither mixer: it is 0 in Q^beta_tot and in the target.
        """
        net, tgt, cfg = self.networks, self.target, self.config
        c, t = cfg.role_interval, b.max_t
        starts = torch.arange(0, t, c, device=b.reward.device)
        start_idx = starts.expand(len(b.lengths), -1)
        next_idx = torch.minimum(start_idx + c, b.lengths[:, None])  # [B, blocks]
        valid = (start_idx < b.lengths[:, None]).float()

        q_start = net.role_values(p.at(h.role, start_idx))  # [B, blocks, n, K]
        roles = b.roles[:, starts]
        # Episodes from before a (re)fit may hold roles that no longer exist: leave them out.
        stale = ~net.role_valid[roles]
        valid = valid * (~stale.any(-1)).float()
        dead = ~b.alive[:, starts]
        q_taken = q_start.gather(-1, roles.unsqueeze(-1)).squeeze(-1).masked_fill(stale | dead, 0.0)
        with torch.no_grad():
            allowed = net.allowed_roles(gather_time(b.avail, next_idx))
            q_online = net.role_values(p.at(h.role, next_idx))
            best = q_online.masked_fill(~allowed, float("-inf")).argmax(-1, keepdim=True)
            q_next = tgt.role_values(p.at(h_tgt.role, next_idx)).gather(-1, best).squeeze(-1)
            q_next = q_next.masked_fill(~gather_time(b.alive, next_idx), 0.0)
            v_next = tgt.role_mixer(q_next, gather_time(b.state, next_idx))
            reward = b.reward * b.filled
            if cfg.role_return == "smdp":
                powers = torch.arange(c, dtype=torch.float32, device=reward.device)
                ret = block_sums(reward, c, cfg.gamma**powers)
                discount = cfg.gamma ** (next_idx - start_idx).float()
            else:
                ret, discount = block_sums(reward, c), cfg.gamma
            ended = block_sums(b.terminated, c).clamp(max=1)
            y = ret + discount * (1 - ended) * v_next
        q_tot = net.role_mixer(q_taken, b.state[:, starts])
        return masked_mean((q_tot - y).pow(2), valid)

    def td_losses(self, b: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The loss of steps 2-3 (action TD, plus role TD with roles) and the figures to log."""
        x = self.networks.inputs(b.obs, one_hot_last_actions(b.actions, self.spec.n_actions))
        p = self.packing(b)
        h, h_tgt = self._unroll_all(self.networks, x, p), self._target_hidden(x, p)
        td_loss, q_taken = self._action_td(b, p, h, h_tgt)
        logged = {"td_loss": td_loss, "q_taken_mean": q_taken}
        if not self.config.uses_roles:
            return td_loss, logged
        logged["role_td_loss"] = self._role_td(b, p, h, h_tgt)
        return td_loss + logged["role_td_loss"], logged

    def update(self, b: Batch) -> dict[str, float]:
        """One learner step; returns the losses for logging."""
        b = b.to(self.device)
        metrics: dict[str, float] = {}
        if self.trains_action_encoder:
            metrics["encoder_loss"] = self._train_forward_model(b)
        loss, logged = self.td_losses(b)
        metrics |= {k: v.item() for k, v in logged.items()}
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(
            self.networks.parameters(), self.config.grad_clip
        )
        self.optimizer.step()
        metrics["grad_norm"] = float(grad_norm)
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
        if self.action_encoder is not None:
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
        if self.action_encoder is not None:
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
