"""Closed-loop laps: outcomes, batch/single equality, J from traces, scenarios."""

import dataclasses

import numpy as np
import pytest

from dbc.lap_contract import FAIL_E_PSI, FAIL_E_Y, limit_usage
from dbc.theta import SAFE_THETA_NORMALISED, THETA_TABLE, to_normalised, to_physical, validate_theta
from sim_ecu.lap import LapSetup, SingleLap, simulate_laps
from sim_ecu.scenarios import NOMINAL, SCENARIOS, get_scenario, vehicle_params
from tuner.feasibility import feasibility_target
from tuner.objective import COMPLETED_COST_CAP, SIM_FAILURE_COST, lap_cost

MANUAL = list(SAFE_THETA_NORMALISED)  # the ECU's safe set: a conservative manual tuning


def test_a_good_theta_completes_the_lap():
    r = simulate_laps([MANUAL])
    assert r.completed[0]
    assert 0.0 < r.cost[0] < 0.5  # below the failure cost, as in the paper
    assert r.max_abs_e_y[0] < 1.0
    assert 30.0 < r.lap_time[0] < 45.0


def test_a_destabilising_theta_fails_with_the_failure_cost():
    # stiff position loop, no heading damping, heavy output lag: oscillates off the track
    bad = [1.0, 0.0, 0.0, 0.0, 1.0, 1.0]
    r = simulate_laps([bad], failure_cost=0.5)
    assert not r.completed[0]
    assert r.cost[0] == 0.5
    assert r.lap_time[0] < 35.0  # ended early: it weaves beyond the heading limit first
    r2 = simulate_laps([bad], failure_cost=1.0)
    assert r2.cost[0] == 1.0
    # without the heading limit it weaves on until it leaves the 3 m corridor
    wide = simulate_laps([bad], setup=LapSetup(fail_e_psi=10.0))
    assert not wide.completed[0] and wide.max_abs_e_y[0] > FAIL_E_Y
    assert r.max_abs_e_y[0] < FAIL_E_Y and r.lap_time[0] < wide.lap_time[0] < 35.0


def test_the_heading_limit_fails_a_lap_on_the_batch_and_the_single_path_alike():
    """|e_ψ| > fail_e_psi ends a lap as failed at its first sample beyond it, like |e_y| > 3 m."""
    tight = LapSetup(fail_e_psi=0.01)  # MANUAL reaches |e_ψ| ≈ 0.04 rad on the nominal lap
    single = simulate_laps([MANUAL], setup=tight, traces=True)
    batch = simulate_laps([MANUAL, MANUAL], setup=tight)
    assert not single.completed[0] and not batch.completed.any()
    assert single.cost[0] == SIM_FAILURE_COST and single.max_abs_e_y[0] < 1.0
    assert list(batch.n_samples) == [single.n_samples[0]] * 2
    assert np.all(np.abs(single.traces[0]["e_psi"]) <= 0.01)  # the samples before the failing one
    lap = SingleLap(np.array([MANUAL]), NOMINAL, setup=tight)
    while (last := lap.step()) is not None:
        failing = last
    assert (lap.outcome, lap.failed_on, lap.n_samples) == ("failed", "e_psi", single.n_samples[0])
    assert abs(failing.e_psi) > 0.01 and failing.k == lap.n_samples
    # its peak |e_ψ| is the failing sample's, on both paths
    assert single.max_abs_e_psi[0] == abs(failing.e_psi)
    np.testing.assert_allclose(batch.max_abs_e_psi, abs(failing.e_psi), rtol=1e-12)
    # a limit out of reach changes nothing on a lap that stays well inside the default one
    loose = simulate_laps([MANUAL], setup=LapSetup(fail_e_psi=10.0))
    default = simulate_laps([MANUAL])
    assert loose.completed[0] and default.completed[0] and loose.cost[0] == default.cost[0]
    assert FAIL_E_PSI == LapSetup().fail_e_psi


