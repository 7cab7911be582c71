"""The stage-2 proposal step: data so far in, the next θ to try on the car out.

Stateless on purpose (the session engine persists data, not models): every call fits the model
afresh on the fixed LF set plus all HF laps so far, then maximises the acquisition.

First proposal (no HF data yet): AR1's HF mean is then ρ·μ_L(x) + E[δ], but with zero HF points
ρ and E[δ] are not identified by data. We therefore propose the minimiser of the LF GP's posterior
mean (an SFGP on the LF data), which is the HF mean's minimiser whenever ρ > 0 — the paper's "first
tested parameter is determined based on only the low-fidelity data set". The same rule is used for
every model kind (SFGP-BO included), so benchmarks start all methods from the same point. The
reported mean/std are then the LF GP's prediction there.

Failure-aware proposals (``G_lf``/``G_hf`` given: g = log(limit usage) per point, see
:mod:`tuner.feasibility`): g is modelled twice — by an AR1 over LF and HF data, and by a GP on the
car's laps alone — and P(complete) is the smaller of the two. The AR1 alone was overconfident
where the simulation calls a region safe that the car has not tried (every failed proposal of the
regret benchmark had P ≥ 0.98); the HF-only GP reverts to its prior away from the car's laps,
so a proposal needs car laps nearby that completed, or a LF map the car's laps confirm. The
acquisition is LogEI(J) weighed by P(complete) with P ≥ ``p_min`` required
(:class:`tuner.acquisition.FailureAware`); the first
proposal is the LF mean's minimiser among points with P_LF(complete) ≥ p_min. J is then fitted on
all laps with the fixed failure cost (``j_data="fixed"``, the paper's, the default) or on completed
laps only (``"completed"``, while the HF data hold one; it failed more laps in the regret
benchmark, see the README). ``bounds`` confines the search to the operator's
envelope (normalised [2, d]) in either mode.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from tuner.acquisition import (
    FailureAware,
    improvement_acquisition,
    optimize_acquisition,
    p_complete,
    posterior_mean_acquisition,
)
from tuner.feasibility import DEFAULT_P_MIN, J_DATA_CHOICES, check_p_min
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
    G_lf: np.ndarray | None = None,
    G_hf: np.ndarray | None = None,
    p_min: float = DEFAULT_P_MIN,
    j_data: str = "fixed",
    bounds: np.ndarray | None = None,
) -> Proposal:
    """Fit ``kind`` on LF + HF data and return the acquisition's maximiser over [0,1]^d (or
    ``bounds``); failure-aware when ``G_lf`` and ``G_hf`` are given (module docstring).

    ``prior``: the models' prior set ("auto", or "paper" for the paper's exact settings; see
    ``tuner.models._common``). Deterministic for a given seed (``None`` acts as 0). Raises
    ValueError for unusable data.
    """
    check_prior(prior)
    if (G_lf is None) != (G_hf is None):
        raise ValueError("failure-aware proposals need both G_lf and G_hf")
    if G_lf is not None:
        check_p_min(p_min)
        if j_data not in J_DATA_CHOICES:
            raise ValueError(f"j_data must be one of {', '.join(J_DATA_CHOICES)}, got {j_data!r}")
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}; choose one of {', '.join(MODEL_KINDS)}")
    seed = 0 if seed is None else int(seed)
    Xl = as_inputs(X_lf, "X_lf")
    Xh = as_inputs(X_hf, "X_hf", d=Xl.shape[1] if Xl.shape[0] else None)
    Yl = as_targets(Y_lf, "Y_lf", Xl.shape[0])
    Yh = as_targets(Y_hf, "Y_hf", Xh.shape[0])
    feas = None  # the feasibility model's data: every LF and HF point, failed ones included
    if G_lf is not None:
        feas = (Xl, as_targets(G_lf, "G_lf", Xl.shape[0]), Xh, as_targets(G_hf, "G_hf", Xh.shape[0]))
        if j_data == "completed":
            Xl, Yl, Xh, Yh = _completed_only(Xl, Yl, Xh, Yh, feas[1], feas[3])
    if Xh.shape[0] == 0:
        return _propose_from_lf(Xl, Yl, kind, seed, prior, feas, p_min, bounds)
    if kind != "sfgp" and Xl.shape[0] == 0:
        raise ValueError(f"model {kind!r} needs the low-fidelity data set (it is empty)")

    t0 = time.perf_counter()
    model = fit_model(kind, Xl, Yl, Xh, Yh, seed=seed, prior=prior)
    feas_model = None
    if feas is not None:
        feas_model = [fit_model("ar1", *feas, seed=seed, prior=prior),
                      fit_model("sfgp", *feas, seed=seed, prior=prior)]  # the HF-only guard
    t1 = time.perf_counter()
    acqf = improvement_acquisition(model, Yh, acquisition)
    if feas_model is not None:
        acqf = FailureAware(acqf, feas_model, p_min)
    theta, value = optimize_acquisition(acqf, Xh.shape[1], seed=seed, bounds=bounds)
    t2 = time.perf_counter()
    mean, std = _predict(model, theta)
    rho = float(model.rho) if kind == "ar1" else None
    p_ok = None if feas_model is None else p_complete(feas_model, theta)
    return Proposal(theta, mean, std, value, rho, kind, t1 - t0, t2 - t1, p_ok)


def _completed_only(Xl, Yl, Xh, Yh, Gl, Gh):
    """J's data without the failed points (g ≥ 0) — HF failures stay while no HF lap completed
    (the fixed costs are then all J's model knows of the car)."""
    keep_l, keep_h = Gl.reshape(-1) < 0.0, Gh.reshape(-1) < 0.0
    if bool(keep_h.any()):
        Xh, Yh = Xh[keep_h], Yh[keep_h]
    return Xl[keep_l], Yl[keep_l], Xh, Yh


def _propose_from_lf(
    Xl: torch.Tensor, Yl: torch.Tensor, kind: str, seed: int, prior: str,
    feas: tuple[torch.Tensor, ...] | None = None, p_min: float = DEFAULT_P_MIN,
    bounds: np.ndarray | None = None,
) -> Proposal:
    if Xl.shape[0] == 0:
        raise ValueError("no data at all: a proposal needs the LF data set or some HF laps")
    t0 = time.perf_counter()
    lf_model = _lf_gp(Xl, Yl, seed, prior)
    t1 = time.perf_counter()
    acqf = posterior_mean_acquisition(lf_model)
    feas_model = None
    if feas is not None:
        feas_model = _lf_gp(feas[0], feas[1], seed, prior)
        acqf = FailureAware(acqf, feas_model, p_min, weigh=False)
    theta, _ = optimize_acquisition(acqf, Xl.shape[1], seed=seed, bounds=bounds)
    t2 = time.perf_counter()
    mean, std = _predict(lf_model, theta)
    p_ok = None if feas_model is None else p_complete(feas_model, theta)
    return Proposal(theta, mean, std, None, None, kind, t1 - t0, t2 - t1, p_ok)


def _lf_gp(X: torch.Tensor, Y: torch.Tensor, seed: int, prior: str):
    if prior == "paper":
        return fit_sfgp(X, Y, seed=seed, prior="paper")
    # the very LF GP that AR1 and NARGP build on (fitted once per process)
    return fit_sfgp_cached(X, Y, seed=0, restarts=1, noise_bounds=NOISE_BOUNDS, prior=prior)


def _predict(model: torch.nn.Module, theta: np.ndarray) -> tuple[float, float]:
    with torch.no_grad():
        post = model.posterior(torch.as_tensor(theta, dtype=torch.float64).reshape(1, -1))
    return float(post.mean.squeeze()), float(post.variance.clamp_min(0.0).sqrt().squeeze())
