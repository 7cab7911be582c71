"""`hil-tune sim`: one closed-loop lap in-process (no CAN)."""

from __future__ import annotations

import argparse

from dbc.argtypes import int_at_least, positive_float
from hil_bridge.cliargs import (
    add_theta_arg,
    check_scenario,
    parse_theta,
    parse_weights_arg,
    print_json,
    theta_table_help,
    writable_path,
)
from tuner.objective import SIM_FAILURE_COST


def register(sub: argparse._SubParsersAction) -> None:
    from sim_ecu.scenarios import NOISE_DAYS, SCENARIO_NAMES

    p = sub.add_parser(
        "sim",
        help="simulate the closed-loop lap in-process: a scenario's J of θ",
        description="Simulate flying laps of the oval with the given θ and print the scenario's "
        "cost J and the RMS terms: one lap on each of --days noise days of the sensor model, J "
        "their mean, and failed if any day's lap fails (the cost stage 1 and the benchmarks "
        "use). --days 1 is the single lap the ECU emulator drives; traces and plots are that "
        "lap's.",
        epilog=theta_table_help() + "\n\nscenarios: " + ", ".join(SCENARIO_NAMES),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_theta_arg(p)
    p.add_argument("--scenario", default="nominal", help="plant to simulate (default: nominal)")
    p.add_argument("--failure-cost", type=positive_float, default=SIM_FAILURE_COST,
                   help=f"J of a failed lap (default {SIM_FAILURE_COST:g})")
    p.add_argument("--weights", help="cost weights w1,w2,w3 (default 1,3,0.03)")
    p.add_argument("--days", type=int_at_least(1, 64), default=NOISE_DAYS,
                   help=f"noise days J is taken over (default {NOISE_DAYS})")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--traces", metavar="F.npz", help="save traces t,s,x,y,v,e_y,e_psi,delta")
    p.add_argument("--plot", metavar="F.png", help="plot the path and error traces")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from sim_ecu.lap import simulate_scenario
    from sim_ecu.scenarios import get_scenario
    from tuner.objective import DEFAULT_WEIGHTS

    theta = parse_theta(args.theta)
    sc = get_scenario(check_scenario(args.scenario))
    weights = parse_weights_arg(args.weights) or DEFAULT_WEIGHTS
    traces_path = writable_path(args.traces, "--traces") if args.traces else None
    plot_path = writable_path(args.plot, "--plot") if args.plot else None
    res = simulate_scenario(
        theta[None, :], sc.name, failure_cost=args.failure_cost,
        weights=weights, traces=bool(traces_path or plot_path), days=args.days,
    )
    row = {"scenario": sc.name, "theta": theta.tolist(), "days": args.days, **res.row(0)}
    if traces_path:
        with traces_path.open("wb") as f:  # np.savez(path) would append ".npz" to any name
            np.savez(f, **res.traces[0])
    if plot_path:
        from hil_bridge.plots import plot_lap

        plot_lap(res.traces[0], plot_path, title=f"{sc.name}: J = {row['cost']:.4f}"
                 + ("" if row["completed"] else " (failed)"))
    if args.json:
        print_json(row)
    else:
        status = "completed" if row["completed"] else "FAILED"
        over = f" over {args.days} noise days" if args.days > 1 else ""
        print(f"{sc.name}: {status}{over}  J = {row['cost']:.5f}  lap time {row['lap_time']:.2f} s")
        print(f"  RMS e_y {row['e_y_rms']:.4f} m   RMS e_psi {row['e_psi_rms']:.5f} rad   "
              f"RMS ddelta {row['ddelta_rms']:.4f} rad/s²   max |e_y| {row['max_abs_e_y']:.3f} m")
    return 0
