"""Single-fidelity GP: the SFGP-BO baseline of the paper, and the stage-1 surrogate.

A BoTorch ``SingleTaskGP`` with a scaled Matérn-5/2 ARD kernel, the lengthscale prior of the
``prior`` set (default "auto", the dimension-scaled one; "paper": Gamma(3, 6); see ``_common``),
standardised outputs (``Standardize``; the posterior comes back in original units) and a noise
variance boxed into ``noise_bounds`` on the standardised scale (see ``tuner.models._common``).
"""

from __future__ import annotations

import copy
from collections import OrderedDict

import numpy as np
import torch
from botorch.models import SingleTaskGP
from botorch.models.transforms.outcome import Standardize
from gpytorch.likelihoods import GaussianLikelihood

from tuner.models._common import (
    DEFAULT_MAXITER,
    DEFAULT_PRIOR,
    NOISE_BOUNDS,
    as_inputs,
    as_targets,
    fit_with_restarts,
    lengthscale_prior_for,
    matern_ard,
    noise_interval,
    sample_lengthscales,
    scaled,
)


def build_sfgp(
    X: torch.Tensor,
    Y: torch.Tensor,
    *,
    noise_bounds: tuple[float, float] = NOISE_BOUNDS,
    prior: str = DEFAULT_PRIOR,
) -> SingleTaskGP:
    """An unfitted SFGP on float64 tensors X [n, d] in [0,1], Y [n, 1] (original units)."""
    d = X.shape[-1]
    likelihood = GaussianLikelihood(noise_constraint=noise_interval(noise_bounds)).to(X)
    return SingleTaskGP(
        X,
        Y,
        likelihood=likelihood,
        covar_module=scaled(matern_ard(d, lengthscale_prior=lengthscale_prior_for(prior, d))),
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
    prior: str = DEFAULT_PRIOR,
) -> SingleTaskGP:
    """Fit an SFGP by type-II maximum likelihood (MAP with the priors), best of ``restarts``.

    One observation identifies no hyperparameter: its likelihood only rewards shrinking the
    signal variance, down to a prediction of that value ± 1e-5 everywhere, under which every
    next proposal looks alike. So with one point the model keeps the prior's modes, signal
    variance 1 on BoTorch's scale for a single output (``Standardize`` divides by 1): that
    value, sure only near the point, as BoTorch's default ``SingleTaskGP`` has it (std 0.99
    away from the point, measured). A session meets this at its second lap when it has no
    baselines (``model_kind="sfgp"``, or the failure-aware guard on the car's laps); the
    benchmarks never fit one point (stage 1 and the regret trials start from ≥ 2).
    """
    Xt = as_inputs(X, "X")
    if Xt.shape[0] == 0:
        raise ValueError("an SFGP needs at least one observation")
    Yt = as_targets(Y, "Y", Xt.shape[0])
    model = build_sfgp(Xt, Yt, noise_bounds=noise_bounds, prior=prior)
    if Xt.shape[0] == 1:
        model.eval()
        return model
    base = model.covar_module.base_kernel
    fit_with_restarts(
        model,
        lambda g: sample_lengthscales(base, g),
        restarts=restarts,
        seed=seed,
        maxiter=maxiter,
    )
    return model


_LF_CACHE: OrderedDict[tuple, dict] = OrderedDict()
_LF_CACHE_SIZE = 8


def fit_sfgp_cached(X: torch.Tensor, Y: torch.Tensor, **kwargs) -> SingleTaskGP:
    """``fit_sfgp`` with its fitted hyperparameters memoised on (data, options).

    The LF GP of AR1 and NARGP is the same for every proposal of a session (the LF set is fixed in
    stage 2), so it is fitted once per process and rebuilt from its state afterwards. Rebuilding
    gives a fresh model object (nothing fitted is shared between callers).
    """
    Xt, Yt = as_inputs(X, "X"), None
    Yt = as_targets(Y, "Y", Xt.shape[0])
    key = (Xt.numpy().tobytes(), Yt.numpy().tobytes(), Xt.shape, tuple(sorted(kwargs.items())))
    state = _LF_CACHE.get(key)
    if state is None:
        model = fit_sfgp(Xt, Yt, **kwargs)
        _LF_CACHE[key] = copy.deepcopy(model.state_dict())
        while len(_LF_CACHE) > _LF_CACHE_SIZE:
            _LF_CACHE.popitem(last=False)
        return model
    _LF_CACHE.move_to_end(key)
    opts = {k: v for k, v in kwargs.items() if k in ("noise_bounds", "prior")}
    model = build_sfgp(Xt, Yt, **opts)
    model.load_state_dict(state)
    model.eval()
    return model
