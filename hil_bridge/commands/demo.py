"""`hil-tune demo`: the whole two-stage workflow headless, against the simulated car over CAN."""

from __future__ import annotations

import argparse
from pathlib import Path

from dbc.argtypes import int_at_least, non_negative_float, probability
from hil_bridge.cliargs import output_dir, print_json
from tuner.feasibility import DEFAULT_P_MIN


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="stage 1 + stage 2 against the simulated car over CAN, with a report",
        description="Stage 1 on the nominal simulation, then AR1GP-BO on the simulated test "
        "vehicle over an in-process virtual CAN bus (time accelerated), with the two baselines "
        "(manual θ, best θ from simulation). Writes summary.json, the session, MCAP logs and the "
        "paper-style figures and table to --out.",
    )
    p.add_argument("--out", default="demo-out", help="output directory (default: demo-out)")
    p.add_argument("--session", help="session file (default: OUT/session.db); an existing one resumes")
    p.add_argument("--laps", type=int_at_least(1), default=15, help="stage-2 proposals to drive (default 15)")
    p.add_argument("--time-scale", type=non_negative_float, default=10.0,
                   help="ECU pacing: 1 = real time, 10 = ten times faster (default 10)")
    p.add_argument("--seed", type=int_at_least(0), default=0)
    p.add_argument("--ipv", type=int_at_least(0), default=40, help="stage-1 IPV runs (default 40)")
    p.add_argument("--ei", type=int_at_least(0), default=40, help="stage-1 EI runs (default 40)")
    p.add_argument("--log-format", choices=("mcap", "mf4"), default="mcap",
                   help="per-lap logs in OUT/logs: MCAP (default) or ASAM MDF 4 (.mf4)")
    p.add_argument("--failure-handling", choices=("aware", "fixed"), default="aware",
                   help="aware (default): proposals weigh LogEI by P(lap completes) and need "
                   "P >= --p-min; fixed: the paper's fixed failure cost only (a new session "
                   "only; a resumed one keeps its own)")
    p.add_argument("--p-min", type=probability, default=DEFAULT_P_MIN,
                   help=f"least P(complete) of a failure-aware proposal (default {DEFAULT_P_MIN})")
    p.add_argument("--json", action="store_true", help="print summary.json")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil_bridge.demo import DemoSettings, run_demo, say, tab3
    out = output_dir(args.out, "--out")
    s = DemoSettings(out=out, session=Path(args.session) if args.session else out / "session.db",
                     laps=args.laps, time_scale=args.time_scale, seed=args.seed,
                     n_ipv=args.ipv, n_ei=args.ei, log_format=args.log_format,
                     failure_handling=args.failure_handling, p_min=args.p_min)
    summary = run_demo(s)
    if args.json:
        print_json(summary)
    else:
        print(tab3(summary))
        b = summary.get("best")
        if b:
            print(f"\nbest: J = {b['cost']:.4f} at lap {b['lap']} of {summary['laps']}, "
                  f"{summary['failures']} failed laps, {summary['wall_time_s']:.0f} s")
        if summary["lost_laps"]:
            print(f"{len(summary['lost_laps'])} laps lost and driven again: " + "; ".join(
                f"#{x['trial']} {x['why']}" for x in summary["lost_laps"]))
        print(f"report in {out}/ (summary.json, fig8_sim_vs_true.png, fig9_cost_per_query.png, "
              f"tab3.md, logs/)")
    say("open the console on this session: .venv/bin/hil-tune console --session " + str(s.session))
    return 0
