"""Resume after the training process is killed: continue from the last registry version."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from services.registry import open_registry

RODE = [sys.executable, "-m", "services.cli"]


def test_resume_after_kill_continues_from_last_version(tmp_path: Path) -> None:
    reg_url = f"file://{tmp_path}/reg"
    common = ["--local", "--registry", reg_url, "--clustering", "inline", "--quiet"]
    first = subprocess.Popen(
        [
            *RODE,
            "train",
            "--map",
            "toy/rendezvous",
            "--steps",
            "200000",
            "--name",
            "r",
            "--run-dir",
            str(tmp_path / "run"),
            "--set",
            "checkpoint_interval=1000",
            *common,
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    registry = open_registry(reg_url, None)
    deadline = time.time() + 120
    try:
        while not ((tmp_path / "reg").exists() and registry.list("r")):
            assert first.poll() is None, first.stderr.read().decode()[-2000:]
            assert time.time() < deadline, "no checkpoint within 120 s"
            time.sleep(0.5)
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    saved = registry.show("r@latest")["metadata"]
    saved_steps = saved["env_steps"]
    assert saved_steps >= 1000

    target = saved_steps + 1000
    out = subprocess.run(
        [
            *RODE,
            "train",
            "--resume",
            "r",
            "--steps",
            str(target),
            "--run-dir",
            str(tmp_path / "run"),
            *common,
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert summary["env_steps"] == target
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    steps = [r["env_steps"] for r in rows]
    assert steps == sorted(set(steps))  # rows logged after the checkpoint were moved aside
    resumed = [r for r in rows if r["env_steps"] > saved_steps]
    assert resumed and min(r["env_steps"] for r in resumed) <= saved_steps + 1000
    latest = registry.show("r@latest")["metadata"]
    assert latest["env_steps"] == target
    assert latest["learner_steps"] > saved["learner_steps"]
    first_resumed = min(
        (v for v in registry.list("r") if v["version"] > saved["version"]),
        key=lambda v: v["version"],
    )
    assert first_resumed["parent_version"] == saved["version"]
