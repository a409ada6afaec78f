"""What skipping the batch padding saves on a real replay: one checkpoint's own episodes.

``rode bench learner --lengths`` times synthetic batches; this plays a checkpoint's policy
(epsilon 0.05, as in training) for ``--episodes`` episodes, samples 32-episode batches from them
the way the replay does, and times ``Learner.update`` on the same batches packed (the default
``PackedUnroll``) and padded to the batch's longest (``PaddedUnroll``, the authors' way),
alternating so both see the same machine load.

    .venv/bin/python benchmarks/padding.py RUN_DIR/resume
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

import torch
from results_io import save_result

from rode.actor import Actor, run_episodes
from rode.checkpoint import read_checkpoint
from rode.config import Config, apply
from rode.envs.registry import make_env
from rode.episode_buffer import Batch, EpisodeBuffer
from rode.learner import Learner
from rode.packing import PaddedUnroll

RESULTS = Path(__file__).resolve().parent / "results" / "learner"


def _learners(path: str) -> tuple[Learner, Learner, Config, Any]:
    ckpt = read_checkpoint(path)
    config = apply(Config(), ckpt.metadata["config"])
    env = make_env(config.map, config.num_envs, seed=7, **config.env_options())
    skipping = Learner(env.spec, config)
    padded = Learner(env.spec, config, unroll=PaddedUnroll())
    for learner in (skipping, padded):
        learner.restore(ckpt)
    return skipping, padded, config, env


def _ms_per_update(learner: Learner, batches: list[Batch]) -> float:
    start = time.perf_counter()
    for b in batches:
        learner.update(b, 0)
    return (time.perf_counter() - start) / len(batches) * 1000


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", help="a checkpoint directory (a run dir's resume/, say)")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--batches", type=int, default=6)
    p.add_argument("--rounds", type=int, default=2, help="alternating timing rounds")
    p.add_argument("--out", default=str(RESULTS / "padding.json"))
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    skipping, padded, config, env = _learners(args.checkpoint)
    actor = Actor(env, skipping.networks, config.role_interval, seed=7)
    buffer = EpisodeBuffer(capacity=args.episodes, seed=0)
    for episode in run_episodes(actor, args.episodes, epsilon=0.05):
        buffer.add(episode)
    env.close()
    batches = [buffer.sample(config.batch_size) for _ in range(args.batches)]
    with torch.no_grad():
        losses = [float(learner.td_losses(batches[0], 0)[0]) for learner in (skipping, padded)]
        loss_diff = abs(losses[0] - losses[1])
    times: dict[str, list[float]] = {"skipping": [], "padded": []}
    for _ in range(args.rounds):
        times["skipping"].append(_ms_per_update(skipping, batches))
        times["padded"].append(_ms_per_update(padded, batches))
    ms = {name: statistics.median(values) for name, values in times.items()}
    result = {
        "checkpoint": args.checkpoint,
        "map": config.map,
        "episodes": args.episodes,
        "batch": config.batch_size,
        "filled_per_batch": [round(float(b.filled.mean()), 3) for b in batches],
        "max_t_per_batch": [b.max_t for b in batches],
        "skipping_ms_per_update": round(ms["skipping"], 1),
        "padded_ms_per_update": round(ms["padded"], 1),
        "speedup": round(ms["padded"] / ms["skipping"], 3),
        "loss_abs_diff": loss_diff,
        "rounds_ms": {name: [round(v, 1) for v in values] for name, values in times.items()},
    }
    save_result(result, args.out, lambda png: _plot(result, png))
    return 0


def _plot(result: dict[str, Any], out: Path) -> None:
    """The two update times beside the batches' filled fractions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(8, 3.5))
    names = ["skipping", "padded"]
    left.bar(names, [result[f"{n}_ms_per_update"] for n in names], color=["tab:green", "tab:grey"])
    left.set_ylabel("ms per learner update")
    left.set_title(f"{result['map']}: {result['speedup']:.2f}x")
    right.hist(result["filled_per_batch"], bins=10, range=(0, 1))
    right.set_xlabel("filled fraction of a padded batch")
    right.set_ylabel("batches")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
