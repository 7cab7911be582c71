"""The CAN database, loaded once, and the facts derived from it (enums, cycle times, bus load).

``hil_tuner.dbc`` is the single source of truth for every frame on the bus; this module only
reads it. The enums below are built from the DBC's value tables, so a code and its name can never
disagree between the ECU, the bridge and a DBC-aware tool reading a capture.

Bus load (500 kbit/s, classic CAN, 11-bit ids, worst-case bit stuffing): a frame with DLC n is
``47 + 8n`` bits plus at most ``(34 + 8n - 1) // 4`` stuff bits, i.e. 135 bits for 8 bytes.
At the 100 Hz controller rate the three telemetry frames are 40.5 kbit/s; LAP_STATUS, HB_TOOL and
HB_ECU at 10 Hz add 3.05 kbit/s; event frames budgeted at 10 frames/s each add 7.7 kbit/s:
51.25 kbit/s = 10.25 % of the bus (limit 30 %). :func:`bus_load` recomputes this from the file.
"""

from __future__ import annotations

import enum
from functools import lru_cache
from importlib import resources
from pathlib import Path

import cantools
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage

DBC_FILE = "hil_tuner.dbc"

#: Signals every frame carries for E2E protection; the codec fills them, callers never do.
CRC_SIGNAL = "e2e_crc"
COUNTER_SIGNAL = "e2e_counter"
E2E_SIGNALS = (CRC_SIGNAL, COUNTER_SIGNAL)
COUNTER_MODULO = 16

#: Worst-case rate assumed for messages without a cycle time (sent on events), frames/s.
EVENT_RATE_HZ = 10.0


def dbc_path() -> Path:
    """Path of the shipped DBC (package data, so it works installed as well as from the tree)."""
    return Path(str(resources.files("dbc").joinpath(DBC_FILE)))


@lru_cache(maxsize=1)
def load_database() -> Database:
    """The parsed database; parsed once per process (cantools parsing costs ~50 ms)."""
    return cantools.database.load_file(str(dbc_path()), strict=True)


def message(name: str) -> DbcMessage:
    """The DBC message called ``name``; KeyError with the known names otherwise."""
    try:
        return load_database().get_message_by_name(name)
    except KeyError:
        known = ", ".join(sorted(m.name for m in load_database().messages))
        raise KeyError(f"no message {name!r} in {DBC_FILE}; known: {known}") from None


def data_id(msg: DbcMessage) -> int:
    """The E2E data id of a message (DBC attribute ``E2E_DataID``), mixed into its CRC."""
    return int(msg.dbc.attributes["E2E_DataID"].value)


def cycle_time_s(name: str) -> float | None:
    """Cycle time of a cyclic message in seconds (``GenMsgCycleTime``), None if event-driven."""
    ms = message(name).cycle_time
    return ms / 1000.0 if ms else None


def bitrate() -> int:
    """Nominal bit rate of the bus, bit/s (network attribute ``Baudrate``)."""
    return int(load_database().dbc.attributes["Baudrate"].value)


def frame_bits_worst_case(dlc: int) -> int:
    """Bits on the wire of a classic 11-bit data frame incl. worst-case stuffing and IFS."""
    stuffable = 34 + 8 * dlc  # SOF .. end of CRC sequence
    return 47 + 8 * dlc + (stuffable - 1) // 4


def bus_load() -> float:
    """Worst-case bus load (fraction of the bit rate) of all messages of the DBC together."""
    bits_per_s = 0.0
    for msg in load_database().messages:
        rate = 1000.0 / msg.cycle_time if msg.cycle_time else EVENT_RATE_HZ
        bits_per_s += rate * frame_bits_worst_case(msg.length)
    return bits_per_s / bitrate()


def _choices_enum(enum_name: str, message_name: str, signal_name: str) -> type[enum.IntEnum]:
    choices = message(message_name).get_signal_by_name(signal_name).choices or {}
    return enum.IntEnum(enum_name, {str(name): int(value) for value, name in choices.items()})


LapCommand = _choices_enum("LapCommand", "LAP_CMD", "command")
AbortReason = _choices_enum("AbortReason", "LAP_CMD", "reason")
LapState = _choices_enum("LapState", "LAP_STATUS", "state")
LapReason = _choices_enum("LapReason", "LAP_STATUS", "reason")
AckStatus = _choices_enum("AckStatus", "PARAM_ACK", "status")
NackReason = _choices_enum("NackReason", "PARAM_ACK", "reason")
EcuMode = _choices_enum("EcuMode", "HB_ECU", "mode")
FaultCode = _choices_enum("FaultCode", "ECU_FAULT", "fault_code")
