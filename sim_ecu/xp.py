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


def _vec_floor_int(a):
    return np.floor(a).astype(np.intp)


VEC = SimpleNamespace(
    name="numpy",
    sin=np.sin,
    cos=np.cos,
    arctan=np.arctan,
    arctan2=np.arctan2,
    sqrt=np.sqrt,
    abs=np.abs,
    where=np.where,
    clip=np.clip,
    minimum=np.minimum,
    maximum=np.maximum,
    floor=np.floor,
    floor_int=_vec_floor_int,
    pi=math.pi,
)

SCALAR = SimpleNamespace(
    name="scalar",
    sin=math.sin,
    cos=math.cos,
    arctan=math.atan,
    arctan2=math.atan2,
    sqrt=math.sqrt,
    abs=abs,
    where=_where,
    clip=_clip,
    minimum=_min,
    maximum=_max,
    floor=math.floor,
    floor_int=math.floor,
    pi=math.pi,
)


def wrap_angle(xp, a):
    """Wrap an angle to [−π, π)."""
    return a - 2.0 * xp.pi * xp.floor((a + xp.pi) / (2.0 * xp.pi))
