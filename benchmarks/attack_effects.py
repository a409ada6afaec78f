"""Can the forward model tell one attack target from another? (issue 51's third factor)

On corridor the 24 attack codes z_a sit close together, so Q_i(tau, a) = z_tau . z_a can hardly
prefer one zergling to another. Two questions, answered on episodes of random play:

1. Is the target's identity in o_i'? For each transition where agent i attacked enemy j, how
   much enemy j's health (its own slot of o_i') drops, against the other visible enemies'.
2. Does the forward model's loss separate the codes? The forward model (``ActionEncoder``)
   trained on those episodes with our loss (squared error, masked on dead agents), with the
   authors' (the plain norm of the error, every agent), and with ours on standardised
   features (each feature's error over the spread of its one-step change, so a health bar
   that moves only when attacked weighs as much as a position that moves every step): the
   spread of the attack codes (mean pairwise distance among them, over the mean pairwise
   distance among all codes).

    python benchmarks/attack_effects.py [--map corridor] [--episodes 200] [--updates 1500]

Prints one JSON object and writes it to benchmarks/results/attack_effects.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rode.action_encoder import ActionEncoder  # noqa: E402
from rode.actor import Actor, run_episodes  # noqa: E402
from rode.config import build_config, map_preset  # noqa: E402
from rode.envs.base import ActionKind  # noqa: E402
from rode.envs.registry import make_env  # noqa: E402
from rode.envs.skirmish import get_map  # noqa: E402
from rode.episode_buffer import Batch, Episode, EpisodeBuffer  # noqa: E402
from rode.networks import RodeNetworks  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "attack_effects.json"
HEALTH = 4  # offset of the health feature in an enemy's block of o_i (SMAC's layout)
MOVE_FEATS = 4  # the block before the enemies: which moves are available


def target_health_drops(episodes: list[Episode], map_name: str) -> dict[str, float]:
    """Mean drop of the attacked enemy's health in o_i' against the other visible enemies'."""
    m = get_map(map_name)
    fe, first_target = m.enemy_feat_size(), 6
    hp = [MOVE_FEATS + j * fe + HEALTH for j in range(m.n_enemies)]
    seen = [MOVE_FEATS + j * fe + 1 for j in range(m.n_enemies)]  # distance > 0: visible
    target, others, landed = [], [], []
    for ep in episodes:
        for t in range(ep.length):
            for i in np.flatnonzero(ep.alive[t]):
                a = int(ep.actions[t, i])
                if a < first_target:
                    continue
                j = a - first_target
                drop = ep.obs[t, i, hp] - ep.obs[t + 1, i, hp]
                visible = (ep.obs[t, i, seen] > 0) & (ep.obs[t + 1, i, seen] > 0)
                target.append(drop[j])
                landed.append(drop[j] > 1e-6)
                rest = visible.copy()
                rest[j] = False
                others.extend(drop[rest].tolist())
    return {
        "attack_transitions": len(target),
        "target_health_drop": float(np.mean(target)),
        "other_visible_health_drop": float(np.mean(others)),
        "target_drop_fraction": float(np.mean(landed)),
    }


def authors_loss(enc: ActionEncoder, b: Batch, reward_weight: float) -> torch.Tensor:
    """The released code's forward-model loss: the plain norm of the observation error plus
    lambda_e times the squared reward error, over every agent and padded step."""
    obs_pred, reward_pred = enc.predict(b.obs[:, : b.max_t], b.actions)
    obs_err = (obs_pred - b.obs[:, 1:]).norm(dim=-1)
    return (obs_err + reward_weight * (reward_pred - b.reward.unsqueeze(-1)).pow(2)).mean()


def ours_loss(enc: ActionEncoder, b: Batch, reward_weight: float) -> torch.Tensor:
    t = b.max_t
    mask = b.filled.unsqueeze(-1) * b.alive[:, :t].float()
    return enc.loss(b.obs[:, :t], b.actions, b.obs[:, 1:], b.reward, mask, reward_weight)


def standardised_loss(scale: torch.Tensor):
    """Our loss on o_i' / scale, with the prediction scaled alike."""

    def loss(enc: ActionEncoder, b: Batch, reward_weight: float) -> torch.Tensor:
        t = b.max_t
        mask = b.filled.unsqueeze(-1) * b.alive[:, :t].float()
        obs_pred, reward_pred = enc.predict(b.obs[:, :t], b.actions)
        obs_err = ((obs_pred - b.obs[:, 1:]) / scale).pow(2).sum(-1)
        reward_err = (reward_pred - b.reward.unsqueeze(-1)).pow(2)
        return ((obs_err + reward_weight * reward_err) * mask).sum() / mask.sum()

    return loss


def change_scale(episodes: list[Episode]) -> torch.Tensor:
    """Per feature, the std of its one-step change over alive agents (at least 1e-2)."""
    deltas = np.concatenate([(e.obs[1:] - e.obs[:-1])[e.alive[:-1]] for e in episodes])
    return torch.from_numpy(deltas.std(0).clip(min=1e-2).astype(np.float32))


def attack_spread(z: np.ndarray, kinds: tuple[ActionKind, ...]) -> dict[str, float]:
    """Mean pairwise distance among the attack codes, among all codes, and their ratio."""

    def mean_distance(x: np.ndarray) -> float:
        d = np.linalg.norm(x[:, None] - x[None], axis=-1)
        return float(d[np.triu_indices(len(x), 1)].mean())

    attacks = z[[k == ActionKind.TARGET for k in kinds]]
    moves = z[[k == ActionKind.MOVE for k in kinds]]
    every = mean_distance(z)
    return {
        "attack_pairwise": mean_distance(attacks),
        "move_pairwise": mean_distance(moves),
        "all_pairwise": every,
        "attack_spread_ratio": mean_distance(attacks) / every,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--map", default="corridor")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--updates", type=int, default=1500)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    config = build_config(args.map, map_preset(args.map), sets={"seed": args.seed})
    env = make_env(args.map, config.num_envs, args.seed)
    spec = env.spec
    start = time.perf_counter()
    actor = Actor(env, RodeNetworks(spec, config), config.role_interval, args.seed)
    episodes = run_episodes(actor, args.episodes, epsilon=1.0)
    buffer = EpisodeBuffer(args.episodes, args.seed, compact=False)
    for ep in episodes:
        buffer.add(ep)
    result: dict[str, object] = {"map": args.map, "episodes": args.episodes}
    result["effects"] = target_health_drops(episodes, args.map)
    variants = {
        "ours": ours_loss,
        "authors": authors_loss,
        "standardised": standardised_loss(change_scale(episodes)),
    }
    for name, loss_fn in variants.items():
        torch.manual_seed(args.seed)
        enc = ActionEncoder(spec.n_agents, spec.n_actions, spec.obs_dim, config.action_repr_dim)
        opt = torch.optim.RMSprop(
            enc.parameters(), lr=config.forward_model_lr, alpha=0.99, eps=1e-5
        )
        for _ in range(args.updates):
            loss = loss_fn(
                enc, buffer.sample(config.batch_size), config.forward_model_reward_weight
            )
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(enc.parameters(), config.grad_clip)
            opt.step()
        with torch.no_grad():
            z = enc.representations().numpy()
        result[name] = {"final_loss": loss.item(), **attack_spread(z, spec.action_kinds)}
    result["seconds"] = round(time.perf_counter() - start, 1)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
