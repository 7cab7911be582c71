"""The two array namespaces the simulation kernel is written against.

The closed-loop kernel (dynamics, matcher, controllers) is written ONCE against a tiny namespace
``xp``: :data:`VEC` is numpy (for batches of θ), :data:`SCALAR` is the same set of functions on
Python floats via :mod:`math`. numpy's per-call overhead (~1 µs) dominates at a batch of one —
a single lap through numpy runs ~10× slower than through floats — so a single θ, and the ECU
which steps one car in real time, use :data:`SCALAR`; batches use :data:`VEC`. Only the functions
the kernel needs are here.

The scalar ``minimum``/``maximum``/``clip`` are plain conditionals: CPython's builtin ``min``/``max``
parse their arguments as iterables and cost ~2.5× a Python-level comparison on two floats.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np


def _where(cond, a, b):
    return a if cond else b


def _min(a, b):
    return a if a < b else b  # noqa: FURB136 (builtin min is the slow path this avoids)


def _max(a, b):
    return a if a > b else b  # noqa: FURB136


def _clip(a, lo, hi):
    return lo if a < lo else (hi if a > hi else a)  # noqa: FURB136


def _tan_sin(x):
    """sin x = 2t / (1 + t²) with t = tan(x/2), within an ulp of ``np.sin`` (tested).

    tan has period π, so no range reduction is needed; at the poles (x = π + 2kπ) t is ~1e16
    and the formula still gives sin ≈ 0, cos = −1.
    """
    t = np.tan(0.5 * x)
    return (t + t) / (1.0 + t * t)


def _tan_cos(x):
    """cos x = (1 − t²) / (1 + t²) with t = tan(x/2)."""
    t = np.tan(0.5 * x)
    t2 = t * t
    return (1.0 - t2) / (1.0 + t2)


def _tan_sincos(x):
    """``(sin x, cos x)`` from one tan: the same operations as :func:`_tan_sin` and
    :func:`_tan_cos` (so bit for bit their results), with t, t² and 1 + t² shared."""
    t = np.tan(0.5 * x)
    t2 = t * t
    d = 1.0 + t2
    return (t + t) / d, (1.0 - t2) / d


def _np_sincos(x):
    return np.sin(x), np.cos(x)


def _math_sincos(x, _sin=math.sin, _cos=math.cos):  # bound: no module lookups per call
    return _sin(x), _cos(x)


def _vec_clip(a, lo, hi):
    """``np.clip`` without its Python-level wrappers (a third of its cost at a batch of 1024):
    the same min-of-max, so the same result."""
    return np.minimum(np.maximum(a, lo), hi)


def _simd_tan() -> bool:
    """Whether numpy runs float64 ``tan`` through a SIMD (AVX-512) loop on this CPU."""
    try:
        from numpy.lib.introspect import opt_func_info

        target = opt_func_info(func_name="^tan$")["tan"]["dd"]["current"]
    except (ImportError, KeyError, TypeError):
        return False
    return "baseline" not in target and ("V4" in target or "AVX512" in target)


#: numpy 2.x evaluates float64 sin and cos with an accurate element-by-element loop (~9 ns an
#: element on this machine's AVX-512 CPU) but tan, like arctan, with SIMD (~1.3 ns), so where tan
#: is vectorised the half-angle forms run the batch kernel's 22 sines and cosines per step 2.2×
#: as fast. Elsewhere numpy's own sin and cos are used.
VEC_TRIG = (_tan_sin, _tan_cos, _tan_sincos) if _simd_tan() else (np.sin, np.cos, _np_sincos)


def _vec_floor_int(a):
    return np.floor(a).astype(np.intp)


VEC = SimpleNamespace(
    sin=VEC_TRIG[0],
    cos=VEC_TRIG[1],
    sincos=VEC_TRIG[2],
    arctan=np.arctan,
    abs=np.abs,
    where=np.where,
    clip=_vec_clip,
    minimum=np.minimum,
    maximum=np.maximum,
    floor=np.floor,
    floor_int=_vec_floor_int,
)

SCALAR = SimpleNamespace(
    sin=math.sin,
    cos=math.cos,
    sincos=_math_sincos,
    arctan=math.atan,
    abs=abs,
    where=_where,
    clip=_clip,
    minimum=_min,
    maximum=_max,
    floor=math.floor,
    floor_int=math.floor,
)


_TWO_PI = 2.0 * math.pi


def wrap_angle(xp, a):
    """Wrap an angle to [−π, π)."""
    return a - _TWO_PI * xp.floor((a + math.pi) / _TWO_PI)
