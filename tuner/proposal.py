"""What a proposal is asked with and what it answers — torch-free, so that the session engine
and the console can hold (and unpickle, from a worker process) both without importing torch."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class ProposalRequest:
    """Everything a proposer is called with for trial ``number``: the model's training data and
    options, and the seed. One rule for the session and the console's background fit, so the
    fit the worker precomputes is exactly the one the session asks for."""

    number: int
    X_lf: np.ndarray
    Y_lf: np.ndarray
    X_hf: np.ndarray
    Y_hf: np.ndarray
    kind: str
    acquisition: str
    seed: int
    #: Failure-aware only: g = log(limit usage) per LF and HF point, p_min, and the search box.
    G_lf: np.ndarray | None = None
    G_hf: np.ndarray | None = None
    p_min: float | None = None
    bounds: np.ndarray | None = None

    @property
    def data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return self.X_lf, self.Y_lf, self.X_hf, self.Y_hf

    @property
    def options(self) -> dict[str, Any]:
        """The proposer's keyword arguments."""
        opts: dict[str, Any] = {"kind": self.kind, "acquisition": self.acquisition,
                                "seed": self.seed}
        if self.G_lf is not None:
            opts.update(G_lf=self.G_lf, G_hf=self.G_hf, p_min=self.p_min)
        if self.bounds is not None:
            opts["bounds"] = self.bounds
        return opts


@dataclass
class Proposal:
    """One proposed θ with what the model believed about it when proposing."""

    theta: np.ndarray  # [d] in [0,1]
    mean: float  # predicted HF cost (original units)
    std: float  # predicted HF std
    acq_value: float | None  # acquisition value (log-EI for "logei"); None for the LF-only one
    rho: float | None  # AR1's learned ρ (None for other kinds)
    kind: str
    fit_seconds: float
    acq_seconds: float
    p_complete: float | None = None  # P(lap completes) by the feasibility model (failure-aware)

    def __post_init__(self) -> None:
        # plain Python / numpy values only: no tensor may ride along into a pickle
        self.theta = np.asarray(self.theta, dtype=float)
        self.mean, self.std = float(self.mean), float(self.std)
        self.acq_value = None if self.acq_value is None else float(self.acq_value)
        self.rho = None if self.rho is None else float(self.rho)
        self.kind = str(self.kind)
        self.fit_seconds, self.acq_seconds = float(self.fit_seconds), float(self.acq_seconds)
        self.p_complete = None if self.p_complete is None else float(self.p_complete)
