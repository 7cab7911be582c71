"""The console's first two screens driven by Textual's Pilot: session setup and stage 1.

Real parts throughout: the real app (``ConsoleApp.run_test``), a real SQLite session file under
``tmp_path`` read back with :class:`tuner.session.Session`, the real simulator for stage 1, and a
cached stage-1 data set from ``bench/results/lf``. Stage 1 runs with 4 Sobol + 2 IPV + 2 EI
points so that it takes seconds, not minutes.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from test_console import SIZE, until
from textual.css.query import NoMatches
from textual.widgets import Button, Input, ProgressBar, Static

from hil_bridge.console import ConsoleApp
from hil_bridge.console.screens import MainScreen, SessionSetupScreen, Stage1Screen
from sim_ecu.lap import simulate_scenario
from tuner.lf_dataset import LFDataset
from tuner.objective import DEFAULT_WEIGHTS
from tuner.session import MANUAL_THETA, Session, SessionConfig

LF_DIR = Path(__file__).resolve().parents[1] / "bench" / "results" / "lf"
STUDY1 = LF_DIR / "study1_seed0.json"
STUDY2 = LF_DIR / "study2_seed0.json"


def text_of(widget: Static) -> str:
    """What a Static shows, as plain text."""
    content = widget.content
    return getattr(content, "plain", str(content))


def best_text(app: ConsoleApp) -> str:
    """The main screen's "best" panel ("" until the main screen is composed)."""
    try:
        return text_of(app.screen.query_one("#best", Static))
    except NoMatches:
        return ""


def setup_error(app: ConsoleApp) -> str:
    return text_of(app.screen.query_one("#setup-error", Static))


def s1_status(screen: Stage1Screen) -> str:
    return text_of(screen.query_one("#s1-status", Static))


async def type_into(pilot, screen, wid: str, text: str, *, keys: bool = True) -> None:
    """Clear the input ``#wid`` and type ``text`` into it, key by key as the operator would
    (``keys=False`` pastes it instead: long file paths, where each key costs a frame)."""
    field = screen.query_one(f"#{wid}", Input)
    field.focus()
    field.value = "" if keys else text
    await pilot.pause()
    if keys and text:
        await pilot.press(*text)
    assert field.value == text, (wid, field.value)


async def on_setup_screen(pilot, app: ConsoleApp) -> SessionSetupScreen:
    await until(pilot, lambda: isinstance(app.screen, SessionSetupScreen), what="setup screen")
    return app.screen


def stage1_session(tmp_path: Path, scenario: str, **config) -> Path:
    """A session file with no LF data set: the console opens it on the stage-1 screen."""
    path = tmp_path / "session.db"
    Session.create(path, SessionConfig(scenario=scenario, **config)).close()
    return path


async def on_stage1_screen(pilot, app: ConsoleApp) -> Stage1Screen:
    await until(pilot, lambda: isinstance(app.screen, Stage1Screen), what="stage-1 screen")
    return app.screen


def stored_lf(path: Path) -> list[dict]:
    with Session.open(path, readonly=True) as s:
        return s.lf_points()


# ---------------------------------------------------------------------------------- setup


async def test_setup_form_creates_the_session_file_and_moves_to_stage1(tmp_path: Path) -> None:
    path = tmp_path / "new.db"
    app = ConsoleApp(path)
    async with app.run_test(size=SIZE) as pilot:
        screen = await on_setup_screen(pilot, app)
        assert not path.exists()  # nothing is written before the operator creates the session
        assert screen.query_one("#scenario", Input).value == "nominal"  # stage 1: the model
        await type_into(pilot, screen, "scenario", "study2")
        await type_into(pilot, screen, "envelope", "k_p=0.1:0.25,t_d=0.15:0.25")
        await type_into(pilot, screen, "weights", "2, 4,0.05")
        await type_into(pilot, screen, "failure_cost", "0.8")
        await type_into(pilot, screen, "manual_theta", "0.5,0.4,0.8,0.7,0.3,0.25")
        await type_into(pilot, screen, "p_min", "")  # empty: the paper's fixed cost only
        await pilot.click("#create")
        s1 = await on_stage1_screen(pilot, app)
        assert path.is_file()
        assert "'study2'" in text_of(s1.query_one(".title"))
        assert app.session is not None and app.session.lf_summary() is None
        assert app.main is None  # stage 2 waits for the LF data set

    with Session.open(path, readonly=True) as s:
        cfg = s.config
        assert s.lf_points() == [] and s.trials() == []
    assert cfg.scenario == "study2"
    assert cfg.weights == (2.0, 4.0, 0.05)
    assert cfg.failure_cost == 0.8
    assert cfg.manual_theta == (0.5, 0.4, 0.8, 0.7, 0.3, 0.25)
    assert cfg.envelope is not None
    assert cfg.envelope["k_p"] == [0.1, 0.25] and cfg.envelope["t_d"] == [0.15, 0.25]
    assert cfg.failure_handling == "fixed"


