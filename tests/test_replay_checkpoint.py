"""``save_replay``: a checkpoint that carries the replay resumes bit for bit on the learner's
side (the same batches, losses and parameters as the run that was not stopped); a checkpoint
without one still resumes with an empty buffer; a replay that does not fit is one line."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from safetensors.torch import load, save

from rode.checkpoint import Checkpoint, CheckpointError, read_checkpoint, write_checkpoint
from rode.config import Config, build_config, map_preset
from rode.envs.registry import env_spec
from rode.episode_buffer import (
    REPLAY,
    Episode,
    EpisodeBuffer,
    replay_from_checkpoint,
    replay_to_checkpoint,
)
from rode.local_trainer import InProcessLearner, LocalTrainer
from rode.rate_limiter import RateLimiter
from rode.training_loop import Progress
from services.cli import build_parser, main
from services.commands.train import _overrides

MAP = "toy/rendezvous"
K = 6  # learner updates compared after the checkpoint


def _config(save_replay: bool) -> Config:
    sets = {
        "num_envs": 4,
        "buffer_size": 12,
        "batch_size": 8,
        "samples_per_insert": 8,  # a batch per episode once 8 are in
        "save_replay": save_replay,
    }
    return build_config(MAP, map_preset(MAP), sets=sets)


def _trained(config: Config, episodes: int = 20) -> InProcessLearner:
    """By default past the first updates, with the ring wrapped (20 episodes in 12 slots)."""
    torch.manual_seed(0)
    torch.set_num_threads(config.learner_threads)  # as LocalTrainer does: more can be 100x slower
    handle = InProcessLearner(config)
    while handle.buffer.inserted < episodes:
        handle.advance()
    return handle


def _updates(handle: InProcessLearner) -> tuple[list[dict[str, float]], dict[str, torch.Tensor]]:
    """K updates drawn from the buffer as ``advance`` draws them; the losses and the state."""
    learner, batch_size = handle.learner, handle.config.batch_size
    losses = [learner.update(handle.buffer.sample(batch_size), 0) for _ in range(K)]
    state = {f"net.{k}": v for k, v in learner.networks.state_dict().items()}
    state |= {f"target.{k}": v for k, v in learner.target.state_dict().items()}
    return losses, state


def _resumed(path: Path, handle: InProcessLearner) -> tuple[InProcessLearner, Checkpoint]:
    """A fresh learner restored from the checkpoint of ``handle`` at ``path``."""
    ckpt = read_checkpoint(path)
    fresh = InProcessLearner(handle.config)
    fresh.restore(ckpt, Progress(env_steps=handle.env_steps, episodes=handle.episodes))
    return fresh, ckpt


def test_resumed_learner_updates_bit_identically(tmp_path: Path) -> None:
    handle = _trained(_config(save_replay=True))
    write_checkpoint(tmp_path / "ckpt", handle.checkpoint())
    replay, limiter = handle.buffer.nbytes, handle.limiter.counts()
    actor_rng = handle.actor.rng.get_state()
    assert handle.learner.updates > 0
    uninterrupted = _updates(handle)  # the run that was not stopped goes on
    resumed, _ = _resumed(tmp_path / "ckpt", handle)
    assert len(resumed.buffer) == 12 and resumed.buffer.nbytes == replay
    assert resumed.limiter.counts() == limiter
    assert torch.equal(resumed.actor.rng.get_state(), actor_rng)
    resumed_run = _updates(resumed)
    assert uninterrupted[0] == resumed_run[0]  # the losses, float for float
    for name, value in uninterrupted[1].items():
        assert torch.equal(value, resumed_run[1][name]), name


def test_without_save_replay_the_resumed_buffer_is_empty(tmp_path: Path) -> None:
    handle = _trained(_config(save_replay=False), episodes=8)
    assert len(handle.buffer) == 8
    write_checkpoint(tmp_path / "ckpt", handle.checkpoint())
    resumed, ckpt = _resumed(tmp_path / "ckpt", handle)
    assert REPLAY not in ckpt.tensors and REPLAY not in ckpt.documents
    assert set(ckpt.tensors["rng"]) == {"torch"}  # the checkpoint of before save_replay
    assert len(resumed.buffer) == 0 and resumed.limiter.counts() == {"inserts": 0, "samples": 0}


@pytest.mark.parametrize("compact", [True, False])
def test_buffer_blobs_round_trip_through_safetensors_and_json(
    compact: bool, random_episodes: Callable[..., list[Episode]]
) -> None:
    episodes = random_episodes(MAP, 10, envs=2)
    buffer = EpisodeBuffer(capacity=6, seed=3, compact=compact)
    for ep in episodes:
        buffer.add(ep)
    tensors, doc = buffer.state_blobs()
    restored = EpisodeBuffer(capacity=6, seed=99, compact=compact)
    restored.load_state_blobs(load(save(tensors)), json.loads(json.dumps(doc)), env_spec(MAP))
    assert len(restored) == 6 and restored.inserted == 10 and restored.nbytes == buffer.nbytes
    for ep in episodes[6:]:  # the ring goes on from the same slot
        buffer.add(ep)
        restored.add(ep)
    for _ in range(3):
        a, b = buffer.sample(4), restored.sample(4)
        for name, value in vars(a).items():
            assert torch.equal(value, getattr(b, name)), name


def test_an_empty_buffer_round_trips() -> None:
    buffer = EpisodeBuffer(capacity=4, seed=0)
    tensors, doc = buffer.state_blobs()
    assert tensors == {}
    restored = EpisodeBuffer(capacity=4, seed=1)
    restored.load_state_blobs(tensors, doc, env_spec(MAP))
    assert len(restored) == 0 and restored.state_blobs() == ({}, doc)


def _shift_lengths(t: dict[str, torch.Tensor]) -> None:
    t["state.len"][0] += 1  # the same total, split wrongly between two episodes
    t["state.len"][1] -= 1


def _set_doc(key: str, value: object) -> Callable[[dict], None]:
    return lambda doc: doc.__setitem__(key, value)


TENSOR_FAULTS: dict[str, tuple[Callable[[dict[str, torch.Tensor]], object], str]] = {
    "wrong state width": (
        lambda t: t.__setitem__("state", t["state"][:, :-1].contiguous()),
        "'state' is float16 .* per row, this env's is float16",
    ),
    "rows lost": (lambda t: t.__setitem__("obs", t["obs"][:-1]), "'obs'.len does not add up"),
    "tensor missing": (lambda t: t.pop("reward.len"), "lacks tensor 'reward.len'"),
    "lengths misassigned": (_shift_lengths, "'state' rows do not match"),
    "other env's agents": (lambda t: t["n_agents"].add_(1), "'n_agents' does not match"),
    "stored rows disagree": (lambda t: t["obs_rows"].zero_(), "'obs' rows do not match"),
}
DOC_FAULTS: dict[str, tuple[Callable[[dict], object], str]] = {
    "float32 replay": (_set_doc("compact", False), "replay_float16=False, this run has True"),
    "bigger than buffer_size": (_set_doc("episodes", 100), "does not fit buffer_size=8"),
    "other bit generator": (
        lambda d: d["rng"].__setitem__("bit_generator", "MT19937"),
        "document unusable",
    ),
    "no limiter counts": (lambda d: d.pop("limiter"), "no limiter counts"),
}


@pytest.mark.parametrize("fault", [*TENSOR_FAULTS, *DOC_FAULTS])
def test_a_replay_that_does_not_fit_is_one_line(
    fault: str, random_episodes: Callable[..., list[Episode]]
) -> None:
    buffer = EpisodeBuffer(capacity=8, seed=0)
    for ep in random_episodes(MAP, 8, envs=2):
        buffer.add(ep)
    ckpt = Checkpoint(metadata={})
    replay_to_checkpoint(ckpt, buffer, RateLimiter(8, 8, 8))
    if fault in TENSOR_FAULTS:
        corrupt, message = TENSOR_FAULTS[fault]
        corrupt(ckpt.tensors[REPLAY])
    else:
        corrupt, message = DOC_FAULTS[fault]
        corrupt(ckpt.documents[REPLAY])
    target, limiter = EpisodeBuffer(capacity=8, seed=0), RateLimiter(8, 8, 8)
    with pytest.raises(CheckpointError, match=message) as info:
        replay_from_checkpoint(ckpt, target, limiter, env_spec(MAP))
    assert "\n" not in str(info.value)
    assert len(target) == 0 and limiter.counts() == {"inserts": 0, "samples": 0}


def test_save_replay_flag_sets_the_key_only_when_given() -> None:
    parse = build_parser().parse_args
    assert _overrides(parse(["train", "--save-replay"]))["save_replay"] is True
    assert "save_replay" not in _overrides(parse(["train", "--set", "lr=1e-3"]))


def test_cli_resume_from_a_bad_replay_exits_2_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    trainer = LocalTrainer(_config(save_replay=True), tmp_path / "run", quiet=True)
    while trainer.handle.stats().episodes < 8:
        trainer.handle.advance()
    ckpt = read_checkpoint(trainer.save() or "")
    ckpt.tensors[REPLAY]["state"] = ckpt.tensors[REPLAY]["state"][:, :-1].contiguous()
    write_checkpoint(tmp_path / "bad", ckpt)
    argv = ["train", "--local", "--resume", str(tmp_path / "bad"), "--quiet"]
    argv += ["--registry", f"file://{tmp_path}/reg", "--clustering", "inline"]
    assert main([*argv, "--run-dir", str(tmp_path / "resumed")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and re.search("replay 'state' is float16", err), err


def test_distributed_replay_learner_keeps_its_replay(
    ray_session: None, random_episodes: Callable[..., list[Episode]]
) -> None:
    from services.distributed.replay_learner import ReplayLearner

    config = _config(save_replay=True).to_dict()
    learner = ReplayLearner(config, None, "test-save-replay")
    episodes = sorted(random_episodes(MAP, 8, envs=2), key=lambda ep: ep.seq)  # none dropped
    learner.insert(episodes)
    resumed = ReplayLearner(config, None, "test-save-replay")
    resumed.restore(learner.checkpoint())
    assert len(resumed.buffer) == 8 and resumed.buffer.nbytes == learner.buffer.nbytes
    assert resumed.limiter.counts() == learner.limiter.counts() == {"inserts": 8, "samples": 0}
    assert torch.equal(resumed.buffer.sample(8).obs, learner.buffer.sample(8).obs)
