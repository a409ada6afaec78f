"""``rode sweep`` on a real local Ray (the session's, see conftest): a grid whose driver is
killed resumes without retraining and is reported, ASHA stops the worst trial, and bad specs
are refused before any trial starts. Starting Tune costs seconds, so one killed-and-resumed
grid serves two tests."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from importlib.util import find_spec
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import yaml
from short_runs import TINY

from services.cli import main
from services.registry import open_registry
from services.sweep import parse_spec, run_sweep
from services.sweep.spec import trial_points
from services.sweep.storage import RUN_DIR

RODE = [sys.executable, "-m", "services.cli"]
GRID = {"seed": [0, 1], "td_lambda": [0.0, 0.5]}
BUDGET = 1200
STEPS = list(range(200, BUDGET + 1, 200))  # the rows of a trial


def _spec(tmp_path: Path, **keys: Any) -> dict[str, Any]:
    return {
        "name": "t",
        "base": TINY,
        "steps": 600,
        "storage": str(tmp_path / "sweeps"),
        "registry": f"file://{tmp_path}/registry",
        **keys,
    }


def _rows(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _trial_dirs(sweep_dir: Path) -> list[Path]:
    """A sweep's trial directories in the order the trials started (Tune's trial ids)."""
    if not sweep_dir.is_dir():
        return []
    return sorted(p for p in sweep_dir.iterdir() if re.fullmatch(r"[0-9a-f]+_\d{5}", p.name))


def _tune_recorded(sweep_dir: Path, trial: Path, index: int) -> bool:
    """Whether Tune's experiment state on disk names a checkpoint of the trial from ``index``
    on: where a resume goes back to. The state keeps each trial's checkpoint manager as a
    hex-encoded pickle, whose path strings are plain UTF-8; the manager keeps only the latest
    checkpoints, so an earlier one may already be gone from it."""
    name = re.compile(rb"%s/checkpoint_(\d{6})" % re.escape(trial.name.encode()))
    for state in sweep_dir.glob("experiment_state-*.json"):
        try:
            trial_data = json.loads(state.read_text())["trial_data"]
        except (json.JSONDecodeError, KeyError):
            continue  # caught mid-write
        for _, trial_json in trial_data:
            manager = bytes.fromhex(
                json.loads(trial_json).get("checkpoint_manager", {}).get("value", "")
            )
            if any(int(i) >= index for i in name.findall(manager)):
                return True
    return False


def test_asha_stops_the_trial_worst_at_the_grace_period(ray_session: None, tmp_path: Path) -> None:
    """epsilon is 0.05 at 200 steps with a 200-step anneal and about 1 with a long one: the
    second trial is worse (mode min) at the grace period and must stop there."""
    spec = parse_spec(
        _spec(
            tmp_path,
            steps=800,
            grid={"epsilon_anneal_steps": [200, 1_000_000]},
            metric="epsilon",
            mode="min",
            scheduler={"kind": "asha", "grace_period": 200, "reduction_factor": 2},
            max_concurrent=1,
        )
    )
    rows = run_sweep(spec, quiet=True)
    steps = {r["config"]["epsilon_anneal_steps"]: r["env_steps"] for r in rows}
    assert steps == {200: 800, 1_000_000: 200}
    assert {r["config"]["epsilon_anneal_steps"]: r["finished"] for r in rows} == {
        200: True,
        1_000_000: False,
    }
    assert [r["trial"] for r in rows if r["checkpoint"]] == [rows[0]["trial"]]


def _wait_for(what: str, done: Any, driver: subprocess.Popen[bytes], log: Path) -> None:
    deadline = time.time() + 120
    while not done():
        assert driver.poll() is None, f"driver exited: {log.read_text()[-2000:]}"
        assert time.time() < deadline, f"no {what} within 120 s"
        time.sleep(0.2)


@pytest.fixture(scope="module")
def resumed(ray_session: None, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A 2x2 grid run by a ``rode sweep`` process (one trial at a time) that is killed once the
    first trial has finished and the second has saved twice, then ``rode sweep --resume``:
    what the two tests below look at. Both drivers join the session's Ray."""
    import ray

    tmp_path = tmp_path_factory.mktemp("resumed")
    spec_path = tmp_path / "grid.yaml"
    keys = _spec(tmp_path, steps=BUDGET, grid=GRID, max_concurrent=1)
    # The kill comes at the second trial's second checkpoint, 300 of its 1,200 steps: the
    # 900 left keep it from finishing before the kill lands (at 600, a fast toy run did).
    keys["base"] = {**TINY, "checkpoint_interval": 150}
    spec_path.write_text(yaml.safe_dump(keys))
    sweep_dir = tmp_path / "sweeps" / "t"
    address = ["--ray-address", ray.get_runtime_context().gcs_address, "--quiet"]
    env = {**os.environ, "TUNE_GLOBAL_CHECKPOINT_S": "0"}  # Tune's state after every step
    log = tmp_path / "driver.log"
    with log.open("wb") as err:
        driver = subprocess.Popen(
            [*RODE, "sweep", str(spec_path), *address], stdout=err, stderr=err, env=env
        )
        try:
            # The second trial's second checkpoint is on disk and in Tune's saved experiment
            # state (the dir alone is not enough: under load the state was written after the
            # kill, and the resume went back to the first checkpoint).
            def second_saved_twice() -> bool:
                trials = _trial_dirs(sweep_dir)
                return len(trials) == 2 and _tune_recorded(sweep_dir, trials[1], 1)

            _wait_for("second checkpoint of the second trial", second_saved_twice, driver, log)
        finally:
            driver.send_signal(signal.SIGKILL)
            driver.wait()
    first, second = _trial_dirs(sweep_dir)
    before = {
        "first_rows": (first / RUN_DIR / "metrics.jsonl").read_text(),
        "killed_at": _rows(second / RUN_DIR / "metrics.jsonl")[-1]["env_steps"],
    }
    resumed = subprocess.run(
        [*RODE, "sweep", "--resume", str(sweep_dir), *address],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    summary = json.loads((sweep_dir / "summary.json").read_text())["trials"]
    return {"tmp": tmp_path, "sweep_dir": sweep_dir, "summary": summary, **before}


def test_a_grid_runs_every_trial_reports_and_registers_them(resumed: dict[str, Any]) -> None:
    rows, sweep_dir = resumed["summary"], resumed["sweep_dir"]
    assert sorted((r["config"]["seed"], r["config"]["td_lambda"]) for r in rows) == [
        (0, 0.0),
        (0, 0.5),
        (1, 0.0),
        (1, 0.5),
    ]
    registry = open_registry(f"file://{resumed['tmp']}/registry")
    for row in rows:
        assert row["finished"] and row["env_steps"] == BUDGET
        assert row["final_test_win"] == 0.0  # the toy task has no battles to win
        assert row["best_test_win"] == 0.0 and row["first_step_test_win_0.9"] is None
        (version,) = registry.list(row["trial"])
        assert version["metadata"]["env_steps"] == BUDGET
        assert row["checkpoint"] == f"{row['trial']}@1"
        run = Path(row["run_dir"])
        steps = [r["env_steps"] for r in _rows(run / "metrics.jsonl")]
        assert steps == STEPS, (row["trial_id"], steps)
        assert (run / "learning_curves.png").stat().st_size > 0
        assert list(run.parent.glob("events.out.tfevents.*")), "no TensorBoard events"
    assert len({r["trial"] for r in rows}) == 4
    table = (sweep_dir / "summary.md").read_text().splitlines()
    assert table[2].startswith("| trial | seed | td_lambda | env steps |")
    assert len(table) == 4 + 4  # title, blank line, head, rule, a row per trial
    assert (sweep_dir / "learning_curves.png").stat().st_size > 0


def test_a_killed_driver_resumes_without_retraining_finished_trials(
    resumed: dict[str, Any],
) -> None:
    first, second = _trial_dirs(resumed["sweep_dir"])[:2]
    assert _rows(first / RUN_DIR / "metrics.jsonl")[-1]["env_steps"] == BUDGET
    assert (first / RUN_DIR / "metrics.jsonl").read_text() == resumed["first_rows"]
    killed_at = resumed["killed_at"]
    assert killed_at < BUDGET, "the second trial finished before the driver was killed"
    # Every row once, up to the budget; and in Tune's own record, the first row after the
    # restore continues from the checkpoint instead of starting over.
    second_steps = [r["env_steps"] for r in _rows(second / RUN_DIR / "metrics.jsonl")]
    assert second_steps == STEPS, second_steps
    restored = [r for r in _rows(second / "result.json") if r["iterations_since_restore"] == 1]
    print(f"killed at {killed_at}; first row after resume at {restored[-1]['env_steps']}")
    assert 200 < restored[-1]["env_steps"] <= killed_at + 200


@pytest.mark.parametrize(
    ("keys", "message"),
    [
        ({"grid": {"lrr": [1e-3]}}, "unknown config key 'lrr'"),
        ({"base": {**TINY, "n_roles": "three"}}, "n_roles='three': expected int"),
        ({"grid": {"seed": [0, 1.5]}}, "seed=1.5: expected int"),
        ({"search": {"lr": {"gaussian": [0, 1]}}}, "search.lr: expected one of"),
        ({"sceduler": {"kind": "asha"}}, "unknown key 'sceduler'"),
        ({"num_samples": "4"}, "num_samples='4': expected int"),
        ({"search": {"td_lambda": {"uniform": [0.5, 1.5]}}}, "td_lambda=1.5: must be in [0, 1]"),
        ({"trials": [{"seed": 0, "run": "a"}]}, "trials[0].run: names a run dir, so the spec"),
        ({"grid": GRID, "trials": [{"seed": 2}]}, "trials[0].seed: in grid too, so a list of"),
        ({"grid": GRID, "trials": [{"seed": [5]}]}, "trials[0].seed: 5 is not in grid.seed"),
        (
            {"search": {"lr": {"uniform": [0, 1]}}, "trials": [{"lr": 1e-3}]},
            "trials[0].lr: also in search",
        ),
        ({"run_dirs": "q", "trials": [{"run": "x/{mapp}"}]}, "run 'x/{mapp}': no 'mapp'"),
        ({"run_dirs": "nowhere", "trials": [{"run": "x"}]}, "run_dirs: no directory"),
        ({"run_dirs": "q", "grid": GRID, "trials": [{"run": "x-{seed}"}]}, "share a run dir"),
        ({"run_dirs": "q", "search": {"lr": {"uniform": [0, 1]}}}, "trials known up front"),
        ({"run_dirs": "q", "storage": "s3://bucket/sweeps"}, "must be local paths"),
        ({"trials": [{"seed": "zero"}]}, "seed='zero': expected int"),
        pytest.param(
            {"callbacks": ["mlflow"]},
            "callbacks: mlflow is not installed (pip install mlflow)",
            marks=pytest.mark.skipif(find_spec("mlflow") is not None, reason="mlflow installed"),
        ),
    ],
)
def test_a_bad_spec_is_refused_in_one_line_before_any_trial(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], keys: dict[str, Any], message: str
) -> None:
    spec_path = tmp_path / "bad.yaml"
    spec_path.write_text(yaml.safe_dump(_spec(tmp_path, **keys)))
    assert main(["sweep", str(spec_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("rode sweep: error: "), err
    assert message in err, err
    assert not (tmp_path / "sweeps").exists()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--hours", "0"], "time_budget_s=0.0: must be positive"),
        (["--parallel", "-1"], "max_concurrent=-1: must be positive"),
    ],
)
def test_hours_and_parallel_set_the_spec_keys_and_are_checked_as_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], options: list[str], message: str
) -> None:
    spec_path = tmp_path / "s.yaml"
    spec_path.write_text(yaml.safe_dump(_spec(tmp_path)))
    assert main(["sweep", str(spec_path), *options]) == 2
    assert message in capsys.readouterr().err
    assert main(["sweep", "--report", str(tmp_path), "--hours", "1"]) == 2
    assert "--hours and --parallel go with a SPEC" in capsys.readouterr().err


