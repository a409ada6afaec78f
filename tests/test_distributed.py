"""Distributed training on a real local Ray (one session-scoped cluster, see conftest)."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from rode.checkpoint import Checkpoint
from rode.config import build_config, map_preset
from rode.episode_buffer import Episode
from rode.role_action_spaces import FitRequest, RoleFit
from services.distributed.driver import DistributedOptions, DistributedTrainer
from services.distributed.replay_learner import ReplayLearner

MAP = "toy/rendezvous"


def _config(steps: int, **sets: object):
    return build_config(MAP, map_preset(MAP), sets={"steps": steps, "log_interval": 500, **sets})


class _Sink:
    def __init__(self) -> None:
        self.saved: list[Checkpoint] = []

    def __call__(self, ckpt: Checkpoint) -> str:
        self.saved.append(ckpt)
        return f"test@{len(self.saved)}"


def _trainer(tmp_path: Path, steps: int, actors: int, **sets: object) -> DistributedTrainer:
    options = DistributedOptions(actors=actors, run=f"test-{actors}")
    return DistributedTrainer(_config(steps, **sets), tmp_path, options, _Sink(), quiet=True)


def _rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in (path / "metrics.jsonl").read_text().splitlines()]


def test_two_actor_run_streams_episodes_from_both(ray_session: None, tmp_path: Path) -> None:
    trainer = _trainer(tmp_path, steps=2500, actors=2)
    final = trainer.run()
    stats = trainer.sink.saved[-1].documents["replay_learner"]
    assert stats["env_steps"] >= 2500
    rows = _rows(tmp_path)
    assert len(rows) >= 3 and rows[-1]["env_steps"] >= 2500
    for key in ("return_mean", "td_loss", "role_td_loss", "samples_per_insert", "epsilon"):
        assert key in final, key
    assert (tmp_path / "learning_curves.png").stat().st_size > 0
    sources = trainer.handle.last_sources
    assert set(sources) == {"0", "1"}
    for episodes, first_version, last_version, _ in sources.values():
        assert episodes > 10
        assert last_version > first_version  # actors picked up newer weights as they went


def test_first_batch_waits_for_episodes_the_buffer_holds(
    ray_session: None, random_episodes: Callable[..., list[Episode]]
) -> None:
    """An insert the limiter has granted but the buffer does not hold yet must not be sampled:
    CI once crashed there. ``insert`` is held just after the last episode's grant."""
    learner = ReplayLearner(_config(1000, batch_size=4).to_dict(), None, "test-first-batch")
    episodes = random_episodes(MAP, learner.config.batch_size, envs=1)
    grant, grants = learner.limiter.await_insert, []
    held, release = threading.Event(), threading.Event()

    def held_grant(timeout: float | None = None) -> bool:
        granted = grant(timeout)
        grants.append(granted)
        if len(grants) == len(episodes):
            held.set()
            release.wait(30)
        return granted

    learner.limiter.await_insert = held_grant
    inserter = threading.Thread(target=learner.insert, args=(episodes,))
    learner.start()
    inserter.start()
    try:
        assert held.wait(30)
        time.sleep(0.5)
        assert learner.stats().learner_steps == 0
        release.set()
        inserter.join(30)
        deadline = time.monotonic() + 30
        while learner.stats().learner_steps == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert learner.stats().learner_steps > 0
    finally:
        release.set()
        learner.stop()


def test_killed_rollout_actor_is_restarted(ray_session: None, tmp_path: Path) -> None:
    import ray

    trainer = _trainer(tmp_path, steps=4000, actors=2)
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(trainer.run()))
    thread.start()
    deadline = time.time() + 60
    while not trainer.handle.workers or len(trainer.handle.workers) < 2:
        assert time.time() < deadline
        time.sleep(0.2)
    time.sleep(3.0)
    ray.kill(trainer.handle.workers[0])
    thread.join(timeout=240)
    assert not thread.is_alive()
    assert result["actor_restarts"] >= 1
    assert trainer.handle.incarnations[0] >= 1
    assert result["env_steps"] >= 4000
    # The restarted incarnation produced episodes too, with current weights.
    episodes, _, last_version, incarnation = trainer.handle.last_sources["0"]
    assert episodes > 0
    assert incarnation >= 1 and last_version > 1


@pytest.mark.parametrize("actors", [1, 2])
def test_samples_per_insert_held_near_target(
    ray_session: None, tmp_path: Path, actors: int
) -> None:
    trainer = _trainer(tmp_path, steps=3000, actors=actors, samples_per_insert=16)
    final = trainer.run()
    state = trainer.sink.saved[-1].documents["replay_learner"]
    counted = state["inserts"] - 31  # episodes before the first batch owe no samples
    tolerance = 2 * 32 / counted  # the limiter's error buffer, as a ratio
    assert abs(final["samples_per_insert"] - 16) <= tolerance + 0.5