async def test_setup_defaults_with_ctrl_s_create_the_default_session(tmp_path: Path) -> None:
    path = tmp_path / "defaults.db"
    app = ConsoleApp(path)
    async with app.run_test(size=SIZE) as pilot:
        await on_setup_screen(pilot, app)
        await pilot.press("ctrl+s")
        await on_stage1_screen(pilot, app)
    with Session.open(path, readonly=True) as s:
        cfg = s.config
    assert cfg.scenario == "nominal"  # not the car: stage 1 is the simulation model
    assert cfg.envelope is None  # empty field: the controller's own table
    assert cfg.weights == tuple(DEFAULT_WEIGHTS)
    assert cfg.failure_cost == 1.0
    assert cfg.manual_theta == MANUAL_THETA
    assert (cfg.failure_handling, cfg.p_min) == ("aware", 0.8)  # failure-aware by default


BAD_SETUP = [
    ("weights", "1,x,0.03", "cost weights: 3 comma-separated numbers"),
    ("weights", "1,3", "cost weights: 3 comma-separated finite numbers"),
    ("weights", "1,inf,0.03", "cost weights: 3 comma-separated finite numbers"),
    ("weights", "1,-3,0.03", "cost weights must be three non-negative numbers"),
    ("failure_cost", "abc", "failure cost must be a number"),
    ("failure_cost", "nan", "failure cost must be finite"),
    ("manual_theta", "0.5,0.5,0.5", "manual θ: 6 comma-separated finite numbers"),
    ("manual_theta", "0.5,0.5,0.5,0.5,0.5,1.5", "manual baseline: θ must be normalised"),
    ("envelope", "k_p=0:9", "wider than the controller's range"),
    ("envelope", "k_p:0.05", "must look like name=min:max"),
    ("envelope", "zz=0:1", "unknown parameter(s) zz"),
    ("scenario", "no-such-track", "unknown scenario 'no-such-track'"),
    ("scenario", "", "unknown scenario ''"),
    ("p_min", "often", "P(complete) must be a number"),
    ("p_min", "1", "p_min must lie strictly between 0 and 1"),
]


@pytest.mark.parametrize(("wid", "value", "message"), BAD_SETUP,
                         ids=[f"{w}={v or 'empty'}" for w, v, _ in BAD_SETUP])
async def test_invalid_setup_input_shows_an_error_and_creates_nothing(
        tmp_path: Path, wid: str, value: str, message: str) -> None:
    path = tmp_path / "new.db"
    app = ConsoleApp(path)
    custom = {"envelope": "k_p=0.1:0.25", "weights": "2,4,0.05", "failure_cost": "0.8"}
    custom.pop(wid, None)
    async with app.run_test(size=SIZE) as pilot:
        screen = await on_setup_screen(pilot, app)
        for other, text in custom.items():
            await type_into(pilot, screen, other, text)
        await type_into(pilot, screen, wid, value)
        await pilot.click("#create")
        await until(pilot, lambda: message in setup_error(app), what=f"error {message!r}")
        assert app.screen is screen and app.is_running  # the same form, not a fresh one
        error = screen.query_one("#setup-error", Static)
        assert error.region.height >= 1  # on the screen, not just in the DOM
        assert not path.exists() and app.session is None
        # what the operator typed is still there to correct (nothing silently reset)
        for other, text in {**custom, wid: value}.items():
            assert screen.query_one(f"#{other}", Input).value == text

        # corrected, the same form creates the session
        good = {"weights": "2,4,0.05", "failure_cost": "0.8", "manual_theta": "0.5," * 5 + "0.5",
                "envelope": "k_p=0.1:0.25", "scenario": "nominal", "p_min": "0.9"}
        await type_into(pilot, screen, wid, good[wid])
        await pilot.click("#create")
        await on_stage1_screen(pilot, app)
    with Session.open(path, readonly=True) as s:
        cfg = s.config
    assert cfg.weights == (2.0, 4.0, 0.05) and cfg.failure_cost == 0.8
    assert cfg.envelope is not None and cfg.envelope["k_p"] == [0.1, 0.25]


