"""Compare the tuner's GP models with Emukit's on Currin, Park and Borehole (issue 12).

For each function and each random design (``--designs``, default 0-4; LF and HF drawn
independently, uniform on [0,1]^d, not nested) the script fits

- Emukit's AR1 (``GPyLinearMultiFidelityModel`` + ``LinearMultiFidelityKernel``, Matérn-5/2 ARD),
  Emukit's NARGP (``NonLinearMultiFidelityModel`` with ``make_non_linear_kernels(Matern52)``, its
  default isotropic kernels) and a GPy HF-only GP (Matérn-5/2 ARD), each with 5 optimisation
  restarts as in Emukit's multi-fidelity examples. The examples fix the noise at 0; here it is
  fixed at 1e-5 × the variance of each fidelity's data (the tuner's own noise floor), because
  with exactly 0 Emukit's AR1 is numerically broken on Borehole (RMSE 1e3–6e4 on 2 of 5 designs);
- the tuner's ``fit_model("ar1" | "nargp" | "sfgp", ...)`` with its defaults (or ``--opts``),

and reports the RMSE of each HF posterior mean on 1000 uniform test points and the ratio
tuner / Emukit on the same design (SFGP against the GPy HF-only GP). Medians over designs decide.

Emukit is not a dependency of the project. Run with a separate environment that has it::

    python3 -m venv /work/emukit-venv && /work/emukit-venv/bin/pip install "emukit[gpy]"
    PYTHONPATH=. /work/emukit-venv/bin/python bench/emukit_compare.py

torch/BoTorch are taken from the project's environment (``--site``, default the main venv's
site-packages, appended AFTER Emukit's own packages). Emukit's numbers are cached in
``--emukit-cache`` (they do not change when the tuner does); ``--tuner-only`` runs without Emukit
from that cache, so the project's own venv can re-measure variants quickly. ``--botorch-default``
(also from the cache) puts BoTorch's own default ``SingleTaskGP`` beside the tuner's SFGP, to read
the SFGP's ratio against the peer library's choice of priors.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

CASES = {"currin": (12, 5), "park": (30, 5), "borehole": (60, 5)}  # issue 12's three (default)
# also available with --cases: Forrester at the sizes of Emukit's multi-fidelity tutorial (there
# the HF inputs are a subset of the LF ones; here, as for the others, drawn independently)
OTHER_CASES = {"forrester": (12, 6)}
ALL_CASES = {**CASES, **OTHER_CASES}
N_DESIGNS, N_TEST = 5, 1000
DEFAULT_DESIGNS = f"0-{N_DESIGNS - 1}"
NOISE = 1e-5  # Emukit's fixed noise variance, relative to each fidelity's data variance
MODELS = ("ar1", "nargp", "sfgp")
HERE = Path(__file__).resolve().parent
DEFAULT_SITE = "/work/main/.venv/lib/python3.11/site-packages"


def design(fn, n_lf: int, n_hf: int, seed: int):
    rng = np.random.default_rng([seed, fn.d, n_lf])
    return rng.random((n_lf, fn.d)), rng.random((n_hf, fn.d))


def test_points(d: int) -> np.ndarray:
    return np.random.default_rng([1000, d]).random((N_TEST, d))


def rmse(pred: np.ndarray, y: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.ravel(pred) - np.ravel(y)) ** 2)))


def emukit_rmse(fn, X_lf, X_hf, X_test, seed: int, standardise: bool = False) -> dict[str, float]:
    """RMSE of Emukit's AR1 and NARGP and of a GPy HF-only GP on one design.

    ``standardise``: fit on standardised outputs, as the tuner's models do (the multi-fidelity
    models with the LF data's mean and std for both fidelities, the HF-only GP with the HF
    data's), and map the predictions back — the control that says how much of Emukit's edge
    comes from fitting zero-mean GPs to the raw outputs (``--controls``). GPy draws its restarts
    from numpy's global generator, so it is seeded with the design's ``seed`` (unseeded, two runs
    of the controls differed by up to 0.02 in a median ratio). The cached raw results in
    ``emukit_rmse.json`` predate the seeding.
    """
    import GPy
    from emukit.model_wrappers.gpy_model_wrappers import GPyMultiOutputWrapper
    from emukit.multi_fidelity.convert_lists_to_array import (
        convert_x_list_to_array,
        convert_xy_lists_to_arrays,
    )
    from emukit.multi_fidelity.kernels import LinearMultiFidelityKernel
    from emukit.multi_fidelity.models import GPyLinearMultiFidelityModel
    from emukit.multi_fidelity.models.non_linear_multi_fidelity_model import (
        NonLinearMultiFidelityModel,
        make_non_linear_kernels,
    )

    np.random.seed(seed)
    d = fn.d
    Y_lf, Y_hf, y_test = fn.low(X_lf)[:, None], fn.high(X_hf)[:, None], fn.high(X_test)
    mf_c, mf_s = (float(Y_lf.mean()), float(Y_lf.std())) if standardise else (0.0, 1.0)
    hf_c, hf_s = (float(Y_hf.mean()), float(Y_hf.std())) if standardise else (0.0, 1.0)
    Yl_mf, Yh_mf = (Y_lf - mf_c) / mf_s, (Y_hf - mf_c) / mf_s  # AR1 / NARGP: one scale
    Yh_own = (Y_hf - hf_c) / hf_s  # the HF-only GP
    X, Y = convert_xy_lists_to_arrays([X_lf, X_hf], [Yl_mf, Yh_mf])
    X_test_hf = convert_x_list_to_array([X_test, X_test])[len(X_test):]
    out = {}

    kernel = LinearMultiFidelityKernel([GPy.kern.Matern52(d, ARD=True), GPy.kern.Matern52(d, ARD=True)])
    ar1 = GPyLinearMultiFidelityModel(X, Y, kernel, n_fidelities=2)
    ar1.mixed_noise.Gaussian_noise.fix(NOISE * float(Yl_mf.var()))
    ar1.mixed_noise.Gaussian_noise_1.fix(NOISE * float(Yh_mf.var()))
    wrapped = GPyMultiOutputWrapper(ar1, 2, n_optimization_restarts=5, verbose_optimization=False)
    wrapped.optimize()
    out["ar1"] = rmse(wrapped.predict(X_test_hf)[0] * mf_s + mf_c, y_test)

    kernels = make_non_linear_kernels(GPy.kern.Matern52, 2, d)
    nargp = NonLinearMultiFidelityModel(X, Y, n_fidelities=2, kernels=kernels, verbose=False,
                                        optimization_restarts=5)
    for m, y in zip(nargp.models, (Yl_mf, Yh_mf)):
        m.Gaussian_noise.variance.fix(NOISE * float(y.var()))
    nargp.optimize()
    out["nargp"] = rmse(nargp.predict(X_test_hf)[0] * mf_s + mf_c, y_test)

    gp = GPy.models.GPRegression(X_hf, Yh_own, GPy.kern.Matern52(d, ARD=True))
    gp.Gaussian_noise.variance.fix(NOISE * float(Yh_own.var()))
    gp.optimize_restarts(5, verbose=False, robust=True)  # a failed restart (not PD) is skipped
    out["sfgp"] = rmse(gp.predict(X_test)[0] * hf_s + hf_c, y_test)
    return out


def tuner_rmse(fn, X_lf, X_hf, X_test, opts: dict, kinds=MODELS) -> dict[str, float]:
    import torch

    from tuner.models import fit_model

    y_test = fn.high(X_test)
    out = {}
    for kind in kinds:
        model = fit_model(kind, X_lf, fn.low(X_lf), X_hf, fn.high(X_hf), seed=0, **opts)
        with torch.no_grad():
            out[kind] = rmse(model.posterior(torch.tensor(X_test)).mean.numpy(), y_test)
    return out


def _sizes(text: str) -> dict[str, tuple[int, int]]:
    """``--sizes currin=20x8,park=60x10``: other (n_LF, n_HF) than ``CASES`` for those functions."""
    sizes = {}
    for item in filter(None, text.split(",")):
        try:
            name, counts = item.split("=")
            n_lf, n_hf = (int(v) for v in counts.lower().split("x"))
        except ValueError:
            raise SystemExit(f"--sizes: give name=NLFxNHF, e.g. currin=20x8, got {item!r}") from None
        if name not in ALL_CASES or n_lf < 1 or n_hf < 1:
            raise SystemExit(f"--sizes: {item!r}: the function must be one of {', '.join(ALL_CASES)} "
                             "and both sizes positive")
        sizes[name] = (n_lf, n_hf)
    return sizes


def cache_key(name: str, sizes: tuple[int, int], s: int) -> str:
    """Emukit cache key: ``name/seed`` at the default sizes, ``name/NLFxNHF/seed`` otherwise."""
    return f"{name}/{s}" if sizes == ALL_CASES[name] else f"{name}/{sizes[0]}x{sizes[1]}/{s}"


def _design_seeds(text: str) -> list[int]:
    try:
        if "-" in text:
            lo, hi = (int(v) for v in text.split("-"))
            seeds = list(range(lo, hi + 1))
        else:
            seeds = [int(v) for v in text.split(",")]
    except ValueError:
        raise SystemExit(f"--designs: give 'a-b' or a comma-separated list, got {text!r}") from None
    if not seeds or min(seeds) < 0:
        raise SystemExit(f"--designs: give non-negative design seeds, got {text!r}")
    return seeds


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--site", default=DEFAULT_SITE, help="site-packages with torch/BoTorch")
    ap.add_argument("--emukit-cache", default=str(HERE / "results" / "emukit_rmse.json"))
    ap.add_argument("--tuner-only", action="store_true", help="Emukit's RMSEs from the cache")
    ap.add_argument("--emukit-only", action="store_true", help="only fill the Emukit cache")
    ap.add_argument("--controls", action="store_true",
                    help="Emukit's models on standardised outputs vs on raw ones → "
                    "bench/results/emukit_controls.json (no tuner models)")
    ap.add_argument("--botorch-default", action="store_true",
                    help="BoTorch's own default SingleTaskGP on the HF data vs Emukit's HF-only GP, "
                    "beside the tuner's SFGP → --out (no Emukit needed: its cache)")
    ap.add_argument("--opts", default="{}", help="JSON dict of fit_model options, e.g. '{\"prior\": \"paper\"}'")
    ap.add_argument("--cases", default=",".join(CASES),
                    help=f"comma-separated functions of {', '.join(ALL_CASES)} (default %(default)s)")
    ap.add_argument("--designs", default=DEFAULT_DESIGNS,
                    help="design seeds, 'a-b' or comma-separated (default %(default)s; SFGP's defaults "
                    "were chosen on 0-4, NARGP's and AR1's refinement looking at 0-9; 10-19 were "
                    "first run after those choices; the refinement's mean and δ prior were chosen "
                    "on 0-19, with 20-29 seen for three variants)")
    ap.add_argument("--sizes", default="",
                    help="other LF x HF sizes than the defaults (" + ", ".join(
                        f"{k}={a}x{b}" for k, (a, b) in ALL_CASES.items()) + "), e.g. currin=20x8")
    ap.add_argument("--out", default=str(HERE / "results" / "emukit_compare.json"))
    args = ap.parse_args()
    designs = _design_seeds(args.designs)
    sizes = {**ALL_CASES, **_sizes(args.sizes)}
    unknown = [c for c in args.cases.split(",") if c not in ALL_CASES]
    if unknown:
        raise SystemExit(f"--cases: unknown {', '.join(unknown)}; choose from {', '.join(ALL_CASES)}")
    if args.site not in sys.path:
        sys.path.append(args.site)  # after the running environment's own packages
    import torch

    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")
    from tuner.testfunctions import TEST_FUNCTIONS

    opts = json.loads(args.opts)
    if args.controls:
        return run_controls(designs, args.cases.split(","), sizes, Path(args.emukit_cache))
    if args.botorch_default:
        return run_botorch_default(args, designs, sizes)
    cache_path = Path(args.emukit_cache)
    cache = json.loads(cache_path.read_text()) if cache_path.exists() else {}
    rows: dict = {}
    for name in args.cases.split(","):
        (n_lf, n_hf), fn = sizes[name], TEST_FUNCTIONS[name]
        X_test = test_points(fn.d)
        per_design = []
        for s in designs:
            X_lf, X_hf = design(fn, n_lf, n_hf, s)
            key = cache_key(name, (n_lf, n_hf), s)
            if key not in cache:
                if args.tuner_only:
                    raise SystemExit(f"no cached Emukit result for {key}: run without --tuner-only")
                cache[key] = emukit_rmse(fn, X_lf, X_hf, X_test, s)
                cache_path.write_text(json.dumps(cache, indent=1) + "\n")
            if args.emukit_only:
                continue
            t0 = time.perf_counter()
            ours = tuner_rmse(fn, X_lf, X_hf, X_test, opts)
            per_design.append({"design": s, "emukit": cache[key], "tuner": ours,
                               "ratio": {m: ours[m] / cache[key][m] for m in MODELS},
                               "tuner_seconds": time.perf_counter() - t0})
        if args.emukit_only:
            continue
        med = median_ratios(name, per_design)
        rows[name] = {"n_lf": n_lf, "n_hf": n_hf, "median_ratio": med, "designs": per_design}
    if args.emukit_only:
        return 0
    python = ".venv/bin/python" if args.tuner_only else "/work/emukit-venv/bin/python"  # Emukit's own venv
    result = {
        "what": "RMSE of the HF posterior mean on 1000 uniform test points; ratio tuner / Emukit "
                f"on the same design (sfgp vs a GPy HF-only GP), median over designs {args.designs}",
        "designs": designs,
        "tuner_opts": opts,
        "command": f"PYTHONPATH=. {python} bench/emukit_compare.py"
                   + (" --tuner-only" if args.tuner_only else "")
                   + (f" --designs {args.designs}" if args.designs != DEFAULT_DESIGNS else "")
                   + (f" --cases {args.cases}" if args.cases != ",".join(CASES) else "")
                   + (f" --sizes {args.sizes}" if args.sizes else ""),
        "median_ratio": {n: r["median_ratio"] for n, r in rows.items()},
        "goal": "every median ratio <= 1.0",
        "met": all(v <= 1.0 for r in rows.values() for v in r["median_ratio"].values()),
        "cases": rows,
    }
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    return 0


def median_ratios(name: str, per_design: list[dict], kinds=MODELS) -> dict[str, float]:
    """Each model's median ratio over the designs, printed as one line."""
    med = {m: statistics.median(r["ratio"][m] for r in per_design) for m in kinds}
    print(f"{name:9s} " + "  ".join(f"{m} {med[m]:.3f}" for m in kinds), flush=True)
    return med


