"""How the limit usage g = log(max|e_y| / 3 m) of one simulated scenario predicts another's.

What a failure-aware model can learn from the simulation about where the car fails (issue 13).
For each (simulation, "car") pair of scenarios — every perturbed study against nominal, as in
the regret benchmark, and nominal against the emulated test vehicle, as in the demo — it drives
the same scrambled-Sobol θ on both and reports:

- over θ that complete on both: the offset of g (car minus simulation), its spread about the
  offset, and the lengthscales of a GP fitted to it (normalised θ);
- over θ that complete in the simulation, by the simulation's g: how often the car fails;
- over the same θ, how well each metric of the simulated lap tells the θ that fail on the car
  (ROC AUC: 0.5 is blind, 1 separates them).

    .venv/bin/python bench/sim_to_car.py [--n 1024] [--out bench/results/sim_to_car.json]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

PAIRS = (("study1", "nominal"), ("study2", "nominal"), ("study3", "nominal"),
         ("D+5%", "nominal"), ("D+10%", "nominal"), ("nominal", "test-vehicle"))
G_BINS = (-5.0, -2.5, -2.0, -1.5, -1.0, -0.5, 0.0)
METRICS = ("max_abs_e_y", "e_y_rms", "e_psi_rms", "ddelta_rms", "cost")


def auc(score: np.ndarray, positive: np.ndarray) -> float:
    """P(score of a positive > score of a negative), ties counted half (Mann-Whitney)."""
    from scipy.stats import rankdata

    r = rankdata(score)
    n1 = int(positive.sum())
    n0 = len(positive) - n1
    return float((r[positive].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=1024, help="θ per scenario (Sobol, seed 7)")
    ap.add_argument("--out", type=Path, default=Path("bench/results/sim_to_car.json"))
    args = ap.parse_args()

    import torch
    from botorch.fit import fit_gpytorch_mll
    from botorch.models import SingleTaskGP
    from gpytorch.mlls import ExactMarginalLogLikelihood
    from scipy.stats import qmc

    from sim_ecu.lap import simulate_scenario
    from tuner.feasibility import feasibility_target

    theta = qmc.Sobol(6, scramble=True, seed=7).random(args.n)
    laps: dict = {}

    def g(name: str) -> tuple[np.ndarray, np.ndarray]:
        if name not in laps:
            laps[name] = simulate_scenario(theta, name)
        r = laps[name]
        return feasibility_target(r.max_abs_e_y, r.completed), np.asarray(r.completed)

    out = {"n": args.n, "pairs": {}}
    for sim, car in PAIRS:
        (g_s, c_s), (g_c, c_c) = g(sim), g(car)
        both = c_s & c_c
        d = g_c[both] - g_s[both]
        X = torch.tensor(theta[both][:300])
        Y = torch.tensor(d[:300, None])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gp = SingleTaskGP(X, Y)
            fit_gpytorch_mll(ExactMarginalLogLikelihood(gp.likelihood, gp))
        bins = []
        for lo, hi in itertools.pairwise(G_BINS):
            m = c_s & (g_s >= lo) & (g_s < hi)
            bins.append({"g": [lo, hi], "n": int(m.sum()),
                         "car_fails": None if not m.any() else float(np.mean(~c_c[m]))})
        row = {"complete_both": float(both.mean()),
               "offset": float(d.mean()), "spread_sd": float(d.std()),
               "lengthscales": [round(float(v), 3) for v in gp.covar_module.lengthscale.detach().reshape(-1)],
               "car_fails_where_sim_completes": float(np.mean(~c_c[c_s])),
               "by_sim_g": bins,
               "auc_car_fails_by_sim_metric": {
                   k: auc(np.asarray(getattr(laps[sim], k))[c_s], ~c_c[c_s]) for k in METRICS}}
        out["pairs"][f"{sim} -> {car}"] = row
        print(f"{sim:>8s} -> {car:12s} offset {row['offset']:+.2f} spread {row['spread_sd']:.2f} "
              f"fails where sim completes {row['car_fails_where_sim_completes']:.2f}, AUC "
              + " ".join(f"{k} {v:.2f}" for k, v in row["auc_car_fails_by_sim_metric"].items()),
              flush=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