async def test_setup_refuses_a_path_in_a_missing_directory(tmp_path: Path) -> None:
    path = tmp_path / "no-such-dir" / "s.db"
    app = ConsoleApp(path)
    async with app.run_test(size=SIZE) as pilot:
        await on_setup_screen(pilot, app)
        await pilot.click("#create")
        await until(pilot, lambda: "does not exist" in setup_error(app), what="error")
        assert isinstance(app.screen, SessionSetupScreen) and app.session is None
    assert not path.parent.exists()


# ---------------------------------------------------------------------------------- stage 1: load


async def test_loading_an_lf_file_stores_exactly_its_points_and_opens_stage2(
        tmp_path: Path) -> None:
    lf = LFDataset.load(STUDY1)
    path = stage1_session(tmp_path, "study1")
    app = ConsoleApp(path)
    async with app.run_test(size=SIZE) as pilot:
        screen = await on_stage1_screen(pilot, app)
        await type_into(pilot, screen, "lf_path", str(STUDY1), keys=False)
        await pilot.click("#load")
        await until(pilot, lambda: isinstance(app.screen, MainScreen), what="main screen")
        assert app.main is app.screen
        await until(pilot, lambda: f"({len(lf)} LF runs" in best_text(app), what="LF summary")

    points = stored_lf(path)
    assert len(points) == len(lf) == 88
    assert [p["idx"] for p in points] == list(range(len(lf)))
    np.testing.assert_array_equal(np.array([p["theta"] for p in points]), lf.theta)
    np.testing.assert_array_equal(np.array([p["cost"] for p in points]), lf.cost)
    assert [p["completed"] for p in points] == lf.completed.tolist()
    assert [p["acquisition"] for p in points] == lf.acquisition
    with Session.open(path, readonly=True) as s:
        summary = s.lf_summary()
        X_lf, Y_lf, X_hf, _ = s.training_data()
    assert summary["scenario"] == "study1" and summary["seed"] == 0
    assert summary["n_failed"] == int((~lf.completed).sum())
    assert summary["best_cost"] == lf.best()[1]
    np.testing.assert_array_equal(X_lf, lf.theta)
    np.testing.assert_array_equal(Y_lf, lf.cost)
    assert X_hf.shape == (0, 6)


@pytest.mark.parametrize("case", ["empty", "missing", "not-json", "not-an-lf-set",
                                  "other-scenario"])
async def test_a_bad_lf_file_shows_an_error_and_leaves_the_session_alone(
        tmp_path: Path, case: str) -> None:
    (tmp_path / "notes.txt").write_text("not json at all")
    (tmp_path / "other.json").write_text('{"theta": [[0.5, 0.5, 0.5, 0.5, 0.5, 0.5]]}')
    typed, message = {
        "empty": ("", "type the path of an LF file"),
        "missing": (str(tmp_path / "nope.json"), "does not exist"),
        "not-json": (str(tmp_path / "notes.txt"), "is not readable JSON"),
        "not-an-lf-set": (str(tmp_path / "other.json"), "not an LF data set"),
        "other-scenario": (str(STUDY2), "for scenario 'study2', the session for 'study1'"),
    }[case]
    path = stage1_session(tmp_path, "study1")
    app = ConsoleApp(path)
    async with app.run_test(size=SIZE) as pilot:
        screen = await on_stage1_screen(pilot, app)
        await type_into(pilot, screen, "lf_path", typed, keys=False)
        await pilot.press("ctrl+l")
        await until(pilot, lambda: message in s1_status(screen), what=f"error {message!r}")
        assert app.screen is screen and app.main is None
        assert all(not b.disabled for b in screen.query(Button))  # the operator can retry
        assert app.session.lf_summary() is None
    assert stored_lf(path) == []


async def test_an_lf_file_scored_with_other_weights_is_refused(tmp_path: Path) -> None:
    path = stage1_session(tmp_path, "study1", weights=(1.0, 2.0, 0.05))  # the file: 1, 3, 0.03
    app = ConsoleApp(path)
    async with app.run_test(size=SIZE) as pilot:
        screen = await on_stage1_screen(pilot, app)
        await type_into(pilot, screen, "lf_path", str(STUDY1), keys=False)
        await pilot.click("#load")
        await until(pilot, lambda: "J must mean the same" in s1_status(screen), what="error")
        assert app.screen is screen and app.session.lf_summary() is None
    assert stored_lf(path) == []


