"""Stage 1: Bayesian optimisation on the simulator builds the low-fidelity data set.

Design (Zhao et al., Sec. IV-A, plus the initial design the paper leaves implicit):
1. ``n_init`` points of a scrambled Sobol sequence (seeded), evaluated as one batch — IPV needs
   a fitted GP to start from, and Sobol fills [0,1]^d evenly for any n.
2. ``n_ipv`` sequential runs maximising the negative integrated posterior variance (learn the
   cost globally), SFGP surrogate, IPV integrated over a fixed Sobol set.
3. ``n_ei`` sequential runs of LogEI (default) or EI (find the good regions).
Total rows: n_init + n_ipv + n_ei. Every step is seeded from (seed, step), so one seed gives
one θ sequence. The objective is a plain callable (the tuner never imports the simulator).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from importlib import metadata
from typing import Any

import numpy as np

from tuner.lf_dataset import LFDataset, LFDatasetError
from tuner.objective import DEFAULT_WEIGHTS, check_weights

REQUIRED_KEYS = ("cost", "completed")

Objective = Callable[[np.ndarray], dict[str, np.ndarray]]
Progress = Callable[[int, int, dict[str, Any]], None]


def library_versions() -> dict[str, str]:
    """Versions that decide the numbers of a run, recorded with the data set."""
    out = {}
    for dist in ("botorch", "gpytorch", "torch", "hil-tuner"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "unknown"
    return out


def sobol_design(d: int, n: int, seed: int) -> np.ndarray:
    """n scrambled Sobol points in [0,1]^d: the initial design (n need not be a power of 2,
    which scipy warns about; its balance is not what a design of a few points is for)."""
    from scipy.stats import qmc  # lazily, like the rest of stage 1's heavy imports

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return qmc.Sobol(d, scramble=True, seed=seed).random(n)


def _evaluate(objective: Objective, theta: np.ndarray) -> dict[str, np.ndarray]:
    """Call the objective and check what it returned (one value per θ row for every key)."""
    out = objective(theta)
    if not isinstance(out, dict):
        raise LFDatasetError(f"objective must return a dict of arrays, got {type(out).__name__}")
    missing = [k for k in REQUIRED_KEYS if k not in out]
    if missing:
        raise LFDatasetError(f"objective result lacks {', '.join(missing)}")
    arrays = {}
    for key, value in out.items():
        arr = np.asarray(value)
        if arr.ndim == 0:
            arr = arr.reshape(1)
        if arr.shape != (theta.shape[0],):
            raise LFDatasetError(
                f"objective returned {key!r} with shape {arr.shape} for {theta.shape[0]} runs"
            )
        arrays[key] = arr
    if not np.isfinite(arrays["cost"].astype(np.float64)).all():
        raise LFDatasetError("objective returned a non-finite cost (use the failure cost instead)")
    return arrays


def run_stage1(
    objective: Objective,
    *,
    d: int = 6,
    n_init: int = 8,
    n_ipv: int = 40,
    n_ei: int = 40,
    seed: int = 0,
    progress: Progress | None = None,
    scenario: str | None = None,
    weights: tuple[float, float, float] = DEFAULT_WEIGHTS,
    improvement: str = "logei",
) -> LFDataset:
    """Run stage 1 against ``objective(theta[n, d]) -> {"cost", "completed", ...}``.

    Keys beyond cost/completed (e.g. e_y_rms, e_psi_rms, ddelta_rms) are kept per run in
    ``terms`` (numeric ones only). ``progress(i, n_total, record)`` is called after each run.
    ``scenario`` and ``weights`` (those the objective scores J with) are recorded with the set: a
    session takes it only for the same scenario and weights, so that J means the same in both
    fidelities.
    """
    from tuner.acquisition import improvement_acquisition, ipv_acquisition, optimize_acquisition
    from tuner.models.sfgp import fit_sfgp

    if n_init < 2:
        raise ValueError("stage 1 needs n_init >= 2 initial points to fit its first GP")
    if n_ipv < 0 or n_ei < 0:
        raise ValueError("n_ipv and n_ei must be >= 0")
    n_total = n_init + n_ipv + n_ei
    rows: list[dict[str, Any]] = []
    thetas: list[np.ndarray] = []

    def record(theta: np.ndarray, result: dict[str, np.ndarray], kind: str) -> None:
        earlier = set(rows[0]) - {"acquisition"} if rows else set(result)
        if set(result) != earlier:
            raise LFDatasetError(
                f"objective returned keys {sorted(result)}, earlier runs {sorted(earlier)}"
            )
        for i in range(theta.shape[0]):
            thetas.append(theta[i])
            row = {k: v[i].item() for k, v in result.items()}
            row["acquisition"] = kind
            rows.append(row)
            if progress is not None:
                progress(len(rows), n_total, {"theta": theta[i].tolist(), **row})

    init = sobol_design(d, n_init, seed)
    record(init, _evaluate(objective, init), "init")

    ipv_seed = int(np.random.default_rng([seed, 1]).integers(2**31))
    for step in range(n_ipv + n_ei):
        step_seed = int(np.random.default_rng([seed, 2, step]).integers(2**31))
        X = np.asarray(thetas)
        Y = np.asarray([r["cost"] for r in rows], dtype=np.float64)
        # one start: ~80 runs of stage 1 must cost well under a minute, and the SFGP fit from
        # the prior modes is reliable on these space-filling designs
        model = fit_sfgp(X, Y, seed=step_seed, restarts=1)
        if step < n_ipv:
            kind, acqf = "ipv", ipv_acquisition(model, d, seed=ipv_seed)
            # IPV evaluations fantasise a model per candidate: fewer, well-spread raw samples
            theta, _ = optimize_acquisition(
                acqf, d, seed=step_seed, raw_samples=128, num_restarts=4
            )
        else:
            kind, acqf = "ei", improvement_acquisition(model, Y, improvement)
            theta, _ = optimize_acquisition(acqf, d, seed=step_seed)
        theta = theta.reshape(1, d)
        record(theta, _evaluate(objective, theta), kind)

    return _dataset(np.asarray(thetas), rows, scenario=scenario, seed=seed,
                    weights=check_weights(weights))


def _dataset(theta: np.ndarray, rows: list[dict[str, Any]], **meta: Any) -> LFDataset:
    keys = [k for k in rows[0] if k not in ("cost", "completed", "acquisition")]
    terms = {}
    for k in keys:
        try:
            terms[k] = np.asarray([r[k] for r in rows], dtype=np.float64)
        except (TypeError, ValueError):
            continue  # non-numeric extras (labels, reasons) are not part of the data set
    return LFDataset(
        theta=theta,
        cost=np.asarray([r["cost"] for r in rows], dtype=np.float64),
        completed=np.asarray([bool(r["completed"]) for r in rows]),
        terms=terms,
        acquisition=[r["acquisition"] for r in rows],
        versions=library_versions(),
        **meta,
    )
