"""Reproduce the paper on skirmish: the grids' progress, then the figures.

    rode sweep benchmarks/sweeps/EXP.yaml --hours H --parallel 2   # run or continue a grid
    python benchmarks/reproduce.py list [EXP ...]        # each run: env steps done / budget
    python benchmarks/reproduce.py report EXP ...        # JSON + PNG into benchmarks/results/
    python benchmarks/reproduce.py values EXP ... [--every-version]  # Q_tot against the return

``--root DIR``, ``--registry URL`` and ``--artifacts URI`` (before the verb) read run dirs,
checkpoints and their blobs elsewhere (benchmarks/README.md).

Each experiment is a sweep spec, ``benchmarks/sweeps/<exp>.yaml``, whose trials train in
committed run dirs: ``benchmarks/queue/<exp>/<run>`` is kept in git (metrics.jsonl, run.json,
role_fits.jsonl; logs and PNGs are ignored), with the run's latest checkpoint in ``resume/``
until it has logged its budget; its final checkpoint goes to the file registry
``runs/reproduce/registry``. ``rode sweep`` (``services/sweep``) trains them: each trial is a
``rode train --local`` run that continues from its ``resume/`` on whatever machine, skips a run
at its budget, and stops with a checkpoint at the ``--hours`` deadline, so the same command
continues the grid in a later session. This script reads those run dirs; it once trained them
too, with a queue of its own, which the sweep specs replaced.

Experiments (issue 7; paper sections 4.1-4.3 and appendix D), each spec's header says more:
  repr        action representations at t_e=50K on 4 maps, 3 seeds (ARI of attack clusters)
  benchmark   RODE vs QMIX, 1M steps, the five hard and super-hard maps, 3 seeds
  vdn         VDN on the same maps and budget, reported beside the benchmark's runs
  easy        RODE, QMIX, VDN on the easy maps 2s3z and 3s5z
  ablation    full/random spaces, no action representations, both; two super-hard maps (+ QMIX)
  td_lambda   TD(lambda) on 6h_vs_8z beside the benchmark's 1-step runs
  interval    role interval c in {3, 5, 7} on 3s_vs_5z
  outliers    RODE with outlier_rule=grow_k against the paper's rule, 5m_vs_6m and 3s5z_vs_3s6z
  transfer    RODE on corridor with fixed-size observations, for zero-shot corridor_2x/3x
  authors     (issue 51) RODE with the released code's cluster rule and epsilon reset on four
              maps, 3 seeds, beside QMIX; on corridor also each choice alone (one seed)
  authors_transfer  the transfer run again with those choices, for zero-shot corridor_2x/3x
  baselines   (issue 57) QPLEX, RODE+QPLEX, ROMA and HSD on three super-hard maps, 3 seeds,
              beside RODE as its authors ran it, QMIX and VDN

The grids of issue 7 ran before skirmish maps defaulted to the released code's choices: their
RODE runs used the paper's rule without the reset (each run.json holds its config).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rode.analysis import attack_type_ari, moves_attacks_ari  # noqa: E402
from rode.config import Algo, OutlierRule, keeps_algo_preset  # noqa: E402
from rode.envs.registry import skirmish_map_name  # noqa: E402
from rode.envs.skirmish import get_map  # noqa: E402
from rode.envs.skirmish.batched import action_kinds  # noqa: E402
from rode.plots import plot_value_estimates  # noqa: E402
from rode.role_action_spaces import fit_role_action_spaces  # noqa: E402
from services.registry import Registry, RegistryError, open_registry  # noqa: E402
from services.sweep.spec import RUN_KEY, SweepSpec, load_spec  # noqa: E402
from services.sweep.storage import RESUME, kept_steps, run_dir_steps  # noqa: E402

QUEUE = ROOT / "benchmarks" / "queue"
SWEEPS = ROOT / "benchmarks" / "sweeps"
REGISTRY = f"file://{ROOT / 'runs' / 'reproduce' / 'registry'}"
RESULTS = ROOT / "benchmarks" / "results" / "reproduce"
RODE = str(ROOT / ".venv" / "bin" / "rode")
MILESTONES = (200_000, 300_000, 500_000)  # env steps at which reports quote the test win rate
# Speeds for the run-hours estimate count from here: past t_e, where a long run spends its time
# (the forward-model phase before it is slower, and the repr runs measure nothing else).
SPEED_FROM = 100_000
SOLVED = 0.9  # the test win rate whose first crossing measures sample efficiency
WIN_AT_HEADS = tuple(f"win at {m // 1000}K" for m in MILESTONES)
# Reports also average the tests in (400K, 500K], the first pass's last 100K: one test of one
# seed swings by 0.3 between evaluations there, the mean of ten moves far less.
MEAN_WINDOW = (400_000, 500_000)
WINDOW_HEAD = f"mean win {MEAN_WINDOW[0] // 1000}-{MEAN_WINDOW[1] // 1000}K"
# And the tests in the last 100K of the run's budget: where a 1M run ended, as steadily.
LAST = 100_000
LAST_HEAD = f"mean win, last {LAST // 1000}K"
SOLVED_HEAD = f"first win >= {SOLVED}"
TRANSFER_TARGETS = ("corridor_2x", "corridor_3x")
EVAL_EPISODES = 32  # greedy episodes of a transfer or values evaluation
GRIDS = (
    "repr",
    "benchmark",
    "vdn",
    "easy",
    "ablation",
    "td_lambda",
    "interval",
    "outliers",
    "transfer",
    "authors",
    "authors_transfer",
    "baselines",
    "first_ports",
    "baselines_seeds",
)
# A run's identity is its run dir; these of its trial's values the Run has fields for.
_OWN_FIELDS = (RUN_KEY, "map", "algo", "seed", "ablation", "steps")


@dataclass(frozen=True)
class Run:
    """One trial of an experiment's sweep spec: its run dir ``<root>/<path>`` and its config."""

    path: str  # <exp>/<name>
    map: str
    algo: str
    seed: int
    steps: int
    ablation: str = "none"
    sets: tuple[str, ...] = ()  # its other values than the Run's fields, as KEY=VALUE
    keep_checkpoint: bool = False  # resume/ stays once done (the transfer run is evaluated)

    @property
    def exp(self) -> str:
        return self.path.split("/")[0]

    @property
    def name(self) -> str:
        return self.path.rsplit("/", 1)[-1]


