"""Run-dir records: a fresh run in a used run dir starts clean, a resumed one keeps its files."""

from __future__ import annotations

from pathlib import Path

import torch

from rode.config import Config
from rode.envs.registry import make_env
from rode.reporting import RunRecord, rotate_run_files, trim_run_files

CONFIG = Config(map="toy/rendezvous").validate()
SPEC = make_env(CONFIG.map, 1, 0).spec


def _record(run_dir: Path, name: str, checkpoint: str | None = None) -> RunRecord:
    """A run record, optionally with a saved checkpoint and one role fit at 1,000 steps."""
    record = RunRecord(run_dir, name, CONFIG, SPEC)
    if checkpoint:
        record.checkpoint_saved(checkpoint)
        record.role_fit(1000, 1, torch.zeros(SPEC.n_actions, 2), [list(range(SPEC.n_actions))])
    return record


def test_fresh_run_moves_every_record_aside(tmp_path: Path) -> None:
    _record(tmp_path, "old", checkpoint="old@3")
    (tmp_path / "metrics.jsonl").write_text('{"env_steps": 1000}\n')

    kept = rotate_run_files(tmp_path)
    assert sorted(p.name.split(".")[0] for p in kept) == ["metrics", "role_fits", "run"]
    fresh = _record(tmp_path, "new")
    assert fresh.info["checkpoint"] is None and fresh.fit_version == 0
    fresh.role_fit(500, 1, torch.zeros(SPEC.n_actions, 2), [list(range(SPEC.n_actions))])
    assert (tmp_path / "role_fits.jsonl").read_text().count("\n") == 1


def test_resumed_run_keeps_its_checkpoint_and_fit_version(tmp_path: Path) -> None:
    _record(tmp_path, "r", checkpoint="r@2")
    again = _record(tmp_path, "r")
    assert again.info["checkpoint"] == "r@2" and again.fit_version == 1


def test_resume_moves_rows_logged_after_the_checkpoint_aside(tmp_path: Path) -> None:
    # A process killed at 3,500 steps had logged rows and a role fit past its last
    # checkpoint (2,000): the resumed run redoes those steps, so they must not stay.
    (tmp_path / "metrics.jsonl").write_text(
        "".join(f'{{"env_steps": {s}}}\n' for s in (1000, 2000, 3000))
    )
    (tmp_path / "role_fits.jsonl").write_text('{"env_steps": 2500, "role_space_version": 1}\n')
    assert trim_run_files(tmp_path, 2000) == 2
    assert (tmp_path / "metrics.jsonl").read_text().splitlines() == [
        '{"env_steps": 1000}',
        '{"env_steps": 2000}',
    ]
    assert (tmp_path / "metrics.discarded.jsonl").read_text() == '{"env_steps": 3000}\n'
    assert (tmp_path / "role_fits.jsonl").read_text() == ""
    assert trim_run_files(tmp_path, 2000) == 0  # nothing left to move
