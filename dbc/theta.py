"""The six tuned controller parameters θ, as tool and ECU agree on them.

The tuner works on θ normalised to [0, 1]⁶; the bus carries physical values (DBC scaling, the
PARAM_SET_* signals of the same names). :data:`THETA_TABLE` is the one map between the two, used
by the simulator, the ECU, the bridge, the envelope check and the console. Numpy only.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class ThetaSpec(NamedTuple):
    name: str  # DBC signal name
    low: float
    high: float
    unit: str
    meaning: str


#: θ_i: normalised [0,1] → physical [low, high], linearly.
THETA_TABLE: tuple[ThetaSpec, ...] = (
    ThetaSpec("k_p", 0.0, 0.08, "rad/m", "proportional gain on e_y"),
    ThetaSpec("k_i", 0.0, 0.04, "rad/(m·s)", "integral gain on e_y"),
    ThetaSpec("k_d", 0.0, 0.03, "rad·s/m", "derivative gain on e_y"),
    ThetaSpec("k_psi", 0.0, 0.8, "rad/rad", "heading-loop gain on e_ψ"),
    ThetaSpec("t_d", 0.005, 0.3, "s", "derivative-filter time constant"),
    ThetaSpec("t_out", 0.005, 0.3, "s", "output-filter time constant"),
)
#: The parameter names, in θ order (also the PARAM_SET_* signal names).
THETA_NAMES: tuple[str, ...] = tuple(t.name for t in THETA_TABLE)
_LOW = np.array([t.low for t in THETA_TABLE])
_SPAN = np.array([t.high - t.low for t in THETA_TABLE])

#: The ECU's built-in safe set (set id 0), normalised: a conservative manual tuning. The ECU
#: applies it at power-up and when the tool's heartbeat is lost; sessions use it as the
#: manually tuned baseline.
SAFE_THETA_NORMALISED: tuple[float, ...] = (0.49, 0.42, 0.82, 0.73, 0.32, 0.28)


def to_physical(theta: np.ndarray) -> np.ndarray:
    """Normalised θ [..., 6] in [0,1] → physical values."""
    return _LOW + _SPAN * np.asarray(theta, dtype=float)


def to_normalised(phys: np.ndarray) -> np.ndarray:
    """Physical θ [..., 6] → normalised [0,1] coordinates (not clipped)."""
    return (np.asarray(phys, dtype=float) - _LOW) / _SPAN


def validate_theta(theta) -> np.ndarray:
    """θ as a float array [n, 6] within [0,1]; ValueError with a readable message otherwise."""
    arr = np.asarray(theta, dtype=float)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != len(THETA_TABLE):
        raise ValueError(f"θ needs {len(THETA_TABLE)} values per row, got shape {np.shape(theta)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("θ contains NaN or infinite values")
    if np.any(arr < 0.0) or np.any(arr > 1.0):
        raise ValueError("θ is normalised: every value must lie in [0, 1]")
    return arr
