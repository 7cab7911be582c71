"""The committed optima and LF sets are those of today's simulator and θ table, not stale."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sim_ecu.lap import simulate_scenario
from sim_ecu.scenarios import SCENARIO_NAMES
from tuner.lf_dataset import LFDataset

RESULTS = Path(__file__).resolve().parents[1] / "bench" / "results"
OPTIMA = json.loads((RESULTS / "optima.json").read_text())


@pytest.mark.parametrize("name", SCENARIO_NAMES)
def test_each_optimum_re_simulates_to_its_j_star(name):
    r = OPTIMA[name]
    again = simulate_scenario([r["theta"]], name)
    assert again.completed[0]
    assert again.cost[0] == pytest.approx(r["cost"], rel=1e-9)


def test_no_gain_optimum_sits_at_the_top_of_its_range():
    """θ*1 … θ*4 (k_p, k_i, k_d, k_ψ) ≤ 0.95 in every scenario: the box does not cap the gains."""
    tops = {name: max(OPTIMA[name]["theta"][:4]) for name in SCENARIO_NAMES}
    assert all(v <= 0.95 for v in tops.values()), tops


@pytest.mark.parametrize("path", sorted((RESULTS / "lf").glob("*.json")), ids=lambda p: p.stem)
def test_lf_sets_re_simulate_to_their_costs(path):
    lf = LFDataset.load(path)
    pick = np.random.default_rng(0).choice(len(lf), 3, replace=False)
    again = simulate_scenario(lf.theta[pick], lf.scenario, weights=lf.weights)
    np.testing.assert_allclose(lf.cost[pick], again.cost, rtol=1e-9)


CHECK = json.loads((RESULTS / "optima_check.json").read_text())


@pytest.mark.parametrize("name", sorted(CHECK))
def test_the_independent_search_does_not_beat_j_star(name):
    """bench/optima_check.py's θ re-simulates to its J, and that J is not 0.1 % below J*
    (issue 11); its J* is today's optima.json's."""
    r = CHECK[name]
    assert r["j_star"] == OPTIMA[name]["cost"]
    again = simulate_scenario([r["theta"]], name)
    assert again.cost[0] == pytest.approx(r["cost"], rel=1e-9)
    assert again.cost[0] >= 0.999 * OPTIMA[name]["cost"]


@pytest.mark.parametrize("path", sorted(RESULTS.glob("emukit_compare*.json")), ids=lambda p: p.name)
def test_each_emukit_comparison_divides_by_the_cached_emukit_run(path, emukit_compare):
    # a ratio is only as good as the Emukit RMSE under it: every committed comparison (at the
    # default sizes or at --sizes) must use the cache entry of its own design and sizes
    ec = emukit_compare
    cache = json.loads((RESULTS / "emukit_rmse.json").read_text())
    result = json.loads(path.read_text())
    for name, case in result["cases"].items():
        for row in case["designs"]:
            key = ec.cache_key(name, (case["n_lf"], case["n_hf"]), row["design"])
            assert row["emukit"] == cache[key], (path.name, key)
            for model, ratio in row["ratio"].items():
                against = row.get("against", model)  # Emukit's model under the ratio
                assert ratio == pytest.approx(row["tuner"][model] / cache[key][against])


@pytest.mark.parametrize("text", ["foo=20x8", "currin=20", "park=0x3"])
def test_emukit_compare_rejects_bad_sizes_with_a_message(text, emukit_compare):
    with pytest.raises(SystemExit, match="--sizes"):
        emukit_compare._sizes(text)


def test_the_basin_figures_are_of_the_committed_lf_sets_and_optima(optimum_basins):
    """optimum_basins.json (README, "Why the regret stays near 0.03") is not stale: its J* are
    optima.json's and its LF-set distances those of the committed LF sets."""
    basins = json.loads((RESULTS / "optimum_basins.json").read_text())
    for name, row in basins["basins"].items():
        assert row["j_star"] == OPTIMA[name]["cost"], name
    paths = sorted((RESULTS / "lf").glob("*.json"))
    assert sorted(basins["lf_sets"]) == [p.name for p in paths]
    for path in paths:
        assert basins["lf_sets"][path.name] == pytest.approx(
            optimum_basins.lf_set_reach(path, OPTIMA)), path.name


#: every committed regret result (the benchmark writes its summary beside each one)
REGRET_RESULTS = sorted(p.name.removesuffix("_summary.json") for p in RESULTS.glob("regret*_summary.json"))


@pytest.mark.parametrize("name", REGRET_RESULTS)
def test_each_regret_summary_is_that_of_its_traces(name):
    # --update merges re-run methods into a committed result: its medians, failure totals and
    # J* must still be those of the traces beside them, with every method at one protocol.
    from hil_bridge.commands.bench.regret import derived_summary, read_result

    result, meta, failures = read_result(RESULTS / f"{name}.json")
    assert meta["j_star_nominal"] == OPTIMA["nominal"]["cost"]
    derived = derived_summary(result, failures)
    assert meta["summary"] == derived["summary"]
    assert meta["failed_proposals_total"] == derived["failed_proposals_total"]
    for study, runs in result.items():
        assert set(runs) == set(failures[study])
        for m, traces in runs.items():
            assert len(traces) == len(failures[study][m]) == meta["trials"]
            assert all(len(t) == meta["n_hf"] for t in traces)
            assert all(np.all(np.diff(t) <= 0) for t in traces)  # best so far
            assert all(0 <= f <= meta["n_hf"] - meta["n_init"] for f in failures[study][m])


def test_the_few_hf_fits_cover_the_models_prior_and_summarise_their_fits(few_hf_fits):
    """few_hf_fits.json (ar1.py's docstring, README) holds the HF stage's δ-variance prior the
    code has — change the prior and the figures are stale until the script is re-run — and
    each summary is that of its fits, split by laps and by whether every lap failed."""
    from tuner.models.ar1 import HF_DELTA_VARIANCE_PRIOR

    result = json.loads((RESULTS / "few_hf_fits.json").read_text())["priors"]
    assert few_hf_fits.prior_key(HF_DELTA_VARIANCE_PRIOR) in result
    for entry in result.values():
        assert len(entry["fits"]) == len(few_hf_fits.STUDIES) * len(few_hf_fits.N_HF) * few_hf_fits.DRAWS
        assert entry["summary"] == few_hf_fits.summary(entry["fits"])
        assert sum(g["fits"] for g in entry["summary"].values()) == len(entry["fits"])
