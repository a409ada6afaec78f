"""What every benchmark script does with its result: JSON beside a PNG, and on stdout."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any


def save_result(result: dict[str, Any], out: str | Path, plot: Callable[[Path], None]) -> None:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    plot(out.with_suffix(".png"))
    print(json.dumps(result))


def cpu_name() -> str:
    """The CPU as /proc/cpuinfo names it, with family and model: the model name alone is often
    just the vendor's line ("AMD EPYC"), which spans Zen 3 and Zen 5."""
    info = dict.fromkeys(("model name", "cpu family", "model"), "?")
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        key, _, value = (part.strip() for part in line.partition(":"))
        if key in info and info[key] == "?":
            info[key] = value
    return f"{info['model name']} family {info['cpu family']} model {info['model']}"
