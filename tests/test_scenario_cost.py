"""A scenario's J of θ: one lap per noise day, their mean, failed if any day fails."""

from __future__ import annotations

import numpy as np
import pytest

from dbc.lap_contract import limit_usage
from dbc.theta import SAFE_THETA_NORMALISED
from sim_ecu.lap import simulate_laps, simulate_scenario
from sim_ecu.scenarios import NOISE_DAYS, get_scenario
from tuner.objective import SIM_FAILURE_COST

SAFE = np.array([SAFE_THETA_NORMALISED])


def _days(theta, name: str, days: int = NOISE_DAYS):
    sc = get_scenario(name)
    return [simulate_laps(theta, sc.params, effects=sc.effects.on_day(d)) for d in range(days)]


def test_day_zero_is_the_lap_the_ecu_drives_and_days_differ():
    sc = get_scenario("nominal")
    one = simulate_scenario(SAFE, "nominal", days=1)
    ecu_lap = simulate_laps(SAFE, sc.params, effects=sc.effects)
    assert one.cost[0] == ecu_lap.cost[0]
    costs = [r.cost[0] for r in _days(SAFE, "nominal")]
    assert len(set(costs)) == NOISE_DAYS  # each day is its own noise realisation


def test_a_completed_theta_costs_the_mean_of_its_days():
    days = _days(SAFE, "study1")
    r = simulate_scenario(SAFE, "study1")
    assert all(d.completed[0] for d in days) and r.completed[0]
    assert r.cost[0] == pytest.approx(np.mean([d.cost[0] for d in days]), rel=1e-12)
    assert r.max_abs_e_y[0] == max(d.max_abs_e_y[0] for d in days)
    assert r.max_abs_e_psi[0] == max(d.max_abs_e_psi[0] for d in days)


def test_a_theta_that_fails_on_one_day_fails_with_the_failure_cost():
    # search a small random set for θ that complete on some days and fail on others
    theta = np.random.default_rng(5).random((256, 6))
    days = _days(theta, "nominal")
    done = np.array([d.completed for d in days])
    mixed = np.flatnonzero(done.any(axis=0) & ~done.all(axis=0))
    assert mixed.size, "no θ completes on some days only: the test set needs another seed"
    r = simulate_scenario(theta[mixed], "nominal", failure_cost=0.7)
    assert not r.completed.any()
    assert np.all(r.cost == 0.7)
    # the peak of a failed θ is its failing day's, so it has used up a limit
    assert all(limit_usage(y, p) > 1.0 for y, p in zip(r.max_abs_e_y, r.max_abs_e_psi))


def test_random_theta_some_complete_some_fail_and_completed_cost_below_failure():
    """Monotone failure: a completed θ never costs as much as a failed one (issue 11)."""
    theta = np.random.default_rng(0).random((256, 6))
    r = simulate_scenario(theta, "nominal")
    assert 0 < r.completed.sum() < 256
    assert np.all(r.cost[r.completed] < SIM_FAILURE_COST)
    assert np.all(r.cost[~r.completed] == SIM_FAILURE_COST)


def test_days_must_be_positive():
    with pytest.raises(ValueError, match="days must be"):
        simulate_scenario(SAFE, "nominal", days=0)
