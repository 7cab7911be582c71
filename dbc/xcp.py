"""XCP on CAN: the packet codes and the ECU's calibration memory map, shared by master and slave.

The second way to write θ (the first is the DBC's PARAM_SET handshake): the tool is an XCP master
(ASAM MCD-1 XCP 1.x on CAN, classic frames, MAX_CTO = 8), the ECU an XCP slave on the same bus,
and the parameters are described by the A2L file shipped beside the DBC (``hil_tuner.a2l``,
generated from this map and the θ table by :func:`dbc.a2l.render_a2l`).

Calibration RAM (byte granularity, Intel byte order), the ECU's "linker map":

========== ======== ===== =====================================================================
address    name     type  meaning
========== ======== ===== =====================================================================
0x00010000 k_p      ULONG raw = round(phys / 1e-6) (the DBC's resolution, so both paths apply
0x00010004 k_i      ULONG the same quantised θ); phys limits = the controller's θ table
0x00010008 k_d      ULONG
0x0001000C k_psi    ULONG
0x00010010 t_d      ULONG
0x00010014 t_out    ULONG
0x00010018 cal_set_id UBYTE write 1..255: apply the six values above as parameter set <id>
                         (the confirmed set a lap is armed with); read: the id in use (0 = the
                         ECU's built-in safe set)
========== ======== ===== =====================================================================

Any other address is ERR_ACCESS_DENIED; a write that would leave a parameter outside its
limits, a length beyond MAX_CTO, or set id 0 is ERR_OUT_OF_RANGE; a write while a lap is armed
or running is ERR_RESOURCE_TEMPORARY_NOT_ACCESSIBLE. A refused command changes nothing.

Telemetry stays on the DBC messages. The XCP identifiers are outside the DBC's id range and of
lower priority than every DBC frame.
"""

from __future__ import annotations

import enum

from dbc.theta import THETA_NAMES

#: CAN ids: CMD/STIM master → slave, RES/ERR/EV slave → master (11-bit).
CAN_ID_MASTER = 0x6F0
CAN_ID_SLAVE = 0x6F1
MAX_CTO = 8
MAX_DTO = 8
PROTOCOL_LAYER_VERSION = 1
TRANSPORT_LAYER_VERSION = 1

#: Packet identifiers of slave → master packets.
PID_RES = 0xFF
PID_ERR = 0xFE

CAL_BASE = 0x0001_0000
PARAM_SIZE = 4  # ULONG
RAW_SCALE = 1e-6  # physical value per raw count (the DBC's PARAM_SET resolution)
#: Address of each θ parameter, in θ order.
PARAM_ADDRESSES: dict[str, int] = {
    name: CAL_BASE + PARAM_SIZE * i for i, name in enumerate(THETA_NAMES)
}
SET_ID_NAME = "cal_set_id"
SET_ID_ADDRESS = CAL_BASE + PARAM_SIZE * len(THETA_NAMES)
CAL_SIZE = SET_ID_ADDRESS + 1 - CAL_BASE


class Cmd(enum.IntEnum):
    """Command codes (the subset the ECU implements, plus GET_COMM_MODE_INFO for tools)."""

    CONNECT = 0xFF
    DISCONNECT = 0xFE
    GET_STATUS = 0xFD
    SYNCH = 0xFC
    GET_COMM_MODE_INFO = 0xFB
    SET_MTA = 0xF6
    UPLOAD = 0xF5
    SHORT_UPLOAD = 0xF4
    DOWNLOAD = 0xF0
    SHORT_DOWNLOAD = 0xED


class Err(enum.IntEnum):
    """Standard XCP error codes (payload byte 1 of an ERR packet)."""

    ERR_CMD_SYNCH = 0x00
    ERR_CMD_BUSY = 0x10
    ERR_CMD_UNKNOWN = 0x20
    ERR_CMD_SYNTAX = 0x21
    ERR_OUT_OF_RANGE = 0x22
    ERR_WRITE_PROTECTED = 0x23
    ERR_ACCESS_DENIED = 0x24
    ERR_GENERIC = 0x31
    ERR_RESOURCE_TEMPORARY_NOT_ACCESSIBLE = 0x33


