"""The simulator as the tuner's objective: the wiring the tuner itself never does.

``tuner`` takes objectives as functions (a batch of θ in, costs out) and never imports
``sim_ecu``; the application plugs the closed-loop simulation in here, once, for stage 1, the
benchmarks, the demo and the console.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from tuner.objective import SIM_FAILURE_COST

#: Stage 1's default plant: the nominal model, as in the paper (the car, or the emulated
#: ``test-vehicle``, is the high fidelity; running stage 1 on it would leave no fidelity gap).
LF_SCENARIO = "nominal"


def sim_objective(scenario: str, failure_cost: float = SIM_FAILURE_COST,
                  weights: tuple[float, float, float] | None = None
                  ) -> Callable[[np.ndarray], dict[str, np.ndarray]]:
    """θ [n, 6] → {"cost", "completed", "e_y_rms", "e_psi_rms", "ddelta_rms", "lap_time", …}."""
    from sim_ecu.lap import simulate_scenario
    from sim_ecu.scenarios import get_scenario
    from tuner.objective import DEFAULT_WEIGHTS

    get_scenario(scenario)  # an unknown name fails now, not at the first evaluation
    w = weights or DEFAULT_WEIGHTS

    def objective(theta: np.ndarray) -> dict[str, np.ndarray]:
        res = simulate_scenario(np.atleast_2d(theta), scenario, failure_cost=failure_cost,
                                weights=w)
        return res.as_dict()

    return objective


def sim_cost(scenario: str, failure_cost: float = SIM_FAILURE_COST) -> Callable[[np.ndarray], np.ndarray]:
    """θ [n, 6] → J [n] (what the regret benchmark evaluates)."""
    f = sim_objective(scenario, failure_cost)
    return lambda theta: f(theta)["cost"]
