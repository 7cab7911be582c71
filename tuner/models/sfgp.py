"""Single-fidelity GP: the SFGP-BO baseline of the paper, and the stage-1 surrogate.

A BoTorch ``SingleTaskGP`` with a scaled Matérn-5/2 ARD kernel, Gamma(3, 6) lengthscale priors,
standardised outputs (``Standardize``; the posterior comes back in original units) and a noise
variance boxed into ``noise_bounds`` on the standardised scale (see ``tuner.models._common``).
"""

from __future__ import annotations

import numpy as np
import torch
from botorch.models import SingleTaskGP
from botorch.models.transforms.outcome import Standardize
from gpytorch.likelihoods import GaussianLikelihood

from tuner.models._common import (
    DEFAULT_MAXITER,
    NOISE_BOUNDS,
    as_inputs,
    as_targets,
    fit_with_restarts,
    matern_ard,
    noise_interval,
    sample_lengthscales,
    scaled,
)


def build_sfgp(
    X: torch.Tensor, Y: torch.Tensor, *, noise_bounds: tuple[float, float] = NOISE_BOUNDS
) -> SingleTaskGP:
    """An unfitted SFGP on float64 tensors X [n, d] in [0,1], Y [n, 1] (original units)."""
    d = X.shape[-1]
    likelihood = GaussianLikelihood(noise_constraint=noise_interval(noise_bounds)).to(X)
    return SingleTaskGP(
        X,
        Y,
        likelihood=likelihood,
        covar_module=scaled(matern_ard(d)),
        outcome_transform=Standardize(m=1),
    )


def fit_sfgp(
    X: np.ndarray | torch.Tensor,
    Y: np.ndarray | torch.Tensor,
    *,
    seed: int | None = None,
    restarts: int = 2,
    noise_bounds: tuple[float, float] = NOISE_BOUNDS,
    maxiter: int = DEFAULT_MAXITER,
) -> SingleTaskGP:
    """Fit an SFGP by type-II maximum likelihood (MAP with the priors), best of ``restarts``."""
    Xt = as_inputs(X, "X")
    if Xt.shape[0] == 0:
        raise ValueError("an SFGP needs at least one observation")
    Yt = as_targets(Y, "Y", Xt.shape[0])
    model = build_sfgp(Xt, Yt, noise_bounds=noise_bounds)
    base = model.covar_module.base_kernel
    fit_with_restarts(
        model,
        lambda g: sample_lengthscales(base, g),
        restarts=restarts,
        seed=seed,
        maxiter=maxiter,
    )
    return model
