"""The reproduction grids: sweep specs over committed run dirs. Their runs are valid configs,
the runs they share agree, and ``rode sweep`` continues such a grid the way a later session
would: finished runs are left alone, part-way ones go on from resume/, new ones start, and the
``--hours`` deadline stops runs with a checkpoint there; ``report`` and ``values`` read it all."""

from __future__ import annotations

import argparse
import fcntl
import importlib.util
import json
import sys
from pathlib import Path
from typing import Any

import pytest
from short_runs import TINY

from rode.checkpoint import read_metadata
from services.registry import open_registry
from services.sweep import parse_spec, run_sweep
from services.sweep.spec import load_spec
from services.sweep.storage import LOCK, RESUME, kept_steps

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("reproduce", ROOT / "benchmarks" / "reproduce.py")
reproduce = importlib.util.module_from_spec(_spec)
sys.modules["reproduce"] = reproduce
_spec.loader.exec_module(reproduce)


def test_every_grid_is_a_spec_whose_shared_runs_agree() -> None:
    """Loading the specs checked every trial's config; a run dir named by several specs (the
    benchmark's runs, the grids' baselines) must be the same run in each."""
    configs: dict[str, dict[str, Any]] = {}
    for grid in reproduce.GRIDS:
        spec = load_spec(ROOT / "benchmarks" / "sweeps" / f"{grid}.yaml")
        assert str(spec.run_dirs).endswith("/benchmarks/queue") and spec.name == grid
        for point in spec.points():
            config = spec.config(point).to_dict()
            assert configs.setdefault(spec.run_path(point), config) == config, point
    runs = {r for grid in reproduce.EXPERIMENTS.values() for r in grid}
    assert len({r.name for r in runs}) == len({r.path for r in runs}) == len(configs)


def test_a_part_way_run_continues_with_the_config_it_started_with() -> None:
    """What is committed under benchmarks/queue: each run dir with a resume/ checkpoint goes on
    under its spec with the config its run.json holds (keys added since take their defaults,
    as ``rode train --resume`` gives them), from a checkpoint of that run."""
    queue = reproduce.Queue(reproduce.QUEUE, reproduce.REGISTRY)
    for grid in reproduce.GRIDS:
        spec = load_spec(ROOT / "benchmarks" / "sweeps" / f"{grid}.yaml")
        for point, run in zip(spec.points(), reproduce.EXPERIMENTS[grid], strict=True):
            run_dir = queue.run_dir(run)
            if not (run_dir / RESUME).is_dir() or not (run_dir / "run.json").exists():
                continue
            started = json.loads((run_dir / "run.json").read_text())["config"]
            config = spec.config(point, started).to_dict()
            assert {k: config[k] for k in started} == started, run_dir
            kept = read_metadata(run_dir / RESUME)
            assert kept["name"] == run.name and kept["config"]["seed"] == started["seed"]
            assert queue.done_steps(run) >= kept["env_steps"]


def test_grids_share_the_benchmark_runs_as_their_baseline() -> None:
    benchmark = set(reproduce.EXPERIMENTS["benchmark"])
    c5 = [r for r in reproduce.EXPERIMENTS["interval"] if r.exp == "benchmark"]
    baseline = [r for r in reproduce.EXPERIMENTS["ablation"] if r.exp == "benchmark"]
    beside_vdn = [r for r in reproduce.EXPERIMENTS["vdn"] if r.algo != "vdn"]
    td = reproduce.EXPERIMENTS["td_lambda"]
    beside_td = [r for r in td if r.exp == "benchmark"]
    assert len(c5) == 3 and len(baseline) == 12 and len(beside_vdn) == len(benchmark)
    assert len(beside_td) == 6 and all(r.sets == () for r in beside_td)
    assert all(r.sets == ("td_lambda=0.3",) for r in td if r.exp == "td_lambda")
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
    (transfer,) = reproduce.EXPERIMENTS["transfer"]
    assert transfer.keep_checkpoint and transfer.steps == 2_000_000
    assert transfer.sets[-1] == "last_action_input=false"


DONE, NEW, LOCKED = "toy/toy-done-s0", "toy/toy-new-s2", "toy/toy-locked-s3"
PART = "toy/toy-part-s1"
BUDGET = 400  # of the finished and the new run
# The first session's deadline: Tune and two trials take half of it to start on 2 cores, and
# longer beside other work, so a session that left the runs short of it gets a longer one.
DEADLINES_S = (60, 120, 240)


