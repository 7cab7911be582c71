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


@dataclass(frozen=True)
class ReferenceTable:
    """Waypoints (x, y, ψ, κ, v, a) with one wrap-around sample appended, in array and list form."""

    length: float
    ds: float
    n: int
    columns: dict  # name -> np.ndarray of n+1 samples
    lists: dict  # name -> list of n+1 Python floats (fast indexing on the scalar path)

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
        return cls(
            track.length,
            track.ds,
            len(track.s),
            wrapped,
            {k: v.tolist() for k, v in wrapped.items()},
        )

    def table(self, xp) -> dict:
        return self.lists if xp is SCALAR else self.columns


def _locate(xp, ref: ReferenceTable, s):
    s_mod = s - ref.length * xp.floor(s / ref.length)
    u = s_mod / ref.ds
    i = xp.minimum(xp.floor_int(u), ref.n - 1)
    return i, u - i


def interpolate(xp, ref: ReferenceTable, s, keys=("x", "y", "psi", "kappa", "v", "a")):
    """Reference columns ``keys`` at unwrapped arc length ``s`` (any number of laps)."""
    i, f = _locate(xp, ref, s)
    tab = ref.table(xp)
    j = i + 1
    return [tab[key][i] + f * (tab[key][j] - tab[key][i]) for key in keys]


def match(xp, ref: ReferenceTable, px, py, psi, s_guess):
    """Matched arc length and the tracking errors for a pose, searching locally from ``s_guess``.

    Returns ``(s, e_y, e_psi, kappa_ref, v_ref, a_ref)``.
    """
    s = s_guess
    for _ in range(NEWTON_STEPS):
        xr, yr, pr, kr = interpolate(xp, ref, s, ("x", "y", "psi", "kappa"))
        c, sn = xp.cos(pr), xp.sin(pr)
        dx, dy = px - xr, py - yr
        e_y = -dx * sn + dy * c
        s = s + (dx * c + dy * sn) / (1.0 - kr * e_y)
    xr, yr, pr, kr, vr, ar = interpolate(xp, ref, s)
    c, sn = xp.cos(pr), xp.sin(pr)
    e_y = -(px - xr) * sn + (py - yr) * c
    e_psi = wrap_angle(xp, psi - pr)
    return s, e_y, e_psi, kr, vr, ar


__all__ = ["ReferenceTable", "interpolate", "match"]
