"""python-can's configuration (environment, config file) picks the bridge's bus when the command
line does not; with none, the embedded simulated car."""

from __future__ import annotations

import json
import uuid

import can
import can.util
import pytest

from hil_bridge.can_config import COMMAND_LINE, EMBEDDED, resolve_bus
from hil_bridge.cli import main
from sim_ecu.ecu import SimEcu

GOOD = "0.3,0.1,0.3,0.7,0.6,0.3"
CAN_VARS = ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG")


@pytest.fixture
def no_can_config(monkeypatch):
    for var in CAN_VARS:
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(can.util, "CONFIG_FILES", [])
    monkeypatch.setattr(can, "rc", {})


def test_nothing_configured_is_the_embedded_car(no_can_config):
    choice = resolve_bus()
    assert choice.embedded and choice.source == EMBEDDED


def test_environment_variables(no_can_config, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    monkeypatch.setenv("CAN_CHANNEL", "can0")
    monkeypatch.setenv("CAN_BITRATE", "500000")
    choice = resolve_bus()
    assert (choice.interface, choice.channel) == ("socketcan", "can0")
    assert choice.options["bitrate"] == 500000
    assert choice.source == "environment (CAN_INTERFACE, CAN_CHANNEL, CAN_BITRATE)"
    assert "socketcan:can0 (from environment" in choice.describe()
    assert resolve_bus("virtual", "x").source == COMMAND_LINE  # the command line wins
    monkeypatch.delenv("CAN_INTERFACE")
    monkeypatch.delenv("CAN_CHANNEL")
    monkeypatch.setenv("CAN_CONFIG", json.dumps({"interface": "pcan", "channel": "PCAN_USBBUS1"}))
    assert (resolve_bus().interface, resolve_bus().channel) == ("pcan", "PCAN_USBBUS1")


def test_config_file(no_can_config, monkeypatch, tmp_path):
    rc = tmp_path / "canrc"
    rc.write_text("[default]\ninterface = socketcan\nchannel = vcan0\nbitrate = 250000\n")
    monkeypatch.setattr(can.util, "CONFIG_FILES", [str(rc)])
    choice = resolve_bus()
    assert (choice.interface, choice.channel, choice.options) == (
        "socketcan", "vcan0", {"bitrate": 250000})
    assert choice.source == f"python-can config {rc}"
    monkeypatch.setenv("CAN_CHANNEL", "vcan1")  # the environment overrides the file
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    assert resolve_bus().channel == "vcan1"


def test_hil_tune_lap_uses_the_environment(no_can_config, monkeypatch, capsys):
    """No --interface: CAN_INTERFACE / CAN_CHANNEL name a virtual channel where an ECU runs."""
    channel = f"canconfig-{uuid.uuid4().hex[:8]}"
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", channel)
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    try:
        with SimEcu(ecu_bus, scenario="nominal", time_scale=0.0, heartbeat_timeout=1.0) as ecu:
            assert main(["lap", "--theta", GOOD]) == 0
            assert ecu.stats.laps_started == 1  # the lap ran on this ECU, not an embedded one
    finally:
        ecu_bus.shutdown()
    err = capsys.readouterr().err
    assert f"virtual:{channel} (from environment (CAN_INTERFACE, CAN_CHANNEL))" in err