def test_trials_run_at_every_grid_combination_in_the_spec_order(tmp_path: Path) -> None:
    """A grid that is no product: seed-major, a baseline beside each variant, its run dirs
    named by templates of the trial's values (as benchmarks/sweeps/ has them)."""
    (tmp_path / "queue").mkdir()
    spec = parse_spec(
        _spec(
            tmp_path,
            grid={"seed": [0, 1], "td_lambda": [0.0]},
            trials=[
                {"algo": "qmix", "run": "base/qmix-s{seed}"},
                {"algo": "vdn", "lr": 1e-3, "run": "lr/vdn-{lr}-s{seed}"},
            ],
            run_dirs=str(tmp_path / "queue"),
        )
    )
    points = spec.points()
    assert [(p["seed"], p["algo"]) for p in points] == [
        (0, "qmix"),
        (0, "vdn"),
        (1, "qmix"),
        (1, "vdn"),
    ]
    assert [spec.run_path(p) for p in points[:2]] == ["base/qmix-s0", "lr/vdn-0.001-s0"]
    assert spec.trial_name(points[1]) == "vdn-0.001-s0"  # the run dir's name
    assert spec.varied == ["seed", "td_lambda", "algo", "lr"]
    assert spec.config(points[1]).lr == 1e-3 and spec.config(points[0]).lr != 1e-3
    assert spec.run_dirs == str(tmp_path / "queue")


