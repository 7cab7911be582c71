"""Acquisition functions for minimising the lap cost, and the one optimiser over [0,1]^d.

- Improvement-based (stage 1 after IPV, and stage 2): LogEI (default, numerically robust) or EI
  (the paper's). The incumbent is the best OBSERVED HIGH-FIDELITY cost: LF data describe another
  system, so an LF value below every HF value must not raise the bar the HF model has to beat.
  Costs are minimised: BoTorch's ``maximize=False`` keeps original units and signs throughout.
- IPV: BoTorch's ``qNegIntegratedPosteriorVariance`` over a fixed scrambled-Sobol set of
  integration points, for learning the cost globally at the start of stage 1.
"""

from __future__ import annotations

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


def unit_bounds(d: int) -> Tensor:
    return torch.stack([torch.zeros(d), torch.ones(d)]).to(torch.float64)


def optimize_acquisition(
    acqf: AcquisitionFunction,
    d: int,
    *,
    seed: int | None = None,
    raw_samples: int = DEFAULT_RAW_SAMPLES,
    num_restarts: int = DEFAULT_RESTARTS,
) -> tuple[np.ndarray, float]:
    """Maximise ``acqf`` over [0,1]^d (q = 1): returns (x [d], acquisition value).

    Multi-start L-BFGS-B from the best of ``raw_samples`` random points (BoTorch's
    ``optimize_acqf``). The random initialisation is seeded, so a fixed seed gives a fixed x.
    """
    with manual_seed(0 if seed is None else int(seed)):
        x, value = optimize_acqf(
            acqf,
            bounds=unit_bounds(d),
            q=1,
            num_restarts=num_restarts,
            raw_samples=raw_samples,
        )
    theta = x.detach().squeeze(0).clamp(0.0, 1.0).numpy().astype(np.float64)
    return theta, float(value)
