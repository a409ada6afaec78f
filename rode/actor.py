"""The actor: steps B environments with one batched forward pass for all envs and agents.

Every c steps (the role interval) each agent picks a role epsilon-greedily among roles with at
least one available action; in between it acts epsilon-greedily inside A_role AND the env
mask, exploring uniformly over that same set. ROMA's agents draw a new role every step, with
noise from the actor's generator. Finished episodes are returned whole.

Each env starts its next episode as soon as one ends, except in lockstep (ROMA's official
runner, whose batch norms normalise over the envs of a step): there an env whose episode
ended waits, acting on zero inputs as the official runner's finished envs do and recording
nothing, until every env's episode has ended, and then all start together.
"""

from __future__ import annotations

import numpy as np
import torch

from rode.envs.base import BatchedEnv, StepBatch
from rode.episode_buffer import Episode
from rode.networks import RodeNetworks


def epsilon_greedy(
    q: torch.Tensor, allowed: torch.Tensor, epsilon: float, gen: torch.Generator
) -> torch.Tensor:
    """argmax of q over ``allowed``, or with probability epsilon a uniform allowed choice."""
    greedy = q.masked_fill(~allowed, float("-inf")).argmax(-1)
    if epsilon <= 0:
        return greedy
    noise = torch.rand(q.shape, generator=gen).masked_fill(~allowed, -1.0)
    explore = torch.rand(q.shape[:-1], generator=gen) < epsilon
    return torch.where(explore, noise.argmax(-1), greedy)


class _Recorder:
    """Per-env episode arrays, preallocated to the episode limit and written by index."""

    def __init__(self, env: BatchedEnv) -> None:
        s, b, n = env.spec, env.num_envs, env.spec.n_agents
        steps = s.episode_limit + 1
        self.obs = np.zeros((b, steps, n, s.obs_dim), np.float32)
        self.state = np.zeros((b, steps, s.state_dim), np.float32)
        self.avail = np.zeros((b, steps, n, s.n_actions), bool)
        self.alive = np.zeros((b, steps, n), bool)
        self.actions = np.zeros((b, steps, n), np.int64)
        self.roles = np.zeros((b, steps, n), np.int64)
        self.reward = np.zeros((b, steps), np.float32)

    def observe(
        self,
        rows: np.ndarray,
        t: np.ndarray,
        obs: np.ndarray,
        state: np.ndarray,
        avail: np.ndarray,
        alive: np.ndarray,
    ) -> None:
        self.obs[rows, t] = obs
        self.state[rows, t] = state
        self.avail[rows, t] = avail
        self.alive[rows, t] = alive

    def episode(self, i: int, length: int, terminated: bool, won: bool) -> Episode:
        roles = self.roles[i, : length + 1].copy()
        roles[length] = roles[length - 1]
        return Episode(
            obs=self.obs[i, : length + 1].copy(),
            state=self.state[i, : length + 1].copy(),
            avail=self.avail[i, : length + 1].copy(),
            alive=self.alive[i, : length + 1].copy(),
            actions=self.actions[i, :length].copy(),
            roles=roles,
            reward=self.reward[i, :length].copy(),
            terminated=terminated,
            battle_won=won,
        )


class TeamPolicy:
    """How a team of agents acts in B envs, step by step: the encoders' hidden states, the last
    actions, the current roles and each env's step count (roles are picked every c steps).

    The actor trains through it; a fixed opponent (``rode.envs.opponents``) plays through it.
    """

    def __init__(
        self, networks: RodeNetworks, num_envs: int, role_interval: int, gen: torch.Generator
    ) -> None:
        self.net, self.c, self._gen = networks, role_interval, gen
        b, n = num_envs, networks.n_agents
        hidden = networks.policy_encoder.hidden_dim
        self.t = np.zeros(b, np.int64)  # steps taken in each env's current episode
        self._h_pol = torch.zeros(b * n, hidden)
        self._h_role = torch.zeros(b * n, hidden)
        self._last_action = torch.zeros(b, n, networks.n_actions)
        self.roles = torch.zeros(b, n, dtype=torch.long)

    @torch.no_grad()
    def act(
        self,
        obs: np.ndarray,
        avail_mask: np.ndarray,
        epsilon: float,
        idle: np.ndarray | None = None,
    ) -> np.ndarray:
        """Actions [B, n] for observations [B, n, obs] and masks [B, n, A]; one step on.

        Envs ``idle`` [B] (waiting in lockstep) act on a zero observation and, after their
        first idle step, a zero last action: the inputs the official parallel runner gives a
        finished env, which its batch norms see with the rest."""
        net = self.net
        n_envs, n = avail_mask.shape[:2]
        avail = torch.from_numpy(avail_mask)
        inputs = torch.from_numpy(obs)
        if idle is not None:
            inputs = inputs.masked_fill(torch.from_numpy(idle)[:, None, None], 0.0)
        x = net.inputs(inputs, self._last_action).view(n_envs * n, -1)
        if net.uses_roles:
            self._h_role = net.role_encoder.step(x, self._h_role)
            choose = torch.from_numpy(self.t % self.c == 0)
            if choose.any():
                role_q = net.role_values(self._h_role.view(n_envs, n, -1))
                new = epsilon_greedy(role_q, net.allowed_roles(avail), epsilon, self._gen)
                self.roles = torch.where(choose[:, None], new, self.roles)
        self._h_pol = net.policy_encoder.step(x, self._h_pol)
        h = net.features(x.view(n_envs, n, -1), self._h_pol.view(n_envs, n, -1), self._gen)
        q = net.action_values(h, self.roles)
        actions = epsilon_greedy(q, net.allowed_actions(avail, self.roles), epsilon, self._gen)
        self._last_action = torch.nn.functional.one_hot(actions, net.n_actions).float()
        if idle is not None:
            self._last_action[torch.from_numpy(idle)] = 0.0
        self.t = self.t + 1
        return actions.numpy()

    def reset(self, rows: np.ndarray) -> None:
        """Envs ``rows`` begin a new episode."""
        n = self.net.n_agents
        self.t[rows] = 0
        idx = torch.from_numpy(rows)
        self._last_action[idx] = 0
        flat = (idx[:, None] * n + torch.arange(n)).flatten()
        self._h_pol[flat] = 0
        self._h_role[flat] = 0


