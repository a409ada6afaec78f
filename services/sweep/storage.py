"""A sweep dir on any filesystem: a local path or a pyarrow.fs URI (s3://, gs://, ...).

It holds Tune's experiment (a directory per trial) and the resolved spec (``sweep.json``),
which is all ``--resume`` and ``--report`` need. A spec with ``run_dirs`` keeps its trials'
run dirs there instead, each with the checkpoint it continues from (``resume/``), as
``benchmarks/reproduce.py`` reads them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow.fs

from rode.checkpoint import read_metadata
from services.sweep.spec import SpecError, SweepSpec, absolute, parse_spec

SPEC_FILE = "sweep.json"
RUN_DIR = "run"  # in a trial's directory: its `rode train` run dir
# In a committed run dir (benchmarks/queue/.gitignore knows the lock): the latest checkpoint,
# and the lock a trial holds while it trains there.
RESUME = "resume"
LOCK = "queue.lock"


def kept_steps(run_dir: Path) -> int | None:
    """The env steps of a run dir's resume/ checkpoint; None without one."""
    kept = run_dir / RESUME
    return int(read_metadata(kept)["env_steps"]) if kept.is_dir() else None


def last_row(run_dir: Path) -> dict[str, Any] | None:
    metrics = run_dir / "metrics.jsonl"
    lines = metrics.read_text().splitlines() if metrics.exists() else []
    return json.loads(lines[-1]) if lines else None


def run_dir_steps(run_dir: Path) -> int:
    """Env steps a run dir has reached: its resume/ checkpoint's or its last row's."""
    row = last_row(run_dir)
    return max(kept_steps(run_dir) or 0, int(row["env_steps"]) if row else 0)


def sweep_fs(sweep_dir: str) -> tuple[pyarrow.fs.FileSystem, str]:
    """The filesystem and the path on it of a sweep dir."""
    if "://" in sweep_dir:
        return pyarrow.fs.FileSystem.from_uri(sweep_dir)
    return pyarrow.fs.LocalFileSystem(), absolute(sweep_dir)


def read_spec(sweep_dir: str) -> SweepSpec:
    """The spec a sweep dir was started with."""
    fs, path = sweep_fs(sweep_dir)
    if fs.get_file_info(f"{path}/{SPEC_FILE}").type == pyarrow.fs.FileType.NotFound:
        raise SpecError(f"{sweep_dir}: not a sweep dir (no {SPEC_FILE})")
    with fs.open_input_stream(f"{path}/{SPEC_FILE}") as f:
        return parse_spec(json.loads(f.read().decode()))


def write_spec(spec: SweepSpec) -> None:
    fs, path = sweep_fs(spec.sweep_dir)
    fs.create_dir(path, recursive=True)
    with fs.open_output_stream(f"{path}/{SPEC_FILE}") as f:
        f.write(spec.to_json().encode())
