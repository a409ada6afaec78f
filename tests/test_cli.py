"""The ``rode`` CLI: bad input is exit 2 with one line naming it; a tiny train + eval works."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def rode(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=180,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"},
    )


def train_args(tmp: Path, *extra: str) -> list[str]:
    return [
        "train",
        "--local",
        "--run-dir",
        str(tmp / "run"),
        "--registry",
        f"file://{tmp / 'reg'}",
        "--clustering",
        "inline",
        "--quiet",
        *extra,
    ]


def _bad_files(tmp: Path) -> None:
    (tmp / "bad.yaml").write_text("steps: [1, 2\n")
    (tmp / "badkey.yaml").write_text("not_a_key: 3\n")


def _check_one_line(code: int, stderr: str, named: str) -> None:
    lines = stderr.strip().splitlines()
    assert code == 2, stderr
    assert len(lines) == 1, stderr
    assert named in lines[0]
    assert "Traceback" not in stderr


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (["--map", "no_such_map"], "no_such_map"),
        (["--set", "lerning_rate=0.1"], "lerning_rate"),
        (["--set", "batch_size=lots"], "batch_size"),
        (["--config", "{tmp}/bad.yaml"], "bad.yaml"),
    ],
)
def test_bad_input_subprocess(extra: list[str], named: str, tmp_path: Path) -> None:
    """The real entry point: exit status 2 and exactly one stderr line naming the problem."""
    _bad_files(tmp_path)
    extra = [e.format(tmp=tmp_path) for e in extra]
    result = rode(*train_args(tmp_path, *extra), cwd=tmp_path)
    _check_one_line(result.returncode, result.stderr, named)
    assert not (tmp_path / "reg").exists() or not list((tmp_path / "reg").rglob("*.json"))


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (["--map", "nopkg/no_env_v0"], "nopkg/no_env_v0"),
        (["--set", "lr=fast"], "lr"),
        (["--set", "agent_id_input=maybe"], "agent_id_input"),
        (["--set", "algo=ppo"], "algo"),
        (["--set", "n_roles=1"], "n_roles"),
        (["--set", "novalue"], "novalue"),
        (["--map", "mpe2/simple_spread_v4", "--set", "outlier_rule=authors"], "outlier_rule"),
        (["--set", "epsilon_reanneal_steps=0"], "epsilon_reanneal_steps"),
        (["--config", "{tmp}/missing.yaml"], "missing.yaml"),
        (["--config", "{tmp}/badkey.yaml"], "not_a_key"),
    ],
)
def test_bad_input_in_process(
    extra: list[str], named: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """More cases through ``services.cli.main`` itself, without a process start each."""
    from services.cli import main

    _bad_files(tmp_path)
    extra = [e.format(tmp=tmp_path) for e in extra]
    code = main(train_args(tmp_path, *extra))
    _check_one_line(code, capsys.readouterr().err, named)


def test_version_is_the_installed_release(capsys: pytest.CaptureFixture[str]) -> None:
    from importlib.metadata import version

    import rode
    from services.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert rode.__version__ == version("rode")
    assert capsys.readouterr().out == f"rode {version('rode')}\n"


def test_train_then_eval(tmp_path: Path) -> None:
    train = rode(
        *train_args(tmp_path, "--map", "toy/rendezvous", "--steps", "2000", "--name", "ref"),
        cwd=tmp_path,
    )
    assert train.returncode == 0, train.stderr
    summary = json.loads(train.stdout.strip().splitlines()[-1])
    assert summary["checkpoint"] == "ref@1"
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").open()]
    assert rows and rows[-1]["env_steps"] >= 2000
    keys = {
        "env_steps",
        "episodes",
        "return_mean",
        "battle_won_mean",
        "test_return_mean",
        "test_battle_won_mean",
        "epsilon",
        "td_loss",
        "role_td_loss",
        "encoder_loss",
        "q_taken_mean",
        "test_overestimate",
        "role_counts",
        "steps_per_s",
    }
    assert keys <= set(rows[-1]), keys - set(rows[-1])
    assert not list(tmp_path.rglob("*.pt")) and not list(tmp_path.rglob("*.pkl"))

    ev = rode(
        "eval",
        "ref",
        "--registry",
        f"file://{tmp_path / 'reg'}",
        "--episodes",
        "4",
        "--values",
        "--json",
        cwd=tmp_path,
    )
    assert ev.returncode == 0, ev.stderr
    out = json.loads(ev.stdout)
    assert {"episodes", "battle_won_mean", "return_mean"} <= set(out)
    assert out["value_episodes"] == 4  # toy episodes all end, so every one is compared
    assert out["overestimate"] == pytest.approx(out["q_tot_mean"] - out["return_to_go_mean"])
    assert out["episodes"] == 4
    assert 0.0 <= out["return_mean"] <= 10.0 and 0.0 <= out["battle_won_mean"] <= 1.0

    missing = rode("eval", "nothere", "--registry", f"file://{tmp_path / 'reg'}", cwd=tmp_path)
    assert missing.returncode == 2 and len(missing.stderr.strip().splitlines()) == 1
    assert "nothere" in missing.stderr