def test_a_lap_failing_on_the_heading_limit_has_used_it_up():
    """A lap that fails on |e_ψ| with |e_y| far inside 3 m used more than all of a limit — its
    peak |e_ψ| (the failing sample's) says so and the feasibility target sees it: g ≥ 0 for the
    failed lap, g < 0 for the completed one, which came nearer the heading limit too."""
    bad = [1.0, 0.0, 0.0, 0.0, 1.0, 1.0]  # weaves beyond the heading limit within seconds
    lap = SingleLap(np.array([bad]), NOMINAL)
    while (last := lap.step()) is not None:
        failing = last
    assert (lap.outcome, lap.failed_on) == ("failed", "e_psi")
    batch, single = simulate_laps([MANUAL, bad]), simulate_laps([bad])
    for r, i in ((batch, 1), (single, 0)):
        assert not r.completed[i] and r.max_abs_e_y[i] < FAIL_E_Y / 2
        assert r.max_abs_e_psi[i] == pytest.approx(abs(failing.e_psi), rel=1e-12)
        assert r.max_abs_e_psi[i] > FAIL_E_PSI
        assert limit_usage(r.max_abs_e_y[i], r.max_abs_e_psi[i]) > 1.0 > r.max_abs_e_y[i] / FAIL_E_Y
        assert r.row(i)["max_abs_e_psi"] == r.max_abs_e_psi[i]
        assert r.as_dict()["max_abs_e_psi"] is r.max_abs_e_psi  # what stage 1 keeps in terms
    g = feasibility_target(batch.max_abs_e_y, batch.completed, batch.max_abs_e_psi)
    assert batch.completed.tolist() == [True, False] and g[1] >= 0 > g[0]
    assert batch.max_abs_e_psi[0] / FAIL_E_PSI > batch.max_abs_e_y[0] / FAIL_E_Y
    assert g[0] == pytest.approx(np.log(batch.max_abs_e_psi[0] / FAIL_E_PSI))


def test_a_lap_beyond_the_time_limit_fails_on_time():
    lap = SingleLap(np.array([MANUAL]), NOMINAL, setup=LapSetup(max_time_factor=0.05))
    while lap.step() is not None:
        pass
    assert (lap.outcome, lap.failed_on) == ("failed", "time")


def test_batch_results_equal_single_results():
    rng = np.random.default_rng(3)
    thetas = np.vstack([MANUAL, [1.0, 0.0, 0.0, 0.0, 1.0, 1.0], rng.random((4, 6))])
    batch = simulate_laps(thetas)
    for i, th in enumerate(thetas):
        single = simulate_laps([th])
        for key in ("cost", "completed", "e_y_rms", "lap_time", "max_abs_e_y", "max_abs_e_psi",
                    "n_samples"):
            a, b = getattr(batch, key)[i], getattr(single, key)[0]
            if isinstance(a, (float, np.floating)) and np.isnan(a):
                assert np.isnan(b)
            else:
                assert a == pytest.approx(b, rel=1e-12, abs=1e-12), key


def test_cost_recomputed_from_traces_equals_the_reported_cost():
    sc = get_scenario("test-vehicle")
    r = simulate_laps([MANUAL], sc.params, effects=sc.effects, traces=True)
    tr = r.traces[0]
    assert set(tr) >= {"t", "s", "x", "y", "v", "e_y", "e_psi", "delta"}
    assert len(tr["t"]) == r.n_samples[0]
    # a completed lap's peaks are over its samples
    assert (r.max_abs_e_y[0], r.max_abs_e_psi[0]) == (np.max(np.abs(tr["e_y"])),
                                                      np.max(np.abs(tr["e_psi"])))
    assert lap_cost(tr["e_y"], tr["e_psi"], tr["delta"], r.dt) == pytest.approx(r.cost[0], rel=1e-12)
    assert np.allclose(np.diff(tr["t"]), 0.01)


def test_weights_change_the_cost_as_defined():
    a = simulate_laps([MANUAL], weights=(1.0, 0.0, 0.0))
    assert a.cost[0] == pytest.approx(a.e_y_rms[0])
    # RMS δ̈ ≈ 1.8 rad/s²: more than the default failure cost, so a failure must cost more
    b = simulate_laps([MANUAL], weights=(0.0, 0.0, 1.0), failure_cost=10.0)
    assert b.cost[0] == pytest.approx(b.ddelta_rms[0])


def test_a_completed_lap_never_costs_as_much_as_a_failure():
    """Monotone failure: J of a completed lap is capped below the failure cost (model_cost)."""
    b = simulate_laps([MANUAL], weights=(0.0, 0.0, 1.0))  # J = RMS δ̈ ≈ 1.8
    assert b.completed[0] and b.ddelta_rms[0] > SIM_FAILURE_COST
    assert b.cost[0] == pytest.approx(COMPLETED_COST_CAP * SIM_FAILURE_COST)


