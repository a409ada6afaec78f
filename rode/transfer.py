"""Zero-shot policy transfer to a map with more agents and actions (paper 4.3 and appendix C).

Train on ``corridor`` (5M steps, as the paper) with fixed-size observations of the nearest 5
allies and 24 enemies, and without agent-id and last-action inputs, whose sizes would change
with the map::

    rode train --local --map corridor --name corridor_transfer --steps 5000000 \\
        --set obs_allies=5 --set obs_enemies=24 \\
        --set agent_id_input=false --set last_action_input=false

then play that policy, without further training, on maps with two and three times the units::

    rode eval corridor_transfer --map corridor_2x
    rode eval corridor_transfer --map corridor_3x

Every new action gets as its representation z_a the mean representation of the old actions with
the same effect, and joins every role action space those old actions belong to; the number of
roles does not change. The trajectory encoders, role selector and role policies keep their
weights: their inputs (observation, GRU state, z_a) have the same sizes on both maps. The mixers
read the global state, whose size changes, and are only used for training, so they start fresh.

"Same effect" is decided here by the action label (``EnvSpec.action_labels``, e.g.
``attack:zergling``). The paper instead trains a fresh action encoder on the new task to find
the old actions each new one resembles. On our maps the new actions attack more units of the
types the old map already had, so the labels identify the effect exactly and no samples from
the new map are needed.
"""

from __future__ import annotations

from typing import Any

import torch

from rode.checkpoint import Checkpoint
from rode.config import AlgoConfig, Config, apply
from rode.envs.base import ActionKind, EnvSpec
from rode.networks import RodeNetworks

# Parts of RodeNetworks that are rebuilt for the new map instead of copied.
REBUILT = ("mixer", "role_mixer", "action_repr", "role_masks")


class TransferError(ValueError):
    """A checkpoint whose networks cannot act on the new map; the message says what differs."""


def saved_spec(ckpt: Checkpoint) -> EnvSpec:
    """The env spec a checkpoint was trained on (JSON turns its tuples into lists)."""
    saved: dict[str, Any] = dict(ckpt.metadata["spec"])
    saved["action_labels"] = tuple(saved.get("action_labels", ()))
    saved["action_kinds"] = tuple(ActionKind(k) for k in saved.get("action_kinds", ()))
    return EnvSpec(**saved)


def check_transferable(config: AlgoConfig, old: EnvSpec, new: EnvSpec) -> None:
    """Raise TransferError listing every reason the old networks' inputs do not fit ``new``."""
    problems = []
    if not config.uses_action_repr:
        problems.append(
            f"algo={config.algo} ablation={config.ablation} has no action representations"
        )
    if old.obs_dim != new.obs_dim:
        problems.append(
            f"obs_dim is {new.obs_dim} on {new.name} but {old.obs_dim} in the checkpoint "
            "(train with obs_allies and obs_enemies set for a fixed size)"
        )
    for key, size in (("agent_id_input", "agents"), ("last_action_input", "actions")):
        if getattr(config, key):
            problems.append(f"{key} is on (its size is the number of {size})")
    unmatched = sorted(set(new.action_labels) - set(old.action_labels))
    if not new.action_labels or unmatched:
        what = ", ".join(unmatched) or "unlabelled actions"
        problems.append(f"{new.name} has actions with no counterpart on {old.name}: {what}")
    if problems:
        raise TransferError("; ".join(problems))


def action_sources(old_labels: tuple[str, ...], new_labels: tuple[str, ...]) -> list[list[int]]:
    """For each new action, the old actions it takes z_a and roles from: itself where the slot
    means the same on both maps, else every old action with its label."""
    by_label: dict[str, list[int]] = {}
    for i, label in enumerate(old_labels):
        by_label.setdefault(label, []).append(i)
    return [
        [i] if i < len(old_labels) and old_labels[i] == label else by_label[label]
        for i, label in enumerate(new_labels)
    ]


def transfer_networks(ckpt: Checkpoint, spec: EnvSpec) -> RodeNetworks:
    """Networks for ``spec`` that act as the checkpoint's policy does, on the new action set."""
    config = apply(Config(), ckpt.metadata["config"])
    old = saved_spec(ckpt)
    check_transferable(config, old, spec)
    trained = ckpt.tensors["networks"]
    networks = RodeNetworks(spec, config)
    state = networks.state_dict()
    state.update({k: v for k, v in trained.items() if k.split(".")[0] not in REBUILT})
    z, masks = trained["action_repr"], trained["role_masks"]
    sources = action_sources(old.action_labels, spec.action_labels)
    state["action_repr"] = torch.stack([z[s].mean(0) for s in sources])
    state["role_masks"] = torch.stack([masks[:, s].any(1) for s in sources], dim=1)
    networks.load_state_dict(state)
    return networks
