"""The live stack (issue 6): every Grafana panel's query returns data from a real run.

Starts ``deploy/local/up.sh`` (Redis, a Ray head, the clustering service, Prometheus) on free
ports, so it runs beside the session's own Ray, submits a short ``rode train`` with
``ray job submit``, waits for SUCCEEDED, then runs each query of ``rode.json`` through
Prometheus' HTTP API over the job's time range (as Grafana does) and asserts every one returns
a value, except the rare-event queries listed in ``RARE``. ``down.sh`` always runs. A missing
tool fails the test (it does not skip) so CI notices a missing install step.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LOCAL = ROOT / "deploy" / "local"
DASHBOARD = ROOT / "deploy" / "grafana" / "dashboards" / "rode.json"
BIN = Path(sys.executable).parent

SCRAPE_S = 2  # Prometheus scrape interval in the rendered config: a short job sees many scrapes
UP_TIMEOUT_S = 120
# The job takes 60-120 s beside two busy training processes on 2 cores; 150 s was passed once
# there (session 43). A deadline only: a job that ends sooner is not waited for.
JOB_TIMEOUT_S = 300
SCRAPE_WAIT_S = 45  # after the job: Ray's metrics agent exports on an interval, then a scrape

# Queries (panel id, refId) that only show data after a rare event, and why. A healthy short run
# never produces these series, so they are checked for a valid query but not for data.
RARE: dict[tuple[int, str], str] = {
    (22, "A"): "non-OK clustering responses: only after a failed, invalid or denied request",
    (27, "A"): "actor restarts: the counter is first written when a rollout worker dies "
    "(Ray counters cannot be incremented by 0 to publish them up front)",
    (27, "B"): "actor restarts: same counter as A",
}


@dataclass
class Stack:
    env: dict[str, str]  # the environment for CLIs talking to the stack
    exports: dict[str, str]  # what up.sh wrote to $STATE/env
    state: Path
    prometheus: str
    dashboard: str
    redis_url: str


def _need(tool: str, package: str) -> str:
    path = shutil.which(tool)
    if path is None:
        pytest.fail(f"{tool} not found: install Debian's {package} package (apt-get install)")
    return path


def _free_ports(n: int) -> list[int]:
    """``n`` distinct ports free right now (all held open while choosing, so none repeats)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _tail(path: Path, n: int = 3000) -> str:
    return path.read_text(errors="replace")[-n:] if path.exists() else ""


def _logs(state: Path) -> str:
    logs = sorted((state / "logs").glob("*.log"))
    return "\n".join(f"--- {p.name}\n{_tail(p, 1500)}" for p in logs)


