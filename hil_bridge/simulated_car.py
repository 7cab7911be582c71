"""The embedded simulated car: the application's default when no real bus is given.

With no bus given, the application drives :class:`sim_ecu.ecu.SimEcu` over an in-process
python-can ``virtual`` channel: the ECU gets one bus object of the channel (its own thread), the
client another, so every frame still goes through the codec, the DBC and python-can exactly as
on a real bus. Each call uses a new uniquely named channel, so parallel tests or two consoles in
one process never hear each other.

The virtual interface's receive queues are unbounded here: they block the *sender* when full
(docs/vcan.md), and a bounded client queue would let a slow console stall the simulated car.

This module is where the application meets the simulator; the car path (client, recorder,
console, lap) imports it only when it starts the embedded car. Real buses: :func:`dbc.bus.open_bus`.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import can

from dbc.lap_contract import HEARTBEAT_TIMEOUT_S
from sim_ecu.ecu import SimEcu
from sim_ecu.faults import NO_FAULTS, FaultInjection
from sim_ecu.lap import LapSetup
from sim_ecu.scenarios import TEST_VEHICLE

#: The car the application drives when no bus is given: the emulated real car.
DEFAULT_SCENARIO = TEST_VEHICLE


@dataclass(frozen=True)
class EmbeddedCar:
    """The client's bus on a private virtual channel, and the simulated ECU on it."""

    bus: can.BusABC
    ecu: SimEcu
    channel: str


@contextmanager
def embedded_car(
    scenario: str = DEFAULT_SCENARIO,
    time_scale: float = 0.0,
    *,
    heartbeat_timeout: float = HEARTBEAT_TIMEOUT_S,
    faults: FaultInjection = NO_FAULTS,
    setup: LapSetup = LapSetup(),
) -> Iterator[EmbeddedCar]:
    """Start a SimEcu on a new virtual channel; yields the car (tests use ``.ecu``)."""
    # no trailing digits: python-can's log writers read them as a channel number (BLF: ≤ 65535)
    channel = f"hil-tuner-{uuid.uuid4().hex[:12]}-virtual"
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    tool_bus = can.Bus(interface="virtual", channel=channel)
    try:
        ecu = SimEcu(  # SimEcuError (a HilTunerError) for a bad scenario or setting
            ecu_bus, scenario=scenario, time_scale=time_scale,
            heartbeat_timeout=heartbeat_timeout, faults=faults, setup=setup,
        )
        ecu.start()
        try:
            yield EmbeddedCar(tool_bus, ecu, channel)
        finally:
            ecu.stop()
    finally:
        tool_bus.shutdown()
        ecu_bus.shutdown()


@contextmanager
def open_embedded_bus(
    scenario: str = DEFAULT_SCENARIO, time_scale: float = 0.0, **car_options: Any
) -> Iterator[can.BusABC]:
    """The embedded default: yields the client's bus with the simulated car running on it
    (``car_options`` as for :func:`embedded_car`)."""
    with embedded_car(scenario, time_scale, **car_options) as car:
        yield car.bus

