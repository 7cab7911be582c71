"""Sample efficiency: simple regret vs. number of HF evaluations (the paper's Fig. 6 and Fig. 7).

Protocol (per LF study): the LF data set is stage 1 on the *perturbed* simulation (seeded, cached
by the caller), the HF objective is the *nominal* simulation, J* its dense-search optimum. Each
trial draws ``n_init`` uniformly random initial HF points (seeded by the trial number) shared by
every method; then each method proposes and evaluates until ``n_hf`` HF evaluations (initial points
included) — AR1GP-BO and NARGP-BO on LF + HF data, SFGP-BO on HF data only, and ``ar1_fa`` /
``ar1_fa_c``: AR1GP-BO with failure-aware proposals (:mod:`tuner.feasibility`; they need the LF
set's peak |e_y|, and use its peak |e_ψ| where it has one), J modelled with the fixed failure
cost / on completed laps only.
Simple regret after q evaluations = (best HF cost among the first q) − J*; the failed HF laps of
each trial's proposals (the shared initial points not counted) are reported too. The tuner only
sees objectives as functions: ``hf_lap(θ [n, d])`` returns {"cost", "completed", "max_abs_e_y"}
and, optionally, "max_abs_e_psi" (without it the HF target is the |e_y| share alone).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

METHODS = ("ar1", "nargp", "sfgp", "ar1_fa", "ar1_fa_c")
LABELS = {"ar1": "AR1GP-BO", "nargp": "NARGP-BO", "sfgp": "SFGP-BO",
          "ar1_fa": "AR1GP-BO failure-aware", "ar1_fa_c": "AR1GP-BO failure-aware, J on completed"}
#: The failure-aware methods and how each models J (see ``tuner.propose``).
FAILURE_AWARE = {"ar1_fa": "fixed", "ar1_fa_c": "completed"}
HfLap = Callable[[np.ndarray], dict[str, np.ndarray]]


class Trial(NamedTuple):
    X: np.ndarray
    Y: np.ndarray
    completed: np.ndarray
    seconds: list[float]


def bo_trial(
    method: str,
    hf_lap: HfLap,
    X_lf: np.ndarray,
    Y_lf: np.ndarray,
    X_init: np.ndarray,
    n_hf: int,
    seed: int,
    prior: str = "auto",
    G_lf: np.ndarray | None = None,
) -> Trial:
    """One BO run: the initial HF points, then proposals until n_hf HF evaluations."""
    from tuner.feasibility import feasibility_target
    from tuner.propose import propose_next

    aware = method in FAILURE_AWARE
    if aware and G_lf is None:
        raise ValueError(f"{method} needs the LF set's feasibility targets (G_lf)")
    kind = "ar1" if aware else method

    def lap(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        out = hf_lap(theta)
        done = np.asarray(out["completed"], dtype=bool)
        return (np.asarray(out["cost"], dtype=float), done,
                feasibility_target(out["max_abs_e_y"], done, out.get("max_abs_e_psi")))

    X = np.array(X_init, dtype=float)
    Y, done, G = lap(X)
    seconds: list[float] = []
    while len(Y) < n_hf:
        t0 = time.perf_counter()
        fa = {"G_lf": G_lf, "G_hf": G, "j_data": FAILURE_AWARE[method]} if aware else {}
        p = propose_next(X_lf, Y_lf, X, Y, kind=kind, seed=seed * 1000 + len(Y),
                         prior=prior, **fa)
        seconds.append(time.perf_counter() - t0)
        y, d, g = lap(p.theta[None, :])
        X = np.vstack([X, p.theta[None, :]])
        Y, done, G = np.append(Y, y), np.append(done, d), np.append(G, g)
    return Trial(X, Y, done, seconds)


def simple_regret(Y: np.ndarray, j_star: float) -> list[float]:
    return [float(v) for v in np.minimum.accumulate(Y) - j_star]


def regret_study(
    hf_lap: HfLap,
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
    G_lf: np.ndarray | None = None,
) -> dict[str, Any]:
    """{method: [[regret after 1..n_hf] per trial]} plus timing and failed proposals, for one LF
    data set."""
    from tuner.bench import single_threaded

    with single_threaded():
        return _regret_study(hf_lap, X_lf, Y_lf, j_star, methods, trials, n_init, n_hf, seed,
                             progress, prior, G_lf)


def _regret_study(hf_lap, X_lf, Y_lf, j_star, methods, trials, n_init, n_hf, seed, progress,
                  prior, G_lf) -> dict[str, Any]:
    d = X_lf.shape[1]
    out: dict[str, Any] = {m: [] for m in methods}
    timing: dict[str, list[float]] = {m: [] for m in methods}
    failures: dict[str, list[int]] = {m: [] for m in methods}
    for t in range(trials):
        X_init = np.random.default_rng(seed + t).random((n_init, d))
        for m in methods:
            tr = bo_trial(m, hf_lap, X_lf, Y_lf, X_init, n_hf, seed + t, prior, G_lf)
            out[m].append(simple_regret(tr.Y, j_star))
            timing[m].extend(tr.seconds)
            failures[m].append(int(np.sum(~tr.completed[n_init:])))
            if progress:
                progress(f"trial {t + 1}/{trials} {LABELS.get(m, m)}: best J {tr.Y.min():.4f}, "
                         f"regret {tr.Y.min() - j_star:.2e}, failed {failures[m][-1]}")
    out["_proposal_seconds_median"] = {m: float(np.median(v)) if v else None
                                       for m, v in timing.items()}
    out["_failures"] = failures
    return out


def median_interval(values: Sequence[float], coverage: float = 0.95) -> tuple[float, float, float]:
    """A distribution-free interval for the median and its exact coverage: the order statistics
    x(k) and x(n+1-k) with the largest k whose binomial coverage is still ``coverage`` (k = 1 when
    none is; 10 trials give x(2)..x(9) at 97.9 %). Ten trials' medians move by a few 1e-3 between
    machines, so a difference between methods means little unless it leaves this interval."""
    from scipy.stats import binom

    x, n = np.sort(np.asarray(values, dtype=float)), len(values)
    k = 1
    while k + 1 <= n // 2 and 1 - 2 * binom.cdf(k, n, 0.5) >= coverage:
        k += 1
    return float(x[k - 1]), float(x[n - k]), float(1 - 2 * binom.cdf(k - 1, n, 0.5))


def summarise(study: dict[str, Any], at: Sequence[int] = (5, 10, 20)) -> dict[str, Any]:
    """Median (with its distribution-free interval, and min/max) regret after q HF evaluations,
    per method."""
    res: dict[str, Any] = {}
    for m, runs in study.items():
        if m.startswith("_"):
            continue
        arr = np.asarray(runs)
        res[m] = {}
        for q in at:
            if q > arr.shape[1]:
                continue
            after_q = arr[:, q - 1]
            lo, hi, cover = median_interval(after_q)
            res[m][str(q)] = {"median": float(np.median(after_q)), "interval": [lo, hi],
                              "interval_coverage": cover,
                              "min": float(after_q.min()), "max": float(after_q.max())}
    return res
