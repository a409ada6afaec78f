"""The deploy files agree with each other and with the code they run.

Checks the compose file with Debian's docker-compose, every container command against our CLI's
``--help``, Prometheus' targets against what services expose, Grafana's provisioning paths,
``promtool`` on the config, the rules and every dashboard query, and the KubeRay manifests.
A missing tool fails the test (it does not skip) so CI notices a missing install step.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
BIN = Path(sys.executable).parent
RODE = str(BIN / "rode")
RAY = str(BIN / "ray")

# The distributed trainer's metrics contract (issue 4), as ray.util.metrics names.
RAY_COUNTERS = {
    "rode_env_steps",
    "rode_episodes",
    "rode_learner_updates",
    "rode_actor_restarts",
    "rode_role_selections",
}
RAY_GAUGES = {
    "rode_replay_size",
    "rode_samples_per_insert",
    "rode_samples_per_insert_target",
    "rode_epsilon",
    "rode_train_win_rate",
    "rode_test_win_rate",
    "rode_train_return",
    "rode_test_return",
    "rode_test_overestimate",
    "rode_td_loss",
    "rode_role_td_loss",
    "rode_encoder_loss",
    "rode_weight_version",
    "rode_role_space_version",
    "rode_registry_versions",
    "rode_checkpoint_env_steps",
    "rode_clustering_failures",
}
RAY_HISTOGRAMS = {"rode_policy_lag", "rode_update_latency_seconds"}


# `rode train` options the compose/KubeRay commands use that issue 4 has not added yet; remove
# them here as they land (the test fails on any other unknown option).
def exported_ray_names() -> set[str]:
    """What Ray's metrics agent exports: a ray_ prefix, _total on counters, histogram series."""
    names = {f"ray_{n}_total" for n in RAY_COUNTERS} | {f"ray_{n}" for n in RAY_GAUGES}
    for n in RAY_HISTOGRAMS:
        names |= {f"ray_{n}_bucket", f"ray_{n}_sum", f"ray_{n}_count"}
    return names


def clustering_names() -> set[str]:
    """The sample names the clustering service's registry really exports."""
    from services.clustering.server import Metrics

    m = Metrics()
    m.requests.labels("/x", "OK").inc()  # labelled families export nothing until used
    return {s.name for fam in m.registry.collect() for s in fam.samples}


def need(tool: str, package: str) -> str:
    path = shutil.which(tool)
    if path is None:
        pytest.fail(f"{tool} not found: install Debian's {package} package (apt-get install)")
    return path


def run(argv: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, timeout=120, **kw)


@pytest.fixture(scope="module")
def compose() -> dict:
    """``docker-compose config`` output: the file as Compose resolves it, defaults interpolated."""
    exe = need("docker-compose", "docker-compose")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RODE_", "RAY_"))}
    r = run([exe, "-f", str(ROOT / "docker-compose.yml"), "config"], cwd=ROOT, env=env)
    assert r.returncode == 0, f"docker-compose config rejected the file:\n{r.stderr}"
    config = yaml.safe_load(r.stdout)
    for svc in config["services"].values():
        svc["ports"] = [_long_port(p) for p in svc.get("ports", [])]
        svc["volumes"] = [_long_volume(v) for v in svc.get("volumes", [])]
    return config


def _long_port(p: str | dict) -> dict:
    """Compose v1 prints ``IP:HOST:CONTAINER/proto``; v2 prints the long form already."""
    if isinstance(p, dict):
        return p
    parts = p.split("/")[0].split(":")
    ip = parts[0] if len(parts) == 3 else None
    return {"host_ip": ip, "published": parts[-2] if len(parts) > 1 else None, "target": parts[-1]}


def _long_volume(v: str | dict) -> dict:
    if isinstance(v, dict):
        return v
    source, target = v.split(":")[:2]
    return {
        "type": "bind" if source.startswith("/") else "volume",
        "source": source,
        "target": target,
    }


