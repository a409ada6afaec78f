"""``rode sweep --report``: one row per trial, as JSON and Markdown in the sweep dir, and plots.

A row holds the trial's values of the varied keys, its env steps, its final and best test win
rate and the first env step at which it reached a test win rate of 0.9 (and the spec's metric
when that is another). Each trial's run dir has its learning curve and role usage, drawn by
``rode.plots`` as ``rode train`` draws them (by the trial at its end, else here); the sweep dir
gets the curves of all trials, seeds of the same values in one band (``rode plot``'s figure).
Tune's own loggers put the TensorBoard event files in each trial's directory. A sweep over
committed run dirs (``run_dirs``) is reported from those, a row per trial of its spec.
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pyarrow.fs

from rode.config import Algo
from services.commands.plot import Run, learning_curves, load_run
from services.sweep.spec import TEST_WIN, SweepSpec, absolute
from services.sweep.storage import RUN_DIR, SPEC_FILE, read_spec, sweep_fs

SOLVED = 0.9  # the test win rate whose first env step the report gives


@contextmanager
def _local_view(sweep_dir: str) -> Iterator[tuple[Path, list[Path]]]:
    """The sweep dir as a local path, and a list to name the files written into it: on a
    remote filesystem the trials' run dirs are fetched first and those files uploaded after."""
    fs, root = sweep_fs(sweep_dir)
    written: list[Path] = []
    if isinstance(fs, pyarrow.fs.LocalFileSystem):
        yield Path(root), written
        return
    with tempfile.TemporaryDirectory(prefix="rode-sweep-report-") as tmp:
        local = Path(tmp)
        for info in fs.get_file_info(pyarrow.fs.FileSelector(root)):
            run = f"{info.path}/{RUN_DIR}"
            if fs.get_file_info(run).type == pyarrow.fs.FileType.Directory:
                dest = local / info.base_name / RUN_DIR
                dest.mkdir(parents=True)
                pyarrow.fs.copy_files(run, str(dest), source_filesystem=fs)
        yield local, written
        for path in written:
            remote = f"{root}/{path.relative_to(local).as_posix()}"
            pyarrow.fs.copy_files(str(path), remote, destination_filesystem=fs)


def _best(values: list[float], mode: str) -> float | None:
    return (max if mode == "max" else min)(values) if values else None


def _values(rows: list[dict[str, Any]], key: str) -> list[float]:
    return [float(r[key]) for r in rows if isinstance(r.get(key), int | float)]


def _varied(spec: SweepSpec, run: Run) -> dict[str, Any]:
    """A trial's values of the spec's varied keys (None for a key newer than its run)."""
    return {k: run.info["config"].get(k) for k in spec.varied}


def trial_row(spec: SweepSpec, trial_id: str, run: Run, run_dir: str) -> dict[str, Any]:
    """What the report says of one trial (``run``, read from ``run_dir``)."""
    rows, config = run.rows, run.info["config"]
    wins = _values(rows, TEST_WIN)
    env_steps = rows[-1]["env_steps"] if rows else 0
    finished = env_steps >= config["steps"]
    row: dict[str, Any] = {
        "trial": run.name,
        "trial_id": trial_id,
        "config": _varied(spec, run),
        "env_steps": env_steps,
        "finished": finished,
        "final_test_win": wins[-1] if wins else None,
        "best_test_win": _best(wins, "max"),
        f"first_step_test_win_{SOLVED}": next(
            (r["env_steps"] for r in rows if (r.get(TEST_WIN) or 0) >= SOLVED), None
        ),
        "checkpoint": run.info.get("checkpoint") if finished else None,  # its registry ref
        "run_dir": run_dir,
    }
    if spec.metric != TEST_WIN:
        metric = _values(rows, spec.metric)
        row[f"final_{spec.metric}"] = metric[-1] if metric else None
        row[f"best_{spec.metric}"] = _best(metric, spec.mode)
    return row


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}" if math.isfinite(value) else str(value)
    if isinstance(value, bool):
        return "yes" if value else "no"
    return f"{value:,}" if isinstance(value, int) else str(value)


