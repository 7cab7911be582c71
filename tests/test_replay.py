"""Offline replay: logged laps score exactly as live, in every log format; garbage is refused."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbc.lap_contract import FAIL_E_PSI, FAIL_E_Y
from hil_bridge.cli import main
from hil_bridge.client import EcuClient
from hil_bridge.mcap_log import McapLogReader, McapLogWriter
from hil_bridge.replay import ReplayError, replay_file
from hil_bridge.simulated_car import embedded_car
from sim_ecu.lap import LapSetup
from tuner.lf_dataset import LFDataset
from tuner.objective import cost_terms
from tuner.session import Session, SessionConfig

GOOD = [0.3, 0.1, 0.3, 0.7, 0.6, 0.3]  # completes a test-vehicle lap
FAILING = [0.5] * 6  # weaves: beyond the heading limit (|e_ψ| > 0.12 rad) after ~7.5 s


async def _drive(theta, log: McapLogWriter, time_scale: float = 0.0, setup: LapSetup = LapSetup()):
    # not a heartbeat test: 1 s, so that a stalled test process does not abort the lap
    with embedded_car("test-vehicle", time_scale, heartbeat_timeout=1.0, setup=setup) as car:
        client = EcuClient(car.bus, log=log)
        await client.start()
        try:
            await client.write_params(theta)
            return await client.run_lap()
        finally:
            await client.close()


@pytest.fixture(scope="module")
def live_laps(tmp_path_factory):
    """Two real laps (completed, failed) over the virtual bus, each logged to MCAP."""
    d = tmp_path_factory.mktemp("laps")
    out = {}
    for name, theta in (("good", GOOD), ("failing", FAILING)):
        path = d / f"{name}.mcap"
        with McapLogWriter(path) as log:
            out[name] = (path, asyncio.run(_drive(theta, log)))
    return out


def test_replayed_mcap_lap_scores_exactly_as_live(live_laps):
    path, live = live_laps["good"]
    assert live.status == "completed", live.reason
    laps, note = replay_file(path)
    assert note is None and len(laps) == 1
    r = laps[0].result
    assert r.status == "completed"
    assert r.cost == live.cost  # exactly, not approximately
    assert (r.e_y_rms, r.e_psi_rms, r.ddelta_rms) == (live.e_y_rms, live.e_psi_rms, live.ddelta_rms)
    assert r.n_samples == live.n_samples
    assert r.theta == pytest.approx(live.theta, abs=1e-6)


def test_replay_keeps_a_failed_lap_failed(live_laps):
    path, live = live_laps["failing"]
    assert live.status == "failed", live.reason
    (lap,) = replay_file(path)[0]
    assert lap.result.status == "failed" and lap.result.cost is None
    assert lap.result.reason == live.reason == "DEVIATION_LIMIT"  # the ECU's, on the heading
    assert abs(lap.result.e_psi[-1]) > FAIL_E_PSI and lap.result.max_abs_e_y < FAIL_E_Y
    assert lap.result.max_abs_e_psi == live.max_abs_e_psi == abs(lap.result.e_psi[-1])


def test_replay_fails_a_lap_beyond_the_heading_limit_that_the_ecu_did_not_fail(tmp_path):
    """An ECU without the heading limit (firmware older than the rule) drives on; live, the
    bridge failed the lap and aborted it (TOOL_SAFETY). The log shows an ABORTED lap, and its
    replay scores it as live did: failed at the same sample, for the same reason."""
    path = tmp_path / "weaving.mcap"
    # paced (10x) so that the bridge's abort, not the end of the lap, ends it
    with McapLogWriter(path) as log:
        live = asyncio.run(_drive(FAILING, log, time_scale=10.0,
                                  setup=LapSetup(fail_e_psi=100.0, fail_e_y=100.0)))
    assert live.status == "failed" and "|e_psi| = " in live.reason, live.reason
    (lap,) = replay_file(path)[0]
    r = lap.result
    assert (r.status, r.reason, r.cost) == ("failed", live.reason, None)
    assert r.theta == pytest.approx(live.theta, abs=1e-6)


def test_other_weights_rescore_the_same_samples(live_laps):
    path, live = live_laps["good"]
    w = (2.0, 1.0, 0.5)
    (lap,) = replay_file(path, weights=w)[0]
    expected = cost_terms(live.e_y, live.e_psi, live.delta, 0.01, w).cost
    assert lap.result.cost == pytest.approx(expected, rel=1e-12)
    assert lap.result.cost != pytest.approx(live.cost, rel=1e-3)


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log"])
def test_python_can_formats_replay_to_the_same_cost(live_laps, tmp_path, suffix):
    path, live = live_laps["good"]
    out = tmp_path / f"lap{suffix}"
    with can.Logger(str(out)) as logger:
        for frame in McapLogReader(path).frames():
            logger.on_message_received(frame)
    (lap,) = replay_file(out)[0]
    assert lap.result.status == "completed"
    assert lap.result.cost == pytest.approx(live.cost, rel=1e-9)


def test_mcap_via_python_can_logreader(live_laps):
    path, _ = live_laps["good"]
    frames = list(can.LogReader(str(path)))
    assert len(frames) > 3 * 3000  # three telemetry frames a sample, plus the rest


def test_cli_json_and_session_import(live_laps, tmp_path, capsys):
    path, live = live_laps["good"]
    assert main(["replay", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [lap["cost"] for lap in out["laps"]] == [live.cost]
    db = tmp_path / "s.db"
    with Session.create(db, SessionConfig()) as s:
        rng = np.random.default_rng(0)
        s.set_lf_data(LFDataset(theta=rng.random((5, 6)), cost=rng.random(5),
                                completed=np.ones(5, dtype=bool)))
    assert main(["replay", str(path), "--session", str(db), "--json"]) == 0
    capsys.readouterr()
    with Session.open(db) as s:
        (t,) = s.trials()
        assert (t.kind, t.status, t.cost) == ("imported", "completed", pytest.approx(live.cost))
        *_, Y_hf = s.training_data()
        assert Y_hf.tolist() == pytest.approx([live.cost])
    # importing the same log again does not count the lap twice
    assert main(["replay", str(path), "--session", str(db)]) == 0
    with Session.open(db) as s:
        assert len(s.trials()) == 1


def test_log_of_a_killed_writer_replays_what_was_flushed(tmp_path):
    path = tmp_path / "killed.mcap"
    code = f"""
