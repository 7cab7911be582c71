"""Single-track vehicle model of Zhao et al., eqs. (2)–(4), with a Golf VII GTI-like parameter set.

State ``x = [p_x, p_y, ψ, v_x, v_y, ω]``: position and heading in the global frame, velocities and
yaw rate in the body frame. Inputs: road-wheel steering angle δ and the longitudinal tyre force
F_x, applied at the front axle (the GTI is front-wheel driven, which is why the paper rotates F_x
by δ). Lateral tyre forces by the simplified magic formula F = D·sin(C·arctan(B·α)).

Default parameters (``VehicleParams()``), a VW Golf VII GTI (2013–2017) with driver:
- m = 1430 kg: kerb weight 1351–1382 kg (VW data sheet, 5-door DSG) plus a driver and
  measurement equipment.
- wheelbase L = 2.63 m (VW: 2637 mm), l_f = 1.05 m, l_r = 1.58 m: ≈ 60 % of the weight on the front
  axle, typical of a transverse-engine FWD hatchback.
- I_z = 2300 kg·m²: the usual I_z ≈ m·l_f·l_r·(1.0–1.1) estimate for compact cars (2370 kg·m² at
  factor 1.0).
- Tyres: μ = 0.95 on dry asphalt for performance summer tyres, so D = μ·F_z per axle with the static
  axle loads (D_f = μ·m·g·l_r/L ≈ 8.0 kN, D_r ≈ 5.3 kN); C = 1.3 (Pacejka's typical lateral shape
  factor); B_f = 11, B_r = 14 give axle cornering stiffnesses C_α = B·C·D ≈ 114 and 97 kN/rad
  (≈ 57 / 48 kN/rad per tyre, typical of 225/40 R18 tyres), and a mildly understeering car
  (K_us ≈ 1.6·10⁻³ rad/(m/s²), ≈ 0.9 deg/g).
- Drive train (see :func:`longitudinal_force`): 169 kW (230 PS, GTI Performance), traction-limited
  at low speed, aerodynamic drag c_d·A = 0.70 m² (c_d 0.32 × 2.2 m²) and rolling resistance 0.012.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from sim_ecu.xp import VEC

G = 9.81
AIR_DENSITY = 1.2
_M, _LF, _LR, _MU = 1430.0, 1.05, 1.58, 0.95


@dataclass(frozen=True)
class VehicleParams:
    """Parameters of the single-track model and the drive train (SI units)."""

    m: float = _M
    Iz: float = 2300.0
    lf: float = _LF
    lr: float = _LR
    Bf: float = 11.0
    Cf: float = 1.3
    Df: float = _MU * _M * G * _LR / (_LF + _LR)
    Br: float = 14.0
    Cr: float = 1.3
    Dr: float = _MU * _M * G * _LF / (_LF + _LR)
    mu: float = _MU
    power: float = 169e3
    traction_force: float = 0.95 * _MU * _M * G * _LR / (_LF + _LR)
    brake_force: float = _MU * _M * G
    cda: float = 0.70
    c_roll: float = 0.012

    @property
    def wheelbase(self) -> float:
        return self.lf + self.lr

    @property
    def cornering_stiffness(self) -> tuple[float, float]:
        """Axle cornering stiffnesses C_α = B·C·D (N/rad), the magic formula's slope at α = 0."""
        return self.Bf * self.Cf * self.Df, self.Br * self.Cr * self.Dr

    @property
    def understeer_gradient(self) -> float:
        """K_us in rad/(m/s²): δ_ss = L·κ + K_us·a_y for the linear single-track model."""
        caf, car = self.cornering_stiffness
        return self.m / self.wheelbase * (self.lr / caf - self.lf / car)

    def replace(self, **changes: float) -> VehicleParams:
        return replace(self, **changes)

    def as_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def derivative_kernel(xp, p: VehicleParams):
    """The right-hand side of eq. (2) for one plant, as a function of the unpacked state:
    ``f(psi, vx, vy, w, delta, sin_d, cos_d, fx_sin, fx_cos) -> (ṗx, ṗy, ψ̇, v̇x, v̇y, ω̇)``.

    The lap integrator calls it four times per controller period, so the plant's constants and
    the namespace's functions are bound once here rather than looked up in every call (a third of
    the single-car step time). δ and F_x are held over the period, so δ enters with its sine and
    cosine and F_x as F_x·sin δ and F_x·cos δ, each computed once per period. v_x in the slip
    angles is kept ≥ 1 m/s.
    """
    atan, sin, sincos, maximum = xp.arctan, xp.sin, xp.sincos, xp.maximum
    lf, lr, Iz, inv_m = p.lf, p.lr, p.Iz, 1.0 / p.m
    Bf, Cf, Df, Br, Cr, Dr = p.Bf, p.Cf, p.Df, p.Br, p.Cr, p.Dr

    def f(psi, vx, vy, w, delta, sin_d, cos_d, fx_sin, fx_cos):
        inv_vx = 1.0 / maximum(vx, 1.0)
        alpha_f = delta - atan((vy + w * lf) * inv_vx)
        alpha_r = -atan((vy - w * lr) * inv_vx)
        Ff = Df * sin(Cf * atan(Bf * alpha_f))  # eq. (3)
        Fr = Dr * sin(Cr * atan(Br * alpha_r))
        fy_front = fx_sin + Ff * cos_d
        s, c = sincos(psi)
        return (
            vx * c - vy * s,
            vx * s + vy * c,
            w,
            (fx_cos - Ff * sin_d) * inv_m + vy * w,
            (fy_front + Fr) * inv_m - vx * w,
            (fy_front * lf - Fr * lr) / Iz,
        )

    return f