def test_compose_config_accepted_and_shaped(compose: dict) -> None:
    services = compose["services"]
    expected = {"redis", "ray-head", "ray-worker", "clustering", "trainer", "prometheus", "grafana"}
    assert set(services) == expected
    for name, svc in services.items():
        assert "healthcheck" in svc, f"{name}: no healthcheck"
        for port in svc.get("ports", []):
            assert port.get("host_ip") == "127.0.0.1", f"{name}: {port} is not loopback-only"
        for dep, cond in svc.get("depends_on", {}).items():
            assert dep in services and cond["condition"] in ("service_healthy",), (name, dep)
    # ray-worker scales with --scale: no fixed container name or host port.
    assert "container_name" not in services["ray-worker"]
    assert not services["ray-worker"].get("ports")
    assert services["ray-head"]["shm_size"]
    volumes = {v["source"] for v in services["redis"]["volumes"] if v["type"] == "volume"}
    assert volumes == {"redis-data"}
    assert any(v["target"] == "/checkpoints" for v in services["ray-head"]["volumes"])


def _argv(svc: dict) -> list[str]:
    argv = list(svc.get("entrypoint") or ["rode"]) + list(svc.get("command") or [])
    while argv and argv[0] in ("tini", "--"):
        argv.pop(0)
    return argv


def _rode_commands(compose: dict) -> list[tuple[str, list[str]]]:
    """(where, argv) of every ``rode ...`` the stack runs, also those after `ray job submit --`."""
    out = []
    for name, svc in compose["services"].items():
        if not svc.get("image", "").startswith("rode"):
            continue
        argv = _argv(svc)
        out.append((name, argv))
        if argv[:2] == ["job", "submit"]:
            out.append((f"{name} job", argv[argv.index("--") + 1 :]))
    return out


def _help_argv(argv: list[str]) -> list[str]:
    """``rode SUB --help`` / ``ray SUB [SUB] --help`` for a service's argv."""
    if argv[0] == "rode":
        return [RODE, argv[1], "--help"]
    words = []
    for a in argv[1:]:  # ray: the subcommand words before the first option
        if a.startswith("-"):
            break
        words.append(a)
    return [RAY, *words, "--help"]


def _options(argv: list[str]) -> set[str]:
    return {a.split("=", 1)[0] for a in argv if a.startswith("--") and a != "--"}


def test_every_compose_command_runs_help(compose: dict) -> None:
    cmds = []
    for where, argv in _rode_commands(compose):
        if where.endswith(" job"):
            assert argv[0] == "rode", f"{where}: the job entrypoint is not rode: {argv}"
        else:
            assert argv[0] in ("rode", "ray"), f"{where}: unexpected program {argv[0]}"
        cmds.append((where, argv, _help_argv(argv)))
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(lambda c: run(c[2]), cmds))
    for (where, argv, help_argv), r in zip(cmds, results, strict=True):
        assert r.returncode == 0, f"{where}: {' '.join(help_argv)} failed:\n{r.stderr[-2000:]}"
        unknown = {o for o in _options(argv[: argv.index("--")] if "--" in argv else argv)}
        unknown = {o for o in unknown if not re.search(rf"{re.escape(o)}\b", r.stdout)}
        assert not unknown, f"{where}: options not in {' '.join(help_argv)}: {sorted(unknown)}"


def _container_ports(svc: dict) -> set[int]:
    ports = {int(p) for p in svc.get("expose", [])}
    ports |= {int(p["target"]) for p in svc.get("ports", [])}
    return ports


def _flag(argv: list[str], flag: str) -> str | None:
    for i, a in enumerate(argv):
        if a == flag:
            return argv[i + 1]
        if a.startswith(flag + "="):
            return a.split("=", 1)[1]
    return None


def test_prometheus_scrapes_only_exposed_ports(compose: dict) -> None:
    services = compose["services"]
    prom = yaml.safe_load((DEPLOY / "prometheus" / "prometheus.yml").read_text())
    checked = 0
    for job in prom["scrape_configs"]:
        for static in job.get("static_configs", []):
            for target in static["targets"]:
                host, port = target.rsplit(":", 1)
                svc = services["prometheus" if host == "localhost" else host]
                assert int(port) in _container_ports(svc), f"{job['job_name']}: {target}"
                checked += 1
        for sd in job.get("file_sd_configs", []):
            # Ray's head writes the file into its temp dir; Prometheus must see that volume.
            from ray._private.ray_constants import PROMETHEUS_SERVICE_DISCOVERY_FILE

            for path in sd["files"]:
                assert Path(path).name == PROMETHEUS_SERVICE_DISCOVERY_FILE
                mount = next(
                    v for v in services["prometheus"]["volumes"] if path.startswith(v["target"])
                )
                head = {v["source"]: v["target"] for v in services["ray-head"]["volumes"]}
                assert head.get(mount["source"]) == mount["target"], path
                assert _flag(_argv(services["ray-head"]), "--temp-dir") in (None, "/tmp/ray")
            # ...and every node it lists serves metrics on the port the commands set.
            for name in ("ray-head", "ray-worker"):
                port = _flag(_argv(services[name]), "--metrics-export-port")
                assert port and int(port) in _container_ports(services[name]), name
                checked += 1
    assert checked >= 4