def _text(value: object) -> str:
    """A value as ``--set`` writes it (YAML's true as true, not True)."""
    return value if isinstance(value, str) else json.dumps(value)


def spec_runs(spec: SweepSpec) -> list[Run]:
    """A sweep spec's trials as runs, in the spec's order."""
    runs = []
    for point in spec.points():
        config = spec.config(point)
        sets = tuple(f"{k}={_text(v)}" for k, v in point.items() if k not in _OWN_FIELDS)
        runs.append(
            Run(
                spec.run_path(point),
                config.map,
                str(config.algo),
                config.seed,
                config.steps,
                str(config.ablation),
                sets,
                spec.keep_resume,
            )
        )
    return runs


EXPERIMENTS: dict[str, list[Run]] = {g: spec_runs(load_spec(SWEEPS / f"{g}.yaml")) for g in GRIDS}


@dataclass(frozen=True)
class Queue:
    """Where runs live: run dirs under ``root`` (kept in git), checkpoints in ``registry``
    (with its blobs under ``artifacts``: a path or any pyarrow.fs URI, e.g. s3://bucket/rode)."""

    root: Path
    registry: str
    artifacts: str | None = None

    def open_registry(self) -> Registry:
        return open_registry(self.registry, self.artifacts)

    def registry_args(self) -> list[str]:
        """The registry options of a child ``rode`` command."""
        return [
            "--registry",
            self.registry,
            *(["--artifacts", self.artifacts] if self.artifacts else []),
        ]

    def run_dir(self, run: Run) -> Path:
        return self.root / run.path

    def _latest(self, run: Run) -> int | None:
        try:
            record = self.open_registry().show(f"{run.name}@latest")
        except RegistryError:
            return None
        return int(record["metadata"]["env_steps"])

    def kept(self, run: Run) -> Path:
        """resume/: the checkpoint kept in the run dir (in git) for a later session."""
        return self.run_dir(run) / RESUME

    def resume_ref(self, run: Run) -> str | None:
        """The registry's latest version, else the checkpoint kept in the run dir."""
        if self._latest(run) is not None:
            return f"{run.name}@latest"
        return str(self.kept(run)) if self.kept(run).is_dir() else None

    def done_steps(self, run: Run) -> int:
        """Env steps reached: the latest checkpoint's, or the last logged row's."""
        return max(self._latest(run) or 0, run_dir_steps(self.run_dir(run)))


