"""How the LF studies' cost maps relate to nominal's (why Fig. 6's regret stays near 0.03).

For 1024 scrambled-Sobol θ: the share that completes on each scenario, how often a study agrees
with nominal on completing, and the Spearman rank correlation of J (all θ, failures at the fixed
cost). Then, from each study's optimum (optima.json), a batched local search ON NOMINAL
(``sim_ecu.optima.local_search``: 6 rounds × 128 θ, radius 0.15 shrinking by 0.6) — how good the
basin is that the LF data point to.

    .venv/bin/python bench/transfer_landscape.py   # → bench/results/transfer_landscape.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sim_ecu.lap import simulate_scenario
from sim_ecu.optima import local_search, scenario_cost
from tuner.stage1 import sobol_design

STUDIES = ("study1", "study2", "study3", "D+1%", "D+5%", "D+10%")
OUT = ROOT / "bench" / "results" / "transfer_landscape.json"


def main() -> int:
    optima = json.loads((ROOT / "bench" / "results" / "optima.json").read_text())
    X = sobol_design(6, 1024, 7)
    nominal = simulate_scenario(X, "nominal")
    result: dict = {"n_theta": len(X), "nominal_completed_share": float(nominal.completed.mean()),
                    "j_star_nominal": optima["nominal"]["cost"], "studies": {}}
    rng = np.random.default_rng(0)
    f = scenario_cost("nominal")

    for s in STUDIES:
        r = simulate_scenario(X, s)
        x0 = np.asarray(optima[s]["theta"], dtype=float)
        f0 = float(f(x0[None, :])[0])
        _, fx = local_search(f, x0, f0, rng, radius=0.15, rounds=6, n=128)
        result["studies"][s] = {
            "completed_share": float(r.completed.mean()),
            "completion_agrees_with_nominal": float((r.completed == nominal.completed).mean()),
            "spearman_j": float(spearmanr(r.cost, nominal.cost).correlation),
            "nominal_j_at_study_optimum": f0,
            "nominal_j_after_local_search": fx,
            "regret_after_local_search": fx - optima["nominal"]["cost"],
            "local_search_laps": 6 * 128,
        }
        print(s, json.dumps(result["studies"][s]), flush=True)
    OUT.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
