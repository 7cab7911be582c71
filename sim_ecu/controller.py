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
- the heading loop acts on e_ψ plus the nominal steady-state sideslip (see :func:`sideslip_ss`).

Feedforward: δ_FFW = κ_ref·(L + K_us·v²), the steady-state steering of the *nominal* car (kinematic
part plus understeer gradient). The controller never knows the plant it drives: every scenario is
controlled with the nominal model, which is what makes perturbed plants a fidelity gap.

Normalised θ ∈ [0,1]⁶ maps linearly to the physical ranges of :data:`THETA_TABLE`, the one table
used by the simulator, the ECU and the bridge (the DBC carries the physical values).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from sim_ecu.vehicle import VehicleParams, throttle_for_force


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
THETA_NAMES = tuple(t.name for t in THETA_TABLE)
_LOW = np.array([t.low for t in THETA_TABLE])
_SPAN = np.array([t.high - t.low for t in THETA_TABLE])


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


@dataclass(frozen=True)
class ControllerConfig:
    """Fixed (non-tuned) settings of the control system."""

    dt: float = 0.01  # s, controller period (100 Hz)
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


class LateralState(NamedTuple):
    integ: object  # integral contribution (rad)
    d_filt: object  # filtered ė_y (m/s)
    out: object  # output-filter state (rad)
    e_prev: object  # previous measured e_y
    delta_prev: object  # previous steering command
    saturated: object  # 1.0 if the last command hit a limit, else 0.0


def feedforward(xp, kappa, v, nominal: VehicleParams):
    """δ_FFW = κ·(L + K_us·v²) of the nominal car."""
    return kappa * (nominal.wheelbase + nominal.understeer_gradient * v * v)


def sideslip_ss(kappa, v, nominal: VehicleParams):
    """Steady-state body sideslip β = κ·(l_r − m·l_f·v²/(L·C_αr)) of the linear nominal car.

    A car cornering at steady state points *off* the path tangent by −β, so the heading loop acts
    on e_ψ + β: without it the heading loop fights the car's natural sideslip in every turn.
    """
    return kappa * (nominal.lr - nominal.m * nominal.lf * v * v
                    / (nominal.wheelbase * nominal.cornering_stiffness[1]))


def lateral_step(xp, st: LateralState, e_y, e_psi, kappa, v, g: Gains, c: ControllerConfig,
                 nominal: VehicleParams):
    """One controller period of the lateral controller → (δ command, new state).

    ``kappa`` is the reference curvature at the preview point (see ``ControllerConfig.preview``).
    """
    dt = c.dt
    d_filt = st.d_filt + g.a_d * ((e_y - st.e_prev) / dt - st.d_filt)
    run_i = (xp.abs(e_y) < c.integrate_below) * (1.0 - st.saturated)
    integ = xp.clip(st.integ + run_i * g.ki * e_y * dt, -c.i_limit, c.i_limit)
    q = c.v_schedule / xp.maximum(v, 5.0)  # gain scheduling: speed-invariant kinematic poles
    u = -(q * q * (g.kp * e_y + integ + g.kd * d_filt)
          + q * g.kpsi * (e_psi + sideslip_ss(kappa, v, nominal)))
    out = st.out + g.a_out * (u - st.out)
    raw = feedforward(xp, kappa, v, nominal) + out
    cmd = xp.clip(raw, -c.delta_max, c.delta_max)
    step = c.delta_rate * dt
    cmd = xp.clip(cmd, st.delta_prev - step, st.delta_prev + step)
    saturated = 1.0 * (xp.abs(cmd - raw) > 1e-9)
    return cmd, LateralState(integ, d_filt, out, e_y, cmd, saturated)


def lateral_initial(xp, e_y, kappa, v, nominal: VehicleParams, like) -> LateralState:
    """Lap-start state: integrator reset, filters at rest, δ at its feedforward value."""
    zero = 0.0 * like
    ffw = feedforward(xp, kappa, v, nominal) + zero
    return LateralState(zero, zero, zero, e_y + zero, ffw, zero)


class SpeedState(NamedTuple):
    integ: object


def longitudinal_step(xp, st: SpeedState, v, v_ref, a_ref, c: ControllerConfig,
                      nominal: VehicleParams):
    """Speed controller: feedforward m·a_ref plus PI on the speed error → (τ, new state)."""
    err = v_ref - v
    integ = xp.clip(st.integ + c.kv_i * err * c.dt, -2.0, 2.0)
    force = nominal.m * (a_ref + c.kv * err + integ)
    return throttle_for_force(xp, force, v, nominal), SpeedState(integ)
