"""Sample efficiency: simple regret vs. number of HF evaluations (the paper's Fig. 6 and Fig. 7).

Protocol (per LF study): the LF data set is stage 1 on the *perturbed* simulation (seeded, cached
by the caller), the HF objective is the *nominal* simulation, J* its dense-search optimum. Each
trial draws ``n_init`` uniformly random initial HF points (seeded by the trial number) shared by
every method; then each method proposes and evaluates until ``n_hf`` HF evaluations (initial points
included) — AR1GP-BO and NARGP-BO on LF + HF data, SFGP-BO on HF data only. Simple regret after q
evaluations = (best HF cost among the first q) − J*. The tuner only sees objectives as functions.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

METHODS = ("ar1", "nargp", "sfgp")
LABELS = {"ar1": "AR1GP-BO", "nargp": "NARGP-BO", "sfgp": "SFGP-BO"}


def bo_trial(
    kind: str,
    hf_cost: Callable[[np.ndarray], np.ndarray],
    X_lf: np.ndarray,
    Y_lf: np.ndarray,
    X_init: np.ndarray,
    n_hf: int,
    seed: int,
    prior: str = "auto",
) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """One BO run: the initial HF points, then proposals until n_hf HF evaluations."""
    from tuner.propose import propose_next

    X = np.array(X_init, dtype=float)
    Y = np.asarray(hf_cost(X), dtype=float)
    seconds: list[float] = []
    while len(Y) < n_hf:
        t0 = time.perf_counter()
        p = propose_next(X_lf, Y_lf, X, Y, kind=kind, seed=seed * 1000 + len(Y),
                         prior=prior)
        seconds.append(time.perf_counter() - t0)
        X = np.vstack([X, p.theta[None, :]])
        Y = np.append(Y, float(hf_cost(p.theta[None, :])[0]))
    return X, Y, seconds


def simple_regret(Y: np.ndarray, j_star: float) -> list[float]:
    return [float(v) for v in np.minimum.accumulate(Y) - j_star]


def regret_study(
    hf_cost: Callable[[np.ndarray], np.ndarray],
    X_lf: np.ndarray,
    Y_lf: np.ndarray,
    j_star: float,
    *,
    methods: Sequence[str] = METHODS,
    trials: int = 10,
    n_init: int = 2,
    n_hf: int = 20,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
    prior: str = "auto",
) -> dict[str, Any]:
    """{method: [[regret after 1..n_hf] per trial]} plus timing, for one LF data set."""
    from tuner.bench import single_threaded

    with single_threaded():
        return _regret_study(hf_cost, X_lf, Y_lf, j_star, methods, trials, n_init, n_hf, seed,
                             progress, prior)


def _regret_study(hf_cost, X_lf, Y_lf, j_star, methods, trials, n_init, n_hf, seed, progress,
                  prior) -> dict[str, Any]:
    d = X_lf.shape[1]
    out: dict[str, Any] = {m: [] for m in methods}
    timing: dict[str, list[float]] = {m: [] for m in methods}
    for t in range(trials):
        X_init = np.random.default_rng(seed + t).random((n_init, d))
        for m in methods:
            _, Y, secs = bo_trial(m, hf_cost, X_lf, Y_lf, X_init, n_hf, seed + t, prior)
            out[m].append(simple_regret(Y, j_star))
            timing[m].extend(secs)
            if progress:
                progress(f"trial {t + 1}/{trials} {LABELS.get(m, m)}: best J {Y.min():.4f}, "
                         f"regret {Y.min() - j_star:.2e}")
    out["_proposal_seconds_median"] = {m: float(np.median(v)) if v else None
                                       for m, v in timing.items()}
    return out


def summarise(study: dict[str, Any], at: Sequence[int] = (5, 10, 20)) -> dict[str, Any]:
    """Median (and min/max) regret after q HF evaluations, per method."""
    res: dict[str, Any] = {}
    for m, runs in study.items():
        if m.startswith("_"):
            continue
        arr = np.asarray(runs)
        res[m] = {str(q): {"median": float(np.median(arr[:, q - 1])),
                           "min": float(arr[:, q - 1].min()), "max": float(arr[:, q - 1].max())}
                  for q in at if q <= arr.shape[1]}
    return res
