"""The reproduction queue: its grids are valid configs, and it stops and continues losslessly."""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import sys
import time
from pathlib import Path

import pytest

from rode.checkpoint import read_metadata
from rode.config import build_config, map_preset, parse_sets

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("reproduce", ROOT / "benchmarks" / "reproduce.py")
reproduce = importlib.util.module_from_spec(_spec)
sys.modules["reproduce"] = reproduce
_spec.loader.exec_module(reproduce)


def test_every_grid_run_is_a_valid_config_with_a_unique_name() -> None:
    runs = {r for grid in reproduce.EXPERIMENTS.values() for r in grid}
    assert len({r.name for r in runs}) == len(runs)
    for r in runs:
        sets = dict(parse_sets([*reproduce.COMMON_SETS, *r.sets]))
        overrides = {"algo": r.algo, "ablation": r.ablation, "seed": r.seed, "steps": r.steps}
        config = build_config(r.map, map_preset(r.map), None, {**sets, **overrides})
        assert config.map == r.map and config.steps == r.steps


def test_grids_share_the_benchmark_runs_as_their_baseline() -> None:
    benchmark = set(reproduce.EXPERIMENTS["benchmark"])
    c5 = [r for r in reproduce.EXPERIMENTS["interval"] if r.exp == "benchmark"]
    baseline = [r for r in reproduce.EXPERIMENTS["ablation"] if r.exp == "benchmark"]
    beside_vdn = [r for r in reproduce.EXPERIMENTS["vdn"] if r.algo != "vdn"]
    td = reproduce.EXPERIMENTS["td_lambda"]
    beside_td = [r for r in td if r.exp == "benchmark"]
    assert len(c5) == 3 and len(baseline) == 12 and len(beside_vdn) == len(benchmark)
    assert len(beside_td) == 6 and all(r.sets == () for r in beside_td)
    assert all(r.sets == reproduce.TD_LAMBDA_SETS for r in td if r.exp == "td_lambda")
    assert set(c5 + baseline + beside_vdn + beside_td) <= benchmark
    both = reproduce._runs(["benchmark", "interval"])
    assert len(both) == len(set(both)) == len(benchmark) + 6  # c=3 and c=7 runs only added
    first = reproduce._runs(["benchmark", "interval"], maps=["3s_vs_5z"], seeds=[0])
    assert [r.name for r in first] == [
        "benchmark-rode-3s_vs_5z-s0",
        "benchmark-qmix-3s_vs_5z-s0",
        "interval-rode-c3-3s_vs_5z-s0",
        "interval-rode-c7-3s_vs_5z-s0",
    ]
    qmix = reproduce._runs(["td_lambda"], seeds=[2], algos=["qmix"])
    assert [r.name for r in qmix] == ["benchmark-qmix-6h_vs_8z-s2", "td_lambda-qmix-6h_vs_8z-s2"]


def _queue(queue: object, **kw: object) -> None:
    args = {
        "queue": queue,
        "experiments": ["toy"],
        "parallel": 1,
        "maps": None,
        "seeds": None,
        "algos": None,
        "hours": None,
        "steps": None,
    }
    reproduce.cmd_run(argparse.Namespace(**(args | kw)))


