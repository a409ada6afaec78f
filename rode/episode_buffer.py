"""Whole episodes in a ring buffer, sampled as batches padded to the longest episode drawn.

Each episode keeps its own length (no padding to the episode limit in memory); a sampled
batch is padded only to its own longest episode (and the learner skips even that padding:
``rode.packing.length_groups``).
Stored episodes are packed (``PackedEpisode``): float16 features, bit-packed masks, and no
bytes for all-zero observation rows (dead agents), so 5,000 long 27-agent episodes fit in RAM.
With ``save_replay`` a checkpoint carries the buffer as it is stored (``replay_to_checkpoint``):
safetensors tensors and a JSON document, never a pickle.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import torch

from rode.checkpoint import Checkpoint, CheckpointError

if TYPE_CHECKING:
    from rode.envs.base import EnvSpec
    from rode.rate_limiter import RateLimiter

REPLAY = "replay"  # the tensors group and the document of a checkpoint that carries the replay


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


_SUMMARY_FIELDS = frozenset(f.name for f in fields(_EpisodeSummary))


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

    def pin_memory(self) -> Batch:
        """In page-locked memory, so that ``to("cuda")`` copies without blocking the host."""
        return Batch(**{k: v.pin_memory() for k, v in vars(self).items()})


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

    def state_blobs(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """The episodes as stored, as tensors: each array field of all episodes concatenated
        along time (``<field>``; each episode's share in ``<field>.len``), so only real steps
        take bytes, and each scalar field one int64 per episode. The ring position, counters
        and the sampling RNG's state go to the document. ``load_state_blobs`` is the inverse."""
        doc = {
            "compact": self.compact,
            "episodes": len(self._episodes),
            "next": self._next,
            "inserted": self.inserted,
            "rng": self._rng.bit_generator.state,
        }
        tensors: dict[str, torch.Tensor] = {}
        for f in fields(self._episodes[0]) if self._episodes else ():
            values = [getattr(e, f.name) for e in self._episodes]
            if isinstance(values[0], np.ndarray):
                tensors[f.name] = torch.from_numpy(np.concatenate(values))
                tensors[f"{f.name}.len"] = torch.tensor([len(v) for v in values])
            else:
                tensors[f.name] = torch.tensor(values, dtype=torch.int64)
        return tensors, doc

    def load_state_blobs(
        self, tensors: dict[str, torch.Tensor], doc: dict[str, Any], spec: EnvSpec
    ) -> None:
        """Take up a ``state_blobs`` replay of ``spec``'s episodes. One that does not fit this
        buffer or env is a CheckpointError naming the first misfit (found before any sampling
        could trip on it), and the buffer is left as it was."""
        try:
            count, nxt, inserted = (int(doc[key]) for key in ("episodes", "next", "inserted"))
            compact = doc["compact"]
            rng = np.random.default_rng()
            rng.bit_generator.state = doc["rng"]
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(
                f"replay document unusable ({type(exc).__name__}: {exc})"
            ) from None
        if compact != self.compact:
            raise CheckpointError(
                f"replay stored with replay_float16={compact}, this run has {self.compact}"
            )
        ring_ok = 0 <= nxt < self.capacity and (nxt == count or count == self.capacity)
        if not (count <= self.capacity and ring_ok and inserted >= count):
            raise CheckpointError(
                f"replay of {count} episodes (next slot {nxt}, {inserted} inserted) does not fit"
                f" buffer_size={self.capacity}"
            )
        episodes = _decode(tensors, count, _blank(spec, self.compact)) if count else []
        self._episodes, self._next, self.inserted, self._rng = episodes, nxt, inserted, rng


def _blank(spec: EnvSpec, compact: bool) -> Episode | PackedEpisode:
    """A one-step episode of ``spec``'s sizes in the form a buffer stores it: the dtypes,
    per-step shapes and sizes a restored replay must have."""
    n, a = spec.n_agents, spec.n_actions
    episode = Episode(
        obs=np.zeros((2, n, spec.obs_dim), np.float32),
        state=np.zeros((2, spec.state_dim), np.float32),
        avail=np.zeros((2, n, a), np.bool_),
        alive=np.zeros((2, n), np.bool_),
        actions=np.zeros((1, n), np.int64),
        roles=np.zeros((2, n), np.int64),
        reward=np.zeros(1, np.float32),
        terminated=False,
        battle_won=False,
    )
    return episode.packed() if compact else episode


def _decode(
    tensors: dict[str, torch.Tensor], count: int, blank: Episode | PackedEpisode
) -> list[Episode | PackedEpisode]:
    """The ``count`` episodes of ``EpisodeBuffer.state_blobs`` tensors, each field checked
    against ``blank`` and every episode's lengths against its number of steps."""

    def column(key: str) -> np.ndarray:
        if key not in tensors:
            raise CheckpointError(f"replay lacks tensor {key!r}")
        return tensors[key].numpy()

    arrays: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # field -> (rows, per-episode rows)
    scalars: dict[str, list[Any]] = {}
    for f in fields(blank):
        want, data = getattr(blank, f.name), column(f.name)
        if not isinstance(want, np.ndarray):
            summary = f.name in _SUMMARY_FIELDS  # else a size of the env's, the same for all
            if data.shape != (count,) or not (summary or (data == want).all()):
                raise CheckpointError(f"replay {f.name!r} does not match this env ({want})")
            scalars[f.name] = [type(want)(x) for x in data.tolist()]
            continue
        lengths = column(f"{f.name}.len")
        if data.dtype != want.dtype or data.shape[1:] != want.shape[1:]:
            raise CheckpointError(
                f"replay {f.name!r} is {data.dtype} {list(data.shape[1:])} per row, this env's"
                f" is {want.dtype} {list(want.shape[1:])}"
            )
        if lengths.shape != (count,) or (lengths < 0).any() or lengths.sum() != len(data):
            raise CheckpointError(f"replay {f.name!r}.len does not add up to its {len(data)} rows")
        arrays[f.name] = data, lengths
    steps = arrays["reward"][1]
    for name, (_, lengths) in arrays.items():  # obs_rows comes before obs: T+1 >= 1 rows each
        if isinstance(blank, PackedEpisode) and name == "obs":
            rows_data, rows_len = arrays["obs_rows"]
            stored = _unpack(rows_data, blank.n_agents).sum(-1)
            expected = np.add.reduceat(stored, np.cumsum(rows_len) - rows_len)
        else:
            expected = steps + len(getattr(blank, name)) - 1  # T or T+1 rows
        if (lengths != expected).any():
            raise CheckpointError(f"replay {name!r} rows do not match its episodes' lengths")
    columns: dict[str, list[Any]] = scalars | {
        name: np.split(data, np.cumsum(lengths)[:-1]) for name, (data, lengths) in arrays.items()
    }
    return [type(blank)(**{k: v[i] for k, v in columns.items()}) for i in range(count)]


def replay_to_checkpoint(ckpt: Checkpoint, buffer: EpisodeBuffer, limiter: RateLimiter) -> None:
    """Add the replay and the rate limiter's counts to ``ckpt`` (the ``save_replay`` key)."""
    tensors, doc = buffer.state_blobs()
    ckpt.tensors[REPLAY] = tensors
    ckpt.documents[REPLAY] = doc | {"limiter": limiter.counts()}


def replay_from_checkpoint(
    ckpt: Checkpoint, buffer: EpisodeBuffer, limiter: RateLimiter, spec: EnvSpec
) -> bool:
    """Put back a replay ``replay_to_checkpoint`` stored; False where ``ckpt`` has none (the
    buffer stays empty and refills, as before ``save_replay`` existed)."""
    doc = ckpt.documents.get(REPLAY)
    if doc is None:
        return False
    counts = doc.get("limiter") if isinstance(doc, dict) else None
    if not (
        isinstance(counts, dict)
        and all(isinstance(counts.get(k), int) for k in ("inserts", "samples"))
    ):
        raise CheckpointError("replay document has no limiter counts")
    buffer.load_state_blobs(ckpt.tensors.get(REPLAY, {}), doc, spec)
    limiter.restore_counts(counts["inserts"], counts["samples"])
    return True
