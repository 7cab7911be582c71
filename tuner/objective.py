"""The lap cost J — the single implementation used by the simulator, the bridge and replay.

J = w1·RMS(e_y) + w2·RMS(e_ψ) + w3·RMS(δ̈)   (Zhao et al., eq. (9)–(10)), default weights (1, 3, 0.03).

δ̈ is the second difference of δ at the controller rate divided by dt². It is taken over the
N−2 interior samples of the lap, while e_y and e_ψ are taken over all N samples. numpy only:
``sim_ecu`` and the CAN side import this module, and it must not pull in torch.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

DEFAULT_WEIGHTS: tuple[float, float, float] = (1.0, 3.0, 0.03)
#: J of a failed lap: in the simulation studies (the paper's 0.5) and on the car (a session's
#: default). Conservatively above the J of any completed lap.
SIM_FAILURE_COST = 0.5
CAR_FAILURE_COST = 1.0
#: A completed lap stands for at most this share of the failure cost (:func:`model_cost`).
COMPLETED_COST_CAP = 0.98


def model_cost(j, completed, failure_cost: float):
    """The cost a lap stands for in the optimiser's data (floats or arrays): J if it completed,
    capped at ``COMPLETED_COST_CAP`` × the failure cost, and the failure cost if it failed.

    The cap keeps failure semantics monotone — a completed lap never counts as much as a failed
    one, or the model learns that leaving the track beats staying on it badly. Physics does this
    almost everywhere in the θ box (an oscillating loop fails on a deviation limit first; the
    derivative filter's lower bound keeps steering chatter below it), but one corner remains: a
    sluggish, heading-dominated loop (k_p at its floor, no integral action, k_ψ at its top)
    completes the simulated lap 0.4–0.6 m RMS off the path, J ≈ 0.5–0.7. Such a lap would survive
    on a real car, so no failure criterion is honest for it; the cap is why it does not count as
    worse than a failure. On the car (failure cost 1.0) it never binds in practice.
    """
    capped = np.minimum(j, COMPLETED_COST_CAP * failure_cost)
    if np.ndim(capped) == 0:
        return float(capped) if completed else float(failure_cost)
    return np.where(completed, capped, failure_cost)


@dataclass(frozen=True)
class CostTerms:
    """J and the three RMS terms it is made of (weights already applied only in ``cost``)."""

    cost: float
    e_y_rms: float
    e_psi_rms: float
    ddelta_rms: float


def _rms(q: np.ndarray) -> np.ndarray:
    """RMS along the last axis (a row's result does not depend on the other rows)."""
    return np.sqrt(np.sum(q * q, axis=-1) / q.shape[-1])


def second_difference(delta: np.ndarray, dt: float) -> np.ndarray:
    """δ̈ by central second differences along the last axis: (δ[k+1] − 2δ[k] + δ[k−1]) / dt²."""
    d = np.asarray(delta, dtype=float)
    return (d[..., 2:] - 2.0 * d[..., 1:-1] + d[..., :-2]) / (dt * dt)


def weighted_cost(e_y_rms, e_psi_rms, ddelta_rms,
                  weights: tuple[float, float, float] = DEFAULT_WEIGHTS):
    """J from its three RMS terms (floats or arrays): ``w1·e_y + w2·e_ψ + w3·δ̈``."""
    w1, w2, w3 = (float(w) for w in weights)
    return w1 * e_y_rms + w2 * e_psi_rms + w3 * ddelta_rms


def cost_rows(
    e_y: np.ndarray,
    e_psi: np.ndarray,
    delta: np.ndarray,
    dt: float,
    weights: tuple[float, float, float] = DEFAULT_WEIGHTS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(J, RMS e_y, RMS e_ψ, RMS δ̈)`` for laps of equal length, one per row of [n, N] arrays.

    The batch simulator scores its laps with this in groups of equal N; :func:`cost_terms` is the
    same computation on one lap.
    """
    ey, ep = _rms(np.asarray(e_y, dtype=float)), _rms(np.asarray(e_psi, dtype=float))
    dd = _rms(second_difference(delta, dt))
    return weighted_cost(ey, ep, dd, weights), ey, ep, dd


#: Rows per block of :func:`_running_sums_of_squares`: its buffer stays in the CPU's cache.
_BLOCK_ROWS = 64


def _running_sums_of_squares(rows: Callable[[int, int], np.ndarray],
                             lengths: np.ndarray) -> np.ndarray:
    """Σ_{t < lengths[j]} q[t, j]² for each column j, where ``rows(a, b)`` gives rows a … b−1 of
    the time-major [T, n] array q, added in time order.

    Block by block: each block's squares go into a small buffer under the running sum, and one
    sum down the buffer adds them to it row by row (numpy sums a C-ordered array down its
    first axis in row order), so no [T, n] temporary is made (np.cumsum along time does the
    same arithmetic 25× slower on this layout)."""
    n = lengths.size
    out = np.empty(n)
    acc = np.zeros(n)
    buf = np.empty((_BLOCK_ROWS + 1, n))
    t = 0
    for e in np.unique(lengths):
        while t < e:
            b = min(e, t + _BLOCK_ROWS)
            q = rows(t, b)
            buf[0] = acc
            np.multiply(q, q, out=buf[1 : b - t + 1])
            acc = np.sum(buf[: b - t + 1], axis=0)
            t = b
        hit = lengths == e
        out[hit] = acc[hit]
    return out


def cost_columns(
    e_y: np.ndarray,
    e_psi: np.ndarray,
    delta: np.ndarray,
    lengths: np.ndarray,
    dt: float,
    weights: tuple[float, float, float] = DEFAULT_WEIGHTS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`cost_rows` for laps of different lengths held time-major: column j of the [T, n]
    arrays is lap j, its samples in rows 0 … ``lengths[j]`` − 1 (≥ 3; later rows are ignored).

    Each lap's sum of squares runs in time order, in one pass over all laps: a batch's laps end
    at many different samples, and gathering each length's columns apart cost as much as the
    sums.
    """
    lengths = np.asarray(lengths, dtype=np.intp)
    e_y, e_psi, delta = (np.asarray(a, dtype=float) for a in (e_y, e_psi, delta))

    def rms(rows: Callable[[int, int], np.ndarray], n: np.ndarray) -> np.ndarray:
        return np.sqrt(_running_sums_of_squares(rows, n) / n)

    ey = rms(lambda a, b: e_y[a:b], lengths)
    ep = rms(lambda a, b: e_psi[a:b], lengths)
    # δ̈ row t needs δ rows t … t+2
    dd = rms(lambda a, b: second_difference(delta[a : b + 2].T, dt).T, lengths - 2)
    return weighted_cost(ey, ep, dd, weights), ey, ep, dd


def cost_terms(
    e_y: np.ndarray,
    e_psi: np.ndarray,
    delta: np.ndarray,
    dt: float,
    weights: tuple[float, float, float] = DEFAULT_WEIGHTS,
) -> CostTerms:
    """J with its RMS terms for one lap (1-D arrays sampled every ``dt`` seconds)."""
    e_y = np.asarray(e_y, dtype=float)
    e_psi = np.asarray(e_psi, dtype=float)
    delta = np.asarray(delta, dtype=float)
    if e_y.ndim != 1 or e_y.shape != e_psi.shape or e_y.shape != delta.shape:
        raise ValueError("e_y, e_psi and delta must be 1-D arrays of equal length")
    if e_y.size < 3:
        raise ValueError("a lap needs at least 3 samples to form δ̈")
    if not dt > 0:
        raise ValueError("dt must be positive")
    rows = cost_rows(e_y[None], e_psi[None], delta[None], dt, weights)
    return CostTerms(*(float(r[0]) for r in rows))


def lap_cost(
    e_y: np.ndarray,
    e_psi: np.ndarray,
    delta: np.ndarray,
    dt: float,
    weights: tuple[float, float, float] = DEFAULT_WEIGHTS,
) -> float:
    """J for one lap: ``w1·RMS(e_y) + w2·RMS(e_ψ) + w3·RMS(δ̈)``."""
    return cost_terms(e_y, e_psi, delta, dt, weights).cost


def check_weights(values, what: str = "weights") -> tuple[float, float, float]:
    """J's weights as three floats, or ValueError naming ``what``: the one check for the command
    line, the session configuration and LF data set files."""
    try:
        w = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be numbers, got {values!r}") from None
    if len(w) != 3 or not all(math.isfinite(x) and x >= 0 for x in w):
        raise ValueError(f"{what} must be three non-negative numbers, got {values!r}")
    if not any(w):
        raise ValueError(f"{what}: at least one weight must be > 0 (with all three 0, J is 0 "
                         "for every lap)")
    return w  # type: ignore[return-value]


def parse_weights(text: str) -> tuple[float, float, float]:
    """Parse ``"w1,w2,w3"`` (command-line form); raises ValueError with a readable message."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise ValueError(f"weights need three comma-separated numbers, got {text!r}")
    return check_weights(parts)
