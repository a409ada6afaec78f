"""End-to-end env steps/s of distributed training, and where the time goes.

For every (map, samples-per-insert, actors, learner ranks) cell this runs the real distributed
wiring (``TrainingLoop`` over ``RayLearner``) on one local Ray (started once) for a fixed
wall-clock budget, with thin timing subclasses of the replay learner and rollout worker passed
in, so the figures come from the code ``rode train`` runs: inserted env steps/s, learner
updates/s, per-update sample/update/publish ms, how busy the learner's update thread was
(sampling runs beside it, on the prefetch thread), and how much of a rollout worker's time
went to stepping vs. waiting on ``insert`` (the rate limiter's back-pressure) and weight pulls.

    .venv/bin/python benchmarks/throughput.py            # full grid, ~15 min on 2 cores
    .venv/bin/python benchmarks/throughput.py --maps 3m --seconds 30
    .venv/bin/python benchmarks/throughput.py --maps 3s5z --spi 32 --actors 1 --learner-ranks 1 2
    .venv/bin/python benchmarks/throughput.py --maps 3m --spi 32 --actors 1 --learner-threads 1 2
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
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
from rode.envs.registry import env_spec
from rode.training_loop import LearnerStats, TrainingLoop
from services.distributed.driver import DistributedOptions, RayLearner, connect_ray
from services.distributed.replay_learner import ReplayLearner
from services.distributed.rollout import RolloutWorker

RESULTS = Path(__file__).resolve().parent / "results" / "distributed"
WARMUP_S = 10.0  # Ray actor start-up, the first min_size episodes, torch warm-up


def _timed(obj: Any, name: str, acc: dict[str, float]) -> None:
    """Replace ``obj.name`` by a wrapper adding its wall time to ``acc[name]``, the calling
    thread's CPU time to ``acc[name + "_cpu"]`` (wall well above CPU: the thread waited, for
    a core or the GIL) and a count."""
    inner = getattr(obj, name)

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        start, cpu = time.perf_counter(), time.thread_time()
        try:
            return inner(*args, **kwargs)
        finally:
            acc[name] = acc.get(name, 0.0) + time.perf_counter() - start
            acc[name + "_cpu"] = acc.get(name + "_cpu", 0.0) + time.thread_time() - cpu
            acc[name + "_n"] = acc.get(name + "_n", 0) + 1

    setattr(obj, name, wrapper)


class TimedReplayLearner(ReplayLearner):
    """The replay learner with sample / update / publish / insert-wait timers: ``update`` is
    rank 0's share of an update, ``_update_once`` the whole step (every rank's share, a role
    fit when due, the publish)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.bench: dict[str, float] = {}
        _timed(self.buffer, "sample", self.bench)
        _timed(self.learner, "update", self.bench)
        _timed(self, "_update_once", self.bench)
        _timed(self.limiter, "await_insert", self.bench)
        _timed(self, "_publish", self.bench)
        self._bench_start = time.perf_counter()

    def start(self) -> None:
        self._bench_start = time.perf_counter()
        super().start()

    def bench_timings(self) -> dict[str, float]:
        return {**self.bench, "wall": time.perf_counter() - self._bench_start}


