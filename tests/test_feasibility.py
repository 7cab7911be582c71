"""Failure-aware proposals: the envelope is respected, known failures are avoided, and with
nothing to fear the proposal is plain LogEI's."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import qmc

from dbc.lap_contract import FAIL_E_PSI, FAIL_E_Y, limit_usage
from tuner.feasibility import (
    FAILED_USAGE,
    UNKNOWN_PEAK_USAGE,
    check_p_min,
    feasibility_target,
)
from tuner.propose import propose_next

FAIL_X0 = 0.6  # laps fail where x0 > FAIL_X0


def cost(X: np.ndarray, shift: float = 0.0) -> np.ndarray:
    """J with its minimum at (0.85, 0.5): inside the failing region."""
    return 0.1 + (X[:, 0] - 0.85) ** 2 + (X[:, 1] - 0.5 - shift) ** 2


def peak(X: np.ndarray) -> np.ndarray:
    """max |e_y|: grows with x0 and crosses the 3 m limit at x0 = FAIL_X0."""
    return 3.0 * (0.2 + 0.8 * X[:, 0] / FAIL_X0)


def data(n_lf: int = 32, n_hf: int = 6, seed: int = 0):
    X_lf = qmc.Sobol(2, scramble=True, seed=seed).random(n_lf)
    X_hf = np.random.default_rng(seed).random((n_hf, 2)) * [FAIL_X0, 1.0]  # HF laps so far: safe
    X_hf = np.vstack([X_hf, [[0.8, 0.5], [0.9, 0.4]]])  # …and two that failed near J's optimum
    out = []
    for X, shift in ((X_lf, 0.0), (X_hf, 0.02)):
        e = peak(X)
        done = e <= 3.0
        out += [X, cost(X, shift), feasibility_target(e, done, fail_e_y=3.0), done]
    return out


def test_feasibility_target_marks_failures_and_clips():
    g = feasibility_target([0.3, 2.9, 3.4, float("nan")], [True, True, False, False], fail_e_y=3.0)
    assert g[0] == pytest.approx(np.log(0.1)) and g[1] < 0
    assert g[2] == g[3] == pytest.approx(np.log(FAILED_USAGE))
    unknown = feasibility_target([None, float("nan")], [True, True], fail_e_y=3.0)
    np.testing.assert_allclose(unknown, np.log(UNKNOWN_PEAK_USAGE))  # told without a peak
    with pytest.raises(ValueError):
        check_p_min(1.0)


def test_the_usage_is_the_larger_share_of_either_limit():
    """A lap fails on |e_y| > 3 m or |e_ψ| > 0.12 rad: its usage is the share of the limit it came
    nearer to; an unknown |e_ψ| peak (None, NaN, or none given) leaves the |e_y| share alone."""
    # 0.3 m is 10 % of the 3 m limit, 0.09 rad 75 % of the heading limit: g from e_ψ
    assert limit_usage(0.3, 0.09) == pytest.approx(0.75)
    assert limit_usage(2.4, 0.06) == pytest.approx(0.8)  # here the 3 m limit is the nearer one
    assert limit_usage(0.3, None) == limit_usage(0.3, float("nan")) == pytest.approx(0.1)
    g = feasibility_target([0.3, 2.4, 0.3, 0.3, 0.3, 0.3],
                           [True, True, True, True, True, False],
                           [0.09, 0.06, 0.15, None, float("nan"), 0.01])
    np.testing.assert_allclose(g, np.log([0.75, 0.8, 0.15 / FAIL_E_PSI, 0.1, 0.1, FAILED_USAGE]))
    assert g[0] > np.log(0.3 / FAIL_E_Y) and g[2] > 0  # beyond the heading limit: fails
    # no e_ψ peaks at all (an old LF file or session): the |e_y| share, as before
    np.testing.assert_allclose(feasibility_target([0.3, 2.4], [True, True]), np.log([0.1, 0.8]))
    np.testing.assert_allclose(feasibility_target(np.array([0.3]), [True], np.array([np.nan])),
                               np.log([0.1]))
    # an unknown |e_y| peak counts as halfway to its limit, or more if the e_ψ peak says so
    np.testing.assert_allclose(feasibility_target([None, None], [True, True], [0.03, 0.09]),
                               np.log([UNKNOWN_PEAK_USAGE, 0.75]))
    # the limits are the caller's to set
    assert feasibility_target([0.3], [True], [0.09], fail_e_y=0.6, fail_e_psi=0.3)[0] == \
        pytest.approx(np.log(0.5))
    with pytest.raises(ValueError, match="max_abs_e_psi"):
        feasibility_target([0.3, 0.3], [True, True], [0.09])


def test_a_region_known_to_fail_is_not_proposed():
    X_lf, Y_lf, G_lf, _, X_hf, Y_hf, G_hf, done_hf = data()
    p_min = 0.8
    # J modelled on completed laps only: J's own data say nothing about the failures, so plain
    # LogEI on the same J data goes where J is best — into the failing region
    plain = propose_next(X_lf[G_lf < 0], Y_lf[G_lf < 0], X_hf[done_hf], Y_hf[done_hf], seed=0)
    assert plain.theta[0] > FAIL_X0
    aware = propose_next(X_lf, Y_lf, X_hf, Y_hf, G_lf=G_lf, G_hf=G_hf, p_min=p_min,
                         j_data="completed", seed=0)
    assert aware.theta[0] <= FAIL_X0 + 0.02, aware.theta
    assert aware.p_complete is not None and aware.p_complete >= p_min
    # the first proposal (no HF lap yet) keeps to P_LF(complete) >= p_min too
    first = propose_next(X_lf, Y_lf, X_hf[:0], Y_hf[:0], G_lf=G_lf, G_hf=G_hf[:0],
                         p_min=p_min, j_data="completed", seed=0)
    assert first.theta[0] <= FAIL_X0 + 0.02 and first.p_complete >= p_min


@pytest.mark.parametrize("aware", [False, True])
def test_every_proposal_lies_inside_a_narrowed_envelope(aware):
    X_lf, Y_lf, G_lf, _, X_hf, Y_hf, G_hf, _ = data()
    bounds = np.array([[0.1, 0.6], [0.3, 0.9]])  # [lower, upper] per θ: J's optimum is outside
    for seed in range(3):
        fa = {"G_lf": G_lf, "G_hf": G_hf} if aware else {}
        for n_hf in (0, len(Y_hf)):
            p = propose_next(X_lf, Y_lf, X_hf[:n_hf], Y_hf[:n_hf], seed=seed, bounds=bounds,
                             **({k: (v[:n_hf] if k == "G_hf" else v) for k, v in fa.items()}))
            assert np.all(p.theta >= bounds[0]) and np.all(p.theta <= bounds[1]), p.theta
    with pytest.raises(ValueError):
        propose_next(X_lf, Y_lf, X_hf, Y_hf, bounds=np.array([[0.5, 0.0], [0.4, 1.0]]))


def test_with_nothing_to_fear_the_proposal_is_plain_logei():
    X_lf, Y_lf, _, _, X_hf, Y_hf, _, _ = data()
    safe_lf = np.full(len(Y_lf), np.log(0.05))  # every lap far inside the limit
    safe_hf = np.full(len(Y_hf), np.log(0.05))
    plain = propose_next(X_lf, Y_lf, X_hf, Y_hf, seed=3)
    aware = propose_next(X_lf, Y_lf, X_hf, Y_hf, G_lf=safe_lf, G_hf=safe_hf, seed=3)
    assert aware.p_complete > 0.999
    np.testing.assert_allclose(aware.theta, plain.theta, atol=1e-3)
