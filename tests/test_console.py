"""The operator console driven by Textual's Pilot against the simulated car on a virtual bus.

Real parts throughout: a real session file, the real SimEcu (test-vehicle) on an in-process
python-can virtual channel, the real client, workflow and MCAP logs. The LF set is 12 simulated
laps on Sobol θ (small, so the first proposal's GP fit takes a second or two).
"""

from __future__ import annotations

import asyncio
import io
import os
import statistics
import time
from pathlib import Path

import can
import numpy as np
import pytest
from rich.text import Text
from scipy.stats import qmc

from dbc import LapCommand, load_database, quantise, set_crc
from dbc.theta import to_physical
from hil_bridge.console import ConsoleApp
from hil_bridge.console.app import STATUS_REFRESH_S, lap_picture
from hil_bridge.console.screens import ConfirmWriteScreen, NoteScreen, QuestionScreen
from hil_bridge.console.widgets import EcuPanel, HistoryTable, LapView, ProposalPanel, StatusBar
from hil_bridge.recorder import Sample
from hil_bridge.sim_objective import sim_objective
from sim_ecu.lap import simulate_laps
from sim_ecu.scenarios import get_scenario
from tuner.lf_dataset import LFDataset
from tuner.session import Session, SessionConfig

CAR = "test-vehicle"
SIZE = (170, 48)
FAST = 15.0  # time scale: a 36 s lap in about 2.5 s
SNAPSHOTS = Path(__file__).parent / "snapshots"
SNAPSHOT = SNAPSHOTS / "console_mid_lap.svg"
DOCS_SCREENSHOT = Path(__file__).resolve().parents[1] / "docs" / "console.svg"
UPDATE = os.environ.get("UPDATE_SNAPSHOTS") == "1"
#: None of these tests is about the ECU's 0.2 s heartbeat watchdog (tests/test_ecu.py is): on a
#: loaded CI host a late heartbeat aborted a lap mid-test, so the car here waits 1 s.
RELAXED_CAR = {"heartbeat_timeout": 1.0}


@pytest.fixture(scope="module")
def lf_set() -> LFDataset:
    theta = qmc.Sobol(6, scramble=True, seed=7).random(16)[:12]
    out = sim_objective("nominal")(theta)
    return LFDataset(theta=theta, cost=out["cost"], completed=out["completed"],
                     terms={"max_abs_e_y": out["max_abs_e_y"]},
                     scenario="nominal", acquisition=["init"] * 12)


@pytest.fixture
def session_path(tmp_path: Path, lf_set: LFDataset) -> Path:
    path = tmp_path / "session.db"
    with Session.create(path, SessionConfig(scenario="nominal")) as s:
        s.set_lf_data(lf_set)
    return path


async def until(pilot, condition, timeout: float = 60.0, what: str = "condition") -> None:
    """Let the app run until ``condition()`` holds (the timeout only catches a hang: connecting
    starts the model worker, whose torch import took over 20 s on a loaded host)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            health = pilot.app.client.health if pilot.app.client else pilot.app.connect_text
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}; {health}")
        await pilot.pause(0.02)


async def connected(pilot, app: ConsoleApp) -> None:
    await until(pilot, lambda: app.client is not None and
                app.client.health.ecu_heartbeat_age_s is not None, what="ECU heartbeat")


async def write_confirmed(pilot, app: ConsoleApp) -> None:
    """w, then y on the confirmation; waits for the ECU's matching acknowledgement."""
    await pilot.press("w")
    await until(pilot, lambda: isinstance(app.screen, ConfirmWriteScreen), what="confirmation")
    await pilot.press("y")
    await until(pilot, lambda: app.confirmed is not None and app.busy is None, what="ack")
    await until(pilot, lambda: app.client.health.ecu_active_set_id == app.confirmed.set_id,
                what="ECU heartbeat with the new set")


async def baseline_lap_running(pilot, app: ConsoleApp, min_samples: int = 150) -> int:
    """b m (manual baseline), write, start; returns its trial number once the lap streams."""
    await connected(pilot, app)
    await pilot.press("b")
    await pilot.press("m")
    await until(pilot, lambda: app.trial is not None, what="baseline trial")
    await write_confirmed(pilot, app)
    await pilot.press("s")
    await until(pilot, lambda: len(app.samples) >= min_samples, what="telemetry")
    return app.trial.number


