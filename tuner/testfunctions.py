"""Two-fidelity test functions on [0,1]^d inputs, for checking the multi-fidelity models.

Each ``MultiFidelityFunction`` takes u in [0,1]^d and rescales to the function's native domain inside.
Formulas follow Xiong et al. (2013) and Emukit's ``test_functions.multi_fidelity``; where the two
differ, the choice is stated. numpy only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MultiFidelityFunction:
    """A (low, high) fidelity pair on [0,1]^d; ``low(u)``/``high(u)`` take u [n, d] → [n]."""

    name: str
    d: int
    low_native: Callable[[np.ndarray], np.ndarray]
    high_native: Callable[[np.ndarray], np.ndarray]
    lower: tuple[float, ...]
    upper: tuple[float, ...]

    def native(self, u: np.ndarray) -> np.ndarray:
        u = np.atleast_2d(np.asarray(u, dtype=np.float64))
        if u.shape[-1] != self.d:
            raise ValueError(f"{self.name} takes {self.d} inputs, got {u.shape[-1]}")
        lo, hi = np.asarray(self.lower), np.asarray(self.upper)
        return lo + u * (hi - lo)

    def low(self, u: np.ndarray) -> np.ndarray:
        return self.low_native(self.native(u))

    def high(self, u: np.ndarray) -> np.ndarray:
        return self.high_native(self.native(u))


# --- Forrester (1-D) ------------------------------------------------------------------------
FORRESTER_A, FORRESTER_B, FORRESTER_C = 0.5, 10.0, -5.0


def _forrester_high(x: np.ndarray) -> np.ndarray:
    x = x[:, 0]
    return (6.0 * x - 2.0) ** 2 * np.sin(12.0 * x - 4.0)


def _forrester_low(x: np.ndarray) -> np.ndarray:
    """A·f_h + B(x − 0.5) + C with A = 0.5, B = 10, C = −5.

    C = −5 is Forrester et al. (2008)'s original; Emukit's code uses +5. The sign only shifts
    the LF curve, and with A = 0.5 the HF is 2·LF + linear + const, so AR1 should learn ρ ≈ 2.
    """
    return FORRESTER_A * _forrester_high(x) + FORRESTER_B * (x[:, 0] - 0.5) + FORRESTER_C


# --- Currin (2-D) ---------------------------------------------------------------------------
def _currin_high(x: np.ndarray) -> np.ndarray:
    x1, x2 = x[:, 0], x[:, 1]
    with np.errstate(divide="ignore"):
        factor = 1.0 - np.exp(-0.5 / x2)  # → 1 as x2 → 0 (exp(−inf) = 0)
    poly = (2300 * x1**3 + 1900 * x1**2 + 2092 * x1 + 60) / (
        100 * x1**3 + 500 * x1**2 + 4 * x1 + 20
    )
    return factor * poly


def _currin_low(x: np.ndarray) -> np.ndarray:
    """Average of f_h at the four corners (x1 ± 0.05, x2 + 0.05 | max(0, x2 − 0.05))."""
    x1, x2 = x[:, 0], x[:, 1]
    up, down = x2 + 0.05, np.maximum(0.0, x2 - 0.05)
    corners = [(x1 + 0.05, up), (x1 + 0.05, down), (x1 - 0.05, up), (x1 - 0.05, down)]
    return 0.25 * sum(_currin_high(np.stack(c, axis=1)) for c in corners)


# --- Park (4-D) -----------------------------------------------------------------------------
def _park_high(x: np.ndarray) -> np.ndarray:
    """Park (1991) with x3² as in the literature (Emukit's code has x2 + x3 instead).

    x1/2·(√(1 + (x2 + x3²)x4/x1²) − 1) is evaluated as (√(x1² + (x2 + x3²)x4) − x1)/2, its exact
    equal for x1 > 0, which stays finite at x1 = 0.
    """
    x1, x2, x3, x4 = x.T
    return 0.5 * (np.sqrt(x1**2 + (x2 + x3**2) * x4) - x1) + (x1 + 3 * x4) * np.exp(1 + np.sin(x3))


def _park_low(x: np.ndarray) -> np.ndarray:
    x1, x2, x3 = x[:, 0], x[:, 1], x[:, 2]
    return (1 + np.sin(x1) / 10) * _park_high(x) - 2 * x1 + x2**2 + x3**2 + 0.5


# --- Borehole (8-D) -------------------------------------------------------------------------
def _borehole(x: np.ndarray, numerator_coef: float, offset: float) -> np.ndarray:
    rw, r, tu, hu, tl, hl, length, kw = x.T
    log_r = np.log(r / rw)
    num = numerator_coef * tu * (hu - hl)
    den = log_r * (offset + 2 * length * tu / (log_r * rw**2 * kw) + tu / tl)
    return num / den


def _borehole_high(x: np.ndarray) -> np.ndarray:
    return _borehole(x, 2 * np.pi, 1.0)


def _borehole_low(x: np.ndarray) -> np.ndarray:
    """Xiong et al.'s LF: 5 instead of 2π in the numerator, 1.5 instead of 1 in the denominator."""
    return _borehole(x, 5.0, 1.5)


FORRESTER = MultiFidelityFunction("forrester", 1, _forrester_low, _forrester_high, (0.0,), (1.0,))
CURRIN = MultiFidelityFunction("currin", 2, _currin_low, _currin_high, (0.0, 0.0), (1.0, 1.0))
PARK = MultiFidelityFunction("park", 4, _park_low, _park_high, (0.0,) * 4, (1.0,) * 4)
BOREHOLE = MultiFidelityFunction(
    "borehole",
    8,
    _borehole_low,
    _borehole_high,
    (0.05, 100.0, 63070.0, 990.0, 63.1, 700.0, 1120.0, 9855.0),
    (0.15, 50000.0, 115600.0, 1110.0, 116.0, 820.0, 1680.0, 12045.0),
)
TEST_FUNCTIONS = {f.name: f for f in (FORRESTER, CURRIN, PARK, BOREHOLE)}
