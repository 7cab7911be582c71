"""Track geometry, the speed plan and the reference-point matcher."""

import math

import numpy as np
import pytest

from sim_ecu.matcher import ReferenceTable, match
from sim_ecu.planner import plan_speed
from sim_ecu.track import TrackSpec, build_track, default_track
from sim_ecu.vehicle import G, VehicleParams
from sim_ecu.xp import SCALAR, VEC

TRACK = default_track()


def test_track_is_a_closed_oval_of_about_a_kilometre():
    assert 900 < TRACK.length < 1100
    assert TRACK.closure_error < 1e-6
    # heading turns exactly once around
    assert TRACK.psi[-1] + TRACK.ds * TRACK.kappa[-1] == pytest.approx(TRACK.psi[0] + 2 * math.pi, abs=1e-6)


def test_track_position_heading_and_curvature_are_continuous_including_the_seam():
    x = np.append(TRACK.x, TRACK.x[0])
    y = np.append(TRACK.y, TRACK.y[0])
    step = np.hypot(np.diff(x), np.diff(y))
    assert step.max() == pytest.approx(TRACK.ds, rel=1e-3)  # no jumps, seam included
    assert step.min() == pytest.approx(TRACK.ds, rel=1e-3)
    psi = np.append(TRACK.psi, TRACK.psi[0] + 2 * math.pi)
    spec = TRACK.spec
    kmax = 1 / spec.radius
    assert np.abs(np.diff(psi)).max() <= kmax * TRACK.ds * 1.0001
    kap = np.append(TRACK.kappa, TRACK.kappa[0])
    # clothoids: curvature changes by at most (1/R)/L_c per metre
    assert np.abs(np.diff(kap)).max() <= kmax / spec.clothoid * TRACK.ds * 1.0001
    # heading is the integral of curvature: finite differences agree
    dpsi = np.diff(psi) / TRACK.ds
    kmid = 0.5 * (kap[1:] + kap[:-1])
    assert np.abs(dpsi - kmid).max() < 1e-4  # (κ kinks at knots between samples)


def test_other_track_specs_close_too():
    t = build_track(TrackSpec(straight=200.0, radius=35.0, clothoid=25.0))
    assert t.closure_error < 1e-6


@pytest.mark.parametrize("grip", [0.6, 0.8, 0.95])
def test_speed_profile_respects_the_friction_ellipse_and_is_periodic(grip):
    p = VehicleParams()
    prof = plan_speed(TRACK, p, grip)
    a_max = grip * p.mu * G
    ay = prof.v**2 * TRACK.kappa
    usage = (prof.a / a_max) ** 2 + (ay / a_max) ** 2
    assert usage.max() <= 1.0 + 1e-9
    # near the limit: somewhere the ellipse is (almost) fully used
    assert usage.max() > 0.99
    # consistent around the lap: the acceleration across the seam is as bounded as elsewhere
    seam = (prof.v[0] ** 2 - prof.v[-1] ** 2) / (2 * TRACK.ds)
    assert abs(seam) <= a_max * (1 + 1e-9)
    assert prof.v.min() == pytest.approx(math.sqrt(a_max * TRACK.spec.radius), rel=1e-6)


def test_faster_with_more_grip():
    p = VehicleParams()
    assert plan_speed(TRACK, p, 0.9).lap_time < plan_speed(TRACK, p, 0.7).lap_time


@pytest.mark.parametrize("xp", [SCALAR, VEC], ids=["scalar", "numpy"])
@pytest.mark.parametrize("s0", [10.0, 180.0, 260.0, 500.0, 990.0])
def test_matcher_recovers_known_offsets(xp, s0):
    ref = ReferenceTable.build(TRACK, plan_speed(TRACK, VehicleParams(), 0.8))
    i = int(s0 / TRACK.ds)
    s_true = i * TRACK.ds
    x0, y0, psi0 = TRACK.x[i], TRACK.y[i], TRACK.psi[i]
    d, phi = 0.7, -0.05
    px = x0 - d * math.sin(psi0)
    py = y0 + d * math.cos(psi0)
    if xp is VEC:
        px, py = np.array([px]), np.array([py])
    # the search starts 0.4 m off, as between two controller periods
    s, e_y, e_psi, *_ = match(xp, ref, px, py, psi0 + phi, s_true - 0.4)
    assert float(np.squeeze(e_y)) == pytest.approx(d, abs=1e-3)  # left of the path: positive
    assert float(np.squeeze(e_psi)) == pytest.approx(phi, abs=1e-4)
    assert float(np.squeeze(s)) == pytest.approx(s_true, abs=5e-3)


def test_heading_error_is_wrapped():
    ref = ReferenceTable.build(TRACK, plan_speed(TRACK, VehicleParams(), 0.8))
    _, _, e_psi, *_ = match(SCALAR, ref, TRACK.x[0], TRACK.y[0], TRACK.psi[0] + 2 * math.pi + 0.1, 0.0)
    assert e_psi == pytest.approx(0.1, abs=1e-9)
