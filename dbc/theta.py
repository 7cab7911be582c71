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


#: θ_i: normalised [0,1] → physical [low, high], linearly. The gains are those of the speed-scheduled
#: controller at v₀ = 20 m/s (``sim_ecu.controller``), where the kinematic tracking-error loop
#: ë_y ≈ −(v₀²/L)·(k_p·e_y + k_d·ė_y) − (v₀/L)·k_ψ·ė_y (L = 2.63 m) has ω_n = v₀·√(k_p/L) and
#: ζ ≈ k_ψ / (2·√(k_p·L)). The ranges are the calibration limits an ECU would carry, chosen from
#: those margins and checked by measurement (``hil-tune bench optima``, README "The tuning problem"):
#: - k_p 0.04 … 0.4: ω_n 2.5 … 7.8 rad/s. At the floor the position loop alone no longer holds
#:   the car (without integral action a lap runs 0.4–0.6 m RMS off the path); above the top the
#:   loop's phase margin with the EPS lag, the output filter and the plan near the friction limit
#:   is gone (no lap completes). The optima need k_p 0.06–0.25 with integral action.
#: - k_ψ 0.5 … 2.3: ζ ≥ 0.24 at the stiffest k_p (below, every lap weaves past the heading
#:   limit) and ≤ 2.3 at the softest (above, overdamped and sluggish again).
#: - k_i 0 … 1.5: the natural lower bound 0. The integral action carries the plan's curvature
#:   where the feed-forward misses it near the friction limit, so the optima want a lot of it
#:   (0.5–1.0); it was widened from 0.8 and 1.0, where study2's optimum sat at the top. Past about
#:   1.1 the laps at study2's optimum fail.
#: - k_d 0 … 0.06: damping k_d·v₀ up to 1.2, the order of k_ψ's.
#: - t_d 0.1 … 0.3 s: the derivative's high-frequency gain k_d/t_d stays ≤ 0.6 rad/m. A faster
#:   filter passes the localisation noise to the steering: with t_d 0.03 s, laps that complete
#:   chatter at δ̈ RMS 10–16 rad/s² (J up to 0.73, more than a failure).
#: - t_out 0.015 … 0.07 s: the output filter's corner (14 … 67 rad/s) stays above ~2·ω_n; a
#:   slower filter is a lag that destabilises the loop.
#: No scenario's optimum has θ1…θ4 at the top of these ranges (bench/results/optima.json).
THETA_TABLE: tuple[ThetaSpec, ...] = (
    ThetaSpec("k_p", 0.04, 0.4, "rad/m", "proportional gain on e_y"),
    ThetaSpec("k_i", 0.0, 1.5, "rad/(m·s)", "integral gain on e_y"),
    ThetaSpec("k_d", 0.0, 0.06, "rad·s/m", "derivative gain on e_y"),
    ThetaSpec("k_psi", 0.5, 2.3, "rad/rad", "heading-loop gain on e_ψ"),
    ThetaSpec("t_d", 0.1, 0.3, "s", "derivative-filter time constant"),
    ThetaSpec("t_out", 0.015, 0.07, "s", "output-filter time constant"),
)
#: The parameter names, in θ order (also the PARAM_SET_* signal names).
THETA_NAMES: tuple[str, ...] = tuple(t.name for t in THETA_TABLE)
_LOW = np.array([t.low for t in THETA_TABLE])
_SPAN = np.array([t.high - t.low for t in THETA_TABLE])

#: The ECU's built-in safe set (set id 0), normalised: a conservative manual tuning — moderate
#: k_p, a strong heading loop, almost no integral or derivative action (k_p 0.20, k_i 0.0075,
#: k_d 0.0009, k_ψ 1.81, t_d 0.19 s, t_out 0.028 s). Chosen by measurement among 4096 Sobol θ: it
#: completes the lap in every scenario and on the test vehicle with its EPS lag raised by half.
#: The ECU applies it at power-up and when the tool's heartbeat is lost; sessions use it as the
#: manually tuned baseline.
SAFE_THETA_NORMALISED: tuple[float, ...] = (0.45, 0.005, 0.015, 0.73, 0.45, 0.24)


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
