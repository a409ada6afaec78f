"""The versioned checkpoint registry: immutable numbered versions, movable aliases, two backends.

``open_registry("file://runs/registry")`` keeps the index in a JSON file beside the blobs (the
laptop default); ``open_registry("redis://host:6379/0", artifacts="/shared/ckpts")`` keeps it in
Redis for a cluster. Both are the same ``Registry`` class over a different ``Index``.

The names below load ``core`` (and with it torch) on first use, so that ``rode registry --help``
and the rest of the CLI's help start in well under a second.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from services.registry.core import (
        RefError,
        Registry,
        RegistryError,
        load_checkpoint,
        open_registry,
        parse_ref,
        validate_name,
    )

__all__ = [
    "RefError",
    "Registry",
    "RegistryError",
    "load_checkpoint",
    "open_registry",
    "parse_ref",
    "validate_name",
]


def __getattr__(name: str) -> Any:
    if name in __all__:
        return getattr(import_module("services.registry.core"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
