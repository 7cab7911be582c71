"""Pieces every GP model of the tuner shares: data checks, priors, kernels, a multi-restart fit.

One place for the modelling conventions of Zhao et al. (Sec. IV): Matérn-5/2 kernels with ARD,
outputs standardised to zero mean / unit variance, and a Gaussian noise variance boxed into
[1e-5, 2e-4]. The noise box applies on the STANDARDISED output scale (the scale the GP is fitted
on), so it is a relative noise level: 2e-4 means a noise std of ~1.4 % of the output std.

Two prior sets (``prior=`` of every fit function, and of ``fit_model``):

- ``"auto"`` (default): the dimension-scaled lengthscale prior of Hvarfner et al. (2024), BoTorch's
  own default, LogNormal(√2 + ½·ln d, √3) — its mode, 0.205·√d, grows with the dimension as the
  typical distance between points does. Against Emukit on Currin (2-D), Park (4-D) and Borehole
  (8-D) (bench/emukit_compare.py, RMSE ratio, median of 5 designs) it took AR1 / NARGP / SFGP on
  Borehole from 6.6 / 5.0 / 2.1 (paper) to 0.99 / 0.79 / 1.6, on Park from 1.24 / 4.7 / 1.25 to
  0.82 / 2.2 / 1.04; on Currin AR1 is worse (1.08 → 1.33, before its joint refinement below 10·d
  LF points; NARGP 1.21 → 1.18, SFGP 1.23 → 1.09).
  Not moved towards Emukit's unregularised fit: shifting the location by +2 or +3 brings SFGP to
  parity with Emukit (~1.0) but made SFGP-BO worse on the tuning problem (study1, 10 trials:
  regret after 10 laps 0.051 → 0.058 / 0.061, failed proposals 43 → 69 / 74). Choosing per fit
  between the location and +3 by leave-one-out predictive density gave parity too (0.995 / 0.997 /
  1.001; on designs 10–19 1.00 / 0.96 / 0.94, where this prior gives 0.98 / 1.66 / 1.38) and the
  same cost: it chose +3 in 81 of study1's 170 SFGP-BO fits, and failed proposals went 43 → 70
  (regret after 5 / 10 / 20 laps 0.064 → 0.071, 0.051 → 0.052, 0.037 → 0.038).
- ``"paper"``: Gamma(3, 6) on every lengthscale (shape 3, rate 6: mean 0.5, mode 1/3 on the [0,1]
  inputs), as the paper states for its 6-D θ; with it AR1 is the paper's joint fit (see ar1.py).

Units: every prior acts on standardised outputs, so the models read the same maps in any units
(tests/test_models.py, ``..._in_any_units``: outputs × 1e-3 and × 1e4). The floor is GPyTorch's:
it rounds every posterior variance up to 1e-10 in the outputs' own units (std 1e-5). Measured on
a 6-D map of unit spread scaled by c (40 LF, 3 HF): means and stds as at c = 1 to 5 digits for c
from 1e-2 to 1e6; at 1e-3 NARGP's MC propagation of the floored LF variance moves its std by
~1 %, at 1e-4 the floor takes every model's std near the data, and below 1e-5 it is all there
is. J is 0.1–1 by construction.

The "auto" HF side of AR1 and NARGP shares ``HF_RHO_PRIOR`` and fits on the LF data's
standardised scale (``FixedStandardize``): a few HF points cannot set a scale. NARGP and AR1's
joint refinement take ``DELTA_VARIANCE_PRIOR``; AR1's recursive HF stage has a narrower one of
its own (``tuner.models.ar1.HF_DELTA_VARIANCE_PRIOR``).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable

import numpy as np
import torch
from botorch.models.transforms.outcome import Standardize
from botorch.optim.fit import fit_gpytorch_mll_scipy
from gpytorch.constraints import Interval
from gpytorch.kernels import MaternKernel, ScaleKernel
from gpytorch.mlls import ExactMarginalLogLikelihood
from gpytorch.priors import GammaPrior, LogNormalPrior, Prior
from torch import Tensor

DTYPE = torch.float64
LENGTHSCALE_PRIOR = (3.0, 6.0)  # Gamma(concentration, rate), as in the paper
PRIOR_SETS = ("auto", "paper")
DEFAULT_PRIOR = "auto"
NOISE_BOUNDS = (1e-5, 2e-4)  # noise variance on the standardised output scale
DEFAULT_MAXITER = 200
# prior="auto", the HF side of AR1 and NARGP, on the scale each fits the HF data on:
# the fidelities are a priori alike (ρ near 1): ρ = 0 costs 2 nats, a sign flip 4.5 — a pair of
# HF points that happen to cost the same can no longer switch the LF map off (N(1, 1) let them).
HF_RHO_PRIOR = (1.0, 0.5)  # Normal(mean, std)
# δ's variance for NARGP and AR1's joint refinement, Gamma(3, 6): mode 1/3, zero density at 0 —
# three failed laps at the same cost pull it down to ~0.1, not to 1e-5 (Gamma(2, 20) let them
# collapse the posterior: measured). AR1's HF stage trades some of that for early transfer: with
# its Gamma(3, 54) three such laps take ρ to 0.02–0.07 (bench/few_hf_fits.py).
DELTA_VARIANCE_PRIOR = (3.0, 6.0)
SCREEN_MAXITER = 10  # iterations each restart gets before the best one is polished
# L-BFGS-B relative-reduction tolerance. scipy's default (2.2e-9) spends half of the iterations
# on changes below 1e-5 nats per point; 1e-7 gives the same optimum to ~5 digits (measured).
FTOL = 1e-7


def as_inputs(X: np.ndarray | Tensor, name: str, d: int | None = None) -> Tensor:
    """X as a float64 tensor [n, d] with values in [0, 1]; a clear ValueError otherwise."""
    t = torch.as_tensor(np.asarray(X, dtype=np.float64) if not torch.is_tensor(X) else X)
    t = t.to(DTYPE)
    if t.dim() == 1 and t.numel() == 0:
        t = t.reshape(0, d or 0)
    if t.dim() != 2:
        raise ValueError(f"{name} must be a 2-D array [n, d], got shape {tuple(t.shape)}")
    if d is not None and t.shape[0] > 0 and t.shape[1] != d:
        raise ValueError(f"{name} has {t.shape[1]} columns, expected d={d}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} contains NaN or inf")
    if t.numel() and (t.min() < 0.0 or t.max() > 1.0):
        raise ValueError(f"{name} must lie in [0, 1]^d (inputs are normalised parameters)")
    return t


def as_targets(Y: np.ndarray | Tensor, name: str, n: int) -> Tensor:
    """Y as a float64 tensor [n, 1] (accepts [n] or [n, 1]); a clear ValueError otherwise."""
    t = torch.as_tensor(np.asarray(Y, dtype=np.float64) if not torch.is_tensor(Y) else Y)
    t = t.to(DTYPE).reshape(-1, 1) if t.dim() <= 1 or t.shape[-1] == 1 else t
    if t.dim() != 2 or t.shape[1] != 1:
        raise ValueError(f"{name} must have shape [n] or [n, 1], got {tuple(t.shape)}")
    if t.shape[0] != n:
        raise ValueError(f"{name} has {t.shape[0]} values but its inputs have {n} rows")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} contains NaN or inf")
    return t


def as_two_fidelities(X_lf, Y_lf, X_hf, Y_hf, model: str) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Validated (X_lf, Y_lf, X_hf, Y_hf) tensors for a model that needs both fidelities."""
    Xl = as_inputs(X_lf, "X_lf")
    Xh = as_inputs(X_hf, "X_hf", d=Xl.shape[1] if Xl.shape[0] else None)
    if Xl.shape[0] == 0 or Xh.shape[0] == 0:
        raise ValueError(f"{model} needs at least one LF and one HF observation")
    return Xl, as_targets(Y_lf, "Y_lf", Xl.shape[0]), Xh, as_targets(Y_hf, "Y_hf", Xh.shape[0])


