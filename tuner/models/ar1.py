"""AR1 (Kennedy–O'Hagan) two-fidelity GP as ONE exact GP over the LF and HF data.

    g_H(x) = ρ·g_L(x) + δ(x),   g_L ⟂ δ
    k((x,i),(x',j)) = v_i·v_j·k_L(x,x') + [i = j = HF]·k_δ(x,x'),   v = (1, ρ)

BoTorch has no AR1, so the kernel is written here over inputs with an appended fidelity column
(0 = LF, 1 = HF); LF and HF designs need not be nested. The posterior is always the exact joint
one; two ways of fitting the hyperparameters (``prior=``):

``"auto"`` (default) — the recursive scheme of Le Gratiet & Garnier (2014), which the paper cites:
1. The LF GP alone on the LF data (an SFGP with the dimension-scaled lengthscale prior). In stage 2
   the LF set is fixed, so this fit is memoised per process (``fit_sfgp_cached``).
2. ρ, δ (variance, lengthscales) and the HF noise on the HF data given the LF posterior at the HF
   points — y_H ~ N(ρ·μ_L + β, ρ²·Σ_L + k_δ + σ²) — with β (δ's mean) integrated out under a flat
   prior (restricted likelihood; ``HFStageLikelihood``, in NumPy with its closed-form gradient).
   Matrices are n_HF × n_HF, so a handful of restarts is cheap.
   From 3·(d + 1) HF points (``LINEAR_DELTA_MIN_HF_PER_COEF``) the stage is also fitted with δ's
   mean a linear trend β₀ + βᵀx, integrated out the same way (Kennedy & O'Hagan's regression
   mean), and the trend is kept if BIC prefers it (plug-in likelihood, ½·ln n_HF per extra
   coefficient); that second fit starts warm (``_trend_start``). On Forrester at the sizes of
   Emukit's tutorial (12 LF, 6 HF; HF = 2·LF − 20(x − 0.5) + 10) the constant mean left ρ at
   1.0-1.6 under the priors for alike fidelities, with δ short and wiggly: RMSE ratio to Emukit
   1.75 (median of designs 0–9, up to 13.6); with the choice ρ ≈ 2 on 8 of 10 and 0.97
   (0.51-1.67). The trend always on lost elsewhere
   (designs 0–4, Currin 20 / 10 1.04 → 1.08, Borehole 90 / 27 0.79 → 0.92); BIC keeps the
   constant there. Below the threshold the fit is bit for bit the one before: every default
   Emukit case, and the tuning problem up to 20 HF laps (21 in 6-D).
3. Only with fewer than 10·d LF points (``MIN_LF_PER_DIM``; the 10·d rule of computer
   experiments), where step 1 sees too few points to fix the LF kernel: a joint MAP refinement
   of all hyperparameters from steps 1–2, over LF + HF, each kept only if it raises the
   posterior, under two mean conventions; the better posterior (BIC's ln n for the two free
   constants) is kept:
   - Emukit's zero mean in the outputs' own units (``RawZeroMean``): HF ≈ ρ·LF in raw units, so
     the HF data's level tells ρ where their shape cannot; δ's variance gets an empirical prior
     (``empirical_delta_variance_prior``: Gamma(1.5) with its mode at the HF points' mean square
     departure from the LF posterior mean; Gamma(3, 6) below 3 HF points);
   - a free constant per fidelity with Gamma(3, 6) on δ's variance, for HF data at a level of
     their own (Currin's HF map + 10: the raw zero alone put ρ at 1.93, this keeps 0.76–1.09).
   Both with the dimension-scaled lengthscale prior on both kernels and ρ ~ N(1, 0.5²). Against
   Emukit (RMSE ratio, median of designs 0–4 / 5–9 / 10–19 / 20–29, ``bench/emukit_compare.py``):
   - the recursive fit alone: Currin (12 LF in 2-D) 1.33 / 1.46 / 1.37 / –, Borehole (60 in 8-D)
     0.99 / 1.02 / 1.31 / –;
   - free constants alone: Currin 1.18 / 1.18 / 1.18 / 1.11, Park (30 in 4-D) 0.82 / 0.60 /
     0.69 / 0.48, Borehole 0.96 / 0.83 / 1.21 / 1.17; on Currin's designs 0–19 Emukit's ρ is
     0.86–1.17, this fit's 0.71–1.25;
   - the raw zero alone: Currin 1.00 / 0.96 / 0.98 / 1.02, Park 0.98 / 0.56 / 0.75 / 0.72,
     Borehole 0.87 / 0.81 / 1.14 / 1.08 (ρ 0.96–1.07 on Currin 10–19);
   - as built: the same but Currin 5–9 1.01 (designs 20–29 were seen for three variants); since
     step 2's δ prior is Gamma(3, 54), Currin 0.99 / 1.01 / 0.98 / 1.02, Park 0.96 / 0.68 /
     0.76 / 0.86, Borehole 0.87 / 0.81 / 1.13 / 1.09.
   On 32 LF points in 6-D with 1–5 HF points (scaled LF maps, or all HF points at one cost) 6 of
   45 probe fits lost the LF map (rank < 0.7, ρ → 0 or σ collapsed), as before step 3 had two
   conventions: all six have 4–5 HF points at one cost, which the free constants explain better
   (the raw zero alone lost 1). Measured, not adopted: a free LF constant with the HF one tied
   to ρ, c_H = ρ·c_L + (ρ − 1)·C/S (with the empirical prior Currin 0.99 / 0.96 / 1.05), the
   empirical prior or the tie alone (Currin 1.05–1.19); without the lengthscale prior Borehole
   10–19 reached 1.03 but 5 of the 45 probe fits collapsed. The study LF sets (88 points in
   6-D) are past the threshold: the tuning problem keeps steps 1–2 alone, which a refinement of
   every fit would cost 0.3–0.5 s per proposal and, on study1, regret (0.036 → 0.043 after 10
   laps, 5 trials; measured with the free constants).
Outputs are standardised with the LF data's mean and scale, for both fidelities (one transform:
ρ keeps its meaning in original units). Why each piece (measured, issue 12):
- The joint fit with a free HF constant collapsed with 1–3 HF points: c_H absorbs the data, then
  ρ → 0 and δ → 0 shrink the evidence's log-determinant (5 of 9 fits on the study1 LF set, ρ =
  0.0004, σ ≈ 1e-5). With β integrated out one HF point carries no information on ρ or δ, so the
  fit keeps their priors: ρ = 1 and the LF map's shape.
- Priors (LF-standardised scale): ρ ~ N(1, 0.5²); δ's variance ~ Gamma(3, 54) in step 2
  (``HF_DELTA_VARIANCE_PRIOR``, below), Gamma(3, 6) in step 3; δ's lengthscales the
  dimension-scaled prior. On the study LF sets with 2–3 random nominal laps (often failures at
  the same cost) the first prior set of this fit kept ρ ≥ 0.03 and σ ≥ 0.34 LF std in all 18
  fits; with N(1, 1) and Gamma(2, 4) 2 of 18 flipped sign and 3 collapsed to σ ≈ 0.06. Gamma(3,
  54) is the price of the early transfer (``bench/few_hf_fits.py``, 18 such fits, 14 with every
  lap failed): no sign flip, no collapse, but where all 3 laps failed at the one cost ρ falls to
  0.02–0.07 and the HF std to a median 0.11 LF std (Gamma(3, 6): ρ 0.50–0.71, 0.54), and with 2
  such laps ρ 0.08–0.71 (0.62–0.86): equal costs where the LF map differs read as a flat HF
  map, not as a wide δ. Where a lap completed ρ is 1.99–2.27 (1.36–1.88). The regret benchmark,
  whose first two laps are random θ (most fail on nominal), did not lose by it (README, Fig. 6).
  Before step 3 existed, Gamma(3, 6) in step 2 kept δ's variance at 0.2–0.4 on Currin, where
  Emukit's ML finds 0.0008 and so reads its 5 HF points almost as LF data (step 3's empirical
  prior takes it to ~0.002 there); a weaker Gamma(2, 20) in step 2 took the RMSE ratio to Emukit
  there from 1.33 to 1.19 but study3's regret after 10 laps from 0.027 to 0.032 (study1 0.036 →
  0.038, study2 0.033 → 0.034; 10 trials).

``"paper"`` — the paper's settings: all hyperparameters (both kernels, ρ, per-fidelity constant
means and noises) trained jointly by the marginal likelihood, Gamma(3, 6) on the LF and δ
lengthscales, ρ ~ N(1, 1), outputs standardised with ONE mean and scale pooled over both
fidelities (per-fidelity scaling would silently rescale ρ), a multi-start L-BFGS-B.

Noise: one variance per fidelity, each boxed into ``noise_bounds`` on the standardised scale.

``posterior(X)`` takes X [..., q, d] WITHOUT the fidelity column and returns the HF posterior in
original units; pass ``fidelity=0`` for the LF one.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from botorch.models import SingleTaskGP
from botorch.models.transforms.outcome import Standardize
from botorch.posteriors import GPyTorchPosterior
from gpytorch.constraints import Positive
from gpytorch.kernels import Kernel
from gpytorch.likelihoods import _GaussianLikelihoodBase
from gpytorch.likelihoods.noise_models import Noise
from gpytorch.means import Mean
from gpytorch.mlls import ExactMarginalLogLikelihood
from gpytorch.priors import GammaPrior, NormalPrior, Prior
from linear_operator.operators import DiagLinearOperator
from numpy.linalg import LinAlgError
from torch import Tensor

from tuner.models._common import (
    DEFAULT_MAXITER,
    DEFAULT_PRIOR,
    DELTA_VARIANCE_PRIOR,
    DTYPE,
    FTOL,
    HF_RHO_PRIOR,
    LENGTHSCALE_PRIOR,
    NOISE_BOUNDS,
    SCREEN_MAXITER,
    FixedStandardize,
    as_two_fidelities,
    check_prior,
    fit_with_restarts,
    gamma_mode,
    lengthscale_prior_for,
    noise_interval,
    prior_mode,
    refine_map,
    sample_gamma,
)
from tuner.models.hf_stage_likelihood import HFStageLikelihood
from tuner.models.sfgp import fit_sfgp_cached

RHO_PRIOR = (1.0, 1.0)  # Normal(mean, std)
# Recursive fit, HF stage (on the LF data's standardised scale): HF_RHO_PRIOR on ρ (shared with
# NARGP) and Gamma(3, 54) on δ's variance: mode 1/27, σ_δ ≈ 0.19 LF std a priori, the size of
# the sim-to-car gaps measured (spread 0.17–0.27; README "A smaller δ for the car"). The shared
# Gamma(3, 6) put σ_δ at 0.58: with 2 HF laps the first proposals went where δ alone was
# uncertain, up to 1.0 (L∞) from the LF's best θ. The joint refinement (small LF sets) keeps
# DELTA_VARIANCE_PRIOR, under which its choice of mean convention was measured: with
# Gamma(3, 54) there the free constants won on Currin's design 11 at ρ = 1.59 (Emukit 0.97–1.02).
HF_DELTA_VARIANCE_PRIOR = (3.0, 54.0)
HF_RANDOM_STARTS = 2
JITTER = 1e-8
# Below this many LF points per input the LF GP alone is poorly determined (the 10·d rule for
# computer experiments, Loeppky, Sacks & Welch 2009), so the recursive fit is refined jointly.
MIN_LF_PER_DIM = 10
# From this many HF points per coefficient of a linear trend (d + 1 of them), δ's mean may be
# the trend β₀ + βᵀx (Kennedy & O'Hagan's regression mean h(x)ᵀβ), integrated out like β₀, if
# BIC prefers it; below it a constant: a trend fitted to fewer points takes what ρ and δ should
# explain (always on at 3·d, Currin's 8 HF points in 2-D: one of five designs 1.00 → 1.12).
LINEAR_DELTA_MIN_HF_PER_COEF = 3
# The refinement's δ-variance prior (``empirical_delta_variance_prior``).
EMPIRICAL_DELTA_SHAPE = 1.5
EMPIRICAL_DELTA_MIN_HF = 3
DELTA_VARIANCE_FLOOR = 1e-3


class AR1Kernel(Kernel):
    """k((x,i),(x',j)) = v_i v_j k_L(x,x') + [i=j=1] k_δ(x,x') on inputs [x, fidelity].

    k_L and k_δ are scaled Matérn-5/2 ARD kernels. Both are evaluated in one batched pass
    (lengthscales stacked as [2, d]: row 0 = LF, row 1 = δ): this halves the autograd work per
    likelihood evaluation, which is what the fit's time is made of at ~100 points.
    """

    has_lengthscale = False

    def __init__(
        self,
        d: int,
        rho_prior: tuple[float, float] | None = RHO_PRIOR,
        lengthscale_prior: tuple[float, float] | Prior | None = LENGTHSCALE_PRIOR,
        delta_variance_prior: tuple[float, float] | None = None,
    ) -> None:
        """Priors are for joint fits (None: none); ``lengthscale_prior`` (a Gamma (shape, rate)
        pair or a prior) covers both kernels' lengthscales, ``delta_variance_prior`` is a Gamma
        on δ's signal variance."""
        super().__init__()
        a, b = LENGTHSCALE_PRIOR
        zeros = torch.zeros(2, d, dtype=DTYPE)
        self.register_parameter("raw_lengthscales", torch.nn.Parameter(zeros))
        self.register_constraint("raw_lengthscales", Positive())
        if lengthscale_prior is not None:
            self.register_prior(
                "lengthscale_prior",
                GammaPrior(*lengthscale_prior) if isinstance(lengthscale_prior, tuple)
                else lengthscale_prior,
                lambda m: m.lengthscales,
                lambda m, v: m._set("lengthscales", v),
            )
        self.register_parameter("raw_outputscales", torch.nn.Parameter(zeros[:, 0].clone()))
        self.register_constraint("raw_outputscales", Positive())
        if delta_variance_prior is not None:
            self.register_prior(
                "delta_variance_prior", GammaPrior(*delta_variance_prior), lambda m: m.outputscales[1]
            )
        self.register_parameter("rho", torch.nn.Parameter(torch.tensor(1.0, dtype=DTYPE)))
        if rho_prior is not None:
            self.register_prior("rho_prior", NormalPrior(*rho_prior), lambda m: m.rho)
        self.lengthscales = torch.full((2, d), gamma_mode(a, b), dtype=DTYPE)
        self.outputscales = torch.tensor([1.0, 0.1], dtype=DTYPE)

    @property
    def lengthscales(self) -> Tensor:
        """[2, d]: row 0 the LF kernel's lengthscales, row 1 the δ kernel's."""
        return self.raw_lengthscales_constraint.transform(self.raw_lengthscales)

    @lengthscales.setter
    def lengthscales(self, value: Tensor) -> None:
        self._set("lengthscales", value)

    @property
    def outputscales(self) -> Tensor:
        """[2]: signal variances of k_L and k_δ (standardised output scale)."""
        return self.raw_outputscales_constraint.transform(self.raw_outputscales)

    @outputscales.setter
    def outputscales(self, value: Tensor) -> None:
        self._set("outputscales", value)

    def _set(self, name: str, value: Tensor) -> None:
        raw = getattr(self, f"raw_{name}")
        value = torch.as_tensor(value, dtype=DTYPE).expand_as(raw)
        constraint = getattr(self, f"raw_{name}_constraint")
        self.initialize(**{f"raw_{name}": constraint.inverse_transform(value)})

    def forward(self, x1: Tensor, x2: Tensor, diag: bool = False, **params: Any) -> Tensor:
        f1, f2 = x1[..., -1], x2[..., -1]
        ls = self.lengthscales.unsqueeze(-2)  # [2, 1, d]
        a = x1[..., :-1].unsqueeze(-3) / ls  # [..., 2, n, d]
        b = x2[..., :-1].unsqueeze(-3) / ls
        if diag:
            r2 = (a - b).pow(2).sum(-1)  # [..., 2, n]
        else:
            sq_a, sq_b = a.pow(2).sum(-1), b.pow(2).sum(-1)
            r2 = sq_a.unsqueeze(-1) + sq_b.unsqueeze(-2) - 2.0 * a @ b.transpose(-1, -2)
        r = r2.clamp_min(1e-30).sqrt()  # clamp: finite gradient at r = 0
        s5r = math.sqrt(5.0) * r
        k = (1.0 + s5r + s5r.pow(2) / 3.0) * torch.exp(-s5r)
        axis = -2 if diag else -3  # the [LF, δ] axis
        k = k * self.outputscales.view(2, *([1] * (-axis - 1)))
        k_lf, k_delta = k.select(axis, 0), k.select(axis, 1)
        v1, v2 = 1.0 + (self.rho - 1.0) * f1, 1.0 + (self.rho - 1.0) * f2
        if diag:
            return v1 * v2 * k_lf + f1 * f2 * k_delta
        return (v1.unsqueeze(-1) * v2.unsqueeze(-2)) * k_lf + (
            f1.unsqueeze(-1) * f2.unsqueeze(-2)
        ) * k_delta


class FidelityNoise(Noise):
    """One noise variance per fidelity, chosen by the input's last column."""

    def __init__(self, bounds: tuple[float, float]) -> None:
        super().__init__()
        self.register_parameter("raw_noise", torch.nn.Parameter(torch.zeros(2, dtype=DTYPE)))
        self.register_constraint("raw_noise", noise_interval(bounds))

    @property
    def noise(self) -> Tensor:
        return self.raw_noise_constraint.transform(self.raw_noise)

    @noise.setter
    def noise(self, value: Tensor) -> None:
        value = torch.as_tensor(value, dtype=DTYPE).expand(2)
        self.initialize(raw_noise=self.raw_noise_constraint.inverse_transform(value))

    def forward(self, *params: Any, shape: torch.Size | None = None, **kwargs: Any):
        X = params[0] if torch.is_tensor(params[0]) else params[0][0]
        fid = X[..., -1]
        lf, hf = self.noise[0], self.noise[1]
        return DiagLinearOperator(lf + (hf - lf) * fid)


class FidelityConstantMean(Mean):
    """A constant mean per fidelity: c_L for LF rows, c_H (= ρ c_L + E[δ]) for HF rows, plus on
    HF rows the fixed trend ``hf_slope``ᵀx of δ's linear mean (zero unless the HF stage fitted
    one: ``LINEAR_DELTA_MIN_HF_PER_COEF``)."""

    def __init__(self, d: int) -> None:
        super().__init__()
        self.register_parameter("constants", torch.nn.Parameter(torch.zeros(2, dtype=DTYPE)))
        self.register_buffer("hf_slope", torch.zeros(d, dtype=DTYPE))

    def forward(self, x: Tensor) -> Tensor:
        fid = x[..., -1]
        hf = self.constants[1] + x[..., :-1] @ self.hf_slope
        return self.constants[0] + (hf - self.constants[0]) * fid


class RawZeroMean(Mean):
    """Zero in the outputs' own units, for both fidelities: −C/S on the standardised scale,
    with (C, S) the standardisation.

    Emukit's and Kennedy & O'Hagan's convention: the GPs' variance, not a free constant, carries
    the outputs' level, so the HF level as well as the HF shape tells ρ (HF ≈ ρ·LF in raw units):
    one of the two conventions of the joint fit on a small LF set (``_fit_recursive``, step 3).
    """

    def __init__(self, offset: float) -> None:
        super().__init__()
        self.offset = float(offset)

    def forward(self, x: Tensor) -> Tensor:
        return torch.full_like(x[..., -1], -self.offset)


class AR1GP(SingleTaskGP):
    """The AR1 model; data are stacked as [X, fidelity] rows, LF first."""

    def __init__(
        self,
        X_lf: Tensor,
        Y_lf: Tensor,
        X_hf: Tensor,
        Y_hf: Tensor,
        *,
        noise_bounds: tuple[float, float] = NOISE_BOUNDS,
        standardize: tuple[float, float] | None = None,
        lengthscale_prior: tuple[float, float] | Prior | None = LENGTHSCALE_PRIOR,
        rho_prior: tuple[float, float] | None = RHO_PRIOR,
        delta_variance_prior: tuple[float, float] | None = None,
        raw_zero_mean: bool = False,
    ) -> None:
        """``raw_zero_mean``: ``RawZeroMean`` (needs ``standardize``) instead of a free constant
        per fidelity."""
        d = X_lf.shape[-1] if X_lf.shape[0] else X_hf.shape[-1]
        X = torch.cat([_with_fidelity(X_lf, 0.0), _with_fidelity(X_hf, 1.0)], dim=0)
        Y = torch.cat([Y_lf, Y_hf], dim=0)
        likelihood = _GaussianLikelihoodBase(noise_covar=FidelityNoise(noise_bounds))
        # ONE mean/scale for both fidelities (per-fidelity scaling would rescale ρ): pooled over
        # both by default, or the given (centre, scale) — the recursive fit uses the LF data's.
        if raw_zero_mean and standardize is None:
            raise ValueError("a raw zero mean needs a given standardisation (centre, scale)")
        transform = Standardize(m=1) if standardize is None else FixedStandardize(*standardize)
        kernel = AR1Kernel(d, rho_prior=rho_prior, lengthscale_prior=lengthscale_prior,
                           delta_variance_prior=delta_variance_prior)
        mean = (RawZeroMean(standardize[0] / standardize[1]) if raw_zero_mean
                else FidelityConstantMean(d))
        super().__init__(
            X,
            Y,
            likelihood=likelihood,
            covar_module=kernel,
            mean_module=mean,
            outcome_transform=transform,
        )
        self.d = d

    @property
    def rho(self) -> float:
        return float(self.covar_module.rho.detach())

    def posterior(
        self,
        X: Tensor,
        output_indices: list[int] | None = None,
        observation_noise: bool | Tensor = False,
        posterior_transform: Any = None,
        fidelity: float = 1.0,
        **kwargs: Any,
    ) -> GPyTorchPosterior:
        """Posterior at fidelity ``fidelity`` (1 = HF, the default) for X [..., q, d]."""
        if X.shape[-1] != self.d:
            raise ValueError(f"X must have d={self.d} columns (no fidelity column), got {X.shape}")
        return super().posterior(
            _with_fidelity(X, fidelity),
            output_indices=output_indices,
            observation_noise=observation_noise,
            posterior_transform=posterior_transform,
            **kwargs,
        )


def _with_fidelity(X: Tensor, fidelity: float) -> Tensor:
    return torch.cat([X, torch.full_like(X[..., :1], fidelity)], dim=-1)


def _perturb(model: AR1GP, gen: torch.Generator) -> None:
    """Restart point: lengthscales from their prior, ρ from N(1, 0.5²), a random small δ scale."""
    k = model.covar_module
    k.lengthscales = sample_gamma(LENGTHSCALE_PRIOR, k.lengthscales.shape, gen)
    k.rho.data.fill_(1.0 + 0.5 * torch.randn(1, generator=gen, dtype=DTYPE).item())
    k.outputscales = torch.tensor([1.0, 0.02 + 0.3 * torch.rand(1, generator=gen).item()])


def fit_ar1(
    X_lf: np.ndarray | Tensor,
    Y_lf: np.ndarray | Tensor,
    X_hf: np.ndarray | Tensor,
    Y_hf: np.ndarray | Tensor,
    *,
    seed: int | None = None,
    restarts: int = 2,
    noise_bounds: tuple[float, float] = NOISE_BOUNDS,
    maxiter: int = DEFAULT_MAXITER,
    prior: str = DEFAULT_PRIOR,
) -> AR1GP:
    """Fit AR1 on both fidelities.

    ``prior="auto"`` (default): the recursive fit (module docstring); ``prior="paper"``: the
    paper's joint evidence maximisation with Gamma(3, 6) priors, best of ``restarts`` starts.
    """
    Xl, Yl, Xh, Yh = as_two_fidelities(X_lf, Y_lf, X_hf, Y_hf, "AR1")
    if check_prior(prior) == "paper":
        model = AR1GP(Xl, Yl, Xh, Yh, noise_bounds=noise_bounds)
        fit_with_restarts(
            model, lambda g: _perturb(model, g), restarts=restarts, seed=seed, maxiter=maxiter
        )
        return model
    return _fit_recursive(Xl, Yl, Xh, Yh, seed=seed, noise_bounds=noise_bounds, maxiter=maxiter)


# --- the recursive fit (prior="auto") ------------------------------------------------------------


def _fit_recursive(
    Xl: Tensor,
    Yl: Tensor,
    Xh: Tensor,
    Yh: Tensor,
    *,
    seed: int | None,
    noise_bounds: tuple[float, float],
    maxiter: int,
) -> AR1GP:
    d = Xl.shape[-1]
    # One start: with the LF set's ~80 points the evidence has one clear basin, and this fit is
    # most of a first proposal's time (the HF stage below is ~0.1 s).
    lf = fit_sfgp_cached(Xl, Yl, seed=0, restarts=1, noise_bounds=noise_bounds, prior="auto")
    centre, scale = float(lf.outcome_transform.means), float(lf.outcome_transform.stdvs)
    with torch.no_grad():
        post = lf.posterior(Xh)
        mu = (post.mean.squeeze(-1) - centre) / scale  # LF posterior at the HF points, LF units
        cov = post.distribution.covariance_matrix / scale**2
    y = (Yh.squeeze(-1) - centre) / scale
    stage = {"seed": seed, "noise_bounds": noise_bounds, "maxiter": maxiter}
    hf = _fit_hf_stage(Xh, y, mu, cov, d, trend=False, **stage)
    if Xh.shape[0] >= LINEAR_DELTA_MIN_HF_PER_COEF * (d + 1):
        starts = [hf["params"], _trend_start(Xh, y, mu, hf["params"])]
        with_trend = _fit_hf_stage(Xh, y, mu, cov, d, trend=True, starts=starts, **stage)
        # BIC between the two means: the plug-in likelihood, ½·ln n per extra coefficient
        if with_trend["profile"] + 0.5 * d * math.log(Xh.shape[0]) < hf["profile"]:
            hf = with_trend

    data, standardize = (Xl, Yl, Xh, Yh), (centre, scale)
    refine = Xl.shape[0] < MIN_LF_PER_DIM * d
    if not refine:  # steps 1-2 as they stand: the joint model only holds them
        model = _from_stages(data, lf, hf, standardize, noise_bounds)
    else:  # step 3 under both mean conventions; the better penalised posterior is kept
        fits, n = [], Xl.shape[0] + Xh.shape[0]
        for raw_zero in (True, False):
            delta_prior = empirical_delta_variance_prior(y, mu) if raw_zero else DELTA_VARIANCE_PRIOR
            candidate = _from_stages(data, lf, hf, standardize, noise_bounds,
                                     delta_prior=delta_prior, raw_zero=raw_zero)
            mll = ExactMarginalLogLikelihood(candidate.likelihood, candidate)
            loss = refine_map(mll, maxiter=maxiter) * n
            fits.append((loss if raw_zero else loss + math.log(n), candidate))  # BIC: ½·2·ln n
        model = min(fits, key=lambda fit: fit[0])[1]
    model.hf_fit = hf  # what the HF stage found (ρ, δ scale, β, restricted likelihood)
    model.refined = refine
    model.eval()
    return model


def _from_stages(
    data: tuple[Tensor, Tensor, Tensor, Tensor],
    lf: SingleTaskGP,
    hf: dict[str, Any],
    standardize: tuple[float, float],
    noise_bounds: tuple[float, float],
    *,
    delta_prior: tuple[float, float] | None = None,
    raw_zero: bool = False,
) -> AR1GP:
    """The joint model at the values steps 1-2 found. ``delta_prior``: step 3's priors, with this
    Gamma on δ's variance (None: no priors). ``raw_zero`` (step 3 only): the LF kernel starts with
    the level the LF constant carried, δ at most at its prior's mode."""
    Xl, Yl, Xh, Yh = data
    d = Xl.shape[-1]
    priors = delta_prior is not None
    model = AR1GP(
        Xl,
        Yl,
        Xh,
        Yh,
        noise_bounds=noise_bounds,
        standardize=standardize,
        lengthscale_prior=lengthscale_prior_for("auto", d) if priors else None,
        rho_prior=HF_RHO_PRIOR if priors else None,
        delta_variance_prior=delta_prior,
        raw_zero_mean=raw_zero,
    )
    lf_var = lf.covar_module.outputscale.detach().reshape(())
    delta_var = hf["outputscale"]
    c_lf = float(lf.mean_module.constant.detach())
    if raw_zero:
        a, b = delta_prior
        lf_var = lf_var + (c_lf + model.mean_module.offset) ** 2
        delta_var = delta_var.clamp(max=gamma_mode(a, b))
    else:
        model.mean_module.constants.data = torch.tensor(
            [c_lf, hf["rho"] * c_lf + hf["beta"]], dtype=DTYPE
        )
        model.mean_module.hf_slope.copy_(hf["slope"])
    k = model.covar_module
    k.lengthscales = torch.stack(
        [lf.covar_module.base_kernel.lengthscale.detach().reshape(d), hf["lengthscale"]]
    )
    k.outputscales = torch.stack([lf_var, delta_var])
    k.rho.data.fill_(hf["rho"])
    model.likelihood.noise_covar.noise = torch.stack(
        [lf.likelihood.noise.detach().reshape(()), hf["noise"]]
    )
    return model


def empirical_delta_variance_prior(y: Tensor, mu: Tensor) -> tuple[float, float]:
    """δ's variance prior for the joint refinement: Gamma(1.5, ·) with its mode at the HF points'
    mean squared departure from the LF posterior mean (ρ = 1; LF-standardised units), floored
    at ``DELTA_VARIANCE_FLOOR``: the data bound how big δ is, and the wide shape lets it grow
    ~3× past that. Below ``EMPIRICAL_DELTA_MIN_HF`` points there is no such bound: the
    refinement's Gamma(3, 6)."""
    if y.shape[0] < EMPIRICAL_DELTA_MIN_HF:
        return DELTA_VARIANCE_PRIOR
    mode = max(float((y - mu).pow(2).mean()), DELTA_VARIANCE_FLOOR)
    return EMPIRICAL_DELTA_SHAPE, (EMPIRICAL_DELTA_SHAPE - 1.0) / mode  # the rate with that mode


def _fit_hf_stage(
    Xh: Tensor,
    y: Tensor,
    mu: Tensor,
    cov: Tensor,
    d: int,
    *,
    trend: bool = False,
    starts: list[np.ndarray] | None = None,
    seed: int | None,
    noise_bounds: tuple[float, float],
    maxiter: int,
) -> dict[str, Any]:
    """MAP of (ρ, δ's variance and lengthscales, HF noise) on the HF data given the LF posterior.

    y ~ N(ρ·μ + β·1, ρ²·Σ + s²·K_δ + σ²·I) with μ, Σ the LF posterior at the HF points; β has a
    flat prior and is integrated out (restricted likelihood), so one HF point carries no
    information about ρ or s² and cannot drive them to 0. Cheap: matrices are n_HF × n_HF.
    ``trend``: δ's mean is β₀ + βᵀx, integrated the same way (H = [1, X]), so that an HF map
    that is ρ·LF plus a trend (Forrester's HF = 2·LF − 20x + 20) need not be read as ρ ≈ 1
    plus a short, wiggly δ. ``starts``: warm starting points, of which only the best-valued is
    optimised (default: the cold ``_hf_starts``, each screened). Returned: "beta" (β₀), "slope"
    (β, zeros without the trend), "profile" (−log likelihood at β̂ plus the priors, for choosing
    between the two means) and "params" (the optimum, packed)."""
    ls_prior = lengthscale_prior_for("auto", d)
    objective = HFStageLikelihood(
        Xh.numpy(), y.numpy(), mu.numpy(), cov.numpy(),
        trend=trend,
        rho_prior=HF_RHO_PRIOR,
        variance_prior=HF_DELTA_VARIANCE_PRIOR,
        lengthscale_prior=(float(ls_prior.loc), float(ls_prior.scale)),
        noise_bounds=noise_bounds,
        jitter=JITTER,
    )

    # Cheap schedule as in fit_with_restarts: every start a few iterations, the best polished.
    if starts is None:  # cold: every start a few iterations
        starts = _hf_starts(y, mu, d, ls_prior, seed)
        screened = [_minimise(objective, p0, SCREEN_MAXITER) for p0 in starts]
    else:  # warm: only the best-valued start goes on
        screened = [(_value(objective, p0), p0) for p0 in starts]
    screened = [r for r in screened if r is not None and math.isfinite(r[0])]
    if not screened:
        raise RuntimeError("AR1's HF-stage fit failed from every start (degenerate data?)")
    best = min(screened, key=lambda r: r[0])
    polished = _minimise(objective, best[1], maxiter)
    if polished is not None and polished[0] <= best[0]:
        best = polished
    _, _, beta, profile = objective.evaluate(best[1])
    rho, s2, ls, noise = objective.unpack(best[1])
    return {
        "rho": rho,
        "outputscale": torch.tensor(s2, dtype=DTYPE),
        "lengthscale": torch.as_tensor(ls, dtype=DTYPE),
        "noise": torch.tensor(noise, dtype=DTYPE),
        "beta": float(beta[0]),
        "slope": torch.as_tensor(beta[1:] if trend else np.zeros(d), dtype=DTYPE),
        "neg_log_posterior": best[0],
        "profile": float(profile),
        "params": best[1],
    }


def _trend_start(Xh: Tensor, y: Tensor, mu: Tensor, p_const: np.ndarray) -> np.ndarray:
    """The trend fit's second start (its first is the constant fit's optimum): ρ and δ's
    variance from least squares of y on [μ_L, 1, x], the constant fit's lengthscales and noise.
    Two warm starts, the best-valued one optimised, where the constant fit screens four cold
    ones: at 80 LF + 30 HF points that took the trend fit from 0.15-0.34 s of a 0.5-0.7 s fit
    to 0.04-0.12 s, at the same optimum."""
    A = torch.cat([mu[:, None], torch.ones_like(mu)[:, None], Xh], -1)
    coef = torch.linalg.lstsq(A, y[:, None]).solution.reshape(-1)
    return _regression_start(p_const, float(coef[0]), y - A @ coef)


def _regression_start(p: np.ndarray, rho: float, resid: Tensor) -> np.ndarray:
    """``p`` with ρ and δ's variance from a regression of the HF data on the LF posterior mean:
    its coefficient on μ_L and its residuals' variance (floored at 1e-3)."""
    s = p.copy()
    s[0] = rho
    s[1] = math.log(max(float(resid.var()), 1e-3))
    return s


def _hf_starts(y: Tensor, mu: Tensor, d: int, ls_prior: Prior, seed: int | None) -> list[np.ndarray]:
    """Prior modes with ρ = 1; with ≥ 3 HF points also ρ from regressing y on μ_L; then random."""
    mode_ls = math.log(prior_mode(ls_prior))
    mode_s2 = math.log(max(gamma_mode(*HF_DELTA_VARIANCE_PRIOR), 1e-3))
    base = np.concatenate([[1.0, mode_s2], np.full(d, mode_ls), [0.0]])
    starts = [base]
    n = y.shape[0]
    if n >= 3 and float(mu.std()) > 0:
        slope = float(((mu - mu.mean()) * (y - y.mean())).sum() / ((mu - mu.mean()) ** 2).sum())
        starts.append(_regression_start(base, slope, y - y.mean() - slope * (mu - mu.mean())))
    rng = np.random.default_rng(0 if seed is None else int(seed))
    for _ in range(HF_RANDOM_STARTS if n >= 2 else 0):
        s = base.copy()
        s[0] = 1.0 + 0.5 * rng.standard_normal()
        s[1] = mode_s2 + rng.standard_normal()
        s[2 : 2 + d] = mode_ls + 0.75 * rng.standard_normal(d)
        starts.append(s)
    return starts


def _value(objective: HFStageLikelihood, p: np.ndarray) -> float:
    """The objective at p, inf where it cannot be evaluated (not PD)."""
    try:
        value, *_ = objective.evaluate(p)
    except (LinAlgError, ValueError):
        return math.inf
    return value


def _minimise(
    objective: HFStageLikelihood, p0: np.ndarray, maxiter: int
) -> tuple[float, np.ndarray] | None:
    from scipy.optimize import minimize

    def f(p: np.ndarray) -> tuple[float, np.ndarray]:
        try:
            value, grad = objective(p)
        except (LinAlgError, ValueError):  # not PD at an extreme point: reject the step
            return 1e10, np.zeros_like(p)
        return (value, grad) if math.isfinite(value) else (1e10, np.zeros_like(p))

    bounds = [(-10.0, 10.0), (-12.0, 6.0)] + [(-4.0, 5.0)] * (len(p0) - 3) + [(-12.0, 12.0)]
    try:
        res = minimize(f, p0, jac=True, method="L-BFGS-B", bounds=bounds,
                       options={"maxiter": maxiter, "ftol": FTOL})
    except (LinAlgError, ValueError):
        return None
    return (float(res.fun), res.x) if np.isfinite(res.fun) and res.fun < 1e9 else None
