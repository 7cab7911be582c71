"""GP models: AR1 against its closed form, ρ recovery, accuracy vs SFGP, NARGP uncertainty."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import qmc, spearmanr

from tuner.models import fit_model
from tuner.models._common import DELTA_VARIANCE_PRIOR, gamma_mode
from tuner.models.ar1 import (
    AR1GP,
    DELTA_VARIANCE_FLOOR,
    FidelityConstantMean,
    RawZeroMean,
    empirical_delta_variance_prior,
)
from tuner.testfunctions import BOREHOLE, CURRIN, FORRESTER, PARK

torch.set_num_threads(1)


def _matern52(A: np.ndarray, B: np.ndarray, ls: np.ndarray, var: float) -> np.ndarray:
    r = np.sqrt((((A[:, None, :] - B[None, :, :]) / ls) ** 2).sum(-1))
    return var * (1 + np.sqrt(5) * r + 5 * r**2 / 3) * np.exp(-np.sqrt(5) * r)


def test_ar1_posterior_equals_closed_form_for_fixed_hyperparameters() -> None:
    rng = np.random.default_rng(3)
    X_lf, X_hf, X_star = rng.random((5, 2)), rng.random((3, 2)), rng.random((4, 2))
    Y_lf, Y_hf = rng.normal(size=5) * 2 + 1, rng.normal(size=3) * 3 - 2
    ls = np.array([[0.3, 0.7], [0.5, 0.2]])  # rows: LF kernel, δ kernel
    out_lf, out_d, rho, noise, consts = (
        1.3,
        0.4,
        -0.7,
        np.array([1e-4, 5e-5]),
        np.array([0.2, -0.3]),
    )

    model = AR1GP(
        torch.tensor(X_lf),
        torch.tensor(Y_lf)[:, None],
        torch.tensor(X_hf),
        torch.tensor(Y_hf)[:, None],
    )
    model.covar_module.lengthscales = torch.tensor(ls)
    model.covar_module.outputscales = torch.tensor([out_lf, out_d])
    model.covar_module.rho.data.fill_(rho)
    model.likelihood.noise_covar.noise = torch.tensor(noise)
    model.mean_module.constants.data = torch.tensor(consts)
    model.eval()
    with torch.no_grad():
        post = model.posterior(torch.tensor(X_star))
        mean, cov = post.mean.squeeze(-1).numpy(), post.distribution.covariance_matrix.numpy()

    # Closed form on the pooled-standardised scale, then back to original units.
    y_all = np.concatenate([Y_lf, Y_hf])
    centre, scale = y_all.mean(), y_all.std(ddof=1)
    y = (y_all - centre) / scale
    kl = lambda a, b: _matern52(a, b, ls[0], out_lf)
    kd = lambda a, b: _matern52(a, b, ls[1], out_d)
    K = np.block(
        [
            [kl(X_lf, X_lf) + noise[0] * np.eye(5), rho * kl(X_lf, X_hf)],
            [rho * kl(X_hf, X_lf), rho**2 * kl(X_hf, X_hf) + kd(X_hf, X_hf) + noise[1] * np.eye(3)],
        ]
    )
    m = np.concatenate([np.full(5, consts[0]), np.full(3, consts[1])])
    k_star = np.hstack([rho * kl(X_star, X_lf), rho**2 * kl(X_star, X_hf) + kd(X_star, X_hf)])
    prior = rho**2 * kl(X_star, X_star) + kd(X_star, X_star)
    mean_ref = consts[1] + k_star @ np.linalg.solve(K, y - m)
    cov_ref = prior - k_star @ np.linalg.solve(K, k_star.T)

    np.testing.assert_allclose(mean, centre + scale * mean_ref, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(cov, scale**2 * cov_ref, rtol=1e-6, atol=1e-9)


def test_ar1_recovers_rho_two_on_forrester() -> None:
    # With A = 0.5 the HF is 2·LF − 20(x − 0.5) + 10: exactly AR1 with ρ = 2 and a linear δ.
    X_lf = np.linspace(0, 1, 20)[:, None]
    X_hf = np.linspace(0.03, 0.97, 8)[:, None]  # not nested in the LF design
    model = fit_model("ar1", X_lf, FORRESTER.low(X_lf), X_hf, FORRESTER.high(X_hf), seed=0)
    assert model.rho == pytest.approx(2.0, abs=0.15)


@pytest.mark.filterwarnings("ignore:The balance properties:UserWarning")
@pytest.mark.parametrize(
    ("function", "n_lf", "n_hf"), [(CURRIN, 12, 5), (PARK, 30, 5), (BOREHOLE, 60, 5)]
)
def test_multi_fidelity_models_predict_held_out_hf_better_than_sfgp(function, n_lf, n_hf) -> None:
    d = function.d
    X_lf = qmc.Sobol(d, scramble=True, seed=1).random(n_lf)
    X_hf = qmc.Sobol(d, scramble=True, seed=2).random(n_hf)
    X_test = np.random.default_rng(3).random((200, d))
    y_test = function.high(X_test)
    rmse = {}
    for kind in ("sfgp", "ar1", "nargp"):
        model = fit_model(kind, X_lf, function.low(X_lf), X_hf, function.high(X_hf), seed=0)
        with torch.no_grad():
            pred = model.posterior(torch.tensor(X_test)).mean.squeeze(-1).numpy()
        rmse[kind] = float(np.sqrt(np.mean((pred - y_test) ** 2)))
    assert rmse["ar1"] < rmse["sfgp"] and rmse["nargp"] < rmse["sfgp"], rmse


def test_nargp_variance_grows_where_lf_data_are_missing() -> None:
    X_hf = np.array([0.0, 0.2, 0.45, 0.75, 1.0])[:, None]
    dense = np.linspace(0, 1, 25)[:, None]
    sparse = dense[(dense[:, 0] < 0.5) | (dense[:, 0] > 0.98)]  # no LF data around x = 0.75
    x = torch.tensor([[0.75]], dtype=torch.float64)
    variances = []
    for X_lf in (dense, sparse):
        model = fit_model("nargp", X_lf, FORRESTER.low(X_lf), X_hf, FORRESTER.high(X_hf), seed=0)
        with torch.no_grad():
            variances.append(float(model.posterior(x).variance))
    # At an HF point the HF GP alone is nearly certain; only the propagated LF uncertainty
    # can make the prediction uncertain there.
    assert variances[1] > 10 * variances[0], variances


def test_models_return_hf_posterior_in_original_units_with_q_batches() -> None:
    X_lf = np.linspace(0, 1, 15)[:, None]
    X_hf = np.linspace(0, 1, 6)[:, None]
    X = torch.tensor([[[0.1], [0.5]], [[0.3], [0.9]]], dtype=torch.float64)  # [b=2, q=2, d=1]
    for kind in ("sfgp", "ar1", "nargp"):
        model = fit_model(kind, X_lf, FORRESTER.low(X_lf), X_hf, FORRESTER.high(X_hf), seed=0)
        with torch.no_grad():
            post = model.posterior(X)
        assert post.mean.shape == (2, 2, 1)
        # at an HF training point the posterior mean is the HF value, not the LF or a scaled one
        with torch.no_grad():
            at_train = float(model.posterior(torch.tensor([[0.6]], dtype=torch.float64)).mean)
        assert at_train == pytest.approx(float(FORRESTER.high(np.array([[0.6]]))[0]), abs=0.05)


@pytest.mark.parametrize(
    ("kind", "X_hf", "message"),
    [
        ("gp", np.array([[0.5]]), "unknown model kind"),
        ("ar1", np.zeros((0, 1)), "at least one LF and one HF"),
        ("sfgp", np.array([[1.5]]), r"\[0, 1\]"),
    ],
)
def test_fit_model_rejects_bad_requests_with_a_clear_message(kind, X_hf, message) -> None:
    X_lf = np.linspace(0, 1, 5)[:, None]
    with pytest.raises(ValueError, match=message):
        fit_model(kind, X_lf, FORRESTER.low(X_lf), X_hf, np.ones(len(X_hf)))


def test_forrester_and_park_match_known_values() -> None:
    # Forrester's global minimum f(0.75725) = −6.02074 (Forrester et al. 2008).
    assert float(FORRESTER.high(np.array([[0.75725]]))[0]) == pytest.approx(-6.02074, abs=1e-4)
    # Park's stable form is finite at the x1 = 0 edge and equals the textbook form inside.
    x = np.array([[0.3, 0.6, 0.8, 0.2]])
    x1, x2, x3, x4 = x[0]
    textbook = x1 / 2 * (np.sqrt(1 + (x2 + x3**2) * x4 / x1**2) - 1) + (x1 + 3 * x4) * np.exp(
        1 + np.sin(x3)
    )
    assert float(PARK.high(x)[0]) == pytest.approx(textbook, rel=1e-12)
    assert np.isfinite(PARK.high(np.array([[0.0, 0.5, 0.5, 0.5]]))).all()


def test_noise_variance_stays_in_its_configurable_box() -> None:
    rng = np.random.default_rng(4)
    X_lf, X_hf = rng.random((20, 2)), rng.random((8, 2))
    noisy = lambda X: ((X - 0.5) ** 2).sum(-1) + 0.3 * rng.normal(size=len(X))
    Y_lf, Y_hf = noisy(X_lf), noisy(X_hf)
    sfgp = fit_model("sfgp", X_lf, Y_lf, X_hf, Y_hf, seed=0, noise_bounds=(1e-3, 1e-2))
    assert 1e-3 <= sfgp.likelihood.noise.item() <= 1e-2
    ar1 = fit_model("ar1", X_lf, Y_lf, X_hf, Y_hf, seed=0)  # default box [1e-5, 2e-4]
    noise = ar1.likelihood.noise_covar.noise.detach().numpy()
    assert noise.shape == (2,) and np.all((noise >= 1e-5) & (noise <= 2e-4))


def test_ar1_refines_jointly_when_the_lf_set_is_too_small_to_stand_alone(
    monkeypatch, emukit_compare
) -> None:
    # Currin, 12 LF / 5 HF points in 2-D: fewer than 10·d LF points, so the LF GP fitted alone
    # is poorly determined and the HF points must help shape it (a joint MAP refinement).
    from tuner.models import ar1

    X_test = np.random.default_rng([1000, 2]).random((1000, 2))

    def rmse(seed: int) -> tuple[float, bool]:
        X_lf, X_hf = emukit_compare.design(CURRIN, 12, 5, seed)
        model = fit_model("ar1", X_lf, CURRIN.low(X_lf), X_hf, CURRIN.high(X_hf), seed=0)
        return _hf_rmse(model, CURRIN, X_test), model.refined

    seeds = range(10, 15)  # designs first run after the refinement was chosen (on 0-9)
    refined = [rmse(s) for s in seeds]
    monkeypatch.setattr(ar1, "MIN_LF_PER_DIM", 0)  # the recursive fit alone
    alone = [rmse(s) for s in seeds]
    assert all(r for _, r in refined) and not any(r for _, r in alone)
    assert all(a <= 1.02 * b for (a, _), (b, _) in zip(refined, alone)), (refined, alone)
    assert sum(a for a, _ in refined) <= 0.9 * sum(b for b, _ in alone), (refined, alone)


def _hf_rmse(model: torch.nn.Module, fn, X_test: np.ndarray) -> float:
    """RMSE of the model's HF posterior mean against ``fn``'s HF map on X_test."""
    with torch.no_grad():
        pred = model.posterior(torch.tensor(X_test)).mean.squeeze(-1).numpy()
    return float(np.sqrt(np.mean((pred - fn.high(X_test)) ** 2)))


def test_refined_ar1_reads_rho_from_the_outputs_level(emukit_compare) -> None:
    # Currin's LF map is a local average of its HF one (ρ = 1, δ ≈ 0 in raw units). From 12 LF
    # and 5 HF points the shape alone put ρ anywhere in 0.73-1.10 (the HF stage's estimates
    # here); a zero mean in raw units lets the HF data's level tell ρ, as Emukit's ML (0.97-1.02
    # on these designs) does, and the empirical δ prior lets the HF points read as LF data.
    for seed in range(10, 15):
        X_lf, X_hf = emukit_compare.design(CURRIN, 12, 5, seed)
        model = fit_model("ar1", X_lf, CURRIN.low(X_lf), X_hf, CURRIN.high(X_hf), seed=0)
        variances = model.covar_module.outputscales.detach()
        assert model.refined and isinstance(model.mean_module, RawZeroMean), seed
        assert abs(model.rho - 1.0) <= 0.1, (seed, model.rho)
        assert variances[1] <= 0.05 * variances[0], (seed, variances)


def test_refined_ar1_does_not_read_an_hf_offset_as_rho(emukit_compare) -> None:
    # HF = Currin's HF map + 10: the levels no longer say ρ (raw zero mean alone put ρ at 1.93
    # on design 11). The free constants win the penalised evidence and ρ stays near the shape's 1.
    for seed in range(10, 15):
        X_lf, X_hf = emukit_compare.design(CURRIN, 12, 5, seed)
        model = fit_model("ar1", X_lf, CURRIN.low(X_lf), X_hf, CURRIN.high(X_hf) + 10.0, seed=0)
        assert isinstance(model.mean_module, FidelityConstantMean), seed
        assert abs(model.rho - 1.0) <= 0.3, (seed, model.rho)


def test_the_empirical_delta_prior_is_bounded_by_the_data() -> None:
    mu = torch.tensor([0.0, 1.0, -1.0, 0.5])
    a, b = empirical_delta_variance_prior(mu + torch.tensor([0.2, -0.2, 0.2, -0.2]), mu)
    assert gamma_mode(a, b) == pytest.approx(0.04)  # the mean squared departure
    a, b = empirical_delta_variance_prior(mu.clone(), mu)  # HF = LF exactly: the floor
    assert gamma_mode(a, b) == pytest.approx(DELTA_VARIANCE_FLOOR)
    # two points bound nothing (a pair of failed laps at one cost): the fixed prior
    assert empirical_delta_variance_prior(mu[:2] + 1.0, mu[:2]) == DELTA_VARIANCE_PRIOR


def test_ar1_keeps_the_recursive_fit_when_the_lf_set_is_large() -> None:
    # The study LF sets (88 points in 6-D) are past 10·d: the fit stays Le Gratiet's recursive
    # one, as fast as before and with no priors on the joint model.
    X_lf = qmc.Sobol(6, scramble=True, seed=0).random(64)
    X_hf = np.random.default_rng(1).random((4, 6))
    model = fit_model("ar1", X_lf, _lf_cost(X_lf), X_hf, _lf_cost(X_hf), seed=0)
    assert not model.refined and _prior_types(model) == set()


# ------------------------------------------------------------------ few HF points (issue 12)


def _lf_cost(X: np.ndarray) -> np.ndarray:
    """A smooth 6-D cost with a ridge and a ripple, ~[0.1, 1]: the LF ("simulation") map."""
    w = np.array([1.0, 0.5, 0.8, 0.3, 0.6, 0.4])
    return 0.1 + ((X - 0.35) ** 2 * w).sum(-1) + 0.05 * np.sin(5.0 * X[:, 0] + 3.0 * X[:, 2])


def _against_the_lf_map(model: torch.nn.Module, X_test: torch.Tensor) -> tuple[float, float]:
    """(Spearman rank of the HF posterior mean against the model's LF one, median HF std) on
    X_test: how much of the LF map a few HF points left standing."""
    with torch.no_grad():
        hf = model.posterior(X_test)
        lf = model.posterior(X_test, fidelity=0.0) if isinstance(model, AR1GP) else model.lf.posterior(X_test)
    rank = spearmanr(hf.mean.squeeze(-1).numpy(), lf.mean.squeeze(-1).numpy())[0]
    return float(rank), float(hf.variance.sqrt().median())


_FEW_HF_TEST_X = torch.tensor(np.random.default_rng(9).random((400, 6)))
_LF_SPREAD = float(_lf_cost(_FEW_HF_TEST_X.numpy()).std())


def _assert_keeps_the_lf_map(kind: str, n_lf: int, X_hf: np.ndarray, a: float, seed: int,
                             units: float = 1.0) -> None:
    """HF = a·LF + a small bias, both in ``units``: the few HF points X_hf must not flatten or
    flip the LF map (ρ > 0 for AR1, rank ≥ 0.7 against the LF mean, no collapsed std)."""
    X_lf = qmc.Sobol(6, scramble=True, seed=0).random(n_lf)
    Y_hf = units * (a * _lf_cost(X_hf) + 0.02 + 0.01 * X_hf[:, 1])
    model = fit_model(kind, X_lf, units * _lf_cost(X_lf), X_hf, Y_hf, seed=seed)
    rank, sd = _against_the_lf_map(model, _FEW_HF_TEST_X)
    if kind == "ar1":
        assert model.rho > 0, model.rho
    assert rank >= 0.7, rank
    # not collapsed: the typical HF uncertainty away from the HF points stays a sizeable
    # fraction of how much the cost varies (the issue saw σ ≈ 1e-5 of it): of the HF map's
    # spread where it is the smaller, else of the LF map's, the only scale a single HF point
    # gives (its level goes to δ's integrated mean; that HF = 5·LF is not yet in the data)
    spread = units * min(a, 1.0) * _LF_SPREAD
    assert sd >= 0.1 * spread, (sd, spread)


@pytest.mark.parametrize(
    ("kind", "n_lf"), [("ar1", 64), ("ar1", 32), ("nargp", 64)]  # AR1 at 32 < 10·d: refined too
)
@pytest.mark.parametrize("scale", [0.6, 1.8])
@pytest.mark.parametrize("n_hf", [1, 2, 3])
def test_few_hf_points_keep_the_lf_structure(kind: str, n_lf: int, scale: float, n_hf: int) -> None:
    # for NARGP a constant mean made it fall back to the HF data's mean between the points
    for rep in range(3):
        X_hf = np.random.default_rng([rep, n_hf]).random((n_hf, 6))
        _assert_keeps_the_lf_map(kind, n_lf, X_hf, scale, seed=rep)


@pytest.mark.parametrize(("kind", "units"), [("ar1", 1e-3), ("ar1", 1e4), ("nargp", 1e-3),
                                             ("nargp", 1e4)])
def test_few_hf_points_keep_the_lf_structure_in_any_units(kind: str, units: float) -> None:
    # The priors act on standardised outputs: the same maps in other units (a cost in kJ, an
    # error in µm) must keep the LF map as they do at the tuner's own scale (J in 0.1–1).
    for n_hf, a in ((1, 5.0), (3, 0.3)):
        X_hf = np.random.default_rng([n_hf, 7]).random((n_hf, 6))
        _assert_keeps_the_lf_map(kind, 64, X_hf, a, seed=0, units=units)


def _hartmann3_cost(X: np.ndarray) -> np.ndarray:
    """4 − Hartmann-3: a 3-D cost with four basins, ~[0.1, 4]."""
    A = np.array([[3.0, 10, 30], [0.1, 10, 35], [3.0, 10, 30], [0.1, 10, 35]])
    P = 1e-4 * np.array([[3689, 1170, 2673], [4699, 4387, 7470], [1091, 8732, 5547],
                         [381, 5743, 8828]])
    a = np.array([1.0, 1.2, 3.0, 3.2])
    return 4.0 - (a * np.exp(-(A * (X[:, None, :] - P) ** 2).sum(-1))).sum(-1)


@pytest.mark.parametrize(
    ("cost", "d", "n_lf", "n_hf", "rep"), [(_lf_cost, 6, 26, 2, 0), (_hartmann3_cost, 3, 14, 3, 2)]
)
def test_nargp_keeps_the_lf_map_when_few_hf_points_double_the_cost(cost, d, n_lf, n_hf, rep) -> None:
    # HF = 2·LF + a small bias on a small LF set: with no prior on k_ρ·k_f's variance these two
    # fits (of 486 in a sweep over six functions) put 13× / 9× the LF variance there and the HF
    # mean lost the LF map (rank 0.57 / 0.61)
    X_lf = np.random.default_rng(100 + n_lf).random((n_lf, d))
    X_test = np.random.default_rng(9).random((400, d))
    spread = cost(X_test).std()
    X_hf = np.random.default_rng([rep, n_hf, 7]).random((n_hf, d))
    Y_hf = 2.0 * cost(X_hf) + 0.05 * spread * (1.0 + X_hf[:, 0])
    model = fit_model("nargp", X_lf, cost(X_lf), X_hf, Y_hf, seed=rep)
    rank, sd = _against_the_lf_map(model, torch.tensor(X_test))
    assert rank >= 0.7, rank
    assert sd >= 0.1 * 2.0 * spread, sd


@pytest.mark.parametrize("kind", ["ar1", "nargp"])
@pytest.mark.parametrize(
    ("cost", "d", "n_lf", "n_hf", "rep"),
    [(_hartmann3_cost, 3, 14, 1, 1), (CURRIN.low, 2, 10, 2, 0), (_lf_cost, 6, 62, 2, 0)],
)
def test_hf_points_at_five_times_the_lf_cost_do_not_turn_the_lf_map(kind, cost, d, n_lf, n_hf,
                                                                   rep) -> None:
    # HF = 5·LF + a bias puts the HF points 5-20 LF standard deviations above the LF data. With
    # NARGP's offset b ~ N(0, 3²) that level went into the local k_ρ·k_f term instead and the HF
    # mean ran against the LF one: rank −0.78 from ONE point on Hartmann-3, 0.52 and 0.62 here
    X_lf = np.random.default_rng([n_lf, d, 5]).random((n_lf, d))
    X_test = np.random.default_rng(9).random((400, d))
    spread = cost(X_test).std()
    X_hf = np.random.default_rng([rep, n_hf, d, 11]).random((n_hf, d))
    Y_hf = 5.0 * cost(X_hf) + 0.2 * spread * (1.0 + X_hf[:, 0])
    model = fit_model(kind, X_lf, cost(X_lf), X_hf, Y_hf, seed=rep)
    rank, sd = _against_the_lf_map(model, torch.tensor(X_test))
    if kind == "ar1":
        assert model.rho > 0, model.rho
    assert rank >= 0.7, rank
    # one point cannot tell the scale is 5×: not collapsed means on the LF map's own scale
    assert sd >= 0.1 * spread, sd


def _prior_types(model: torch.nn.Module, on: str = "") -> set[str]:
    """Types of the priors whose name contains ``on`` (all priors by default)."""
    return {
        type(p).__name__
        for sub in model.modules()
        if hasattr(sub, "named_priors")
        for name, _, p, _, _ in sub.named_priors()
        if on in name
    }


@pytest.mark.parametrize("kind", ["sfgp", "ar1", "nargp"])
def test_the_papers_settings_stay_selectable(kind: str) -> None:
    rng = np.random.default_rng(0)
    X_lf, X_hf = rng.random((16, 2)), rng.random((5, 2))
    Y_lf, Y_hf = CURRIN.low(X_lf), CURRIN.high(X_hf)
    paper = fit_model(kind, X_lf, Y_lf, X_hf, Y_hf, seed=0, prior="paper")
    assert "GammaPrior" in _prior_types(paper) and "LogNormalPrior" not in _prior_types(paper)
    auto = fit_model(kind, X_lf, Y_lf, X_hf, Y_hf, seed=0)
    # "auto" never puts the paper's Gamma on a lengthscale (its δ variance may carry a Gamma)
    assert "GammaPrior" not in _prior_types(auto, "lengthscale")
    if kind == "ar1":  # the default is the recursive fit, the paper's the joint one
        assert hasattr(auto, "hf_fit") and not hasattr(paper, "hf_fit")
    else:
        assert "LogNormalPrior" in _prior_types(auto)
    with pytest.raises(ValueError, match="unknown prior set"):
        fit_model(kind, X_lf, Y_lf, X_hf, Y_hf, prior="weak")


def test_ar1_reads_an_hf_trend_as_a_trend_once_there_are_enough_hf_points(
    monkeypatch, emukit_compare
) -> None:
    # Forrester at the sizes of Emukit's tutorial (12 LF, 6 HF points, not nested): HF = 2·LF −
    # 20(x − 0.5) + 10. With a constant mean for δ the priors for alike fidelities held ρ at
    # 1.0-1.6 and δ short and wiggly (RMSE 1.1-13.6× Emukit's); δ's linear trend, integrated out
    # and chosen by BIC from 3·(d + 1) HF points, lets the HF data say ρ = 2.
    from tuner.models import ar1

    X_test = np.linspace(0.0, 1.0, 201)[:, None]

    def fit(seed: int) -> tuple[float, float]:
        X_lf, X_hf = emukit_compare.design(FORRESTER, 12, 6, seed)
        model = fit_model("ar1", X_lf, FORRESTER.low(X_lf), X_hf, FORRESTER.high(X_hf), seed=0)
        return model.rho, _hf_rmse(model, FORRESTER, X_test)

    seeds = range(5)
    trend = [fit(s) for s in seeds]
    monkeypatch.setattr(ar1, "LINEAR_DELTA_MIN_HF_PER_COEF", 10**6)  # a constant δ mean
    constant = [fit(s) for s in seeds]
    assert sum(abs(rho - 2.0) < 0.3 for rho, _ in trend) >= 4, trend
    ratios = [t / c for (_, t), (_, c) in zip(trend, constant)]
    assert np.median(ratios) <= 0.6, ratios


def test_ar1_trend_fit_from_warm_starts_reaches_the_cold_fits_optimum(
    monkeypatch, emukit_compare
) -> None:
    # The trend fit starts from the constant fit's optimum and a least-squares start, where the
    # constant fit screens four cold starts: the second fit must not settle for less to be cheap.
    from tuner.bench.latency import _design
    from tuner.models import ar1

    fit_stage, pairs = ar1._fit_hf_stage, []

    def both(Xh, y, mu, cov, d, **kw):
        fitted = fit_stage(Xh, y, mu, cov, d, **kw)
        if kw.get("trend"):
            cold = fit_stage(Xh, y, mu, cov, d, **{k: v for k, v in kw.items() if k != "starts"})
            pairs.append((fitted["neg_log_posterior"], cold["neg_log_posterior"]))
        return fitted

    monkeypatch.setattr(ar1, "_fit_hf_stage", both)
    for seed in range(4):
        X_lf, X_hf = emukit_compare.design(FORRESTER, 12, 6, seed)
        fit_model("ar1", X_lf, FORRESTER.low(X_lf), X_hf, FORRESTER.high(X_hf), seed=0)
    for seed in range(2):  # the latency benchmark's 6-D problem at 80 LF + 30 HF
        fit_model("ar1", *_design(80, 30, seed), seed=seed)
    assert len(pairs) == 6
    assert all(warm <= cold + 0.01 for warm, cold in pairs), pairs


def test_sfgp_with_one_point_keeps_its_prior_uncertainty() -> None:
    # One lap identifies no hyperparameter; fitted anyway, the SFGP shrank its signal variance to
    # nothing and predicted that lap's J ± 1e-5 everywhere (BoTorch's own default keeps ~1).
    x = np.random.default_rng(3).random((1, 6))
    model = fit_model("sfgp", np.empty((0, 6)), np.empty(0), x, np.array([0.31]), seed=0)
    X_test = torch.tensor(np.random.default_rng(4).random((200, 6)))
    with torch.no_grad():
        far = model.posterior(X_test)
        at = model.posterior(torch.tensor(x))
    assert torch.allclose(far.mean, torch.full_like(far.mean, 0.31))
    assert float(far.variance.sqrt().median()) >= 0.5
    assert float(at.variance.sqrt()) <= 0.05