def dynamics(x, delta, Fx, p: VehicleParams) -> np.ndarray:
    """ẋ = f(x, u) of eq. (2), numpy, broadcasting over the leading dimensions of ``x[..., 6]``.

    The first two components are the global-frame velocities (the body velocities rotated by ψ), so
    the positions integrate in the global frame.
    """
    x = np.asarray(x, dtype=float)
    delta = np.asarray(delta, dtype=float)
    Fx = np.asarray(Fx, dtype=float)
    sin_d, cos_d = np.sin(delta), np.cos(delta)
    out = derivative_kernel(VEC, p)(
        x[..., 2], x[..., 3], x[..., 4], x[..., 5], delta, sin_d, cos_d, Fx * sin_d, Fx * cos_d
    )
    return np.stack(np.broadcast_arrays(*out), axis=-1)


class Drivetrain:
    """Drive-train model F_x(τ, v): the net longitudinal force the front tyres deliver, and its
    inverse. The plant's constants are bound once (the lap calls both every controller period).

    τ ∈ [−1, 1]: τ ≥ 0 is the throttle share of the available drive force min(F_traction, P/v),
    τ < 0 the brake share of ``brake_force``. Aerodynamic drag ½ρ·c_dA·v² and rolling resistance
    c_r·m·g are lumped into F_x (a simplification: they act on the body, not the front axle).
    """

    __slots__ = ("_brake", "_drag", "_power", "_roll", "_traction", "_xp")

    def __init__(self, xp, p: VehicleParams) -> None:
        self._xp = xp
        self._traction, self._power, self._brake = p.traction_force, p.power, p.brake_force
        self._drag = 0.5 * AIR_DENSITY * p.cda
        self._roll = p.c_roll * p.m * G

    def _drive(self, vx):
        return self._xp.minimum(self._traction, self._power / self._xp.maximum(vx, 1.0))

    def force(self, tau, vx):
        """Net longitudinal force for the pedal command τ at speed v_x."""
        xp = self._xp
        gross = xp.where(tau >= 0.0, tau * self._drive(vx), tau * self._brake)
        return gross - self._drag * vx * vx - self._roll

    def throttle(self, force, vx):
        """The τ that yields the net force ``force`` (clipped to [−1, 1])."""
        xp = self._xp
        gross = force + self._drag * vx * vx + self._roll
        tau = xp.where(gross >= 0.0, gross / self._drive(vx), gross / self._brake)
        return xp.clip(tau, -1.0, 1.0)


def longitudinal_force(xp, tau, vx, p: VehicleParams):
    """F_x(τ, v) of :class:`Drivetrain`."""
    return Drivetrain(xp, p).force(tau, vx)


def throttle_for_force(xp, force, vx, p: VehicleParams):
    """Inverse of :func:`longitudinal_force`: the τ that yields the net force ``force`` (clipped)."""
    return Drivetrain(xp, p).throttle(force, vx)