def _host_path(svc: dict, container_path: str) -> Path:
    """The repo path a bind mount puts at ``container_path`` inside ``svc``."""
    for v in svc["volumes"]:
        if v["type"] == "bind" and (container_path + "/").startswith(v["target"] + "/"):
            return Path(v["source"]) / os.path.relpath(container_path, v["target"])
    raise AssertionError(f"{container_path} is not bind-mounted into the container")


def test_grafana_provisioning_paths_exist(compose: dict) -> None:
    grafana = compose["services"]["grafana"]
    prov = _host_path(grafana, "/etc/grafana/provisioning")
    assert prov.resolve() == (DEPLOY / "grafana" / "provisioning").resolve()
    dash_files = sorted((prov / "dashboards").glob("*.yaml"))
    ds_files = sorted((prov / "datasources").glob("*.yaml"))
    assert dash_files and ds_files
    for f in dash_files:
        for provider in yaml.safe_load(f.read_text())["providers"]:
            host = _host_path(grafana, provider["options"]["path"])
            assert host.is_dir() and list(host.glob("*.json")), f"{f.name}: {host}"
    home = grafana["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    assert _host_path(grafana, home).is_file()
    for f in ds_files:
        for ds in yaml.safe_load(f.read_text())["datasources"]:
            host, port = re.match(r"https?://([^:/]+):(\d+)", ds["url"]).groups()
            assert int(port) in _container_ports(compose["services"][host]), ds["url"]
    for v in compose["services"]["prometheus"]["volumes"]:
        if v["type"] == "bind":
            assert Path(v["source"]).exists(), v["source"]


def test_promtool_accepts_config_rules_and_the_local_render(tmp_path: Path) -> None:
    promtool = need("promtool", "prometheus")
    r = run([promtool, "check", "config", str(DEPLOY / "prometheus" / "prometheus.yml")])
    assert r.returncode == 0, r.stdout + r.stderr
    r = run([promtool, "check", "rules", str(DEPLOY / "prometheus" / "rules.yml")])
    assert r.returncode == 0, r.stdout + r.stderr
    # The rendered config make up-local runs: same jobs, no compose host names left.
    render = DEPLOY / "local" / "render_prometheus.py"
    args = ["--out", str(tmp_path), "--ray-tmp", "/tmp/rode-ray.test"]
    args += ["--target", "clustering:9102=127.0.0.1:9102", "--target", "localhost:9090=127.0.0.1:1"]
    r = run([sys.executable, str(render), *args])
    assert r.returncode == 0, r.stderr
    r = run([promtool, "check", "config", str(tmp_path / "prometheus.yml")])
    assert r.returncode == 0, r.stdout + r.stderr
    local = yaml.safe_load((tmp_path / "prometheus.yml").read_text())
    original = yaml.safe_load((DEPLOY / "prometheus" / "prometheus.yml").read_text())
    assert [j["job_name"] for j in local["scrape_configs"]] == [
        j["job_name"] for j in original["scrape_configs"]
    ]
    targets = [
        t
        for j in local["scrape_configs"]
        for s in j.get("static_configs", [])
        for t in s["targets"]
    ]
    assert all(t.startswith("127.0.0.1:") for t in targets), targets
    files = [
        f for j in local["scrape_configs"] for s in j.get("file_sd_configs", []) for f in s["files"]
    ]
    assert files == ["/tmp/rode-ray.test/prom_metrics_service_discovery.json"]


def _dashboard() -> dict:
    return json.loads((DEPLOY / "grafana" / "dashboards" / "rode.json").read_text())


_KEYWORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "bool", "and", "or"}
_KEYWORDS |= {"unless", "offset", "inf", "nan"}


