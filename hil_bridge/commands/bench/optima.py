"""`hil-tune bench optima`: the dense-search global optimum J* of every scenario (Tab. 2), with
each perturbed scenario's fidelity gap against nominal."""

from __future__ import annotations

import argparse
import json
import sys

from dbc.argtypes import int_at_least
from hil_bridge.commands.bench.output import add_output_args, out_path, write_result
from hil_bridge.errors import UserError

#: Sobol points are 2^N: 2^24 laps already take hours, more would never end.
MAX_LOG2_N = 24


def register(bsub: argparse._SubParsersAction) -> None:
    o = bsub.add_parser("optima", help="dense-search global optimum J* per scenario")
    o.add_argument("--scenarios", default=None,
                   help="comma-separated scenario names (default: every scenario)")
    o.add_argument("--log2-n", type=int_at_least(1, MAX_LOG2_N), default=16,
                   help="Sobol points = 2^N (default 16)")
    o.add_argument("--missing-only", action="store_true",
                   help="keep the scenarios already in --out, compute only the others")
    add_output_args(o, "optima.json", run)


def run(args: argparse.Namespace) -> int:
    from hil_bridge.cliargs import check_scenario
    from sim_ecu.optima import COMMAND, dense_optimum
    from sim_ecu.scenarios import SCENARIO_NAMES

    if args.scenarios is None:
        names = list(SCENARIO_NAMES)
    else:
        names = [check_scenario(n.strip()) for n in args.scenarios.split(",") if n.strip()]
        if not names:
            raise UserError("--scenarios: give at least one scenario name")
    out = out_path(args)
    # merged into the existing file scenario by scenario, so a long run keeps what it finished
    try:
        result: dict = json.loads(out.read_text()) if out.exists() else {}
    except (OSError, ValueError) as exc:
        raise UserError(f"--out {out}: not a readable optima file ({exc})") from None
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
