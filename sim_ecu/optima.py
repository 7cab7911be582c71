"""Dense search for the global optimum J* of each scenario — what simple regrets are measured against.

Method (documented in ``bench/results/optima.json`` too): a scrambled Sobol design of 2^16 θ
(seeded) through the batch simulator, then Nelder–Mead refinement (θ clipped to the box) from the best few distinct
points; the best refined point is J*. The optimum of a scenario depends on the simulator and the θ
table, so the file is regenerated whenever either changes.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from scipy.optimize import minimize
from scipy.stats import qmc

from sim_ecu.lap import simulate_scenario
from sim_ecu.scenarios import get_scenario
from tuner.objective import SIM_FAILURE_COST

COMMAND = "hil-tune bench optima"


def _objective(name: str, failure_cost: float) -> Callable[[np.ndarray], np.ndarray]:
    get_scenario(name)  # an unknown name fails here, not in the middle of the search

    def f(theta: np.ndarray) -> np.ndarray:
        return simulate_scenario(np.clip(theta, 0.0, 1.0), name, failure_cost=failure_cost).cost

    return f


def dense_optimum(
    name: str,
    *,
    log2_n: int = 16,
    n_refine: int = 6,
    maxfev: int = 400,
    seed: int = 0,
    failure_cost: float = SIM_FAILURE_COST,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """J* and θ* of scenario ``name`` (see the module docstring)."""
    f = _objective(name, failure_cost)
    t0 = time.perf_counter()
    theta = qmc.Sobol(6, scramble=True, seed=seed).random_base2(log2_n)
    costs = np.concatenate([f(theta[i : i + 4096]) for i in range(0, len(theta), 4096)])
    t_sobol = time.perf_counter() - t0
    order = np.argsort(costs)
    starts: list[np.ndarray] = []
    for i in order:  # best few, at least 0.1 apart so refinements explore different basins
        if all(np.linalg.norm(theta[i] - s) > 0.1 for s in starts):
            starts.append(theta[i])
        if len(starts) == n_refine:
            break
    best_x, best_f = theta[order[0]], float(costs[order[0]])
    for x0 in starts:
        simplex = np.vstack([x0] + [np.clip(x0 + 0.04 * e, 0, 1) if x0 @ e < 0.96 else x0 - 0.04 * e
                                    for e in np.eye(6)])
        res = minimize(lambda x: float(f(x[None, :])[0]), x0, method="Nelder-Mead",
                       options={"maxfev": maxfev, "xatol": 1e-4, "fatol": 1e-7,
                                "initial_simplex": simplex})
        if res.fun < best_f:
            best_x, best_f = np.clip(res.x, 0.0, 1.0), float(res.fun)
        if progress:
            progress(f"{name}: refined from J={float(f(x0[None, :])[0]):.5f} to {res.fun:.5f}")
    r = simulate_scenario(best_x[None, :], name, failure_cost=failure_cost)
    return {
        "theta": [round(float(v), 6) for v in best_x],
        "cost": float(r.cost[0]),
        "e_y_rms": float(r.e_y_rms[0]),
        "e_psi_rms": float(r.e_psi_rms[0]),
        "ddelta_rms": float(r.ddelta_rms[0]),
        "sobol_best_cost": float(costs[order[0]]),
        "completed_share": float(np.mean(costs < failure_cost)),
        "n_sobol": len(theta),
        "seconds": round(time.perf_counter() - t0, 1),
        "sobol_seconds": round(t_sobol, 1),
    }


def cost_at(name: str, theta, failure_cost: float = SIM_FAILURE_COST) -> float:
    """J of one θ on a scenario (for the fidelity-gap table)."""
    return float(_objective(name, failure_cost)(np.atleast_2d(theta))[0])
