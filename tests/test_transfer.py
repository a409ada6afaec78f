"""Zero-shot transfer corridor -> corridor_2x/3x (paper 4.3): weights carry over, new attack
actions take the old attacks' mean representation and roles, ``rode eval --map`` plays it, and
checkpoints whose inputs do not fit are refused with one line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from rode.checkpoint import Checkpoint, write_checkpoint
from rode.config import Config, map_preset
from rode.envs.base import EnvSpec
from rode.envs.registry import make_env
from rode.networks import RodeNetworks
from rode.reporting import run_metadata
from rode.transfer import REBUILT, TransferError, check_transferable, transfer_networks
from services.cli import main

TRANSFERABLE = {
    "obs_allies": 5,
    "obs_enemies": 24,
    "agent_id_input": False,
    "last_action_input": False,
}
ATTACKS = slice(6, 30)  # corridor: noop, stop, 4 moves, then attack zergling 0..23
# Hand-made role action spaces: moves + stop, the first half of the attacks, the second half.
SPACES = [[1, 2, 3, 4, 5], list(range(6, 18)), [1, *range(18, 30)]]


def spec_of(map_name: str, config: Config) -> EnvSpec:
    env = make_env(map_name, 1, 0, **config.env_options())
    env.close()
    return env.spec


def corridor_checkpoint(**overrides: object) -> Checkpoint:
    """Untrained networks with random z_a and fitted-looking role masks, saved as training does."""
    torch.manual_seed(0)
    config = Config(**map_preset("corridor"), map="corridor", num_envs=2, **overrides).validate()
    spec = spec_of("corridor", config)
    networks = RodeNetworks(spec, config)
    networks.action_repr.normal_()
    networks.role_masks.zero_()
    for role, actions in enumerate(SPACES):
        networks.role_masks[role, actions] = True
    metadata = run_metadata("t", config, spec, 0, 0, 1, {})
    return Checkpoint(metadata, {"networks": networks.state_dict()})


@pytest.fixture(scope="module")
def ckpt() -> Checkpoint:
    return corridor_checkpoint(**TRANSFERABLE)


@pytest.fixture(scope="module")
def transferred(ckpt: Checkpoint) -> RodeNetworks:
    return transfer_networks(ckpt, spec_of("corridor_2x", Config(**TRANSFERABLE)))


def test_sizes_follow_the_new_map(transferred: RodeNetworks) -> None:
    spec = spec_of("corridor_2x", Config(**TRANSFERABLE))
    assert (spec.n_agents, spec.n_actions) == (12, 54)
    assert transferred.n_agents == 12 and transferred.n_actions == 54
    assert transferred.action_repr.shape == (54, Config().action_repr_dim)
    assert transferred.role_masks.shape == (3, 54)  # the number of roles does not change


def test_shared_weights_carry_over(ckpt: Checkpoint, transferred: RodeNetworks) -> None:
    old = ckpt.tensors["networks"]
    new = transferred.state_dict()
    shared = [k for k in old if k.split(".")[0] not in REBUILT]
    assert any(k.startswith("role_selector.") for k in shared)
    assert any(k.startswith("role_policies.") for k in shared)
    assert any(k.startswith("policy_encoder.") for k in shared)
    assert any(k.startswith("role_encoder.") for k in shared)
    for key in shared:
        assert torch.equal(new[key], old[key]), key


def test_old_actions_keep_their_representation_and_roles(
    ckpt: Checkpoint, transferred: RodeNetworks
) -> None:
    old = ckpt.tensors["networks"]
    assert torch.equal(transferred.action_repr[:30], old["action_repr"])
    assert torch.equal(transferred.role_masks[:, :30], old["role_masks"])


def test_new_attacks_take_the_mean_attack_representation_and_roles(
    ckpt: Checkpoint, transferred: RodeNetworks
) -> None:
    old = ckpt.tensors["networks"]
    mean = old["action_repr"][ATTACKS].mean(0)
    new_attacks = transferred.action_repr[30:]
    assert torch.allclose(new_attacks, mean.expand_as(new_attacks))
    attack_roles = old["role_masks"][:, ATTACKS].any(1)
    assert attack_roles.tolist() == [False, True, True]
    for action in range(30, 54):
        assert torch.equal(transferred.role_masks[:, action], attack_roles)


def test_refusals_name_what_differs(ckpt: Checkpoint) -> None:
    config = Config(**TRANSFERABLE)
    old, new = spec_of("corridor", config), spec_of("corridor_2x", config)
    with pytest.raises(TransferError, match="agent_id_input"):
        check_transferable(Config(**TRANSFERABLE | {"agent_id_input": True}), old, new)
    with pytest.raises(TransferError, match="obs_dim"):
        check_transferable(config, old, spec_of("corridor_2x", Config()))
    with pytest.raises(TransferError, match="action representations"):
        check_transferable(Config(**TRANSFERABLE, algo="qmix"), old, new)
    with pytest.raises(TransferError, match="attack:marine"):
        check_transferable(config, old, spec_of("3m", Config()))


@pytest.mark.parametrize("map_name", ["corridor_2x", "corridor_3x"])
def test_rode_eval_transfers(
    map_name: str, ckpt: Checkpoint, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_checkpoint(tmp_path / "ckpt", ckpt)
    argv = ["eval", str(tmp_path / "ckpt"), "--map", map_name, "--episodes", "2", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["map"] == map_name and out["transferred_from"] == "corridor"
    assert 0.0 <= out["battle_won_mean"] <= 1.0
    assert main(argv[:-1]) == 0
    assert "transferred from corridor" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("overrides", "named"),
    [
        ({}, "obs_dim"),  # SMAC's layout: corridor_2x observes 12 allies and 48 enemies
        (TRANSFERABLE | {"agent_id_input": True}, "agent_id_input"),
    ],
)
def test_rode_eval_refuses_with_one_line(
    overrides: dict[str, object],
    named: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    write_checkpoint(tmp_path / "ckpt", corridor_checkpoint(**overrides))
    code = main(["eval", str(tmp_path / "ckpt"), "--map", "corridor_2x", "--episodes", "2"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1, lines
    assert named in lines[0] and "corridor_2x" in lines[0]