def check_prior(prior: str) -> str:
    if prior not in PRIOR_SETS:
        raise ValueError(f"unknown prior set {prior!r}; choose one of {', '.join(PRIOR_SETS)}")
    return prior


def dim_scaled_loc(d: int) -> float:
    """Location of the dimension-scaled LogNormal lengthscale prior (Hvarfner et al. 2024)."""
    return math.sqrt(2.0) + 0.5 * math.log(max(d, 1))


DIM_SCALED_SCALE = math.sqrt(3.0)


def lengthscale_prior_for(prior: str, d: int) -> Prior:
    """The lengthscale prior of the set ``prior`` for a kernel over ``d`` inputs."""
    if check_prior(prior) == "paper":
        return GammaPrior(*LENGTHSCALE_PRIOR)
    return LogNormalPrior(dim_scaled_loc(d), DIM_SCALED_SCALE)


def gamma_mode(a: float, b: float) -> float:
    """Mode of Gamma(shape a ≥ 1, rate b): where fits start a Gamma-priored hyperparameter."""
    return (a - 1.0) / b


def prior_mode(p: Prior) -> float:
    """Mode of a Gamma or LogNormal lengthscale prior (where fits start), at least 0.1 for a
    Gamma."""
    if isinstance(p, GammaPrior):
        return max(gamma_mode(float(p.concentration), float(p.rate)), 0.1)
    if isinstance(p, LogNormalPrior):
        loc, scale = float(p.loc), float(p.scale)
        return math.exp(loc - scale**2)
    raise TypeError(f"no mode for {type(p).__name__}")