def _rows(run_dir: Path) -> list[dict[str, Any]]:
    """The run's metrics rows; none before its first log interval (a loaded machine can reach
    the deadline first)."""
    path = run_dir / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def _grid(tmp_path: Path, trials: list[dict[str, Any]], **keys: Any) -> Any:
    (tmp_path / "queue").mkdir(exist_ok=True)
    return parse_spec(
        {
            "name": "toy",
            "base": TINY,
            "steps": BUDGET,
            "run_dirs": str(tmp_path / "queue"),
            "storage": str(tmp_path / "sweeps"),
            "registry": f"file://{tmp_path}/registry",
            "trials": trials,
            **keys,
        }
    )


def test_a_grid_over_committed_run_dirs_continues_where_each_run_stands(
    ray_session: None,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A first session trains one run to its budget and stops another at the deadline; a
    later one (the registry gone, the run dirs as git keeps them) runs the same grid with a
    run added: the finished run is not trained again, the part-way one goes on from its
    resume/ checkpoint, the new one starts at 0, and one that another sweep holds is skipped.
    The part-way run's budget is set past where the deadline left it, so the test ends."""
    queue = tmp_path / "queue"
    done = {"seed": 0, "run": DONE}
    for deadline in DEADLINES_S:
        trials = [done, {"seed": 1, "steps": 10**7, "run": PART}]
        run_sweep(_grid(tmp_path, trials, time_budget_s=deadline), quiet=True)
        finished = [row["env_steps"] for row in _rows(queue / DONE)][-1:] == [BUDGET]
        if finished and kept_steps(queue / PART):
            break
    stopped = kept_steps(queue / PART)
    assert stopped is not None and 0 < stopped < 10**7, "the deadline left no checkpoint"
    assert all(row["env_steps"] <= stopped for row in _rows(queue / PART))
    assert _rows(queue / DONE)[-1]["env_steps"] == BUDGET and not (queue / DONE / RESUME).exists()
    done_rows = (queue / DONE / "metrics.jsonl").read_text()
    part_rows = _rows(queue / PART)
    (tmp_path / "registry").rename(tmp_path / "registry-of-the-first-machine")

    later = [done, {"seed": 1, "steps": stopped + 400, "run": PART}, {"seed": 2, "run": NEW}]
    later.append({"seed": 3, "run": LOCKED})
    (queue / LOCKED).mkdir(parents=True)
    with (queue / LOCKED / LOCK).open("a") as held:  # another sweep is training it
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        summary = run_sweep(_grid(tmp_path, later), quiet=True)
    assert (queue / DONE / "metrics.jsonl").read_text() == done_rows
    registry = open_registry(f"file://{tmp_path}/registry")
    assert registry.list("toy-done-s0") == []  # not trained, so not saved again
    resumed = _rows(queue / PART)
    assert resumed[: len(part_rows)] == part_rows
    after = resumed[len(part_rows)]["env_steps"]
    with capsys.disabled():
        print(f"part-way run: stopped at {stopped} ({deadline} s deadline), resumed at {after}")
    assert stopped < after <= stopped + TINY["log_interval"]
    assert resumed[-1]["env_steps"] == stopped + 400 and not (queue / PART / RESUME).exists()
    assert [v["metadata"]["env_steps"] for v in registry.list("toy-part-s1")] == [stopped + 400]
    assert [r["env_steps"] for r in _rows(queue / NEW)] == [200, 400]
    assert not (queue / LOCKED / "metrics.jsonl").exists()
    assert "unfinished" in capsys.readouterr().err  # the locked run is left for later
    by_run = {row["trial"]: row for row in summary}
    assert sorted(by_run) == ["toy-done-s0", "toy-new-s2", "toy-part-s1"]
    assert all(row["finished"] for row in summary)

    # reproduce.py reads the grid as it read the queue's runs.
    monkeypatch.setitem(reproduce.EXPERIMENTS, "toy", reproduce.spec_runs(_grid(tmp_path, later)))
    reader = reproduce.Queue(queue, f"file://{tmp_path}/registry")
    out = tmp_path / "results"
    reproduce.cmd_report(argparse.Namespace(queue=reader, experiments=["toy"], out=out))
    table = {row["run"]: row for row in json.loads((out / "toy" / "runs.json").read_text())}
    assert {name: row["env_steps"] for name, row in table.items()} == {
        "toy-done-s0": BUDGET,
        "toy-part-s1": stopped + 400,
        "toy-new-s2": BUDGET,
    }
    assert (out / "toy" / "learning_curves.png").stat().st_size > 0
    measure = {"experiments": ["toy"], "out": out, "every_version": False}
    reproduce.cmd_values(argparse.Namespace(queue=reader, **measure))
    values = json.loads((out / "values.json").read_text())
    assert sorted((r["run"], r["env_steps"]) for r in values) == [
        ("toy-new-s2", BUDGET),
        ("toy-part-s1", stopped + 400),
    ]  # the finished run's checkpoint is in the first machine's registry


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
    monkeypatch.setattr(sys, "argv", [*root, "run", "authors", "--parallel", "2"])
    with pytest.raises(SystemExit) as exit_:
        reproduce.main()
    assert (
        exit_.value.code == 2 and "rode sweep benchmarks/sweeps/EXP.yaml" in capsys.readouterr().err
    )


def test_milestones_quote_the_latest_test_before_each_budget_and_the_first_solved_step() -> None:
    wins = [(100_000, 0.0), (190_000, 0.5), (210_000, 0.95), (300_000, 0.8), (400_000, 1.0)]
    tests = [{"env_steps": s, "test_battle_won_mean": w} for s, w in wins]
    got = reproduce._milestones(tests, 1_000_000)
    # 500K is past the last test: the run did not get there, so no number is quoted for it.
    assert got["test_win_at"] == {"200000": 0.5, "300000": 0.8, "500000": None}
    assert got["first_solved_env_steps"] == 210_000
    # Nor a window mean: the run stopped inside (400K, 500K].
    assert got["test_win_window_mean"] is None
    assert reproduce._milestones(tests[:2], 1_000_000) == {
        "test_win_at": {"200000": None, "300000": None, "500000": None},
        "test_win_window_mean": None,
        "test_win_last_mean": None,
        "first_solved_env_steps": None,
    }
    # The tests after 400K up to 500K are averaged; 400K itself and 510K are outside.
    later = [(450_000, 0.25), (500_000, 0.75), (510_000, 0.0)]
    tests += [{"env_steps": s, "test_battle_won_mean": w} for s, w in later]
    got = reproduce._milestones(tests, 1_000_000)
    assert got["test_win_at"]["500000"] == 0.75 and got["test_win_window_mean"] == 0.5
    assert got["test_win_last_mean"] is None  # 1M's last 100K not reached
    # A 510K budget's last 100K: (410K, 510K].
    assert reproduce._milestones(tests, 510_000)["test_win_last_mean"] == pytest.approx(1 / 3)


def test_list_estimates_what_is_left_from_the_speeds_logged_so_far(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    queue = reproduce.Queue(tmp_path, f"file://{tmp_path}/r")
    (run,) = reproduce._runs(["benchmark"], maps=["5m_vs_6m"], seeds=[0])[:1]
    queue.run_dir(run).mkdir(parents=True)
    rows = [{"env_steps": s, "steps_per_s": 250.0} for s in (250_000, 500_000)]
    (queue.run_dir(run) / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (queue.run_dir(run) / "run.json").write_text(json.dumps({"config": {"algo": run.algo}}))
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
            "test_win_last_mean": last - 0.1,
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
    assert group["test_win_last_mean"] == pytest.approx(0.8)  # finished seeds: 0.9, 0.4, 0.8
    (most_unsolved,) = reproduce._medians(table[1:2])
    assert most_unsolved["first_solved_env_steps"] is None
    (unfinished,) = reproduce._medians(table[3:])
    assert unfinished["first_solved_env_steps"] is None and unfinished["final_test_win"] is None
    assert unfinished["test_win_last_mean"] is None
    assert (
        "| benchmark-rode-3s_vs_5z | 0, 1, 2, 3 | 0.200 | - | - | 0.300 | 0, 1, 2 | 500,000 |"
        " 0.900 | 0.800 |" in (reproduce._medians_markdown([group]))
    )


def test_figures_leave_out_a_partial_seed_while_another_seed_has_finished() -> None:
    runs = reproduce._runs(["benchmark"], maps=["3s_vs_5z"], seeds=[0, 1])  # rode, qmix x2
    steps = {runs[0]: 1_000_000, runs[2]: 250_000, runs[3]: 250_000}  # qmix s0 not started
    table = [{"run": r.name, "env_steps": n, "budget": r.steps} for r, n in steps.items()]
    # RODE: seed 0 finished, so seed 1 waits; QMIX: seed 1 is all there is, so it is shown.
    assert reproduce._plotted(list(steps), table) == [runs[0], runs[3]]
