"""Proposal latency: how long one stage-2 step (fit + acquisition optimisation) takes.

Measured for sfgp, ar1 and nargp at ``n_lf`` LF + each of ``n_hf`` HF points of a synthetic 6-D
cost pair, against plain BoTorch (``SingleTaskGP`` with its defaults, ``fit_gpytorch_mll``,
LogEI through the same ``optimize_acquisition``) on the same points in the same run. Two baselines:
``stgp_all`` on all LF + HF points pooled (the same matrix size as AR1: the like-for-like
implementation cost, used for the ratios) and ``stgp_hf`` on the HF points only (what SFGP-BO
costs with BoTorch's defaults). Methods are interleaved within each repeat so machine load hits
all of them alike, and the ratio target is judged on the median of the per-design ratios
(``paired_ratio_to_stgp_all``; the ratio of the two medians is kept beside it).
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from tuner.objective import SIM_FAILURE_COST

DIM = 6
TARGET_MEDIAN_S, TARGET_P95_S, TARGET_RATIO = 0.5, 1.0, 1.5


def synthetic_costs(theta: np.ndarray, fidelity: str) -> np.ndarray:
    """A 6-D cost pair shaped like the product's: a smooth bowl ~0.1–0.45, failures at 0.5.

    HF has its optimum at c_H; LF (the "simulation") has a shifted optimum, a different scale and
    offset, and a slightly different ripple, so AR1 has real work to do.
    """
    theta = np.atleast_2d(theta)
    weights = np.array([1.0, 0.4, 0.8, 0.3, 0.6, 0.5])
    if fidelity == "hf":
        centre, scale, offset, ripple = np.array([0.3, 0.1, 0.6, 0.2, 0.8, 0.6]), 0.5, 0.10, 0.010
    else:
        centre, scale, offset, ripple = np.array([0.2, 0.1, 0.5, 0.2, 0.9, 0.7]), 0.45, 0.12, 0.015
    bowl = offset + scale * ((theta - centre) ** 2 * weights).sum(-1)
    cost = bowl + ripple * np.sin(6.0 * theta).sum(-1)
    return np.where(cost > 0.45, SIM_FAILURE_COST, cost)


def _design(n_lf: int, n_hf: int, seed: int) -> tuple[np.ndarray, ...]:
    from tuner.stage1 import sobol_design

    X_lf = sobol_design(DIM, n_lf, seed)
    X_hf = np.random.default_rng([seed, 1]).random((n_hf, DIM))
    return X_lf, synthetic_costs(X_lf, "lf"), X_hf, synthetic_costs(X_hf, "hf")


def _time_propose(
    kind: str, data: tuple[np.ndarray, ...], seed: int, cold: bool = True
) -> dict[str, float]:
    from tuner.models import sfgp
    from tuner.propose import propose_next

    if cold:  # a first proposal: the LF GP is fitted, not taken from the per-process memo
        sfgp._LF_CACHE.clear()
    t0 = time.perf_counter()
    p = propose_next(*data, kind=kind, seed=seed)
    return {"total": time.perf_counter() - t0, "fit": p.fit_seconds, "acq": p.acq_seconds}


def _time_botorch(data: tuple[np.ndarray, ...], seed: int, pooled: bool) -> dict[str, float]:
    import torch
    from botorch.fit import fit_gpytorch_mll
    from botorch.models import SingleTaskGP
    from gpytorch.mlls import ExactMarginalLogLikelihood

    from tuner.acquisition import improvement_acquisition, optimize_acquisition

    X_lf, Y_lf, X_hf, Y_hf = data
    X = np.vstack([X_lf, X_hf]) if pooled else X_hf
    Y = np.concatenate([Y_lf, Y_hf]) if pooled else Y_hf
    t0 = time.perf_counter()
    model = SingleTaskGP(torch.tensor(X), torch.tensor(Y).unsqueeze(-1))
    fit_gpytorch_mll(ExactMarginalLogLikelihood(model.likelihood, model))
    t1 = time.perf_counter()
    optimize_acquisition(improvement_acquisition(model, Y_hf, "logei"), DIM, seed=seed)
    t2 = time.perf_counter()
    return {"total": t2 - t0, "fit": t1 - t0, "acq": t2 - t1}


def _summary(samples: list[dict[str, float]]) -> dict[str, float]:
    totals = [s["total"] for s in samples]
    return {
        "median_s": statistics.median(totals),
        "p95_s": float(np.percentile(totals, 95)),
        "max_s": max(totals),
        "fit_median_s": statistics.median(s["fit"] for s in samples),
        "acq_median_s": statistics.median(s["acq"] for s in samples),
    }


def run_latency(
    n_lf: int = 80, n_hf: tuple[int, ...] = (5, 15, 30), repeats: int = 10, seed: int = 0
) -> dict[str, Any]:
    """Median / p95 proposal time per model and HF count, plus ratios to plain BoTorch."""
    from tuner.bench import single_threaded

    with single_threaded():
        return _run_latency(n_lf, n_hf, repeats, seed)


def _run_latency(n_lf: int, n_hf: tuple[int, ...], repeats: int, seed: int) -> dict[str, Any]:
    import torch

    methods = {
        "sfgp": lambda data, s: _time_propose("sfgp", data, s),
        "ar1": lambda data, s: _time_propose("ar1", data, s),
        # the same proposal again: within a session the LF set is fixed and its GP memoised, so
        # every proposal after the first costs this (the targets still judge the cold "ar1")
        "ar1_warm": lambda data, s: _time_propose("ar1", data, s, cold=False),
        "nargp": lambda data, s: _time_propose("nargp", data, s),
        "stgp_all": lambda data, s: _time_botorch(data, s, pooled=True),
        "stgp_hf": lambda data, s: _time_botorch(data, s, pooled=False),
    }
    warm = _design(n_lf, min(n_hf), seed)  # first calls pay one-off import/JIT costs
    for run in methods.values():
        run(warm, seed)

    results: dict[str, Any] = {}
    for n in n_hf:
        samples: dict[str, list[dict[str, float]]] = {m: [] for m in methods}
        for r in range(repeats):
            data = _design(n_lf, n, seed + r)
            for name, run in methods.items():
                samples[name].append(run(data, seed + r))
        summary = {name: _summary(s) for name, s in samples.items()}
        base = summary["stgp_all"]["median_s"]
        compared = ("sfgp", "ar1", "ar1_warm", "nargp")
        summary["ratio_to_stgp_all"] = {m: summary[m]["median_s"] / base for m in compared}
        # per design, then the median: a slow spell of a shared machine hits one proposal and
        # its plain-GP pair alike, where a ratio of two medians can take it on one side only
        summary["paired_ratio_to_stgp_all"] = {
            m: statistics.median(
                a["total"] / b["total"] for a, b in zip(samples[m], samples["stgp_all"])
            )
            for m in compared
        }
        results[str(n)] = summary

    largest = results[str(max(n_hf))]
    ar1 = largest["ar1"]
    return {
        "benchmark": "proposal latency (fit + acquisition optimisation)",
        "d": DIM,
        "n_lf": n_lf,
        "n_hf": list(n_hf),
        "repeats": repeats,
        "seed": seed,
        "torch_threads": torch.get_num_threads(),
        "blas_threads": 1,
        "results": results,
        "targets": {
            "hf_points": max(n_hf),
            "ar1_median_s": TARGET_MEDIAN_S,
            "ar1_p95_s": TARGET_P95_S,
            "ar1_ratio_to_stgp_all": TARGET_RATIO,
            "met": {
                "median": ar1["median_s"] <= TARGET_MEDIAN_S,
                "p95": ar1["p95_s"] <= TARGET_P95_S,
                "ratio": largest["paired_ratio_to_stgp_all"]["ar1"] <= TARGET_RATIO,
            },
        },
    }