def metric_names(expr: str) -> set[str]:
    """Metric names in a PromQL expression (identifiers that are not functions or keywords)."""
    expr = re.sub(r'"(?:[^"\\]|\\.)*"', '""', expr)  # strings
    expr = re.sub(r"\{[^}]*\}", "", expr)  # label matchers
    expr = re.sub(r"\[[^\]]*\]", "", expr)  # ranges
    expr = re.sub(r"\b(by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", "", expr)
    names = re.findall(r"(?<![\w.])([a-zA-Z_:][\w:]*)(?![\w:])(?!\s*\()", expr)
    return {n for n in names if n.lower() not in _KEYWORDS}


def _panels(dash: dict) -> list[dict]:
    return [p for p in dash["panels"] if p["type"] != "row"]


def test_dashboard_queries_use_known_metrics_and_cover_the_contract() -> None:
    dash = _dashboard()
    allowed = exported_ray_names() | clustering_names() | {"up"}
    used: set[str] = set()
    ds_uid = yaml.safe_load(
        (DEPLOY / "grafana" / "provisioning" / "datasources" / "prometheus.yaml").read_text()
    )["datasources"][0]["uid"]
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids))
    for panel in _panels(dash):
        assert panel["datasource"]["uid"] == ds_uid, panel["title"]
        assert panel["targets"], f"{panel['title']}: no query"
        for t in panel["targets"]:
            names = metric_names(t["expr"])
            assert names, f"{panel['title']}: no metric in {t['expr']}"
            assert names <= allowed, f"{panel['title']}: unknown {sorted(names - allowed)}"
            used |= names
    for var in dash["templating"]["list"]:
        assert (
            metric_names(re.sub(r"^label_values\((.*),\s*\w+\)$", r"\1", var["definition"]))
            <= allowed
        )
    # Every contract metric (and the clustering service's) is on some panel.
    contract = {f"ray_{n}_total" for n in RAY_COUNTERS} | {f"ray_{n}" for n in RAY_GAUGES}
    contract |= {f"ray_{n}_bucket" for n in RAY_HISTOGRAMS}
    contract |= {
        "rode_clustering_requests_total",
        "rode_clustering_fit_seconds_bucket",
        "rode_clustering_last_silhouette",
        "rode_clustering_fits_cancelled_total",
        "rode_clustering_serving",
    }
    assert not contract - used, f"metrics on no panel: {sorted(contract - used)}"


def test_dashboard_and_rule_promql_parses(tmp_path: Path) -> None:
    """promtool parses every panel query (as recording rules), with $run filled in."""
    promtool = need("promtool", "prometheus")
    rules = [
        {"record": f"rode:panel{p['id']}:{t['refId']}", "expr": t["expr"].replace("$run", ".*")}
        for p in _panels(_dashboard())
        for t in p["targets"]
    ]
    path = tmp_path / "panels.yml"
    path.write_text(yaml.safe_dump({"groups": [{"name": "panels", "rules": rules}]}))
    r = run([promtool, "check", "rules", str(path)])
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"{len(rules)} rules found" in r.stdout + r.stderr
    for rule in yaml.safe_load((DEPLOY / "prometheus" / "rules.yml").read_text())["groups"][0][
        "rules"
    ]:
        names = metric_names(rule["expr"])
        assert names <= exported_ray_names() | clustering_names() | {"up"}, rule["alert"]


def test_values_diverging_alert_fires_on_a_sustained_overestimate_only(tmp_path: Path) -> None:
    """promtool's rule unit test: 12 for 40 minutes fires; a milder gap (6) or a calibrated
    run (-1) never does."""
    promtool = need("promtool", "prometheus")
    series = [
        {"series": 'ray_rode_test_overestimate{run="diverged"}', "values": "12x40"},
        {"series": 'ray_rode_test_overestimate{run="calibrated"}', "values": "-1x40"},
        {"series": 'ray_rode_test_overestimate{run="milder"}', "values": "6x40"},
    ]
    alert = {
        "exp_labels": {"severity": "warning", "run": "diverged"},
        "exp_annotations": {
            "summary": "rode run diverged: greedy Q_tot exceeds the return by 12: the values "
            "are diverging"
        },
    }
    tests = {
        "rule_files": [str(DEPLOY / "prometheus" / "rules.yml")],
        "evaluation_interval": "1m",
        "tests": [
            {
                "interval": "1m",
                "input_series": series,
                "alert_rule_test": [
                    {"eval_time": "20m", "alertname": "RodeValuesDiverging", "exp_alerts": []},
                    {"eval_time": "35m", "alertname": "RodeValuesDiverging", "exp_alerts": [alert]},
                ],
            }
        ],
    }
    path = tmp_path / "values_test.yml"
    path.write_text(yaml.safe_dump(tests))
    r = run([promtool, "test", "rules", str(path)])
    assert r.returncode == 0, r.stdout + r.stderr