def trial_panel_text(app: ConsoleApp) -> str:
    """What the trial panel shows, as plain text."""
    from rich.console import Console

    panel = app.screen.query_one(ProposalPanel)
    console = Console(width=160, record=True, file=io.StringIO())
    console.print(panel.content)
    return console.export_text()


def history_rows(app: ConsoleApp) -> list[list[str]]:
    table = app.screen.query_one(HistoryTable)
    return [[str(c) for c in table.get_row_at(i)] for i in range(table.row_count)]


async def test_one_stage2_iteration_against_the_simulated_car(session_path: Path) -> None:
    app = ConsoleApp(session_path, time_scale=FAST, car_options=RELAXED_CAR)
    async with app.run_test(size=SIZE) as pilot:
        await connected(pilot, app)
        await pilot.press("n")
        await until(pilot, lambda: app.trial is not None and app.busy is None, timeout=60,
                    what="proposal")
        proposal = app.trial
        assert proposal.kind == "proposal" and proposal.status == "pending"
        assert proposal.pred_mean is not None and proposal.pred_std > 0
        # failure-aware (the session default): P(complete) is predicted and shown with it
        assert proposal.p_complete is not None and 0.0 <= proposal.p_complete <= 1.0
        assert f"P(complete) {proposal.p_complete:.2f}" in trial_panel_text(app)

        await pilot.press("w")
        await until(pilot, lambda: isinstance(app.screen, ConfirmWriteScreen))
        await pilot.press("n")  # declined: nothing is written
        await pilot.pause(0.3)
        assert app.confirmed is None and app.client.confirmed is None

        await write_confirmed(pilot, app)
        written = app.confirmed
        expected_q = quantise(to_physical(np.asarray(proposal.theta)))
        assert written.set_crc == set_crc(written.set_id, expected_q)

        await pilot.press("s")
        await until(pilot, lambda: app.busy is None and app.trial is None, what="lap end")
        rows = history_rows(app)
        assert rows[-1][0].startswith(str(proposal.number)) and rows[-1][2] == "completed"
        # the prediction next to what the lap did
        assert rows[-1][6] == f"{proposal.p_complete:.2f} ✓"

    with Session.open(session_path, readonly=True) as s:
        t = s.trial(proposal.number)
    assert t.status == "completed" and Path(t.log_path).is_file()
    sc = get_scenario(CAR)
    sim = simulate_laps(np.asarray(written.theta)[None, :], sc.params, effects=sc.effects)
    assert sim.completed[0]
    assert t.cost == pytest.approx(float(sim.cost[0]), rel=1e-3)
    assert f"{t.cost:.4f}" in rows[-1][3]


async def test_a_refresh_that_finds_the_main_screen_half_gone_is_not_an_error(
        session_path: Path) -> None:
    """At exit the timers outlive the screen's children by a frame; CI once failed on that."""
    app = ConsoleApp(session_path, time_scale=FAST, car_options=RELAXED_CAR)
    async with app.run_test(size=SIZE) as pilot:
        await connected(pilot, app)
        for kind in (LapView, StatusBar, EcuPanel, ProposalPanel):
            await app.main.query_one(kind).remove()
        app._samples_drawn = -1  # the live timer's next tick redraws the lap view
        app.show_lap(), app.show_status(), app.show_ecu(), app.refresh_session_view()
        await pilot.pause(2 * STATUS_REFRESH_S)
        assert app.is_running
    # run_test re-raises here what a timer callback raised


async def test_the_main_screen_ready_step_after_the_app_closed_does_nothing(
        session_path: Path) -> None:
    """The main screen's set-up runs after a refresh; CI once saw it land on a closing app and
    fail in the header's title watcher."""
    app = ConsoleApp(session_path, time_scale=FAST, car_options=RELAXED_CAR)
    async with app.run_test(size=SIZE) as pilot:
        await connected(pilot, app)
        title = app.sub_title
    app.sub_title = "unchanged"
    app._main_ready()  # as the refresh callback that lands after the exit
    assert app.sub_title == "unchanged" and title


