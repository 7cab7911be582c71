"""Writing the six controller parameters θ over CAN: frames, reassembly on the ECU, the set CRC.

Six 22-bit values (1e-6 resolution over [0, 4]) do not fit one classic frame with set id, counter
and CRC, so a set travels as PARAM_SET_A (k_p, k_i), PARAM_SET_B (k_d, k_psi), PARAM_SET_C (t_d,
t_out), in that order, each carrying the set id. PARAM_SET_C completes the set. The ECU answers
each completed or broken set with PARAM_ACK whose ``set_crc`` (:func:`set_crc`) covers the set id
and the six raw values it applied, so the tool verifies the echo bit for bit.

Set id 0 is reserved for the ECU's built-in safe set; tools write ids 1..255.
"""

from __future__ import annotations

import math
import numbers
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import can

from dbc.codec import Codec, EncodeError, SignalValue
from dbc.database import AckStatus, NackReason, message
from dbc.theta import SAFE_THETA_NORMALISED, THETA_NAMES, to_physical

#: The frames of a set in sending order and the parameters each carries.
PARAM_FRAMES: tuple[tuple[str, tuple[str, str]], ...] = (
    ("PARAM_SET_A", ("k_p", "k_i")),
    ("PARAM_SET_B", ("k_d", "k_psi")),
    ("PARAM_SET_C", ("t_d", "t_out")),
)
SAFE_SET_ID = 0
#: PARAM_SET_B and _C must arrive within this time after PARAM_SET_A of the same set; a set still
#: incomplete then is answered REJECTED TIMEOUT. The tool's PARAM_ACK wait is derived from it
#: (``hil_bridge.client.ACK_TIMEOUT_S``) so that it sees that answer.
ASSEMBLY_TIMEOUT_S = 0.5


def _signal(name: str):
    for frame_name, params in PARAM_FRAMES:
        if name in params:
            return message(frame_name).get_signal_by_name(name)
    raise KeyError(name)


def param_limits(name: str) -> tuple[float, float]:
    """Physical [min, max] of a parameter as the DBC defines it."""
    sig = _signal(name)
    return float(sig.minimum), float(sig.maximum)


def _raw(name: str, value: float) -> int:
    return round(float(value) / _signal(name).scale)


def quantise(theta: Sequence[float]) -> tuple[float, ...]:
    """θ as the ECU will decode it: each value rounded to the DBC resolution (1e-6)."""
    _check_theta(theta)
    return tuple(_raw(n, v) * _signal(n).scale for n, v in zip(THETA_NAMES, theta))


def safe_theta() -> tuple[float, ...]:
    """:data:`~dbc.theta.SAFE_THETA_NORMALISED` in physical units, quantised to the DBC."""
    return quantise(to_physical(SAFE_THETA_NORMALISED).tolist())


def set_crc(set_id: int, theta: Sequence[float]) -> int:
    """CRC-32 (zlib) over the set id byte and the six raw values, 3 bytes little-endian each."""
    _check_theta(theta)
    data = bytearray([set_id & 0xFF])
    for name, value in zip(THETA_NAMES, theta):
        data += _raw(name, value).to_bytes(3, "little")
    return zlib.crc32(bytes(data))


def _check_theta(theta: Sequence[float]) -> None:
    if len(theta) != len(THETA_NAMES):
        raise EncodeError(f"θ needs {len(THETA_NAMES)} values ({', '.join(THETA_NAMES)})")
    for name, value in zip(THETA_NAMES, theta):
        lo, hi = param_limits(name)
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
        if not (ok and math.isfinite(value) and lo <= float(value) <= hi):
            raise EncodeError(f"{name} = {value!r} is outside the DBC range [{lo:g}, {hi:g}]")


def param_set_frames(
    codec: Codec, theta: Sequence[float], set_id: int, *, timestamp: float = 0.0
) -> list[can.Message]:
    """The three frames that write θ (physical units) as set ``set_id`` (1..255), in order."""
    if not isinstance(set_id, int) or not 1 <= set_id <= 255:
        raise EncodeError(f"set id must be 1..255 (0 is the ECU's safe set), got {set_id!r}")
    _check_theta(theta)
    values = dict(zip(THETA_NAMES, (float(v) for v in theta)))
    return [
        codec.encode(
            frame_name,
            {"set_id": set_id, **{p: values[p] for p in params}},
            timestamp=timestamp,
        )
        for frame_name, params in PARAM_FRAMES
    ]


