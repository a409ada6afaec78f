"""How far off are an algorithm's values before it has learnt anything? The first TD loss.

A learner whose freshly initialised networks give values far from the returns starts with a
large TD loss and clipped gradients; where training later runs away, this says whether the
start already differed. For each ``--variant`` (comma-separated ``--set`` pairs) and seed it
builds a learner, plays ``--episodes`` episodes at epsilon 1 with its networks, and reports
the first update's TD loss and gradient norm on them, the spread of the agents' utilities
Q_i, and Q_tot against the return that followed (``rode.value_estimates``, ended episodes only).

    .venv/bin/python benchmarks/value_scale.py --map 3s5z_vs_3s6z \
        --variant algo=qmix --variant algo=roma --variant algo=roma,roma_hypernet_layers=2
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path
from typing import Any

import torch
from results_io import cpu_name, save_result

from rode.actor import Actor, run_episodes
from rode.config import build_config, map_preset, parse_sets
from rode.envs.registry import make_env
from rode.episode_buffer import Batch, collate
from rode.learner import Learner
from rode.networks import RodeNetworks
from rode.value_estimates import played_values, value_estimates

RESULTS = Path(__file__).resolve().parent / "results" / "value_scale"


def _median(runs: list[dict[str, Any]], key: str) -> float | None:
    """The median over the seeds that have the figure (no ended episode gives none)."""
    present = [r[key] for r in runs if r[key] is not None]
    return statistics.median(present) if present else None


@torch.no_grad()
def utility_spread(networks: RodeNetworks, b: Batch) -> float:
    """The standard deviation of Q_i over the available actions of the filled steps."""
    q = played_values(networks, b)
    return q[b.avail[:, :-1] & b.filled.bool()[..., None, None]].std().item()


def measure(map_name: str, variant: str, seed: int, episodes: int) -> dict[str, Any]:
    """One fresh learner's first update on its own epsilon-1 episodes."""
    sets = {**parse_sets(variant.split(",")), "batch_size": str(episodes), "seed": str(seed)}
    config = build_config(map_name, map_preset(map_name), sets=sets)
    env = make_env(map_name, min(episodes, 8), seed=seed)
    torch.manual_seed(seed)
    learner = Learner(env.spec, config)
    played = run_episodes(Actor(env, learner.networks, 5, seed=seed), episodes, epsilon=1.0)
    values = value_estimates(learner.networks, played, config.gamma)
    batch = collate(played)
    spread = utility_spread(learner.networks, batch)
    first = learner.update(batch, 0)
    return {
        "td_loss": first["td_loss"],
        "grad_norm": first["grad_norm"],
        "q_i_std": spread,
    } | values


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--map", default="3s5z_vs_3s6z")
    parser.add_argument("--variant", action="append", required=True)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows: dict[str, list[dict[str, Any]]] = {}
    for variant in args.variant:
        rows[variant] = [measure(args.map, variant, s, args.episodes) for s in range(args.seeds)]
        print(variant, rows[variant], flush=True)
    keys = ("td_loss", "grad_norm", "q_i_std", "overestimate", "overestimate_start")
    medians = {variant: {key: _median(runs, key) for key in keys} for variant, runs in rows.items()}
    result = {"map": args.map, "episodes": args.episodes, "cpu": cpu_name(), "medians": medians}
    result["runs"] = rows

    def plot(path: Path) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(medians), 3.2))
        ax.bar(list(medians), [m["td_loss"] for m in medians.values()])
        ax.set_yscale("log")
        ax.set_ylabel("first TD loss (median of seeds)")
        ax.set_title(f"{args.map}: values at initialisation, epsilon-1 episodes")
        ax.tick_params(axis="x", labelsize=7)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)

    save_result(result, args.out or RESULTS / f"{args.map}.json", plot)


if __name__ == "__main__":
    main()
