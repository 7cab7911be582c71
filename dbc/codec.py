"""The one codec over ``hil_tuner.dbc``, used by both ends of the bus (ECU and bridge).

A :class:`Codec` is per bus participant: it keeps the sender's rolling E2E counter per message
and the receiver's last counter per message, so each process (or each simulated node) owns one.

    codec = Codec()
    frame = codec.encode("LAP_CMD", {"command": LapCommand.ARM, "set_id": 7, "reason": 0})
    bus.send(frame)
    ...
    decoded = codec.decode(bus.recv())          # None if the frame was rejected
    if decoded is not None:
        name, signals = decoded                 # e.g. "LAP_STATUS", {"state": 2, ...}
    codec.stats                                 # why frames were rejected, lost frames

Decoding never raises into the caller's receive loop: anything it cannot trust is counted in
:class:`DecodeStats` under one reason and dropped. A counter jump (frames lost before this one) is
counted but the frame itself is valid and is returned; a repeated counter is a duplicate and is
dropped. Enum-valued signals are returned as plain ints (compare with the enums of
:mod:`dbc.database`, which are built from the DBC's value tables). Bus load: see
:mod:`dbc.database`.
"""

from __future__ import annotations

import math
import numbers
import struct
import threading
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import NamedTuple

import can
from cantools.database.can import Message as DbcMessage
from cantools.errors import Error as CantoolsError

from dbc import e2e
from dbc.database import (
    COUNTER_MODULO,
    COUNTER_SIGNAL,
    CRC_SIGNAL,
    E2E_SIGNALS,
    data_id,
    load_database,
    message,
)
from dbc.errors import HilTunerError

SignalValue = int | float
# what cantools/bitstruct raise on payloads they cannot decode (they share no base class)
_DECODE_ERRORS = (CantoolsError, ValueError, KeyError, IndexError, TypeError, struct.error)


class EncodeError(HilTunerError, ValueError):
    """A frame could not be built from the given values (missing, unknown or out-of-range)."""


class Decoded(NamedTuple):
    """A frame that passed every check: message name and physical signal values."""

    name: str
    signals: dict[str, SignalValue]


@dataclass
class DecodeStats:
    """Counts of what :meth:`Codec.decode` saw; every call increments exactly one of
    ``decoded`` or a rejection reason (``counter_jumps``/``lost_frames`` come on top of
    ``decoded``)."""

    decoded: int = 0
    not_data_frame: int = 0  # error, remote or CAN FD frame
    unknown_id: int = 0  # id (or extended id) not in the DBC
    wrong_dlc: int = 0
    bad_crc: int = 0
    duplicate: int = 0  # same E2E counter as the previous frame of that message
    malformed: int = 0  # cantools could not decode the (CRC-valid) payload
    counter_jumps: int = 0  # frames accepted after a gap in the counter
    lost_frames: int = 0  # sum of the gaps

    @property
    def rejected(self) -> int:
        """Frames dropped for any reason."""
        return (
            self.not_data_frame
            + self.unknown_id
            + self.wrong_dlc
            + self.bad_crc
            + self.duplicate
            + self.malformed
        )

    def as_dict(self) -> dict[str, int]:
        """Plain dict (for JSON output and logs)."""
        return asdict(self)