def markdown(spec: SweepSpec, rows: list[dict[str, Any]]) -> str:
    """The report as a Markdown table, a row per trial."""
    extra = [f"final_{spec.metric}", f"best_{spec.metric}"] if spec.metric != TEST_WIN else []
    head = [
        "trial",
        *spec.varied,
        "env steps",
        "finished",
        "final test win",
        "best test win",
        f"first step at test win >= {SOLVED}",
        *extra,
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [
            r["trial"],
            *(r["config"][k] for k in spec.varied),
            r["env_steps"],
            r["finished"],
            r["final_test_win"],
            r["best_test_win"],
            r[f"first_step_test_win_{SOLVED}"],
            *(r[k] for k in extra),
        ]
        lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    return "\n".join(lines) + "\n"


def _plot_trial(run: Run, written: list[Path]) -> None:
    """The learning curve and role usage of a trial stopped early (one that finished drew
    them at its end, as ``rode train`` does)."""
    from rode.plots import plot_learning_curves, plot_role_usage

    plot_learning_curves(run.rows, run.path / "learning_curves.png", run.name, run.reports_wins)
    written.append(run.path / "learning_curves.png")
    if run.info["algo"] == Algo.RODE:
        plot_role_usage(run.rows, run.path / "role_usage.png")
        written.append(run.path / "role_usage.png")


def _plot_sweep(spec: SweepSpec, runs: list[Run], out: Path, written: list[Path]) -> None:
    """All trials' test win rates, the seeds of the same values in one median/25-75% band
    (as ``rode plot`` draws them)."""
    from rode.plots import plot_seed_curves

    shared = [k for k in spec.varied if k not in ("seed", "map")]
    values = [_varied(spec, r) for r in runs]
    labels = [", ".join(f"{k}={v[k]}" for k in shared) or spec.name for v in values]
    curves = learning_curves(runs, labels)
    if curves:
        maps = {r.info["map"] for r in runs}
        returns = frozenset(maps - {r.info["map"] for r in runs if r.reports_wins})
        plot_seed_curves(curves, out, returns)  # the test return where an env reports no wins
        written.append(out)


def _run_dirs(spec: SweepSpec, sweep_dir: str, local: Path) -> dict[str, tuple[Path, str]]:
    """Each trial's run dir, here and as the report names it: the spec's own under
    ``run_dirs``, else the one in each trial's directory of the sweep dir."""
    if spec.run_dirs is not None:
        paths = [spec.run_path(p) for p in spec.points()]
        return {r: (Path(spec.run_dirs) / r, f"{spec.run_dirs}/{r}") for r in paths}
    where = sweep_dir.rstrip("/")
    trials = sorted(d.name for d in local.iterdir() if d.is_dir())
    return {t: (local / t / RUN_DIR, f"{where}/{t}/{RUN_DIR}") for t in trials}


def write_report(sweep_dir: str, quiet: bool = False) -> list[dict[str, Any]]:
    """Write summary.json, summary.md and the plots into ``sweep_dir``; returns the rows."""
    sweep_dir = absolute(sweep_dir)
    spec = read_spec(sweep_dir)
    with _local_view(sweep_dir) as (local, written):
        dirs = _run_dirs(spec, sweep_dir, local)
        runs = {t: load_run(d) for t, (d, _) in dirs.items() if (d / "metrics.jsonl").is_file()}
        rows = [trial_row(spec, t, run, dirs[t][1]) for t, run in runs.items()]
        for row, run in zip(rows, runs.values(), strict=True):
            if not row["finished"]:
                _plot_trial(run, written)
        _plot_sweep(spec, list(runs.values()), local / "learning_curves.png", written)
        table = markdown(spec, rows)
        doc = {"sweep": spec.name, "spec": SPEC_FILE, "metric": spec.metric, "trials": rows}
        (local / "summary.json").write_text(json.dumps(doc, indent=1) + "\n")
        (local / "summary.md").write_text(f"# Sweep {spec.name}\n\n{table}")
        written += [local / "summary.json", local / "summary.md"]
    if not quiet:
        print(table, end="")
    return rows