async def test_stage1_counts_must_be_whole_non_negative_numbers(tmp_path: Path) -> None:
    path = stage1_session(tmp_path, "nominal")
    app = ConsoleApp(path)
    async with app.run_test(size=SIZE) as pilot:
        screen = await on_stage1_screen(pilot, app)
        for wid, text, message in [("n_ipv", "two", "n_ipv: a whole number, got 'two'"),
                                   ("n_ipv", "2", None),
                                   ("n_ei", "-1", "n_ei must be >= 0"),
                                   ("n_ei", "2", None),
                                   ("seed", "1.5", "seed: a whole number, got '1.5'")]:
            await type_into(pilot, screen, wid, text)
            if message is None:
                continue
            await pilot.click("#run")
            await until(pilot, lambda m=message: m in s1_status(screen), what=message)
            assert not any(w.group == "stage1" for w in app.workers)  # nothing started
            assert all(not b.disabled for b in screen.query(Button))
        assert app.screen is screen
    assert stored_lf(path) == []


# ---------------------------------------------------------------------------------- stage 1: run


async def test_running_stage1_shows_progress_and_stores_the_simulated_points(
        tmp_path: Path) -> None:
    n_init, n_ipv, n_ei = 4, 2, 2
    n = n_init + n_ipv + n_ei
    weights = (1.0, 2.0, 0.05)  # not the defaults: stage 1 must score J as the session does
    path = stage1_session(tmp_path, "nominal", weights=weights)
    app = ConsoleApp(path, stage1_init=n_init)
    seen: list[tuple[float | None, float | None, bool]] = []  # (progress, total, buttons off)
    async with app.run_test(size=SIZE) as pilot:
        screen = await on_stage1_screen(pilot, app)
        await type_into(pilot, screen, "n_ipv", str(n_ipv))
        await type_into(pilot, screen, "n_ei", str(n_ei))
        await type_into(pilot, screen, "seed", "3")
        bar = screen.query_one("#s1-progress", ProgressBar)
        status = screen.query_one("#s1-status", Static)  # kept: the screen goes at the end
        await pilot.click("#run")
        assert all(b.disabled for b in screen.query(Button))  # no second run, no load meanwhile
        deadline = time.monotonic() + 60
        while not isinstance(app.screen, MainScreen):
            assert app.is_running and app.screen is screen, text_of(status)
            assert "failed" not in text_of(status)
            seen.append((bar.progress, bar.total, all(b.disabled for b in screen.query(Button))))
            assert time.monotonic() < deadline, f"stage 1 took over a minute: {text_of(status)}"
            await pilot.pause(0.02)
        last_status = text_of(status)
        await until(pilot, lambda: f"({n} LF runs" in best_text(app), what="LF summary")

    shown = [(p, t) for p, t, _ in seen if p]
    assert shown, "the progress bar never moved"
    assert all(t == n for _, t in shown) and all(off for p, _, off in seen if p)
    assert [p for p, _ in shown] == sorted(p for p, _ in shown)  # it only goes forward
    assert last_status.startswith(f"run {n}/{n}: J = ")

    points = stored_lf(path)
    assert len(points) == n
    assert [p["acquisition"] for p in points] == ["init"] * n_init + ["ipv"] * n_ipv + ["ei"] * n_ei
    costs = [p["cost"] for p in points]
    assert costs == screen._costs  # the live plot showed exactly the stored costs, in order
    assert f"best {min(costs):.4f}" in last_status
    with Session.open(path, readonly=True) as s:
        summary = s.lf_summary()
    assert summary["scenario"] == "nominal" and summary["seed"] == 3 and summary["n"] == n
    assert tuple(summary["weights"]) == weights

    # every stored cost is the simulator's J for its θ; re-simulate a few, completed ones first
    order = sorted(range(n), key=lambda i: (not points[i]["completed"], -i))
    assert points[order[0]]["completed"], "no completed run to check (all cost the failure J)"
    for i in order[:3]:
        theta = np.asarray(points[i]["theta"])[None, :]
        res = simulate_scenario(theta, "nominal", weights=weights)
        assert bool(res.completed[0]) == points[i]["completed"]
        assert math.isclose(float(res.cost[0]), costs[i], rel_tol=1e-9), (i, res.cost[0], costs[i])
        for term in ("e_y_rms", "e_psi_rms", "ddelta_rms"):
            if term in points[i]["terms"]:
                assert math.isclose(float(getattr(res, term)[0]), points[i]["terms"][term],
                                    rel_tol=1e-9)
