"""The simulated ECU's XCP-on-CAN slave: calibration of θ through the memory map of :mod:`dbc.xcp`.

Runs inside :class:`sim_ecu.ecu.SimEcu`'s one thread (no locks): the ECU hands it every frame
with the master's id and sends the frames it returns. Implemented commands: CONNECT, DISCONNECT,
GET_STATUS, SYNCH, GET_COMM_MODE_INFO, SET_MTA, UPLOAD (block mode beyond 7 bytes), SHORT_UPLOAD,
DOWNLOAD, SHORT_DOWNLOAD; anything else gets ERR_CMD_UNKNOWN. As the standard says, a slave that
is not connected ignores every command but CONNECT.

The six θ values live in a calibration page; writing ``cal_set_id`` applies the page to the
controller as a confirmed parameter set (the ECU's callback decides and may refuse). A refused
command changes neither the page nor the MTA.

numpy-free, torch-free: it runs in the emulated VM too.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from dbc.errors import HilTunerError
from dbc.theta import THETA_NAMES
from dbc.xcp import (
    CAL_BASE,
    CAL_SIZE,
    COMM_MODE_BASIC,
    MAX_CTO,
    MAX_DTO,
    PARAM_ADDRESSES,
    PARAM_SIZE,
    PID_ERR,
    PID_RES,
    PROTOCOL_LAYER_VERSION,
    RESOURCE_CAL_PAG,
    SESSION_STORE_CAL_REQ,
    SET_ID_ADDRESS,
    TRANSPORT_LAYER_VERSION,
    Cmd,
    Err,
    to_phys,
    to_raw,
)

#: Decides a write: the page's θ after it (physical) → None (allowed) or the Err to answer.
CheckWrite = Callable[[tuple[float, ...]], "Err | None"]
#: Applies the page as set ``set_id``: → None (applied) or an Err.
Commit = Callable[[int, tuple[float, ...]], "Err | None"]


class XcpError(HilTunerError):
    def __init__(self, code: Err) -> None:
        self.code = code
        super().__init__(code.name)


@dataclass
class XcpSlaveStats:
    commands: int = 0
    errors: int = 0
    ignored: int = 0  # commands while not connected
    commits: int = 0
    last_error: str = ""


class XcpSlave:
    """The protocol state machine. :meth:`handle` takes one CMD payload and returns the
    payloads to send back (empty: no answer)."""

    def __init__(self, theta: Sequence[float], *, check: CheckWrite, commit: Commit,
                 active_set_id: Callable[[], int]) -> None:
        self._check, self._commit, self._active_set_id = check, commit, active_set_id
        self.page = bytearray(CAL_SIZE)
        self.load(theta)
        self.connected = False
        self.mta = 0
        self.dirty = False  # page written since the last commit
        self.stats = XcpSlaveStats()

    # -- the page --------------------------------------------------------------------------

    def load(self, theta: Sequence[float]) -> None:
        """Put θ (physical) into the page, e.g. when the ECU applied a set another way."""
        for name, value in zip(THETA_NAMES, theta):
            off = PARAM_ADDRESSES[name] - CAL_BASE
            self.page[off:off + PARAM_SIZE] = struct.pack("<I", to_raw(value))
        self.dirty = False

    @staticmethod
    def page_theta(page: bytes | bytearray) -> tuple[float, ...]:
        return tuple(
            to_phys(struct.unpack_from("<I", page, PARAM_ADDRESSES[n] - CAL_BASE)[0])
            for n in THETA_NAMES
        )

    def _read(self, address: int, n: int) -> bytes:
        off = self._offset(address, n)
        if address <= SET_ID_ADDRESS < address + n:
            view = bytearray(self.page)
            view[SET_ID_ADDRESS - CAL_BASE] = self._active_set_id() & 0xFF
            return bytes(view[off:off + n])
        return bytes(self.page[off:off + n])

    def _write(self, address: int, data: bytes) -> None:
        off = self._offset(address, len(data))
        new = bytearray(self.page)
        new[off:off + len(data)] = data
        touches_theta = address < SET_ID_ADDRESS
        commits = address + len(data) > SET_ID_ADDRESS
        if touches_theta:
            err = self._check(self.page_theta(new))
            if err is not None:
                raise XcpError(err)
        if commits:
            set_id = new[SET_ID_ADDRESS - CAL_BASE]
            if set_id == 0:
                raise XcpError(Err.ERR_OUT_OF_RANGE)  # 0 is the ECU's own safe set
            err = self._commit(set_id, self.page_theta(new))
            if err is not None:
                raise XcpError(err)
            self.stats.commits += 1
        self.page = new
        self.dirty = touches_theta and not commits

    @staticmethod
    def _offset(address: int, n: int) -> int:
        if not (CAL_BASE <= address and address + n <= CAL_BASE + CAL_SIZE):
            raise XcpError(Err.ERR_ACCESS_DENIED)
        return address - CAL_BASE

    # -- the protocol ----------------------------------------------------------------------

    def handle(self, data: bytes) -> list[bytes]:
        if not data:
            return []
        cmd = data[0]
        if not self.connected and cmd != Cmd.CONNECT:
            self.stats.ignored += 1
            return []
        self.stats.commands += 1
        try:
            return self._dispatch(cmd, bytes(data))
        except XcpError as exc:
            self.stats.errors += 1
            self.stats.last_error = f"command 0x{cmd:02X}: {exc.code.name}"
            return [bytes([PID_ERR, int(exc.code)])]

    def _dispatch(self, cmd: int, data: bytes) -> list[bytes]:
        if cmd == Cmd.CONNECT:
            self.connected = True
            return [struct.pack("<BBBBHBB", PID_RES, RESOURCE_CAL_PAG, COMM_MODE_BASIC, MAX_CTO,
                                MAX_DTO, PROTOCOL_LAYER_VERSION, TRANSPORT_LAYER_VERSION)]
        if cmd == Cmd.DISCONNECT:
            self.connected = False
            return [bytes([PID_RES])]
        if cmd == Cmd.GET_STATUS:
            session = SESSION_STORE_CAL_REQ if self.dirty else 0
            return [struct.pack("<BBBBH", PID_RES, session, 0, 0, 0)]
        if cmd == Cmd.SYNCH:
            raise XcpError(Err.ERR_CMD_SYNCH)
        if cmd == Cmd.GET_COMM_MODE_INFO:
            # reserved, COMM_MODE_OPTIONAL, reserved, MAX_BS, MIN_ST, QUEUE_SIZE, driver version
            return [bytes([PID_RES, 0, 0, 0, 0, 0, 0, 0x10])]
        if cmd == Cmd.SET_MTA:
            _need(data, 8)
            self.mta = _address(data, 3)
            return [bytes([PID_RES])]
        if cmd == Cmd.UPLOAD:
            _need(data, 2)
            n = data[1]
            if n == 0:
                raise XcpError(Err.ERR_OUT_OF_RANGE)
            out = self._read(self.mta, n)
            self.mta += n
            return [bytes([PID_RES]) + out[i:i + MAX_CTO - 1]
                    for i in range(0, n, MAX_CTO - 1)]
        if cmd == Cmd.SHORT_UPLOAD:
            _need(data, 8)
            n = data[1]
            if not 1 <= n <= MAX_CTO - 1:
                raise XcpError(Err.ERR_OUT_OF_RANGE)
            address = _address(data, 3)
            out = self._read(address, n)
            self.mta = address + n
            return [bytes([PID_RES]) + out]
        if cmd == Cmd.DOWNLOAD:
            _need(data, 2)
            n = data[1]
            if not 1 <= n <= MAX_CTO - 2:
                raise XcpError(Err.ERR_OUT_OF_RANGE)
            _need(data, 2 + n)
            self._write(self.mta, data[2:2 + n])
            self.mta += n
            return [bytes([PID_RES])]
        if cmd == Cmd.SHORT_DOWNLOAD:
            _need(data, 8)
            n = data[1]
            if not 1 <= n <= MAX_CTO - 8:  # 0 on classic CAN: the header fills the frame
                raise XcpError(Err.ERR_OUT_OF_RANGE)
            _need(data, 8 + n)
            address = _address(data, 3)
            self._write(address, data[8:8 + n])
            self.mta = address + n
            return [bytes([PID_RES])]
        raise XcpError(Err.ERR_CMD_UNKNOWN)


def _need(data: bytes, n: int) -> None:
    if len(data) < n:
        raise XcpError(Err.ERR_CMD_SYNTAX)


def _address(data: bytes, ext_at: int) -> int:
    """Address of a SET_MTA / SHORT_UPLOAD / SHORT_DOWNLOAD command (extension byte first)."""
    if data[ext_at] != 0:
        raise XcpError(Err.ERR_ACCESS_DENIED)
    return struct.unpack_from("<I", data, ext_at + 1)[0]
