"""AR1's HF-stage objective: its value is the restricted likelihood, its gradient is its gradient.

The fit trusts both (L-BFGS-B with ``jac=True``), so a wrong term in the hand-written gradient
would not fail loudly: it would stop the fit at a point that is not the optimum.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from tuner.models.hf_stage_likelihood import HFStageLikelihood

RHO, VARIANCE, LENGTHSCALE = (1.0, 0.5), (3.0, 54.0), (2.3, 1.7)
NOISE_BOUNDS, JITTER = (1e-6, 0.1), 1e-8


def _case(n: int, d: int, trend: bool, seed: int):
    rng = np.random.default_rng(seed)
    X = rng.random((n, d))
    A = rng.standard_normal((n, n))
    cov = 0.05 * A @ A.T / n  # an LF posterior covariance: any PSD matrix
    mu = np.sin(3.0 * X).sum(-1)
    y = 1.3 * mu + 0.2 * X[:, 0] + 0.05 * rng.standard_normal(n)
    like = HFStageLikelihood(X, y, mu, cov, trend=trend, rho_prior=RHO, variance_prior=VARIANCE,
                             lengthscale_prior=LENGTHSCALE, noise_bounds=NOISE_BOUNDS, jitter=JITTER)
    p = np.concatenate([[1.1, math.log(0.05)], rng.normal(-0.5, 0.4, d), [0.3]])
    return like, X, p


def _negative_log_priors(p: np.ndarray, d: int) -> float:
    log_ls = p[2 : 2 + d]
    return (
        0.5 * ((p[0] - RHO[0]) / RHO[1]) ** 2
        - (VARIANCE[0] - 1.0) * p[1] + VARIANCE[1] * math.exp(p[1])
        + float((log_ls + (log_ls - LENGTHSCALE[0]) ** 2 / (2 * LENGTHSCALE[1] ** 2)).sum())
    )


def _matern52(X: np.ndarray, ls: np.ndarray) -> np.ndarray:
    r = np.sqrt((((X[:, None, :] - X[None, :, :]) / ls) ** 2).sum(-1))
    return (1 + math.sqrt(5) * r + 5 * r**2 / 3) * np.exp(-math.sqrt(5) * r)


@pytest.mark.parametrize("trend", [False, True])
def test_the_value_is_the_marginal_likelihood_under_a_vague_prior_on_the_mean(trend: bool) -> None:
    # β integrated out under a flat prior is the limit of a N(0, c·I) prior as c → ∞:
    # −log N(a; 0, V + c·HHᵀ) − (p/2)·log c − (n/2)·log 2π, here the dense, textbook way.
    like, X, p = _case(12, 3, trend, seed=1)
    rho, s2, ls, noise = like.unpack(p)
    V = rho**2 * like.cov + s2 * _matern52(X, ls) + (noise + JITTER) * np.eye(12)
    H = np.hstack([np.ones((12, 1)), X]) if trend else np.ones((12, 1))
    c = 1e7
    dense = (
        -multivariate_normal(np.zeros(12), V + c * H @ H.T).logpdf(like.y - rho * like.mu)
        - 0.5 * H.shape[1] * math.log(c)
        - 0.5 * 12 * math.log(2 * math.pi)
    )
    value, _, beta, profile = like.evaluate(p)
    assert value - _negative_log_priors(p, 3) == pytest.approx(dense, abs=1e-4)
    # β̂ is generalised least squares of a on H, and the profile is −log N(a; Hβ̂, V) + priors
    a = like.y - rho * like.mu
    Vi = np.linalg.inv(V)
    assert beta == pytest.approx(np.linalg.solve(H.T @ Vi @ H, H.T @ Vi @ a), rel=1e-8)
    at_beta = -multivariate_normal(H @ beta, V).logpdf(a) - 0.5 * 12 * math.log(2 * math.pi)
    assert profile - _negative_log_priors(p, 3) == pytest.approx(at_beta, abs=1e-8)


@pytest.mark.parametrize("trend", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_gradient_is_the_values_gradient(trend: bool, seed: int) -> None:
    like, _, p = _case(15, 4, trend, seed)
    _, grad = like(p)
    numeric = np.array([
        (like.evaluate(p + h)[0] - like.evaluate(p - h)[0]) / 2e-6
        for h in np.eye(len(p)) * 1e-6
    ])
    assert grad == pytest.approx(numeric, rel=1e-5, abs=1e-6)


def test_a_matrix_that_is_not_positive_definite_raises_rather_than_returning_a_value() -> None:
    like, _, p = _case(6, 2, False, seed=0)
    like.cov = -10.0 * np.eye(6)  # ρ²Σ makes V indefinite
    with pytest.raises(np.linalg.LinAlgError):
        like(p)
