"""How the limit usage g = log(max(max|e_y| / 3 m, max|e_ψ| / 0.12 rad)) of one simulated
scenario predicts another's (g as failure-aware proposals model it, :mod:`tuner.feasibility`).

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
    """ROC AUC: P(a positive scores above a negative), ties half (the Mann–Whitney U)."""
    from scipy.stats import mannwhitneyu

    u = mannwhitneyu(score[positive], score[~positive]).statistic
    return float(u / (positive.sum() * (~positive).sum()))


def discrepancy_lengthscales(theta: np.ndarray, d: np.ndarray) -> list[float]:
    """ARD lengthscales of a GP fitted to the car-minus-simulation g (at most 300 points)."""
    import torch
    from botorch.fit import fit_gpytorch_mll
    from botorch.models import SingleTaskGP
    from gpytorch.mlls import ExactMarginalLogLikelihood

    gp = SingleTaskGP(torch.tensor(theta[:300]), torch.tensor(d[:300, None]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit_gpytorch_mll(ExactMarginalLogLikelihood(gp.likelihood, gp))
    return [round(float(v), 3) for v in gp.covar_module.lengthscale.detach().reshape(-1)]


def main() -> int:
    from dbc.argtypes import int_at_least
    from hil_bridge.cliargs import writable_path
    from hil_bridge.errors import UserError

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int_at_least(16), default=1024,
                    help="θ per scenario (Sobol, seed 7)")
    ap.add_argument("--out", default="bench/results/sim_to_car.json")
    args = ap.parse_args()
    try:
        out_path = writable_path(args.out, "--out")  # before the work, not after
    except UserError as exc:
        ap.error(str(exc))

    from scipy.stats import qmc

    from sim_ecu.lap import simulate_scenario
    from tuner.feasibility import feasibility_target

    theta = qmc.Sobol(6, scramble=True, seed=7).random(args.n)
    laps = {name: simulate_scenario(theta, name) for name in dict.fromkeys(sum(PAIRS, ()))}
    done = {name: np.asarray(r.completed) for name, r in laps.items()}
    g = {name: feasibility_target(r.max_abs_e_y, done[name], r.max_abs_e_psi)
         for name, r in laps.items()}

    out: dict = {"n": args.n, "pairs": {}}
    for sim, car in PAIRS:
        c_s, c_c = done[sim], done[car]
        both = c_s & c_c
        d = g[car][both] - g[sim][both]
        bins = []
        for lo, hi in itertools.pairwise(G_BINS):
            m = c_s & (g[sim] >= lo) & (g[sim] < hi)
            bins.append({"g": [lo, hi], "n": int(m.sum()),
                         "car_fails": None if not m.any() else float(np.mean(~c_c[m]))})
        fails = ~c_c[c_s]
        row = {"complete_both": float(both.mean()),
               "offset": float(d.mean()), "spread_sd": float(d.std()),
               "lengthscales": discrepancy_lengthscales(theta[both], d),
               "car_fails_where_sim_completes": float(np.mean(fails)),
               "by_sim_g": bins,
               "auc_car_fails_by_sim_metric": {
                   k: auc(np.asarray(getattr(laps[sim], k))[c_s], fails) for k in METRICS}}
        out["pairs"][f"{sim} -> {car}"] = row
        aucs = " ".join(f"{k} {v:.2f}" for k, v in row["auc_car_fails_by_sim_metric"].items())
        print(f"{sim:>8s} -> {car:12s} offset {row['offset']:+.2f} spread {row['spread_sd']:.2f} "
              f"fails where sim completes {row['car_fails_where_sim_completes']:.2f}, AUC {aucs}",
              flush=True)
    out_path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {out_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