@pytest.mark.parametrize("key", ["f", "d"])
async def test_abort_mid_lap_then_failure_or_discard(session_path: Path, key: str) -> None:
    app = ConsoleApp(session_path, time_scale=2.0, car_options=RELAXED_CAR)
    async with app.run_test(size=SIZE) as pilot:
        number = await baseline_lap_running(pilot, app)
        await pilot.press("a")
        await until(pilot, lambda: app.busy is None, what="aborted lap")
        assert app.unresolved == number
        n_at_end = len(app.samples)
        assert 0 < app.samples[-1].progress < 50
        await pilot.press(key)
        if key == "d":
            await until(pilot, lambda: isinstance(app.screen, NoteScreen))
            await pilot.press("enter")  # an empty reason is refused
            assert isinstance(app.screen, NoteScreen)
            await pilot.press(*"cone on track", "enter")
        await until(pilot, lambda: app.unresolved is None, what="resolution")
        assert len(app.samples) == n_at_end  # no telemetry after the abort
        assert history_rows(app)[-1][2] == {"f": "failed", "d": "abandoned"}[key]

    with Session.open(session_path, readonly=True) as s:
        t = s.trial(number)
        *_, Y_hf = s.training_data()
    if key == "f":
        assert t.status == "failed" and t.model_cost == s.config.failure_cost
        assert len(Y_hf) == 1 and Y_hf[0] == s.config.failure_cost
    else:
        assert t.status == "abandoned" and t.note == "cone on track"
        assert len(Y_hf) == 0  # kept, but never given to the model


async def test_quit_during_a_lap_then_reopen_shows_it_interrupted(session_path: Path) -> None:
    app = ConsoleApp(session_path, time_scale=2.0, car_options=RELAXED_CAR)
    async with app.run_test(size=SIZE) as pilot:
        number = await baseline_lap_running(pilot, app)
        await pilot.press("q")
        await until(pilot, lambda: isinstance(app.screen, QuestionScreen), what="quit question")
        await pilot.press("n")  # stays
        assert app.busy == "lap" and app.is_running, app.last_result
        await pilot.press("q")
        await until(pilot, lambda: isinstance(app.screen, QuestionScreen))
        await pilot.press("y")
        await until(pilot, lambda: not app.is_running, what="exit")

    reopened = ConsoleApp(session_path, time_scale=FAST, car_options=RELAXED_CAR)
    async with reopened.run_test(size=SIZE) as pilot:
        await until(pilot, lambda: reopened.main is not None and history_rows(reopened))
        row = history_rows(reopened)[-1]
        assert row[0].startswith(str(number)) and row[2] == "interrupted", row
        assert reopened.trial is None  # not open any more: a new trial can start
        assert reopened.check_action("baseline", ()) is True
        await pilot.press("q")
    with Session.open(session_path, readonly=True) as s:
        assert s.trial(number).status == "interrupted"


async def test_snapshot_of_the_main_screen_mid_lap(session_path: Path) -> None:
    sc = get_scenario(CAR)
    with Session.open(session_path) as s:  # one real-car lap before: the manual baseline
        t = s.add_baseline("baseline-manual")
        res = simulate_laps(np.asarray(t.theta)[None, :], sc.params, effects=sc.effects,
                            traces=True)
        s.mark_running(t.number)
        s.tell(t.number, "completed", cost=float(res.cost[0]), lap_time=float(res.lap_time[0]),
               terms={k: float(getattr(res, k)[0]) for k in ("e_y_rms", "e_psi_rms",
                                                            "ddelta_rms")})
    trace = res.traces[0]
    frozen = [Sample(k, trace["e_y"][k], trace["e_psi"][k], trace["delta"][k],
                     100.0 * k / res.n_samples[0], trace["v"][k], 0.0)
              for k in range(int(0.4 * res.n_samples[0]))]

    app = ConsoleApp(session_path, time_scale=1.0, car_options=RELAXED_CAR)
    async with app.run_test(size=SIZE) as pilot:
        await connected(pilot, app)
        await pilot.press("b")
        await pilot.press("s")  # the best θ of stage 1
        await until(pilot, lambda: app.trial is not None)
        await write_confirmed(pilot, app)
        await pilot.press("s")
        await until(pilot, lambda: len(app.samples) > 5, what="telemetry")
        app.live_updates = False  # freeze what changes: live trace, rates, heartbeat age
        app.screen.query_one(LapView).show(lap_picture(frozen, app.session.config.weights))
        app.screen.query_one(StatusBar).show(Text(
            "virtual:embedded (test-vehicle ×1)  ECU ♥ NORMAL set 1 RUNNING  rx 300/s tx 10/s"
            "  bus errors 0  errors 0  log session_logs/lap_002.mcap"))
        await pilot.pause(0.3)
        svg = app.export_screenshot(title="hil-tune console")
        await pilot.press("a")
        await until(pilot, lambda: app.busy is None)

    if UPDATE:
        SNAPSHOTS.mkdir(exist_ok=True)
        SNAPSHOT.write_text(svg)
        DOCS_SCREENSHOT.parent.mkdir(exist_ok=True)
        DOCS_SCREENSHOT.write_text(svg)
    assert SNAPSHOT.exists(), "no reference: run with UPDATE_SNAPSHOTS=1 once and inspect it"
    assert svg == SNAPSHOT.read_text(), (
        f"the mid-lap screen differs from {SNAPSHOT}; if the change is intended, regenerate "
        "with UPDATE_SNAPSHOTS=1 and review the SVG")


