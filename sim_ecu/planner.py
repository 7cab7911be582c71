"""Time-optimal speed profile for the oval by the quasi-steady-state forward/backward pass.

Under a friction ellipse (a_x/a_x,max)² + (a_y/a_y,max)² ≤ 1 with a_y = v²κ and the grip taken as
``grip_fraction`` × μ·g of the nominal car (the paper plans "near the friction limit"), the fastest
profile is the pointwise minimum of: the cornering limit v ≤ sqrt(a_y,max/|κ|), a forward pass
that accelerates as hard as the ellipse and the engine allow, and a backward pass that brakes as
late as the ellipse allows. On a closed lap both passes start at the slowest apex (where the
cornering limit binds), which makes the profile consistent around the lap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_ecu.track import Track
from sim_ecu.vehicle import AIR_DENSITY, G, VehicleParams


@dataclass(frozen=True)
class SpeedProfile:
    """Reference speed and longitudinal acceleration at every track sample."""

    v: np.ndarray  # m/s
    a: np.ndarray  # m/s², dv/dt along the profile
    grip_fraction: float
    lap_time: float  # s, time of one lap following the profile


def _ellipse_ax(v: float, kappa: float, ay_max: float, ax_max: float) -> float:
    r = (v * v * abs(kappa)) / ay_max
    return ax_max * np.sqrt(max(0.0, 1.0 - r * r))


def plan_speed(
    track: Track,
    p: VehicleParams = VehicleParams(),
    grip_fraction: float = 0.85,
    v_top: float = 50.0,
) -> SpeedProfile:
    if not 0.0 < grip_fraction <= 1.0:
        raise ValueError("grip_fraction must be in (0, 1]")
    a_max = grip_fraction * p.mu * G
    kap = np.abs(track.kappa)
    v_lim = np.minimum(v_top, np.sqrt(a_max / np.maximum(kap, 1e-9)))
    n, ds = len(v_lim), track.ds
    start = int(np.argmin(v_lim))
    order = (start + np.arange(n + 1)) % n

    def drive_accel(v: float) -> float:
        drive = min(p.traction_force, p.power / max(v, 1.0))
        resist = 0.5 * AIR_DENSITY * p.cda * v * v + p.c_roll * p.m * G
        return (drive - resist) / p.m

    fwd = v_lim.copy()
    v = v_lim[start]
    for i in order[1:]:
        j = (i - 1) % n
        ax = min(_ellipse_ax(v, track.kappa[j], a_max, a_max), drive_accel(v))
        v = min(v_lim[i], np.sqrt(max(v * v + 2.0 * ax * ds, 0.0)))
        fwd[i] = min(fwd[i], v)
    bwd = fwd.copy()
    v = fwd[start]
    for i in order[::-1][1:]:
        j = (i + 1) % n
        ax = _ellipse_ax(v, track.kappa[j], a_max, a_max)
        v = min(bwd[i], np.sqrt(v * v + 2.0 * ax * ds))
        bwd[i] = v
    v_ref = bwd
    v_next = np.roll(v_ref, -1)
    a_ref = (v_next**2 - v_ref**2) / (2.0 * ds)
    lap_time = float(np.sum(2.0 * ds / (v_ref + v_next)))
    return SpeedProfile(v_ref, a_ref, grip_fraction, lap_time)