class TimedRolloutWorker(RolloutWorker):
    """A rollout worker that splits its collect time into stepping, pulls and the rest."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.bench: dict[str, float] = {}
        super().__init__(*args, **kwargs)
        _timed(self.actor, "step", self.bench)
        _timed(self, "_pull", self.bench)

    def collect(self, steps: int) -> dict[str, Any]:
        start = time.perf_counter()
        try:
            return super().collect(steps)
        finally:
            self.bench["collect"] = self.bench.get("collect", 0.0) + time.perf_counter() - start

    def bench_timings(self) -> dict[str, float]:
        return dict(self.bench)


class BenchLearner(RayLearner):
    """Stops after ``seconds`` of wall time (by shrinking the step budget), keeps a trace of
    (time, inserted env steps, learner updates) from the stats polls, and collects the actors'
    timings before they are stopped."""

    def __init__(self, config: Config, options: DistributedOptions, seconds: float) -> None:
        super().__init__(config, options, TimedReplayLearner, TimedRolloutWorker)
        self.seconds = seconds
        self.deadline: float | None = None
        self.trace: list[tuple[float, int, int]] = []
        self.timings: dict[str, Any] = {}

    def stats(self, new_window: bool = False) -> LearnerStats:
        stats = super().stats(new_window)
        now = time.perf_counter()
        self.deadline = self.deadline or now + self.seconds
        self.trace.append((now, stats.env_steps, stats.learner_steps))
        if now >= self.deadline:
            self.config.steps = min(self.config.steps, stats.env_steps)
        return stats

    def stop(self) -> None:
        self.timings["learner"] = ray.get(self.learner.bench_timings.remote(), timeout=60)
        self.timings["workers"] = []
        for worker in self.workers.values():
            with contextlib.suppress(ray.exceptions.RayError):
                self.timings["workers"].append(ray.get(worker.bench_timings.remote(), timeout=30))
        super().stop()


def _rates(trace: list[tuple[float, int, int]]) -> dict[str, float]:
    """Inserted env steps/s and learner updates/s after the warm-up."""
    t0 = trace[0][0] + WARMUP_S
    window = [p for p in trace if p[0] >= t0] or trace
    (ta, sa, ua), (tb, sb, ub) = window[0], window[-1]
    dt = max(tb - ta, 1e-9)
    return {
        "window_s": round(dt, 1),
        "env_steps_per_s": round((sb - sa) / dt, 1),
        "learner_updates_per_s": round((ub - ua) / dt, 2),
    }


def _where_time_goes(t: dict[str, Any], rates: dict[str, float]) -> dict[str, Any]:
    lt = t["learner"]
    n = max(1, lt.get("update_n", 0))
    publishes = max(1, lt.get("_publish_n", 0))
    out: dict[str, Any] = {
        "learner_sample_ms": round(1000 * lt.get("sample", 0.0) / max(1, lt.get("sample_n", 0)), 2),
        "learner_update_ms": round(1000 * lt.get("update", 0.0) / n, 2),
        "learner_update_cpu_ms": round(1000 * lt.get("update_cpu", 0.0) / n, 2),
        "learner_step_ms": round(1000 * lt.get("_update_once", 0.0) / n, 2),
        "learner_publish_ms": round(1000 * lt.get("_publish", 0.0) / publishes, 2),
        # After the warm-up: updates/s x the time of one (the share of the whole run would
        # count the start-up before the first batch as idle).
        "learner_busy_frac": round(
            rates["learner_updates_per_s"] * lt.get("_update_once", 0.0) / n, 3
        ),
        "insert_wait_s_learner_side": round(lt.get("await_insert", 0.0), 2),
    }
    workers = []
    for w in t["workers"]:
        collect = max(w.get("collect", 0.0), 1e-9)
        step, pull = w.get("step", 0.0), w.get("_pull", 0.0)
        workers.append(
            {
                "collect_s": round(collect, 1),
                "stepping_frac": round(step / collect, 3),
                "pull_frac": round(pull / collect, 3),
                "insert_and_rpc_frac": round(max(0.0, collect - step - pull) / collect, 3),
                "ms_per_actor_step": round(1000 * step / max(1, w.get("step_n", 0)), 2),
            }
        )
    out["workers"] = workers
    return out


def run_cell(
    map_name: str,
    spi: float,
    actors: int,
    ranks: int,
    threads: int,
    envs: int,
    seconds: float,
    root: Path,
) -> dict[str, Any]:
    sets = {
        "steps": 10**9,
        "learner_ranks": ranks,
        "learner_unroll_threads": threads,
        "samples_per_insert": spi,
        "num_envs": envs,
        "eval_interval": 10**9,  # one greedy eval at the start and one at the end only
        "eval_episodes": 2,
        "log_interval": 5_000,
        "checkpoint_interval": 10**9,
    }
    config = build_config(map_name, map_preset(map_name), sets=sets)
    name = f"tp-{map_name}-spi{spi:g}-a{actors}-r{ranks}-t{threads}"
    options = DistributedOptions(actors=actors, run=name)
    load = os.getloadavg()[0]
    bench = BenchLearner(config, options, seconds)
    spec = env_spec(config.map, **config.env_options())
    final = TrainingLoop(config, spec, bench, root / name, name, _null_sink, quiet=True).run()
    rates = _rates(bench.trace)
    return {
        "map": map_name,
        "samples_per_insert": spi,
        "actors": actors,
        "learner_ranks": ranks,
        "learner_threads": threads,
        "envs_per_actor": envs,
        "load_avg_1m_before": round(load, 2),
        **rates,
        "env_steps": final["env_steps"],
        "learner_steps": final["learner_steps"],
        "samples_per_insert_actual": round(final["samples_per_insert"], 2),
        "policy_lag": round(final.get("policy_lag", float("nan")), 2),
        "mean_episode_len": round(final["env_steps"] / max(1, final["episodes"]), 1),
        **_where_time_goes(bench.timings, rates),
    }


def _null_sink(ckpt: Checkpoint) -> str:
    return "not-saved"


def plot(cells: list[dict[str, Any]], out: Path) -> None:
    """Env steps/s per cell, grouped by map, so the 1- vs 2-actor and SPI effects are visible."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    maps = list(dict.fromkeys(c["map"] for c in cells))
    key = ("samples_per_insert", "actors", "learner_ranks", "learner_threads")
    series = sorted({tuple(c.get(k, 1) for k in key) for c in cells})
    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / max(1, len(series))
    for i, (spi, actors, ranks, threads) in enumerate(series):
        ys = [
            next(
                (
                    c["env_steps_per_s"]
                    for c in cells
                    if c["map"] == m
                    and tuple(c.get(k, 1) for k in key) == (spi, actors, ranks, threads)
                ),
                0,
            )
            for m in maps
        ]
        xs = [j + i * width for j in range(len(maps))]
        spi_text = "unlimited" if spi <= 0 else f"{spi:g}"
        label = f"SPI {spi_text}, {actors} actor(s), {ranks} rank(s), {threads} thread(s)"
        ax.bar(xs, ys, width, label=label)
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(maps))], maps)
    ax.set_ylabel("inserted env steps / s")
    ax.set_yscale("log")
    ax.set_title("Distributed throughput (2-core machine, local Ray)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--maps", nargs="+", default=["3m", "3s5z", "corridor"])
    p.add_argument("--spi", nargs="+", type=float, default=[32.0, 0.0])
    p.add_argument("--actors", nargs="+", type=int, default=[1, 2])
    p.add_argument("--learner-ranks", nargs="+", type=int, default=[1])
    p.add_argument(
        "--learner-threads",
        nargs="+",
        type=int,
        default=[2],
        help="learner_unroll_threads (a rank count above 1 makes it 1)",
    )
    p.add_argument("--envs", type=int, default=32, help="envs per actor (rode bench actor's B)")
    p.add_argument("--seconds", type=float, default=50.0, help="wall time per cell")
    p.add_argument("--out", default=str(RESULTS / "throughput.json"))
    args = p.parse_args(argv)
    connect_ray(None)
    started = time.perf_counter()
    cells = []
    with tempfile.TemporaryDirectory(prefix="rode-tp-") as tmp:
        # Ranks run one thread each (as the driver runs them: a core per rank).
        grid = dict.fromkeys(
            (m, spi, actors, ranks, 1 if ranks > 1 else threads)
            for m, spi, actors, ranks, threads in itertools.product(
                args.maps, args.spi, args.actors, args.learner_ranks, args.learner_threads
            )
        )
        for map_name, spi, actors, ranks, threads in grid:
            cell = run_cell(
                map_name, spi, actors, ranks, threads, args.envs, args.seconds, Path(tmp)
            )
            print(json.dumps(cell), file=sys.stderr, flush=True)
            cells.append(cell)
    result = {
        "command": "python benchmarks/throughput.py " + " ".join(argv or sys.argv[1:]),
        "cpus": os.cpu_count(),
        "seconds_per_cell": args.seconds,
        "warmup_s_excluded": WARMUP_S,
        "total_s": round(time.perf_counter() - started, 1),
        "cells": cells,
    }
    save_result(result, args.out, lambda png: plot(cells, png))
    ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
