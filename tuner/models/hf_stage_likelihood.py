"""AR1's HF-stage objective: the restricted likelihood of the HF data given the LF posterior.

    y ~ N(ρ·μ + H·β, V),   V = ρ²·Σ + s²·K_δ + (σ² + jitter)·I,   β flat, integrated out

with μ, Σ the LF posterior at the HF points (LF-standardised units), K_δ a Matérn-5/2 ARD kernel
and H the basis of δ's mean ([1] or [1, x]). The negative log restricted likelihood is
½·(aᵀPa + log|V| + log|HᵀV⁻¹H|), a = y − ρμ, P = V⁻¹ − V⁻¹H(HᵀV⁻¹H)⁻¹HᵀV⁻¹, and its gradient
is closed-form (Harville 1977): for a parameter θ of V, ½·Σᵢⱼ (P − ααᵀ)ᵢⱼ (∂V/∂θ)ᵢⱼ with
α = Pa; for ρ through a, −μᵀα. Written in NumPy with that gradient because the matrices are
n_HF × n_HF (≤ ~30): at that size autograd's per-operation overhead was most of AR1's fit
(1.3 ms per evaluation, ~120 evaluations a proposal at 80 LF + 30 HF).

Parameters, packed as the fit optimises them: p = [ρ, log s², log ℓ₁..ℓ_d, u] with the noise
σ² = lo + (hi − lo)·sigmoid(u). Priors (negative log, up to constants): Normal on ρ, Gamma on
s², LogNormal on each ℓ.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import cho_factor, cho_solve

SQRT5 = math.sqrt(5.0)


class HFStageLikelihood:
    """−log restricted posterior of (ρ, s², ℓ, σ²) and its gradient, for fixed data and priors.

    ``rho_prior`` (mean, std), ``variance_prior`` (Gamma shape, rate), ``lengthscale_prior``
    (LogNormal loc, scale), ``noise_bounds`` (lo, hi) on σ². ``trend``: δ's mean is β₀ + βᵀx
    instead of β₀.
    """

    def __init__(
        self,
        X: np.ndarray,
        y: np.ndarray,
        mu: np.ndarray,
        cov: np.ndarray,
        *,
        trend: bool,
        rho_prior: tuple[float, float],
        variance_prior: tuple[float, float],
        lengthscale_prior: tuple[float, float],
        noise_bounds: tuple[float, float],
        jitter: float,
    ) -> None:
        X = np.asarray(X, dtype=float)
        self.n, self.d = X.shape
        self.y, self.mu, self.cov = (np.asarray(a, dtype=float) for a in (y, mu, cov))
        self.r2 = (X[:, None, :] - X[None, :, :]) ** 2  # [n, n, d]
        ones = np.ones((self.n, 1))
        self.H = np.hstack([ones, X]) if trend else ones
        self.rho_prior, self.variance_prior = rho_prior, variance_prior
        self.lengthscale_prior, self.noise_bounds, self.jitter = lengthscale_prior, noise_bounds, jitter

    def unpack(self, p: np.ndarray) -> tuple[float, float, np.ndarray, float]:
        """(ρ, s², ℓ, σ²) from the packed parameters."""
        lo, hi = self.noise_bounds
        return float(p[0]), math.exp(p[1]), np.exp(p[2 : 2 + self.d]), lo + (hi - lo) * _sigmoid(p[2 + self.d])

    def __call__(self, p: np.ndarray) -> tuple[float, np.ndarray]:
        """Value and gradient; raises numpy's LinAlgError where V or HᵀV⁻¹H is not positive definite."""
        value, grad, _, _ = self.evaluate(p, gradient=True)
        return value, grad

    def evaluate(
        self, p: np.ndarray, gradient: bool = False
    ) -> tuple[float, np.ndarray | None, np.ndarray, float]:
        """(value, gradient or None, β̂, profile): ``profile`` is −log likelihood at β = β̂ plus
        the priors (the plug-in value that BIC compares between the two means)."""
        p = np.asarray(p, dtype=float)
        rho, s2, ls, noise = self.unpack(p)
        scaled_r = np.sqrt(np.maximum(self.r2 @ (1.0 / ls**2), 1e-30)) * SQRT5  # √5·r
        e = np.exp(-scaled_r)
        K = (1.0 + scaled_r + scaled_r**2 / 3.0) * e
        V = rho**2 * self.cov + s2 * K
        V[np.diag_indices(self.n)] += noise + self.jitter
        c = cho_factor(V, lower=True, check_finite=False)
        a = self.y - rho * self.mu
        Vi_a, Vi_H = cho_solve(c, a, check_finite=False), cho_solve(c, self.H, check_finite=False)
        HVH = self.H.T @ Vi_H
        hc = cho_factor(HVH, lower=True, check_finite=False)
        beta = cho_solve(hc, self.H.T @ Vi_a, check_finite=False)
        alpha = Vi_a - Vi_H @ beta  # P·a
        quad = float(a @ alpha)
        log_det_v = 2.0 * float(np.log(np.diag(c[0])).sum())
        log_det_h = 2.0 * float(np.log(np.diag(hc[0])).sum())

        (rho_m, rho_s), (va, vb) = self.rho_prior, self.variance_prior
        ls_loc, ls_scale = self.lengthscale_prior
        log_ls = p[2 : 2 + self.d]
        nlp = (
            0.5 * ((rho - rho_m) / rho_s) ** 2
            - (va - 1.0) * p[1] + vb * s2
            + float((log_ls + (log_ls - ls_loc) ** 2 / (2.0 * ls_scale**2)).sum())
        )
        value = 0.5 * (quad + log_det_v + log_det_h) + nlp
        profile = 0.5 * (quad + log_det_v) + nlp
        if not gradient:
            return value, None, beta, profile

        Vi = cho_solve(c, np.eye(self.n), check_finite=False)
        P = Vi - Vi_H @ cho_solve(hc, Vi_H.T, check_finite=False)
        W = P - np.outer(alpha, alpha)  # ½·Σ W ∘ ∂V/∂θ is ∂(−log restricted likelihood)/∂θ
        grad = np.empty_like(p)
        grad[0] = rho * float((W * self.cov).sum()) - float(self.mu @ alpha) + (rho - rho_m) / rho_s**2
        grad[1] = 0.5 * s2 * float((W * K).sum()) - (va - 1.0) + vb * s2
        # ∂K/∂log ℓ_k = (5/3)(1 + √5 r) e^{−√5 r} · r²_k / ℓ_k²
        G = W * ((1.0 + scaled_r) * e) * (5.0 / 3.0)
        grad[2 : 2 + self.d] = (
            0.5 * s2 * np.einsum("ij,ijk->k", G, self.r2) / ls**2
            + 1.0 + (log_ls - ls_loc) / ls_scale**2
        )
        lo, hi = self.noise_bounds
        sig = _sigmoid(p[2 + self.d])
        grad[2 + self.d] = 0.5 * (hi - lo) * sig * (1.0 - sig) * float(np.trace(W))
        return value, grad, beta, profile


def _sigmoid(u: float) -> float:
    return 1.0 / (1.0 + math.exp(-u)) if u >= 0 else math.exp(u) / (1.0 + math.exp(u))

