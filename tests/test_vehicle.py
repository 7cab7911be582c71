"""The single-track model against hand computation and the linear steady-state theory."""

import math

import numpy as np
import pytest

from sim_ecu.vehicle import VehicleParams, dynamics, longitudinal_force, throttle_for_force
from sim_ecu.xp import SCALAR, VEC

P = VehicleParams()


def hand_dynamics(x, delta, Fx, p):
    """Eqs. (2)–(4) written out term by term, independently of the package code."""
    _, _, psi, vx, vy, w = x
    af = delta - math.atan((vy + w * p.lf) / vx)
    ar = -math.atan((vy - w * p.lr) / vx)
    Ff = p.Df * math.sin(p.Cf * math.atan(p.Bf * af))
    Fr = p.Dr * math.sin(p.Cr * math.atan(p.Br * ar))
    return [
        vx * math.cos(psi) - vy * math.sin(psi),
        vx * math.sin(psi) + vy * math.cos(psi),
        w,
        (Fx * math.cos(delta) - Ff * math.sin(delta) + p.m * vy * w) / p.m,
        (Fx * math.sin(delta) + Ff * math.cos(delta) + Fr - p.m * vx * w) / p.m,
        ((Fx * math.sin(delta) + Ff * math.cos(delta)) * p.lf - Fr * p.lr) / p.Iz,
    ]


def test_dynamics_matches_hand_computation():
    x = [10.0, -3.0, 0.7, 22.0, 0.4, 0.25]
    got = dynamics(x, 0.05, 1500.0, P)
    assert got == pytest.approx(hand_dynamics(x, 0.05, 1500.0, P), rel=1e-12)
    # a known value: straight running, no steering, no slip → only the position derivatives
    straight = dynamics([0, 0, 0, 20.0, 0, 0], 0.0, 0.0, P)
    assert straight == pytest.approx([20.0, 0, 0, 0, 0, 0], abs=1e-12)


def test_dynamics_broadcasts_over_leading_dimensions():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4, 3, 6))
    x[..., 3] = 10 + rng.random((4, 3)) * 20
    delta = rng.normal(scale=0.05, size=(4, 3))
    out = dynamics(x, delta, 200.0, P)
    assert out.shape == (4, 3, 6)
    assert out[2, 1] == pytest.approx(hand_dynamics(x[2, 1], delta[2, 1], 200.0, P), rel=1e-10)


@pytest.mark.parametrize("v", [10.0, 15.0, 20.0])
def test_steady_state_yaw_rate_matches_linear_single_track(v):
    """ω_ss = v·δ / (L + K_us·v²) at small slip (δ small, speed held)."""
    delta = 0.01
    x = np.array([0.0, 0.0, 0.0, v, 0.0, 0.0])
    dt = 0.002
    for _ in range(int(6.0 / dt)):
        # hold v_x: choose F_x that cancels v̇_x, then RK4 the lateral states
        def f(s):
            d = dynamics(s, delta, 0.0, P)
            fx = -d[3] * P.m / math.cos(delta)
            return dynamics(s, delta, fx, P)

        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    w_lin = v * delta / (P.wheelbase + P.understeer_gradient * v * v)
    assert x[3] == pytest.approx(v, rel=1e-6)
    assert x[5] == pytest.approx(w_lin, rel=0.02)


def test_default_parameters_are_golf_like():
    assert P.m == pytest.approx(1430)
    assert P.wheelbase == pytest.approx(2.63)
    caf, car = P.cornering_stiffness
    assert 80e3 < caf < 160e3 and 70e3 < car < 160e3
    assert P.understeer_gradient > 0  # the GTI understeers
    assert P.Df == pytest.approx(0.95 * 1430 * 9.81 * 1.58 / 2.63)


def test_throttle_inverts_drive_train():
    for xp, v in ((SCALAR, 25.0), (VEC, np.array([5.0, 25.0, 40.0]))):
        for force in (-8000.0, -500.0, 0.0, 1500.0):
            tau = throttle_for_force(xp, force, v, P)
            assert np.all(np.abs(longitudinal_force(xp, tau, v, P) - force) < 1e-6)