import asyncio, os, signal, threading
from hil_bridge.mcap_log import McapLogWriter
from hil_bridge.client import EcuClient
from hil_bridge.simulated_car import embedded_car
from sim_ecu.lap import LapSetup
async def go():
    with embedded_car("test-vehicle", 10.0, heartbeat_timeout=1.0) as car:
        log = McapLogWriter({str(path)!r})
        c = EcuClient(car.bus, log=log)
        await c.start()
        await c.write_params({GOOD!r})
        threading.Timer(2.0, lambda: os.kill(os.getpid(), signal.SIGKILL)).start()
        await c.run_lap()
asyncio.run(go())
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120, check=False)
    assert proc.returncode == -9, proc.stderr.decode()[-2000:]
    laps, note = replay_file(path)
    assert note is not None  # told that the file was cut short
    assert len(laps) == 1 and laps[0].salvaged
    r = laps[0].result
    assert r.status == "error" and r.n_samples > 50  # at least the flushed part of the lap


def test_missing_and_unknown_files_are_clear_errors(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "nope.mcap")]) == 2
    assert "no such file" in capsys.readouterr().err
    bad = tmp_path / "x.txt2"
    bad.write_text("hello")
    assert main(["replay", str(bad)]) == 2
    assert "unknown log format" in capsys.readouterr().err


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=2000), suffix=st.sampled_from([".mcap", ".blf", ".asc", ".log"]))
def test_garbage_logs_never_crash_replay(tmp_path, data, suffix):
    path = tmp_path / f"garbage{suffix}"
    path.write_bytes(data)
    try:
        laps, _ = replay_file(path)
    except ReplayError as exc:
        assert str(path) in str(exc)
    else:
        assert all(lap.result.status in ("completed", "failed", "aborted", "invalid", "error")
                   for lap in laps)
