"""Subcommands of ``hil-tune``; one module each, each with ``register(subparsers)``."""