def ack_signals(set_id: int, theta: Sequence[float] | None, reason: int) -> dict[str, int]:
    """PARAM_ACK values for a set: ACCEPTED if ``reason`` is NONE, else REJECTED with it.
    ``theta`` is the set as applied/received (None if the values never all arrived)."""
    status = AckStatus.ACCEPTED if reason == NackReason.NONE else AckStatus.REJECTED
    crc = set_crc(set_id, theta) if theta is not None and _in_range(theta) else 0
    return {"status": int(status), "set_id": set_id, "reason": int(reason), "set_crc": crc}


def _in_range(theta: Sequence[float]) -> bool:
    try:
        _check_theta(theta)
    except EncodeError:
        return False
    return True


@dataclass(frozen=True)
class AssembledSet:
    """What the ECU's reassembler concluded about one set.

    ``reason`` is ``NackReason.NONE`` for a complete, valid set (``theta`` holds the six values in
    :data:`THETA_NAMES` order); otherwise the reason to send in a REJECTED PARAM_ACK.
    """

    set_id: int
    theta: tuple[float, ...] | None
    reason: int

    @property
    def accepted(self) -> bool:
        return self.reason == NackReason.NONE

    def ack_signals(self) -> dict[str, int]:
        """The PARAM_ACK signal values answering this set."""
        return ack_signals(self.set_id, self.theta, self.reason)


class ParamSetAssembler:
    """ECU side: feed decoded PARAM_SET_* frames; yields an :class:`AssembledSet` when a set
    completes or breaks (out of order, mixed set ids, timeout, out of range, reserved id).

    A broken set is answered once: its remaining frames are ignored until the next
    PARAM_SET_A. It does not know whether a lap is running; the ECU answers LAP_ACTIVE itself.
    It has no clock: an ECU calls :meth:`expire` (by :attr:`deadline`) so that a set whose last
    frames never come is answered too; a log replay need not.
    """

    def __init__(self, timeout_s: float = ASSEMBLY_TIMEOUT_S) -> None:
        self.timeout_s = timeout_s
        self._set_id: int | None = None
        self._failed_id: int | None = None
        self._started_at = 0.0
        self._next = 0
        self._values: dict[str, float] = {}

    def feed(
        self, name: str, signals: dict[str, SignalValue], timestamp: float
    ) -> AssembledSet | None:
        """Take one decoded frame; return a verdict when the set is complete or broken,
        None while it is still being assembled or the frame is not a PARAM_SET_* frame."""
        index = next((i for i, (n, _) in enumerate(PARAM_FRAMES) if n == name), None)
        if index is None:
            return None
        set_id = int(signals["set_id"])
        if index == 0:
            self._reset()
            self._set_id = set_id
            self._started_at = timestamp
        elif self._set_id is None and set_id == self._failed_id:
            return None  # rest of a set already rejected
        elif self._set_id is None or index != self._next or set_id != self._set_id:
            return self._fail(set_id, NackReason.INCOMPLETE)
        elif self._expired(timestamp):
            return self._fail(set_id, NackReason.TIMEOUT)
        for param in PARAM_FRAMES[index][1]:
            self._values[param] = float(signals[param])
        self._next = index + 1
        if self._next < len(PARAM_FRAMES):
            return None
        theta = tuple(self._values[p] for p in THETA_NAMES)
        self._reset()
        if set_id == SAFE_SET_ID:
            return AssembledSet(set_id, theta, NackReason.RESERVED_SET_ID)
        if not _in_range(theta):
            return AssembledSet(set_id, theta, NackReason.OUT_OF_RANGE)
        return AssembledSet(set_id, theta, NackReason.NONE)

    @property
    def deadline(self) -> float | None:
        """When the set being assembled times out (None: no set open)."""
        return None if self._set_id is None else self._started_at + self.timeout_s

    def expire(self, now: float) -> AssembledSet | None:
        """The TIMEOUT verdict for a set still incomplete after its window (its last frames were
        lost), answered once like any broken set; None while no open set has expired."""
        if self._set_id is None or not self._expired(now):
            return None
        return self._fail(self._set_id, NackReason.TIMEOUT)

    def _expired(self, now: float) -> bool:
        return now - self._started_at > self.timeout_s

    def _fail(self, set_id: int, reason: int) -> AssembledSet:
        self._reset()
        self._failed_id = set_id
        return AssembledSet(set_id, None, reason)

    def _reset(self) -> None:
        self._set_id = None
        self._failed_id = None
        self._next = 0
        self._values = {}
