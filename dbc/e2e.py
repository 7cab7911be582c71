"""AUTOSAR E2E profile-2-style protection of one frame: CRC-8H2F in byte 0, 4-bit counter in
the low nibble of byte 1.

The CRC (polynomial 0x2F, init 0xFF, xor-out 0xFF) runs over bytes 1..DLC-1 followed by the
message's data id (one byte, DBC attribute ``E2E_DataID``; profile 2's DataIDList holds this same
id for all 16 counter values) — exactly what cantools' ``cantools.autosar`` profile-2 helper
computes, so any cantools user can verify our frames (``tests/test_dbc.py`` checks the two agree).
It is computed here from a 256-entry table: the helper's bit-by-bit loop in pure Python was a
third of the simulated ECU's time holding the GIL, which the console's UI thread then waited for.
The data ids per message are:

==============  =========  ============
message         CAN id     E2E data id
==============  =========  ============
ECU_FAULT       0x080      17
LAP_CMD         0x100      34
LAP_STATUS      0x108      51
TELEM_TRACKING  0x110      68
TELEM_STEER     0x111      85
TELEM_PROGRESS  0x112      102
PARAM_SET_A     0x200      119
PARAM_SET_B     0x201      136
PARAM_SET_C     0x202      153
PARAM_ACK       0x208      170
HB_TOOL         0x300      187
HB_ECU          0x301      204
==============  =========  ============

(The table is checked against the DBC by ``tests/test_dbc.py``.)
"""

from __future__ import annotations

import enum

from dbc.database import COUNTER_MODULO

_POLY, _INIT, _XOR_OUT = 0x2F, 0xFF, 0xFF  # CRC-8H2F (AUTOSAR), not reflected


def _table() -> tuple[int, ...]:
    out = []
    for byte in range(256):
        reg = byte
        for _ in range(8):
            reg = ((reg << 1) ^ _POLY) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
        out.append(reg)
    return tuple(out)


_TABLE = _table()


def crc(payload: bytes | bytearray, data_id: int) -> int:
    """The E2E CRC of a frame payload (byte 0 is ignored: it is where the CRC goes)."""
    if len(payload) < 2:
        raise ValueError("an E2E-protected frame needs at least 2 bytes")
    table, reg = _TABLE, _INIT
    for byte in payload[1:]:
        reg = table[reg ^ byte]
    return table[reg ^ (data_id & 0xFF)] ^ _XOR_OUT


def protect(payload: bytes | bytearray, data_id: int) -> bytes:
    """The payload with its CRC written into byte 0."""
    out = bytearray(payload)
    out[0] = crc(out, data_id)
    return bytes(out)


def crc_ok(payload: bytes | bytearray, data_id: int) -> bool:
    """True if byte 0 holds the right CRC for the rest of the payload."""
    return len(payload) >= 2 and payload[0] == crc(payload, data_id)


def counter_of(payload: bytes | bytearray) -> int:
    """The 4-bit rolling counter of a protected payload."""
    return payload[1] & 0x0F


class CounterCheck(enum.Enum):
    """How a received counter relates to the previous one of the same message."""

    FIRST = "first"  # nothing received before: accept and synchronise
    OK = "ok"  # previous + 1
    DUPLICATE = "duplicate"  # same as previous: a repeated frame
    JUMP = "jump"  # previous + k, k > 1: k - 1 frames were lost


def check_counter(previous: int | None, current: int) -> tuple[CounterCheck, int]:
    """Classify ``current`` against ``previous``; also return how many frames were lost."""
    if previous is None:
        return CounterCheck.FIRST, 0
    step = (current - previous) % COUNTER_MODULO
    if step == 1:
        return CounterCheck.OK, 0
    if step == 0:
        return CounterCheck.DUPLICATE, 0
    return CounterCheck.JUMP, step - 1