def _containers(pod_template: dict) -> list[dict]:
    return pod_template["spec"]["containers"]


def _check_cluster_spec(spec: dict, where: str) -> set[str]:
    head = spec["headGroupSpec"]
    assert head["rayStartParams"]["dashboard-host"] == "0.0.0.0", where
    images = {c["image"] for c in _containers(head["template"])}
    assert spec["workerGroupSpecs"], f"{where}: no worker groups"
    for group in spec["workerGroupSpecs"]:
        assert group["groupName"] and group["replicas"] >= 1, where
        images |= {c["image"] for c in _containers(group["template"])}
        assert group["rayStartParams"]["metrics-export-port"] == "8080", where
    assert spec["rayVersion"] == "2.60.0", where
    return images


def test_kuberay_manifests() -> None:
    docs = {
        f: list(yaml.safe_load_all((DEPLOY / "kuberay" / f).read_text()))
        for f in ("rayjob.yaml", "raycluster.yaml", "clustering.yaml")
    }
    (job,) = docs["rayjob.yaml"]
    assert (job["apiVersion"], job["kind"]) == ("ray.io/v1", "RayJob")
    images = _check_cluster_spec(job["spec"]["rayClusterSpec"], "rayjob")
    entry = job["spec"]["entrypoint"].split()
    assert entry[:2] == ["rode", "train"]
    (cluster,) = docs["raycluster.yaml"]
    assert (cluster["apiVersion"], cluster["kind"]) == ("ray.io/v1", "RayCluster")
    images |= _check_cluster_spec(cluster["spec"], "raycluster")
    kinds = {d["kind"]: d for d in docs["clustering.yaml"]}
    assert set(kinds) == {"Deployment", "Service"}
    dep, svc = kinds["Deployment"], kinds["Service"]
    (container,) = _containers(dep["spec"]["template"])
    images.add(container["image"])
    assert len(images) == 1 and images.pop().startswith("rode:"), "one rode image everywhere"
    assert container["args"][0] == "serve-clustering"
    named = {p["name"]: p["containerPort"] for p in container["ports"]}
    assert named["grpc"] == int(_flag(container["args"], "--port"))
    assert named["metrics"] == int(_flag(container["args"], "--metrics-port"))
    assert svc["spec"]["selector"].items() <= dep["spec"]["template"]["metadata"]["labels"].items()
    assert {p["targetPort"] for p in svc["spec"]["ports"]} <= set(named)
    # The job reaches the clustering Service by its name and port.
    host, port = _flag(entry, "--clustering").split(":")
    assert host == svc["metadata"]["name"]
    assert int(port) in {p["port"] for p in svc["spec"]["ports"]}
    # Both entrypoints are commands our CLI has.
    for argv in (entry, container["args"]):
        full = argv if argv[0] == "rode" else ["rode", *argv]
        r = run([RODE, full[1], "--help"])
        assert r.returncode == 0, r.stderr
        unknown = {o for o in _options(full) if o not in r.stdout}
        assert not unknown, f"{full[1]}: {sorted(unknown)}"


def test_dockerfile_basics() -> None:
    text = (DEPLOY / "docker" / "Dockerfile").read_text()
    assert re.search(r"^ARG BASE_IMAGE=python:3\.11-slim", text, re.M)
    assert "download.pytorch.org/whl/cpu" in text
    users = re.findall(r"^USER (\S+)", text, re.M)
    assert users and users[-1] not in ("root", "0")
    entry = json.loads(re.search(r"^ENTRYPOINT (.+)$", text, re.M).group(1))
    assert entry[-1] == "rode"
    ignore = (ROOT / ".dockerignore").read_text().split()
    assert "**" in ignore and "!rode/**" in ignore and "!services/**" in ignore
