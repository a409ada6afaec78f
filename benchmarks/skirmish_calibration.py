"""Calibrate the skirmish maps: win rates of a random and a scripted focus-fire policy.

Each policy plays exactly one episode in each of ``--episodes`` parallel envs (so short
episodes are not over-counted). The difficulty classes should mean something: random near 0%
everywhere, focus-fire winning most easy maps and few super-hard ones.

    python benchmarks/skirmish_calibration.py             # calibration table (JSON + markdown)
    python benchmarks/skirmish_calibration.py --bench     # rode bench env figures for all maps

Results go to ``benchmarks/results/skirmish/``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from rode.envs.skirmish import MAPS, make_batched
from rode.envs.skirmish.policies import focus_fire, random_legal

OUT = Path(__file__).resolve().parent / "results" / "skirmish"


def play(map_name: str, policy: str, episodes: int, seed: int) -> dict[str, float]:
    """One episode per env; returns win rate, mean return and mean length."""
    env = make_batched(map_name, episodes, seed)
    rng = np.random.default_rng(seed)
    sb = env.reset()
    finished = np.zeros(episodes, dtype=bool)
    won = np.zeros(episodes, dtype=bool)
    ret = np.zeros(episodes)
    length = np.zeros(episodes)
    while not finished.all():
        random_turn = policy == "random"
        sb = env.step(random_legal(sb.avail, rng) if random_turn else focus_fire(env, sb.avail))
        live = ~finished
        ret += sb.reward * live
        length += live
        now = sb.done & live
        won |= now & sb.battle_won
        finished |= now
    return {
        "win_rate": float(won.mean()),
        "mean_return": float(ret.mean()),
        "mean_length": float(length.mean()),
    }


def calibrate(episodes: int, seed: int, maps: list[str]) -> list[dict]:
    rows = []
    for name in maps:
        t0 = time.perf_counter()
        r = play(name, "random", episodes, seed)
        f = play(name, "focus_fire", episodes, seed + 1)
        rows.append(
            {
                "map": name,
                "class": MAPS[name].difficulty,
                "episodes": episodes,
                "random_win_rate": r["win_rate"],
                "random_return": round(r["mean_return"], 2),
                "focus_fire_win_rate": f["win_rate"],
                "focus_fire_return": round(f["mean_return"], 2),
                "focus_fire_length": round(f["mean_length"], 1),
                "seconds": round(time.perf_counter() - t0, 1),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


def calibration_markdown(rows: list[dict]) -> str:
    lines = [
        "| map | class | random win % | random return | focus-fire win % | focus-fire return |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['map']} | {r['class']} | {100 * r['random_win_rate']:.0f} | "
            f"{r['random_return']:.1f} | {100 * r['focus_fire_win_rate']:.0f} | "
            f"{r['focus_fire_return']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def bench(batch: int, steps: int, seed: int, maps: list[str]) -> list[dict]:
    from services.bench.env import bench_env

    rows = []
    for name in maps:
        rows.append(bench_env(name, batch, steps, seed))
        print(json.dumps(rows[-1]), flush=True)
    return rows


def bench_markdown(rows: list[dict]) -> str:
    lines = [
        "| map | agents | batch | env steps/s | agent steps/s |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['map']} | {r['n_agents']} | {r['batch']} | {r['env_steps_per_s']:.0f} | "
            f"{r['agent_steps_per_s']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--maps", nargs="*", default=list(MAPS))
    ap.add_argument("--bench", action="store_true", help="measure env steps/s instead")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.bench:
        rows = bench(args.batch, args.steps, args.seed, args.maps)
        (args.out / "bench_env.json").write_text(json.dumps(rows, indent=2) + "\n")
        (args.out / "bench_env.md").write_text(bench_markdown(rows))
        print(bench_markdown(rows))
    else:
        rows = calibrate(args.episodes, args.seed, args.maps)
        (args.out / "calibration.json").write_text(json.dumps(rows, indent=2) + "\n")
        (args.out / "calibration.md").write_text(calibration_markdown(rows))
        print(calibration_markdown(rows))


if __name__ == "__main__":
    main()
