"""`hil-tune` — the command line. Each subcommand lives in its own module under
``hil_bridge/commands/`` and exposes ``register(subparsers)``; modules are discovered, so adding a
command never touches this file. Command modules keep heavy imports (torch, textual) inside their
run functions so that ``hil-tune --help`` and the CAN commands stay fast.
"""

from __future__ import annotations

import os

# OpenBLAS's worker threads spin on a shared host: each tiny scipy L-BFGS-B step of a GP fit took
# ~4-9 ms instead of ~0.1 ms (AR1's fit 1.8 s -> 0.9 s under load, measured). Limiting the pool at
# run time (threadpoolctl) does not stop it; only the variable read when OpenBLAS loads does.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import importlib
import pkgutil
import sys
from typing import NoReturn

from dbc.errors import HilTunerError
from hil_bridge.lazy_mdf import defer_asammdf

defer_asammdf()  # before anything imports can: asammdf costs ~1 s per process, only MF4 needs it

from hil_bridge import commands


class _ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors, the same form as the commands' own ``UserError``s
    (``hil-tune lap: error: …``, exit status 2); the subcommand parsers inherit it."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _ArgumentParser(
        prog="hil-tune",
        description="Two-stage multi-fidelity Bayesian tuning of a lateral vehicle controller over CAN.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # a usage error (already printed) or --help
        return int(exc.code or 0)
    try:
        return int(args.func(args) or 0)
    except HilTunerError as exc:  # bad input, unreachable bus, refused write, damaged file
        print(f"hil-tune {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `hil-tune … | head`
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
