"""What every benchmark command shares: the results folder, ``--out`` / ``--json``, and
writing the result — with the output path checked before the benchmark runs, not after."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from hil_bridge.cliargs import print_json, writable_path

RESULTS = Path("bench/results")


def add_output_args(p: argparse.ArgumentParser, default_out: str,
                    func: Callable[[argparse.Namespace], int]) -> None:
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--out", default=None,
                   help=f"where to write the result (default bench/results/{default_out})")
    p.set_defaults(func=func, default_out=default_out)


def out_path(args: argparse.Namespace) -> Path:
    """``--out`` (or the benchmark's default), checked to be writable before any work."""
    return writable_path(args.out or str(RESULTS / args.default_out), "--out")


def write_result(args: argparse.Namespace, result: dict) -> None:
    out = out_path(args)
    out.write_text(json.dumps(result, indent=2) + "\n")
    if args.json:
        print_json(result)
    else:
        print(f"wrote {out}", file=sys.stderr)
