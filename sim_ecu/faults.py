"""Fault injection for the simulated ECU: what a flaky car, bus or ECU does to the bridge.

Tests of the bridge (and of the ECU itself) need the failures a real bus shows — lost, repeated,
reordered and corrupted telemetry, a node that goes silent, a refused or unanswered parameter set,
error frames — on demand and reproducibly. :class:`FaultInjection` says which; the ECU applies it
*after* the codec built a frame, so the receiver sees exactly what a real fault would produce
(a counter jump, a duplicate counter, a bad CRC, ...).

Frames from the tool can be lost too (``lost_tool_frames``): the ECU never sees them, as if the
bus had dropped them, so the tool's handling of a lost LAP_CMD or PARAM_SET_* frame can be tested.

Telemetry faults pick samples (by the ECU's sample counter k of a lap) with a
:class:`SampleSelection`: every n-th sample, listed samples, or a seeded random share. The random
picks depend only on ``FaultInjection.seed``, the fault and the lap number, never on timing.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from dbc.lap_contract import TELEMETRY_MESSAGES

#: The messages the tool sends (the DBC's TOOL node): what ``lost_tool_frames`` can name.
TOOL_MESSAGES = ("LAP_CMD", "PARAM_SET_A", "PARAM_SET_B", "PARAM_SET_C", "HB_TOOL")


@dataclass(frozen=True)
class SampleSelection:
    """Which samples of a lap a fault hits, and which of their telemetry frames.

    ``every=n`` hits the n-th, 2n-th, … sample (k = n−1, 2n−1, …); ``at`` lists sample counters;
    ``rate`` hits a seeded random share of the samples. The union of the three is used.
    """

    every: int = 0
    at: frozenset[int] = frozenset()
    rate: float = 0.0
    messages: tuple[str, ...] = TELEMETRY_MESSAGES

    def __post_init__(self) -> None:
        object.__setattr__(self, "at", frozenset(int(k) for k in self.at))
        object.__setattr__(self, "messages", tuple(self.messages))
        if self.every < 0:
            raise ValueError(f"every must be >= 0, got {self.every}")
        if not 0.0 <= self.rate <= 1.0:
            raise ValueError(f"rate must be in [0, 1], got {self.rate}")
        unknown = sorted(set(self.messages) - set(TELEMETRY_MESSAGES))
        if unknown:
            raise ValueError(
                f"not telemetry messages: {', '.join(unknown)} (known: {', '.join(TELEMETRY_MESSAGES)})"
            )

    @property
    def active(self) -> bool:
        return bool(self.every or self.at or self.rate) and bool(self.messages)

    def resolve(self, rng: np.random.Generator, n_samples: int) -> frozenset[int]:
        """The sample counters hit in a lap of at most ``n_samples`` samples."""
        hit = set(self.at)
        if self.every:
            hit.update(range(self.every - 1, n_samples, self.every))
        if self.rate:
            hit.update(np.flatnonzero(rng.random(n_samples) < self.rate).tolist())
        return frozenset(hit)


NO_SAMPLES = SampleSelection()


def _selection(value: SampleSelection | Iterable[int] | None) -> SampleSelection:
    if value is None:
        return NO_SAMPLES
    if isinstance(value, SampleSelection):
        return value
    return SampleSelection(at=frozenset(value))


@dataclass(frozen=True)
class FaultInjection:
    """Faults the simulated ECU injects (all off by default). Deterministic for a given seed.

    Telemetry (per lap, by sample counter; a plain list of counters is accepted too):
      ``drop`` — frames are built (the E2E counter advances) but not sent: counter jumps;
      ``duplicate`` — frames are sent twice: duplicate counters;
      ``reorder`` — sample k's frames are sent after those of sample k+1 (neighbours swapped);
      ``corrupt`` — one seeded data bit is flipped after the CRC was computed: bad CRC;
      ``error_frames`` — an error frame is sent after the sample's telemetry.
    Node:
      ``silent_from`` — from sample k of a lap on, the ECU sends nothing at all any more
      (telemetry, status, heartbeats, acks), like a node that died;
      ``nack_sets`` — the next n complete parameter sets are REJECTED with reason INTERNAL;
      ``unanswered_sets`` — the next n complete sets get no PARAM_ACK at all (tool times out);
      ``wrong_crc_sets`` — the next n accepted sets are acked with a wrong set_crc.
    Tool frames:
      ``lost_tool_frames`` — (message, n) pairs: the n-th (0-based) frame of that tool message
      the ECU receives is lost on the bus (never decoded, so the next one shows a counter jump);
      e.g. ``("LAP_CMD", 1)`` is the first START after an ARM, ``("PARAM_SET_C", 0)`` the
      first set's last frame.
    """

    seed: int = 0
    drop: SampleSelection = NO_SAMPLES
    duplicate: SampleSelection = NO_SAMPLES
    reorder: SampleSelection = NO_SAMPLES
    corrupt: SampleSelection = NO_SAMPLES
    error_frames: SampleSelection = NO_SAMPLES
    silent_from: int | None = None
    nack_sets: int = 0
    unanswered_sets: int = 0
    wrong_crc_sets: int = 0
    lost_tool_frames: frozenset[tuple[str, int]] = frozenset()

    def __post_init__(self) -> None:
        lost = frozenset((str(name), int(n)) for name, n in self.lost_tool_frames)
        object.__setattr__(self, "lost_tool_frames", lost)
        for name, n in lost:
            if name not in TOOL_MESSAGES or n < 0:
                raise ValueError(f"lost_tool_frames: ({name!r}, {n}) is not (tool message, n >= 0)"
                                 f" (tool messages: {', '.join(TOOL_MESSAGES)})")
        for name in _TELEMETRY_FAULTS:
            object.__setattr__(self, name, _selection(getattr(self, name)))
        for name in ("nack_sets", "unanswered_sets", "wrong_crc_sets"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.silent_from is not None and self.silent_from < 0:
            raise ValueError(f"silent_from must be >= 0, got {self.silent_from}")

    def for_lap(self, lap_number: int, n_samples: int) -> LapFaults:
        """The concrete samples each fault hits in lap ``lap_number`` (0, 1, …)."""
        hits: dict[str, dict[str, frozenset[int]]] = {}
        for i, name in enumerate(_TELEMETRY_FAULTS):
            sel: SampleSelection = getattr(self, name)
            if not sel.active:
                continue
            rng = np.random.default_rng([self.seed, i, lap_number])
            samples = sel.resolve(rng, n_samples)
            hits[name] = {m: samples for m in sel.messages}
        return LapFaults(hits, self.silent_from, self.seed, lap_number)


_TELEMETRY_FAULTS = ("drop", "duplicate", "reorder", "corrupt", "error_frames")


@dataclass
class LapFaults:
    """The resolved telemetry faults of one lap: cheap per-frame membership tests."""

    hits: dict[str, dict[str, frozenset[int]]] = field(default_factory=dict)
    silent_from: int | None = None
    seed: int = 0
    lap_number: int = 0

    def hits_frame(self, fault: str, message: str, k: int) -> bool:
        """True if ``fault`` applies to ``message`` of sample ``k``."""
        by_msg = self.hits.get(fault)
        return by_msg is not None and k in by_msg.get(message, ())

    def hits_sample(self, fault: str, k: int) -> bool:
        """True if ``fault`` applies to any frame of sample ``k``."""
        by_msg = self.hits.get(fault)
        return by_msg is not None and any(k in s for s in by_msg.values())

    @property
    def any_telemetry(self) -> bool:
        return bool(self.hits)

    def corrupt_bit(self, message: str, k: int, dlc: int) -> int:
        """The data bit (8 … 8·dlc−1, i.e. never in the CRC byte) flipped in a corrupted frame;
        a hash of (seed, lap, message, k), so it is reproducible and independent of timing."""
        key = f"{self.seed}:{self.lap_number}:{message}:{k}".encode()
        return 8 + zlib.crc32(key) % (8 * (dlc - 1))


NO_FAULTS = FaultInjection()
