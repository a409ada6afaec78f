"""Whole episodes in a ring buffer, sampled as batches padded to the longest episode drawn.

Each episode keeps its own length (no padding to the episode limit in memory); a sampled
batch is padded only to its own longest episode (and the learner skips even that padding:
``rode.packing.length_groups``).
Stored episodes are packed (``PackedEpisode``): float16 features, bit-packed masks, and no
bytes for all-zero observation rows (dead agents), so 5,000 long 27-agent episodes fit in RAM.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import torch


@dataclass(kw_only=True)
class _EpisodeSummary:
    """What both forms of an episode carry besides their arrays, and what they report."""

    terminated: bool
    battle_won: bool
    # Provenance, so a distributed learner can drop duplicates and measure policy lag.
    actor_id: int = 0
    incarnation: int = 0
    seq: int = 0
    policy_version: int = 0
    slot: int = 0  # which of the actor's B envs produced it

    if TYPE_CHECKING:
        reward: np.ndarray  # declared by each form; not a field here

    def summary_fields(self) -> dict[str, Any]:
        """The fields above, to carry over when converting between the two forms."""
        return {f.name: getattr(self, f.name) for f in fields(_EpisodeSummary)}

    @property
    def length(self) -> int:
        return len(self.reward)

    @property
    def episode_return(self) -> float:
        return float(self.reward.sum())

    @property
    def nbytes(self) -> int:
        return sum(v.nbytes for v in vars(self).values() if isinstance(v, np.ndarray))


@dataclass
class Episode(_EpisodeSummary):
    """One episode of T steps; observations have T+1 entries (the last is the final one)."""

    obs: np.ndarray  # [T+1, n, obs_dim] float32
    state: np.ndarray  # [T+1, state_dim]
    avail: np.ndarray  # [T+1, n, A] bool
    alive: np.ndarray  # [T+1, n] bool
    actions: np.ndarray  # [T, n] int64
    roles: np.ndarray  # [T+1, n] int64; roles[T] repeats roles[T-1]
    reward: np.ndarray  # [T] float32

    def compacted(self) -> Episode:
        """Observations and states in float16 (they are normalised features; 3 significant
        digits are plenty) and indices in the smallest integer type: about half the bytes."""
        return replace(
            self,
            obs=self.obs.astype(np.float16),
            state=self.state.astype(np.float16),
            actions=self.actions.astype(np.int16),
            roles=self.roles.astype(np.int8),
        )

    def packed(self) -> PackedEpisode:
        """What the replay stores: ``compacted()`` plus bit-packed avail/alive and only the
        observation rows that are not all zero; ``unpacked()`` gives ``compacted()`` back."""
        c = self.compacted()
        n, a = c.alive.shape[-1], c.avail.shape[-1]
        rows = c.obs.any(-1)  # [T+1, n]; all-zero rows (dead agents in skirmish) cost nothing
        return PackedEpisode(
            obs_rows=np.packbits(rows, axis=-1),
            obs=c.obs[rows],
            state=c.state,
            avail=np.packbits(c.avail, axis=-1),
            alive=np.packbits(c.alive, axis=-1),
            actions=c.actions.astype(np.int8) if a <= 127 else c.actions,
            roles=c.roles,
            reward=c.reward,
            n_agents=n,
            n_actions=a,
            **self.summary_fields(),
        )


def _unpack(bits: np.ndarray, count: int) -> np.ndarray:
    return np.unpackbits(bits, axis=-1, count=count).view(np.bool_)


@dataclass
class PackedEpisode(_EpisodeSummary):
    """An episode as the replay holds it (see ``Episode.packed``)."""

    obs_rows: np.ndarray  # [T+1, ceil(n/8)] uint8: bit-packed "row stored" flags
    obs: np.ndarray  # [stored rows, obs_dim] float16, in (t, agent) order
    state: np.ndarray  # [T+1, state_dim] float16
    avail: np.ndarray  # [T+1, n, ceil(A/8)] uint8, bit-packed
    alive: np.ndarray  # [T+1, ceil(n/8)] uint8, bit-packed
    actions: np.ndarray  # [T, n] int8 (int16 beyond 127 actions)
    roles: np.ndarray  # [T+1, n] int8
    reward: np.ndarray  # [T] float32
    n_agents: int
    n_actions: int

    def unpacked(self) -> Episode:
        """The ``Episode.compacted()`` arrays again, bit for bit."""
        rows = _unpack(self.obs_rows, self.n_agents)
        obs = np.zeros((*rows.shape, self.obs.shape[-1]), np.float16)
        obs[rows] = self.obs
        return Episode(
            obs=obs,
            state=self.state,
            avail=_unpack(self.avail, self.n_actions),
            alive=_unpack(self.alive, self.n_agents),
            actions=self.actions,
            roles=self.roles,
            reward=self.reward,
            **self.summary_fields(),
        )


@dataclass
class Batch:
    """B episodes padded to T steps; ``filled[b, t]`` marks real steps."""

    obs: torch.Tensor  # [B, T+1, n, obs]
    state: torch.Tensor  # [B, T+1, S]
    avail: torch.Tensor  # [B, T+1, n, A]
    alive: torch.Tensor  # [B, T+1, n]
    actions: torch.Tensor  # [B, T, n]
    roles: torch.Tensor  # [B, T+1, n]
    reward: torch.Tensor  # [B, T]
    terminated: torch.Tensor  # [B, T] float, 1 at the last step of a terminated episode
    filled: torch.Tensor  # [B, T] float
    lengths: torch.Tensor  # [B] int64

    @property
    def max_t(self) -> int:
        return self.reward.shape[1]

    def to(self, device: torch.device | str) -> Batch:
        return Batch(**{k: v.to(device, non_blocking=True) for k, v in vars(self).items()})


def collate(episodes: list[Episode]) -> Batch:
    """Pad episodes to the longest of them and stack into tensors."""
    t_max = max(e.length for e in episodes)
    b = len(episodes)
    first = episodes[0]

    def stack(name: str, steps: int, dtype: npt.DTypeLike) -> torch.Tensor:
        sample = getattr(first, name)
        out = np.zeros((b, steps, *sample.shape[1:]), dtype=dtype)
        for i, e in enumerate(episodes):
            x = getattr(e, name)
            out[i, : len(x)] = x
        return torch.from_numpy(out)

    lengths = torch.tensor([e.length for e in episodes])
    steps = torch.arange(t_max)
    filled = (steps[None] < lengths[:, None]).float()
    terminated = torch.zeros(b, t_max)
    for i, e in enumerate(episodes):
        terminated[i, e.length - 1] = float(e.terminated)
    return Batch(
        obs=stack("obs", t_max + 1, np.float32),
        state=stack("state", t_max + 1, np.float32),
        avail=stack("avail", t_max + 1, np.bool_),
        alive=stack("alive", t_max + 1, np.bool_),
        actions=stack("actions", t_max, np.int64),
        roles=stack("roles", t_max + 1, np.int64),
        reward=stack("reward", t_max, np.float32),
        terminated=terminated,
        filled=filled,
        lengths=lengths,
    )


class EpisodeBuffer:
    """A FIFO of at most ``capacity`` episodes with uniform sampling; ``compact`` stores them
    packed (``Episode.packed``), which changes sampled values only by float16 rounding."""

    def __init__(self, capacity: int, seed: int, compact: bool = True) -> None:
        self.capacity, self.compact = capacity, compact
        self._episodes: list[Episode | PackedEpisode] = []
        self._next = 0
        self._rng = np.random.default_rng(seed)
        self.inserted = 0

    def __len__(self) -> int:
        return len(self._episodes)

    def add(self, episode: Episode) -> None:
        stored = episode.packed() if self.compact else episode
        if len(self._episodes) < self.capacity:
            self._episodes.append(stored)
        else:
            self._episodes[self._next] = stored
        self._next = (self._next + 1) % self.capacity
        self.inserted += 1

    @property
    def nbytes(self) -> int:
        return sum(e.nbytes for e in self._episodes)

    def sample(self, batch_size: int) -> Batch:
        idx = self._rng.choice(len(self._episodes), size=batch_size, replace=False)
        picked = [self._episodes[i] for i in idx]
        return collate([e.unpacked() if isinstance(e, PackedEpisode) else e for e in picked])
