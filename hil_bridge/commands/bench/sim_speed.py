"""`hil-tune bench sim-speed`: single-lap real-time factor and batch ms per lap."""

from __future__ import annotations

import argparse

from dbc.argtypes import int_at_least
from hil_bridge.commands.bench.output import add_output_args, out_path, write_result


def register(bsub: argparse._SubParsersAction) -> None:
    s = bsub.add_parser("sim-speed", help="single-lap real-time factor and batch ms per lap")
    s.add_argument("--batch", type=int_at_least(1), default=1024,
                   help="θ in the batch measurement (default 1024)")
    s.add_argument("--repeats", type=int_at_least(1), default=5,
                   help="batch repeats; single laps run 3× as often (default 5); medians")
    add_output_args(s, "sim_speed.json", run)


def run(args: argparse.Namespace) -> int:
    from sim_ecu.bench_speed import sim_speed

    out_path(args)
    result = sim_speed(batch=args.batch, repeats=args.repeats)
    if not args.json:
        print(f"single lap: {result['single_lap_ms_median']:.1f} ms, "
              f"real-time factor {result['single_real_time_factor']:.0f}x; "
              f"batch of {result['batch']}: {result['batch_ms_per_lap_median']:.2f} ms per lap")
    write_result(args, result)
    return 0