def test_a_trial_entry_narrows_a_grid_key_to_the_values_it_lists(tmp_path: Path) -> None:
    """``seed: [0]`` in an entry: that trial at seed 0 only, in its place in the seed-major
    order, with the grid's scalar value in its point (a baseline's first seed before the
    others' last ones)."""
    spec = parse_spec(
        _spec(
            tmp_path,
            grid={"seed": [0, 1, 2], "td_lambda": [0.0, 0.5]},
            trials=[{"algo": "qmix"}, {"algo": "vdn", "seed": [0], "td_lambda": [0.5, 0.0]}],
        )
    )
    points = spec.points()
    assert [(p["seed"], p["td_lambda"], p["algo"]) for p in points] == [
        (0, 0.0, "qmix"),
        (0, 0.0, "vdn"),
        (0, 0.5, "qmix"),
        (0, 0.5, "vdn"),
        (1, 0.0, "qmix"),
        (1, 0.5, "qmix"),
        (2, 0.0, "qmix"),
        (2, 0.5, "qmix"),
    ]
    assert list(points[1]) == ["seed", "td_lambda", "algo"]
    assert spec.config(points[3]).td_lambda == 0.5 and spec.config(points[3]).algo == "vdn"


def test_a_search_space_is_checked_at_its_ends(tmp_path: Path) -> None:
    """YAML reads 1e-4 as text: the bounds become numbers; each end of each space is a config
    that must build, beside every grid point."""
    spec = parse_spec(
        _spec(
            tmp_path,
            grid={"seed": [0, 1]},
            search={"lr": {"loguniform": ["1e-4", "1e-3"]}, "n_roles": {"choice": [2, 4]}},
            num_samples=3,
        )
    )
    assert spec.search == {"lr": {"loguniform": [1e-4, 1e-3]}, "n_roles": {"choice": [2, 4]}}
    assert spec.varied == ["seed", "lr", "n_roles"]
    points = trial_points(spec)
    assert {(p["seed"], p["lr"], p["n_roles"]) for p in points} == {
        (seed, lr, k) for seed in (0, 1) for lr, k in ((1e-4, 2), (1e-3, 2), (1e-4, 4))
    }
    assert spec.trial_name(points[0]).startswith("t-toy-rendezvous-qmix-s0-")
    assert spec.trial_name(points[0]) != spec.trial_name(points[1])


@pytest.mark.parametrize(("cpus", "threads"), [(1, 1), (0.5, 1), (2, 2), (4, 2)])
def test_a_trial_gets_a_second_learner_thread_only_with_two_cores(
    tmp_path: Path, cpus: float, threads: int
) -> None:
    """Trials share the machine's cores: one given a core unrolls in turn, also when it
    continues from a checkpoint whose config predates the key."""
    from services.sweep.trial import _resumed

    spec = parse_spec(_spec(tmp_path, grid={"seed": [0]}, cpus_per_trial=cpus))
    point = spec.points()[0]
    assert _resumed(spec, point, None).learner_unroll_threads == threads
    old = spec.config(point).to_dict()
    del old["learner_unroll_threads"]
    kept = SimpleNamespace(metadata={"config": old})  # what _resumed reads of a checkpoint
    assert _resumed(spec, point, kept).learner_unroll_threads == threads  # type: ignore[arg-type]
