"""Checkpoints as a directory of safetensors + JSON blobs with a sha256 manifest.

Nothing is ever pickled: tensors go to safetensors, everything else to JSON, and every blob's
sha256 is checked on load so a truncated or altered file is refused instead of half-loaded.
The manifest's ``format_version`` names the layout, so that a later layout is refused by name
instead of being misread; manifests from before the field existed are version 1.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import secrets
import shutil
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

FORMAT = "rode-checkpoint/1"
FORMAT_VERSION = 1  # bump when the blob layout changes; _manifest refuses newer ones
MANIFEST = "manifest.json"


class CheckpointError(ValueError):
    """A checkpoint that cannot be trusted; the message names the path and the blob."""


@dataclass
class Checkpoint:
    metadata: dict[str, Any]
    tensors: dict[str, dict[str, torch.Tensor]] = field(default_factory=dict)
    documents: dict[str, Any] = field(default_factory=dict)


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


# ``.<final>.<random>.<pid>@<host>.tmp``: the writer is named, so a cleaner can tell a killed
# save's directory from one still being written.
_TEMP = re.compile(r"^\..+\.[0-9a-f]{8}\.(\d+)@([^@/]+)\.tmp$")


def temp_writer(name: str) -> tuple[int, str] | None:
    """(pid, host) of the save writing the temporary directory ``name``; None if not one."""
    match = _TEMP.match(name)
    return None if match is None else (int(match[1]), match[2])


def write_checkpoint(path: str | Path, ckpt: Checkpoint, replace: bool = True) -> dict[str, str]:
    """Write atomically: blobs go to a temporary directory that is renamed when complete.

    ``replace=False`` refuses (FileExistsError) a ``path`` that exists instead of replacing it.
    Files and directories get the usual modes under the umask (0644 and 0755 by default), so
    a shared artifacts directory stays readable.
    """
    path = Path(path)
    if not replace and path.exists():
        raise FileExistsError(errno.EEXIST, "already exists", str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(
        f".{path.name}.{secrets.token_hex(4)}.{os.getpid()}@{socket.gethostname()}.tmp"
    )
    tmp.mkdir()
    try:
        # save_file streams the tensors to disk (``save`` would hold two copies of a replay
        # blob in memory) but makes its files 0600 whatever the umask: give them the mode
        # the umask gives a file here, read off the directory mkdir just made.
        file_mode = tmp.stat().st_mode & 0o666
        for name, tensors in ckpt.tensors.items():
            blob = tmp / f"{name}.safetensors"
            save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, blob)
            blob.chmod(file_mode)
        for name, doc in ckpt.documents.items():
            (tmp / f"{name}.json").write_text(json.dumps(doc))
        blobs = {p.name: sha256_file(p) for p in sorted(tmp.iterdir())}
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "metadata": ckpt.metadata,
            "blobs": blobs,
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1))
        for p in tmp.iterdir():
            with p.open("rb") as f:
                os.fsync(f.fileno())
        old = None
        if path.exists():
            if not replace:  # appeared while we wrote
                raise FileExistsError(errno.EEXIST, "already exists", str(path))
            # a directory cannot be replaced atomically: move it aside first
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            path.rename(old)
        tmp.rename(path)  # onto a directory that appeared meanwhile: ENOTEMPTY, not a merge
        fsync_dir(path.parent)
        if old is not None:
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return blobs


def fsync_dir(path: Path) -> None:
    """Make a rename inside ``path`` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _manifest(path: Path) -> dict[str, Any]:
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: not a checkpoint (no {MANIFEST})") from None
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path}/{MANIFEST}: corrupt JSON ({exc.msg})") from None
    if manifest.get("format") != FORMAT:
        raise CheckpointError(f"{path}: unknown checkpoint format {manifest.get('format')!r}")
    version = manifest.get("format_version", 1)
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise CheckpointError(f"{path}: unknown checkpoint format_version {version!r}")
    if version > FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format_version {version} is newer than this rode reads "
            f"({FORMAT_VERSION}); upgrade rode to load it"
        )
    for key in ("blobs", "metadata"):
        if not isinstance(manifest.get(key), dict):
            raise CheckpointError(f"{path}/{MANIFEST}: no {key!r} mapping")
    return manifest


def require_metadata(ckpt: Checkpoint, *keys: str) -> None:
    """CheckpointError (one line) unless the metadata has every key a command reads."""
    missing = [key for key in keys if key not in ckpt.metadata]
    if missing:
        raise CheckpointError(
            f"checkpoint metadata lacks {', '.join(map(repr, missing))}: not a training run's"
        )


def verify_checkpoint(path: str | Path) -> list[str]:
    """Every problem found, one line each; empty when all blobs match their sha256."""
    path = Path(path)
    problems = []
    for name, expected in _manifest(path)["blobs"].items():
        blob = path / name
        if not blob.exists():
            problems.append(f"{blob}: missing blob")
        elif sha256_file(blob) != expected:
            problems.append(f"{blob}: sha256 mismatch (file altered or truncated)")
    return problems


def read_metadata(path: str | Path) -> dict[str, Any]:
    """A checkpoint's metadata without loading (or verifying) its blobs: cheap status checks."""
    return _manifest(Path(path))["metadata"]


def read_checkpoint(path: str | Path) -> Checkpoint:
    path = Path(path)
    problems = verify_checkpoint(path)
    if problems:
        raise CheckpointError(problems[0])
    manifest = _manifest(path)
    ckpt = Checkpoint(metadata=manifest["metadata"])
    for name in manifest["blobs"]:
        stem, suffix = name.rsplit(".", 1)
        try:
            if suffix == "safetensors":
                ckpt.tensors[stem] = load_file(path / name)
            else:
                ckpt.documents[stem] = json.loads((path / name).read_text())
        except (SafetensorError, json.JSONDecodeError) as exc:
            raise CheckpointError(f"{path / name}: unreadable ({exc})") from None
    return ckpt


def optimizer_to_blobs(state: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Split ``optimizer.state_dict()`` into tensors and a JSON document."""
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, per_param in state["state"].items():
        for key, value in per_param.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{pid}.{key}"] = value
            else:
                scalars.setdefault(str(pid), {})[key] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def optimizer_from_blobs(tensors: dict[str, torch.Tensor], doc: dict[str, Any]) -> dict[str, Any]:
    """The inverse of ``optimizer_to_blobs``: a dict ``optimizer.load_state_dict`` accepts."""
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        pid, key = name.split(".", 1)
        state.setdefault(int(pid), {})[key] = value
    for pid, per_param in doc["scalars"].items():
        state.setdefault(int(pid), {}).update(per_param)
    return {"state": state, "param_groups": doc["param_groups"]}