def _get(url: str, headers: dict[str, str] | None = None, timeout: float = 10) -> dict:
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return json.load(r)
    except urllib.error.HTTPError as exc:  # Prometheus explains a bad query in the body
        raise AssertionError(f"{url}: {exc}: {exc.read().decode(errors='replace')}") from None


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """up.sh on free ports (no job), torn down by down.sh whatever happens."""
    # up.sh's own requirements: it checks redis-server even when it reuses a running Redis.
    for tool, package in [("prometheus", "prometheus"), ("curl", "curl")]:
        _need(tool, package)
    _need("redis-server", "redis-server")
    state = tmp_path_factory.mktemp("local-stack")
    names = ["gcs", "dash", "metrics", "client", "agent", "dash_metrics", "autoscaler_metrics"]
    names += ["clustering", "clustering_metrics", "prometheus", "redis"]
    ports = dict(zip(names, _free_ports(len(names)), strict=True))
    # Reuse the machine's Redis (CI starts one); else up.sh starts its own on a free port.
    redis_port = 6379 if _port_open(6379) else ports["redis"]
    if redis_port != 6379:
        _need("redis-cli", "redis-tools")  # up.sh waits for its own Redis with it
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RAY_", "RODE_"))}
    env |= {
        "PATH": f"{BIN}:{env.get('PATH', '')}",
        "RODE_BIN": str(BIN),
        "RODE_LOCAL_DIR": str(state),
        "RODE_LOCAL_SUBMIT": "0",
        "RODE_LOCAL_WAIT_S": "90",
        "RAY_CPUS": "3",
        "REDIS_PORT": str(redis_port),
        "RAY_GCS_PORT": str(ports["gcs"]),
        "RAY_DASHBOARD_PORT": str(ports["dash"]),
        "RAY_METRICS_PORT": str(ports["metrics"]),
        "RAY_CLIENT_PORT": str(ports["client"]),
        "RAY_DASHBOARD_AGENT_PORT": str(ports["agent"]),
        "RAY_DASHBOARD_METRICS_PORT": str(ports["dash_metrics"]),
        "RAY_AUTOSCALER_METRICS_PORT": str(ports["autoscaler_metrics"]),
        "RAY_MIN_WORKER_PORT": "0",  # OS-assigned: no clash with another Ray's 10002-19999
        "RAY_MAX_WORKER_PORT": "0",
        "CLUSTERING_PORT": str(ports["clustering"]),
        "CLUSTERING_METRICS_PORT": str(ports["clustering_metrics"]),
        "PROMETHEUS_PORT": str(ports["prometheus"]),
        "PROMETHEUS_SCRAPE_INTERVAL": f"{SCRAPE_S}s",
        # Ray processes push metrics to their node's agent every 10 s by default.
        "RAY_metrics_report_interval_ms": "1000",
    }
    prefix = f"rode-live-test:{uuid.uuid4().hex[:8]}:"  # registry keys, dropped afterwards
    try:
        try:
            r = subprocess.run(
                [str(LOCAL / "up.sh")],
                env=env,
                capture_output=True,
                text=True,
                timeout=UP_TIMEOUT_S,
            )
        except subprocess.TimeoutExpired:
            pytest.fail(f"up.sh not up after {UP_TIMEOUT_S}s\n{_logs(state)}")
        assert r.returncode == 0, f"up.sh failed:\n{r.stderr[-3000:]}\n{_logs(state)}"
        exports = dict(re.findall(r"^export (\w+)=(.*)$", (state / "env").read_text(), flags=re.M))
        env |= {k: v for k, v in exports.items() if k.startswith("RAY_")}
        yield Stack(
            env=env,
            exports=exports,
            state=state,
            prometheus=exports["PROMETHEUS_URL"],
            dashboard=exports["RAY_ADDRESS"],
            redis_url=f"{exports['RODE_REGISTRY']}?prefix={urllib.parse.quote(prefix)}",
        )
    finally:
        down = subprocess.run(
            [str(LOCAL / "down.sh")], env=env, capture_output=True, text=True, timeout=90
        )
        _drop_registry_keys(redis_port, prefix)
        assert down.returncode == 0, down.stderr


def _drop_registry_keys(port: int, prefix: str) -> None:
    """Delete this test's registry keys: the Redis may be the machine's, shared with others."""
    if not _port_open(port):
        return
    import redis

    client = redis.Redis(host="127.0.0.1", port=port)
    keys = list(client.scan_iter(match=f"{prefix}*", count=1000))
    if keys:
        client.delete(*keys)


def _auth_headers(stack: Stack) -> dict[str, str]:
    path = stack.exports.get("RAY_AUTH_TOKEN_PATH")
    if stack.exports.get("RAY_AUTH_MODE") != "token" or not path:
        return {}
    return {"Authorization": f"Bearer {Path(path).read_text().strip()}"}


