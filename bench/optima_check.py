"""An independent global search against bench/results/optima.json (issue 11: "an independent
global search does not beat optima.json's J* by more than 0.1 %").

Independent of the search in ``sim_ecu.optima`` that wrote optima.json (only its J is shared):
scipy's own
``differential_evolution`` (strategy rand1bin, Latin-hypercube start, its own seeds, nothing
seeded from optima.json), then scipy's Nelder–Mead from the best point. The objective is the
same J as everywhere — ``simulate_scenario`` over the scenario's noise days, failures at the
fixed cost — so a J found here is directly comparable with J*.

    .venv/bin/python bench/optima_check.py [--scenarios nominal,study1] [--seed 1]

writes ``bench/results/optima_check.json``: per scenario the J found, its θ, J*, and the
relative margin (J − J*) / J* (negative = the check beat optima.json).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import differential_evolution, minimize

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sim_ecu.optima import scenario_cost

RESULTS = ROOT / "bench" / "results"


class Objective:
    """The scenario's J (``sim_ecu.optima.scenario_cost``, the J every search minimises),
    counting the θ it was asked for."""

    def __init__(self, name: str) -> None:
        self._cost, self.evaluations = scenario_cost(name), 0

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(theta)
        self.evaluations += len(x)
        return self._cost(x)


def check(name: str, seed: int, popsize: int, maxiter: int) -> dict:
    f = Objective(name)
    t0 = time.perf_counter()
    de = differential_evolution(
        lambda X: f(X.T), bounds=[(0.0, 1.0)] * 6, strategy="rand1bin", popsize=popsize,
        maxiter=maxiter, init="latinhypercube", seed=seed, polish=False, vectorized=True,
        updating="deferred", tol=0.0, mutation=(0.5, 1.0), recombination=0.7)
    nm = minimize(lambda x: float(f(x)[0]), de.x, method="Nelder-Mead",
                  options={"maxfev": 600, "xatol": 1e-4, "fatol": 1e-7})
    x = np.round(np.clip(nm.x, 0.0, 1.0) if nm.fun < de.fun else de.x, 6)
    j = float(f(x)[0])  # at the θ as the file keeps it, so that it re-simulates exactly
    return {"theta": [float(v) for v in x], "cost": j, "de_cost": float(de.fun),
            "evaluations": f.evaluations, "seconds": round(time.perf_counter() - t0, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="nominal,study1,study2,study3,D+1%,D+5%,D+10%,test-vehicle")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--popsize", type=int, default=40, help="× 6 θ per generation")
    ap.add_argument("--maxiter", type=int, default=60)
    ap.add_argument("--out", default=str(RESULTS / "optima_check.json"))
    args = ap.parse_args()
    optima = json.loads((RESULTS / "optima.json").read_text())
    out_path = Path(args.out)
    result = json.loads(out_path.read_text()) if out_path.exists() else {}
    for name in args.scenarios.split(","):
        r = check(name, args.seed, args.popsize, args.maxiter)
        j_star = float(optima[name]["cost"])
        r.update(j_star=j_star, margin=(r["cost"] - j_star) / j_star, seed=args.seed,
                 popsize=args.popsize, maxiter=args.maxiter)
        result[name] = r
        print(f"{name}: check J {r['cost']:.5f} vs J* {j_star:.5f} ({100 * r['margin']:+.2f} %), "
              f"{r['evaluations']} θ in {r['seconds']} s", flush=True)
        out_path.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
