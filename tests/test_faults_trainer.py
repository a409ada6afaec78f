"""The trainer under faults (issue 53): bad CLI input is one line and exit 2 before any training;
a token-protected clustering service in its own process; a registry (a real ``redis-server``)
stopped mid-run; a resume that does not save at once; a local Ray's private session root; Ray
failing to start, which stops the embedded clustering server started beside it; a local Ray
that times out starting, which is started once more. The bad inputs are one table: a row is a
fault.
"""

from __future__ import annotations

import itertools
import json
import stat
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from test_cli import _check_one_line, train_args
from test_clustering_service import TOKEN, Server, free_port
from test_faults_registry import RedisServer, own_redis  # noqa: F401  (a fixture)

import rode.training_loop
from rode.checkpoint import read_checkpoint
from services.cli import main
from services.distributed.driver import private_temp_dir
from services.errors import RunFailed
from services.registry import Registry, RegistryError, open_registry

TOY = ("--map", "toy/rendezvous")
# Role fits early and often, so a short toy run makes several.
FITS = ("--set", "clustering_start_steps=300", "--set", "refit_interval=300")


def _manifest_without(field: str) -> Callable[[Path], None]:
    def make(tmp: Path) -> None:
        ckpt = tmp / f"no-{field}"
        ckpt.mkdir()
        manifest = {"format": "rode-checkpoint/1", "format_version": 1, "blobs": {}, "metadata": {}}
        del manifest[field]
        (ckpt / "manifest.json").write_text(json.dumps(manifest))

    return make


def _file(tmp: Path) -> None:
    (tmp / "afile").write_text("")


def _no_setup(tmp: Path) -> None:
    pass


# (arguments after `rode`, with {tmp}; what the line must name; what the row needs first)
BAD_INPUTS = [
    (["train", "--seed", "-1"], "seed", _no_setup),
    (["train", "--set", "eval_episodes=0"], "eval_episodes", _no_setup),
    (["train", "--set", "target_update_interval=0"], "target_update_interval", _no_setup),
    (["train", "--set", "epsilon_anneal_steps=-5"], "epsilon_anneal_steps", _no_setup),
    (["train", "--set", "checkpoint_interval=0"], "checkpoint_interval", _no_setup),
    (["train", "--clustering", "not-an-address"], "not-an-address", _no_setup),
    (["train", "--clustering", "host:99999"], "host:99999", _no_setup),
    (["train", "--clustering-ca", "{tmp}/ca.pem"], "--clustering-ca", _no_setup),
    (
        ["train", "--clustering", "127.0.0.1:1", "--clustering-ca", "{tmp}/ca.pem"],
        "ca.pem",
        _no_setup,
    ),
    (["train", "--clustering", "127.0.0.1:{port}"], "UNAVAILABLE", _no_setup),
    (["train", "--name", "bad name"], "bad name", _no_setup),
    (["train", "--name", "../x"], "../x", _no_setup),
    (["train", "--run-dir", "{tmp}/afile/run"], "afile", _file),
    # /proc refuses new directories to root too (a chmod 555 dir would not: CI runs as root)
    (["train", "--run-dir", "/proc/rode-run/run"], "/proc/rode-run", _no_setup),
    (["train", "--resume", "{tmp}/no-metadata"], "metadata", _manifest_without("metadata")),
    (["train", "--resume", "{tmp}/no-blobs"], "blobs", _manifest_without("blobs")),
    (["train", "--resume", "{tmp}/no-format_version"], "map", _manifest_without("format_version")),
    (["eval", "{tmp}/no-format_version"], "config", _manifest_without("format_version")),
]


