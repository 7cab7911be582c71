"""Writing θ over XCP on CAN: the bridge as an XCP master (pyxcp), the parameters from an A2L.

The second write path of :class:`~hil_bridge.client.EcuClient` (``EcuClient(bus,
writer=XcpParamWriter(...))``; ``hil-tune lap --write-protocol xcp [--a2l FILE]``). The client
still checks θ against the safe envelope and quantises it first; this writer then, for one set:

1. CONNECT (once per client; DISCONNECT when the client closes),
2. SET_MTA + DOWNLOAD each of the six characteristics (raw value from the A2L conversion),
3. DOWNLOAD ``cal_set_id`` = the set id: the ECU applies the six values as that set,
4. SHORT_UPLOAD every characteristic and the set id back, and compares them raw value for raw
   value with what was written; only then is the set confirmed, so a lap is never armed on a
   write that was not read back.

Any XCP error packet (ERR_OUT_OF_RANGE, ERR_ACCESS_DENIED, …), a timeout or a read-back mismatch
raises :class:`XcpWriteError` and leaves no confirmed set. Telemetry and lap control stay on the
DBC messages.

One bus, one reader: pyxcp does not open a bus of its own. It gets :class:`XcpBusTap`, a
python-can-like interface whose ``recv`` is fed by the client's Notifier with the frames of the
A2L's slave id and whose ``send`` goes through the client (so XCP frames are counted and logged
with everything else). This works on any adapter python-can drives, including ones that cannot
be opened twice, and on the in-process ``virtual`` bus.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import can

from dbc.a2l import A2lDescription, Characteristic, load_a2l
from dbc.theta import THETA_NAMES
from dbc.xcp import SET_ID_NAME, error_name
from hil_bridge.client import ParamWriteError

#: pyxcp's response timeout per command (s).
XCP_TIMEOUT_S = 0.5


class XcpBusTap:
    """The interface pyxcp sees (``transport_layer_interface``): receive from a queue the client
    fills, send through the client."""

    def __init__(self, rx_id: int, send: Callable[[can.Message], None]) -> None:
        self.rx_id = rx_id
        self._send = send
        self._queue: queue.Queue[can.Message] = queue.Queue()
        self._filters: list[dict] | None = None
        #: frames are passed on only while the writer talks to the ECU: answers to another
        #: master on the bus (a calibration tool) must not be taken for ours later
        self.active = False

    # fed by the client's Notifier thread
    def wants(self, msg: can.Message) -> bool:
        return (self.active and msg.arbitration_id == self.rx_id and not msg.is_extended_id
                and not msg.is_error_frame)

    def open(self) -> None:
        """Start passing frames on (stale ones dropped)."""
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        self.active = True

    def put(self, msg: can.Message) -> None:
        self._queue.put(msg)

    # what pyxcp's PythonCanWrapper calls
    @property
    def filters(self) -> list[dict] | None:
        return self._filters

    def set_filters(self, filters: list[dict] | None = None) -> None:
        self._filters = filters

    def recv(self, timeout: float | None = None) -> can.Message | None:
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._send(msg)

    @property
    def state(self) -> can.BusState:
        return can.BusState.ACTIVE

    def shutdown(self) -> None:
        pass

    def __str__(self) -> str:
        return f"hil-tuner client tap (rx 0x{self.rx_id:X})"


class XcpWriteError(ParamWriteError):
    """The XCP write of a set failed (error packet, timeout, read-back mismatch)."""

    def __init__(self, message: str, code: str | None = None) -> None:
        self.code = code
        super().__init__(message)


@dataclass(frozen=True)
class XcpWrite:
    set_id: int
    theta_physical: tuple[float, ...]  # as read back from the ECU
    commands: int
    elapsed_s: float


def make_master(tap_or_bus, a2l: A2lDescription, *, timeout: float = XCP_TIMEOUT_S,
                interface: str = "custom", channel: str | None = None):
    """A pyxcp :class:`~pyxcp.master.Master` on CAN with the ids of ``a2l``, configured in code
    (no pyxcp config file). ``tap_or_bus``: a python-can-like bus object pyxcp reads and writes,
    or None to let pyxcp open ``interface``/``channel`` itself."""
    from pyxcp.config import create_application_from_config
    from pyxcp.master import Master

    can_cfg = {"interface": interface if tap_or_bus is None else "custom",
               "can_id_master": a2l.can_id_master, "can_id_slave": a2l.can_id_slave}
    if channel is not None:
        can_cfg["channel"] = channel
    app = create_application_from_config(
        {"Transport": {"CAN": can_cfg}, "General": {"disable_error_handling": True}},
        log_level=logging.ERROR,
    )
    app.transport.layer = "CAN"
    app.transport.timeout = timeout
    master = Master("can", app, transport_layer_interface=tap_or_bus)
    master.transport.connect()
    return master


class XcpParamWriter:
    """Writes and reads back θ over XCP for one :class:`EcuClient` (see the module doc)."""

    def __init__(self, a2l: A2lDescription | str | None = None, *,
                 timeout: float = XCP_TIMEOUT_S) -> None:
        self.a2l = a2l if isinstance(a2l, A2lDescription) else load_a2l(a2l)
        self.params: tuple[Characteristic, ...] = self.a2l.require(THETA_NAMES)
        self.set_id_char = self.a2l[SET_ID_NAME]
        self.timeout = timeout
        self.tap: XcpBusTap | None = None
        self._master = None
        self._lock = threading.Lock()
        self.protocol = "xcp"

    def bind(self, send: Callable[[can.Message], None]) -> XcpBusTap:
        self.tap = XcpBusTap(self.a2l.can_id_slave, send)
        return self.tap

    def check_limits(self, physical: Sequence[float]) -> None:
        """The A2L's limits, as a calibration tool enforces them before writing."""
        for c, v in zip(self.params, physical):
            if not c.lower - 0.5 * c.a <= v <= c.upper + 0.5 * c.a:
                raise XcpWriteError(f"{c.name} = {v:g} {c.unit} is outside the A2L limits "
                                    f"[{c.lower:g}, {c.upper:g}]", "A2L_LIMITS")

    async def write(self, physical: Sequence[float], set_id: int) -> XcpWrite:
        return await asyncio.to_thread(self.write_sync, tuple(physical), set_id)

    def write_sync(self, physical: tuple[float, ...], set_id: int) -> XcpWrite:
        from pyxcp.types import XcpResponseError, XcpTimeoutError

        self.check_limits(physical)
        t0 = time.monotonic()
        with self._lock:
            step = "CONNECT"
            if self.tap is None:
                raise XcpWriteError("XcpParamWriter is not bound to a client")
            self.tap.open()
            try:
                master = self._connected()
                order, n = self.a2l.byte_order, 0
                mta = None
                writes = [(c, c.encode(v, order)) for c, v in zip(self.params, physical)]
                writes.append((self.set_id_char, self.set_id_char.encode(set_id, order)))
                for c, data in writes:
                    step = f"DOWNLOAD {c.name}"
                    if mta != c.address:
                        master.setMta(c.address)
                        n += 1
                    master.download(data)
                    mta, n = c.address + len(data), n + 1
                back = []
                for c, data in writes:
                    step = f"SHORT_UPLOAD {c.name}"
                    got = bytes(master.shortUpload(c.size, c.address))[:c.size]
                    n += 1
                    if got != data:
                        raise XcpWriteError(
                            f"read-back of {c.name} gave {got.hex()} after writing {data.hex()}",
                            "READBACK")
                    back.append(c.decode(got, order))
            except XcpResponseError as exc:
                code = error_name(int(exc.get_error_code()))
                raise XcpWriteError(f"ECU answered {step} with {code}", code) from None
            except XcpTimeoutError:
                self._drop()
                raise XcpWriteError(f"no XCP response to {step} within {self.timeout:g} s",
                                    "TIMEOUT") from None
            finally:
                self.tap.active = False
        return XcpWrite(set_id, tuple(back[:-1]), n, time.monotonic() - t0)

    def _connected(self):
        if self._master is None:
            master = make_master(self.tap, self.a2l, timeout=self.timeout)
            try:
                master.connect()
            except BaseException:
                master.close()
                raise
            self._master = master
        return self._master

    def _drop(self) -> None:
        master, self._master = self._master, None
        if master is not None:
            try:
                master.close()
            except Exception:  # noqa: BLE001, S110 - closing a dead link must not mask the error
                pass

    def close(self) -> None:
        """DISCONNECT and stop pyxcp's listener thread (idempotent)."""
        with self._lock:
            master = self._master
            if master is not None and self.tap is not None:
                self.tap.open()
                try:
                    master.disconnect()
                except Exception:  # noqa: BLE001, S110 - the ECU may be gone already
                    pass
                self.tap.active = False
            self._drop()


def make_writer(protocol: str, a2l: str | None = None) -> XcpParamWriter | None:
    """The writer for ``--write-protocol`` (None: the DBC handshake); UserError if unusable."""
    from dbc.a2l import A2lError
    from hil_bridge.errors import UserError

    if protocol == "dbc":
        if a2l is not None:
            raise UserError("--a2l applies only to --write-protocol xcp")
        return None
    if protocol != "xcp":
        raise UserError(f"write protocol {protocol!r}: use dbc or xcp")
    try:
        return XcpParamWriter(a2l)
    except A2lError as exc:
        raise UserError(f"--a2l: {exc}") from None
