"""How AR1's HF stage reads the first 2–3 laps of a session under a given δ-variance prior.

The fits of ``tuner/models/ar1.py``'s docstring (issue 12, "no flat posterior, no sign flip"):
each study's committed LF set (seed 0) with 2 or 3 nominal laps at random θ, 3 draws each, so
18 fits per prior. Most random θ fail on nominal, so many fits see laps at the one failure cost.
Per fit: ρ, and the HF posterior std on 400 uniform θ in units of the LF set's cost std (min and
median). Summaries split the fits by the number of laps and by whether every lap failed.

    .venv/bin/python bench/few_hf_fits.py [--priors 3,6 3,54] [--out bench/results/few_hf_fits.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

STUDIES = ("study1", "study2", "study3")
N_HF = (2, 3)
DRAWS = 3


def prior_key(prior: tuple[float, float]) -> str:
    """How a prior is named in the result: ``Gamma(3, 54)``."""
    return f"Gamma({prior[0]:g}, {prior[1]:g})"


def fits(prior: tuple[float, float]) -> list[dict]:
    """The 18 fits with step 2's δ-variance prior set to ``prior``."""
    import torch

    from hil_bridge.commands.bench.lf_sets import lf_dataset
    from hil_bridge.sim_objective import sim_objective
    from tuner.models import ar1, fit_model
    from tuner.objective import CAR_FAILURE_COST

    nominal = sim_objective("nominal", failure_cost=CAR_FAILURE_COST)
    X_test = torch.tensor(np.random.default_rng(5).random((400, 6)))
    saved, ar1.HF_DELTA_VARIANCE_PRIOR = ar1.HF_DELTA_VARIANCE_PRIOR, prior
    rows = []
    try:
        for k, study in enumerate(STUDIES):
            lf = lf_dataset(study, 0)
            lf_std = float(np.std(lf.cost))
            for n_hf in N_HF:
                for draw in range(DRAWS):
                    X = np.random.default_rng([draw, n_hf, k]).random((n_hf, 6))
                    lap = nominal(X)
                    model = fit_model("ar1", lf.theta, lf.cost, X, np.asarray(lap["cost"], float),
                                      seed=draw)
                    with torch.no_grad():
                        sd = model.posterior(X_test).variance.sqrt().squeeze(-1).numpy() / lf_std
                    rows.append({"study": study, "n_hf": n_hf, "draw": draw, "rho": float(model.rho),
                                 "std_min": float(sd.min()), "std_median": float(np.median(sd)),
                                 "failed": int((~np.asarray(lap["completed"], bool)).sum())})
    finally:
        ar1.HF_DELTA_VARIANCE_PRIOR = saved
    return rows


def summary(rows: list[dict]) -> dict:
    """ρ's range and the median std per number of laps, over the fits where every lap failed
    and over the rest."""
    out = {}
    groups = {f"{n} laps, {'all' if every else 'not all'} failed":
              [r for r in rows if r["n_hf"] == n and (r["failed"] == n) == every]
              for n in N_HF for every in (True, False)}
    for name, part in groups.items():
        if part:
            out[name] = {"fits": len(part), "rho_min": min(r["rho"] for r in part),
                         "rho_max": max(r["rho"] for r in part),
                         "std_median": float(np.median([r["std_median"] for r in part])),
                         "std_min": min(r["std_min"] for r in part)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--priors", nargs="+", default=["3,6", "3,54"],
                    help="Gamma(shape, rate) on δ's variance in step 2, as shape,rate")
    ap.add_argument("--out", default="bench/results/few_hf_fits.json")
    args = ap.parse_args()
    try:
        priors = [tuple(float(v) for v in p.split(",")) for p in args.priors]
    except ValueError:
        ap.error("--priors: each as shape,rate, e.g. 3,54")
    if any(len(p) != 2 or min(p) <= 0 for p in priors):
        ap.error("--priors: each as two positive numbers shape,rate")
    import torch

    torch.set_num_threads(1)
    result = {"what": __doc__.splitlines()[0], "command": "bench/few_hf_fits.py --priors "
              + " ".join(args.priors), "priors": {}}
    for prior in priors:
        rows = fits(prior)
        s = summary(rows)
        result["priors"][prior_key(prior)] = {"summary": s, "fits": rows}
        print(f"{prior_key(prior)}: "
              + "; ".join(f"{k} ({v['fits']}): ρ {v['rho_min']:.2f}–{v['rho_max']:.2f}, "
                          f"median std {v['std_median']:.2f} LF std" for k, v in s.items()),
              flush=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
