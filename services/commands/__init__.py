"""Subcommands of the ``rode`` CLI: one module each, each with ``register(subparsers)``."""

from services.commands import bench, eval, maps, plot, registry, serve_clustering, train

COMMANDS = [train, eval, maps, bench, registry, serve_clustering, plot]
