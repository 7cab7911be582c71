"""Simulation speed: one lap on the scalar path (real-time factor), and a batch of θ (ms per lap).

Both measured in one run on one core (numpy on this machine is single-threaded for these
element-wise kernels); medians over ``repeats``. The batch is the well-behaved neighbourhood of the
manual θ, so every lap runs to the end (failed laps stop early and would flatter the number).
"""

from __future__ import annotations

import platform
import statistics
import time

import numpy as np

from dbc.theta import SAFE_THETA_NORMALISED
from sim_ecu.lap import simulate_scenario

MANUAL = np.array(SAFE_THETA_NORMALISED)
SCENARIO = "nominal"  # with the simulation's actuator and sensor model, as every study runs


def one_lap(theta):
    """One lap per θ (day 0): the unit measured here. A scenario's J is ``NOISE_DAYS`` such laps."""
    return simulate_scenario(theta, SCENARIO, days=1)


def reference_loop_s(n: int = 3_000_000) -> float:
    """Seconds for a fixed pure-Python loop: the machine's speed at the time of the run (these
    shared machines were seen to differ by 2.5× within an hour), to read the numbers against."""
    t0 = time.perf_counter()
    acc = 0
    for i in range(n):
        acc += i * i
    return time.perf_counter() - t0


def sim_speed(batch: int = 1024, repeats: int = 5, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    thetas = np.clip(MANUAL + 0.03 * rng.standard_normal((batch, 6)), 0.0, 1.0)
    one_lap(MANUAL[None, :])  # warm caches (track, plan)
    single, lap_time = [], 0.0
    for _ in range(max(repeats, 3) * 3):
        t0 = time.perf_counter()
        r = one_lap(MANUAL[None, :])
        single.append(time.perf_counter() - t0)
        lap_time = float(r.lap_time[0])
    batch_s, completed = [], 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        rb = one_lap(thetas)
        batch_s.append(time.perf_counter() - t0)
        completed = float(np.mean(rb.completed))
    single_med = statistics.median(single)
    ref = statistics.median(reference_loop_s() for _ in range(3))
    batch_med = statistics.median(batch_s)
    return {
        "single_lap_ms_median": single_med * 1e3,
        "single_real_time_factor": lap_time / single_med,
        "simulated_lap_time_s": lap_time,
        "batch": batch,
        "batch_s_median": batch_med,
        "batch_ms_per_lap_median": batch_med / batch * 1e3,
        "batch_completed_share": completed,
        "batch_real_time_factor_per_core": lap_time * batch / batch_med,
        "repeats": repeats,
        "reference_python_loop_s": ref,
        "machine": f"{platform.machine()} {platform.python_implementation()} {platform.python_version()}",
        "targets": {"single_real_time_factor_min": 1000, "batch_ms_per_lap_max": 2.0},
    }
