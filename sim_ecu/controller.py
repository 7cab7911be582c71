"""The tracking controllers: longitudinal (feedforward + PI on speed) and lateral δ = δ_FFW + δ_FB.

Lateral feedback — the six tuning parameters θ — is PID-based over two loops: a lateral-position
loop (P, I and filtered D on e_y) and a heading loop (P on e_ψ), their sum passed through a
first-order output filter. With the heuristic rules a production controller has:
- the integrator is reset at lap start, runs only while |e_y| < ``integrate_below`` (it is for
  steady offsets, not for transients) and while the steering command is not saturated
  (conditional-integration anti-windup), and its contribution is clamped to ±``i_limit``;
- the derivative acts on the measured e_y through a first-order filter (time constant t_d), so a
  small t_d passes sensor noise into δ̈;
- δ is saturated to ±``delta_max`` and rate-limited to ``delta_rate`` (road-wheel angle);
- gains are scheduled with speed: the e_y-loop terms scale with (v₀/v)² and the heading loop with
  v₀/v (v₀ = ``v_schedule``), which keeps the poles of the kinematic tracking-error dynamics
  ë_y ≈ v²/L·δ independent of speed, so one θ serves the 20 m/s turns and the 44 m/s straights;
- the heading loop acts on e_ψ plus the nominal steady-state sideslip (see
  :meth:`SteeringModel.sideslip`).

Feedforward: δ_FFW = κ_ref·(L + K_us·v²), the steady-state steering of the *nominal* car (kinematic
part plus understeer gradient). The controller never knows the plant it drives: every scenario is
controlled with the nominal model, which is what makes perturbed plants a fidelity gap.

Normalised θ ∈ [0,1]⁶ maps linearly to the physical ranges of :data:`dbc.theta.THETA_TABLE`, the
contract's one table, used by the simulator, the ECU and the bridge (the DBC carries the physical
values).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from dbc.lap_contract import DT
from dbc.theta import to_physical
from sim_ecu.vehicle import Drivetrain, VehicleParams


@dataclass(frozen=True)
class ControllerConfig:
    """Fixed (non-tuned) settings of the control system."""

    dt: float = DT  # s, controller period (100 Hz), the telemetry sample period
    delta_max: float = 0.55  # rad, road-wheel saturation
    delta_rate: float = 0.8  # rad/s, road-wheel rate limit
    i_limit: float = 0.05  # rad, clamp of the integral contribution
    integrate_below: float = 1.0  # m, |e_y| under which the integrator runs
    v_schedule: float = 20.0  # m/s, speed at which θ's gains apply unscaled
    preview: float = 0.15  # s, feedforward curvature taken v·preview ahead of the matched point
    kv: float = 1.5  # 1/s, speed-loop proportional gain (as acceleration per m/s error)
    kv_i: float = 0.3  # 1/s², speed-loop integral gain


class Gains(NamedTuple):
    kp: object
    ki: object
    kd: object
    kpsi: object
    a_d: object  # derivative-filter coefficient dt/(t_d + dt)
    a_out: object  # output-filter coefficient dt/(t_out + dt)


def gains_from_theta(theta: np.ndarray, dt: float, scalar: bool) -> Gains:
    """Physical gains and discrete filter coefficients for θ [n, 6] (floats if ``scalar``)."""
    phys = to_physical(theta)
    cols = [phys[:, i] for i in range(6)]
    g = Gains(cols[0], cols[1], cols[2], cols[3], dt / (cols[4] + dt), dt / (cols[5] + dt))
    if scalar:
        return Gains(*(float(c[0]) for c in g))
    return g


class SteeringModel:
    """The nominal car's steady-state steering, which the controller uses in place of the plant.

    Coefficients bound once from the nominal :class:`VehicleParams` (its properties recompute the
    cornering stiffnesses on every access, which is too slow for every controller period).
    """

    __slots__ = ("_l_car", "_lr", "_m_lf", "understeer", "wheelbase")

    def __init__(self, nominal: VehicleParams) -> None:
        self.wheelbase = nominal.wheelbase
        self.understeer = nominal.understeer_gradient
        self._lr, self._m_lf = nominal.lr, nominal.m * nominal.lf
        self._l_car = nominal.wheelbase * nominal.cornering_stiffness[1]

    def feedforward(self, kappa, v):
        """δ_FFW = κ·(L + K_us·v²) of the nominal car."""
        return kappa * (self.wheelbase + self.understeer * v * v)

    def sideslip(self, kappa, v):
        """Steady-state body sideslip β = κ·(l_r − m·l_f·v²/(L·C_αr)) of the linear nominal car.

        A car cornering at steady state points *off* the path tangent by −β, so the heading loop
        acts on e_ψ + β: without it the heading loop fights the car's natural sideslip in every turn.
        """
        return kappa * (self._lr - self._m_lf * v * v / self._l_car)


class LateralController:
    """The lateral controller of one batch of cars: gains, settings and the per-car state.

    State (floats on the scalar path, arrays of the batch otherwise): ``integ`` the integral
    contribution (rad), ``d_filt`` the filtered ė_y (m/s), ``out`` the output-filter state (rad),
    ``e_prev`` the previous measured e_y, ``delta_prev`` the previous command, ``saturated`` 1.0 if
    the last command hit a limit. Lap start: integrator reset, filters at rest, δ at its
    feedforward value.
    """

    STATE = ("integ", "d_filt", "out", "e_prev", "delta_prev", "saturated")
    __slots__ = (*STATE, "g", "_xp", "_c", "_model", "_step")

    def __init__(self, xp, gains: Gains, c: ControllerConfig, nominal: VehicleParams,
                 kappa0: float, v0: float, like) -> None:
        self._xp, self.g, self._c = xp, gains, c
        self._model = model = SteeringModel(nominal)
        self._step = c.delta_rate * c.dt
        zero = 0.0 * like
        self.integ = self.d_filt = self.out = self.e_prev = self.saturated = zero
        self.delta_prev = model.feedforward(kappa0, v0) + zero

    def step(self, e_y, e_psi, kappa, v):
        """One controller period → the δ command.

        ``kappa`` is the reference curvature at the preview point (see ``ControllerConfig.preview``).
        """
        xp, g, c, model = self._xp, self.g, self._c, self._model
        dt = c.dt
        d_filt = self.d_filt + g.a_d * ((e_y - self.e_prev) / dt - self.d_filt)
        run_i = (xp.abs(e_y) < c.integrate_below) * (1.0 - self.saturated)
        integ = xp.clip(self.integ + run_i * g.ki * e_y * dt, -c.i_limit, c.i_limit)
        q = c.v_schedule / xp.maximum(v, 5.0)  # gain scheduling: speed-invariant kinematic poles
        u = -(q * q * (g.kp * e_y + integ + g.kd * d_filt)
              + q * g.kpsi * (e_psi + model.sideslip(kappa, v)))
        out = self.out + g.a_out * (u - self.out)
        raw = model.feedforward(kappa, v) + out
        cmd = xp.clip(raw, -c.delta_max, c.delta_max)
        prev = self.delta_prev
        cmd = xp.clip(cmd, prev - self._step, prev + self._step)
        self.saturated = 1.0 * (xp.abs(cmd - raw) > 1e-9)
        self.integ, self.d_filt, self.out, self.e_prev, self.delta_prev = integ, d_filt, out, e_y, cmd
        return cmd

    def take(self, idx) -> None:
        """Keep only the cars ``idx`` (batch compaction)."""
        for name in self.STATE:
            setattr(self, name, getattr(self, name)[idx])
        self.g = Gains(*(a[idx] for a in self.g))


class SpeedController:
    """Speed controller: feedforward m·a_ref plus PI on the speed error, through the nominal
    drive-train inverse to a pedal command τ. State: the integrator (m/s²)."""

    __slots__ = ("_c", "_drivetrain", "_m", "_xp", "integ")

    def __init__(self, xp, c: ControllerConfig, nominal: VehicleParams, like) -> None:
        self._xp, self._c, self._m = xp, c, nominal.m
        self._drivetrain = Drivetrain(xp, nominal)
        self.integ = 0.0 * like

    def step(self, v, v_ref, a_ref):
        """One controller period → τ."""
        c = self._c
        err = v_ref - v
        self.integ = integ = self._xp.clip(self.integ + c.kv_i * err * c.dt, -2.0, 2.0)
        return self._drivetrain.throttle(self._m * (a_ref + c.kv * err + integ), v)

    def take(self, idx) -> None:
        self.integ = self.integ[idx]
