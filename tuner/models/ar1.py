"""AR1 (Kennedy–O'Hagan) two-fidelity GP as ONE exact GP over the LF and HF data.

    g_H(x) = ρ·g_L(x) + δ(x),   g_L ⟂ δ
    k((x,i),(x',j)) = v_i·v_j·k_L(x,x') + [i = j = HF]·k_δ(x,x'),   v = (1, ρ)

BoTorch has no AR1, so the kernel is written here over inputs with an appended fidelity column
(0 = LF, 1 = HF). All hyperparameters (both kernels, ρ, per-fidelity means and noises) are
trained jointly by the marginal likelihood, so LF and HF designs need not be nested.

Priors and scaling (choices documented because they decide whether the fit is sane):
- k_L and k_δ: scaled Matérn-5/2 ARD. Gamma(3, 6) on the LF lengthscales as in the paper, and the
  SAME Gamma(3, 6) on the δ lengthscales: the bias is a priori as smooth as the LF function, which
  keeps δ from collapsing into white noise when HF data are few.
- ρ: unconstrained real (may be negative), Normal(1, 1) prior — the fidelities are assumed
  positively related but ρ = 2 or ρ = −0.5 remain well within reach of the data.
- Outputs are standardised with ONE mean and ONE scale pooled over both fidelities. Per-fidelity
  scaling would silently rescale ρ (and is what makes raw-output fits degenerate).
- Mean: one constant per fidelity. The HF constant c_H equals ρ·c_L + E[δ]; fitting c_H freely is
  the same model with E[δ] = c_H − ρ·c_L.
- Noise: one variance per fidelity, each boxed into ``noise_bounds`` on the standardised scale.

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
from gpytorch.priors import GammaPrior, NormalPrior
from linear_operator.operators import DiagLinearOperator
from torch import Tensor

from tuner.models._common import (
    DEFAULT_MAXITER,
    DTYPE,
    LENGTHSCALE_PRIOR,
    NOISE_BOUNDS,
    as_two_fidelities,
    fit_with_restarts,
    noise_interval,
    sample_gamma,
)

RHO_PRIOR = (1.0, 1.0)  # Normal(mean, std)


class AR1Kernel(Kernel):
    """k((x,i),(x',j)) = v_i v_j k_L(x,x') + [i=j=1] k_δ(x,x') on inputs [x, fidelity].

    k_L and k_δ are scaled Matérn-5/2 ARD kernels. Both are evaluated in one batched pass
    (lengthscales stacked as [2, d]: row 0 = LF, row 1 = δ): this halves the autograd work per
    likelihood evaluation, which is what the fit's time is made of at ~100 points.
    """

    has_lengthscale = False

    def __init__(self, d: int, rho_prior: tuple[float, float] = RHO_PRIOR) -> None:
        super().__init__()
        a, b = LENGTHSCALE_PRIOR
        zeros = torch.zeros(2, d, dtype=DTYPE)
        self.register_parameter("raw_lengthscales", torch.nn.Parameter(zeros))
        self.register_constraint("raw_lengthscales", Positive())
        self.register_prior(
            "lengthscale_prior",
            GammaPrior(a, b),
            lambda m: m.lengthscales,
            lambda m, v: m._set("lengthscales", v),
        )
        self.register_parameter("raw_outputscales", torch.nn.Parameter(zeros[:, 0].clone()))
        self.register_constraint("raw_outputscales", Positive())
        self.register_parameter("rho", torch.nn.Parameter(torch.tensor(1.0, dtype=DTYPE)))
        self.register_prior("rho_prior", NormalPrior(*rho_prior), lambda m: m.rho)
        self.lengthscales = torch.full((2, d), (a - 1.0) / b, dtype=DTYPE)  # prior mode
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
    """A constant mean per fidelity: c_L for LF rows, c_H (= ρ c_L + E[δ]) for HF rows."""

    def __init__(self) -> None:
        super().__init__()
        self.register_parameter("constants", torch.nn.Parameter(torch.zeros(2, dtype=DTYPE)))

    def forward(self, x: Tensor) -> Tensor:
        fid = x[..., -1]
        return self.constants[0] + (self.constants[1] - self.constants[0]) * fid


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
    ) -> None:
        d = X_lf.shape[-1] if X_lf.shape[0] else X_hf.shape[-1]
        X = torch.cat([_with_fidelity(X_lf, 0.0), _with_fidelity(X_hf, 1.0)], dim=0)
        Y = torch.cat([Y_lf, Y_hf], dim=0)
        likelihood = _GaussianLikelihoodBase(noise_covar=FidelityNoise(noise_bounds))
        super().__init__(
            X,
            Y,
            likelihood=likelihood,
            covar_module=AR1Kernel(d),
            mean_module=FidelityConstantMean(),
            outcome_transform=Standardize(m=1),  # pooled over both fidelities: ONE mean/scale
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
) -> AR1GP:
    """Fit AR1 jointly on both fidelities; best marginal likelihood over ``restarts`` starts."""
    Xl, Yl, Xh, Yh = as_two_fidelities(X_lf, Y_lf, X_hf, Y_hf, "AR1")
    model = AR1GP(Xl, Yl, Xh, Yh, noise_bounds=noise_bounds)
    fit_with_restarts(
        model, lambda g: _perturb(model, g), restarts=restarts, seed=seed, maxiter=maxiter
    )
    return model