def test_scenarios_change_exactly_their_parameter():
    expected = {
        "study1": {"m": NOMINAL.m - 300},
        "study2": {"lf": NOMINAL.lf - 0.1},
        "study3": {"Df": NOMINAL.Df * 1.03, "Dr": NOMINAL.Dr * 1.03},
        "D+1%": {"Df": NOMINAL.Df * 1.01, "Dr": NOMINAL.Dr * 1.01},
        "D+5%": {"Df": NOMINAL.Df * 1.05, "Dr": NOMINAL.Dr * 1.05},
        "D+10%": {"Df": NOMINAL.Df * 1.10, "Dr": NOMINAL.Dr * 1.10},
        "nominal": {},
    }
    for name, changes in expected.items():
        p = vehicle_params(name)
        diff = {
            f.name: getattr(p, f.name)
            for f in dataclasses.fields(p)
            if getattr(p, f.name) != getattr(NOMINAL, f.name)
        }
        assert diff.keys() == changes.keys(), name
        for k, v in changes.items():
            assert diff[k] == pytest.approx(v)
        assert SCENARIOS[name].effects == get_scenario("nominal").effects  # no plant effects


def test_test_vehicle_differs_from_the_model_and_is_seeded():
    tv = get_scenario("test-vehicle")
    assert tv.effects.actuator_lag > 0 and tv.effects.pos_noise > 0
    assert tv.params != NOMINAL
    a = simulate_laps([MANUAL], tv.params, effects=tv.effects)
    b = simulate_laps([MANUAL], tv.params, effects=tv.effects)
    assert a.cost[0] == b.cost[0]  # same seed, same "day"
    nominal = simulate_laps([MANUAL])
    assert a.cost[0] != pytest.approx(nominal.cost[0], rel=0.01)


def test_unknown_scenario_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown scenario 'nope'.*nominal"):
        get_scenario("nope")


@pytest.mark.parametrize(
    "bad, msg",
    [([0.1] * 5, "6 values"), ([0.1] * 5 + [1.5], r"\[0, 1\]"), ([0.1] * 5 + [float("nan")], "NaN")],
)
def test_malformed_theta_is_refused(bad, msg):
    with pytest.raises(ValueError, match=msg):
        validate_theta(bad)


def test_theta_table_maps_both_ways():
    th = np.array(MANUAL)
    assert to_normalised(to_physical(th)) == pytest.approx(th)
    assert to_physical(np.zeros(6)) == pytest.approx([t.low for t in THETA_TABLE])


def test_a_batch_of_laps_of_many_lengths_scores_each_lap_as_one_lap_alone():
    # cost_columns sums each column in one pass, blocks and all; every lap must get the J that
    # scoring it alone gives (laps here end at many different samples, incl. failed ones)
    from tuner.objective import cost_columns, cost_rows

    rng = np.random.default_rng(4)
    T, n = 700, 9
    e_y, e_psi, delta = (rng.normal(size=(T, n)) for _ in range(3))
    lengths = np.array([3, 4, 64, 65, 66, 129, 300, 700, 700])
    got = np.stack(cost_columns(e_y, e_psi, delta, lengths, 0.01))
    for j, m in enumerate(lengths):
        alone = cost_rows(e_y[:m, j][None], e_psi[:m, j][None], delta[:m, j][None], 0.01)
        np.testing.assert_allclose(got[:, j], np.concatenate(alone), rtol=1e-13)


def test_a_lap_alone_in_its_length_is_scored_bit_for_bit_as_one_row():
    # the committed LF sets were scored so: stage 1 reproduces them only with these exact bits
    from sim_ecu.lap import _score
    from tuner.objective import cost_rows

    rng = np.random.default_rng(5)
    rec = {k: rng.normal(size=(400, 3)) for k in ("e_y", "e_psi", "delta")}
    n_samples = np.array([397, 250, 250])
    r = _score(rec, n_samples, np.ones(3, bool), np.ones(3), np.zeros(3), np.zeros(3), 0.01, 0.5,
               (1.0, 1.0, 1.0), False)
    alone = cost_rows(*(rec[k][:397, 0].copy()[None] for k in ("e_y", "e_psi", "delta")), 0.01,
                      (1.0, 1.0, 1.0))
    assert (r.e_y_rms[0], r.e_psi_rms[0], r.ddelta_rms[0]) == tuple(float(a[0]) for a in alone[1:])
