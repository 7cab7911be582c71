"""`hil-tune bench demo-goals`: issue 12's demo goals on many seeds, laps simulated in-process
(:mod:`hil_bridge.bench_demo_goals`)."""

from __future__ import annotations

import argparse
import sys

from dbc.argtypes import int_at_least
from hil_bridge.commands.bench.lf_sets import lf_dataset
from hil_bridge.commands.bench.output import add_output_args, optimum_cost, out_path, write_result
from hil_bridge.sim_objective import LF_SCENARIO


def seed_list(text: str) -> list[int]:
    """``0-9``, ``3`` or ``0,4,7`` → the seeds, in order, each once."""
    seeds: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        lo, sep, hi = part.partition("-")
        try:
            first, last = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"seeds must be numbers or ranges like 0-9, got {part!r}") from None
        if first < 0 or last < first:
            raise argparse.ArgumentTypeError(f"a seed range runs upwards from 0, got {part!r}")
        seeds += [s for s in range(first, last + 1) if s not in seeds]
    return seeds


def register(bsub: argparse._SubParsersAction) -> None:
    p = bsub.add_parser(
        "demo-goals", help="the demo's session on many seeds, laps simulated without the bus",
        description="Per seed: stage 1 on the nominal simulation (cached under "
        "bench/results/lf/), the demo's session, its two baselines and --laps proposals, each "
        "lap simulated on the test vehicle's plant on the ECU's day. Reports issue 12's demo "
        "goals (better than both baselines by the 3rd proposal, at most 2 failed, best J within "
        "5% of J*) and how the model's predictions compare with the laps.")
    p.add_argument("--seeds", type=seed_list, default=seed_list("0-9"),
                   help="seeds of stage 1 and of the session, e.g. 0-9 or 0,3,5 (default 0-9)")
    p.add_argument("--laps", type=int_at_least(1), default=15,
                   help="proposals per seed (default %(default)s, the demo's)")
    add_output_args(p, "demo_goals.json", run)


def run(args: argparse.Namespace) -> int:
    from hil_bridge.bench_demo_goals import run_demo_goals
    from hil_bridge.simulated_car import DEFAULT_SCENARIO

    out_path(args)
    j_star = optimum_cost(DEFAULT_SCENARIO)
    res = run_demo_goals(args.seeds, args.laps, j_star, lambda seed: lf_dataset(LF_SCENARIO, seed),
                         progress=lambda msg: print(msg, file=sys.stderr, flush=True))
    res["command"] = (f"hil-tune bench demo-goals --seeds {','.join(map(str, args.seeds))} "
                      f"--laps {args.laps}" + (f" --out {args.out}" if args.out else ""))
    if not args.json:
        g, n = res["goals"], res["of"]
        print(f"better than both baselines by the 3rd proposal: {g['better_than_both_by_3rd']}/{n}; "
              f"≤ 2 failed: {g['at_most_2_failed']}/{n}; best ≤ 1.05 J*: "
              f"{g['best_within_5pct_of_j_star']}/{n}; median z {res['z_mean_median']:+.2f}")
    write_result(args, res)
    return 0