def _run_job(stack: Stack, name: str) -> None:
    """``ray job submit`` a short run sized so every panel's series appear, and wait for it."""
    argv = [str(BIN / "ray"), "job", "submit", "--address", stack.dashboard, "--no-wait"]
    argv += ["--submission-id", name, "--", "rode", "train", "--map", "toy/rendezvous"]
    argv += ["--steps", "6000", "--actors", "2", "--ray-address", "auto", "--name", name]
    argv += ["--registry", stack.redis_url, "--artifacts", stack.exports["RODE_ARTIFACTS"]]
    argv += ["--run-dir", str(stack.state / "run"), "--quiet"]
    # Clustering at 2000 steps (toy preset) and refits after: the clustering panels get fits.
    argv += ["--clustering", stack.exports["RODE_CLUSTERING"], "--refit-interval", "1500"]
    # Evaluations and checkpoints during the run, not only at its end: the driver and the
    # eval worker exit right after the last ones, maybe before Ray exports them.
    argv += ["--eval-interval", "1000", "--eval-episodes", "4"]
    argv += ["--set", "checkpoint_interval=1500", "--set", "log_interval=1000"]
    r = subprocess.run(argv, env=stack.env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, f"ray job submit failed:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
    url = f"{stack.dashboard}/api/jobs/{name}"
    headers = _auth_headers(stack)
    deadline = time.monotonic() + JOB_TIMEOUT_S
    status = "PENDING"
    while time.monotonic() < deadline:
        status = _get(url, headers)["status"]
        if status in ("SUCCEEDED", "FAILED", "STOPPED"):
            break
        time.sleep(1)
    if status != "SUCCEEDED":
        try:
            logs = _get(f"{url}/logs", headers)["logs"][-4000:]
        except (urllib.error.URLError, KeyError) as exc:
            logs = f"(no logs: {exc})"
        pytest.fail(f"job {name}: {status} after {JOB_TIMEOUT_S}s\n{logs}\n{_logs(stack.state)}")


def _queries(run: str) -> list[tuple[int, str, str, str]]:
    """(panel id, refId, title, expr) of every panel target, dashboard variables filled in."""
    dash = json.loads(DASHBOARD.read_text())
    # $run sits in a =~"..." matcher: a regex inside a PromQL string, so escapes double up.
    value = re.escape(run).replace("\\", "\\\\")
    out = []
    for panel in dash["panels"]:
        if panel["type"] == "row":
            continue
        for t in panel["targets"]:
            expr = t["expr"].replace("${run}", value).replace("$run", value)
            # Grafana's $__rate_interval: max(4 x scrape interval, step + scrape interval).
            expr = expr.replace("$__rate_interval", f"{4 * SCRAPE_S}s")
            expr = expr.replace("$__interval", f"{SCRAPE_S}s")
            assert "$" not in expr, f"panel {panel['id']}: unfilled variable in {expr}"
            out.append((panel["id"], t["refId"], panel["title"], expr))
    return out


def _has_data(prometheus: str, expr: str, start: float, end: float) -> bool:
    """Whether a range query (Grafana's kind) has a non-NaN value anywhere in [start, end]."""
    q = urllib.parse.urlencode({"query": expr, "start": start, "end": end, "step": SCRAPE_S})
    body = _get(f"{prometheus}/api/v1/query_range?{q}")
    assert body["status"] == "success", f"{expr}: {body}"
    return any(
        not math.isnan(float(v)) for series in body["data"]["result"] for _, v in series["values"]
    )


def test_every_panel_returns_data(stack: Stack) -> None:
    name = f"live-{uuid.uuid4().hex[:8]}"
    queries = _queries(name)
    known = {(pid, ref) for pid, ref, _, _ in queries}
    assert set(RARE) <= known, f"RARE names targets not on the dashboard: {set(RARE) - known}"
    start = time.time() - 5
    _run_job(stack, name)
    deadline = time.monotonic() + SCRAPE_WAIT_S
    while True:
        end = time.time()
        data = {
            (pid, ref): _has_data(stack.prometheus, e, start, end) for pid, ref, _, e in queries
        }
        missing = [k for k, ok in data.items() if not ok and k not in RARE]
        if not missing or time.monotonic() > deadline:
            break
        time.sleep(SCRAPE_S)
    targets = _get(f"{stack.prometheus}/api/v1/targets?state=active")["data"]["activeTargets"]
    down = [(t["scrapeUrl"], t["lastError"]) for t in targets if t["health"] != "up"]
    table = "\n".join(
        f"{pid:>3} {ref} {'data' if data[(pid, ref)] else 'RARE' if (pid, ref) in RARE else 'NONE'}"
        f"  {title}: {expr}"
        for pid, ref, title, expr in queries
    )
    print(f"\nrun {name}, panels:\n{table}")
    assert not down, f"scrape targets not up: {down}"
    jobs = {t["labels"]["job"] for t in targets}
    assert {"ray", "clustering"} <= jobs, f"no active target for ray or clustering: {jobs}"
    # The names Prometheus holds show a renamed series at once (an exporter once added "_1").
    names = _get(f"{stack.prometheus}/api/v1/label/__name__/values")["data"]
    held = ", ".join(n for n in names if "rode" in n)
    assert not missing, (
        f"panels without data {SCRAPE_WAIT_S}s after the job:\n{table}\nrode series held: {held}"
    )
