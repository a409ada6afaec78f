"""Checkpoint round trip (identical Q-values), refusal of truncated or altered files, and the
manifest's format_version: older manifests load, newer ones are refused by name."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
import torch

from rode.actor import Actor, run_episodes
from rode.checkpoint import (
    FORMAT_VERSION,
    Checkpoint,
    CheckpointError,
    read_checkpoint,
    read_metadata,
    verify_checkpoint,
    write_checkpoint,
)
from rode.config import Config, map_preset
from rode.envs.registry import make_env
from rode.episode_buffer import Batch, collate
from rode.learner import Learner
from rode.networks import RodeNetworks
from rode.packing import unroll
from services.cli import main

NAME = "toy/rendezvous"
Trained = tuple[Learner, Batch, Config]


def q_values(net: RodeNetworks, b: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    x = net.batch_inputs(b)
    with torch.no_grad():
        q = net.action_values(unroll(net.policy_encoder, x), b.roles)
        rq = net.role_values(unroll(net.role_encoder, x))
    return q, rq


@pytest.fixture(scope="module")
def trained() -> Trained:
    """A learner after a few updates and a role fit, so optimiser state and masks exist."""
    torch.manual_seed(0)
    config = Config(**map_preset(NAME), map=NAME, batch_size=8).validate()
    env = make_env(NAME, 8, seed=0)
    learner = Learner(env.spec, config)
    batch = collate(run_episodes(Actor(env, learner.networks, 5, seed=0), 8, epsilon=1.0))
    for _ in range(3):
        learner.update(batch, 0)
    assert learner.maybe_fit_roles(config.clustering_start_steps)
    learner.update(batch, 0)
    return learner, batch, config


def test_round_trip_gives_identical_q_values(trained: Trained, tmp_path: Path) -> None:
    learner, batch, config = trained
    path = tmp_path / "ckpt"
    write_checkpoint(path, learner.checkpoint())
    assert not list(path.glob("*.pt")) and not list(path.glob("*.pkl"))
    fresh = Learner(learner.spec, config)
    q_fresh, _ = q_values(fresh.networks, batch)
    q_old, rq_old = q_values(learner.networks, batch)
    assert not torch.equal(q_fresh, q_old)  # the fresh learner really starts different
    fresh.restore(read_checkpoint(path))
    q_new, rq_new = q_values(fresh.networks, batch)
    assert torch.equal(q_new, q_old)
    assert torch.equal(rq_new, rq_old)
    for a, b in zip(
        learner.target.state_dict().values(), fresh.target.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b)
    assert fresh.role_action_spaces == learner.role_action_spaces
    assert fresh.role_space_version == learner.role_space_version == 1
    assert fresh.updates == learner.updates
    assert torch.equal(fresh.networks.role_masks, learner.networks.role_masks)
    # the optimiser continues exactly: one more identical update on both gives equal weights
    torch.manual_seed(1)
    learner.update(batch, 0)
    fresh.update(batch, 0)
    q_a, _ = q_values(learner.networks, batch)
    q_b, _ = q_values(fresh.networks, batch)
    assert torch.equal(q_a, q_b)


def test_truncated_blob_is_refused(trained: Trained, tmp_path: Path) -> None:
    path = tmp_path / "ckpt"
    write_checkpoint(path, trained[0].checkpoint())
    blob = path / "networks.safetensors"
    blob.write_bytes(blob.read_bytes()[:100])
    with pytest.raises(CheckpointError, match=r"networks\.safetensors"):
        read_checkpoint(path)


def test_altered_document_is_refused(trained: Trained, tmp_path: Path) -> None:
    path = tmp_path / "ckpt"
    write_checkpoint(path, trained[0].checkpoint())
    doc = path / "learner.json"
    data = json.loads(doc.read_text())
    data["updates"] += 1
    doc.write_text(json.dumps(data))
    with pytest.raises(CheckpointError, match=r"learner\.json.*(altered|mismatch)"):
        read_checkpoint(path)


def test_altered_tensor_byte_is_refused(trained: Trained, tmp_path: Path) -> None:
    path = tmp_path / "ckpt"
    write_checkpoint(path, trained[0].checkpoint())
    blob = path / "target_networks.safetensors"
    raw = bytearray(blob.read_bytes())
    raw[-1] ^= 0xFF
    blob.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match=r"target_networks\.safetensors"):
        read_checkpoint(path)


def test_missing_or_corrupt_manifest_is_refused(trained: Trained, tmp_path: Path) -> None:
    path = tmp_path / "ckpt"
    write_checkpoint(path, trained[0].checkpoint())
    (path / "optimizer.json").unlink()
    with pytest.raises(CheckpointError, match=r"optimizer\.json: missing"):
        read_checkpoint(path)
    (path / "manifest.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"manifest\.json"):
        read_checkpoint(path)
    (path / "manifest.json").unlink()
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        read_checkpoint(path)


def small_checkpoint(path: Path) -> dict[str, Any]:
    """A one-tensor checkpoint on disk (no training needed); its manifest, to edit."""
    write_checkpoint(path, Checkpoint({"map": NAME}, {"networks": {"w": torch.arange(3.0)}}))
    return json.loads((path / "manifest.json").read_text())


def test_format_version_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "ckpt"
    manifest = small_checkpoint(path)
    assert manifest["format_version"] == FORMAT_VERSION == 1
    write_checkpoint(tmp_path / "again", read_checkpoint(path))
    assert json.loads((tmp_path / "again" / "manifest.json").read_text()) == manifest


def test_manifest_without_format_version_loads_as_version_1(tmp_path: Path) -> None:
    """Checkpoints written before the field existed (benchmarks/queue/*/resume/) still load."""
    path = tmp_path / "ckpt"
    manifest = small_checkpoint(path)
    del manifest["format_version"]
    (path / "manifest.json").write_text(json.dumps(manifest, indent=1))
    assert read_metadata(path) == {"map": NAME}
    assert verify_checkpoint(path) == []
    assert torch.equal(read_checkpoint(path).tensors["networks"]["w"], torch.arange(3.0))


@pytest.mark.parametrize(
    ("version", "message"),
    [
        (
            FORMAT_VERSION + 1,
            rf"checkpoint format_version {FORMAT_VERSION + 1} is newer .* \({FORMAT_VERSION}\)",
        ),
        (0, "unknown checkpoint format_version 0"),
        ("1", "unknown checkpoint format_version '1'"),
        (True, "unknown checkpoint format_version True"),
    ],
)
def test_newer_or_unknown_format_version_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], version: object, message: str
) -> None:
    path = tmp_path / "ckpt"
    manifest = small_checkpoint(path)
    manifest["format_version"] = version
    (path / "manifest.json").write_text(json.dumps(manifest, indent=1))
    for load in (read_checkpoint, read_metadata, verify_checkpoint):
        with pytest.raises(CheckpointError, match=f"^{re.escape(str(path))}: {message}"):
            load(path)
    assert main(["eval", str(path)]) == 2  # the CLI's usage error: one line on stderr
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and re.search(message, err) and str(path) in err
