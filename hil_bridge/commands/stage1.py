"""`hil-tune stage1`: build the low-fidelity data set by BO on the simulation (IPV, then EI)."""

from __future__ import annotations

import argparse

from dbc.argtypes import int_at_least, positive_float
from hil_bridge.cliargs import check_scenario, parse_weights_arg, print_json, writable_path
from tuner.objective import SIM_FAILURE_COST


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "stage1",
        help="stage 1: BO on the simulation → LF data set file",
        description="Stage 1 of the paper: an initial Sobol design, then IPV runs (learn the cost "
        "globally), then EI runs (find the good regions), all on the closed-loop simulation.",
    )
    p.add_argument("--scenario", default="nominal", help="simulated plant (default: nominal)")
    p.add_argument("--out", required=True, metavar="LF.json", help="LF data set file to write")
    p.add_argument("--init", type=int_at_least(2), default=8, help="initial Sobol points (default 8)")
    p.add_argument("--ipv", type=int_at_least(0), default=40, help="IPV runs (default 40)")
    p.add_argument("--ei", type=int_at_least(0), default=40, help="EI runs (default 40)")
    p.add_argument("--seed", type=int_at_least(0), default=0)
    p.add_argument("--failure-cost", type=positive_float, default=SIM_FAILURE_COST,
                   help=f"J of a failed run (default {SIM_FAILURE_COST:g})")
    p.add_argument("--weights", help="cost weights w1,w2,w3 (default 1,3,0.03); a session takes "
                   "the set only if its weights are the same")
    p.add_argument("--json", action="store_true", help="print a summary as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil_bridge.progress import ProgressLine
    from hil_bridge.sim_objective import sim_objective
    from tuner.objective import DEFAULT_WEIGHTS
    from tuner.stage1 import run_stage1

    scenario = check_scenario(args.scenario)
    out = writable_path(args.out, "--out")
    bar = ProgressLine(args.init + args.ipv + args.ei, f"stage1 {scenario}")
    best = [float("inf")]

    def progress(i: int, n: int, rec: dict) -> None:
        best[0] = min(best[0], float(rec.get("cost", float("inf"))))
        bar.update(i, f"best J {best[0]:.4f}")

    weights = parse_weights_arg(args.weights) or DEFAULT_WEIGHTS
    lf = run_stage1(sim_objective(scenario, args.failure_cost, weights), n_init=args.init,
                    n_ipv=args.ipv, n_ei=args.ei, seed=args.seed, scenario=scenario,
                    weights=weights, progress=progress)
    lf.save(out)
    theta, cost = lf.best()
    summary = {"out": str(out), "scenario": scenario, "n": len(lf), "seed": args.seed,
               "best_cost": float(cost), "best_theta": [float(v) for v in theta],
               "completed_share": float(lf.completed.mean())}
    if args.json:
        print_json(summary)
    else:
        print(f"wrote {out}: {len(lf)} runs on {scenario}, best J = {cost:.5f} at θ = "
              + ",".join(f"{v:.3f}" for v in theta))
    return 0