def _runs(
    names: list[str],
    maps: list[str] | None = None,
    seeds: list[int] | None = None,
    algos: list[str] | None = None,
) -> list[Run]:
    """The named grids' runs in order, each once (grids share their baseline runs)."""
    runs = [r for n in names or list(EXPERIMENTS) for r in EXPERIMENTS[n]]
    return [
        r
        for r in dict.fromkeys(runs)
        if (not maps or r.map in maps)
        and (seeds is None or r.seed in seeds)
        and (not algos or r.algo in algos)
    ]


def cmd_list(args: argparse.Namespace) -> None:
    """Each run's progress, then what is left in run-hours at the speeds measured so far."""
    speeds = _measured_speeds(args.queue)
    by_algo = {
        algo: float(np.median([v for (_, a), v in speeds.items() if a == algo]))
        for algo in {a for _, a in speeds}
    }
    measured, guessed, to_go, n_guessed, unknown = 0.0, 0.0, 0, 0, 0
    for run in _runs(args.experiments, args.maps, args.seeds, args.algos):
        steps = args.queue.done_steps(run)
        mark = "done" if steps >= run.steps else ("part" if steps else "todo")
        print(f"{mark}  {steps:>9,d}/{run.steps:>9,d}  {run.name}")
        if steps >= run.steps:
            continue
        to_go += 1
        left = run.steps - steps
        if speed := speeds.get((run.map, run.algo)):
            measured += left / speed / 3600
        elif speed := by_algo.get(run.algo):  # a map not measured yet: a guess
            guessed, n_guessed = guessed + left / speed / 3600, n_guessed + 1
        else:
            unknown += 1
    line = f"{to_go} runs to go: about {measured + guessed:.1f} run-hours"
    if n_guessed:
        line += f" ({guessed:.1f} of them for {n_guessed} runs on maps not measured yet, at"
        line += " their algorithm's median speed on the maps that are)"
    if unknown:
        line += f", and {unknown} runs of an algorithm not measured yet"
    print(line)


def _measured_speeds(queue: Queue) -> dict[tuple[str, str], float]:
    """Median env steps per wall second of every logged run that keeps its algorithm's preset
    (a first port that changed how often it updates says nothing of the runs to go), by (map,
    algorithm)."""
    seen: dict[tuple[str, str], list[float]] = {}
    for run in _runs([]):
        metrics = queue.run_dir(run) / "metrics.jsonl"
        if not metrics.exists():
            continue
        config = json.loads((queue.run_dir(run) / "run.json").read_text())["config"]
        if not keeps_algo_preset(Algo(run.algo), run.map, config):
            continue
        rows = [json.loads(ln) for ln in metrics.read_text().splitlines()]
        rows = [r for r in rows if r["env_steps"] > SPEED_FROM]
        if rows and (wall := _wall_seconds(rows, start=SPEED_FROM)) > 0:
            speed = (rows[-1]["env_steps"] - SPEED_FROM) / wall
            seen.setdefault((run.map, run.algo), []).append(speed)
    return {key: float(np.median(v)) for key, v in seen.items()}


def cmd_report(args: argparse.Namespace) -> None:
    """``rode plot`` per experiment (per map for grids), results into benchmarks/results/."""
    queue: Queue = args.queue
    for exp in args.experiments or list(EXPERIMENTS):
        runs = [r for r in EXPERIMENTS[exp] if (queue.run_dir(r) / "metrics.jsonl").exists()]
        if not runs:
            print(f"{exp}: no runs yet")
            continue
        out = args.out / exp
        table = [_summary(queue, r) for r in runs]
        dirs = [str(queue.run_dir(r)) for r in _plotted(runs, table)]
        subprocess.run([RODE, "plot", *dirs, "--out", str(out)], check=True, cwd=ROOT)
        if exp in ("transfer", "authors_transfer"):
            for row, r in zip(table, runs, strict=True):
                row["zero_shot"] = _transfer(queue, r)
        (out / "runs.json").write_text(json.dumps(table, indent=1) + "\n")
        medians = _medians(table)
        (out / "medians.json").write_text(json.dumps(medians, indent=1) + "\n")
        (out / "summary.md").write_text(_markdown(table) + "\n" + _medians_markdown(medians))
        print(f"wrote {out / 'runs.json'}, {out / 'medians.json'} and {out / 'summary.md'}")


def _plotted(runs: list[Run], table: list[dict]) -> list[Run]:
    """The finished seeds of each variant, or its partial ones while none has finished: a
    median curve stops where its shortest seed stops, so one fresh seed would cut it short."""
    done = {row["run"] for row in table if _finished(row)}
    finished = {_variant(name) for name in done}
    return [r for r in runs if r.name in done or _variant(r.name) not in finished]


