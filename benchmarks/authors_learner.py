"""The authors' RODE learner update timed beside ours on this machine (issue 52's baseline).

    git clone https://github.com/TonghanWang/RODE ~/RODE     # f07ec70; not part of this repository
    .venv/bin/python benchmarks/authors_learner.py --rode-src ~/RODE/src --rounds 3

Their code stays in their checkout: this script imports ``RODELearner`` and ``RODEMAC`` from
``--rode-src`` and drives ``RODELearner.train`` on a synthetic batch of ``rode bench
learner``'s default shapes (32 episodes x 8 agents x T150, obs 128, state 216, 14 actions, 5
roles), with the released config's values (``src/config/default.yaml`` and ``algs/rode.yaml``)
and a logger that drops what it is given. The run is put in phase two as their
``update_role_action_spaces`` leaves it after the 50K-step fit, with five fixed random spaces
instead of k-means: five role heads, the action encoder no longer trained. Their optimiser
holds the parameters it was built with, so heads 3 and 4 would never be trained (a finding of
``../shared/reference/authors-code-facts.md``); it is rebuilt over all of them, as ours is
(``--as-built`` keeps theirs).

Each round times theirs in one child process and then ours (``rode bench learner --T 150``) in
another, so neither one's allocator or thread settings reach the other, and the ratios come
from the same minutes. ``--threads`` sets both sides' torch threads; ours also reports its
update on two learner threads (``two_threads_ms``). Writes
``results/distributed/authors_learner.json``, one entry per CPU (family and model): the ratio
depends on the machine, so a run on another one adds to the file instead of replacing it.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from results_io import cpu_name

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "distributed" / "authors_learner.json"
AGENTS, ACTIONS, OBS, STATE, BATCH, T, ROLES, INTERVAL = 8, 14, 128, 216, 32, 150, 5, 5


def released_config() -> SimpleNamespace:
    """The keys their MAC and learner read, at default.yaml's and algs/rode.yaml's values."""
    return SimpleNamespace(
        n_agents=AGENTS,
        n_actions=ACTIONS,
        obs_shape=OBS,
        state_shape=STATE,
        obs_last_action=True,
        obs_agent_id=True,
        rnn_hidden_dim=64,
        gamma=0.99,
        batch_size=BATCH,
        lr=5e-4,
        optim_alpha=0.99,
        optim_eps=1e-5,
        grad_norm_clip=10,
        use_cuda=False,
        device="cpu",
        learner_log_interval=10**9,
        action_selector="soft_epsilon_greedy",
        action_encoder="obs_reward",
        epsilon_start=1.0,
        epsilon_finish=0.05,
        role_epsilon_finish=0.05,
        epsilon_anneal_time=70000,
        epsilon_anneal_time_exp=70000,
        target_update_interval=200,
        agent_output_type="q",
        double_q=True,
        mixer="qmix",
        role_mixer="qmix",
        mixing_embed_dim=32,
        hypernet_layers=2,
        hypernet_embed=64,
        mac="rode_mac",
        agent="rode",
        role="dot",
        role_selector="dot",
        n_role_clusters=ROLES,
        role_interval=INTERVAL,
        state_latent_dim=32,
        action_latent_dim=20,
        role_action_spaces_update_start=50000,
        verbose=False,
    )


class _Quiet:
    """Their logger's interface (sacred and TensorBoard behind it), doing nothing."""

    def __init__(self) -> None:
        self.console_logger = self

    def info(self, *args: Any) -> None:
        pass

    def log_stat(self, *args: Any) -> None:
        pass


