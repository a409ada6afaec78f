"""RLlib's PPO on skirmish beside our QMIX and RODE: a baseline from a library we did not write.

    .venv/bin/python benchmarks/rllib_peer.py --hours 2    # 3 maps x 1M steps, 2 h at a time
    .venv/bin/python benchmarks/rllib_peer.py --steps 20000 --maps 3m --run-root /tmp/peer

RLlib's new API stack trains one PPO policy shared by every agent, on
``rode.envs.rllib.SkirmishMultiAgentEnv`` with the one-hot agent id appended to each
observation and RLlib's ``ActionMaskingTorchRLModule`` masking unavailable actions: the MAPPO
setting (Yu et al. 2022, "The Surprising Effectiveness of PPO in Cooperative Multi-Agent
Games"). Every map gets the env-step budget of our runs (``--steps``, 1M as in
``benchmarks/reproduce.py``'s grids), and the greedy win rate on ``--eval-episodes`` test
battles (argmax of the masked logits, ``battle_won`` from the env's infos; our runs' 32) is
measured once training passes 20%, 50% and 100% of it: 200K, 500K and 1M at the default.
Env steps/s count training only (sampling and learning, not the evaluations).

A run lives in ``benchmarks/queue/rllib_peer/ppo-<map>-s<seed>/`` (``--run-root``), checkpointed
after every iteration, so ``--hours H`` stops the whole job after H hours and the same command
continues it, on this machine or another; a run continued with other settings is refused
(exit 2). Each sitting is recorded with its CPU, 1-minute load average and env steps/s:
compare speeds within one sitting on one machine, not across them.

Defaults are MAPPO's SMAC settings, each an argument: lr 5e-4, gamma 0.99, GAE lambda 0.95,
clip 0.2, entropy 0.01, gradient clip 10, 3,200 env steps per update (MAPPO's 8 rollout
threads x 400 steps; here 8 envs in one process), 15 epochs on the easy maps and 5 on the
hard and super-hard ones (MAPPO's per-map choice), actor and critic each an MLP of two 64-unit
ReLU layers. Where this differs from MAPPO, and why:

- MLP, not MAPPO's GRU: RLlib's recurrent option is an LSTM trained on fixed-length chunks, a
  different model again, at several times the CPU cost of the MLP;
- the critic sees the actor's input (local observation and agent id), not the global state:
  RLlib's action-masking module has no centralised critic, so this is MAPPO's parameter
  sharing with independent critics (IPPO, which the MAPPO paper reports close to MAPPO on most
  SMAC maps); ``SkirmishMultiAgentEnv.state()`` is there for a critic that wants it;
- no value normalisation (PopArt) and no death masking: RLlib's PPO has neither, and a dead
  unit here leaves the episode rather than sending zeros;
- no clip on the value loss: RLlib's ``vf_clip_param`` (default 10) clamps the squared error,
  which zeroes the critic's gradient wherever its error is above 3.2, on returns of up to 20
  here; MAPPO uses a Huber loss on normalised values instead. On 3m, seed 0, RLlib's default
  won 0.53 / 0.47 / 0.50 of the tests at 200K / 500K / 1M, no clip 0.78 at 200K
  (``--vf-clip 10`` is RLlib's default again);
- n_agents minibatches an epoch where MAPPO takes one: RLlib counts
  ``train_batch_size_per_learner`` in env steps but ``minibatch_size`` in agent steps (capped
  at the train batch), so a 3,200-env-step batch is split into minibatches of 3,200 agent
  steps, n_agents times MAPPO's SGD steps an epoch (``--minibatches 0``, the default). MAPPO's
  way is ``--minibatches 1``: steps counted by agent (``count_steps_by="agent_steps"``), the
  batch ``--batch`` x n_agents agent steps, split into that many minibatches (MAPPO's
  ``num_mini_batch``). It learned more slowly: on 2s3z, seed 0, 0.03 / 0.31 / 0.50 of the tests
  at 200K / 500K / 1M against 0.38 / 0.72 / 0.56 (``benchmarks/queue/rllib_peer_mappo_batch/``,
  ``--minibatches 1 --run-root`` there).

Our figures are read from the run dirs of ``benchmarks/reproduce.py``'s grids (``OURS``: QMIX
from ``benchmark`` and ``easy``; RODE as it runs now from ``authors``; the first reproduction's
RODE, the paper's outlier rule, from ``benchmark`` and ``easy``), medians over 3 seeds at the
same env steps; their speeds come from other sittings and machines, so compare those with
care. No grid ran 3m, so its rows have no figures of ours.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import services.distributed  # noqa: F401  (sets RAY_AUTH_MODE before ray is imported)

# isort: split
import numpy as np
import ray
import torch
from reproduce import QUEUE, _wall_seconds
from results_io import cpu_name, save_result

from rode.envs.rllib import SkirmishMultiAgentEnv, register_skirmish_envs
from rode.envs.skirmish import get_map
from rode.evaluation import EVAL_SEED_OFFSET

RESULTS = Path(__file__).resolve().parent / "results"
MAPS = ("3m", "2s3z", "3s5z_vs_3s6z")
FRACTIONS = (0.2, 0.5, 1.0)  # of --steps: 200K, 500K, 1M at the default
# Our rows: reproduce.py's runs named <prefix>-<map>-s<seed>, one label for a set of prefixes.
# RODE as it runs by default now (the authors grid) apart from the first reproduction's RODE.
OURS = {
    "QMIX": ("benchmark/benchmark-qmix", "easy/easy-qmix"),
    "RODE": ("authors/authors-rode",),
    "RODE, paper's rule": ("benchmark/benchmark-rode", "easy/easy-rode"),
}
POLICY = "shared"
RUNS = QUEUE / "rllib_peer"
PROGRESS_S = 60.0  # a progress line at most this often


def mappo_epochs(map_name: str) -> int:
    """MAPPO's PPO epochs: 15 on SMAC's easy maps, 5 on the hard and super-hard ones."""
    return 15 if get_map(map_name).difficulty == "easy" else 5


def ppo_config(args: argparse.Namespace, map_name: str, seed: int) -> Any:
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.rllib.examples.rl_modules.classes.action_masking_rlm import (
        ActionMaskingTorchRLModule,
    )

    module = RLModuleSpec(
        module_class=ActionMaskingTorchRLModule,
        model_config={
            "fcnet_hiddens": [args.hidden] * args.layers,
            "fcnet_activation": "relu",
            "vf_share_layers": False,
        },
    )
    if args.minibatches:  # MAPPO's: counted in agent steps, split evenly
        agent_steps = args.batch * get_map(map_name).n_agents
        batch = {"train": agent_steps, "minibatch": agent_steps // args.minibatches}
    else:  # RLlib's: the train batch in env steps, minibatches of as many agent steps
        batch = {"train": args.batch, "minibatch": args.batch}
    return (
        PPOConfig()
        .environment(f"skirmish/{map_name}", env_config={"agent_id_input": True})
        .env_runners(num_env_runners=0, num_envs_per_env_runner=args.envs)
        .multi_agent(
            policies={POLICY},
            policy_mapping_fn=lambda agent, episode, **kw: POLICY,
            count_steps_by="agent_steps" if args.minibatches else "env_steps",
        )
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={POLICY: module}))
        .training(
            lr=args.lr,
            gamma=args.gamma,
            lambda_=args.gae_lambda,
            clip_param=args.clip,
            entropy_coeff=args.entropy,
            grad_clip=args.grad_clip,
            vf_clip_param=args.vf_clip or float("inf"),
            train_batch_size_per_learner=batch["train"],
            minibatch_size=batch["minibatch"],
            num_epochs=args.epochs or mappo_epochs(map_name),
        )
        .debugging(seed=seed, log_level="ERROR")
    )


def greedy_test(module: Any, map_name: str, episodes: int, seed: int) -> dict[str, float]:
    """Win rate and mean return of the argmax policy over ``episodes`` fresh battles."""
    from ray.rllib.core.columns import Columns

    env = SkirmishMultiAgentEnv({"map_name": map_name, "agent_id_input": True})
    wins, returns = 0, []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        total, ended = 0.0, False
        while not ended:
            agents = env.agents
            batch = {
                Columns.OBS: {
                    key: torch.as_tensor(np.stack([obs[a][key] for a in agents]))
                    for key in ("observations", "action_mask")
                }
            }
            with torch.no_grad():
                logits = module.forward_inference(batch)[Columns.ACTION_DIST_INPUTS]
            obs, rewards, terms, truncs, infos = env.step(
                dict(zip(agents, logits.argmax(-1).tolist(), strict=True))
            )
            total += next(iter(rewards.values()), 0.0)  # the team reward, the same for all
            ended = terms["__all__"] or truncs["__all__"]
        wins += any(info.get("battle_won", False) for info in infos.values())
        returns.append(total)
    env.close()
    return {"win_rate": wins / episodes, "return_mean": round(float(np.mean(returns)), 3)}


class OtherSettings(Exception):
    """A run dir continued with settings other than its own."""


def run_dir(root: Path, map_name: str, seed: int) -> Path:
    return root.resolve() / f"ppo-{map_name}-s{seed}"  # RLlib reads absolute paths only


def train_one(
    args: argparse.Namespace, map_name: str, seed: int, deadline: float
) -> dict[str, Any] | None:
    """One PPO run to ``args.steps`` env steps, tested greedily at each milestone, continued
    from its run dir; None when ``deadline`` (perf_counter) comes first, after a checkpoint.

    A run's ``resume/`` is RLlib's checkpoint (module, optimizer, connectors, counters) with
    ``progress.json`` inside it, so the two are always from the same iteration; a resumed run
    is not bit-for-bit an unbroken one (the envs' random streams start again)."""
    out = run_dir(Path(args.run_root), map_name, seed)
    settings, resume, done = _settings(args), out / "resume", out / "result.json"
    if done.exists():
        return _same_settings(out, json.loads(done.read_text()), settings)
    progress: dict[str, Any] = (
        _same_settings(out, json.loads((resume / "progress.json").read_text()), settings)
        if resume.exists()
        else {"env_steps": 0, "eval_s": 0.0, "curve": [], "at": {}, "settings": settings}
    )
    milestones = [round(args.steps * f) for f in FRACTIONS]
    sitting = {
        "cpu": cpu_name(),
        "load_avg_1m_before": round(os.getloadavg()[0], 2),
        "env_steps_from": progress["env_steps"],
        "env_steps_to": progress["env_steps"],
        "train_s": 0.0,
    }
    progress.setdefault("sittings", []).append(sitting)
    out.mkdir(parents=True, exist_ok=True)
    algo = ppo_config(args, map_name, seed).build_algo()
    shown = time.perf_counter()
    try:
        if resume.exists():
            algo.restore_from_path(str(resume))
        while len(progress["at"]) < len(milestones):
            t0 = time.perf_counter()
            result = algo.train()
            sitting["train_s"] += time.perf_counter() - t0
            env_steps = int(result["env_runners"]["num_env_steps_sampled_lifetime"])
            progress["env_steps"] = sitting["env_steps_to"] = env_steps
            passed = [m for m in milestones if m <= env_steps and str(m) not in progress["at"]]
            if passed:
                t0 = time.perf_counter()
                test = greedy_test(
                    algo.get_module(POLICY), map_name, args.eval_episodes, seed + EVAL_SEED_OFFSET
                )
                progress["eval_s"] += time.perf_counter() - t0
                point = {"env_steps": env_steps, **test}
                progress["curve"].append(point)
                progress["at"] |= {str(m): point for m in passed}
                print(json.dumps({"map": map_name, "seed": seed, **point}), file=sys.stderr)
            _checkpoint(algo, resume, progress)
            if time.perf_counter() > deadline and len(progress["at"]) < len(milestones):
                return None
            if time.perf_counter() - shown > PROGRESS_S:
                shown = time.perf_counter()
                rate = (env_steps - sitting["env_steps_from"]) / sitting["train_s"]
                last = progress["curve"][-1]["win_rate"] if progress["curve"] else None
                print(
                    f"ppo {map_name} s{seed} | steps {env_steps:,}/{args.steps:,} | "
                    f"{rate:,.0f} steps/s | test win {_cell(last, '.2f')}",
                    file=sys.stderr,
                )
    finally:
        algo.stop()
    train_s = sum(s["train_s"] for s in progress["sittings"])
    run = {
        "map": map_name,
        "seed": seed,
        "epochs": args.epochs or mappo_epochs(map_name),
        "env_steps": progress["env_steps"],
        "train_wall_s": round(train_s, 1),
        "eval_wall_s": round(progress["eval_s"], 1),
        "env_steps_per_s": round(progress["env_steps"] / train_s, 1),
        "sittings": [
            {
                **s,
                "env_steps_per_s": round(
                    (s["env_steps_to"] - s["env_steps_from"]) / s["train_s"], 1
                ),
            }
            for s in progress["sittings"]
            if s["train_s"] > 0
        ],
        "test_win_at": {m: p["win_rate"] for m, p in progress["at"].items()},
        "curve": progress["curve"],
        "settings": settings,
    }
    done.write_text(json.dumps(run, indent=1))
    shutil.rmtree(resume)  # nothing reads a finished run's checkpoint; the repo stays light
    return run


def _same_settings(out: Path, saved: dict[str, Any], settings: dict[str, Any]) -> dict[str, Any]:
    """``saved`` (a run's progress or result), or OtherSettings if it was trained otherwise."""
    if saved["settings"] != settings:
        raise OtherSettings(
            f"{out} was trained with other settings ({saved['settings']}): pass the same"
            " ones, or another --run-root"
        )
    return saved


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    """What a run's result depends on: a run is continued only with the same."""
    skip = ("maps", "seeds", "out", "run_root", "hours", "threads")
    return {k: v for k, v in vars(args).items() if k not in skip}


def _checkpoint(algo: Any, resume: Path, progress: dict[str, Any]) -> None:
    """RLlib's state and ``progress`` into ``resume``, swapped in whole: a kill at any point
    leaves the last checkpoint or this one."""
    fresh, old = resume.with_name("resume.new"), resume.with_name("resume.old")
    shutil.rmtree(fresh, ignore_errors=True)
    algo.save_to_path(str(fresh))
    (fresh / "progress.json").write_text(json.dumps(progress, indent=1))
    shutil.rmtree(old, ignore_errors=True)
    if resume.exists():
        resume.rename(old)
    fresh.rename(resume)
    shutil.rmtree(old, ignore_errors=True)


def _win_at(tests: list[tuple[int, float]], step: int) -> float | None:
    """The latest test at or before ``step``, where the run got that far."""
    before = [w for s, w in tests if s <= step]
    return before[-1] if before and tests[-1][0] >= step else None


def our_figures(maps: list[str], milestones: list[int]) -> dict[str, dict[str, Any]]:
    """Per map and OURS label: median test win at each milestone and median env steps/s."""
    out: dict[str, dict[str, Any]] = {}
    for map_name in maps:
        for label, prefixes in OURS.items():
            found = [
                _our_run(d)
                for prefix in prefixes
                for d in sorted(QUEUE.glob(f"{prefix}-{map_name}-s*"))
                if d.name.rsplit("-s", 1)[1].isdigit() and (d / "metrics.jsonl").exists()
            ]
            if found:
                out.setdefault(map_name, {})[label] = {
                    "runs": [str(d.relative_to(QUEUE)) for d, _, _ in found],
                    "test_win_at": {
                        str(m): _median(
                            [_win_at(tests, m) if tests else None for _, tests, _ in found]
                        )
                        for m in milestones
                    },
                    "env_steps_per_s": _median([speed for _, _, speed in found]),
                }
    return out


def _our_run(run: Path) -> tuple[Path, list[tuple[int, float]], float | None]:
    """A run dir's tests (env steps, win rate) and its env steps/s over its logged wall time."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    tests = [
        (int(r["env_steps"]), float(r["test_battle_won_mean"]))
        for r in rows
        if r.get("test_battle_won_mean") is not None
    ]
    wall = _wall_seconds(rows)
    return run, tests, rows[-1]["env_steps"] / wall if wall else None


def _median(values: list[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return round(statistics.median(known), 4) if known else None


def table(
    runs: list[dict[str, Any]], ours: dict[str, dict[str, Any]], milestones: list[int]
) -> str:
    """Markdown: RLlib PPO (median over seeds) beside our QMIX and RODE, per map."""
    heads = [f"win at {m / 1e6:g}M" if m >= 10**6 else f"win at {m // 1000}K" for m in milestones]
    lines = [
        "| map | algorithm | " + " | ".join(heads) + " | env steps/s |",
        "|---|---|" + "---|" * (len(heads) + 1),
    ]
    for map_name in dict.fromkeys(r["map"] for r in runs):
        mine = [r for r in runs if r["map"] == map_name]
        rows = {
            "RLlib PPO": {
                "test_win_at": {
                    str(m): _median([r["test_win_at"].get(str(m)) for r in mine])
                    for m in milestones
                },
                "env_steps_per_s": _median([r["env_steps_per_s"] for r in mine]),
            },
            **ours.get(map_name, {}),
        }
        for name in ("RLlib PPO", *OURS):
            f = rows.get(name, {})
            cells = [_cell(f.get("test_win_at", {}).get(str(m)), ".2f") for m in milestones]
            speed = _cell(f.get("env_steps_per_s"), ",.0f")
            lines.append(f"| {map_name} | {name} | " + " | ".join(cells) + f" | {speed} |")
    return "\n".join(lines)


def _cell(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def plot(runs: list[dict[str, Any]], ours: dict[str, dict[str, Any]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    maps = list(dict.fromkeys(r["map"] for r in runs))
    fig, axes = plt.subplots(1, len(maps), figsize=(4.5 * len(maps), 3.5), squeeze=False)
    for ax, map_name in zip(axes[0], maps, strict=True):
        for r in (r for r in runs if r["map"] == map_name):
            points = [(p["env_steps"], p["win_rate"]) for p in r["curve"]]
            ax.plot(*zip(*points, strict=True), "o-", label=f"RLlib PPO s{r['seed']}")
        for label, f in ours.get(map_name, {}).items():
            points = [(int(m), w) for m, w in f["test_win_at"].items() if w is not None]
            if points:
                color = f"C{1 + list(OURS).index(label)}"  # one colour a label on every panel
                ax.plot(*zip(*points, strict=True), "s--", color=color, label=f"{label} (median)")
        ax.set_title(map_name)
        ax.set_xlabel("env steps")
        ax.set_ylim(-0.05, 1.05)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("test win rate (greedy)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--maps", nargs="+", default=list(MAPS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--steps", type=int, default=1_000_000, help="env steps per run")
    p.add_argument("--eval-episodes", type=int, default=32)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--gae-lambda", type=float, default=0.95)
    p.add_argument("--clip", type=float, default=0.2)
    p.add_argument("--entropy", type=float, default=0.01)
    p.add_argument("--grad-clip", type=float, default=10.0)
    p.add_argument("--vf-clip", type=float, default=0.0, help="RLlib's vf_clip_param; 0: none")
    p.add_argument("--epochs", type=int, default=0, help="0: MAPPO's (15 easy, 5 hard maps)")
    p.add_argument("--batch", type=int, default=3200, help="env steps per update")
    p.add_argument(
        "--minibatches",
        type=int,
        default=0,
        help="per epoch of a batch counted in agent steps (MAPPO: 1); 0: RLlib's counting",
    )
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--layers", type=int, default=2)
    p.add_argument("--envs", type=int, default=8, help="envs stepped together")
    p.add_argument("--threads", type=int, default=1, help="torch threads (our runs use 1)")
    p.add_argument("--out", default=str(RESULTS / "rllib_peer.json"))
    p.add_argument("--run-root", default=str(RUNS), help="one resumable dir per map and seed")
    p.add_argument("--hours", type=float, default=0.0, help="stop (resumably) after; 0: never")
    return p


def main(argv: list[str] | None = None) -> int:
    args = main_parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    started_ray = not ray.is_initialized()
    if started_ray:
        ray.init(include_dashboard=False, log_to_driver=False)
    try:
        return run_all(args, argv)
    except OtherSettings as exc:
        print(exc, file=sys.stderr)
        return 2
    finally:
        if started_ray:
            ray.shutdown()


def run_all(args: argparse.Namespace, argv: list[str] | None) -> int:
    """Every map and seed, continued where its run dir stopped; the table once all are done."""
    register_skirmish_envs()
    milestones = [round(args.steps * f) for f in FRACTIONS]
    deadline = time.perf_counter() + args.hours * 3600 if args.hours else float("inf")
    runs = []
    for map_name, seed in ((m, s) for m in args.maps for s in args.seeds):
        if (run := train_one(args, map_name, seed, deadline)) is None:
            left = len(args.maps) * len(args.seeds) - len(runs)
            print(
                f"--hours {args.hours} spent: {left} runs to go; the same command continues "
                f"them from {args.run_root}",
                file=sys.stderr,
            )
            return 0
        runs.append(run)
    ours = our_figures(args.maps, milestones)
    result = {
        "command": "python benchmarks/rllib_peer.py " + " ".join(argv or sys.argv[1:]),
        "ray": ray.__version__,
        "torch": torch.__version__,
        "settings": _settings(args),
        "milestones": milestones,
        "runs": runs,
        "ours": ours,
        "table": table(runs, ours, milestones),
    }
    print(result["table"], file=sys.stderr)
    save_result(result, args.out, lambda png: plot(runs, ours, png))
    return 0


if __name__ == "__main__":
    sys.exit(main())