def _finished(row: dict) -> bool:
    return row["env_steps"] >= row["budget"]


def _variant(run_name: str) -> str:
    """A run's name without its seed: what its seeds share."""
    return run_name.rsplit("-s", 1)[0]


def _eval(queue: Queue, ref: str, *options: str) -> dict:
    """``rode eval REF --json`` on EVAL_EPISODES greedy episodes, with ``options``."""
    cmd = [RODE, "eval", ref, "--json", "--episodes", str(EVAL_EPISODES), *options]
    out = subprocess.run(
        [*cmd, *queue.registry_args()], check=True, capture_output=True, text=True, cwd=ROOT
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _transfer(queue: Queue, run: Run) -> dict[str, dict]:
    """Greedy win rates of the run's latest policy on its map and the larger corridors."""
    ref = str(queue.resume_ref(run))
    return {target: _eval(queue, ref, "--map", target) for target in (run.map, *TRANSFER_TARGETS)}


def _checkpoints(queue: Queue, run: Run, every_version: bool) -> list[tuple[str, int]]:
    """(reference, env steps) of the run's newest registry version (or of every one), else of
    the checkpoint kept in resume/."""
    records = queue.open_registry().list(run.name)  # newest first
    if records:
        chosen = records if every_version else records[:1]
        return [(r["ref"], int(r["metadata"]["env_steps"])) for r in chosen]
    steps = kept_steps(queue.run_dir(run))
    return [] if steps is None else [(str(queue.kept(run)), steps)]


def cmd_values(args: argparse.Namespace) -> None:
    """Greedy Q_tot against the return that followed (``rode eval --values``), for every run
    whose checkpoint is on this machine. Checkpoints do not outlive the machine that trained
    them (only unfinished runs keep one, in resume/), so values.json keeps each row by (run,
    env steps) and every call adds the checkpoints it has not measured yet."""
    path: Path = args.out / "values.json"
    rows = (
        {(r["run"], r["env_steps"]): r for r in json.loads(path.read_text())}
        if path.exists()
        else {}
    )
    for run in _runs(args.experiments):
        for ref, steps in _checkpoints(args.queue, run, args.every_version):
            if (run.name, steps) in rows:
                continue
            rows[run.name, steps] = row = {"run": run.name} | _eval(args.queue, ref, "--values")
            print(f"{run.name} at {steps:,}: overestimate {row['overestimate']}", flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        json.dumps(sorted(rows.values(), key=lambda r: (r["run"], r["env_steps"])), indent=1) + "\n"
    )
    plot_value_estimates(list(rows.values()), path.with_suffix(".png"))
    print(f"wrote {path} ({len(rows)} rows) and {path.with_suffix('.png').name}")


def _markdown(table: list[dict]) -> str:
    """The experiment's runs as a markdown table (benchmarks/results/REPORT.md's tables)."""
    extra = [
        k
        for k in (
            "ari_attack_types",
            "ari_moves_attacks",
            "role_action_spaces",
            *(f"role_action_spaces_{rule}" for rule in OutlierRule),
        )
        if any(k in row for row in table)
    ]
    head = ["run", "seed", "env steps", "budget", *WIN_AT_HEADS, WINDOW_HEAD, SOLVED_HEAD]
    head += ["test win", LAST_HEAD, "wall h"]
    head += extra
    rows = []
    for row in table:
        cells = [row["run"], row["seed"], _cell(row["env_steps"]), _cell(row["budget"])]
        cells += [_cell(row["test_win_at"][str(m)]) for m in MILESTONES]
        cells += [_cell(row[k]) for k in ("test_win_window_mean", "first_solved_env_steps")]
        cells += [_cell(row["test_win_rate"]), _cell(row["test_win_last_mean"])]
        cells += [row["wall_hours"], *(_cell(row.get(k)) for k in extra)]
        rows.append(cells)
    return _table(head, rows)


def _medians(table: list[dict]) -> list[dict]:
    """Each variant's seeds in one row: the medians REPORT.md's comparisons quote."""
    groups: dict[str, list[dict]] = {}
    for row in table:
        groups.setdefault(_variant(row["run"]), []).append(row)
    out = []
    for variant, rows in groups.items():
        at = {}
        for m in MILESTONES:
            reached = [
                r["test_win_at"][str(m)] for r in rows if r["test_win_at"][str(m)] is not None
            ]
            at[str(m)] = float(np.median(reached)) if reached else None
        means = [r["test_win_window_mean"] for r in rows if r["test_win_window_mean"] is not None]
        # The first step at SOLVED and the final win are only known for runs at their budget;
        # a finished seed that never got to SOLVED counts as never (None if most did not).
        done = [r for r in rows if _finished(r)]
        first = float(np.median([r["first_solved_env_steps"] or np.inf for r in done] or [np.inf]))
        finals = [r["test_win_rate"] for r in done if r["test_win_rate"] is not None]
        lasts = [r["test_win_last_mean"] for r in done if r["test_win_last_mean"] is not None]
        out.append(
            {
                "variant": variant,
                "seeds": [r["seed"] for r in rows],
                "finished_seeds": [r["seed"] for r in done],
                "test_win_at": at,
                "test_win_window_mean": float(np.median(means)) if means else None,
                "first_solved_env_steps": None if first == np.inf else int(first),
                "final_test_win": float(np.median(finals)) if finals else None,
                "test_win_last_mean": float(np.median(lasts)) if lasts else None,
            }
        )
    return out


def _medians_markdown(medians: list[dict]) -> str:
    head = [
        "variant (medians over seeds)",
        "seeds",
        *WIN_AT_HEADS,
        WINDOW_HEAD,
        "finished",
        SOLVED_HEAD,
        "final win",
        LAST_HEAD,
    ]
    rows = []
    for g in medians:
        cells = [g["variant"], ", ".join(map(str, g["seeds"]))]
        cells += [_cell(g["test_win_at"][str(m)]) for m in MILESTONES]
        cells.append(_cell(g["test_win_window_mean"]))
        cells.append(", ".join(map(str, g["finished_seeds"])) or "none")
        cells += [_cell(g["first_solved_env_steps"]), _cell(g["final_test_win"])]
        cells.append(_cell(g["test_win_last_mean"]))
        rows.append(cells)
    return _table(head, rows)


def _table(head: list[str], rows: list[list[object]]) -> str:
    lines: list[list[object]] = [[*head], ["---"] * len(head), *rows]
    return "\n".join("| " + " | ".join(str(c) for c in cells) + " |" for cells in lines) + "\n"


def _cell(value: object) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3f}"
    return f"{value:,d}" if isinstance(value, int) else str(value)


