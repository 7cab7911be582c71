"""`hil-tune bench durability`: SIGKILL the demo at ≥ 50 moments (random ones, and some aimed at
stage 1 and at the short write / ARM / commit phases), resume each time, and check that no
completed lap is lost or counted twice and that the session ends with N outcomes."""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from dbc.argtypes import int_at_least
from hil_bridge.commands.bench.output import add_output_args, out_path, write_result


def register(bsub: argparse._SubParsersAction) -> None:
    d = bsub.add_parser("durability", help="kill the demo at random moments and resume it",
                        description=__doc__)
    d.add_argument("--kills", type=int_at_least(1), default=50, help="kills (default 50)")
    d.add_argument("--laps", type=int_at_least(1), default=6,
                   help="the demo's --laps (default 6)")
    d.add_argument("--seed", type=int_at_least(0), default=0,
                   help="seeds the kill times and the demo")
    add_output_args(d, "durability.json", run)


def run(args: argparse.Namespace) -> int:
    from hil_bridge.bench_durability import run_durability
    from hil_bridge.errors import UserError

    out_path(args)
    with tempfile.TemporaryDirectory(prefix="hil-durability-") as work:
        try:
            res = run_durability(kills=args.kills, laps=args.laps, seed=args.seed,
                                 workdir=Path(work), progress=lambda m: print(
                                     "[durability] " + m, file=sys.stderr, flush=True))
        except RuntimeError as exc:
            raise UserError(str(exc)) from None
    if not args.json:
        print(f"{res['kills']} kills {res['kills_by_phase']}: {res['completed_lost']} completed "
              f"laps lost, {res['duplicated']} duplicated, final outcomes ok: "
              f"{res['final_outcomes_ok']}")
    write_result(args, res)
    return 0 if res["completed_lost"] == 0 and res["duplicated"] == 0 and res["final_outcomes_ok"] else 1
