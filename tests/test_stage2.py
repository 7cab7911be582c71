"""The stage-2 lap workflow (write, drive, tell) against the simulated car on a virtual bus."""

from __future__ import annotations

from contextlib import asynccontextmanager
from pathlib import Path

from hil_bridge.client import EcuClient
from hil_bridge.recorder import LapRecorder
from hil_bridge.simulated_car import open_embedded_bus
from hil_bridge.stage2 import drive_trial, tell_result, write_trial
from tests.test_recorder import telemetry_signals
from tuner.session import Session, SessionConfig


@asynccontextmanager
async def _baseline_written(tmp_path: Path, **car_options):
    """A session, a started client on the simulated car, and the manual baseline written."""
    with Session.create(tmp_path / "s.db", SessionConfig(scenario="nominal")) as session, \
            open_embedded_bus("test-vehicle", time_scale=10.0, **car_options) as bus:
        client = EcuClient(bus)
        await client.start()
        try:
            trial = session.add_baseline("baseline-manual")
            await write_trial(client, trial, log_dir=tmp_path)
            yield session, client, trial, bus
        finally:
            await client.close()


async def test_a_long_gc_pass_during_the_lap_does_not_lose_the_heartbeat(
    tmp_path: Path, long_gc_passes: list[float]
) -> None:
    """drive_trial (the console's and the demo's lap) freezes the heap before the lap."""
    async with _baseline_written(tmp_path) as (session, client, trial, _):
        told, result = await drive_trial(session, client, trial, log_dir=tmp_path)
    assert result.status == "completed" and told.status == "completed", result.reason
    assert told.cost is not None and (tmp_path / f"lap_{trial.number:03d}.mcap").exists()
    assert (told.max_abs_e_y, told.max_abs_e_psi) == (result.max_abs_e_y, result.max_abs_e_psi)
    assert 0.0 < told.max_abs_e_psi < 0.12
    assert len(long_gc_passes) >= 5 and max(long_gc_passes) < 0.1, long_gc_passes


async def test_a_slow_disk_at_the_lap_end_does_not_withhold_the_heartbeat(
    tmp_path: Path, monkeypatch
) -> None:
    """The lap log's sync at the lap end and its close run off the loop that drives the car: a
    disk that takes 1.5 s per sync (slowed here, as a real slow disk cannot be had on demand)
    would otherwise stop the loop past the heartbeat's 1 s lease, and the ECU would fall back."""
    import os
    import time

    from hil_bridge.mcap_log import EventKind, McapLogReader

    fsync = os.fsync

    def slow_fsync(fd: int) -> None:
        time.sleep(1.5)
        fsync(fd)

    monkeypatch.setattr(os, "fsync", slow_fsync)
    async with _baseline_written(tmp_path) as (session, client, trial, _):  # the real 0.2 s
        told, result = await drive_trial(session, client, trial, log_dir=tmp_path)
        health = client.health
    assert result.status == "completed" and told.status == "completed", result.reason
    assert health.heartbeats_skipped == 0 and health.ecu_mode == "NORMAL"
    reader = McapLogReader(told.log_path)  # closed (and synced) before the session was told
    assert [e.kind for e in reader.events()][-1] is EventKind.LAP_END
    assert reader.report.complete


async def test_a_lap_that_cannot_be_driven_is_told_invalid_not_left_running(tmp_path: Path):
    """A CAN error at ARM (here: the bus is gone) must not leave the trial ``running``."""
    import can
    import pytest

    async with _baseline_written(tmp_path, heartbeat_timeout=1.0) as (session, client, trial, bus):

        def broken_send(*_args, **_kwargs):
            raise can.CanOperationError("bus off")

        bus.send = broken_send
        with pytest.raises(Exception, match="bus off"):
            await drive_trial(session, client, trial, log_dir=tmp_path)
        after = session.trial(trial.number)
    assert after.status == "invalid" and "bus off" in (after.note or "")


def test_a_lap_failed_on_the_heading_limit_is_told_with_both_peaks(tmp_path: Path) -> None:
    """What failure-aware proposals model needs the lap's peak |e_ψ| as well as its |e_y|."""
    rec = LapRecorder()
    for k in range(20):
        e_psi = 0.13 if k == 12 else 0.01  # beyond the heading limit once; |e_y| stays at 0.2 m
        for name, sig in telemetry_signals(k, 0.2, e_psi, 0.0, 1.0, 20.0):
            rec.feed(name, sig, 0.0)
    result = rec.result("completed", lap_time=0.2)
    assert result.status == "failed"
    with Session.create(tmp_path / "s.db", SessionConfig(scenario="nominal")) as session:
        trial = session.add_baseline("baseline-manual")
        session.mark_running(trial.number)
        told = tell_result(session, trial.number, result)
    assert told.status == "failed"
    assert (told.max_abs_e_y, told.max_abs_e_psi) == (0.2, 0.13)