def _spaces_text(spaces: list[list[int]], labels: list[str]) -> str:
    """Role action spaces by label, repeats counted: {move_n move_e, attack:zergling x24}."""
    roles = []
    for space in spaces:
        counts: dict[str, int] = {}
        for a in space:
            counts[labels[a]] = counts.get(labels[a], 0) + 1
        roles.append(" ".join(k if n == 1 else f"{k} x{n}" for k, n in counts.items()))
    return "; ".join("{" + r + "}" for r in roles)


def _other_rules(z: np.ndarray, config: dict, labels: list[str]) -> dict[str, str]:
    """What the other cluster rules make of the same z (the outliers and authors grids)."""
    skirmish = skirmish_map_name(config["map"])
    kinds = action_kinds(get_map(skirmish)) if skirmish else ()
    own = config.get("outlier_rule", OutlierRule.PAPER)
    k, seed = config["n_roles"], config["seed"]
    return {
        f"role_action_spaces_{rule}": _spaces_text(
            fit_role_action_spaces(z, k, seed, None, rule, kinds).roles, labels
        )
        for rule in OutlierRule
        if rule != own and (kinds or rule != OutlierRule.AUTHORS)
    }


def _summary(queue: Queue, run: Run) -> dict[str, object]:
    """What a run reached: its budget, steps done, wall time and last test win rate."""
    lines = (queue.run_dir(run) / "metrics.jsonl").read_text().splitlines()
    rows = [json.loads(ln) for ln in lines]
    tests = [r for r in rows if r.get("test_battle_won_mean") is not None]
    fits_path = queue.run_dir(run) / "role_fits.jsonl"
    fit = json.loads(fits_path.read_text().splitlines()[0]) if fits_path.exists() else None
    at_t_e = {}
    if fit is not None:
        z, labels = fit["action_repr"], fit["action_labels"]
        at_t_e = {
            "fit_env_steps": fit["env_steps"],
            "ari_attack_types": attack_type_ari(z, labels),
            "ari_moves_attacks": moves_attacks_ari(z, labels),
            "role_action_spaces": _spaces_text(fit["role_action_spaces"], labels),
        }
        config = json.loads((queue.run_dir(run) / "run.json").read_text())["config"]
        if run.ablation in ("none", "no_repr"):
            at_t_e |= _other_rules(np.array(z), config, labels)
    return {
        "run": run.name,
        "map": run.map,
        "algo": run.algo,
        "ablation": run.ablation,
        "sets": list(run.sets),
        "seed": run.seed,
        "budget": run.steps,
        "env_steps": queue.done_steps(run),
        "test_win_rate": tests[-1]["test_battle_won_mean"] if tests else None,
        "test_return": tests[-1].get("test_return_mean") if tests else None,
        **_milestones(tests, run.steps),
        "wall_hours": round(_wall_seconds(rows) / 3600, 2),
        **at_t_e,
    }


