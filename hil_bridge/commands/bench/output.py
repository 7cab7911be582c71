"""What every benchmark command shares: the results folder, ``--out`` / ``--json``, writing the
result — with the output path checked before the benchmark runs, not after — and the optima
(J*) the regret and demo benchmarks measure against."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from hil_bridge.cliargs import print_json, writable_path
from hil_bridge.errors import UserError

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


def optimum_cost(scenario: str) -> float:
    """J* of ``scenario`` from bench/results/optima.json, or a UserError saying how to make it."""
    path = RESULTS / "optima.json"
    if not path.is_file():
        raise UserError(f"no {path} under {Path.cwd()}: run the benchmarks from the repository "
                        "root, or `hil-tune bench optima` first")
    try:
        return float(json.loads(path.read_text())[scenario]["cost"])
    except (OSError, KeyError, ValueError):
        raise UserError(f"{path} has no {scenario} optimum: run `hil-tune bench optima` "
                        "first") from None
