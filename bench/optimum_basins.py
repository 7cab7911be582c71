"""How narrow the basins are that issue 12's goals ask for, and whether the LF sets reach them.

Regret ≤ 1e-2 on nominal is J ≤ 1.05 × nominal's J*; the demo's goal is J ≤ 1.05 × the test
vehicle's J*. For boxes of half-width r (L∞, clipped to [0, 1]^6) around each J*'s θ: the share
of uniform θ that complete, and that meet 1.05 × J*. Nominal is scored as the regret benchmark
scores it (J over 4 noise days), the test vehicle as the demo's laps are driven (day 0). Then,
for every committed LF set: how near its points come to nominal's θ* and to its own scenario's.

    .venv/bin/python bench/optimum_basins.py   # → bench/results/optimum_basins.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sim_ecu.lap import simulate_scenario
from tuner.lf_dataset import LFDataset

RADII = (0.02, 0.05, 0.1, 0.2)
N_THETA = 512
TARGET = 1.05  # × J*: regret 1e-2 on nominal is 1.05 × 0.199; the demo's goal is 1.05 × J*
OUT = ROOT / "bench" / "results" / "optimum_basins.json"
# (scenario, noise days): nominal as the regret benchmark scores it, the car as the demo drives it
CASES = (("nominal", 4), ("test-vehicle", 1))


def basin(theta_star: np.ndarray, j_star: float, scenario: str, days: int,
          rng: np.random.Generator) -> dict:
    rows = {}
    for r in RADII:
        X = np.clip(theta_star + rng.uniform(-r, r, (N_THETA, theta_star.size)), 0.0, 1.0)
        res = simulate_scenario(X, scenario, days=days)
        rows[str(r)] = {"completed_share": float(res.completed.mean()),
                        "within_target_share": float((res.cost <= TARGET * j_star).mean()),
                        "best_over_j_star": float(res.cost.min() / j_star)}
    return rows


def lf_set_reach(path: Path, optima: dict) -> dict:
    """How near an LF set's points come to its own scenario's θ* and to nominal's (L∞)."""
    lf = LFDataset.load(path)
    X = np.asarray(lf.theta)
    own_star = np.asarray(optima[lf.scenario]["theta"])
    best = int(np.argmin(lf.cost))
    return {
        "scenario": lf.scenario, "runs": len(X),
        "best_over_own_j_star": float(lf.cost[best] / optima[lf.scenario]["cost"]),
        "nearest_to_own_theta_star": float(np.abs(X - own_star).max(1).min()),
        "nearest_to_nominal_theta_star": float(
            np.abs(X - np.asarray(optima["nominal"]["theta"])).max(1).min()),
        "best_to_own_theta_star": float(np.abs(X[best] - own_star).max()),
    }


def main() -> int:
    optima = json.loads((ROOT / "bench" / "results" / "optima.json").read_text())
    rng = np.random.default_rng(0)
    result: dict = {"n_theta_per_box": N_THETA, "target_over_j_star": TARGET, "basins": {},
                    "lf_sets": {}}
    for scenario, days in CASES:
        opt = optima[scenario]
        result["basins"][scenario] = {
            "noise_days": days, "j_star": opt["cost"],
            "sobol_best_over_j_star": opt["sobol_best_cost"] / opt["cost"],
            "n_sobol": opt["n_sobol"],
            "by_half_width": basin(np.asarray(opt["theta"]), opt["cost"], scenario, days, rng)}
        print(scenario, json.dumps(result["basins"][scenario]), flush=True)
    for path in sorted((ROOT / "bench" / "results" / "lf").glob("*.json")):
        result["lf_sets"][path.name] = lf_set_reach(path, optima)
        print(path.name, json.dumps(result["lf_sets"][path.name]), flush=True)
    OUT.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
