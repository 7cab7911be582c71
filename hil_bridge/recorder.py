"""The lap recorder: decoded telemetry frames of one lap in, the scored :class:`LapResult` out.

Pure (no bus, no asyncio, no clock of its own), so one implementation serves the live client and
offline replay (MCAP/BLF/ASC frames decoded by the same codec). A sample k of a lap travels in
three frames (TELEM_TRACKING: e_y, e_ψ; TELEM_STEER: δ; TELEM_PROGRESS: progress, speed), each
carrying the ECU's 16-bit ``sample_counter``. The recorder

- assembles samples by the *unwrapped* counter (the ECU's counter, not arrival times, is the time
  base; it wraps at 65536 = 655 s of driving), whatever order the frames arrive in;
- counts what went wrong: lost samples (gaps and samples with a missing part), duplicated parts,
  out-of-order arrivals, frames outside the lap's counter window ("stray": before its start,
  beyond ``max_samples``, or more than ``max_jump`` samples ahead of the newest sample — one
  CRC-valid frame with a wild counter must not grow the lap to millions of samples);
- watches for the deviation limits itself (|e_y| > 3 m or |e_ψ| > 0.12 rad, the one check
  :func:`dbc.lap_contract.limit_crossed`): the bridge must not depend on the ECU's status frame
  to know a lap failed;
- scores a completed lap with the one cost function, :func:`tuner.objective.cost_terms`, over the
  ordered complete samples 0 … N−1. A lap that lost more than ``max_lost`` samples is "invalid":
  it is reported with its statistics but gets no J, so the model never learns from a lap whose
  J is not the J the car drove. Failed laps get no J of their own either (the session applies
  the failure cost); their samples are still returned for plots.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, NamedTuple

import numpy as np

from dbc import DecodeStats, LapReason
from dbc.lap_contract import (
    DT,
    FAIL_E_PSI,
    FAIL_E_Y,
    LIMIT_UNITS,
    PROGRESS,
    SAMPLE_COUNTER_MODULO,
    STEER,
    TRACKING,
    limit_crossed,
)
from tuner.objective import DEFAULT_WEIGHTS, cost_terms

#: Every status a lap result can have.
LAP_STATUSES = ("completed", "failed", "aborted", "invalid", "timeout", "error")

#: Longest lap the recorder takes by default, in samples (an hour at 100 Hz); the live client
#: narrows it to the lap's timeout.
MAX_LAP_SAMPLES = 360_000
#: Furthest a sample may lie ahead of the newest one, in samples: 2 s. A longer gap is ECU
#: silence, which ends the lap on the live bridge (``client.ECU_SILENCE_S``) anyway.
MAX_JUMP_SAMPLES = 200

# lap_time is sent with 1 ms resolution and lies in [(N−1)·dt, N·dt] for N samples: the lower
# bound on N derived from it needs that much slack (in samples).
_LAP_TIME_SLACK = 0.06


@dataclass(frozen=True)
class Sample:
    """One complete controller sample, as the ECU streamed it."""

    k: int
    e_y: float
    e_psi: float
    delta: float
    progress: float
    speed: float
    timestamp: float  # arrival of its last frame (receive clock), for live views only


class LimitCrossing(NamedTuple):
    """The first sample of a lap beyond a deviation limit, as the bridge saw it."""

    k: int
    e_y: float
    e_psi: float
    limit: str  # "e_y" or "e_psi": which limit it crossed (dbc.lap_contract.limit_crossed)

    def reason(self, *, aborted: bool = False) -> str:
        """The failed lap's reason, e.g. ``DEVIATION_LIMIT (bridge: |e_psi| = 0.130 rad at k =
        12)``; ``aborted``: the bridge had to abort it (TOOL_SAFETY)."""
        value = self.e_y if self.limit == "e_y" else self.e_psi
        tail = "; no FAILED status from the ECU, lap aborted" if aborted else ""
        return (f"DEVIATION_LIMIT (bridge: |{self.limit}| = {abs(value):.3f} "
                f"{LIMIT_UNITS[self.limit]} at k = {self.k}{tail})")


@dataclass(frozen=True)
class FrameStats:
    """What the recorder (sample level) and the codec (frame level, this lap only) saw."""

    telemetry_frames: int = 0  # telemetry frames fed to the recorder
    lost_samples: int = 0  # samples in 0 … N−1 missing or missing a part
    duplicated: int = 0  # a part of a sample received again (other E2E counter)
    out_of_order: int = 0  # a frame older than one already received of its message
    stray: int = 0  # sample counter outside the lap's window (before start, too far ahead)
    crc_errors: int = 0  # codec: frames dropped for a bad E2E CRC
    counter_jumps: int = 0  # codec: E2E counter gaps (frames lost on the bus)
    lost_frames: int = 0  # codec: sum of those gaps
    duplicate_frames: int = 0  # codec: repeated frames (same E2E counter), dropped
    rejected_frames: int = 0  # codec: all frames it dropped, any reason

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


def decode_stats_delta(before: DecodeStats, after: DecodeStats) -> DecodeStats:
    """What a codec counted between two snapshots (e.g. the start and end of a lap)."""
    return DecodeStats(
        **{f.name: getattr(after, f.name) - getattr(before, f.name) for f in fields(DecodeStats)}
    )


@dataclass(frozen=True)
class LapResult:
    """The outcome of one lap: status, J and its terms (completed laps only), stats, samples."""

    status: str  # one of LAP_STATUSES
    reason: str | None  # why it is not completed (ECU reason name or the bridge's words)
    set_id: int | None
    theta: tuple[float, ...] | None  # normalised θ the lap ran with
    theta_physical: tuple[float, ...] | None  # as applied by the ECU (quantised)
    cost: float | None
    e_y_rms: float | None
    e_psi_rms: float | None
    ddelta_rms: float | None
    lap_time: float | None  # s, from the ECU's LAP_STATUS
    n_samples: int  # complete samples recorded (the arrays' length)
    max_abs_e_y: float | None  # over every e_y received, incl. a failing sample
    max_abs_e_psi: float | None  # over every e_psi received, likewise
    stats: FrameStats
    k: np.ndarray
    e_y: np.ndarray
    e_psi: np.ndarray
    delta: np.ndarray
    progress: np.ndarray
    speed: np.ndarray

    @property
    def completed(self) -> bool:
        return self.status == "completed"

    def summary(self) -> dict[str, Any]:
        """JSON-ready dict without the sample arrays (CLI output, MCAP lap_end event)."""
        return {
            "status": self.status,
            "completed": self.completed,
            "reason": self.reason,
            "cost": self.cost,
            "e_y_rms": self.e_y_rms,
            "e_psi_rms": self.e_psi_rms,
            "ddelta_rms": self.ddelta_rms,
            "lap_time": self.lap_time,
            "max_abs_e_y": self.max_abs_e_y,
            "max_abs_e_psi": self.max_abs_e_psi,
            "n_samples": self.n_samples,
            "set_id": self.set_id,
            "theta": list(self.theta) if self.theta is not None else None,
            "theta_physical": list(self.theta_physical) if self.theta_physical is not None else None,
            "stats": self.stats.as_dict(),
        }



def _peak(peak: float | None, value: float) -> float:
    """The running peak of |value| (None: no sample yet)."""
    a = abs(value)
    return a if peak is None or a > peak else peak

class LapRecorder:
    """Collects the telemetry of ONE lap (make a new recorder per lap)."""

    def __init__(
        self,
        *,
        set_id: int | None = None,
        theta: tuple[float, ...] | None = None,
        theta_physical: tuple[float, ...] | None = None,
        max_lost: int = 0,
        dt: float = DT,
        weights: tuple[float, float, float] = DEFAULT_WEIGHTS,
        fail_e_y: float = FAIL_E_Y,
        fail_e_psi: float = FAIL_E_PSI,
        max_samples: int = MAX_LAP_SAMPLES,
        max_jump: int = MAX_JUMP_SAMPLES,
    ) -> None:
        if max_lost < 0:
            raise ValueError("max_lost must be >= 0")
        if max_samples < 3 or max_jump < 1:
            raise ValueError("max_samples must be >= 3 and max_jump >= 1")
        self.max_samples, self.max_jump = int(max_samples), int(max_jump)
        self.set_id = set_id
        self.theta = tuple(theta) if theta is not None else None
        self.theta_physical = tuple(theta_physical) if theta_physical is not None else None
        self.max_lost = int(max_lost)
        self.dt = dt
        self.weights = weights
        self.fail_e_y, self.fail_e_psi = fail_e_y, fail_e_psi
        self._tracking: dict[int, tuple[float, float]] = {}
        self._steer: dict[int, float] = {}
        self._progress: dict[int, tuple[float, float]] = {}
        self._last_k = {TRACKING: -1, STEER: -1, PROGRESS: -1}
        self._top = -1  # highest unwrapped k seen, any message
        self._frames = self._duplicated = self._out_of_order = self._stray = 0
        self._failure: LimitCrossing | None = None
        self._max_abs_e_y: float | None = None
        self._max_abs_e_psi: float | None = None

    # -- feeding --------------------------------------------------------------------------

    def feed(self, name: str, signals: Mapping[str, float], timestamp: float) -> Sample | None:
        """Take one decoded frame; returns the sample it completed, else None. Frames of other
        messages are ignored (so a replay may feed everything it decodes)."""
        if name not in self._last_k:
            return None
        self._frames += 1
        k = self._unwrap(int(signals["sample_counter"]))
        if k < 0 or k >= self.max_samples or k > max(self._top, 0) + self.max_jump:
            self._stray += 1
            return None
        store: dict[int, Any] = (
            self._tracking if name == TRACKING else self._steer if name == STEER else self._progress
        )
        if k in store:
            self._duplicated += 1
            return None
        if k < self._last_k[name]:
            self._out_of_order += 1
        else:
            self._last_k[name] = k
        self._top = max(self._top, k)
        if name == TRACKING:
            e_y, e_psi = float(signals["e_y"]), float(signals["e_psi"])
            store[k] = (e_y, e_psi)
            self._watch(k, e_y, e_psi)
        elif name == STEER:
            store[k] = float(signals["delta"])
        else:
            store[k] = (float(signals["progress"]), float(signals["speed"]))
        return self._complete(k, timestamp)

    def _unwrap(self, counter: int) -> int:
        """The lap's sample index for a 16-bit counter: the one nearest the highest seen."""
        ref = max(self._top, 0)
        step = (counter - ref) % SAMPLE_COUNTER_MODULO
        if step >= SAMPLE_COUNTER_MODULO // 2:
            step -= SAMPLE_COUNTER_MODULO
        return ref + step

    def _watch(self, k: int, e_y: float, e_psi: float) -> None:
        self._max_abs_e_y = _peak(self._max_abs_e_y, e_y)
        self._max_abs_e_psi = _peak(self._max_abs_e_psi, e_psi)
        if self._failure is None or k < self._failure.k:
            crossed = limit_crossed(e_y, e_psi, self.fail_e_y, self.fail_e_psi)
            if crossed is not None:
                self._failure = LimitCrossing(k, e_y, e_psi, crossed)

    def _complete(self, k: int, timestamp: float) -> Sample | None:
        if k not in self._tracking or k not in self._steer or k not in self._progress:
            return None
        e_y, e_psi = self._tracking[k]
        progress, speed = self._progress[k]
        return Sample(k, e_y, e_psi, self._steer[k], progress, speed, timestamp)

    # -- state ----------------------------------------------------------------------------

    @property
    def failure(self) -> LimitCrossing | None:
        """The first sample (lowest k) beyond a deviation limit — |e_y| or |e_ψ| — or None."""
        return self._failure

    @property
    def frames(self) -> int:
        return self._frames

    def _complete_ks(self, n: int) -> list[int]:
        return [k for k in range(n) if k in self._tracking and k in self._steer and k in self._progress]

    def expected_samples(self, status: str, lap_time: float | None) -> int:
        """How many samples 0 … N−1 the lap must have: at least up to the highest received and,
        for a completed lap, at least what its lap time implies (so a lost tail is seen)."""
        n = self._top + 1
        if status == "completed" and lap_time is not None and math.isfinite(lap_time):
            n = max(n, math.ceil(lap_time / self.dt - _LAP_TIME_SLACK))
        return n

    # -- result ---------------------------------------------------------------------------

    def result(
        self,
        status: str,
        *,
        lap_time: float | None = None,
        reason: str | None = None,
        decode_stats: DecodeStats | None = None,
    ) -> LapResult:
        """The lap's result given how it ended (``status`` as the ECU or the client saw it).

        A "completed" lap becomes "failed" if a sample exceeded a deviation limit (so does one
        "aborted" with reason TOOL_SAFETY: the bridge's own abort after it saw that, as a replayed
        log shows it), and "invalid" if more than ``max_lost`` samples are missing or fewer than 3
        are complete.
        ``decode_stats`` is what the codec counted during this lap (:func:`decode_stats_delta`).
        """
        if status not in LAP_STATUSES:
            raise ValueError(f"unknown lap status {status!r}; one of {', '.join(LAP_STATUSES)}")
        if self._failure is not None:
            if status == "completed":
                status, reason = "failed", self._failure.reason()
            elif status == "aborted" and reason == LapReason.TOOL_SAFETY.name:
                status, reason = "failed", self._failure.reason(aborted=True)
        n_expected = self.expected_samples(status, lap_time)
        ks = self._complete_ks(n_expected)
        lost = n_expected - len(ks)
        if status == "completed" and lost > self.max_lost:
            status, reason = "invalid", f"{lost} samples lost (max_lost = {self.max_lost})"
        elif status == "completed" and len(ks) < 3:
            status, reason = "invalid", f"only {len(ks)} complete samples"
        arrays = self._arrays(ks)
        terms = None
        if status == "completed":
            terms = cost_terms(arrays["e_y"], arrays["e_psi"], arrays["delta"], self.dt, self.weights)
        d = decode_stats or DecodeStats()
        stats = FrameStats(
            telemetry_frames=self._frames,
            lost_samples=lost,
            duplicated=self._duplicated,
            out_of_order=self._out_of_order,
            stray=self._stray,
            crc_errors=d.bad_crc,
            counter_jumps=d.counter_jumps,
            lost_frames=d.lost_frames,
            duplicate_frames=d.duplicate,
            rejected_frames=d.rejected,
        )
        return LapResult(
            status=status,
            reason=reason,
            set_id=self.set_id,
            theta=self.theta,
            theta_physical=self.theta_physical,
            cost=terms.cost if terms else None,
            e_y_rms=terms.e_y_rms if terms else None,
            e_psi_rms=terms.e_psi_rms if terms else None,
            ddelta_rms=terms.ddelta_rms if terms else None,
            lap_time=lap_time,
            n_samples=len(ks),
            max_abs_e_y=self._max_abs_e_y,
            max_abs_e_psi=self._max_abs_e_psi,
            stats=stats,
            **arrays,
        )

    def _arrays(self, ks: list[int]) -> dict[str, np.ndarray]:
        tr = np.array([self._tracking[k] for k in ks], dtype=float).reshape(len(ks), 2)
        pr = np.array([self._progress[k] for k in ks], dtype=float).reshape(len(ks), 2)
        return {
            "k": np.array(ks, dtype=np.int64),
            "e_y": tr[:, 0].copy(),
            "e_psi": tr[:, 1].copy(),
            "delta": np.array([self._steer[k] for k in ks], dtype=float),
            "progress": pr[:, 0].copy(),
            "speed": pr[:, 1].copy(),
        }
