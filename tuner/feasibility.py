"""Where laps fail: the second output per lap, and the probability that a lap completes.

The fixed failure cost tells the J model "bad", not "dangerous", and its plateau bends the LF–HF
relation. So failure-aware proposals model a second output per lap — how much of the deviation
limits it used, ``usage = max(max|e_y| / FAIL_E_Y, max|e_ψ| / FAIL_E_PSI)``
(:func:`dbc.lap_contract.limit_usage`: a lap fails on either limit, so the usage is the share of
the one it came nearer to) — across fidelities like J (the same AR1 on LF and HF data), and weigh
the expected improvement of J by P(complete) = P(usage < 1). A lap whose peak |e_ψ| is not known
(an LF file or a session from before it was recorded) is given its |e_y| share alone.

The model's target is ``g = log(usage)``: a lap completes where g < 0. Laps that completed give
their measured peaks; a failed lap stopped at the limit, so its peak is censored there (and a lap
that failed on the time limit may never have come near it). A failed lap is therefore given the
fixed usage :data:`FAILED_USAGE` (2, i.e. the limit overshot by as much again): like the fixed
failure cost of J, a conservative stand-in that puts failing regions clearly on the failing side
(g = log 2) instead of on the boundary (g = 0, P = 0.5). A completed lap whose peak |e_y| is not
known (told by hand, or non-finite in an LF file) counts as halfway to the |e_y| limit (or more,
if its known |e_ψ| peak says so). numpy and the contract's plain functions only.
"""

from __future__ import annotations

import math

import numpy as np

from dbc.lap_contract import FAIL_E_PSI, FAIL_E_Y, limit_usage

#: Stand-in usage of a failed lap (see the module docstring).
FAILED_USAGE = 2.0
#: |e_y| share of a completed lap whose peak |e_y| is unknown.
UNKNOWN_PEAK_USAGE = 0.5
#: Smallest usage modelled: a lap that used less than 1 % of the limit is as safe as one at 1 %.
MIN_USAGE = 0.01
#: Default p_min: a proposal needs P(complete) ≥ 0.8 — on the car one lap in five may still fail
#: where the model is unsure, which keeps exploring; the paper's car failed 5 of 17.
DEFAULT_P_MIN = 0.8
#: How J is modelled next to the feasibility model: "completed" (J on completed laps only, the
#: failures are the feasibility model's) or "fixed" (failed laps at the fixed cost, as the paper).
J_DATA_CHOICES = ("completed", "fixed")


def feasibility_target(max_abs_e_y, completed, max_abs_e_psi=None, *, fail_e_y: float = FAIL_E_Y,
                       fail_e_psi: float = FAIL_E_PSI) -> np.ndarray:
    """g = log(usage) per lap: for completed laps the usage of both limits by the measured peaks,
    :func:`~dbc.lap_contract.limit_usage` — max(peak |e_y| / fail_e_y, peak |e_ψ| / fail_e_psi)
    where the lap's peak |e_ψ| is known, peak |e_y| / fail_e_y alone where it is not (None or
    NaN: LF files and sessions from before it was recorded; ``max_abs_e_psi=None`` for every
    lap); an unknown peak |e_y| (None or NaN) counts as UNKNOWN_PEAK_USAGE of its limit.
    FAILED_USAGE for failed laps."""
    peak = _peaks(max_abs_e_y)
    done = np.asarray(completed, dtype=bool)
    if peak.shape != done.shape:
        raise ValueError("max_abs_e_y and completed need the same length")
    peak_psi = np.full(peak.shape, np.nan) if max_abs_e_psi is None else _peaks(max_abs_e_psi)
    if peak_psi.shape != peak.shape:
        raise ValueError("max_abs_e_psi and max_abs_e_y need the same length")
    peak = np.where(np.isnan(peak), UNKNOWN_PEAK_USAGE * fail_e_y, peak)
    usage = np.array([limit_usage(y, psi, fail_e_y, fail_e_psi)
                      for y, psi in zip(peak.tolist(), peak_psi.tolist())], dtype=float)
    usage = np.where(done, usage, FAILED_USAGE)
    return np.log(np.clip(usage, MIN_USAGE, FAILED_USAGE))


def _peaks(values) -> np.ndarray:
    """Peaks as a flat float array, None as NaN."""
    return np.array([np.nan if v is None else v for v in np.ravel(values)], dtype=float)


def check_p_min(value: float) -> float:
    """p_min as a float in (0, 1), or ValueError naming it."""
    try:
        p = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"p_min must be a number, got {value!r}") from None
    if not (math.isfinite(p) and 0.0 < p < 1.0):
        raise ValueError(f"p_min must lie strictly between 0 and 1, got {value!r}")
    return p
