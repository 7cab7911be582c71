"""Acquisition functions for minimising the lap cost, and the one optimiser over [0,1]^d.

- Improvement-based (stage 1 after IPV, and stage 2): LogEI (default, numerically robust) or EI
  (the paper's). The incumbent is the best OBSERVED HIGH-FIDELITY cost: LF data describe another
  system, so an LF value below every HF value must not raise the bar the HF model has to beat.
  Costs are minimised: BoTorch's ``maximize=False`` keeps original units and signs throughout.
- IPV: BoTorch's ``qNegIntegratedPosteriorVariance`` over a fixed scrambled-Sobol set of
  integration points, for learning the cost globally at the start of stage 1.
- Failure-aware LogEI (stage 2): LogEI of J plus log P(complete) from a feasibility model (see
  :mod:`tuner.feasibility`), with a steep penalty below ``p_min`` — a constrained LogEI that
  also keeps proposals out of regions the data say fail.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import gpytorch
import numpy as np
import torch
from botorch.acquisition import (
    AcquisitionFunction,
    ExpectedImprovement,
    LogExpectedImprovement,
    PosteriorMean,
    qNegIntegratedPosteriorVariance,
)
from botorch.models.model import Model
from botorch.optim import optimize_acqf
from botorch.utils.sampling import draw_sobol_samples, manual_seed
from torch import Tensor
from torch.special import log_ndtr

IMPROVEMENT_KINDS = ("logei", "ei")
DEFAULT_RAW_SAMPLES = 256
DEFAULT_RESTARTS = 6
DEFAULT_IPV_POINTS = 128  # integration points; 256 doubles the cost, same optimum (measured)


def hf_incumbent(Y_hf: np.ndarray | Tensor) -> float:
    """Best (lowest) observed HF cost — the only data EI/LogEI measure improvement against."""
    y = torch.as_tensor(np.asarray(Y_hf, dtype=np.float64) if not torch.is_tensor(Y_hf) else Y_hf)
    if y.numel() == 0:
        raise ValueError("EI/LogEI need at least one high-fidelity observation for the incumbent")
    return float(y.min())


def improvement_acquisition(
    model: Model, Y_hf: np.ndarray | Tensor, kind: str = "logei"
) -> AcquisitionFunction:
    """LogEI or EI for minimisation, incumbent = best HF cost (never LF data)."""
    best_f = hf_incumbent(Y_hf)
    if kind == "logei":
        return LogExpectedImprovement(model, best_f=best_f, maximize=False)
    if kind == "ei":
        return ExpectedImprovement(model, best_f=best_f, maximize=False)
    raise ValueError(f"unknown acquisition {kind!r}; choose one of {', '.join(IMPROVEMENT_KINDS)}")


class NegIntegratedPosteriorVariance(qNegIntegratedPosteriorVariance):
    """BoTorch's qNIPV with correct gradients.

    qNIPV conditions a fantasy model on the candidate X; GPyTorch detaches that model's test-time
    caches by default (``detach_test_caches``), which silently drops the caches' dependence on X
    and gives WRONG gradients (measured: autograd vs central differences differ in sign), so
    L-BFGS-B stops with "ABNORMAL" line searches and BoTorch retries from new starts.
    """

    def forward(self, X: Tensor) -> Tensor:
        with gpytorch.settings.detach_test_caches(False):
            return super().forward(X)


def ipv_acquisition(
    model: Model, d: int, *, n_points: int = DEFAULT_IPV_POINTS, seed: int = 0
) -> NegIntegratedPosteriorVariance:
    """Negative integrated posterior variance over ``n_points`` Sobol points of [0,1]^d."""
    bounds = unit_bounds(d)
    mc_points = draw_sobol_samples(bounds=bounds, n=n_points, q=1, seed=seed).squeeze(-2)
    return NegIntegratedPosteriorVariance(model, mc_points=mc_points)


def posterior_mean_acquisition(model: Model) -> PosteriorMean:
    """The model's mean as an acquisition to MINIMISE (for the LF-only first proposal)."""
    return PosteriorMean(model, maximize=False)


#: Slope of the penalty on log P(complete) below log p_min: a proposal at P = p_min/e loses 50
#: nats, more than any LogEI difference, so the maximiser stays where P ≥ p_min whenever it can,
#: and goes where P is largest when no point reaches p_min.
P_MIN_PENALTY = 50.0


