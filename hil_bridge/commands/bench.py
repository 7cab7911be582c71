"""`hil-tune bench …`: the benchmarks whose JSON results are committed under bench/results/."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hil_bridge.cliargs import print_json
from hil_bridge.errors import UserError
from sim_ecu.argtypes import int_at_least

RESULTS = Path("bench/results")

PAPER_SCENARIOS = ("nominal", "study1", "study2", "study3", "D+1%", "D+5%", "D+10%")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark and write its JSON result",
                       description="Benchmarks (results go to bench/results/ by default).")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)

    s = bsub.add_parser("sim-speed", help="single-lap real-time factor and batch ms per lap")
    s.add_argument("--batch", type=int_at_least(1), default=1024,
                   help="θ in the batch measurement (default 1024)")
    s.add_argument("--repeats", type=int_at_least(1), default=5,
                   help="batch repeats; single laps run 3× as often (default 5); medians")
    _common(s, "sim_speed.json", run_sim_speed)

    o = bsub.add_parser("optima", help="dense-search global optimum J* per scenario")
    o.add_argument("--scenarios", default=",".join(PAPER_SCENARIOS + ("test-vehicle",)))
    o.add_argument("--log2-n", type=int_at_least(1), default=16, help="Sobol points = 2^N (default 16)")
    o.add_argument("--missing-only", action="store_true",
                   help="keep the scenarios already in --out, compute only the others")
    _common(o, "optima.json", run_optima)

    from hil_bridge.commands import _bench_more

    _bench_more.register(bsub, _common)


def _common(p: argparse.ArgumentParser, default_out: str, func) -> None:
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--out", default=str(RESULTS / default_out),
                   help=f"where to write the result (default bench/results/{default_out})")
    p.set_defaults(func=func)


def write_result(args: argparse.Namespace, result: dict) -> None:
    out = Path(args.out)
    if not out.parent.exists():
        raise UserError(f"--out: directory {str(out.parent)!r} does not exist")
    out.write_text(json.dumps(result, indent=2) + "\n")
    if args.json:
        print_json(result)
    else:
        print(f"wrote {out}", file=sys.stderr)


def run_sim_speed(args: argparse.Namespace) -> int:
    from sim_ecu.bench_speed import sim_speed

    result = sim_speed(batch=args.batch, repeats=args.repeats)
    if not args.json:
        print(f"single lap: {result['single_lap_ms_median']:.1f} ms, "
              f"real-time factor {result['single_real_time_factor']:.0f}x; "
              f"batch of {result['batch']}: {result['batch_ms_per_lap_median']:.2f} ms per lap")
    write_result(args, result)
    return 0


def run_optima(args: argparse.Namespace) -> int:
    from sim_ecu.optima import COMMAND, dense_optimum
    from sim_ecu.scenarios import get_scenario

    names = [n.strip() for n in args.scenarios.split(",") if n.strip()]
    for n in names:
        try:
            get_scenario(n)
        except ValueError as exc:
            raise UserError(str(exc)) from None
    out = Path(args.out)
    # merged into the existing file scenario by scenario, so a long run keeps what it finished
    result: dict = json.loads(out.read_text()) if out.exists() else {}
    for n in names:
        if args.missing_only and n in result:
            continue
        print(f"[optima] {n}: {2 ** args.log2_n} Sobol laps + refinement …", file=sys.stderr, flush=True)
        result[n] = dense_optimum(n, log2_n=args.log2_n,
                                  progress=lambda m: print("  " + m, file=sys.stderr, flush=True))
        result[n]["command"] = f"{COMMAND} --scenarios {n} --log2-n {args.log2_n}"
        out.write_text(json.dumps(result, indent=2) + "\n")
    add_fidelity_gap(result)
    if not args.json:
        print(optima_table(result))
    write_result(args, result)
    return 0


def add_fidelity_gap(result: dict) -> None:
    """For each perturbed scenario: the NOMINAL cost at its optimum θ* (≥ nominal J* when the
    optima differ) and the largest shift of θ* against the nominal θ* (the paper's Tab. 2)."""
    import numpy as np

    from sim_ecu.optima import cost_at

    if "nominal" not in result:
        return
    th0 = np.array(result["nominal"]["theta"])
    for name, r in result.items():
        if name == "nominal" or name.startswith("_"):
            continue
        j_nom = cost_at("nominal", r["theta"])
        r["fidelity_gap"] = {
            "nominal_cost_at_this_optimum": j_nom,
            "excess_over_nominal_j_star": j_nom - result["nominal"]["cost"],
            "max_abs_theta_shift": float(np.max(np.abs(np.array(r["theta"]) - th0))),
        }


def optima_table(result: dict) -> str:
    """The optima as a table like the paper's Tab. 2."""
    head = (f"{'':14s}" + "".join(f"{'θ' + str(i + 1):>7s}" for i in range(6)) + f"{'J*':>9s}"
            + f"{'J_nom(θ*)':>11s}{'max Δθ':>8s}")
    rows = [head, "-" * len(head)]
    for name, r in result.items():
        if name.startswith("_"):
            continue
        gap = r.get("fidelity_gap")
        tail = f"{gap['nominal_cost_at_this_optimum']:11.4f}{gap['max_abs_theta_shift']:8.2f}" if gap else ""
        rows.append(f"{name:14s}" + "".join(f"{v:7.2f}" for v in r["theta"]) + f"{r['cost']:9.4f}" + tail)
    return "\n".join(rows)
