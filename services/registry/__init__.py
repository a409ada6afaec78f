"""The versioned checkpoint registry: immutable numbered versions, movable aliases, two backends.

``open_registry("file://runs/registry")`` keeps the index in a JSON file beside the blobs (the
laptop default); ``open_registry("redis://host:6379/0", artifacts="/shared/ckpts")`` keeps it in
Redis for a cluster. Both are the same ``Registry`` class over a different ``Index``.
"""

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
