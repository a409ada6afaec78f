"""How long the ``rode`` CLI takes before it does anything: help screens and ``rode maps``.

Each command runs as a fresh process (import cost is the point), ``--repeats`` times; the
median is reported. Several ``--rode`` executables are timed in turns, so that on a busy
machine they see the same load and their ratio means something:

    .venv/bin/python benchmarks/cli_startup.py --rode OLD/.venv/bin/rode --rode .venv/bin/rode
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from results_io import save_result

RESULTS = Path(__file__).resolve().parent / "results"
COMMANDS = (
    ("--help",),
    ("maps",),
    ("train", "--help"),
    ("eval", "--help"),
    ("bench", "--help"),
)


def _seconds(rode: str, args: tuple[str, ...]) -> float:
    start = time.perf_counter()
    subprocess.run([rode, *args], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def measure(rodes: list[str], repeats: int) -> dict[str, Any]:
    """Median wall seconds per executable and command; executables alternate within a round."""
    times: dict[str, dict[str, list[float]]] = {r: {} for r in rodes}
    for _ in range(repeats):
        for args in COMMANDS:
            for rode in rodes:
                times[rode].setdefault(" ".join(args), []).append(_seconds(rode, args))
    return {
        "repeats": repeats,
        "load_average": round(os.getloadavg()[0], 2),
        "median_s": {
            rode: {cmd: round(statistics.median(ts), 3) for cmd, ts in per_cmd.items()}
            for rode, per_cmd in times.items()
        },
    }


def _plot(result: dict[str, Any], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    medians = result["median_s"]
    commands = [" ".join(args) for args in COMMANDS]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    width = 0.8 / len(medians)
    for i, (rode, per_cmd) in enumerate(medians.items()):
        xs = [c + i * width for c in range(len(commands))]
        ax.bar(xs, [per_cmd[c] for c in commands], width, label=rode)
    ax.set_xticks([c + 0.4 - width / 2 for c in range(len(commands))], commands)
    ax.set_ylabel("seconds (median)")
    ax.axhline(1.5, color="grey", linestyle=":", label="1.5 s target")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--rode",
        action="append",
        help="rode executable to time (repeatable; default: the one beside this Python)",
    )
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default=str(RESULTS / "cli_startup.json"))
    args = p.parse_args(argv)
    rodes = args.rode or [str(Path(sys.executable).with_name("rode"))]
    result = measure(rodes, args.repeats)
    save_result(result, args.out, lambda png: _plot(result, png))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
