"""Buses for the client: the embedded simulated car (the default) and real interfaces.

With no bus given, the application drives :class:`sim_ecu.ecu.SimEcu` over an in-process
python-can ``virtual`` channel: the ECU gets one bus object of the channel (its own thread), the
client another, so every frame still goes through the codec, the DBC and python-can exactly as
on a real bus. Each call uses a new uniquely named channel, so parallel tests or two consoles in
one process never hear each other.

The virtual interface's receive queues are unbounded here: they block the *sender* when full
(VCAN.md), and a bounded client queue would let a slow console stall the simulated car.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import can

from hil_bridge.errors import UserError
from sim_ecu.ecu import HEARTBEAT_TIMEOUT_S, SimEcu, SimEcuError
from sim_ecu.ecu import open_bus as _open_ecu_bus
from sim_ecu.faults import NO_FAULTS, FaultInjection
from sim_ecu.lap import LapSetup

DEFAULT_SCENARIO = "test-vehicle"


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
        try:
            ecu = SimEcu(
                ecu_bus, scenario=scenario, time_scale=time_scale,
                heartbeat_timeout=heartbeat_timeout, faults=faults, setup=setup,
            )
        except SimEcuError as exc:
            raise UserError(str(exc)) from None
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


def open_bus(interface: str, channel: str, bitrate: int | None = None) -> can.BusABC:
    """A real (or externally shared virtual) bus; UserError saying why it cannot be opened."""
    kwargs = {"bitrate": bitrate} if bitrate else {}
    try:
        return _open_ecu_bus(interface, channel, **kwargs)
    except SimEcuError as exc:
        raise UserError(str(exc)) from None