class FailureAware(AcquisitionFunction):
    """``base(X)`` + log P(complete) − penalty·max(0, log p_min − log P(complete)).

    With LogEI as ``base`` this is failure-aware LogEI. ``feasibility`` is a model of
    g = log(limit usage) (a lap completes where g < 0), so P(complete) = Φ(−μ_g/σ_g). Where the
    feasibility model is sure a lap completes, log P ≈ 0 and this is ``base`` itself.
    ``weigh=False`` keeps only the p_min constraint (for a base not in log units, e.g. the
    LF-only first proposal's posterior mean).
    """

    def __init__(self, base: AcquisitionFunction, feasibility: Model | Sequence[Model],
                 p_min: float, weigh: bool = True) -> None:
        super().__init__(model=base.model)
        self.base, self.weigh = base, weigh
        self.feasibility = _as_models(feasibility)
        self.log_p_min = float(np.log(p_min))

    def log_p_complete(self, X: Tensor) -> Tensor:
        return min_log_p_complete(self.feasibility, X)

    def forward(self, X: Tensor) -> Tensor:
        log_p = self.log_p_complete(X)
        shortfall = torch.clamp(self.log_p_min - log_p, min=0.0)
        value = self.base(X) - P_MIN_PENALTY * shortfall
        return value + log_p if self.weigh else value


def _as_models(feasibility: Model | Sequence[Model]) -> list[Model]:
    return [feasibility] if isinstance(feasibility, Model) else list(feasibility)


def min_log_p_complete(models: Sequence[Model], X: Tensor) -> Tensor:
    """The smallest log P(complete) of the feasibility models (each must agree), one value per
    q = 1 batch."""
    return torch.stack([_log_p_complete(m, X) for m in models]).amin(dim=0)


def _log_p_complete(model: Model, X: Tensor) -> Tensor:
    """log Φ(−μ_g/σ_g) of a model of g = log(limit usage), one value per q = 1 batch."""
    post = model.posterior(X)
    mean = post.mean.squeeze(-1).squeeze(-1)
    std = post.variance.clamp_min(1e-12).sqrt().squeeze(-1).squeeze(-1)
    return log_ndtr(-mean / std)


def p_complete(feasibility: Model | Sequence[Model], theta: np.ndarray) -> float:
    """P(complete) at one θ under feasibility models of g = log(limit usage) (the smallest)."""
    x = torch.as_tensor(theta, dtype=torch.float64).reshape(1, 1, -1)
    with torch.no_grad():
        return float(min_log_p_complete(_as_models(feasibility), x).exp())


def unit_bounds(d: int) -> Tensor:
    return torch.stack([torch.zeros(d), torch.ones(d)]).to(torch.float64)


def optimize_acquisition(
    acqf: AcquisitionFunction,
    d: int,
    *,
    seed: int | None = None,
    raw_samples: int = DEFAULT_RAW_SAMPLES,
    num_restarts: int = DEFAULT_RESTARTS,
    bounds: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """Maximise ``acqf`` over [0,1]^d, or over the box ``bounds`` [2, d] inside it (the
    operator's envelope): returns (x [d], acquisition value) for q = 1.

    Multi-start L-BFGS-B from the best of ``raw_samples`` random points (BoTorch's
    ``optimize_acqf``). The random initialisation is seeded, so a fixed seed gives a fixed x.
    """
    box = unit_bounds(d) if bounds is None else search_bounds(bounds, d)
    with manual_seed(0 if seed is None else int(seed)), warnings.catch_warnings():
        # BoTorch restarts an L-BFGS-B run that ended ABNORMAL itself and keeps the best point
        # either way; its five-line warning about it only alarmed the operator's console
        warnings.filterwarnings("ignore", message="Optimization failed", category=RuntimeWarning)
        x, value = optimize_acqf(
            acqf,
            bounds=box,
            q=1,
            num_restarts=num_restarts,
            raw_samples=raw_samples,
        )
    theta = x.detach().squeeze(0)
    theta = torch.minimum(torch.maximum(theta, box[0]), box[1]).numpy().astype(np.float64)
    return theta, float(value)


def search_bounds(bounds: np.ndarray, d: int) -> Tensor:
    """A search box [2, d] inside [0,1]^d as a tensor; ValueError if it is not one."""
    b = np.asarray(bounds, dtype=np.float64)
    if b.shape != (2, d) or not np.all(np.isfinite(b)):
        raise ValueError(f"search bounds must be a finite [2, {d}] array (lower, upper)")
    if np.any(b[0] < 0.0) or np.any(b[1] > 1.0) or np.any(b[0] > b[1]):
        raise ValueError("search bounds must satisfy 0 ≤ lower ≤ upper ≤ 1 in every θ")
    return torch.as_tensor(b)