class Codec:
    """Encode and decode frames of the hil-tuner DBC with E2E counter and CRC."""

    def __init__(self) -> None:
        self._db = load_database()
        self._tx_counter: dict[str, int] = {}
        self._rx_counter: dict[int, int] = {}
        self._lock = threading.Lock()
        self.stats = DecodeStats()

    # -- sending ---------------------------------------------------------------------------

    def encode(
        self,
        name: str,
        signals: Mapping[str, SignalValue] | None = None,
        *,
        timestamp: float = 0.0,
    ) -> can.Message:
        """A ready-to-send frame of message ``name`` from physical values of all its signals
        except ``e2e_crc``/``e2e_counter``, which are filled here (counter advances per message).

        Raises :class:`EncodeError` (a ValueError) naming the problem for a missing, unknown,
        non-finite or out-of-range value; the counter does not advance then.
        """
        try:
            msg = message(name)
        except KeyError as exc:
            raise EncodeError(exc.args[0]) from None
        values = dict(signals or {})
        self._check_values(msg, values)
        values = {
            k: int(v) if isinstance(v, numbers.Integral) else float(v) for k, v in values.items()
        }
        with self._lock:
            counter = self._tx_counter.get(name, -1) + 1
            counter %= COUNTER_MODULO
            values[COUNTER_SIGNAL] = counter
            values[CRC_SIGNAL] = 0
            try:
                payload = msg.encode(values, scaling=True, padding=False, strict=True)
            except (CantoolsError, ValueError, OverflowError, TypeError) as exc:
                raise EncodeError(f"{name}: {exc}") from None
            self._tx_counter[name] = counter
        return can.Message(
            arbitration_id=msg.frame_id,
            is_extended_id=False,
            data=e2e.protect(payload, data_id(msg)),
            timestamp=timestamp,
        )

    @staticmethod
    def _check_values(msg: DbcMessage, values: dict[str, SignalValue]) -> None:
        own = sorted(set(values) & set(E2E_SIGNALS))
        if own:
            raise EncodeError(f"{msg.name}: {', '.join(own)} are filled by the codec")
        names = {s.name for s in msg.signals} - set(E2E_SIGNALS)
        missing = sorted(names - set(values))
        unknown = sorted(set(values) - names)
        if missing or unknown:
            parts = []
            if missing:
                parts.append(f"missing {', '.join(missing)}")
            if unknown:
                parts.append(f"unknown {', '.join(unknown)}")
            raise EncodeError(
                f"{msg.name}: {'; '.join(parts)} (signals: {', '.join(sorted(names))})"
            )
        for key, value in values.items():
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise EncodeError(f"{msg.name}.{key}: expected a number, got {value!r}")
            if not math.isfinite(value):
                raise EncodeError(f"{msg.name}.{key}: value must be finite, got {value!r}")

    # -- receiving -------------------------------------------------------------------------

    def decode(self, frame: can.Message) -> Decoded | None:
        """The message name and physical signal values of ``frame``, or None (reason counted
        in :attr:`stats`). Never raises for any frame content."""
        stats = self.stats
        with self._lock:
            if frame.is_error_frame or frame.is_remote_frame or frame.is_fd:
                stats.not_data_frame += 1
                return None
            if frame.is_extended_id:
                stats.unknown_id += 1
                return None
            try:
                msg = self._db.get_message_by_frame_id(frame.arbitration_id)
            except KeyError:
                stats.unknown_id += 1
                return None
            payload = bytes(frame.data)
            if len(payload) != msg.length or frame.dlc != msg.length:
                stats.wrong_dlc += 1
                return None
            if not e2e.crc_ok(payload, data_id(msg)):
                stats.bad_crc += 1
                return None
            counter = e2e.counter_of(payload)
            check, lost = e2e.check_counter(self._rx_counter.get(msg.frame_id), counter)
            if check is e2e.CounterCheck.DUPLICATE:
                stats.duplicate += 1
                return None
            try:
                values = msg.decode(payload, decode_choices=False, scaling=True)
            except _DECODE_ERRORS:
                stats.malformed += 1
                return None
            self._rx_counter[msg.frame_id] = counter
            if check is e2e.CounterCheck.JUMP:
                stats.counter_jumps += 1
                stats.lost_frames += lost
            stats.decoded += 1
        signals = {k: v for k, v in values.items() if k not in E2E_SIGNALS}
        return Decoded(msg.name, signals)  # type: ignore[arg-type]

    def reset_receiver(self) -> None:
        """Forget the last received counters (e.g. after the other node restarted)."""
        with self._lock:
            self._rx_counter.clear()
