"""Dense search for the global optimum J* of each scenario — what simple regrets are measured against.

Method (documented in ``bench/results/optima.json`` too): a scrambled Sobol design of 2^n θ
(seeded) through the batch simulator; differential evolution from a population of the best and
of random Sobol points (the landscape has several basins within 1–2 % of each other, and the
best few Sobol points alone missed one); from each of the best few distinct points a batched
local search (rounds of uniform samples in a box around the incumbent, the box shrinking each
round); then Nelder–Mead restarted from the best point until a restart gains less than 1e-5.
Everything but the simplex is batched because a scenario's J costs one lap per noise day, and the
batch simulator runs hundreds of laps in the time of a few single ones; the local search also
steps over the failure pockets near a constrained optimum that stop a simplex. The optimum of a scenario depends on the
simulator and the θ table, so the file is regenerated whenever either changes.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from scipy.optimize import differential_evolution, minimize
from scipy.stats import qmc

from sim_ecu.lap import simulate_scenario
from sim_ecu.scenarios import NOISE_DAYS, get_scenario
from tuner.objective import SIM_FAILURE_COST

COMMAND = "hil-tune bench optima"


def scenario_cost(name: str, failure_cost: float = SIM_FAILURE_COST
                  ) -> Callable[[np.ndarray], np.ndarray]:
    """θ [n, 6] → the scenario's J [n], θ clipped to the box: what every search here minimises
    (optimisers step outside [0, 1]; the clip keeps them on its faces)."""
    get_scenario(name)  # an unknown name fails here, not in the middle of the search

    def f(theta: np.ndarray) -> np.ndarray:
        return simulate_scenario(np.clip(theta, 0.0, 1.0), name, failure_cost=failure_cost).cost

    return f


def dense_optimum(
    name: str,
    *,
    log2_n: int = 14,
    n_refine: int = 3,
    de_pop: int = 240,
    de_generations: int = 40,
    maxfev: int = 200,
    seed: int = 0,
    failure_cost: float = SIM_FAILURE_COST,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """J* and θ* of scenario ``name`` (see the module docstring)."""
    f = scenario_cost(name, failure_cost)
    t0 = time.perf_counter()
    theta = qmc.Sobol(6, scramble=True, seed=seed).random_base2(log2_n)
    costs = np.concatenate([f(theta[i : i + 4096]) for i in range(0, len(theta), 4096)])
    t_sobol = time.perf_counter() - t0
    order = np.argsort(costs)
    sobol_best = float(costs[order[0]])
    rng = np.random.default_rng(seed)
    # the population: the best Sobol points (the basins found) and as many others (diversity)
    pool = np.concatenate([order[: de_pop // 2], rng.choice(order[de_pop // 2 :], de_pop - de_pop // 2,
                                                             replace=False)])
    de = differential_evolution(lambda x: f(x.T), [(0.0, 1.0)] * theta.shape[1], init=theta[pool],
                                maxiter=de_generations, vectorized=True, updating="deferred",
                                polish=False, tol=0.0, seed=seed)
    if progress:
        progress(f"{name}: Sobol best J={sobol_best:.5f}, differential evolution J={de.fun:.5f}")
    cand = np.vstack([de.population, theta[order[:de_pop]]])
    cand_f = np.concatenate([de.population_energies, costs[order[:de_pop]]])
    starts: list[tuple[np.ndarray, float]] = []
    for i in np.argsort(cand_f):  # best few, at least 0.1 apart so refinements explore different basins
        if all(np.linalg.norm(cand[i] - x) > 0.1 for x, _ in starts):
            starts.append((cand[i], float(cand_f[i])))
        if len(starts) == n_refine:
            break
    best_x, _ = _refine_from(f, *starts[0], starts, rng, maxfev, progress, name)
    return {
        **optimum_entry(name, best_x, failure_cost),
        "sobol_best_cost": sobol_best,
        "de_best_cost": float(de.fun),
        "completed_share": float(np.mean(costs < failure_cost)),
        "n_sobol": len(theta),
        "noise_days": NOISE_DAYS,
        "method": (f"J over {NOISE_DAYS} noise days (failed if any fails); {len(theta)} scrambled "
                   f"Sobol θ (seed {seed}); differential evolution, {de_pop} θ × "
                   f"{de_generations} generations from the best and random Sobol θ; batched local "
                   f"search from the best {n_refine} distinct; Nelder–Mead restarts until a "
                   "restart gains < 1e-5"),
        "seconds": round(time.perf_counter() - t0, 1),
        "sobol_seconds": round(t_sobol, 1),
    }


def refine_optimum(name: str, entry: dict, starts: list[np.ndarray], *, seed: int = 0,
                   maxfev: int = 200, failure_cost: float = SIM_FAILURE_COST,
                   progress: Callable[[str], None] | None = None) -> dict:
    """``entry`` (a :func:`dense_optimum` result) refined from more starting points: a batched
    local search from each, then Nelder–Mead from the best. Never worse than ``entry``.

    The landscape has narrow basins within 1–3 % of each other that one search can miss; the
    optima of the neighbouring scenarios (and of earlier runs) are good places to look.
    """
    f = scenario_cost(name, failure_cost)
    t0 = time.perf_counter()
    known = [(np.clip(np.asarray(x0, dtype=float), 0.0, 1.0), None) for x0 in starts]
    best_x, best_f = _refine_from(f, np.array(entry["theta"], dtype=float), entry["cost"], known,
                                  np.random.default_rng(seed), maxfev, progress, name)
    if best_f >= entry["cost"]:
        return {**entry, "refined_from_starts": len(starts)}
    return {**entry, **optimum_entry(name, best_x, failure_cost),
            "search_cost": entry.get("search_cost", entry["cost"]),
            "refined_from_starts": len(starts),
            "refine_seconds": round(time.perf_counter() - t0, 1)}


def _refine_from(f: Callable[[np.ndarray], np.ndarray], best_x: np.ndarray, best_f: float,
                 starts: list[tuple[np.ndarray, float | None]], rng: np.random.Generator,
                 maxfev: int, progress: Callable[[str], None] | None,
                 name: str) -> tuple[np.ndarray, float]:
    """The incumbent improved by a local search from each start (its J, if not known yet, is
    evaluated) and then Nelder–Mead restarts from the best."""
    for x0, f0 in starts:
        f0 = float(f(x0[None, :])[0]) if f0 is None else f0
        x, fx = local_search(f, x0, f0, rng)
        if progress:
            progress(f"{name}: local search from J={f0:.5f} to {fx:.5f}")
        if fx < best_f:
            best_x, best_f = x, fx
    return polish(f, best_x, best_f, maxfev, progress=progress, name=name)


def optimum_entry(name: str, theta: np.ndarray, failure_cost: float = SIM_FAILURE_COST) -> dict:
    """θ* rounded as the file keeps it, with J* and its terms evaluated at that rounded θ (so the
    committed J* re-simulates exactly)."""
    theta = np.round(np.asarray(theta, dtype=float), 6)
    r = simulate_scenario(theta[None, :], name, failure_cost=failure_cost)
    return {"theta": [float(v) for v in theta], "cost": float(r.cost[0]),
            "e_y_rms": float(r.e_y_rms[0]), "e_psi_rms": float(r.e_psi_rms[0]),
            "ddelta_rms": float(r.ddelta_rms[0])}


def local_search(f: Callable[[np.ndarray], np.ndarray], x: np.ndarray, fx: float,
                 rng: np.random.Generator, *, radius: float = 0.1, shrink: float = 0.6,
                 rounds: int = 8, n: int = 256) -> tuple[np.ndarray, float]:
    """Batched random local search: ``n`` uniform points in the box x ± r (clipped to [0, 1]) per
    round, move to the best if it improves, r ×= ``shrink``."""
    for _ in range(rounds):
        cand = np.clip(x + radius * rng.uniform(-1.0, 1.0, (n, x.size)), 0.0, 1.0)
        c = f(cand)
        i = int(np.argmin(c))
        if c[i] < fx:
            x, fx = cand[i], float(c[i])
        radius *= shrink
    return x, fx


def _nelder_mead(f: Callable[[np.ndarray], np.ndarray], x0: np.ndarray,
                 maxfev: int) -> tuple[np.ndarray, float]:
    """One bounded Nelder–Mead run from ``x0`` with a simplex of 0.04 per axis (inward at the box)."""
    simplex = np.vstack([x0] + [np.clip(x0 + 0.04 * e, 0, 1) if x0 @ e < 0.96 else x0 - 0.04 * e
                                for e in np.eye(6)])
    res = minimize(lambda x: float(f(x[None, :])[0]), x0, method="Nelder-Mead",
                   options={"maxfev": maxfev, "xatol": 1e-4, "fatol": 1e-7,
                            "initial_simplex": simplex})
    return np.clip(res.x, 0.0, 1.0), float(f(np.clip(res.x, 0.0, 1.0)[None, :])[0])


def polish(f: Callable[[np.ndarray], np.ndarray], x: np.ndarray, fx: float, maxfev: int = 400,
           *, max_restarts: int = 3, progress: Callable[[str], None] | None = None,
           name: str = "") -> tuple[np.ndarray, float]:
    """Restart Nelder–Mead from the best point until a restart gains less than 1e-5."""
    for _ in range(max_restarts):
        x_new, f_new = _nelder_mead(f, x, maxfev)
        if progress:
            progress(f"{name}: restart from J={fx:.5f} to {min(f_new, fx):.5f}")
        if f_new >= fx - 1e-5:
            if f_new < fx:
                x, fx = x_new, f_new
            break
        x, fx = x_new, f_new
    return x, fx


def cost_at(name: str, theta, failure_cost: float = SIM_FAILURE_COST) -> float:
    """J of one θ on a scenario (for the fidelity-gap table)."""
    return float(scenario_cost(name, failure_cost)(np.atleast_2d(theta))[0])
