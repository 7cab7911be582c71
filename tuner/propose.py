"""The stage-2 proposal step: data so far in, the next θ to try on the car out.

Stateless on purpose (the session engine persists data, not models): every call fits the model
afresh on the fixed LF set plus all HF laps so far, then maximises the acquisition.

First proposal (no HF data yet): AR1's HF mean is then ρ·μ_L(x) + E[δ], but with zero HF points
ρ and E[δ] are not identified by data. We therefore propose the minimiser of the LF GP's posterior
mean (an SFGP on the LF data), which is the HF mean's minimiser whenever ρ > 0 — the paper's "first
tested parameter is determined based on only the low-fidelity data set". The same rule is used for
every model kind (SFGP-BO included), so benchmarks start all methods from the same point. The
reported mean/std are then the LF GP's prediction there.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from tuner.acquisition import (
    improvement_acquisition,
    optimize_acquisition,
    posterior_mean_acquisition,
)
from tuner.models import MODEL_KINDS, fit_model
from tuner.models._common import (
    DEFAULT_PRIOR,
    NOISE_BOUNDS,
    as_inputs,
    as_targets,
    check_prior,
)
from tuner.models.sfgp import fit_sfgp, fit_sfgp_cached
from tuner.proposal import Proposal

__all__ = ["Proposal", "propose_next"]


def propose_next(
    X_lf: np.ndarray,
    Y_lf: np.ndarray,
    X_hf: np.ndarray,
    Y_hf: np.ndarray,
    *,
    kind: str = "ar1",
    acquisition: str = "logei",
    seed: int | None = None,
    prior: str = DEFAULT_PRIOR,
) -> Proposal:
    """Fit ``kind`` on LF + HF data and return the acquisition's maximiser over [0,1]^d.

    ``prior``: the models' prior set ("auto", or "paper" for the paper's exact settings; see
    ``tuner.models._common``). Deterministic for a given seed (``None`` acts as 0). Raises
    ValueError for unusable data.
    """
    check_prior(prior)
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}; choose one of {', '.join(MODEL_KINDS)}")
    seed = 0 if seed is None else int(seed)
    Xl = as_inputs(X_lf, "X_lf")
    Xh = as_inputs(X_hf, "X_hf", d=Xl.shape[1] if Xl.shape[0] else None)
    Yl = as_targets(Y_lf, "Y_lf", Xl.shape[0])
    Yh = as_targets(Y_hf, "Y_hf", Xh.shape[0])
    if Xh.shape[0] == 0:
        return _propose_from_lf(Xl, Yl, kind, seed, prior)
    if kind != "sfgp" and Xl.shape[0] == 0:
        raise ValueError(f"model {kind!r} needs the low-fidelity data set (it is empty)")

    t0 = time.perf_counter()
    model = fit_model(kind, Xl, Yl, Xh, Yh, seed=seed, prior=prior)
    t1 = time.perf_counter()
    acqf = improvement_acquisition(model, Yh, acquisition)
    theta, value = optimize_acquisition(acqf, Xh.shape[1], seed=seed)
    t2 = time.perf_counter()
    mean, std = _predict(model, theta)
    rho = float(model.rho) if kind == "ar1" else None
    return Proposal(theta, mean, std, value, rho, kind, t1 - t0, t2 - t1)


def _propose_from_lf(
    Xl: torch.Tensor, Yl: torch.Tensor, kind: str, seed: int, prior: str
) -> Proposal:
    if Xl.shape[0] == 0:
        raise ValueError("no data at all: a proposal needs the LF data set or some HF laps")
    t0 = time.perf_counter()
    if prior == "paper":
        lf_model = fit_sfgp(Xl, Yl, seed=seed, prior="paper")
    else:  # the very LF GP that AR1 and NARGP build on (fitted once per process)
        lf_model = fit_sfgp_cached(Xl, Yl, seed=0, restarts=1, noise_bounds=NOISE_BOUNDS,
                                   prior=prior)
    t1 = time.perf_counter()
    theta, _ = optimize_acquisition(posterior_mean_acquisition(lf_model), Xl.shape[1], seed=seed)
    t2 = time.perf_counter()
    mean, std = _predict(lf_model, theta)
    return Proposal(theta, mean, std, None, None, kind, t1 - t0, t2 - t1)


def _predict(model: torch.nn.Module, theta: np.ndarray) -> tuple[float, float]:
    with torch.no_grad():
        post = model.posterior(torch.as_tensor(theta, dtype=torch.float64).reshape(1, -1))
    return float(post.mean.squeeze()), float(post.variance.clamp_min(0.0).sqrt().squeeze())