class SyntheticBatch:
    """``EpisodeBatch``'s interface over random tensors with their scheme's keys and dtypes;
    roles held for blocks of ``INTERVAL`` steps."""

    def __init__(self, torch: Any, seed: int) -> None:
        g = torch.Generator().manual_seed(seed)
        steps = T + 1
        self.batch_size, self.max_seq_length, self.device = BATCH, steps, "cpu"
        actions = torch.randint(0, ACTIONS, (BATCH, steps, AGENTS, 1), generator=g)
        blocks = torch.randint(0, ROLES, (BATCH, -(-steps // INTERVAL), AGENTS, 1), generator=g)
        self.data = {
            "obs": torch.rand(BATCH, steps, AGENTS, OBS, generator=g),
            "state": torch.rand(BATCH, steps, STATE, generator=g),
            "avail_actions": torch.ones(BATCH, steps, AGENTS, ACTIONS, dtype=torch.int),
            "actions": actions,
            "actions_onehot": torch.zeros(BATCH, steps, AGENTS, ACTIONS).scatter_(-1, actions, 1),
            "reward": torch.rand(BATCH, steps, 1, generator=g),
            "terminated": torch.zeros(BATCH, steps, 1, dtype=torch.uint8),
            "filled": torch.ones(BATCH, steps, 1, dtype=torch.long),
            "roles": blocks.repeat_interleave(INTERVAL, dim=1)[:, :steps].contiguous(),
        }

    def __getitem__(self, key: str) -> Any:
        return self.data[key]


def time_theirs(rode_src: str, threads: int, repeats: int, as_built: bool) -> dict[str, Any]:
    """Milliseconds per ``RODELearner.train`` call in phase two, after one warm-up call."""
    sys.path.insert(0, rode_src)
    import numpy as np
    import torch
    from controllers.rode_controller import RODEMAC
    from learners.rode_learner import RODELearner
    from modules.roles import REGISTRY as roles

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    args = released_config()
    scheme = {"obs": {"vshape": OBS}, "actions_onehot": {"vshape": (ACTIONS,)}}
    mac = RODEMAC(scheme, {"agents": AGENTS}, args)
    learner = RODELearner(mac, scheme, _Quiet(), args)
    # What update_role_action_spaces leaves after its fit, with fixed random spaces: every
    # role has an action, every action a role.
    rng = np.random.default_rng(0)
    spaces = (rng.random((ROLES, ACTIONS)) < 0.3).astype(np.float32)
    spaces[np.arange(ACTIONS) % ROLES, np.arange(ACTIONS)] = 1.0
    action_repr = mac.action_encoder()
    while len(mac.roles) < ROLES:
        mac.roles.append(roles[args.role](args))
    mac.n_roles = ROLES
    for head, space in zip(mac.roles, spaces, strict=True):
        head.update_action_space(space)
    mac.role_action_spaces = torch.from_numpy(spaces)
    sizes = mac.role_action_spaces.sum(-1, keepdim=True)
    mac.role_latent = (mac.role_action_spaces @ action_repr / sizes).detach()
    mac.action_repr = action_repr.detach()
    learner.role_action_spaces_updated = False
    learner._update_targets()
    if not as_built:
        learner.params = [
            *mac.parameters(),
            *learner.mixer.parameters(),
            *learner.role_mixer.parameters(),
        ]
        learner.optimiser = torch.optim.RMSprop(
            learner.params, lr=args.lr, alpha=args.optim_alpha, eps=args.optim_eps
        )
    batch = SyntheticBatch(torch, seed=0)
    learner.train(batch, t_env=100_000, episode_num=0)
    calls = []
    for episode in range(1, repeats + 1):
        start = time.perf_counter()
        learner.train(batch, t_env=100_000, episode_num=episode)
        calls.append((time.perf_counter() - start) * 1000)
    return {
        "authors_ms": round(statistics.mean(calls), 1),
        "calls_ms": [round(c, 1) for c in calls],
    }


def _child(args: list[str]) -> dict[str, Any]:
    out = subprocess.run(args, check=True, capture_output=True, text=True, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rode-src", required=True, help="the src/ dir of a TonghanWang/RODE checkout")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--as-built", action="store_true", help="their optimiser as they build it")
    p.add_argument("--theirs-only", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if not (Path(args.rode_src) / "learners" / "rode_learner.py").is_file():
        p.error(f"--rode-src {args.rode_src}: no learners/rode_learner.py there")
    if args.theirs_only:
        print(json.dumps(time_theirs(args.rode_src, args.threads, args.repeats, args.as_built)))
        return 0
    theirs = [sys.executable, __file__, "--rode-src", args.rode_src, "--theirs-only"]
    theirs += ["--threads", str(args.threads), "--repeats", str(args.repeats)]
    theirs += ["--as-built"] if args.as_built else []
    ours = [sys.executable, "-m", "services.cli", "bench", "learner", "--T", str(T)]
    ours += ["--threads", str(args.threads), "--repeats", str(args.repeats)]
    rounds = []
    for _ in range(args.rounds):
        a = _child(theirs)
        b = _child(ours)
        rounds.append(
            {
                "authors_ms": a["authors_ms"],
                "ours_ms": b["fused_ms"],
                "ours_two_threads_ms": b["two_threads_ms"],
                "loop_variant_ms": b["loop_ms"],
                "ratio": round(a["authors_ms"] / b["fused_ms"], 2),
                "ratio_vs_two_threads": round(a["authors_ms"] / b["two_threads_ms"], 2),
                "floor_ms": round(b["gflop_per_update"] / b["peak_gflops_per_s"] * 1000, 1),
            }
        )
        print(json.dumps(rounds[-1]), flush=True)
    result = {"command": " ".join(["python", *sys.argv]), "threads": args.threads, "rounds": rounds}
    by_cpu = json.loads(OUT.read_text())["by_cpu"] if OUT.is_file() else {}
    by_cpu[cpu_name()] = result
    OUT.write_text(json.dumps({"by_cpu": by_cpu}, indent=1) + "\n")
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