def matern_ard(
    d: int,
    *,
    active_dims: tuple[int, ...] | None = None,
    lengthscale_prior: tuple[float, float] | Prior | None = LENGTHSCALE_PRIOR,
    ard: bool = True,
    max_lengthscale: float | None = None,
) -> MaternKernel:
    """Matérn-5/2 with one lengthscale per input (one for all if not ``ard``), initialised at the
    prior's mode. ``lengthscale_prior``: a gpytorch prior, a (shape, rate) Gamma pair, or None;
    ``max_lengthscale``: an upper bound (default none).
    """
    prior = GammaPrior(*lengthscale_prior) if isinstance(lengthscale_prior, tuple) else lengthscale_prior
    constraint = None if max_lengthscale is None else Interval(1e-3, max_lengthscale)
    k = MaternKernel(
        nu=2.5,
        ard_num_dims=d if ard else None,
        active_dims=active_dims,
        lengthscale_prior=prior,
        lengthscale_constraint=constraint,
    )
    if prior is not None:
        set_lengthscale(k, torch.tensor(prior_mode(prior), dtype=DTYPE))
    return k.to(DTYPE)


def set_lengthscale(kernel: MaternKernel, value: Tensor) -> None:
    """Set lengthscales, kept strictly inside the kernel's bounds (an Interval's edge is ±inf raw)."""
    c = kernel.raw_lengthscale_constraint
    if isinstance(c, Interval):
        value = value.clamp(float(c.lower_bound) * 1.001, float(c.upper_bound) * 0.999)
    kernel.lengthscale = value


def scaled(
    kernel: MaternKernel, outputscale: float = 1.0, outputscale_prior: Prior | None = None
) -> ScaleKernel:
    """A signal variance on top of ``kernel`` (the base kernel keeps its own lengthscales)."""
    k = ScaleKernel(kernel, outputscale_prior=outputscale_prior).to(DTYPE)
    k.outputscale = outputscale
    return k


def noise_interval(bounds: tuple[float, float]) -> Interval:
    """Box constraint for a noise variance; the initial value is the box's geometric middle."""
    lo, hi = bounds
    if not 0.0 < lo < hi:
        raise ValueError(f"noise bounds must satisfy 0 < low < high, got {bounds}")
    return Interval(lo, hi, initial_value=math.sqrt(lo * hi))


def negative_mll(mll: ExactMarginalLogLikelihood) -> float:
    """-log evidence per data point (incl. priors) at the current hyperparameters."""
    model = mll.model
    model.train()
    with torch.no_grad():
        out = model(*model.train_inputs)
        inputs = [model.transform_inputs(X=x) for x in model.train_inputs]
        value = -mll(out, model.train_targets, *inputs).item()
    return value if math.isfinite(value) else math.inf


def fit_with_restarts(
    model: torch.nn.Module,
    perturb: Callable[[torch.Generator], None],
    *,
    restarts: int,
    seed: int | None,
    maxiter: int = DEFAULT_MAXITER,
    screen_maxiter: int = SCREEN_MAXITER,
) -> float:
    """Maximise the marginal likelihood (MAP with the priors) from several starts, keep the best.

    Start 0 is the model's own initialisation (prior modes); each further start calls
    ``perturb(generator)`` on a fresh copy of it. Cheap schedule: every start gets
    ``screen_maxiter`` L-BFGS-B iterations, then only the best is polished to convergence —
    restarts exist to escape bad basins, which shows within a few iterations, and a full fit
    per start would multiply the proposal time. Returns the best -log evidence per data point.
    """
    gen = torch.Generator().manual_seed(0 if seed is None else int(seed))
    mll = ExactMarginalLogLikelihood(model.likelihood, model)
    init_state = copy.deepcopy(model.state_dict())
    n_starts = max(1, restarts)
    best_state, best_loss = None, math.inf
    for start in range(n_starts):
        model.load_state_dict(init_state)
        if start > 0:
            perturb(gen)
        loss = _run_lbfgs(mll, maxiter if n_starts == 1 else screen_maxiter)
        if loss < best_loss:
            best_loss, best_state = loss, copy.deepcopy(model.state_dict())
    if best_state is None:
        raise RuntimeError("GP hyperparameter fit failed from every start (degenerate data?)")
    model.load_state_dict(best_state)
    if n_starts > 1:
        best_loss = refine_map(mll, best_loss, maxiter)
    model.eval()
    return best_loss


