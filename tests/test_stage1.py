"""Stage 1: the design it follows, determinism, what it keeps, and the LF data set file."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tuner.lf_dataset import LFDataset, LFDatasetError
from tuner.objective import DEFAULT_WEIGHTS
from tuner.stage1 import run_stage1

torch.set_num_threads(1)
CENTRE = np.array([0.3, 0.7])


def bowl_objective(theta: np.ndarray) -> dict[str, np.ndarray]:
    """Cheap 2-D stand-in for the simulator: failures (cost 0.5) far from the optimum."""
    cost = 0.1 + ((theta - CENTRE) ** 2).sum(-1)
    completed = cost < 0.45
    return {
        "cost": np.where(completed, cost, 0.5),
        "completed": completed,
        "e_y_rms": np.where(completed, cost / 2, np.nan),
        "label": np.array(["lap"] * len(theta)),
    }


SMALL = {"d": 2, "n_init": 4, "n_ipv": 3, "n_ei": 4}


@pytest.fixture(scope="module")
def dataset() -> LFDataset:
    return run_stage1(bowl_objective, seed=3, scenario="nominal", **SMALL)


def test_stage1_follows_the_design(dataset: LFDataset) -> None:
    assert dataset.acquisition == ["init"] * 4 + ["ipv"] * 3 + ["ei"] * 4
    assert dataset.theta.shape == (11, 2)
    assert np.all((dataset.theta >= 0) & (dataset.theta <= 1))
    # rows are what the objective returned for that θ, in order
    again = bowl_objective(dataset.theta)
    np.testing.assert_allclose(dataset.cost, again["cost"])
    np.testing.assert_array_equal(dataset.completed, again["completed"])
    np.testing.assert_allclose(dataset.terms["e_y_rms"], again["e_y_rms"])
    assert "label" not in dataset.terms  # non-numeric extras are not data
    assert dataset.scenario == "nominal" and dataset.seed == 3
    assert set(dataset.versions) == {"botorch", "gpytorch", "torch", "hil-tuner"}


def test_stage1_ei_phase_finds_the_low_cost_region(dataset: LFDataset) -> None:
    theta, cost = dataset.best()
    assert cost < 0.1 + 0.01
    assert np.linalg.norm(theta - CENTRE) < 0.1


def test_stage1_is_deterministic_for_a_seed(dataset: LFDataset) -> None:
    same = run_stage1(bowl_objective, seed=3, scenario="nominal", **SMALL)
    other = run_stage1(bowl_objective, seed=4, scenario="nominal", **SMALL)
    np.testing.assert_array_equal(same.theta, dataset.theta)
    assert not np.allclose(other.theta, dataset.theta)


def test_stage1_reports_progress_per_run() -> None:
    calls = []
    run_stage1(bowl_objective, d=2, n_init=2, n_ipv=1, n_ei=1, progress=lambda *a: calls.append(a))
    assert [(i, n) for i, n, _ in calls] == [(1, 4), (2, 4), (3, 4), (4, 4)]
    assert [r["acquisition"] for *_, r in calls] == ["init", "init", "ipv", "ei"]
    assert all(len(r["theta"]) == 2 and "cost" in r for *_, r in calls)


@pytest.mark.parametrize(
    ("objective", "message"),
    [
        (lambda th: {"cost": np.zeros(len(th))}, "lacks completed"),
        (lambda th: {"cost": np.zeros(1), "completed": np.ones(len(th), bool)}, "shape"),
        (
            lambda th: {"cost": np.full(len(th), np.nan), "completed": np.ones(len(th))},
            "non-finite",
        ),
        (lambda th: [0.1] * len(th), "dict"),
        (
            lambda th: (
                {"cost": np.zeros(len(th)), "completed": np.ones(len(th))}
                if len(th) > 1
                else {"cost": np.zeros(1), "completed": np.ones(1), "e_y_rms": np.zeros(1)}
            ),
            "earlier runs",
        ),
    ],
)
def test_stage1_rejects_a_bad_objective_result(objective, message) -> None:
    with pytest.raises(LFDatasetError, match=message):
        run_stage1(objective, d=2, n_init=2, n_ipv=1, n_ei=0)


def test_dataset_round_trips_through_json(dataset: LFDataset, tmp_path) -> None:
    path = tmp_path / "lf.json"
    dataset.save(path)
    loaded = LFDataset.load(path)
    np.testing.assert_array_equal(loaded.theta, dataset.theta)
    np.testing.assert_array_equal(loaded.cost, dataset.cost)
    np.testing.assert_array_equal(loaded.completed, dataset.completed)
    np.testing.assert_array_equal(loaded.terms["e_y_rms"], dataset.terms["e_y_rms"])  # NaN kept
    assert loaded.acquisition == dataset.acquisition
    assert (loaded.scenario, loaded.seed, loaded.versions) == ("nominal", 3, dataset.versions)
    assert loaded.weights == dataset.weights == DEFAULT_WEIGHTS


def test_weights_are_recorded_and_a_file_without_them_is_refused(tmp_path) -> None:
    lf = run_stage1(bowl_objective, d=2, n_init=2, n_ipv=0, n_ei=1, weights=(1.0, 2.0, 0.5),
                    scenario="nominal")
    path = tmp_path / "lf.json"
    lf.save(path)
    assert LFDataset.load(path).weights == (1.0, 2.0, 0.5)
    assert "NaN" not in path.read_text()  # strict JSON: failed-lap terms are null
    for field in ("weights", "scenario"):  # a set that cannot be checked against a session
        raw = lf.to_json()
        del raw[field]
        path.write_text(json.dumps(raw))
        with pytest.raises(LFDatasetError, match=f"missing field '{field}'"):
            LFDataset.load(path)


def _corrupt(raw: dict, change) -> dict:
    raw = json.loads(json.dumps(raw))
    change(raw)
    return raw


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r.update(format="something-else"), "not an LF data set"),
        (lambda r: r.pop("cost"), "missing field 'cost'"),
        (lambda r: r["theta"][0].__setitem__(0, 1.5), r"\[0, 1\]"),
        (lambda r: r["acquisition"].pop(), "one entry per run"),
        (lambda r: r["acquisition"].__setitem__(0, "random"), "acquisition entries"),
        (lambda r: r.update(theta="abc"), "wrong type"),
        (lambda r: r.update(weights=[1, 3]), "three non-negative numbers"),
        (lambda r: r.update(weights=[1, "x", 3]), "weights must be numbers"),
        (lambda r: r.update(weights=[0, 0, 0]), "at least one weight must be > 0"),
        (lambda r: r["cost"].__setitem__(0, "0.3"), "'0.3' is not a number"),
        (lambda r: r["cost"].__setitem__(0, -0.1), r"finite J in \[0, 1000\]"),
        (lambda r: r["cost"].__setitem__(0, 1e300), r"finite J in \[0, 1000\]"),
        (lambda r: r["cost"].__setitem__(0, True), "True is not a number"),
        (lambda r: r["completed"].__setitem__(0, 1), "completed must be a list of true/false"),
        (lambda r: r.update(scenario=None), "scenario must be the simulated plant's name"),
        (lambda r: r.update(seed="abc"), "seed must be a non-negative integer"),
        (lambda r: r.update(seed=-3), "seed must be a non-negative integer"),
        (lambda r: r["terms"].update(e_y_rms="x"), "term e_y_rms has the wrong type"),
    ],
)
def test_loading_a_malformed_dataset_names_the_problem(dataset, tmp_path, change, message) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_corrupt(dataset.to_json(), change)))
    with pytest.raises(LFDatasetError, match=message):
        LFDataset.load(path)


def test_loading_a_non_json_or_missing_file_is_a_clear_error(tmp_path) -> None:
    path = tmp_path / "lf.json"
    path.write_text('{"theta": [[0.1, ')
    with pytest.raises(LFDatasetError, match="not readable JSON"):
        LFDataset.load(path)
    with pytest.raises(LFDatasetError, match="does not exist"):
        LFDataset.load(tmp_path / "nope.json")
