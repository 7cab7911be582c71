"""Reference-point matcher: project the vehicle onto the planned path and interpolate the reference.

The projection is a local search from the previous match: a Newton step along the path tangent,
s ← s + ((p − r(s))·t(s)) / (1 − κ·e_y), from a guess advanced by v·dt. With the car moving < 0.5 m
per controller period one step lands far below a millimetre from the foot point (tested), at
O(1) cost per step, and never jumps to the far side of the oval the way a global nearest-point
search could. Reference states (position, ψ, κ, v, a) are linear interpolations of the planner's
waypoints at the matched arc length; e_y is signed (positive: car left of the path) and e_ψ is
wrapped to [−π, π).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_ecu.planner import SpeedProfile
from sim_ecu.track import Track
from sim_ecu.xp import SCALAR, wrap_angle

NEWTON_STEPS = 1
COLUMNS = ("x", "y", "psi", "kappa", "v", "a")


@dataclass(frozen=True)
class _Layout:
    """One namespace's form of the waypoint table: values and forward differences per segment."""

    values: object
    slopes: object
    kappa: object
    kappa_slope: object


@dataclass(frozen=True)
class ReferenceTable:
    """Waypoints (x, y, ψ, κ, v, a) with one wrap-around sample appended.

    Held in two layouts, one per namespace: numpy arrays [6, n+1] for batches (one ``np.take``
    gathers all six columns for every car at once) and a list of 6-tuples for the scalar path
    (tuple indexing is what Python floats do fastest). Each comes with its forward differences,
    so an interpolation is one multiply-add per column.
    """

    length: float
    ds: float
    n: int
    columns: dict  # name -> np.ndarray of n+1 samples
    vec: _Layout
    scalar: _Layout

    @classmethod
    def build(cls, track: Track, profile: SpeedProfile) -> ReferenceTable:
        cols = {
            "x": track.x,
            "y": track.y,
            "psi": track.psi,
            "kappa": track.kappa,
            "v": profile.v,
            "a": profile.a,
        }
        wrapped = {}
        for k, v in cols.items():
            first = v[0] + (2.0 * np.pi if k == "psi" else 0.0)
            wrapped[k] = np.append(np.asarray(v, dtype=float), first)
        values = np.stack([wrapped[k] for k in COLUMNS])  # [6, n+1]
        slopes = np.diff(values, axis=1)  # [6, n]
        vec = _Layout(values, slopes, values[3].copy(), slopes[3].copy())
        scalar = _Layout(
            [tuple(r) for r in values.T.tolist()],
            [tuple(r) for r in slopes.T.tolist()],
            values[3].tolist(),
            slopes[3].tolist(),
        )
        return cls(track.length, track.ds, len(track.s), wrapped, vec, scalar)


def _locate(xp, ref: ReferenceTable, s):
    """Segment index (wrapped to the first lap) and fraction within it; the table is periodic
    with n segments of ds = length / n."""
    u = s / ref.ds
    i = xp.floor_int(u)
    return i % ref.n, u - i


def reference_at(xp, ref: ReferenceTable, s):
    """``(x, y, ψ, κ, v, a)`` of the reference at unwrapped arc length ``s`` (any number of laps)."""
    i, f = _locate(xp, ref, s)
    if xp is SCALAR:  # unrolled: a loop over six floats costs 2.4× as much
        r, d = ref.scalar.values[i], ref.scalar.slopes[i]
        return (r[0] + f * d[0], r[1] + f * d[1], r[2] + f * d[2],
                r[3] + f * d[3], r[4] + f * d[4], r[5] + f * d[5])
    # [6, batch]; take along the waypoint axis is 2.5× faster than fancy indexing here (the
    # method: np.take's wrapper costs a fifth more)
    return ref.vec.values.take(i, axis=1) + f * ref.vec.slopes.take(i, axis=1)


def curvature_at(xp, ref: ReferenceTable, s):
    """κ of the reference at unwrapped arc length ``s`` (the feedforward's preview point)."""
    i, f = _locate(xp, ref, s)
    if xp is SCALAR:
        lay = ref.scalar
        return lay.kappa[i] + f * lay.kappa_slope[i]
    return ref.vec.kappa.take(i) + f * ref.vec.kappa_slope.take(i)  # take: 2× fancy indexing


def match(xp, ref: ReferenceTable, px, py, psi, s_guess):
    """Matched arc length and the tracking errors for a pose, searching locally from ``s_guess``.

    Returns ``(s, e_y, e_psi, kappa_ref, v_ref, a_ref)``.
    """
    s = s_guess
    for _ in range(NEWTON_STEPS):
        xr, yr, pr, kr, _, _ = reference_at(xp, ref, s)
        sn, c = xp.sincos(pr)
        dx, dy = px - xr, py - yr
        e_y = -dx * sn + dy * c
        s = s + (dx * c + dy * sn) / (1.0 - kr * e_y)
    xr, yr, pr, kr, vr, ar = reference_at(xp, ref, s)
    sn, c = xp.sincos(pr)
    e_y = -(px - xr) * sn + (py - yr) * c
    e_psi = wrap_angle(xp, psi - pr)
    return s, e_y, e_psi, kr, vr, ar


__all__ = ["COLUMNS", "ReferenceTable", "curvature_at", "match", "reference_at"]
