"""The two namespaces of the simulation kernel agree with numpy and math."""

import math

import numpy as np

from sim_ecu.xp import SCALAR, VEC, wrap_angle


def test_vec_sin_and_cos_match_numpy_to_an_ulp_over_many_turns():
    x = np.linspace(-60.0, 60.0, 600_001)  # ±10 turns: headings are unwrapped over laps
    assert np.max(np.abs(VEC.sin(x) - np.sin(x))) <= 4.5e-16
    assert np.max(np.abs(VEC.cos(x) - np.cos(x))) <= 4.5e-16


def test_vec_sin_and_cos_stay_finite_at_the_half_angle_poles():
    poles = np.array([math.pi * (2 * k + 1) for k in range(-5, 5)])
    x = np.concatenate([np.nextafter(poles, -np.inf), poles, np.nextafter(poles, np.inf)])
    s, c = VEC.sin(x), VEC.cos(x)
    assert np.all(np.isfinite(s)) and np.all(np.isfinite(c))
    assert np.max(np.abs(s - np.sin(x))) < 1e-15
    assert np.max(np.abs(c + 1.0)) < 1e-15


def test_scalar_helpers_equal_their_numpy_counterparts():
    for a, b in ((1.0, 2.0), (2.0, 1.0), (-3.0, -3.0)):
        assert SCALAR.minimum(a, b) == np.minimum(a, b)
        assert SCALAR.maximum(a, b) == np.maximum(a, b)
    for a in (-2.0, -1.0, 0.3, 1.0, 5.0):
        assert SCALAR.clip(a, -1.0, 1.0) == np.clip(a, -1.0, 1.0)


def test_wrap_angle_lands_in_minus_pi_to_pi_on_both_paths():
    a = np.array([-7.0, -math.pi, 0.0, 3.0, math.pi, 10.0])
    w = wrap_angle(VEC, a)
    assert np.all((w >= -math.pi) & (w < math.pi))
    assert np.allclose(np.sin(w), np.sin(a)) and np.allclose(np.cos(w), np.cos(a))
    assert [wrap_angle(SCALAR, float(v)) for v in a] == list(w)


def test_sincos_is_bit_for_bit_the_separate_sin_and_cos_on_both_paths():
    # the kernel takes both from one call; committed J values depend on these exact bits
    x = np.linspace(-60.0, 60.0, 100_001)
    s, c = VEC.sincos(x)
    assert np.array_equal(s, VEC.sin(x)) and np.array_equal(c, VEC.cos(x))
    for v in (-3.0, 0.0, 0.7, 40.0):
        assert SCALAR.sincos(v) == (math.sin(v), math.cos(v))


def test_vec_clip_equals_numpy_clip_bit_for_bit():
    rng = np.random.default_rng(1)
    a, lo = rng.normal(size=1000), rng.normal(size=1000) - 1.0
    assert np.array_equal(VEC.clip(a, lo, lo + 1.5), np.clip(a, lo, lo + 1.5))
    assert np.array_equal(VEC.clip(a, -0.5, 0.5), np.clip(a, -0.5, 0.5))
