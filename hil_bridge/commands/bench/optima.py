"""`hil-tune bench optima`: the dense-search global optimum J* of every scenario (Tab. 2), with
each perturbed scenario's fidelity gap against nominal."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dbc.argtypes import int_at_least
from hil_bridge.commands.bench.output import add_output_args, out_path, write_result
from hil_bridge.errors import UserError

#: Sobol points are 2^N: 2^24 laps already take hours, more would never end.
MAX_LOG2_N = 24


def register(bsub: argparse._SubParsersAction) -> None:
    o = bsub.add_parser("optima", help="dense-search global optimum J* per scenario")
    o.add_argument("--scenarios", default=None,
                   help="comma-separated scenario names (default: every scenario)")
    o.add_argument("--log2-n", type=int_at_least(1, MAX_LOG2_N), default=14,
                   help="Sobol θ = 2^N, each over the noise days (default 14)")
    o.add_argument("--missing-only", action="store_true",
                   help="keep the scenarios already in --out, compute only the others")
    o.add_argument("--refine", action="store_true",
                   help="no new search: refine each scenario already in --out from its own θ*, "
                        "every other scenario's θ* and the θ of --starts (never worse)")
    o.add_argument("--starts", default=None, metavar="F1,F2",
                   help="with --refine: optima files whose θ* (same scenario) are extra starts")
    add_output_args(o, "optima.json", run)


def run(args: argparse.Namespace) -> int:
    from hil_bridge.cliargs import check_scenario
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
    (refine if args.refine else search)(args, names, result, out)
    add_fidelity_gap(result)
    add_sim_to_car_gap(result)
    if not args.json:
        print(optima_table(result))
    write_result(args, result)
    return 0


def _progress(message: str) -> None:
    print("  " + message, file=sys.stderr, flush=True)


def search(args: argparse.Namespace, names: list[str], result: dict, out: Path) -> None:
    """A new dense search for each scenario (written to ``out`` as each one finishes)."""
    from sim_ecu.optima import COMMAND, dense_optimum
    from sim_ecu.scenarios import NOISE_DAYS

    for n in names:
        if args.missing_only and n in result:
            continue
        print(f"[optima] {n}: {2 ** args.log2_n} Sobol θ × {NOISE_DAYS} noise days + refinement …",
              file=sys.stderr, flush=True)
        result[n] = dense_optimum(n, log2_n=args.log2_n, progress=_progress)
        result[n]["command"] = f"{COMMAND} --scenarios {n} --log2-n {args.log2_n}"
        out.write_text(json.dumps(result, indent=2) + "\n")


def refine(args: argparse.Namespace, names: list[str], result: dict, out: Path) -> None:
    """``--refine``: more starts for the scenarios already in ``result`` (written as it goes)."""
    import numpy as np

    from sim_ecu.optima import COMMAND, refine_optimum

    extra: list[dict] = []
    for path in (args.starts.split(",") if args.starts else []):
        try:
            extra.append(json.loads(Path(path).read_text()))
        except (OSError, ValueError) as exc:
            raise UserError(f"--starts {path}: not a readable optima file ({exc})") from None
    missing = [n for n in names if n not in result]
    if missing:
        raise UserError(f"--refine: {', '.join(missing)} not in --out {out}; search them first")
    for n in names:
        starts = [r["theta"] for k, r in result.items() if k != n and not k.startswith("_")]
        starts += [e[n]["theta"] for e in extra if n in e]
        print(f"[optima] {n}: refining from {len(starts)} more starts …", file=sys.stderr, flush=True)
        result[n] = refine_optimum(n, result[n], [np.array(t) for t in starts], progress=_progress)
        result[n]["command"] += " && " + " ".join(
            [COMMAND, "--refine", "--scenarios", n] + (["--starts", args.starts] if args.starts else []))
        out.write_text(json.dumps(result, indent=2) + "\n")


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


def add_sim_to_car_gap(result: dict) -> None:
    """The paper's Tab. 3 on the emulated car: its cost and RMS terms (over the noise days, and on
    day 0, the lap the ECU emulator drives) at the manual θ (the ECU's safe set), at the best θ
    from the nominal simulation and at its own optimum θ*."""
    from dbc.theta import SAFE_THETA_NORMALISED
    from sim_ecu.lap import simulate_scenario
    from sim_ecu.scenarios import TEST_VEHICLE

    if "nominal" not in result or TEST_VEHICLE not in result:
        return
    rows = {"manual": list(SAFE_THETA_NORMALISED), "simulation_best": result["nominal"]["theta"],
            "car_best": result[TEST_VEHICLE]["theta"]}
    tab = {}
    for label, theta in rows.items():
        r = simulate_scenario([theta], TEST_VEHICLE).row(0)
        day0 = simulate_scenario([theta], TEST_VEHICLE, days=1).row(0)
        tab[label] = {"theta": theta, **{k: r[k] for k in ("cost", "completed", "e_y_rms",
                                                          "e_psi_rms", "ddelta_rms")},
                      "day0_cost": day0["cost"], "day0_completed": day0["completed"]}
    result[TEST_VEHICLE]["sim_to_car"] = tab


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
    for name, r in result.items():
        if "sim_to_car" in r:
            head = (f"on {name} (Tab. 3){'':4s}{'J':>8s}{'RMS e_y':>9s}{'RMS e_ψ':>9s}"
                    f"{'RMS δ̈':>8s}{'J day 0':>9s}")
            rows += ["", head]
            for label, t in r["sim_to_car"].items():
                j = f"{t['cost']:8.4f}" if t["completed"] else f"{'failed':>8s}"
                rows.append(f"{label:22s}{j}{t['e_y_rms']:9.4f}{t['e_psi_rms']:9.5f}"
                            f"{t['ddelta_rms']:8.3f}{t['day0_cost']:9.4f}")
    return "\n".join(rows)
