"""GP surrogates of the lap cost: one entry point, ``fit_model``, over three model kinds.

- ``"sfgp"``: single-fidelity GP on the HF data only (the SFGP-BO baseline).
- ``"ar1"``: Kennedy–O'Hagan auto-regressive two-fidelity GP, one exact GP over LF + HF.
- ``"nargp"``: Perdikaris et al.'s nonlinear auto-regressive GP with MC-propagated LF uncertainty.

Every fitted model is a BoTorch ``Model`` whose ``posterior(X)`` (X [..., q, d] in [0,1]^d, no
fidelity column) is the HIGH-fidelity posterior in original cost units, usable with BoTorch's
analytic LogEI/EI and ``optimize_acqf``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from botorch.models.model import Model
from torch import Tensor

MODEL_KINDS = ("sfgp", "ar1", "nargp")

ArrayLike = np.ndarray | Tensor


def fit_model(
    kind: str,
    X_lf: ArrayLike,
    Y_lf: ArrayLike,
    X_hf: ArrayLike,
    Y_hf: ArrayLike,
    *,
    seed: int | None = None,
    **opts: Any,
) -> Model:
    """Fit the surrogate ``kind`` on LF and HF data (X [n, d] in [0,1], Y [n] or [n, 1]).

    ``opts`` go to the model's fit function (e.g. ``restarts``, ``noise_bounds``, and for
    ``nargp`` ``n_mc``). ``sfgp`` ignores the LF data by definition. Raises ValueError with a
    readable message on malformed data or an unknown kind.
    """
    if kind == "sfgp":
        from tuner.models.sfgp import fit_sfgp

        return fit_sfgp(X_hf, Y_hf, seed=seed, **opts)
    if kind == "ar1":
        from tuner.models.ar1 import fit_ar1

        return fit_ar1(X_lf, Y_lf, X_hf, Y_hf, seed=seed, **opts)
    if kind == "nargp":
        from tuner.models.nargp import fit_nargp

        return fit_nargp(X_lf, Y_lf, X_hf, Y_hf, seed=seed, **opts)
    raise ValueError(f"unknown model kind {kind!r}; choose one of {', '.join(MODEL_KINDS)}")
