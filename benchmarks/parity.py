"""Local vs distributed training at the same samples-per-insert: do they learn the same?

Each seed trains once with ``LocalTrainer`` (one process) and once with ``DistributedTrainer``
(2 rollout workers, one local Ray started for the whole script), same config otherwise, and
the greedy test win rate is compared at equal env steps: at every evaluation point and at the
end. With the rate limiter holding samples-per-insert, the two should agree within seed noise.

    .venv/bin/python benchmarks/parity.py                   # 3m, 3 seeds, 30K steps, ~15 min
    .venv/bin/python benchmarks/parity.py --steps 20000 --seeds 0
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import services.distributed  # noqa: F401  (sets RAY_AUTH_MODE before ray is imported)

# isort: split
import ray
from results_io import save_result

from rode.checkpoint import Checkpoint
from rode.config import Config, build_config, map_preset
from rode.local_trainer import LocalTrainer
from rode.plots import read_metrics
from services.distributed.driver import DistributedOptions, DistributedTrainer, connect_ray

RESULTS = Path(__file__).resolve().parent / "results" / "distributed"
WIN = "test_battle_won_mean"
CURVE_NOTE = (
    "final points are at equal env steps (both evaluate after the last step); the distributed "
    "run evaluates asynchronously, so its intermediate points show the last finished "
    "evaluation, up to one eval interval old"
)


def _null_sink(ckpt: Checkpoint) -> str:
    return "not-saved"


def _config(map_name: str, seed: int, steps: int, spi: float, eval_every: int) -> Config:
    sets = {
        "seed": seed,
        "steps": steps,
        "samples_per_insert": spi,
        "eval_interval": eval_every,
        "log_interval": eval_every,
        "eval_episodes": 32,
        "checkpoint_interval": 10**9,
        # One torch thread in both modes (the replay learner's default): with the default of
        # all cores, a busy shared machine makes the local learner's OpenMP threads spin.
        "learner_threads": 1,
    }
    return build_config(map_name, map_preset(map_name), sets=sets)


def run_one(mode: str, config: Config, run_dir: Path) -> dict[str, Any]:
    """Train one run; its final test figures and the test win rate at each metrics row."""
    start = time.perf_counter()
    if mode == "local":
        trainer: Any = LocalTrainer(config, run_dir, sink=_null_sink, quiet=True)
    else:
        options = DistributedOptions(actors=2, run=run_dir.name)
        trainer = DistributedTrainer(config, run_dir, options, _null_sink, quiet=True)
    final = trainer.run()
    rows = read_metrics(run_dir / "metrics.jsonl")
    return {
        "mode": mode,
        "seed": config.seed,
        "wall_s": round(time.perf_counter() - start, 1),
        "env_steps": final["env_steps"],
        "learner_steps": final["learner_steps"],
        "test_win_rate": final.get(WIN),
        "test_return": round(final.get("test_return_mean", float("nan")), 3),
        "samples_per_insert_actual": round(
            final.get("samples_per_insert", config.samples_per_insert), 2
        ),
        "curve": [(r["env_steps"], r.get(WIN)) for r in rows],
    }


def _spread(values: list[float]) -> dict[str, float]:
    return {
        "median": round(statistics.median(values), 4),
        "mean": round(statistics.fmean(values), 4),
        "min": round(min(values), 4),
        "max": round(max(values), 4),
        "stdev": round(statistics.stdev(values), 4) if len(values) > 1 else 0.0,
    }


def compare(runs: list[dict[str, Any]], eval_episodes: int) -> dict[str, Any]:
    """Medians and spreads per mode; 'agree' when the gap between medians is within the seed
    spread (the larger within-mode range) plus two binomial standard errors of one eval."""
    by_mode = {m: [r["test_win_rate"] for r in runs if r["mode"] == m] for m in ("local", "dist")}
    summary = {m: _spread(v) for m, v in by_mode.items() if v}
    gap = abs(summary["local"]["median"] - summary["dist"]["median"])
    pooled = statistics.fmean(by_mode["local"] + by_mode["dist"])
    binomial_se = (pooled * (1 - pooled) / eval_episodes) ** 0.5
    noise = max(s["max"] - s["min"] for s in summary.values()) + 2 * binomial_se
    return {
        **summary,
        "median_gap": round(gap, 4),
        "noise_band": round(noise, 4),
        "binomial_se_one_eval": round(binomial_se, 4),
        "agree_within_noise": gap <= noise,
    }


def plot(runs: list[dict[str, Any]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for r in runs:
        pts = [(s, w) for s, w in r["curve"] if w is not None]
        style = "-" if r["mode"] == "local" else "--"
        color = "tab:blue" if r["mode"] == "local" else "tab:orange"
        ax.plot(*zip(*pts, strict=True), style, color=color, label=f"{r['mode']} s{r['seed']}")
    ax.set_xlabel("env steps")
    ax.set_ylabel("test win rate (greedy)")
    ax.set_title("Local vs distributed (2 actors), same samples-per-insert")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--map", default="3m")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=30_000)
    p.add_argument("--spi", type=float, default=32.0)
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--out", default=str(RESULTS / "parity.json"))
    args = p.parse_args(argv)
    connect_ray(None)
    started, runs = time.perf_counter(), []
    loads = []
    with tempfile.TemporaryDirectory(prefix="rode-parity-") as tmp:
        for seed in args.seeds:
            for mode in ("local", "dist"):
                config = _config(args.map, seed, args.steps, args.spi, args.eval_every)
                loads.append(round(os.getloadavg()[0], 2))
                run = run_one(mode, config, Path(tmp) / f"{mode}-s{seed}")
                print(json.dumps({k: v for k, v in run.items() if k != "curve"}), file=sys.stderr)
                runs.append(run)
    result = {
        "command": "python benchmarks/parity.py " + " ".join(argv or sys.argv[1:]),
        "map": args.map,
        "steps": args.steps,
        "samples_per_insert": args.spi,
        "load_avg_1m_before_each_run": loads,
        "total_s": round(time.perf_counter() - started, 1),
        "comparison": compare(runs, 32) if len(args.seeds) > 1 else None,
        "curve_note": CURVE_NOTE,
        "runs": runs,
    }
    save_result(result, args.out, lambda png: plot(runs, png))
    ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
