"""The oval test track: two straights and two 180° turns joined by clothoids, arc-length sampled.

The path is defined by its curvature κ(s) — piecewise linear, so curvature is continuous — and its
heading and position are integrated exactly for the piecewise-linear κ (heading in closed form,
position by composite Simpson on a fine grid). Both turns are the same shape, so the lap closes by
symmetry; the residual of the numerical integration (≈ 1e-9 m) is reported by ``closure_error``.
The start/finish line is the middle of the first straight, heading +x.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np


@dataclass(frozen=True)
class TrackSpec:
    straight: float = 300.0  # m, length of each straight
    radius: float = 50.0  # m, radius of the constant-curvature part of each turn
    clothoid: float = 40.0  # m, length of each clothoid (κ ramps 0 ↔ 1/R)
    ds: float = 0.25  # m, sampling of the tabulated path


@dataclass(frozen=True)
class Track:
    """Tabulated closed path: arrays over s ∈ [0, length) every ``ds`` (the last sample is s=length−ds)."""

    spec: TrackSpec
    length: float
    ds: float
    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray  # heading, unwrapped (rises by 2π over the lap)
    kappa: np.ndarray
    closure_error: float  # |r(length) − r(0)| of the integrated path, m


def _curvature_knots(spec: TrackSpec) -> tuple[np.ndarray, np.ndarray]:
    """Knots (s, κ) of the piecewise-linear curvature, starting mid first straight."""
    k = 1.0 / spec.radius
    arc = np.pi * spec.radius - spec.clothoid  # arc length of the constant part (turn = π rad)
    if arc <= 0:
        raise ValueError("clothoids too long for the turn radius")
    half = spec.straight / 2.0
    segs = [
        (half, 0.0, 0.0),
        (spec.clothoid, 0.0, k),
        (arc, k, k),
        (spec.clothoid, k, 0.0),
        (spec.straight, 0.0, 0.0),
        (spec.clothoid, 0.0, k),
        (arc, k, k),
        (spec.clothoid, k, 0.0),
        (half, 0.0, 0.0),
    ]
    s_knots, k_knots, s0 = [0.0], [0.0], 0.0
    for length, k0, k1 in segs:
        s0 += length
        s_knots.append(s0)
        k_knots.append(k1)
    return np.array(s_knots), np.array(k_knots)


def _heading(s: np.ndarray, s_knots: np.ndarray, k_knots: np.ndarray) -> np.ndarray:
    """ψ(s) = ∫κ, exact for piecewise-linear κ (trapezoid areas per segment + partial segment)."""
    seg_area = 0.5 * (k_knots[1:] + k_knots[:-1]) * np.diff(s_knots)
    cum = np.concatenate([[0.0], np.cumsum(seg_area)])
    i = np.clip(np.searchsorted(s_knots, s, side="right") - 1, 0, len(s_knots) - 2)
    u = s - s_knots[i]
    slope = (k_knots[i + 1] - k_knots[i]) / (s_knots[i + 1] - s_knots[i])
    return cum[i] + k_knots[i] * u + 0.5 * slope * u * u


def build_track(spec: TrackSpec = TrackSpec()) -> Track:
    s_knots, k_knots = _curvature_knots(spec)
    length = float(s_knots[-1])
    n = round(length / spec.ds)
    ds = length / n
    # fine grid (ds/8) for Simpson integration of the position
    fine = 8
    s_f = np.linspace(0.0, length, n * fine + 1)
    psi_f = _heading(s_f, s_knots, k_knots)
    h = s_f[1] - s_f[0]

    def simpson_cum(f: np.ndarray) -> np.ndarray:
        # cumulative Simpson over pairs of fine intervals, sampled every 2 fine steps
        pair = h / 3.0 * (f[0:-2:2] + 4.0 * f[1:-1:2] + f[2::2])
        return np.concatenate([[0.0], np.cumsum(pair)])

    x_c = simpson_cum(np.cos(psi_f))  # every 2 fine steps = ds/4
    y_c = simpson_cum(np.sin(psi_f))
    step = fine // 2
    x = x_c[::step]
    y = y_c[::step]
    closure = float(np.hypot(x[-1] - x[0], y[-1] - y[0]))
    s = np.arange(n) * ds
    kappa = np.interp(s, s_knots, k_knots)
    psi = _heading(s, s_knots, k_knots)
    return Track(spec, length, ds, s, x[:-1], y[:-1], psi, kappa, closure)


@lru_cache(maxsize=8)
def default_track(spec: TrackSpec = TrackSpec()) -> Track:
    """The shared (cached) oval."""
    return build_track(spec)