class Actor:
    def __init__(
        self,
        env: BatchedEnv,
        networks: RodeNetworks,
        role_interval: int,
        seed: int,
        actor_id: int = 0,
        incarnation: int = 0,
        lockstep: bool = False,
    ) -> None:
        self.env = env
        self.actor_id, self.incarnation = actor_id, incarnation
        self.lockstep = lockstep
        self._waiting = np.zeros(env.num_envs, bool)  # lockstep: episode over, not restarted
        self.env_steps = 0  # steps taken in episodes that are recorded (not a waiting env's)
        self.policy_version = 0
        # the exploration noise's; a checkpoint with the replay carries its state
        self.rng = torch.Generator().manual_seed(seed)
        self.policy = TeamPolicy(networks, env.num_envs, role_interval, self.rng)
        self._rows = np.arange(env.num_envs)
        self._rec = _Recorder(env)
        self._seq = 0
        self._batch: StepBatch = env.reset()
        self._rec.observe(self._rows, self.policy.t, *self._observation(self._batch))

    @staticmethod
    def _observation(b: StepBatch) -> tuple[np.ndarray, ...]:
        return b.obs, b.state, b.avail, b.alive

    def step(self, epsilon: float) -> list[Episode]:
        """One step of every env; returns the episodes that finished on it."""
        rec, policy = self._rec, self.policy
        rows = np.flatnonzero(~self._waiting)  # the envs whose step is recorded
        t = policy.t[rows]  # this step's index in each of their episodes
        idle = self._waiting if self.lockstep else None
        act = policy.act(self._batch.obs, self._batch.avail, epsilon, idle)
        rec.actions[rows, t] = act[rows]
        rec.roles[rows, t] = policy.roles.numpy()[rows]
        nb = self.env.step(act)
        rec.reward[rows, t] = nb.reward[rows]
        self.env_steps += len(rows)
        t = policy.t
        finished: list[Episode] = []
        done = np.flatnonzero(nb.done & ~self._waiting)
        if len(done):
            rec.observe(
                done,
                t[done],
                nb.final_obs[done],
                nb.final_state[done],
                nb.final_avail[done],
                nb.final_alive[done],
            )
            for i in done.tolist():
                ep = rec.episode(i, int(t[i]), bool(nb.terminated[i]), bool(nb.battle_won[i]))
                ep.actor_id, ep.incarnation = self.actor_id, self.incarnation
                ep.seq, ep.policy_version, ep.slot = self._seq, self.policy_version, i
                self._seq += 1
                finished.append(ep)
            if self.lockstep:
                self._waiting[done] = True
            else:
                policy.reset(done)
        if self._waiting.all():  # lockstep: every episode is over, all begin again
            nb = self.env.reset()
            policy.reset(self._rows)
            self._waiting[:] = False
        rows = np.flatnonzero(~self._waiting)
        rec.observe(rows, policy.t[rows], *(x[rows] for x in self._observation(nb)))
        self._batch = nb
        return finished


def run_episodes(actor: Actor, n_episodes: int, epsilon: float) -> list[Episode]:
    """The first ``ceil(n/B)`` episodes of every env slot, so short episodes are not favoured."""
    per_env = -(-n_episodes // actor.env.num_envs)
    by_slot: list[list[Episode]] = [[] for _ in range(actor.env.num_envs)]
    while min(len(eps) for eps in by_slot) < per_env:
        for ep in actor.step(epsilon):
            by_slot[ep.slot].append(ep)
    return [ep for eps in by_slot for ep in eps[:per_env]][:n_episodes]
