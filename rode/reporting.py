"""What a run reports, shared by the one-process trainer and the distributed driver:
episode summaries, role counts, the progress line, metrics.jsonl rows, checkpoint metadata,
the run record (run.json, role_fits.jsonl) and the PNG figures written next to them."""

from __future__ import annotations

import atexit
import datetime
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from rode.config import Config
from rode.envs.base import EnvSpec
from rode.episode_buffer import Episode

if TYPE_CHECKING:
    from rich.console import Console


def summarize(episodes: list[Episode]) -> dict[str, float]:
    if not episodes:
        return {}
    return {
        "return_mean": float(np.mean([e.episode_return for e in episodes])),
        "battle_won_mean": float(np.mean([e.battle_won for e in episodes])),
        "ep_length_mean": float(np.mean([e.length for e in episodes])),
    }


def role_counts(episodes: list[Episode], n_roles: int, c: int) -> list[int]:
    """How often each role was chosen (at role boundaries, alive agents only)."""
    counts = np.zeros(n_roles, dtype=np.int64)
    for e in episodes:
        picks = e.roles[: e.length : c][e.alive[: e.length : c]]
        counts += np.bincount(picks, minlength=n_roles)
    return counts.tolist()


def progress_line(row: dict[str, Any], total_steps: int, wins: bool = True) -> str:
    """The plain progress line; without ``wins`` (an env that never reports one, whose win
    rate would read 0 throughout) it leaves the win rates out and keeps the returns."""
    nan = float("nan")
    test = row.get("test_battle_won_mean")
    win_parts = [
        f"win {row.get('battle_won_mean', nan):.2f}",
        f"test win {test:.2f}" if test is not None else "test win  -  ",
    ]
    parts = [
        f"steps {row['env_steps']:>9,d}/{total_steps:,d}",
        f"{row['steps_per_s']:7.0f} steps/s",
        f"episodes {row['episodes']:,d}",
        f"return {row.get('return_mean', nan):7.3f}",
        *(win_parts if wins else []),
        f"test return {row.get('test_return_mean', nan):7.3f}",
        f"eps {row['epsilon']:.3f}",
        f"updates {row['learner_steps']:,d}",
    ]
    parts += [f"{k} {row[k]:.2f}" for k in ("samples_per_insert", "policy_lag") if k in row]
    return " | ".join(parts)


def bar_text(row: dict[str, Any], total_steps: int, wins: bool = True) -> str:
    """The terminal bar's text: budget, ETA at the current rate, and the wins that matter
    (the returns, on an env that reports no wins)."""
    rate = row["steps_per_s"]
    left = max(total_steps - row["env_steps"], 0)
    eta = str(datetime.timedelta(seconds=round(left / rate))) if rate > 0 else "-"
    if wins and "battle_won_mean" in row:
        train = f"win {row['battle_won_mean']:.2f}"
    elif "return_mean" in row:
        train = f"return {row['return_mean']:.3f}"
    else:
        train = "win -" if wins else "return -"
    if wins:
        test = row.get("test_battle_won_mean")
        tested = f"test win {test:.2f}" if test is not None else "test win -"
    else:
        test = row.get("test_return_mean")
        tested = f"test return {test:.3f}" if test is not None else "test return -"
    parts = [
        f"{row['env_steps']:,d}/{total_steps:,d} steps",
        f"ETA {eta}",
        f"{rate:.0f} steps/s",
        train,
        tested,
    ]
    return " | ".join(parts)


class TerminalProgress:
    """A rich progress bar on stderr, redrawn at each ``say``.

    rich is imported here only, so runs without a terminal never load it. Other prints to
    stderr appear above the bar; stdout is left alone (``rode train`` prints its summary there).
    """

    def __init__(self, total_steps: int, console: Console | None = None) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn

        self.progress = Progress(
            BarColumn(),
            TextColumn("{task.fields[text]}"),
            console=console or Console(stderr=True),
            auto_refresh=False,
            redirect_stdout=False,
        )
        self.task = self.progress.add_task("train", total=total_steps, text="")
        self.finished = False
        self.progress.start()
        atexit.register(self.stop)  # a run stopped early still gets its cursor back

    def update(self, row: dict[str, Any], total_steps: int, wins: bool = True) -> None:
        text = bar_text(row, total_steps, wins)
        self.progress.update(self.task, completed=row["env_steps"], total=total_steps, text=text)
        self.progress.refresh()
        if row["env_steps"] >= total_steps:
            self.stop()

    def stop(self) -> None:
        if not self.finished:
            self.finished = True
            self.progress.stop()


_terminal: TerminalProgress | None = None


def say(row: dict[str, Any], total_steps: int, wins: bool = True) -> None:
    """A bar on a terminal; elsewhere (CI, ``ray job logs``, files) one plain line per call.
    ``wins``: whether the env reports wins (``EnvSpec.reports_wins``); else returns are shown."""
    global _terminal
    if not sys.stderr.isatty():
        print(progress_line(row, total_steps, wins), file=sys.stderr, flush=True)
        return
    if _terminal is None or _terminal.finished:
        _terminal = TerminalProgress(total_steps)
    _terminal.update(row, total_steps, wins)


ROW_FILES = ("metrics.jsonl", "role_fits.jsonl")  # one JSON row per line, each with env_steps
RUN_FILES = (*ROW_FILES, "run.json")