def test_queue_stops_with_a_checkpoint_and_continues(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    run = reproduce.Run(
        "toy",
        "toy/rendezvous",
        "rode",
        0,
        400_000,
        sets=("clustering_start_steps=1000", "eval_episodes=4", "log_interval=1000"),
    )
    monkeypatch.setitem(reproduce.EXPERIMENTS, "toy", [run])
    queue = reproduce.Queue(tmp_path / "queue", f"file://{tmp_path}/registry")
    run_dir = queue.run_dir(run)
    metrics = run_dir / "metrics.jsonl"

    def logged_twice() -> bool:  # stop once the run is under way, however loaded the machine
        return metrics.exists() and len(metrics.read_text().splitlines()) >= 2

    args = argparse.Namespace(parallel=1, steps=None)
    reproduce._drive(queue, [run], args, deadline=float("inf"), stopping=logged_twice)
    first = queue.done_steps(run)
    assert 0 < first < run.steps
    info = json.loads((run_dir / "run.json").read_text())
    assert info["checkpoint"].startswith(run.name + "@")
    fits = (run_dir / "role_fits.jsonl").read_text().splitlines()
    assert json.loads(fits[0])["env_steps"] >= 1000
    assert (run_dir / "resume").is_dir()  # what a later session resumes from
    values = tmp_path / "values"
    measure = {"experiments": ["toy"], "out": values, "every_version": False}
    reproduce.cmd_values(argparse.Namespace(queue=queue, **measure))
    (row,) = json.loads((values / "values.json").read_text())
    assert row["run"] == run.name and row["env_steps"] == first and row["value_episodes"] == 32
    assert (values / "values.png").stat().st_size > 0

    # A later session: the registry is gone, the run dir (kept in git) is not.
    later = reproduce.Queue(queue.root, f"file://{tmp_path}/registry2")
    assert later.done_steps(run) == first
    _queue(later, steps=first + 1000)  # continues where it stopped
    assert later.done_steps(run) == first + 1000
    log = capsys.readouterr().out
    assert "(resume)" in log and "exit 0" in log
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").open()]
    assert rows[-1]["env_steps"] == first + 1000
    assert len(reproduce.open_registry(later.registry).list(run.name)) <= reproduce.KEEP_VERSIONS

    reproduce.cmd_values(argparse.Namespace(queue=later, **measure))
    kept = json.loads((values / "values.json").read_text())  # the earlier row stays
    assert [(r["run"], r["env_steps"]) for r in kept] == [
        (run.name, first),
        (run.name, first + 1000),
    ]
    both = reproduce.open_registry(queue.registry)  # now holds both versions
    both.save(run.name, reproduce.open_registry(later.registry).load(f"{run.name}@latest"))
    assert [s for _, s in reproduce._checkpoints(queue, run, every_version=False)] == [first + 1000]
    every = reproduce._checkpoints(queue, run, every_version=True)
    assert sorted(s for _, s in every) == [first, first + 1000]

    finished = dataclasses.replace(run, steps=first + 1000)  # same name, budget reached
    later.keep_for_later(finished)
    assert not (run_dir / "resume").exists()

    out = tmp_path / "results"
    reproduce.cmd_report(argparse.Namespace(queue=later, experiments=["toy"], out=out))
    (row,) = json.loads((out / "toy" / "runs.json").read_text())
    assert row["env_steps"] == first + 1000 and row["fit_env_steps"] >= 1000
    assert row["role_action_spaces"].startswith("{")
    assert run.name in (out / "toy" / "summary.md").read_text()
    assert (out / "toy" / "learning_curves.json").exists()
    assert (out / "toy" / "learning_curves.png").stat().st_size > 0


# Stands in for ``rode train``: saves two checkpoints, then trains on until it is stopped.
_CHECKPOINTING_CHILD = """
import sys, time
from rode.checkpoint import Checkpoint
from services.registry import open_registry
registry = open_registry(sys.argv[1])
for steps in (1000, 2000):
    registry.save(sys.argv[2], Checkpoint({"env_steps": steps}))
time.sleep(600)
"""


def test_resume_follows_each_checkpoint_while_the_child_trains(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A machine lost mid-run (no SIGTERM, no exit) still leaves the last checkpoint in git."""
    run = reproduce.Run("toy", "toy/rendezvous", "rode", 0, 10_000)
    queue = reproduce.Queue(tmp_path / "queue", f"file://{tmp_path}/registry")
    child = [sys.executable, "-c", _CHECKPOINTING_CHILD, queue.registry, run.name]
    monkeypatch.setattr(reproduce.Queue, "command", lambda self, run, steps: child)
    resume = queue.run_dir(run) / "resume"
    seen: list[int] = []  # resume/'s steps at each look, all while the child runs

    def resume_has_the_last_checkpoint() -> bool:
        if resume.is_dir():
            seen.append(int(read_metadata(resume)["env_steps"]))
        return seen[-1:] == [2000]

    args = argparse.Namespace(parallel=1, steps=None)
    deadline = time.time() + 120  # the fallback: without the copy, only the exit writes resume/
    reproduce._drive(queue, [run], args, deadline, stopping=resume_has_the_last_checkpoint)
    assert seen[-1:] == [2000] and seen == sorted(seen)
    assert int(read_metadata(resume)["env_steps"]) == 2000


def test_a_run_another_queue_holds_is_skipped_not_trained_twice(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = reproduce.Run("toy", "toy/rendezvous", "rode", 0, 1000)
    queue = reproduce.Queue(tmp_path / "queue", f"file://{tmp_path}/registry")
    other = queue.claim(run)  # what a second shell's queue holds while it trains the run
    assert other is not None and queue.claim(run) is None
    args = argparse.Namespace(parallel=1, steps=None)
    reproduce._drive(queue, [run], args, deadline=float("inf"), stopping=lambda: False)
    assert f"skip {run.name}: another queue is running it" in capsys.readouterr().out
    assert not (queue.run_dir(run) / "train.log").exists()
    other.close()
    again = queue.claim(run)
    assert again is not None  # free once the other queue lets go
    again.close()


def test_list_defaults_to_every_experiment_and_names_an_unknown_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    root = ["reproduce.py", "--root", str(tmp_path), "--registry", f"file://{tmp_path}/r"]
    monkeypatch.setattr(sys, "argv", [*root, "list", "--seeds", "0"])
    reproduce.main()
    lines = capsys.readouterr().out.splitlines()
    n = len(reproduce._runs([], seeds=[0]))
    assert len(lines) == n + 1 and lines[0].startswith("todo")
    assert (
        lines[-1]
        == f"{n} runs to go: about 0.0 run-hours, and {n} runs of an algorithm not measured yet"
    )
    monkeypatch.setattr(sys, "argv", [*root, "list", "--seeds", "0", "--algos", "vdn"])
    reproduce.main()
    vdn = [line.split()[-1] for line in capsys.readouterr().out.splitlines()[:-1]]
    assert vdn == [r.name for r in reproduce._runs([], seeds=[0]) if r.algo == "vdn"] != []
    monkeypatch.setattr(sys, "argv", [*root, "list", "nope"])
    with pytest.raises(SystemExit) as exit_:
        reproduce.main()
    assert exit_.value.code == 2 and "unknown experiment 'nope'" in capsys.readouterr().err


def test_milestones_quote_the_latest_test_before_each_budget_and_the_first_solved_step() -> None:
    wins = [(100_000, 0.0), (190_000, 0.5), (210_000, 0.95), (300_000, 0.8), (400_000, 1.0)]
    tests = [{"env_steps": s, "test_battle_won_mean": w} for s, w in wins]
    got = reproduce._milestones(tests)
    # 500K is past the last test: the run did not get there, so no number is quoted for it.
    assert got["test_win_at"] == {"200000": 0.5, "300000": 0.8, "500000": None}
    assert got["first_solved_env_steps"] == 210_000
    # Nor a window mean: the run stopped inside (400K, 500K].
    assert got["test_win_window_mean"] is None
    assert reproduce._milestones(tests[:2]) == {
        "test_win_at": {"200000": None, "300000": None, "500000": None},
        "test_win_window_mean": None,
        "first_solved_env_steps": None,
    }
    # The tests after 400K up to 500K are averaged; 400K itself and 510K are outside.
    later = [(450_000, 0.25), (500_000, 0.75), (510_000, 0.0)]
    tests += [{"env_steps": s, "test_battle_won_mean": w} for s, w in later]
    got = reproduce._milestones(tests)
    assert got["test_win_at"]["500000"] == 0.75 and got["test_win_window_mean"] == 0.5


def test_list_estimates_what_is_left_from_the_speeds_logged_so_far(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    queue = reproduce.Queue(tmp_path, f"file://{tmp_path}/r")
    (run,) = reproduce._runs(["benchmark"], maps=["5m_vs_6m"], seeds=[0])[:1]
    queue.run_dir(run).mkdir(parents=True)
    rows = [{"env_steps": s, "steps_per_s": 250.0} for s in (250_000, 500_000)]
    (queue.run_dir(run) / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    args = argparse.Namespace(queue=queue, experiments=["benchmark", "outliers"], seeds=[0])
    reproduce.cmd_list(argparse.Namespace(**vars(args), maps=["5m_vs_6m", "3s_vs_5z"], algos=None))
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"part    500,000/1,000,000  {run.name}"
    # 5m_vs_6m: RODE's 500K + grow_k's 1M at 250 steps/s; 3s_vs_5z RODE's 1M at the same
    # speed, a guess; QMIX has no speed on record anywhere.
    assert lines[-1] == (
        "5 runs to go: about 2.8 run-hours (1.1 of them for 1 runs on maps not measured yet, at"
        " their algorithm's median speed on the maps that are), and 2 runs of an algorithm"
        " not measured yet"
    )


def test_medians_group_seeds_and_count_an_unsolved_seed_as_never() -> None:
    def row(seed: int, at200: float | None, first: int | None, last: float, steps: int) -> dict:
        at = {"200000": at200, "300000": None, "500000": None}
        window = None if at200 is None else at200 + 0.1
        return {
            "run": f"benchmark-rode-3s_vs_5z-s{seed}",
            "seed": seed,
            "env_steps": steps,
            "budget": 1000,
            "test_win_at": at,
            "test_win_window_mean": window,
            "first_solved_env_steps": first,
            "test_win_rate": last,
        }

    table = [
        row(0, 0.2, 300_000, 1.0, 1000),
        row(1, 0.4, None, 0.5, 1000),
        row(2, None, 500_000, 0.9, 1000),
        row(3, 0.0, None, 0.0, 10),  # stopped short: in the milestones, not in the final figures
    ]
    (group,) = reproduce._medians(table)
    assert group["variant"] == "benchmark-rode-3s_vs_5z" and group["seeds"] == [0, 1, 2, 3]
    assert group["finished_seeds"] == [0, 1, 2]
    assert group["test_win_at"] == {"200000": pytest.approx(0.2), "300000": None, "500000": None}
    assert group["test_win_window_mean"] == pytest.approx(0.3)  # median of 0.3, 0.5, 0.1
    assert group["first_solved_env_steps"] == 500_000 and group["final_test_win"] == 0.9
    (most_unsolved,) = reproduce._medians(table[1:2])
    assert most_unsolved["first_solved_env_steps"] is None
    (unfinished,) = reproduce._medians(table[3:])
    assert unfinished["first_solved_env_steps"] is None and unfinished["final_test_win"] is None
    assert (
        "| benchmark-rode-3s_vs_5z | 0, 1, 2, 3 | 0.200 | - | - | 0.300 | 0, 1, 2 | 500,000 |"
        " 0.900 |" in (reproduce._medians_markdown([group]))
    )


def test_figures_leave_out_a_partial_seed_while_another_seed_has_finished() -> None:
    runs = reproduce._runs(["benchmark"], maps=["3s_vs_5z"], seeds=[0, 1])  # rode, qmix x2
    steps = {runs[0]: 1_000_000, runs[2]: 250_000, runs[3]: 250_000}  # qmix s0 not started
    table = [{"run": r.name, "env_steps": n, "budget": r.steps} for r, n in steps.items()]
    # RODE: seed 0 finished, so seed 1 waits; QMIX: seed 1 is all there is, so it is shown.
    assert reproduce._plotted(list(steps), table) == [runs[0], runs[3]]
