"""Subcommands of the ``rode`` CLI: one module each, each with ``register(subparsers)``.

``services/cli.py`` lists them; importing one (``services.commands.train``) loads no other.
"""