def run_controls(designs: list[int], cases: list[str], sizes: dict[str, tuple[int, int]],
                 cache_path: Path) -> int:
    """Ratio of Emukit's RMSE on standardised outputs to its RMSE on the raw ones, per model."""
    from tuner.testfunctions import TEST_FUNCTIONS

    cache = json.loads(cache_path.read_text())
    rows = {}
    for name in cases:
        (n_lf, n_hf), fn = sizes[name], TEST_FUNCTIONS[name]
        X_test = test_points(fn.d)
        per_design = []
        for s in designs:
            X_lf, X_hf = design(fn, n_lf, n_hf, s)
            std = emukit_rmse(fn, X_lf, X_hf, X_test, s, standardise=True)
            raw = cache[cache_key(name, (n_lf, n_hf), s)]
            per_design.append({"design": s, "standardised": std,
                               "ratio": {m: std[m] / raw[m] for m in MODELS}})
        rows[name] = {"median_ratio": median_ratios(name, per_design), "designs": per_design}
    result = {
        "what": "Emukit's models fitted to standardised outputs (AR1/NARGP: the LF data's mean and "
                "std for both fidelities; HF-only GP: the HF data's), RMSE ratio to the same "
                "models on the raw outputs (emukit_rmse.json), median over designs",
        "command": "PYTHONPATH=. /work/emukit-venv/bin/python bench/emukit_compare.py --controls"
                   f" --designs {designs[0]}-{designs[-1]}",
        "designs": designs,
        "median_ratio": {n: r["median_ratio"] for n, r in rows.items()},
        "cases": rows,
    }
    (HERE / "results" / "emukit_controls.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0


def botorch_default_rmse(X_hf, y_hf, X_test, y_test) -> float:
    """BoTorch's SingleTaskGP with every default (its RBF kernel, priors, Standardize) on the HF
    data: the peer library's single-fidelity GP, for the SFGP's ratio to be read against."""
    import torch
    from botorch.fit import fit_gpytorch_mll
    from botorch.models import SingleTaskGP
    from gpytorch.mlls import ExactMarginalLogLikelihood

    model = SingleTaskGP(torch.tensor(X_hf), torch.tensor(y_hf).reshape(-1, 1))
    fit_gpytorch_mll(ExactMarginalLogLikelihood(model.likelihood, model))
    with torch.no_grad():
        return rmse(model.posterior(torch.tensor(X_test)).mean.numpy(), y_test)


def run_botorch_default(args: argparse.Namespace, designs: list[int],
                        sizes: dict[str, tuple[int, int]]) -> int:
    """Ratio to Emukit's HF-only GP of BoTorch's default SingleTaskGP and of the tuner's SFGP."""
    import torch

    from tuner.testfunctions import TEST_FUNCTIONS

    torch.manual_seed(0)  # fit_gpytorch_mll's retries draw from the global generator
    cache = json.loads(Path(args.emukit_cache).read_text())
    kinds = ("botorch_default", "sfgp")
    rows = {}
    for name in args.cases.split(","):
        (n_lf, n_hf), fn = sizes[name], TEST_FUNCTIONS[name]
        X_test = test_points(fn.d)
        y_test = fn.high(X_test)
        per_design = []
        for s in designs:
            X_lf, X_hf = design(fn, n_lf, n_hf, s)
            key = cache_key(name, (n_lf, n_hf), s)
            emukit = cache[key]["sfgp"]  # both are single-fidelity: against the HF-only GP
            ours = tuner_rmse(fn, X_lf, X_hf, X_test, {}, kinds=("sfgp",))["sfgp"]
            peer = botorch_default_rmse(X_hf, fn.high(X_hf), X_test, y_test)
            tuner = {"botorch_default": peer, "sfgp": ours}
            per_design.append({"design": s, "emukit": cache[key], "tuner": tuner, "against": "sfgp",
                               "ratio": {k: v / emukit for k, v in tuner.items()}})
        med = median_ratios(name, per_design, kinds)
        rows[name] = {"n_lf": n_lf, "n_hf": n_hf, "median_ratio": med, "designs": per_design}
    result = {
        "what": "RMSE of the HF posterior mean on 1000 uniform test points, ratio to Emukit's "
                "HF-only GP on the same design: BoTorch's default SingleTaskGP and the tuner's "
                f"SFGP, both on the HF data only; median over designs {args.designs}",
        "command": "PYTHONPATH=. .venv/bin/python bench/emukit_compare.py --botorch-default"
                   f" --designs {args.designs} --out {args.out}",
        "designs": designs,
        "median_ratio": {n: r["median_ratio"] for n, r in rows.items()},
        "cases": rows,
    }
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
