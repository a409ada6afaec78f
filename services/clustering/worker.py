"""Fit worker processes, so a fit that outlives its deadline can be killed instead of left running.

k-means in sklearn cannot be interrupted from another thread, so each fit runs in a child
process that is killed and replaced when its RPC's deadline passes, the client cancels, or it
runs past the pool's time cap. At most ``size + max_queue`` fits are admitted at once (running
or waiting for a worker); more are refused at once rather than queued without bound.
Jobs and replies cross the pipes as JSON lines, never as pickles.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import queue
import select
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import IO, Any

import numpy as np

from rode.role_action_spaces import FitRequest, RoleFit


class FitCancelled(Exception):
    """The fit was abandoned (deadline passed or caller went away); its worker was replaced."""


class FitOverTime(FitCancelled):
    """The fit ran past the pool's time cap and was killed; the same request would again."""


class PoolBusy(Exception):
    """Every worker is busy and the queue is full: try again later."""


def _serve_stdio() -> None:
    """The worker's loop: one JSON job per line on stdin, one JSON reply per line on stdout."""
    # What a fit imports loads before the worker says it is ready: the pool's time cap is
    # for the fit, and sklearn's import alone can take more than a second.
    for module in ("scipy.optimize", "sklearn.cluster", "sklearn.metrics"):
        importlib.import_module(module)

    out = os.fdopen(os.dup(sys.stdout.fileno()), "w")
    sys.stdout = sys.stderr  # stray prints must not corrupt the protocol
    out.write('{"ready": true}\n')
    out.flush()
    for line in sys.stdin:
        job = json.loads(line)
        try:
            job["representations"] = np.asarray(job["representations"], dtype=np.float64)
            fit = FitRequest(**job).run()
            reply: dict[str, Any] = {
                "roles": fit.roles,
                "labels": fit.labels.tolist(),
                "silhouette": fit.silhouette,
                "inertia": fit.inertia,
            }
        except ValueError as exc:
            reply = {"value_error": str(exc)}
        except Exception as exc:  # reported to the caller as INTERNAL, the worker lives on
            reply = {"error": f"{type(exc).__name__}: {exc}"}
        out.write(json.dumps(reply) + "\n")
        out.flush()


class _Worker:
    """A child ``python -m services.clustering.worker``; a plain subprocess rather than
    multiprocessing, so the host's ``__main__`` (a Ray driver, a script) is never re-imported."""

    def __init__(self) -> None:
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        path = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)
        env = dict(os.environ, PYTHONPATH=path)
        env.setdefault("OMP_NUM_THREADS", "1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.clustering.worker"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.stdin: IO[str] = self.proc.stdin
        self.stdout: IO[str] = self.proc.stdout

    def readable(self, timeout: float) -> bool:
        return bool(select.select([self.stdout], [], [], timeout)[0])

    def wait_ready(self, timeout: float) -> None:
        if not self.readable(timeout) or not self.stdout.readline():
            self.kill()
            raise RuntimeError("clustering worker did not start")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(5)
        for f in (self.stdin, self.stdout):
            with contextlib.suppress(OSError):
                f.close()


class WorkerPool:
    """A fixed number of warm fit processes (never forked from the gRPC process)."""

    def __init__(
        self,
        size: int = 1,
        max_queue: int = 8,
        max_fit_s: float = 60.0,
        start_timeout_s: float = 60.0,
    ) -> None:
        self._idle: queue.Queue[_Worker] = queue.Queue()
        self._lock = threading.Lock()
        self._all: list[_Worker] = []
        self._closed = False
        self._admit = threading.BoundedSemaphore(max(1, size) + max_queue)
        self.max_fit_s = max_fit_s
        workers = [self._spawn() for _ in range(max(1, size))]
        for w in workers:
            w.wait_ready(start_timeout_s)
            self._idle.put(w)

    def _spawn(self) -> _Worker:
        w = _Worker()
        with self._lock:
            self._all.append(w)
        return w

    def _replace(self, dead: _Worker) -> None:
        dead.kill()
        with self._lock:
            self._all.remove(dead)
            if self._closed:
                return
        fresh = self._spawn()

        # Wait for readiness off the request path; the slot is back once it is warm.
        def ready() -> None:
            try:
                fresh.wait_ready(60.0)
                self._idle.put(fresh)
            except (RuntimeError, OSError):
                pass

        threading.Thread(target=ready, daemon=True).start()

    def fit(
        self,
        request: FitRequest,
        time_left: Callable[[], float | None],
        still_wanted: Callable[[], bool],
    ) -> RoleFit:
        """Fit in a worker; ``time_left`` is seconds to the caller's deadline (None: none).

        PoolBusy when the queue is full, FitOverTime past the time cap, FitCancelled past the
        deadline or when the caller is gone.
        """
        if not self._admit.acquire(blocking=False):
            raise PoolBusy("every fit worker is busy and the queue is full; retry later")
        try:
            return self._fit(request, time_left, still_wanted)
        finally:
            self._admit.release()

    def _fit(
        self,
        request: FitRequest,
        time_left: Callable[[], float | None],
        still_wanted: Callable[[], bool],
    ) -> RoleFit:
        left = time_left()
        deadline = None if left is None else time.monotonic() + left
        while True:
            try:
                worker = self._idle.get(timeout=0.05)
                break
            except queue.Empty:
                if not still_wanted() or (deadline is not None and time.monotonic() > deadline):
                    raise FitCancelled("no worker became free before the deadline") from None
        job = {**vars(request), "representations": np.asarray(request.representations).tolist()}
        cap = time.monotonic() + self.max_fit_s
        try:
            worker.stdin.write(json.dumps(job) + "\n")
            worker.stdin.flush()
            while not worker.readable(0.02):
                if not still_wanted() or (deadline is not None and time.monotonic() > deadline):
                    self._replace(worker)
                    raise FitCancelled("fit ran past its deadline and was killed")
                if time.monotonic() > cap:
                    self._replace(worker)
                    raise FitOverTime(
                        f"fit ran past this server's cap of {self.max_fit_s:g} s "
                        "(--max-fit-seconds) and was killed"
                    )
            line = worker.stdout.readline()
            if not line:
                raise EOFError("worker exited")
            reply = json.loads(line)
        except (OSError, EOFError, ValueError) as exc:
            self._replace(worker)
            raise RuntimeError(f"clustering worker died: {exc}") from None
        self._idle.put(worker)
        if "value_error" in reply:
            raise ValueError(reply["value_error"])
        if "error" in reply:
            raise RuntimeError(reply["error"])
        return RoleFit(
            reply["roles"],
            np.asarray(reply["labels"], dtype=np.int64),
            float(reply["silhouette"]),
            float(reply["inertia"]),
        )

    def close(self) -> None:
        with self._lock:
            self._closed = True
            workers = list(self._all)
            self._all.clear()
        for w in workers:
            w.kill()


if __name__ == "__main__":
    _serve_stdio()