@pytest.mark.parametrize(
    ("argv", "named", "setup"), BAD_INPUTS, ids=[" ".join(row[0]) for row in BAD_INPUTS]
)
def test_bad_input_is_one_line_and_exit_2(
    argv: list[str],
    named: str,
    setup: Callable[[Path], None],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    setup(tmp_path)
    argv = [a.format(tmp=tmp_path, port=free_port()) for a in argv]
    if argv[0] == "train":
        argv = train_args(tmp_path, *TOY, *argv[1:])
    else:
        argv = [*argv, "--registry", f"file://{tmp_path / 'reg'}"]
    code = main(argv)
    _check_one_line(code, capsys.readouterr().err, named)
    assert not list(tmp_path.rglob("metrics.jsonl")), "nothing may train"


# -- a token-protected clustering service in its own process -----------------------------------


@pytest.fixture(scope="module")
def protected() -> Iterator[Server]:
    server = Server(free_port(), free_port()).start()  # takes TOKEN from its environment
    yield server
    server.kill()


@pytest.mark.parametrize(("token", "code"), [(TOKEN, 0), ("wrong", 2), (None, 2)])
def test_trainer_against_a_token_protected_service(
    protected: Server,
    token: str | None,
    code: int,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("RODE_CLUSTERING_TOKEN", raising=False)
    extra = ["--clustering", protected.address, *TOY, *FITS, "--steps", "1500"]
    extra += ["--clustering-token", token] if token else []
    assert main(train_args(tmp_path, *extra)) == code
    err = capsys.readouterr().err
    if code == 2:
        _check_one_line(code, err, "UNAUTHENTICATED")
        return
    rows = [json.loads(r) for r in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["role_space_version"] >= 2 and rows[-1]["clustering_failures"] == 0


def test_a_run_whose_every_fit_fails_exits_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The service passes the start-up check, then goes away: one line per kind, exit 1."""
    import services.commands.train as train

    monkeypatch.setattr(train, "_clustering_address", lambda *a: (f"127.0.0.1:{free_port()}", None))
    extra = ["--clustering", "127.0.0.1:1", *TOY, *FITS, "--steps", "1000"]
    assert main(train_args(tmp_path, *extra)) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert sum("role fit failed, the first UNAVAILABLE" in line for line in err) == 1
    assert "every role fit failed (UNAVAILABLE x" in err[-1]


def test_ray_failing_to_start_stops_the_embedded_clustering_server(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The embedded server starts on a thread while Ray starts; when Ray fails the server is
    stopped (its fit worker with it) and the run ends on Ray's one line."""
    import services.commands.train as train

    real, started = train._clustering_address, []

    def recorded(*args: Any) -> Any:
        address, server = real(*args)
        started.append(server)
        return address, server

    def no_ray(_: Any) -> None:
        raise RunFailed("Ray did not start: no room on this node")

    monkeypatch.setattr(train, "_clustering_address", recorded)
    monkeypatch.setattr(train, "_connect_ray", no_ray)
    argv = ["train", "--run-dir", str(tmp_path / "run"), "--registry", f"file://{tmp_path}/reg"]
    assert main([*argv, "--clustering", "embedded", "--quiet", *TOY, "--steps", "1000"]) == 1
    assert "Ray did not start: no room on this node" in capsys.readouterr().err
    (server,) = started
    assert server is not None and server._stopped.is_set()


# -- the registry stopped mid-run --------------------------------------------------------------


def test_registry_down_mid_run_falls_back_and_comes_back(
    own_redis: RedisServer,  # noqa: F811
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Redis (without persistence) is killed after the first version and restarted once a
    checkpoint went to the fallback dir: training goes on throughout, the checkpoints in
    between are on local disk, the later ones in the (started over) registry again."""
    # The refused checkpoint's four retries (15 x SAVE_RETRY_S) must end well before the
    # next one is due (500 toy steps, about 0.5 s), or it is replaced by it as designed.
    monkeypatch.setattr(rode.training_loop, "SAVE_RETRY_S", 0.005)
    registry = open_registry(own_redis.url, str(tmp_path / "blobs"))
    fallback = tmp_path / "run" / "fallback-checkpoints"

    def wait_for(done: Callable[[], bool]) -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                if done():
                    return
            except RegistryError:  # not up yet
                pass
            time.sleep(0.05)

    # Redis stops inside the first save, once it has returned: a watcher polling for that
    # version raced the run, which could save the next one before Redis went down.
    first_save = threading.Event()
    save = Registry.save

    def save_then_stop(self: Registry, *args: Any, **kwargs: Any) -> int:
        version = save(self, *args, **kwargs)
        if not first_save.is_set():
            own_redis.stop()
            first_save.set()
        return version

    monkeypatch.setattr(Registry, "save", save_then_stop)

    def restart() -> None:
        first_save.wait(120)
        wait_for(lambda: fallback.is_dir() and any(p.name.isdigit() for p in fallback.iterdir()))
        own_redis.start()

    watcher = threading.Thread(target=restart, daemon=True)
    watcher.start()
    argv = train_args(
        tmp_path, *TOY, "--steps", "4000", "--name", "f", "--set", "checkpoint_interval=500"
    )
    argv[argv.index("--registry") + 1] = own_redis.url
    code = main([*argv, "--artifacts", str(tmp_path / "blobs")])
    watcher.join()
    err = capsys.readouterr().err
    assert code == 1, err
    assert f"written to {fallback}" in err and "retrying with backoff" in err
    local = sorted(fallback.iterdir(), key=lambda p: int(p.name))
    assert [p.name for p in local if p.name.startswith(".")] == [], "no temp dir left"
    steps = [read_checkpoint(p).metadata["env_steps"] for p in local]
    after_restart = [r["metadata"]["env_steps"] for r in registry.list("f")]
    assert after_restart and max(after_restart) >= 4000, "the registry takes them again"
    every = sorted([500, *steps, *after_restart])  # 500: the version saved before the kill
    assert all(b - a <= 600 for a, b in itertools.pairwise(every)), every
    rows = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert json.loads(rows[-1])["env_steps"] >= 4000, "training went on"


# -- resume ------------------------------------------------------------------------------------


def test_resume_does_not_save_at_once(tmp_path: Path) -> None:
    common = [*TOY, "--name", "r", "--set", "checkpoint_interval=1000"]
    assert main(train_args(tmp_path, *common, "--steps", "1500")) == 0
    registry = open_registry(f"file://{tmp_path / 'reg'}")
    before = [r["metadata"]["env_steps"] for r in registry.list("r")]
    assert main(train_args(tmp_path, *common, "--steps", "2000", "--resume", "r")) == 0
    after = [r["metadata"]["env_steps"] for r in registry.list("r")]
    assert len(after) == len(before) + 1, (before, after)  # the final save only
    assert max(after) >= 2000


# -- a local Ray's session dirs ----------------------------------------------------------------


def test_a_local_rays_session_dirs_sit_in_a_private_root(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    root = private_temp_dir().parent  # Ray makes the dir itself 0777; its parent stays shut
    assert root.parent == tmp_path and stat.S_IMODE(root.stat().st_mode) == 0o700
    root.chmod(0o777)  # loosened since: tightened again
    assert stat.S_IMODE(private_temp_dir().parent.stat().st_mode) == 0o700
    root.rmdir()
    (tmp_path / "theirs").mkdir()
    root.symlink_to(tmp_path / "theirs")  # planted by someone else: refused, not followed
    with pytest.raises(RunFailed, match="RAY_TMPDIR"):
        private_temp_dir()


# -- a local Ray that does not start -----------------------------------------------------------


def _local_ray(monkeypatch: pytest.MonkeyPatch, init: Callable[..., None]) -> list[str]:
    """``connect_ray`` starting a local Ray with ``init`` for ``ray.init``; the calls made."""
    from services.distributed import driver

    calls: list[str] = []

    def record_init(**kwargs: Any) -> None:
        calls.append("init")
        init(calls.count("init"))

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setenv(driver.LOOPBACK_ENV, "0")
    monkeypatch.setenv("RAY_TMPDIR", tempfile.gettempdir())
    monkeypatch.setattr(driver.ray, "is_initialized", lambda: False)
    monkeypatch.setattr(driver.ray, "init", record_init)
    monkeypatch.setattr(driver.ray, "shutdown", lambda: calls.append("shutdown"))
    return calls


@pytest.mark.parametrize("failures", [1, 2])
def test_a_local_ray_that_times_out_starting_is_started_once_more(
    failures: int, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from services.distributed.driver import RAY_START_ATTEMPTS, connect_ray

    def init(attempt: int) -> None:
        if attempt <= failures:
            raise Exception(  # Ray's own words, a bare Exception
                "The current node timed out during startup. This could happen because some "
                "of the raylet failed to startup or the GCS has become overloaded."
            )

    calls = _local_ray(monkeypatch, init)
    if failures < RAY_START_ATTEMPTS:
        connect_ray(None)
        assert calls == ["init", "shutdown", "init"]
        assert "starting another" in capsys.readouterr().err
    else:
        with pytest.raises(RunFailed, match="did not start in 2 tries: The current node") as exc:
            connect_ray(None)
        assert "\n" not in str(exc.value) and calls == ["init", "shutdown"] * 2


def test_a_local_ray_failing_otherwise_is_not_started_again(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from services.distributed.driver import connect_ray

    def init(attempt: int) -> None:
        raise ValueError("num_cpus must be positive")

    calls = _local_ray(monkeypatch, init)
    with pytest.raises(ValueError, match="num_cpus"):
        connect_ray(None)
    assert calls == ["init"]
