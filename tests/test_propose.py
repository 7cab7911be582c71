"""The stage-2 proposal step: first (LF-only) proposal, then reproducible proposals per model."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import qmc

from tuner.propose import propose_next

torch.set_num_threads(1)
LF_OPT = np.array([0.3, 0.7])
HF_OPT = np.array([0.4, 0.6])


def lf_cost(X: np.ndarray) -> np.ndarray:
    return 0.1 + ((X - LF_OPT) ** 2).sum(-1)


def hf_cost(X: np.ndarray) -> np.ndarray:
    return 0.12 + 1.1 * ((X - HF_OPT) ** 2).sum(-1)


X_LF = qmc.Sobol(2, scramble=True, seed=0).random(32)
Y_LF = lf_cost(X_LF)


@pytest.mark.parametrize("kind", ["ar1", "sfgp", "nargp"])
def test_first_proposal_minimises_the_lf_mean(kind: str) -> None:
    p = propose_next(X_LF, Y_LF, np.zeros((0, 2)), np.zeros(0), kind=kind, seed=0)
    assert np.linalg.norm(p.theta - LF_OPT) < 0.03
    assert p.mean == pytest.approx(0.1, abs=0.01)
    assert p.acq_value is None and p.rho is None and p.kind == kind
    assert p.std >= 0 and p.fit_seconds > 0 and p.acq_seconds > 0


@pytest.mark.parametrize("kind", ["ar1", "sfgp", "nargp"])
def test_later_proposals_are_in_bounds_and_reproducible(kind: str) -> None:
    X_hf = np.array([[0.3, 0.7], [0.8, 0.2], [0.5, 0.5], [0.1, 0.1]])
    args = (X_LF, Y_LF, X_hf, hf_cost(X_hf))
    a = propose_next(*args, kind=kind, seed=1)
    b = propose_next(*args, kind=kind, seed=1)
    assert a.theta.shape == (2,) and np.all((a.theta >= 0) & (a.theta <= 1))
    np.testing.assert_array_equal(a.theta, b.theta)
    assert a.acq_value == b.acq_value and np.isfinite(a.acq_value)
    assert np.isfinite(a.mean) and a.std > 0
    assert (a.rho is not None) == (kind == "ar1")


def test_ar1_proposal_moves_toward_the_hf_optimum() -> None:
    # The HF optimum is shifted from the LF one; eight spread HF laps should pull AR1 there.
    X_hf = qmc.Sobol(2, scramble=True, seed=6).random(8)
    p = propose_next(X_LF, Y_LF, X_hf, hf_cost(X_hf), kind="ar1", seed=0)
    assert np.linalg.norm(p.theta - HF_OPT) < 0.5 * np.linalg.norm(LF_OPT - HF_OPT)
    assert p.rho > 0.3  # the fidelities are positively related (true ρ = 1.1)


def test_propose_rejects_unusable_requests() -> None:
    with pytest.raises(ValueError, match="unknown model kind"):
        propose_next(X_LF, Y_LF, np.zeros((0, 2)), np.zeros(0), kind="gp")
    with pytest.raises(ValueError, match="no data at all"):
        propose_next(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)), np.zeros(0))
    with pytest.raises(ValueError, match="columns"):
        propose_next(X_LF, Y_LF, np.array([[0.5, 0.5, 0.5]]), np.array([0.2]))


def _lf_6d(X: np.ndarray) -> np.ndarray:
    """Two basins in 6-D; the deeper one at 0.7 is the LF optimum."""
    deep = ((X - 0.7) ** 2).sum(-1)
    shallow = ((X - 0.2) ** 2).sum(-1)
    return 0.3 - 0.2 * np.exp(-deep / 0.15) - 0.1 * np.exp(-shallow / 0.1)


@pytest.mark.parametrize("prior", ["auto", "paper"])
def test_first_proposal_without_hf_data_lies_in_the_lf_models_best_region(prior: str) -> None:
    # The paper's first query: no HF data, so θ comes from the LF data alone.
    X_lf = qmc.Sobol(6, scramble=True, seed=3).random(64)
    p = propose_next(X_lf, _lf_6d(X_lf), np.zeros((0, 6)), np.zeros(0), seed=0, prior=prior)
    X_rand = np.random.default_rng(0).random((4000, 6))
    from tuner.models.sfgp import fit_sfgp

    lf_model = fit_sfgp(X_lf, _lf_6d(X_lf), seed=0, prior=prior)
    with torch.no_grad():
        mean = lf_model.posterior(torch.tensor(X_rand)).mean.squeeze(-1).numpy()
    assert p.mean <= np.quantile(mean, 0.01)  # in the LF model's best 1 %
    assert _lf_6d(p.theta[None])[0] <= np.quantile(_lf_6d(X_rand), 0.01)  # and truly good
    assert np.linalg.norm(p.theta - 0.7) < 0.35  # the deep basin (the shallow one is 1.2 away)
