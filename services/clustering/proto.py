"""The protobuf and gRPC modules for ``clustering.proto``, generated on first import.

Generated code is not committed: a fresh clone (or an edited .proto) regenerates it here with
grpc_tools.protoc, under a file lock so that concurrent importers (the server subprocess and a
test) do not see half-written files. Outputs go to ``services/clustering/generated/``.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
PROTO = HERE / "clustering.proto"
GENERATED = HERE / "generated"
OUTPUTS = ("clustering_pb2.py", "clustering_pb2_grpc.py")


def _fresh() -> bool:
    proto_mtime = PROTO.stat().st_mtime
    return (GENERATED / "__init__.py").exists() and all(
        (GENERATED / name).exists() and (GENERATED / name).stat().st_mtime >= proto_mtime
        for name in OUTPUTS
    )


def _generate() -> None:
    """Run protoc in a scratch tree laid out like the package, then move outputs into place.

    The scratch layout makes protoc emit ``from services.clustering.generated import ...`` in
    the gRPC module, so nothing has to be rewritten after generation.
    """
    import grpc_tools
    from grpc_tools import protoc

    include = Path(grpc_tools.__file__).resolve().parent / "_proto"
    scratch = Path(tempfile.mkdtemp(prefix=".protoc-", dir=HERE))
    try:
        rel = Path("services/clustering/generated")
        (scratch / rel).mkdir(parents=True)
        shutil.copyfile(PROTO, scratch / rel / PROTO.name)
        rc = protoc.main(
            [
                "grpc_tools.protoc",
                f"-I{scratch}",
                f"-I{include}",
                f"--python_out={scratch}",
                f"--grpc_python_out={scratch}",
                str(rel / PROTO.name),
            ]
        )
        if rc != 0:
            raise ImportError(f"protoc failed on {PROTO} (exit {rc})")
        for name in OUTPUTS:
            os.replace(scratch / rel / name, GENERATED / name)
        init = GENERATED / "__init__.py"
        if not init.exists():
            init.write_text(
                '"""Generated from clustering.proto at import time; not committed."""\n'
            )
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def ensure_generated() -> None:
    """Generate the modules when they are missing or older than the .proto."""
    if _fresh():
        return
    try:
        GENERATED.mkdir(exist_ok=True)
        lock = (GENERATED / ".lock").open("a")
    except OSError as exc:
        raise ImportError(f"cannot generate gRPC code into {GENERATED}: {exc}") from None
    with lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not _fresh():
            _generate()


def _load() -> tuple[Any, Any]:
    """The generated modules, typed Any: they exist only once this runs, so a type checker
    cannot see their classes (the servicer subclasses one)."""
    ensure_generated()
    from services.clustering.generated import clustering_pb2, clustering_pb2_grpc

    return clustering_pb2, clustering_pb2_grpc


pb2, pb2_grpc = _load()
SERVICE_NAME = pb2.DESCRIPTOR.services_by_name["RoleClustering"].full_name
