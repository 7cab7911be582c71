"""The console on the car's own tools: θ over XCP with the A2L, per-lap MDF 4 logs, and a status
bar that says which bus it is on and where that came from."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dbc import quantise
from dbc.theta import to_physical
from hil_bridge.commands.console import register
from hil_bridge.console import ConsoleApp
from hil_bridge.errors import UserError
from hil_bridge.replay import replay_file
from tests.test_console import (  # noqa: F401 - fixtures
    FAST,
    RELAXED_CAR,
    SIZE,
    connected,
    lf_set,
    session_path,
    until,
    write_confirmed,
)
from tuner.session import Session


async def test_xcp_write_mf4_log_and_status_bar(session_path: Path) -> None:  # noqa: F811
    app = ConsoleApp(session_path, time_scale=FAST, car_options=RELAXED_CAR,
                     write_protocol="xcp", log_format="mf4")
    async with app.run_test(size=SIZE) as pilot:
        await connected(pilot, app)
        status = app.status_text().plain
        assert status.startswith("virtual:") and "[embedded default; θ via XCP]" in status
        await pilot.press("b")
        await pilot.press("m")
        await until(pilot, lambda: app.trial is not None, what="baseline trial")
        trial = app.trial
        await write_confirmed(pilot, app)
        assert "written over XCP" in app.ack_text.plain
        assert app.confirmed.theta_physical == quantise(
            to_physical(np.asarray(trial.theta)).tolist())
        await pilot.press("s")
        await until(pilot, lambda: app.busy is None and app.trial is None, what="lap end")
    with Session.open(session_path, readonly=True) as s:
        t = s.trial(trial.number)
    assert t.status == "completed" and t.log_path.endswith(".mf4")
    laps, _ = replay_file(t.log_path)
    assert len(laps) == 1 and laps[0].result.status == "completed"
    assert laps[0].result.cost == pytest.approx(t.cost, rel=1e-9)


def test_console_command_takes_the_bus_from_python_can_config(monkeypatch, tmp_path):
    import argparse

    import can.util

    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(can.util, "CONFIG_FILES", [])
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "car-bus")
    seen = {}

    class Recorder:
        return_code = 0

        def __init__(self, path, **kwargs):
            seen.update(kwargs)

        def run(self):
            return None

    import hil_bridge.console as console_pkg

    monkeypatch.setattr(console_pkg, "ConsoleApp", Recorder)
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["console", "--session", str(tmp_path / "s.db")])
    assert args.func(args) == 0
    assert (seen["interface"], seen["channel"]) == ("virtual", "car-bus")
    assert seen["bus_source"] == "environment (CAN_INTERFACE, CAN_CHANNEL)"
    with pytest.raises(UserError):
        ConsoleApp(tmp_path / "s.db", write_protocol="xcp", a2l=str(tmp_path / "none.a2l"))