#: CONNECT response RESOURCE byte: calibration/paging available (bit 0).
RESOURCE_CAL_PAG = 0x01
#: COMM_MODE_BASIC: Intel byte order (bit 0 = 0), byte granularity (bits 1-2 = 0), slave block
#: mode for UPLOAD (bit 6).
COMM_MODE_BASIC = 0x40
#: GET_STATUS SESSION_STATUS bit set while a calibration write is not yet applied by cal_set_id.
SESSION_STORE_CAL_REQ = 0x01


def to_raw(value: float) -> int:
    """A physical θ value as the ULONG the ECU stores."""
    return round(float(value) / RAW_SCALE)


def to_phys(raw: int) -> float:
    return raw * RAW_SCALE


def error_name(code: int) -> str:
    try:
        return Err(code).name
    except ValueError:
        return f"0x{code:02X}"


class XcpSetTracker:
    """Follows an XCP master's calibration writes in a bus log (commands and the slave's answers)
    and yields the parameter sets the ECU applied, so a replayed XCP lap knows its θ as a
    replayed DBC lap does. Uses the memory map above (the packaged A2L's).

    Answers are paired with commands in order (XCP is strictly request / response, but a log
    written by the master may show a command before the answer to the previous one)."""

    def __init__(self) -> None:
        import collections
        import struct

        self._unpack = struct.unpack_from
        self.page: dict[int, int] = {}  # address → byte, as acknowledged by the slave
        self._mta = 0
        #: per command awaiting its answer(s): (answer frames expected, write (address, data))
        self._pending: collections.deque[list] = collections.deque()
        self.sets: dict[int, dict[str, float]] = {}  # set id → physical θ by name

    def feed(self, arbitration_id: int, data: bytes) -> int | None:
        """One frame; returns the set id when this frame completed an applied set."""
        if arbitration_id == CAN_ID_MASTER and data:
            self._command(data)
            return None
        if arbitration_id != CAN_ID_SLAVE or not data or not self._pending:
            return None
        entry = self._pending[0]
        entry[0] -= 1
        if entry[0] <= 0 or data[0] != PID_RES:
            self._pending.popleft()
        write = entry[1]
        if write is None or data[0] != PID_RES:
            return None  # not a write, or refused: the ECU changed nothing
        address, payload = write
        for i, byte in enumerate(payload):
            self.page[address + i] = byte
        if not address <= SET_ID_ADDRESS < address + len(payload):
            return None
        set_id = self.page[SET_ID_ADDRESS]
        self.sets[set_id] = {
            n: to_phys(int.from_bytes(bytes(self.page.get(a + i, 0) for i in range(PARAM_SIZE)),
                                      "little"))
            for n, a in PARAM_ADDRESSES.items()
        }
        return set_id

    def _command(self, data: bytes) -> None:
        cmd, answers, write = data[0], 1, None
        n = data[1] if len(data) > 1 else 0
        if cmd == Cmd.SET_MTA and len(data) >= 8:
            self._mta = self._unpack("<I", data, 4)[0]
        elif cmd == Cmd.DOWNLOAD and len(data) >= 2 + n:
            write = (self._mta, bytes(data[2:2 + n]))
            self._mta += n
        elif cmd == Cmd.SHORT_DOWNLOAD and len(data) >= 8 + n:
            address = self._unpack("<I", data, 4)[0]
            write, self._mta = (address, bytes(data[8:8 + n])), address + n
        elif cmd == Cmd.SHORT_UPLOAD and len(data) >= 8:
            self._mta = self._unpack("<I", data, 4)[0] + n
        elif cmd == Cmd.UPLOAD:
            answers = max(1, -(-n // (MAX_CTO - 1)))  # block mode beyond MAX_CTO - 1 bytes
            self._mta += n
        self._pending.append([answers, write])