def refine_map(
    mll: ExactMarginalLogLikelihood, loss: float | None = None, maxiter: int = DEFAULT_MAXITER
) -> float:
    """L-BFGS-B from the model's current hyperparameters; kept only if it lowers ``loss`` (the
    current -log evidence per point, priors included; computed if not given), else the model is
    put back. Returns the loss the model now has. The model is left in train mode."""
    if loss is None:
        loss = negative_mll(mll)
    state = copy.deepcopy(mll.model.state_dict())
    refined = _run_lbfgs(mll, maxiter)
    if refined <= loss:
        return refined
    mll.model.load_state_dict(state)  # failed numerically or went uphill: keep what we had
    return loss


def _run_lbfgs(mll: ExactMarginalLogLikelihood, maxiter: int) -> float:
    """One L-BFGS-B run from the current hyperparameters; inf if it fails numerically."""
    mll.train()
    try:
        fit_gpytorch_mll_scipy(mll, options={"maxiter": maxiter, "ftol": FTOL})
    except Exception:  # noqa: BLE001 - e.g. a non-PD matrix from a bad start: just a bad start
        return math.inf
    return negative_mll(mll)


def sample_gamma(params: tuple[float, float], shape: torch.Size, gen: torch.Generator) -> Tensor:
    """Draws from Gamma(shape a, rate b) with integer a (a sum of a exponentials) using ``gen``.

    torch's own Gamma sampler cannot take a generator, and restarts must be reproducible.
    Draws are clipped to [0.05, 3] so a restart never starts from a degenerate lengthscale.
    """
    a, b = params
    if not float(a).is_integer():
        raise ValueError(f"sample_gamma needs an integer shape parameter, got {a}")
    u = torch.rand(*shape, int(a), generator=gen, dtype=DTYPE)
    return (-torch.log(u).sum(-1) / b).clamp(0.05, 3.0)


def sample_lengthscales(kernel: MaternKernel, gen: torch.Generator) -> None:
    """New lengthscales for a restart, drawn from (around) the kernel's prior."""
    set_lengthscale(kernel, sample_from_prior(kernel.lengthscale_prior, kernel.lengthscale.shape, gen))


def sample_from_prior(prior: Prior, shape: torch.Size, gen: torch.Generator) -> Tensor:
    """Restart lengthscales: Gamma draws as ``sample_gamma``; for the (very wide) LogNormal a
    log-normal spread of 0.75 around its mode, clipped to [0.025, 5·mode] — starting points, not
    prior draws (a draw of the √3-wide prior is often a lengthscale of 100)."""
    if isinstance(prior, GammaPrior):
        return sample_gamma((prior.concentration.item(), prior.rate.item()), shape, gen)
    mode = prior_mode(prior)
    z = torch.randn(*shape, generator=gen, dtype=DTYPE)
    return (mode * torch.exp(0.75 * z)).clamp(0.025, 5.0 * mode)


class FixedStandardize(Standardize):
    """``Standardize`` with a given centre and scale that training data do not overwrite."""

    def __init__(self, centre: float, scale: float) -> None:
        super().__init__(m=1)
        self.means = torch.full((1, 1), float(centre), dtype=DTYPE)
        self.stdvs = torch.full((1, 1), float(scale), dtype=DTYPE)
        self._stdvs_sq = self.stdvs.pow(2)
        self._is_trained = torch.tensor(True)

    def forward(
        self, Y: Tensor, Yvar: Tensor | None = None, X: Tensor | None = None
    ) -> tuple[Tensor, Tensor | None]:
        return (Y - self.means) / self.stdvs, None if Yvar is None else Yvar / self._stdvs_sq

    def subset_output(self, idcs: list[int]) -> FixedStandardize:
        if list(idcs) != [0]:
            raise RuntimeError("FixedStandardize has one output")
        return self