def _milestones(tests: list[dict], budget: int) -> dict[str, object]:
    """Sample efficiency: the test win at fixed budgets and the first step it reached SOLVED;
    and the mean win over the budget's last LAST steps, where the run ended."""
    wins = [(int(r["env_steps"]), float(r["test_battle_won_mean"])) for r in tests]
    at = {}
    for m in MILESTONES:
        # The latest test at or before m, and only where the run got that far.
        before = [w for step, w in wins if step <= m]
        at[str(m)] = before[-1] if before and wins[-1][0] >= m else None
    first = next((step for step, w in wins if w >= SOLVED), None)
    return {
        "test_win_at": at,
        "test_win_window_mean": _window_mean(wins, *MEAN_WINDOW),
        "test_win_last_mean": _window_mean(wins, budget - LAST, budget),
        "first_solved_env_steps": first,
    }


def _window_mean(wins: list[tuple[int, float]], lo: int, hi: int) -> float | None:
    """The mean of the tests in (lo, hi], where the run got to hi."""
    window = [w for step, w in wins if lo < step <= hi]
    return float(np.mean(window)) if window and wins[-1][0] >= hi else None


def _wall_seconds(rows: list[dict], start: int = 0) -> float:
    """Training time from the logged rates (sums across resumes, excludes time stopped)."""
    total, prev = 0.0, start
    for r in rows:
        if r.get("steps_per_s"):
            total += (r["env_steps"] - prev) / r["steps_per_s"]
        prev = r["env_steps"]
    return total


SWEEP_COMMAND = "rode sweep benchmarks/sweeps/EXP.yaml --hours H --parallel 2"
ALL_EXPERIMENTS = f"experiments (default: all): {', '.join(EXPERIMENTS)}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=QUEUE, help="run dirs (kept in git)")
    ap.add_argument("--registry", default=REGISTRY, help="where checkpoints go")
    ap.add_argument("--artifacts", help="the registry's blob root: a path or a pyarrow.fs URI")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("list", help="each run's env steps against its budget")
    p.add_argument("experiments", nargs="*", metavar="EXP", help=ALL_EXPERIMENTS)
    p.add_argument("--maps", nargs="+", help="only runs on these maps")
    p.add_argument("--seeds", nargs="+", type=int, help="only these seeds")
    p.add_argument("--algos", nargs="+", choices=tuple(Algo), help="only these algorithms")
    p.set_defaults(func=cmd_list)
    p = sub.add_parser("report", help="figures and tables into benchmarks/results/reproduce")
    p.add_argument("experiments", nargs="*", metavar="EXP", help=ALL_EXPERIMENTS)
    p.add_argument("--out", type=Path, default=RESULTS)
    p.set_defaults(func=cmd_report)
    p = sub.add_parser("values", help="greedy Q_tot against the return, into values.json")
    p.add_argument("experiments", nargs="*", metavar="EXP", help=ALL_EXPERIMENTS)
    p.add_argument("--out", type=Path, default=RESULTS)
    p.add_argument(
        "--every-version",
        action="store_true",
        help="every registry version, not only the newest (a run's values over training)",
    )
    p.set_defaults(func=cmd_values)
    p = sub.add_parser("run", help=f"retired: {SWEEP_COMMAND} trains a grid")
    p.add_argument("rest", nargs=argparse.REMAINDER)
    args = ap.parse_args()
    if args.cmd == "run":  # the queue this script had: its grids are sweep specs now
        ap.error(f"run is retired: {SWEEP_COMMAND} trains or continues a grid")
    # (argparse rejects an empty nargs="*" list against choices, so these are checked here)
    if unknown := [e for e in args.experiments if e not in EXPERIMENTS]:
        ap.error(f"unknown experiment {unknown[0]!r}: choose from {', '.join(EXPERIMENTS)}")
    args.queue = Queue(args.root, args.registry, args.artifacts)
    args.func(args)


if __name__ == "__main__":
    main()