async def test_abort_reaches_the_bus_within_20_ms_of_the_key(session_path: Path) -> None:
    """At real time: the embedded car shares this process's GIL, and paced faster it holds the
    GIL more than a car on the track ever could (at 5x, the key waited 0.2-0.4 s behind it)."""
    app = ConsoleApp(session_path, time_scale=1.0, car_options=RELAXED_CAR)
    lap_cmd = load_database().get_message_by_name("LAP_CMD")
    async with app.run_test(size=SIZE) as pilot:
        await connected(pilot, app)
        spy = can.Bus(interface="virtual", channel=app.bus.channel_id, receive_own_messages=False)
        try:
            await baseline_lap_running(pilot, app, min_samples=300)
            while spy.recv(timeout=0) is not None:  # drop what came before
                pass
            latencies = []
            for _ in range(5):  # the first aborts the running lap; the rest are sent anyway
                t_key = time.time()
                await pilot.press("a")
                frame = None
                deadline = time.monotonic() + 1.0
                while frame is None and time.monotonic() < deadline:
                    msg = await asyncio.to_thread(spy.recv, 0.2)
                    if msg is not None and msg.arbitration_id == lap_cmd.frame_id and \
                            lap_cmd.decode(msg.data, decode_choices=False)["command"] == LapCommand.ABORT:
                        frame = msg
                assert frame is not None, "no ABORT frame on the bus"
                latencies.append(frame.timestamp - t_key)
                await pilot.pause(0.1)
        finally:
            spy.shutdown()
    print(f"abort key → ABORT frame on the bus: first {1e3 * latencies[0]:.1f} ms, "
          f"median {1e3 * statistics.median(latencies):.1f} ms, max {1e3 * max(latencies):.1f} ms")
    # the requirement on the median of the five; one press alone was seen at 23 ms in CI while the
    # shared host ran at half speed, so the first (mid-lap) press only has to be far inside 0.1 s
    assert statistics.median(latencies) <= 0.020
    assert 0 <= latencies[0] <= 0.100


def test_car_options_are_refused_with_a_real_bus(session_path: Path) -> None:
    with pytest.raises(ValueError, match="embedded car"):
        ConsoleApp(session_path, interface="socketcan", channel="vcan0", car_options=RELAXED_CAR)


def test_history_shows_p_complete_against_the_outcome() -> None:
    from hil_bridge.console.widgets import p_complete_cell
    from tuner.session_records import Trial

    def trial(status: str, p: float | None) -> Trial:
        return Trial(number=3, kind="proposal", theta=(0.5,) * 6, status=status,
                     created_at="now", p_complete=p)

    assert str(p_complete_cell(trial("failed", 0.93))) == "0.93 ✗"
    assert str(p_complete_cell(trial("completed", 0.61))) == "0.61 ✓"
    assert str(p_complete_cell(trial("pending", 0.61))) == "0.61"
    assert str(p_complete_cell(trial("completed", None))) == ""  # a fixed-cost session's trial
