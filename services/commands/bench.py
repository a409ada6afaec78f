"""``rode bench learner|env|actor``: throughput figures as JSON (see ``benchmarks/`` for more)."""

from __future__ import annotations

import argparse
import json

from rode.config import Algo, ConfigError, apply, build_config, map_preset, parse_sets
from rode.envs.base import EnvSpec
from rode.envs.registry import UnknownEnvError, make_env
from services.errors import UsageError

# Batched envs per actor for the bench: the smallest B that clears 5,000 env steps/s on 3s5z
# with one core (benchmarks/README.md has the sweep).
DEFAULT_ACTOR_ENVS = 32
SYNTHETIC_T = 150


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks that print JSON")
    kinds = p.add_subparsers(dest="kind", required=True)
    learner = kinds.add_parser(
        "learner", help="time one learner update (RODE, or --set algo=...), fused vs loop"
    )
    learner.add_argument("--map", help="take shapes from this map instead of the options below")
    learner.add_argument("--agents", type=int, default=8)
    learner.add_argument("--actions", type=int, default=14)
    learner.add_argument("--obs", type=int, default=128)
    learner.add_argument("--state", type=int, default=216)
    learner.add_argument(
        "--T",
        type=int,
        dest="t",
        help=f"padded steps (default: the map's limit, else {SYNTHETIC_T})",
    )
    learner.add_argument("--batch", type=int, default=32)
    learner.add_argument("--roles", type=int, default=5)
    learner.add_argument("--threads", type=int, default=0, help="torch threads (0: all cores)")
    learner.add_argument(
        "--device", choices=("cpu", "cuda"), default="cpu", help="where the learner runs"
    )
    learner.add_argument("--repeats", type=int, default=6)
    learner.add_argument(
        "--ranks",
        help="data-parallel learner ranks to time, e.g. 1,2 (on a local Ray; ms per update each)",
    )
    learner.add_argument(
        "--lengths",
        help="episode lengths cycled over the batch, e.g. 35,35,35,35,400 (default: all T)",
    )
    learner.add_argument("--set", action="append", default=[], dest="sets", metavar="KEY=VALUE")
    learner.add_argument("--json", action="store_true", help="(always JSON; accepted for symmetry)")
    learner.set_defaults(func=run_learner)
    env = kinds.add_parser("env", help="env steps/s with random legal actions, one core")
    env.add_argument("--map", default="3s5z")
    env.add_argument("--batch", type=int, default=128)
    env.add_argument("--steps", type=int, default=200)
    env.add_argument("--seed", type=int, default=0)
    env.add_argument("--json", action="store_true")
    env.set_defaults(func=run_env)
    actor = kinds.add_parser("actor", help="env steps/s of one rollout actor (env + inference)")
    actor.add_argument("--map", default="3s5z")
    actor.add_argument("--envs", type=int, default=DEFAULT_ACTOR_ENVS, help="batched envs (B)")
    actor.add_argument("--steps", type=int, default=200, help="actor steps (each steps B envs)")
    actor.add_argument("--epsilon", type=float, default=0.05)
    actor.add_argument("--algo", default="rode", choices=tuple(Algo))
    actor.add_argument("--seed", type=int, default=0)
    actor.add_argument("--json", action="store_true", help="(always JSON; accepted for symmetry)")
    actor.set_defaults(func=run_actor)


def _int_list(text: str, flag: str, high: int, bound: str) -> list[int]:
    """A comma-separated list of integers from 1 to ``high``; UsageError naming ``flag``."""
    try:
        values = [int(n) for n in text.split(",")]
    except ValueError:
        raise UsageError(f"{flag} must be comma-separated integers, got {text!r}") from None
    if not all(0 < n <= high for n in values):
        raise UsageError(f"{flag} must be between 1 and {bound}, got {text}")
    return values


def run_learner(args: argparse.Namespace) -> int:
    import torch

    from services.bench.learner import bench_learner

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: torch sees no CUDA GPU here (a CPU-only build or no GPU)")
    try:
        if args.map:
            env = make_env(args.map, 1, 0)
            spec = env.spec
            env.close()
            config = build_config(args.map, map_preset(args.map), sets=parse_sets(args.sets))
            t = spec.episode_limit if args.t is None else args.t
        else:
            t = SYNTHETIC_T if args.t is None else args.t
            # The state's head is n agent blocks, as on skirmish (QPLEX's keys and HSD's decoder
            # read them).
            blocks = {"agent_state_dim": args.state // args.agents}
            spec = EnvSpec(
                "synthetic", args.agents, args.obs, args.state, args.actions, t, **blocks
            )
            sets = {"n_roles": args.roles, **parse_sets(args.sets)}
            config = build_config("synthetic", {}, sets=sets)
    except (ConfigError, UnknownEnvError) as exc:
        raise UsageError(str(exc)) from None
    if min(args.batch, t, args.repeats) <= 0:
        raise UsageError("--batch, --T and --repeats must be positive")
    lengths = None if args.lengths is None else _int_list(args.lengths, "--lengths", t, f"T={t}")
    if args.ranks is not None:
        from services.bench.ranks import bench_ranks

        if args.device != "cpu":
            raise UsageError("--ranks times ranks on the CPU; --device cuda times one learner")

        ranks = _int_list(args.ranks, "--ranks", args.batch, f"the batch ({args.batch})")
        # Each rank on one core, as the distributed learner runs them.
        one_core = {"learner_threads": torch.get_num_threads(), "learner_unroll_threads": 1}
        config = apply(config, one_core).validate()
        result = bench_ranks(spec, config, args.batch, t, args.repeats, ranks, lengths)
    else:
        result = bench_learner(spec, config, args.batch, t, args.repeats, lengths, args.device)
    print(json.dumps(result))
    return 0


def run_env(args: argparse.Namespace) -> int:
    from services.bench.env import bench_env

    try:
        result = bench_env(args.map, args.batch, args.steps, args.seed)
    except (UnknownEnvError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    print(json.dumps(result))
    return 0


def run_actor(args: argparse.Namespace) -> int:
    from services.bench.actor import bench_actor

    try:
        result = bench_actor(args.map, args.envs, args.steps, args.seed, args.epsilon, args.algo)
    except (UnknownEnvError, ConfigError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    print(json.dumps(result))
    return 0
