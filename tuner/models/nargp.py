"""NARGP (Perdikaris et al. 2017): nonlinear auto-regressive two-fidelity GP.

    g_H(x) = z(g_L(x)) + δ(x),   modelled as ONE GP on [x, g_L(x)] with
    k([x, f], [x', f']) = k_ρ(x, x')·k_f(f, f') + k_δ(x, x')

Fit in two steps, as in the paper: the LF GP (an SFGP on the LF data), then the HF GP on
[x_hf, μ_L(x_hf)]. The f-feature is min–max scaled by the LF training outputs so that it lives on
~[0, 1] like the parameters. All kernels are Matérn-5/2. Priors (``prior=``):

- ``"paper"``: Gamma(3, 6) on every lengthscale (Gamma(3, 2) on k_ρ's), ARD on x.
- ``"auto"`` (default): the dimension-scaled LogNormal prior on δ's x-lengthscales, shifted to
  longer modes for k_ρ (×e²: the LF→HF map varies slowly in x) and for k_f (×e: z is close to
  linear); the HF GP's x-kernels share one lengthscale until there are 3·d HF points (Emukit's
  NARGP is isotropic too). With 5 HF points and ARD the HF GP has more lengthscales than data:
  on Park (4-D) isotropic x-kernels and the longer modes took the RMSE ratio to Emukit from 4.7
  (paper) to 2.2; on Borehole from 5.0 to 0.8 (bench/emukit_compare.py). The LF GP is the
  per-process memoised one that AR1 uses.
- ``"auto"`` also gives the HF GP an AR1 part, ρ·u(x) + b with u the LF value on the LF data's
  standardised scale, integrated out rather than fitted (``TrendKernel``): ρ ~ N(1, 0.5²) as in
  AR1's HF stage, b ~ N(0, 30²) LF standard deviations (near-flat, see below), and k_δ's
  variance ~ Gamma(3, 6) (AR1's prior). The HF outputs are standardised with the LF data's
  centre and scale, and δ is no longer than the cube's diagonal √d (longer, δ is a constant,
  which b already is). Why (issue 12, measured): with a constant mean, 5 HF points cannot
  teach z(f) and the prediction fell back to the HF mean between them; a fitted linear mean
  took the data and δ collapsed (variance 0.002, lengthscale 0.13); with 3 HF points of
  similar cost, the HF data's own scale or a δ at ℓ = 39 made the posterior std collapse to
  ~5 % of the cost's spread. Against Emukit (median RMSE ratio, designs 0–4 / held-out 5–9)
  this took Currin from 1.18 / 0.80 to 0.88 / 0.56, Park 2.22 / 1.26 → 0.94 / 0.27, Borehole
  0.79 / 0.71 → 0.21 / 0.05.
- ``"auto"``: k_ρ·k_f's variance ~ Gamma(2, 1) (``RHO_F_VARIANCE_PRIOR``), the one HF variance
  that had no prior. Without it, on small LF sets (14 points in 3-D, 26 in 6-D) 2-3 HF points at
  twice the LF cost put 9-13× the LF variance into the nonlinear part and the HF mean lost the LF
  map (rank correlation 0.57-0.61; 2 of 486 probe fits over six functions, HF = a·LF + bias with
  a ∈ {0.5, 1, 2}, 1-3 HF points, 4·d-20·d LF points; 0 of 486 with the prior). Its cost against
  Emukit (median ratio, designs 0–4 / 5–9 / 10–19 / 20–29): Currin 0.88 / 0.56 / 0.81 / 0.99 →
  0.89 / 0.62 / 0.82 / 0.98, Park 0.94 / 0.27 / 0.43 / 0.36 → 0.97 / 0.29 / 0.56 / 0.41,
  Borehole 0.21 / 0.05 / 0.14 / 0.10 → 0.21 / 0.07 / 0.16 / 0.11. Gamma(2, 0.5) cost the same
  and left one fit at rank 0.71. NARGP-BO on study1 (10 trials, one machine): regret after 5 /
  10 / 20 laps 0.065 / 0.048 / 0.035 → 0.080 / 0.051 / 0.031, failed proposals 40 → 35.
- ``"auto"``: the offset b is near-flat, N(0, 30²) LF standard deviations (``OFFSET_STD``), as
  AR1's HF stage integrates its β under a flat prior. With N(0, 3²), HF points at 3-5× the LF
  cost (5-20 LF standard deviations above the LF data) could not go into b; the local k_ρ·k_f
  term took the level and the HF mean ran against the LF map: 11 of 432 probe fits (six
  functions, 4·d + 2 or 10·d + 2 LF points, a ∈ {0.2, 3, 5}, bias 20 % of the spread varying or
  100 % constant, 1-3 HF points), among them a rank of −0.78 from ONE HF point on Hartmann-3.
  With N(0, 30²): 4 of 432 (10² and 100² gave the same on a subset), all Forrester with 6 LF
  and 3 HF points, where the HF data contradict the LF GP that 6 points leave wrong and the HF
  mean follows the HF truth (rank 0.71-0.90) rather than it (0.18-0.54); at a ∈ {0.5, 1, 2}
  (bias 5 %) both priors fail 2 of 216, that Forrester design again. AR1 failed none of the
  432. Against Emukit it moved no median ratio by more than 0.004; NARGP-BO (one machine)
  after 5 / 10 / 20 laps: study1 0.080 / 0.051 / 0.031 → 0.080 / 0.049 / 0.033, study2 0.036 /
  0.033 / 0.030 → 0.035 / 0.032 / 0.028, study3 0.031 / 0.029 / 0.028 → 0.036 / 0.028 / 0.027;
  failed proposals 81 → 90 of 540.

Prediction propagates LF uncertainty: f_s = μ_L(x) + σ_L(x)·z_s with FIXED quasi-random normal
draws z_s (scrambled Sobol, seeded at fit time, so the posterior is a deterministic, smooth
function of x that optimisers can differentiate), then the HF GP's predictions at [x, f_s] are
moment-matched: mean = E_s[μ_s], var = E_s[σ_s²] + Var_s[μ_s]. The posterior is a Gaussian with
that mean and DIAGONAL covariance: exact in its marginals up to the Gaussian approximation, so it is
right for analytic (q = 1) EI/LogEI, not for joint q > 1 sampling.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from botorch.models import SingleTaskGP
from botorch.models.model import Model
from botorch.models.transforms.outcome import Standardize
from botorch.posteriors import GPyTorchPosterior
from botorch.sampling.qmc import NormalQMCEngine
from gpytorch.distributions import MultivariateNormal
from gpytorch.kernels import Kernel
from gpytorch.likelihoods import GaussianLikelihood
from gpytorch.means import Mean
from gpytorch.priors import GammaPrior, LogNormalPrior
from linear_operator.operators import DiagLinearOperator
from torch import Tensor

from tuner.models._common import (
    DEFAULT_MAXITER,
    DEFAULT_PRIOR,
    DELTA_VARIANCE_PRIOR,
    DIM_SCALED_SCALE,
    DTYPE,
    HF_RHO_PRIOR,
    LENGTHSCALE_PRIOR,
    NOISE_BOUNDS,
    FixedStandardize,
    as_two_fidelities,
    check_prior,
    dim_scaled_loc,
    fit_with_restarts,
    gamma_mode,
    matern_ard,
    noise_interval,
    sample_lengthscales,
    scaled,
)
from tuner.models.sfgp import fit_sfgp, fit_sfgp_cached

DEFAULT_N_MC = 32  # 1-D scrambled-Sobol normal draws: ample for two moments
# k_ρ(x) scales how the HF depends on the LF value; it should vary slowly in x or the LF
# information cannot carry beyond the few HF points. Gamma(3, 2): mean 1.5, mode 1.
RHO_LENGTHSCALE_PRIOR = (3.0, 2.0)  # prior="paper"
# prior="auto": log-shifts of the dimension-scaled prior for k_ρ (slower than δ) and for k_f
# (modes e² ≈ 7.4× and e ≈ 2.7× the dimension-scaled one: z(f) near linear, k_ρ slower than δ)
RHO_LOC_SHIFT = 2.0
F_LOC_SHIFT = 1.0
ARD_MIN_POINTS_PER_DIM = 3  # the HF GP's x-kernels get one lengthscale per input from 3·d points
OFFSET_STD = 30.0  # prior="auto": std of the HF offset b, in LF standard deviations (near-flat)
# prior="auto": Gamma(shape, rate) on k_ρ·k_f's variance (mode 1, mean 2, LF-standardised scale)
RHO_F_VARIANCE_PRIOR = (2.0, 1.0)


class LFTrend:
    """u(f̃) = α·f̃ + γ: the LF value on the (LF-standardised) scale the HF GP is fitted on.

    The HF GP's AR1 part, ρ·u + b, is integrated out rather than fitted: ρ ~ N(ρ_m, ρ_s²) and
    b ~ N(0, b_s²) give the mean ρ_m·u and the kernel term ρ_s²·u·u' + b_s² (``TrendKernel``).
    """

    def __init__(self, alpha: float, gamma: float) -> None:
        self.alpha, self.gamma = alpha, gamma

    def __call__(self, x: Tensor) -> Tensor:
        return self.alpha * x[..., -1] + self.gamma


class TrendMean(Mean):
    """ρ_m·u(f̃): the prior mean of the HF GP (no parameters)."""

    def __init__(self, trend: LFTrend, rho_mean: float) -> None:
        super().__init__()
        self.trend, self.rho_mean = trend, rho_mean

    def forward(self, x: Tensor) -> Tensor:
        return self.rho_mean * self.trend(x)


class TrendKernel(Kernel):
    """ρ_s²·u(f̃)·u(f̃') + b_s²: the covariance that the unknown ρ and offset b add."""

    has_lengthscale = False

    def __init__(self, trend: LFTrend, rho_std: float, offset_std: float) -> None:
        super().__init__()
        self.trend, self.rho_var, self.offset_var = trend, rho_std**2, offset_std**2

    def forward(self, x1: Tensor, x2: Tensor, diag: bool = False, **params: Any) -> Tensor:
        u1, u2 = self.trend(x1), self.trend(x2)
        if diag:
            return self.rho_var * u1 * u2 + self.offset_var
        return self.rho_var * u1.unsqueeze(-1) * u2.unsqueeze(-2) + self.offset_var


class NARGP(Model):
    """The fitted pair (LF GP, HF GP on [x, f̃]) with MC moment-matched HF prediction."""

    def __init__(
        self, lf: SingleTaskGP, hf: SingleTaskGP, f_lo: float, f_span: float, z: Tensor
    ) -> None:
        super().__init__()
        self.lf, self.hf = lf, hf
        self.f_lo, self.f_span = f_lo, f_span
        self.register_buffer("z", z.to(DTYPE))

    @property
    def num_outputs(self) -> int:
        return 1

    @property
    def batch_shape(self) -> torch.Size:
        return torch.Size([])

    def feature(self, f: Tensor) -> Tensor:
        """LF value (original units) → the HF GP's extra input column."""
        return (f - self.f_lo) / self.f_span

    def moments(self, X: Tensor, observation_noise: bool = False) -> tuple[Tensor, Tensor]:
        """Moment-matched HF mean and variance at X [..., q, d], each [..., q]."""
        post_lf = self.lf.posterior(X)
        mu_lf = post_lf.mean  # [..., q, 1]
        sd_lf = post_lf.variance.clamp_min(1e-12).sqrt()
        z = self.z.view(-1, *([1] * mu_lf.dim()))  # [S, 1, ..., 1]
        f = mu_lf.unsqueeze(0) + sd_lf.unsqueeze(0) * z  # [S, ..., q, 1]
        X_aug = torch.cat([X.unsqueeze(0).expand(f.shape[:-1] + X.shape[-1:]), self.feature(f)], -1)
        post_hf = self.hf.posterior(X_aug, observation_noise=observation_noise)
        means, variances = post_hf.mean.squeeze(-1), post_hf.variance.squeeze(-1)
        mean = means.mean(0)
        var = variances.mean(0) + means.var(0, unbiased=False)
        return mean, var

    def posterior(
        self,
        X: Tensor,
        output_indices: list[int] | None = None,
        observation_noise: bool | Tensor = False,
        posterior_transform: Any = None,
        **kwargs: Any,
    ) -> GPyTorchPosterior:
        mean, var = self.moments(X, observation_noise=bool(observation_noise))
        posterior = GPyTorchPosterior(MultivariateNormal(mean, DiagLinearOperator(var)))
        return posterior_transform(posterior) if posterior_transform is not None else posterior


def build_hf_gp(
    X_aug: Tensor,
    Y: Tensor,
    *,
    noise_bounds: tuple[float, float] = NOISE_BOUNDS,
    prior: str = DEFAULT_PRIOR,
    f_lo: float = 0.0,
    f_span: float = 1.0,
    lf_scale: tuple[float, float] = (0.0, 1.0),
) -> SingleTaskGP:
    """HF GP on [x, f̃] with k_ρ(x)·k_f(f̃) + k_δ(x) (+ the AR1 part for "auto"); unfitted.

    ``f_lo``, ``f_span``: f̃ = (f − f_lo) / f_span; ``lf_scale``: the LF data's (centre, scale),
    which standardise the HF outputs for ``prior="auto"`` (as in AR1's recursive fit: 1-3 HF
    points cannot set a scale, and δ's variance prior is relative to it).
    """
    d = X_aug.shape[-1] - 1
    x_dims = tuple(range(d))
    if check_prior(prior) == "paper":
        rho_ls, f_ls, delta_ls = RHO_LENGTHSCALE_PRIOR, LENGTHSCALE_PRIOR, LENGTHSCALE_PRIOR
    else:
        rho_ls = LogNormalPrior(dim_scaled_loc(d) + RHO_LOC_SHIFT, DIM_SCALED_SCALE)
        f_ls = LogNormalPrior(dim_scaled_loc(1) + F_LOC_SHIFT, DIM_SCALED_SCALE)
        delta_ls = LogNormalPrior(dim_scaled_loc(d), DIM_SCALED_SCALE)
    # prior="auto": one lengthscale per kernel over x (not one per input) until the HF data can
    # identify d of them
    ard = prior == "paper" or X_aug.shape[0] >= ARD_MIN_POINTS_PER_DIM * d
    k_rho = matern_ard(d, active_dims=x_dims, lengthscale_prior=rho_ls, ard=ard)
    rho_f = k_rho * matern_ard(1, active_dims=(d,), lengthscale_prior=f_ls)
    delta_max = None if prior == "paper" else math.sqrt(d)
    delta_x = matern_ard(
        d, active_dims=x_dims, lengthscale_prior=delta_ls, ard=ard, max_lengthscale=delta_max
    )
    likelihood = GaussianLikelihood(noise_constraint=noise_interval(noise_bounds)).to(X_aug)
    if prior == "paper":  # constant mean, the HF data's own scale
        covar, mean, outcome = scaled(rho_f) + scaled(delta_x, 0.1), None, Standardize(m=1)
    else:
        centre, scale = lf_scale
        trend = LFTrend(f_span / scale, (f_lo - centre) / scale)
        rho_m, rho_s = HF_RHO_PRIOR
        covar = (
            _gamma_scaled(rho_f, RHO_F_VARIANCE_PRIOR)
            + _gamma_scaled(delta_x, DELTA_VARIANCE_PRIOR)
            + TrendKernel(trend, rho_s, OFFSET_STD)
        )
        mean, outcome = TrendMean(trend, rho_m), FixedStandardize(*lf_scale)
    return SingleTaskGP(
        X_aug,
        Y,
        likelihood=likelihood,
        covar_module=covar,
        mean_module=mean,
        outcome_transform=outcome,
    )


def _gamma_scaled(kernel: Kernel, params: tuple[float, float]) -> Kernel:
    """``kernel`` with a signal variance under Gamma(shape, rate), started at its mode."""
    a, b = params
    return scaled(kernel, gamma_mode(a, b), GammaPrior(a, b))


def _perturb(hf: SingleTaskGP, gen: torch.Generator) -> None:
    k_rho_f, k_delta = hf.covar_module.kernels[:2]
    for k in (*k_rho_f.base_kernel.kernels, k_delta.base_kernel):
        sample_lengthscales(k, gen)


def fit_nargp(
    X_lf: np.ndarray | Tensor,
    Y_lf: np.ndarray | Tensor,
    X_hf: np.ndarray | Tensor,
    Y_hf: np.ndarray | Tensor,
    *,
    seed: int | None = None,
    restarts: int = 2,
    n_mc: int = DEFAULT_N_MC,
    noise_bounds: tuple[float, float] = NOISE_BOUNDS,
    maxiter: int = DEFAULT_MAXITER,
    prior: str = DEFAULT_PRIOR,
) -> NARGP:
    """Fit LF GP, then the HF GP on [x, μ_L(x)]; ``n_mc`` fixed draws for prediction."""
    Xl, Yl, Xh, Yh = as_two_fidelities(X_lf, Y_lf, X_hf, Y_hf, "NARGP")
    if check_prior(prior) == "paper":
        lf = fit_sfgp(Xl, Yl, seed=seed, restarts=restarts, noise_bounds=noise_bounds,
                      maxiter=maxiter, prior="paper")
    else:  # the LF set is fixed in stage 2: one LF fit per process (seed-independent)
        lf = fit_sfgp_cached(Xl, Yl, seed=0, restarts=1, noise_bounds=noise_bounds, prior=prior)
    f_lo = float(Yl.min())
    f_span = float(Yl.max() - Yl.min()) or 1.0
    with torch.no_grad():
        f_hf = lf.posterior(Xh).mean
    X_aug = torch.cat([Xh, (f_hf - f_lo) / f_span], -1)
    lf_scale = (float(lf.outcome_transform.means), float(lf.outcome_transform.stdvs))
    hf = build_hf_gp(
        X_aug, Yh, noise_bounds=noise_bounds, prior=prior, f_lo=f_lo, f_span=f_span,
        lf_scale=lf_scale,
    )
    fit_with_restarts(hf, lambda g: _perturb(hf, g), restarts=restarts, seed=seed, maxiter=maxiter)
    z = NormalQMCEngine(d=1, seed=0 if seed is None else int(seed)).draw(n_mc).squeeze(-1)
    model = NARGP(lf, hf, f_lo, f_span, z)
    model.eval()
    return model