def test_roma_trains_distributed_at_its_official_rate(ray_session: None, tmp_path: Path) -> None:
    """ROMA's preset on the Ray actors: lockstep envs (a worker counts only recorded steps)
    and one 32-episode batch per 8 episodes inserted."""
    trainer = _trainer(tmp_path, steps=3000, actors=1, algo="roma")
    final = trainer.run()
    state = trainer.sink.saved[-1].documents["replay_learner"]
    assert state["env_steps"] >= 3000
    counted = state["inserts"] - 31  # episodes before the first batch owe no samples
    assert abs(final["samples_per_insert"] - 4) <= 2 * 32 / counted + 0.5
    assert "roma_ce_loss" in final and "roma_dis_loss" in final


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ray_job_submit_against_a_head_node(tmp_path: Path) -> None:
    """``ray start --head`` on free ports, ``ray job submit`` of a short run, polled."""
    bin_dir = Path(sys.executable).parent
    env = {
        **os.environ,
        "PATH": f"{bin_dir}:{os.environ['PATH']}",
        "RAY_AUTH_MODE": os.environ.get("RAY_AUTH_MODE", "disabled"),
    }
    # Every port the head opens is chosen free, so it can sit beside the session's own Ray.
    ports = {
        name: _free_port()
        for name in (
            "port",
            "dashboard-port",
            "dashboard-agent-listen-port",
            "dashboard-agent-grpc-port",
            "metrics-export-port",
            "runtime-env-agent-port",
            "node-manager-port",
            "object-manager-port",
            "ray-client-server-port",
        )
    }
    temp = Path(f"/tmp/rode-job-{os.getpid()}")
    start = [
        str(bin_dir / "ray"),
        "start",
        "--head",
        *(f"--{k}={v}" for k, v in ports.items()),
        "--dashboard-host=127.0.0.1",
        f"--temp-dir={temp}",
        "--num-cpus=2",
        "--include-dashboard=true",
        "--disable-usage-stats",
    ]
    started = subprocess.run(start, env=env, capture_output=True, text=True, timeout=120)
    assert started.returncode == 0, started.stderr[-2000:]
    try:
        address = f"http://127.0.0.1:{ports['dashboard-port']}"
        run_dir = tmp_path / "job-run"
        submit = [
            str(bin_dir / "ray"),
            "job",
            "submit",
            "--address",
            address,
            "--no-wait",
            "--",
            "rode",
            "train",
            "--map",
            MAP,
            "--steps",
            "1000",
            "--actors",
            "1",
            "--run-dir",
            str(run_dir),
            "--registry",
            f"file://{tmp_path}/reg",
            "--clustering",
            "inline",
            "--quiet",
        ]
        deadline = time.time() + 90
        while True:  # the head's job agent comes up a few seconds after `ray start` returns
            out = subprocess.run(submit, env=env, capture_output=True, text=True, timeout=120)
            if out.returncode == 0 or "No available agent" not in out.stderr:
                break
            assert time.time() < deadline, "the head's job agent never became available"
            time.sleep(2)
        assert out.returncode == 0, out.stdout[-1500:] + out.stderr[-1500:]
        words = (out.stdout + out.stderr).replace("'", " ").split()
        job_id = next(w for w in words if w.startswith("raysubmit_"))
        status = ""
        deadline = time.time() + 240

        def job(command: str) -> str:
            """``ray job COMMAND`` for this job; Ray's CLI writes to both streams."""
            done = subprocess.run(
                [str(bin_dir / "ray"), "job", command, "--address", address, job_id],
                env=env,
                capture_output=True,
                text=True,
                timeout=60,
            )
            return done.stdout + done.stderr

        while time.time() < deadline:
            status = job("status")
            if any(s in status.upper() for s in ("SUCCEEDED", "FAILED", "STOPPED")):
                break
            time.sleep(2)
        logs = job("logs")
        assert "SUCCEEDED" in status.upper(), logs[-2000:]
        assert (run_dir / "metrics.jsonl").exists()
        assert '"checkpoint": "job-run@' in logs
    finally:
        _stop_cluster(temp)


def _stop_cluster(temp: Path) -> None:
    """Stop exactly the head started above (``ray stop`` would stop every Ray on the machine):
    its processes are the ones whose command line names its temp dir."""
    import psutil

    ours = [
        p
        for p in psutil.process_iter(["cmdline"])
        if str(temp) in " ".join(p.info["cmdline"] or [])
    ]
    for proc in ours:
        proc.terminate()
    _, alive = psutil.wait_procs(ours, timeout=20)
    for proc in alive:
        proc.kill()
    shutil.rmtree(temp, ignore_errors=True)


def test_checkpoint_answers_while_a_role_fit_is_running(
    ray_session: None, random_episodes: Callable[..., list[Episode]]
) -> None:
    """A slow clustering service (the gRPC client retries for minutes) must not hold the
    network lock: the driver gives a checkpoint request 60 s."""
    config = _config(1000, batch_size=4, clustering_start_steps=1, publish_interval=1)
    learner = ReplayLearner(config.to_dict(), None, "test-slow-fit")
    fitting, release = threading.Event(), threading.Event()
    inner = learner.learner.clusterer

    class SlowClusterer:
        """A clustering service that takes its time (the gRPC client retries for minutes)."""

        def fit(self, request: FitRequest) -> RoleFit:
            fitting.set()
            release.wait(30)
            return inner.fit(request)

    learner.learner.clusterer = SlowClusterer()
    learner.start()
    try:
        learner.insert(random_episodes(MAP, 8, envs=2))
        assert fitting.wait(30)
        answered: list[Checkpoint] = []
        asker = threading.Thread(target=lambda: answered.append(learner.checkpoint()))
        asker.start()
        asker.join(5)
        assert answered, "checkpoint() waited for the role fit"
        assert answered[0].documents["role_action_spaces"]["version"] == 0
        release.set()
        deadline = time.monotonic() + 30
        while learner.stats().role_space_version == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert learner.stats().role_space_version == 1
    finally:
        release.set()
        learner.stop()