def rotate_run_files(run_dir: Path) -> list[Path]:
    """A fresh run in a used run dir keeps the old run's files under timestamped names, so
    neither its rows nor its role fits or checkpoint reference mix into the new run's."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    kept = []
    for name in RUN_FILES:
        path = run_dir / name
        if path.exists():
            stem, suffix = name.split(".")
            kept.append(path.rename(path.with_name(f"{stem}.{stamp}.{suffix}")))
    return kept


def trim_run_files(run_dir: Path, env_steps: int) -> int:
    """A resumed run continues from its checkpoint's step. Rows a killed process logged after
    that checkpoint would repeat those steps (and a role fit it never saved would block the
    refit's record), so they move to ``<name>.discarded.jsonl``. Returns how many moved."""
    moved = 0
    for name in ROW_FILES:
        path = run_dir / name
        if not path.exists():
            continue
        lines = [ln + "\n" for ln in path.read_text().splitlines() if ln.strip()]
        after = [json.loads(ln)["env_steps"] > env_steps for ln in lines]
        if not any(after):
            continue
        with path.with_suffix(".discarded.jsonl").open("a") as f:
            f.writelines(ln for ln, late in zip(lines, after, strict=True) if late)
        tmp = path.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(ln for ln, late in zip(lines, after, strict=True) if not late))
        tmp.replace(path)
        moved += sum(after)
    return moved


def append_row(path: Path, row: dict[str, Any]) -> None:
    with path.open("a") as f:
        f.write(json.dumps(row) + "\n")


class RunRecord:
    """The files beside metrics.jsonl that ``rode plot`` and ``benchmarks/reproduce.py`` read.

    ``run.json`` says what the run is (name, config, env sizes, latest checkpoint reference);
    ``role_fits.jsonl`` holds z_a and the role action spaces at every clustering, so the
    representation at t_e survives later refits.
    """

    def __init__(self, run_dir: Path, name: str, config: Config, spec: EnvSpec) -> None:
        self.path = run_dir / "run.json"
        self.fits_path = run_dir / "role_fits.jsonl"
        previous = json.loads(self.path.read_text()) if self.path.exists() else {}
        self.info: dict[str, Any] = {
            "name": name,
            "map": config.map,
            "algo": config.algo,
            "ablation": config.ablation,
            "seed": config.seed,
            "config": config.to_dict(),
            "spec": dict(vars(spec)),
            "checkpoint": previous.get("checkpoint"),
        }
        self._write()
        self.fit_version = (
            max(json.loads(line)["role_space_version"] for line in self.fits_path.open())
            if self.fits_path.exists() and self.fits_path.stat().st_size
            else 0
        )

    def _write(self) -> None:
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.info, indent=1) + "\n")
        tmp.replace(self.path)

    def checkpoint_saved(self, ref: str) -> None:
        self.info["checkpoint"] = ref
        self._write()

    def role_fit(
        self, env_steps: int, version: int, action_repr: torch.Tensor, spaces: list[list[int]]
    ) -> None:
        """Append one clustering (once per role-space version)."""
        if version <= self.fit_version:
            return
        self.fit_version = version
        append_row(
            self.fits_path,
            {
                "env_steps": env_steps,
                "role_space_version": version,
                "action_labels": self.info["spec"]["action_labels"],
                "action_repr": np.round(action_repr.cpu().double().numpy(), 5).tolist(),
                "role_action_spaces": spaces,
            },
        )


def run_metadata(
    name: str,
    config: Config,
    spec: EnvSpec,
    env_steps: int,
    learner_steps: int,
    role_space_version: int,
    last_test: dict[str, float],
) -> dict[str, Any]:
    """Checkpoint metadata: enough to rebuild the networks, to rank versions, and to name the
    run that ``rode train --resume`` continues (a checkpoint a sweep writes into its run dir
    is read back without the registry, which would otherwise add the name)."""
    return {
        "name": name,
        "map": config.map,
        "algo": config.algo,
        "ablation": config.ablation,
        "config": config.to_dict(),
        "spec": dict(vars(spec)),
        "env_steps": env_steps,
        "learner_steps": learner_steps,
        "role_space_version": role_space_version,
        "test_battle_won_mean": last_test.get("test_battle_won_mean"),
        "test_return_mean": last_test.get("test_return_mean"),
        "created": time.time(),
    }


def write_run_plots(
    run_dir: Path,
    config: Config,
    spec: EnvSpec,
    action_repr: torch.Tensor,
    spaces: list[list[int]],
) -> None:
    # matplotlib when the plots are drawn: rollout workers import this module for role_counts,
    # and matplotlib took 0.65 s of each one's start-up.
    from rode.plots import (
        plot_action_representations,
        plot_learning_curves,
        plot_role_usage,
        read_metrics,
    )

    rows = read_metrics(run_dir / "metrics.jsonl")
    title = f"{config.algo} on {config.map}"
    plot_learning_curves(rows, run_dir / "learning_curves.png", title, spec.reports_wins)
    if config.uses_roles:
        plot_role_usage(rows, run_dir / "role_usage.png")
        plot_action_representations(
            action_repr.numpy(),
            spaces or [list(range(spec.n_actions))],
            list(spec.action_labels),
            run_dir / "action_representations.png",
        )
