"""``rode train``: build the config, wire the registry and clustering service, run training.

``--local`` runs actor, buffer and learner in this process; without it the same pieces run as
Ray actors (``services/distributed``). The defaults are embedded: a file
registry under ``runs/registry`` and the clustering gRPC server started in-process on an
ephemeral port, so the laptop path and the cluster path run the same code.

Everything a run needs that can be checked before training is, each a one-line error with exit
2: the config, the run dir, the registry (name, index, artifact root) and a clustering service
(address, TLS, token). A checkpoint the registry refuses mid-run is retried and at worst written
to ``<run_dir>/fallback-checkpoints/`` (``rode.training_loop``); such a run, and one whose every
role fit failed, exits 1 after its summary.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import TYPE_CHECKING

from rode.config import (
    Ablation,
    Algo,
    Config,
    ConfigError,
    build_config,
    map_preset,
    parse_sets,
)
from rode.envs.registry import UnknownEnvError
from services.clustering import TOKEN_ENV
from services.errors import RunFailed, UsageError

# torch, sklearn and ray load in run(), not here, so `rode --help` takes no seconds; the
# clustering server generates protobuf code on import, and --local needs none.
if TYPE_CHECKING:
    from rode.checkpoint import Checkpoint
    from rode.training_loop import TrainingLoop
    from services.clustering.server import ClusteringServer
    from services.distributed.driver import DistributedTrainer

DEFAULT_REGISTRY = "file://runs/registry"
DEFAULT_MAP = "3m"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train RODE or a baseline (QMIX, VDN, QPLEX, ROMA, HSD)")
    p.add_argument("--local", action="store_true", help="run everything in this process")
    p.add_argument("--map", help=f"built-in map or PettingZoo module (default {DEFAULT_MAP})")
    p.add_argument("--algo", choices=tuple(Algo))
    p.add_argument("--ablation", choices=tuple(Ablation))
    p.add_argument("--steps", type=int, help="env steps to train for")
    p.add_argument("--seed", type=int)
    p.add_argument("--config", help="YAML or JSON file of config keys")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="sets")
    p.add_argument("--run-dir", help="where metrics.jsonl and plots go (default runs/<name>)")
    p.add_argument("--name", help="registry name of this run (default: the run dir's name)")
    p.add_argument(
        "--registry", default=DEFAULT_REGISTRY, help="file://PATH or redis://HOST:PORT/DB"
    )
    p.add_argument("--artifacts", help="blob root for a redis registry")
    p.add_argument(
        "--resume",
        metavar="REF",
        help="continue from NAME, NAME@VERSION, NAME@ALIAS or a checkpoint directory",
    )
    p.add_argument(
        "--clustering",
        default="embedded",
        help="clustering service address HOST:PORT, 'embedded' (in-process server) or 'inline'",
    )
    p.add_argument(
        "--clustering-token",
        help=f"bearer token of the clustering service (default: ${TOKEN_ENV})",
    )
    p.add_argument(
        "--clustering-ca", metavar="PATH", help="PEM CA of a TLS clustering service HOST:PORT"
    )
    p.add_argument("--refit-interval", type=int, help="env steps between role refits after t_e")
    p.add_argument(
        "--save-replay",
        action="store_true",
        default=None,  # absent: the config's save_replay holds
        help="checkpoints carry the replay buffer, so a resume samples as the run would have",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    ray = p.add_argument_group("distributed (without --local)")
    ray.add_argument("--ray-address", help="Ray cluster to join (default: RAY_ADDRESS, else local)")
    ray.add_argument("--actors", type=int, help="rollout workers (default: one per spare core)")
    ray.add_argument("--envs-per-actor", type=int, help="batched envs per rollout worker")
    ray.add_argument(
        "--learner-ranks", type=int, help="learner processes sharing each update (default 1)"
    )
    ray.add_argument("--samples-per-insert", type=float, help="episodes sampled per inserted")
    ray.add_argument("--eval-interval", type=int, help="env steps between greedy evaluations")
    ray.add_argument("--eval-episodes", type=int, help="greedy episodes per evaluation")
    ray.add_argument("--metrics-export-port", type=int, help="Ray metrics port of a local Ray")
    p.set_defaults(func=run)


def _overrides(args: argparse.Namespace) -> dict[str, object]:
    sets: dict[str, object] = dict(parse_sets(args.sets))
    flags = {
        "algo": args.algo,
        "ablation": args.ablation,
        "steps": args.steps,
        "seed": args.seed,
        "refit_interval": args.refit_interval,
        "save_replay": args.save_replay,
        "num_envs": args.envs_per_actor,
        "learner_ranks": args.learner_ranks,
        "samples_per_insert": args.samples_per_insert,
        "eval_interval": args.eval_interval,
        "eval_episodes": args.eval_episodes,
    }
    sets.update({k: v for k, v in flags.items() if v is not None})
    return sets


def _check_clustering(args: argparse.Namespace) -> str | None:
    """The token to send; UsageError for an address that is not HOST:PORT, or a CA that is
    not a file or has no service to verify."""
    spec = args.clustering
    if spec not in ("inline", "embedded"):
        host, sep, port = spec.rpartition(":")
        if not (sep and host and port.isdigit() and 0 < int(port) < 65536):
            raise UsageError(f"--clustering {spec!r}: expected HOST:PORT, 'embedded' or 'inline'")
    if args.clustering_ca is not None:
        if spec in ("inline", "embedded"):
            raise UsageError(f"--clustering-ca needs --clustering HOST:PORT, not {spec!r}")
        if not os.path.isfile(args.clustering_ca):
            raise UsageError(f"--clustering-ca: no such file {args.clustering_ca}")
    return args.clustering_token or os.environ.get(TOKEN_ENV) or None


def _clustering_address(
    spec: str, token: str | None, tls_ca: str | None
) -> tuple[str | None, ClusteringServer | None]:
    """(address or None for in-process fitting, the embedded server to stop afterwards); a
    service HOST:PORT that is unreachable, not serving or refuses ``token`` is a UsageError."""
    if spec == "inline":
        return None, None
    if spec == "embedded":
        from services.clustering.server import start_embedded_server

        server, address = start_embedded_server(token=token)
        return address, server
    from rode.role_action_spaces import ClusteringUnavailable
    from services.clustering.client import check_access

    try:
        check_access(spec, token, tls_ca)
    except ClusteringUnavailable as exc:
        raise UsageError(str(exc)) from None
    return spec, None


def _start_clustering_and_ray(
    args: argparse.Namespace, token: str | None
) -> tuple[str | None, ClusteringServer | None]:
    """``_clustering_address``, then Ray unless ``--local``; the embedded server starts on a
    thread while Ray does, since both mostly wait on processes they spawn (on a 2-core Zen 3
    its fit worker took 2.8 s and ``ray.init`` 9.7 s one after the other). A service address
    is checked first, so a bad one is refused before Ray starts."""
    if args.local or args.clustering != "embedded":
        clustering = _clustering_address(args.clustering, token, args.clustering_ca)
        if not args.local:
            _connect_ray(args)
        return clustering
    with ThreadPoolExecutor(1) as pool:
        embedded = pool.submit(_clustering_address, args.clustering, token, args.clustering_ca)
        try:
            _connect_ray(args)
        except BaseException:
            with suppress(Exception):
                if (server := embedded.result()[1]) is not None:
                    server.stop()
            raise
        return embedded.result()


def _connect_ray(args: argparse.Namespace) -> None:
    from services.distributed.driver import connect_ray

    connect_ray(args.ray_address, args.metrics_export_port)


def _check_run_dir(run_dir: Path) -> None:
    """UsageError unless ``run_dir`` is (or can be made) a writable directory."""
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        probe = run_dir / f".write-test-{os.getpid()}"
        probe.touch()
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"--run-dir {run_dir}: {exc.strerror or exc}") from None


def run(args: argparse.Namespace) -> int:
    from rode.checkpoint import CheckpointError, require_metadata
    from rode.local_trainer import LocalTrainer
    from rode.reporting import rotate_run_files, trim_run_files
    from rode.training_loop import SinkUnavailable
    from services.clustering import make_clusterer
    from services.registry import RegistryError, load_checkpoint, open_registry

    if args.actors is not None and args.actors <= 0:
        raise UsageError(f"--actors must be positive, got {args.actors}")
    token = _check_clustering(args)
    try:
        registry = open_registry(args.registry, args.artifacts)
        resume: Checkpoint | None = (
            load_checkpoint(args.resume, args.registry, args.artifacts) if args.resume else None
        )
        if resume is not None:
            require_metadata(resume, "map", "config", "env_steps")
        map_name = args.map or (resume.metadata["map"] if resume else DEFAULT_MAP)
        base = resume.metadata["config"] if resume else {}
        config = build_config(
            map_name,
            {**map_preset(map_name), **{k: v for k, v in base.items() if k != "map"}},
            args.config,
            _overrides(args),
        )
        name = args.name or (resume.metadata.get("name") if resume else None)
        default_name = f"{config.algo}-{config.map.replace('/', '-')}-s{config.seed}"
        run_dir = Path(args.run_dir or f"runs/{name or default_name}")
        name = name or run_dir.name
        registry.check(name)
    except (ConfigError, UnknownEnvError, CheckpointError, RegistryError) as exc:
        raise UsageError(str(exc)) from None
    if args.local and config.learner_ranks > 1:
        raise UsageError(f"learner_ranks={config.learner_ranks} runs on Ray: drop --local")
    _check_run_dir(run_dir)

    def save(ckpt: Checkpoint) -> str:
        try:
            win_rate = ckpt.metadata.get("test_battle_won_mean")
            version = registry.save(name, ckpt, test_win_rate=win_rate)
        except (RegistryError, OSError) as exc:
            raise SinkUnavailable(str(exc)) from None
        return f"{name}@{version}"

    if resume is None and (kept := rotate_run_files(run_dir)):
        print(f"a previous run's files were moved to {', '.join(map(str, kept))}", file=sys.stderr)
    if resume is not None and (moved := trim_run_files(run_dir, resume.metadata["env_steps"])):
        print(
            f"{moved} rows logged after the checkpoint moved to *.discarded.jsonl", file=sys.stderr
        )
    address, server = _start_clustering_and_ray(args, token)
    try:
        trainer: TrainingLoop
        if args.local:
            clusterer = make_clusterer(address, token, args.clustering_ca)
            trainer = LocalTrainer(
                config, run_dir, clusterer, sink=save, quiet=args.quiet, name=name
            )
        else:
            trainer = _distributed(args, config, run_dir, name, (address, token), save)
        if resume is not None:
            trainer.restore(resume)
        with _stop_on_signal(trainer.request_stop):
            final = trainer.run()
    except (UnknownEnvError, ConfigError, CheckpointError) as exc:
        raise UsageError(str(exc)) from None
    finally:
        if server is not None:
            server.stop()
    failure_kinds = (
        dict(getattr(clusterer, "failure_kinds", {}))  # a GrpcClusterer's
        if args.local
        else trainer.clustering_failure_kinds  # type: ignore[union-attr]  # distributed
    )
    summary = {"checkpoint": trainer.last_checkpoint, "run_dir": str(run_dir), **final}
    if failure_kinds:
        summary["clustering_failure_kinds"] = failure_kinds
    if trainer.fallback_checkpoints:
        summary["fallback_checkpoints"] = trainer.fallback_checkpoints
    print(json.dumps(summary), file=sys.stdout)
    print(f"saved {trainer.last_checkpoint}; metrics and plots in {run_dir}", file=sys.stderr)
    if trainer.stop_requested:
        last = trainer.last_checkpoint
        ref = last if last in trainer.fallback_checkpoints else name
        print(f"stopped early; continue with --resume {ref}", file=sys.stderr)
    if trainer.fallback_checkpoints:
        raise RunFailed(
            f"the registry refused {len(trainer.fallback_checkpoints)} checkpoint(s), written to"
            f" {', '.join(trainer.fallback_checkpoints)} instead"
        )
    if final.get("clustering_failures") and not final.get("role_space_version"):
        kinds = ", ".join(f"{k} x{n}" for k, n in failure_kinds.items()) or "see above"
        raise RunFailed(f"every role fit failed ({kinds}): the run has no role action spaces")
    return 0


@contextmanager
def _stop_on_signal(request_stop: Callable[[], None]) -> Iterator[None]:
    """SIGTERM or Ctrl-C ends training at the next step with a checkpoint; a second one kills.

    Queues (``benchmarks/reproduce.py``) and schedulers stop runs this way and lose nothing.
    """

    def on_signal(signum: int, _frame: object) -> None:
        signal.signal(signum, previous[signal.Signals(signum)])
        print(f"{signal.Signals(signum).name}: saving a checkpoint, then stopping", file=sys.stderr)
        request_stop()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _distributed(
    args: argparse.Namespace,
    config: Config,
    run_dir: Path,
    name: str,
    clustering: tuple[str | None, str | None],
    save: Callable[[Checkpoint], str],
) -> DistributedTrainer:
    from services.distributed.driver import DistributedOptions, DistributedTrainer, default_actors

    # isort: split
    import ray  # after services.distributed, which sets RAY_AUTH_MODE for ray's import

    # Ray is up (``_start_clustering_and_ray``). A GPU for each learner rank, or none: NCCL
    # wants one device per rank.
    gpus = 1.0 if ray.cluster_resources().get("GPU", 0) >= config.learner_ranks else 0.0
    address, token = clustering
    options = DistributedOptions(
        actors=args.actors or default_actors(config.learner_ranks),
        run=name,
        clustering=address,
        learner_gpus=gpus,
        clustering_token=token,
        clustering_ca=args.clustering_ca,
    )
    return DistributedTrainer(config, run_dir, options, save, quiet=args.quiet)
