"""Acquisitions: the HF-only incumbent, EI/LogEI for minimisation, IPV gradients and behaviour."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import norm

from tuner.acquisition import (
    improvement_acquisition,
    ipv_acquisition,
    optimize_acquisition,
)
from tuner.models import fit_model
from tuner.models.sfgp import fit_sfgp

torch.set_num_threads(1)


def _bowl(X: np.ndarray, centre: float) -> np.ndarray:
    return ((X - centre) ** 2).sum(-1)


@pytest.fixture(scope="module")
def ar1_with_lower_lf():
    """AR1 where every LF cost is below every HF cost (the LF system is 'easier')."""
    rng = np.random.default_rng(0)
    X_lf, X_hf = rng.random((20, 2)), rng.random((6, 2))
    Y_lf = _bowl(X_lf, 0.4) - 2.0  # in [-2, -0.8]
    Y_hf = _bowl(X_hf, 0.5) + 0.5  # in [0.5, 1.0]
    assert Y_lf.max() < Y_hf.min()
    return fit_model("ar1", X_lf, Y_lf, X_hf, Y_hf, seed=0), Y_lf, Y_hf


@pytest.mark.filterwarnings("ignore::botorch.exceptions.warnings.NumericsWarning")  # EI on purpose
@pytest.mark.parametrize("kind", ["ei", "logei"])
def test_incumbent_is_best_hf_cost_and_ignores_lower_lf_data(ar1_with_lower_lf, kind) -> None:
    model, Y_lf, Y_hf = ar1_with_lower_lf
    acqf = improvement_acquisition(model, Y_hf, kind)
    assert float(acqf.best_f) == pytest.approx(Y_hf.min())
    assert float(acqf.best_f) > Y_lf.min() + 1.0  # an incumbent from pooled data would be < −1

    # The value is EI for MINIMISATION against the HF incumbent, from the HF posterior.
    X = torch.tensor([[[0.5, 0.5]], [[0.6, 0.35]]], dtype=torch.float64)
    with torch.no_grad():
        post = model.posterior(X)
        mu, sd = post.mean.squeeze().numpy(), post.variance.sqrt().squeeze().numpy()
        value = acqf(X).numpy()
    z = (Y_hf.min() - mu) / sd
    ei = (Y_hf.min() - mu) * norm.cdf(z) + sd * norm.pdf(z)
    assert (ei > 1e-6).all()  # points where EI is informative, not a tail underflow
    expected = np.log(ei) if kind == "logei" else ei
    np.testing.assert_allclose(value, expected, rtol=1e-5)


def test_improvement_needs_hf_data_and_a_known_kind(ar1_with_lower_lf) -> None:
    model, _, Y_hf = ar1_with_lower_lf
    with pytest.raises(ValueError, match="high-fidelity"):
        improvement_acquisition(model, np.array([]), "logei")
    with pytest.raises(ValueError, match="unknown acquisition"):
        improvement_acquisition(model, Y_hf, "ucb")


@pytest.fixture(scope="module")
def clustered_sfgp():
    """A GP whose data sit in the corner [0, 0.3]^2 of the unit square."""
    X = np.random.default_rng(1).random((12, 2)) * 0.3
    return fit_sfgp(X, _bowl(X, 0.1), seed=0), X


def test_ipv_gradient_matches_finite_differences(clustered_sfgp) -> None:
    model, _ = clustered_sfgp
    acqf = ipv_acquisition(model, 2, n_points=64)
    x = torch.tensor([[[0.45, 0.35]]], dtype=torch.float64, requires_grad=True)
    acqf(x).sum().backward()
    eps = 1e-6
    fd = []
    for i in range(2):
        e = torch.zeros_like(x)
        e[..., i] = eps
        with torch.no_grad():
            fd.append(float((acqf(x + e) - acqf(x - e)) / (2 * eps)))
    np.testing.assert_allclose(x.grad.squeeze().numpy(), fd, rtol=1e-4, atol=1e-9)


def test_ipv_picks_a_point_away_from_the_data(clustered_sfgp) -> None:
    model, X = clustered_sfgp
    theta, value = optimize_acquisition(ipv_acquisition(model, 2), 2, seed=0)
    assert np.all((theta >= 0) & (theta <= 1))
    assert np.min(np.linalg.norm(X - theta, axis=1)) > 0.2
    assert value < 0  # a negative integrated variance
    assert math.isfinite(value)


def test_optimize_acquisition_is_deterministic_for_a_seed(clustered_sfgp) -> None:
    model, X = clustered_sfgp
    acqf = improvement_acquisition(model, _bowl(X, 0.1), "logei")
    a, va = optimize_acquisition(acqf, 2, seed=5)
    b, vb = optimize_acquisition(acqf, 2, seed=5)
    np.testing.assert_array_equal(a, b)
    assert va == vb
