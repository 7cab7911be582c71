"""The simulated controller ECU on a CAN bus: the car's side of the hil-tuner protocol.

It stands in for the real car so that the bridge, the console and CI can run whole tuning
sessions over a real bus (python-can ``virtual`` in-process, ``socketcan`` in the VM). It speaks
only through :mod:`dbc` (one :class:`dbc.Codec`), and drives :class:`sim_ecu.lap.SingleLap`, the
same lap :func:`sim_ecu.lap.simulate_laps` runs, so J computed on the bridge from the streamed
telemetry equals the simulation's J of the quantised θ.

Protocol (``docs/protocol.md``; summary):
- HB_ECU (mode, active set id) and LAP_STATUS every 100 ms of wall time; LAP_STATUS also on
  every change.
- PARAM_SET_A/B/C → PARAM_ACK: refused while a lap is ARMED/RUNNING (LAP_ACTIVE) or outside the
  contract's :data:`~dbc.theta.THETA_TABLE` (OUT_OF_RANGE); an accepted set becomes the
  applied, confirmed set. A set still incomplete when its window closes is answered REJECTED
  TIMEOUT then, so one whose last frames were lost on the bus is answered too.
- LAP_CMD ARM (needs the confirmed set's id, else IDLE/NO_CONFIRMED_SET), START (needs ARMED,
  else IDLE/NOT_ARMED), ABORT (any state, at once: no telemetry after it, ABORTED with the echoed
  reason). A finished lap (COMPLETED/FAILED/ABORTED) returns to IDLE on the next ARM.
- Telemetry per sample k: TELEM_TRACKING, TELEM_STEER, TELEM_PROGRESS, one sample per
  10 ms / ``time_scale`` (0: as fast as possible).
- Tool heartbeat supervision: once an HB_TOOL has been seen (or from ARM on, if none has), a gap
  longer than ``heartbeat_timeout`` aborts a lap that is ARMED or RUNNING (HEARTBEAT_LOST),
  counted on the ECU's own running time: while its loop is not scheduled (a stall of its
  process, for the embedded car also the tool's) the lap stands still, and the deadline moves
  on by the stall;
  applies the built-in safe set (id 0, mode FALLBACK) and raises ECU_FAULT
  HEARTBEAT_LOST_FALLBACK (repeated every second; cleared with fault_active=0 on the next HB_TOOL,
  mode back to NORMAL). The safe set stays applied until the tool writes a new set. On entering
  fallback the ECU forgets the tool's E2E counters, so a restarted tool is not taken for
  duplicates.

One thread does everything (receive, pace the lap, periodic frames): no locks, and an ABORT is
handled between two samples, so telemetry stops at once. No python-can Notifier or cyclic task
is used, so nothing can die silently: a failing send or a handler bug is counted in
:class:`EcuStats` and logged, and the loop goes on.

Must not import torch (it runs in the emulated VM): numpy, python-can, cantools only.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import asdict, dataclass
from types import TracebackType
from typing import Self

import can
import numpy as np

from dbc import (
    Codec,
    EcuMode,
    FaultCode,
    LapCommand,
    LapReason,
    LapState,
    NackReason,
    ParamSetAssembler,
    cycle_time_s,
)
from dbc.bus import open_bus
from dbc.database import message
from dbc.errors import HilTunerError
from dbc.lap_contract import HEARTBEAT_TIMEOUT_S, TELEMETRY_MESSAGES
from dbc.param_set import SAFE_SET_ID, ack_signals, safe_theta
from dbc.theta import SAFE_THETA_NORMALISED, THETA_NAMES, THETA_TABLE, to_normalised
from dbc.xcp import CAN_ID_MASTER, CAN_ID_SLAVE, Err
from sim_ecu.faults import NO_FAULTS, TOOL_MESSAGES, FaultInjection, LapFaults
from sim_ecu.lap import LapSample, LapSetup, SingleLap
from sim_ecu.scenarios import Scenario, get_scenario
from sim_ecu.xcp_slave import XcpSlave

log = logging.getLogger(__name__)

#: The built-in safe set (id 0) as the ECU applies it (physical, DBC-quantised): at power-up and
#: whenever the tool heartbeat is lost.
SAFE_THETA: tuple[float, ...] = safe_theta()

STATUS_PERIOD_S = cycle_time_s("LAP_STATUS") or 0.1
HEARTBEAT_PERIOD_S = cycle_time_s("HB_ECU") or 0.1
FAULT_REPEAT_S = 1.0  # ECU_FAULT is repeated every second while active (DBC comment)
SEND_TIMEOUT_S = 0.1  # a full transmit queue must not stall the ECU for longer
MAX_WAIT_S = 0.05  # longest sleep in the loop: bounds the reaction time of stop()
MAX_FRAMES_PER_TURN = 64  # a flooding tool cannot starve the lap
#: a loop turn this much later than it planned to end means the ECU itself was not scheduled
STALL_S = 0.02

_PARAM_FRAMES = ("PARAM_SET_A", "PARAM_SET_B", "PARAM_SET_C")
_ACTIVE_STATES = (LapState.ARMED, LapState.RUNNING)
# half a DBC step: a decoded physical value may sit a rounding error outside [low, high]
_RANGE_SLACK = 0.5e-6


class SimEcuError(HilTunerError):
    """The ECU cannot be set up as asked (unknown scenario, bad setting, bus will not open)."""


@dataclass
class EcuStats:
    """What the ECU did, for tests, benchmarks and the CLI's exit summary."""

    frames_sent: int = 0
    samples_sent: int = 0
    send_errors: int = 0
    handler_errors: int = 0
    receive_errors: int = 0
    frames_ignored: int = 0  # not addressed to the ECU (other nodes, error frames)
    late_samples: int = 0  # paced samples sent more than one period late
    stalled_s: float = 0.0  # loop not scheduled while the heartbeat was supervised (not counted)
    laps_started: int = 0
    last_lap_samples: int = 0  # samples streamed in the last lap (incl. a failing sample)
    last_lap_wall_s: float = 0.0  # wall time from START to the end of the last lap
    last_lap_cpu_s: float = 0.0  # CPU time of the ECU thread over the last lap
    last_error: str = ""

    def as_dict(self) -> dict:
        return asdict(self)


def _theta_in_table(theta: tuple[float, ...]) -> bool:
    """Whether a physical θ lies in the controller's own ranges (stricter than the DBC's)."""
    spec = {t.name: t for t in THETA_TABLE}
    return all(
        spec[name].low - _RANGE_SLACK <= value <= spec[name].high + _RANGE_SLACK
        for name, value in zip(THETA_NAMES, theta)
    )


def _signal_range(msg_name: str, signal: str) -> tuple[float, float]:
    sig = message(msg_name).get_signal_by_name(signal)
    return float(sig.minimum), float(sig.maximum)


def _clip(value: float, bounds: tuple[float, float]) -> float:
    lo, hi = bounds
    return max(lo, min(value, hi))


class SimEcu:
    """The simulated ECU. Use as a context manager / :meth:`start` + :meth:`stop` (own thread),
    or call :meth:`run_forever` (blocking, for the CLI; :meth:`stop` from a signal handler).

    ``bus``: a python-can bus the caller owns; or ``interface``/``channel`` (+ ``bus_kwargs``) to
    open one the ECU owns and shuts down. ``time_scale``: 1 = real time, > 1 faster, 0 = as fast
    as possible. ``heartbeat_timeout``: seconds of missing HB_TOOL before the fallback.
    ``setup``: the lap's track, plan, controller settings and the ECU's own deviation limits
    (``fail_e_y``, ``fail_e_psi``: a lap beyond either ends FAILED with DEVIATION_LIMIT; a test
    sets them out of reach to emulate an ECU that does not enforce them).
    """

    def __init__(
        self,
        bus: can.BusABC | None = None,
        *,
        scenario: str = "nominal",
        time_scale: float = 1.0,
        heartbeat_timeout: float = HEARTBEAT_TIMEOUT_S,
        faults: FaultInjection = NO_FAULTS,
        setup: LapSetup = LapSetup(),
        interface: str | None = None,
        channel: str | None = None,
        **bus_kwargs: object,
    ) -> None:
        try:
            self.scenario: Scenario = get_scenario(scenario)
        except ValueError as exc:
            raise SimEcuError(str(exc)) from None
        if not (time_scale >= 0.0 and np.isfinite(time_scale)):
            raise SimEcuError(f"time scale must be a finite number >= 0, got {time_scale!r}")
        if not (heartbeat_timeout > 0.0 and np.isfinite(heartbeat_timeout)):
            raise SimEcuError(f"heartbeat timeout must be > 0 s, got {heartbeat_timeout!r}")
        if bus is None:
            if interface is None or channel is None:
                raise SimEcuError("give a bus, or an interface and a channel to open one")
            bus = open_bus(interface, channel, **bus_kwargs)
            self._owns_bus = True
        else:
            self._owns_bus = False
        self.bus = bus
        self.time_scale = float(time_scale)
        self.heartbeat_timeout = float(heartbeat_timeout)
        self.faults = faults
        # Build the track, speed plan and noise now (cached for every lap): done lazily at the
        # first START it took over a second in the VM, and the lap's first sample came too late.
        SingleLap(SAFE_THETA_NORMALISED, self.scenario.params, self.scenario.effects, setup)
        self.codec = Codec()
        self.stats = EcuStats()
        self._setup = setup
        self._dt = self._setup.control.dt
        self._tool_ids = {message(n).frame_id: n for n in TOOL_MESSAGES}
        self._assembler = ParamSetAssembler()
        self._ranges = {
            "e_y": _signal_range("TELEM_TRACKING", "e_y"),
            "e_psi": _signal_range("TELEM_TRACKING", "e_psi"),
            "delta": _signal_range("TELEM_STEER", "delta"),
            "progress": _signal_range("TELEM_PROGRESS", "progress"),
            "speed": _signal_range("TELEM_PROGRESS", "speed"),
            "lap_time": _signal_range("LAP_STATUS", "lap_time"),
        }
        # node state (read by tests from other threads: plain attribute reads)
        self.state = LapState.IDLE
        self.reason = int(LapReason.NONE)
        self.mode = EcuMode.NORMAL
        self.active_set_id = SAFE_SET_ID
        self.active_theta: tuple[float, ...] = SAFE_THETA
        self.fault_active = False
        self._confirmed = False  # the active set was written by the tool and acknowledged
        #: XCP-on-CAN slave: the second way to write θ (dbc/xcp.py, dbc/hil_tuner.a2l)
        self.xcp = XcpSlave(SAFE_THETA, check=self._xcp_check, commit=self._xcp_commit,
                            active_set_id=lambda: self.active_set_id)
        self._lap: SingleLap | None = None
        self._lap_set_id = SAFE_SET_ID
        self._lap_time = 0.0
        self._lap_faults = LapFaults()
        self._lap_number = 0
        self._lap_t0 = 0.0
        self._lap_cpu0 = 0.0
        self._lap_sent = 0
        self._held: list[tuple[int, can.Message]] = []  # reordered frames (sample, frame)
        self._muted = False
        self._hb_deadline: float | None = None  # when a missing HB_TOOL ends the lap
        self._turn_end = 0.0
        self._next_status = 0.0
        self._next_heartbeat = 0.0
        self._next_fault = 0.0
        self._nacks_left = faults.nack_sets
        self._unanswered_left = faults.unanswered_sets
        self._wrong_crc_left = faults.wrong_crc_sets
        self._tool_frames_seen = dict.fromkeys(TOOL_MESSAGES, 0)  # for faults.lost_tool_frames
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.ready = threading.Event()

    # -- life cycle ------------------------------------------------------------------------

    def start(self) -> Self:
        """Run the ECU in a daemon thread; returns once it is on the bus."""
        if self._thread is not None:
            raise RuntimeError("SimEcu already started")
        self._thread = threading.Thread(target=self.run_forever, name="sim-ecu", daemon=True)
        self._thread.start()
        self.ready.wait(5.0)
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the loop (a running lap is aborted with reason SHUTDOWN). Safe from a signal
        handler when :meth:`run_forever` runs in the main thread (it then only sets a flag)."""
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)
        elif thread is None and not self.ready.is_set() and self._owns_bus:
            self.bus.shutdown()  # never ran: release the bus it opened

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def run_forever(self) -> None:
        """The ECU loop until :meth:`stop`. Never raises for anything on the bus."""
        now = time.monotonic()
        self._next_status = self._next_heartbeat = self._turn_end = now
        self.ready.set()
        try:
            while not self._stop.is_set():
                self._turn(time.monotonic())
        finally:
            self._shut_down()

    def _turn(self, now: float) -> None:
        """One pass of the loop: periodic frames, at most one lap sample, receive, supervise.

        The heartbeat is supervised only after the receive queue is drained: if this thread was
        not scheduled for a while (a loaded host), the tool's heartbeats are waiting in the queue
        and must count before a missing heartbeat is declared (and a set's last frames before its
        window is declared closed). Time by which the turn ended later than planned beyond
        :data:`STALL_S` is time this thread was not running: it moves the heartbeat's deadline
        on (in the embedded car the tool's heartbeat thread stalled with it)."""
        self._periodic(now)
        wait = self._step_lap_if_due(now)
        self._receive(wait)
        end = time.monotonic()
        stalled = end - self._turn_end - wait
        self._turn_end = end
        if stalled > STALL_S and self._hb_supervised:
            self._hb_deadline += stalled
            self.stats.stalled_s += stalled
        self._supervise_heartbeat(end)
        self._expire_set(end)

    def _shut_down(self) -> None:
        if self.state in _ACTIVE_STATES:
            self._end_lap(LapState.ABORTED, LapReason.SHUTDOWN)
        if self._owns_bus:
            self.bus.shutdown()

    # -- sending ---------------------------------------------------------------------------

    def _send(self, frame: can.Message) -> None:
        if self._muted:
            return
        try:
            self.bus.send(frame, timeout=SEND_TIMEOUT_S)
        except can.CanError as exc:
            self.stats.send_errors += 1
            self.stats.last_error = f"send: {exc}"
            log.warning("sim-ecu: send failed: %s", exc)
            return
        self.stats.frames_sent += 1

    def _send_status(self) -> None:
        set_id = self.active_set_id if self.state == LapState.IDLE else self._lap_set_id
        self._send(
            self.codec.encode(
                "LAP_STATUS",
                {
                    "state": int(self.state),
                    "set_id": set_id,
                    "reason": self.reason,
                    "lap_time": _clip(self._lap_time, self._ranges["lap_time"]),
                },
            )
        )

    def _send_heartbeat(self) -> None:
        self._send(
            self.codec.encode(
                "HB_ECU", {"mode": int(self.mode), "active_set_id": self.active_set_id}
            )
        )

    def _send_fault(self, code: int, active: bool, detail: int = 0) -> None:
        self._send(
            self.codec.encode(
                "ECU_FAULT",
                {"fault_active": int(active), "fault_code": int(code), "fault_detail": detail},
            )
        )

    def _set_state(self, state: int, reason: int) -> None:
        """Change lap state/reason and report it at once."""
        self.state, self.reason = LapState(state), int(reason)
        self._send_status()

    def _periodic(self, now: float) -> None:
        if now >= self._next_heartbeat:
            self._send_heartbeat()
            self._next_heartbeat = max(self._next_heartbeat + HEARTBEAT_PERIOD_S, now)
        if now >= self._next_status:
            self._send_status()
            self._next_status = max(self._next_status + STATUS_PERIOD_S, now)
        if self.fault_active and now >= self._next_fault:
            self._send_fault(FaultCode.HEARTBEAT_LOST_FALLBACK, True)
            self._next_fault = now + FAULT_REPEAT_S

    # -- heartbeat supervision ---------------------------------------------------------------

    @property
    def _hb_supervised(self) -> bool:
        """A deadline is running: a heartbeat (or an ARM) came, and the ECU is not in fallback."""
        return self._hb_deadline is not None and self.mode == EcuMode.NORMAL

    def _supervise_heartbeat(self, now: float) -> None:
        if self._hb_supervised and now > self._hb_deadline:
            self._enter_fallback(now)

    def _enter_fallback(self, now: float) -> None:
        log.info("sim-ecu: tool heartbeat lost, applying the safe set")
        if self.state in _ACTIVE_STATES:
            self._end_lap(LapState.ABORTED, LapReason.HEARTBEAT_LOST)
        self.mode = EcuMode.FALLBACK
        self.active_set_id, self.active_theta, self._confirmed = SAFE_SET_ID, SAFE_THETA, False
        self.xcp.load(SAFE_THETA)
        self.codec.reset_receiver()  # the tool that comes back may be a new process
        self.fault_active = True
        self._send_fault(FaultCode.HEARTBEAT_LOST_FALLBACK, True)
        self._next_fault = now + FAULT_REPEAT_S
        self._send_heartbeat()

    def _on_tool_heartbeat(self, now: float) -> None:
        self._hb_deadline = now + self.heartbeat_timeout
        if self.mode == EcuMode.FALLBACK:
            log.info("sim-ecu: tool heartbeat back")
            self.mode = EcuMode.NORMAL
            self.fault_active = False
            self._send_fault(FaultCode.HEARTBEAT_LOST_FALLBACK, False)
            self._send_heartbeat()

    # -- receiving -------------------------------------------------------------------------

    def _receive(self, timeout: float) -> None:
        """Wait up to ``timeout`` for a frame, then take whatever else is queued."""
        for _ in range(MAX_FRAMES_PER_TURN):
            try:
                frame = self.bus.recv(timeout)
            except (can.CanError, OSError, ValueError) as exc:
                if self._stop.is_set():
                    return
                self.stats.receive_errors += 1
                self.stats.last_error = f"receive: {exc}"
                log.warning("sim-ecu: receive failed: %s", exc)
                time.sleep(0.01)
                return
            if frame is None:
                return
            timeout = 0.0
            try:
                self._on_frame(frame, time.monotonic())
            except Exception as exc:  # a bug here must not take the ECU off the bus
                self.stats.handler_errors += 1
                self.stats.last_error = f"handler: {exc!r}"
                log.exception("sim-ecu: error handling %s", frame)

    def _on_frame(self, frame: can.Message, now: float) -> None:
        if (frame.arbitration_id == CAN_ID_MASTER and not frame.is_extended_id
                and not frame.is_error_frame):
            for payload in self.xcp.handle(bytes(frame.data)):
                self._send(can.Message(arbitration_id=CAN_ID_SLAVE, is_extended_id=False,
                                       data=payload))
            return
        if (frame.is_error_frame or frame.is_extended_id
                or frame.arbitration_id not in self._tool_ids):
            self.stats.frames_ignored += 1
            return
        if self.faults.lost_tool_frames and self._lost_on_the_bus(frame):
            return
        decoded = self.codec.decode(frame)  # None: rejected and counted in codec.stats
        if decoded is None:
            return
        name, signals = decoded
        if name == "HB_TOOL":
            self._on_tool_heartbeat(now)
        elif name == "LAP_CMD":
            self._on_lap_command(int(signals["command"]), int(signals["set_id"]),
                                 int(signals["reason"]), now)
        elif name in _PARAM_FRAMES:
            verdict = self._assembler.feed(name, signals, now)
            if verdict is not None:
                self._answer_set(verdict.set_id, verdict.theta, verdict.reason)

    def _lost_on_the_bus(self, frame: can.Message) -> bool:
        """Fault injection: whether this tool frame is one ``faults.lost_tool_frames`` loses."""
        name = self._tool_ids[frame.arbitration_id]
        n = self._tool_frames_seen[name]
        self._tool_frames_seen[name] = n + 1
        return (name, n) in self.faults.lost_tool_frames

    # -- parameter sets --------------------------------------------------------------------

    def _expire_set(self, now: float) -> None:
        """Answer a set still incomplete when its window closed (REJECTED TIMEOUT): without this
        a set whose PARAM_SET_C (or B and C) was lost on the bus would never be answered."""
        verdict = self._assembler.expire(now)
        if verdict is not None:
            self._answer_set(verdict.set_id, verdict.theta, verdict.reason)

    def _answer_set(self, set_id: int, theta: tuple[float, ...] | None, reason: int) -> None:
        if reason == NackReason.NONE and theta is not None:
            if self.state in _ACTIVE_STATES:
                reason = NackReason.LAP_ACTIVE
            elif not _theta_in_table(theta):
                reason = NackReason.OUT_OF_RANGE
            elif self._nacks_left:
                self._nacks_left -= 1
                reason = NackReason.INTERNAL
        accepted = reason == NackReason.NONE
        if accepted:
            assert theta is not None
            self.active_set_id, self.active_theta, self._confirmed = set_id, theta, True
            self.xcp.load(theta)
        signals = ack_signals(set_id, theta, reason)
        if accepted and self._wrong_crc_left:
            self._wrong_crc_left -= 1
            signals["set_crc"] ^= 0x1
        if self._unanswered_left:
            self._unanswered_left -= 1
            return
        self._send(self.codec.encode("PARAM_ACK", signals))

    def _xcp_check(self, theta: tuple[float, ...]) -> Err | None:
        """An XCP write to the calibration page: refused during a lap or outside the table."""
        if self.state in _ACTIVE_STATES:
            return Err.ERR_RESOURCE_TEMPORARY_NOT_ACCESSIBLE
        if not _theta_in_table(theta):
            return Err.ERR_OUT_OF_RANGE
        return None

    def _xcp_commit(self, set_id: int, theta: tuple[float, ...]) -> Err | None:
        """``cal_set_id`` written over XCP: the page becomes the confirmed set ``set_id``."""
        err = self._xcp_check(theta)
        if err is None:
            self.active_set_id, self.active_theta, self._confirmed = set_id, theta, True
        return err

    # -- lap control -----------------------------------------------------------------------

    def _on_lap_command(self, command: int, set_id: int, reason: int, now: float) -> None:
        if command == LapCommand.ABORT:
            self._abort(reason)
        elif command == LapCommand.ARM:
            self._arm(set_id, now)
        elif command == LapCommand.START:
            self._start(now)

    def _arm(self, set_id: int, now: float) -> None:
        if self.state == LapState.RUNNING:
            self._send_status()  # a running lap is not re-armed; report why nothing changed
            return
        self._lap_time = 0.0
        if self.mode == EcuMode.FALLBACK:
            self._set_state(LapState.IDLE, LapReason.HEARTBEAT_LOST)
        elif not self._confirmed or set_id != self.active_set_id:
            self._set_state(LapState.IDLE, LapReason.NO_CONFIRMED_SET)
        else:
            self._lap_set_id = set_id
            if self._hb_deadline is None:  # supervise the heartbeat from here on even if none came
                self._hb_deadline = now + self.heartbeat_timeout
            self._set_state(LapState.ARMED, LapReason.NONE)

    def _start(self, now: float) -> None:
        if self.state == LapState.RUNNING:
            self._send_status()
            return
        if self.state != LapState.ARMED:
            self._lap_time = 0.0
            self._set_state(LapState.IDLE, LapReason.NOT_ARMED)
            return
        theta = np.clip(to_normalised(np.array(self.active_theta)), 0.0, 1.0)
        lap = SingleLap(theta, self.scenario.params, self.scenario.effects, self._setup)
        self._lap = lap
        self._lap_faults = self.faults.for_lap(self._lap_number, lap.loop.max_steps + 1)
        self._lap_number += 1
        self._lap_t0 = now
        self._lap_cpu0 = time.thread_time()
        self._lap_time = 0.0
        self._lap_sent = 0
        self._held.clear()
        self.stats.laps_started += 1
        self._set_state(LapState.RUNNING, LapReason.NONE)

    def _abort(self, reason: int) -> None:
        echoed = reason if 1 <= reason <= 15 else int(LapReason.NONE)
        if self.state in _ACTIVE_STATES:
            self._end_lap(LapState.ABORTED, echoed, flush=False)
        else:
            self._lap_set_id, self._lap_time = self.active_set_id, 0.0
            self._set_state(LapState.ABORTED, echoed)

    def _end_lap(self, state: int, reason: int, *, flush: bool = True) -> None:
        lap = self._lap
        if lap is not None:
            if flush:
                self._flush_held(None)
            self._lap_time = lap.lap_time if lap.outcome is not None else lap.loop.k * self._dt
            self.stats.last_lap_samples = self._lap_sent
            self.stats.last_lap_wall_s = time.monotonic() - self._lap_t0
            self.stats.last_lap_cpu_s = time.thread_time() - self._lap_cpu0
        self._held.clear()
        self._lap = None
        self._set_state(state, reason)

    # -- the running lap -------------------------------------------------------------------

    def _step_lap_if_due(self, now: float) -> float:
        """Send the next sample if it is due; how long the loop may then wait."""
        wait = min(self._next_heartbeat, self._next_status) - now
        if self.fault_active:
            wait = min(wait, self._next_fault - now)
        if self._hb_supervised:
            wait = min(wait, self._hb_deadline - now)
        set_deadline = self._assembler.deadline
        if set_deadline is not None:
            wait = min(wait, set_deadline - now)
        lap = self._lap
        if lap is None or self.state != LapState.RUNNING:
            return min(max(wait, 0.0), MAX_WAIT_S)
        k = lap.loop.k
        if self.time_scale > 0.0:
            due = self._lap_t0 + k * self._dt / self.time_scale
            if now < due:
                return min(max(min(wait, due - now), 0.0), MAX_WAIT_S)
            if now - due > self._dt / self.time_scale:
                self.stats.late_samples += 1
        sample = lap.step()
        if sample is not None:
            self._send_sample(sample, lap.length)
        if lap.outcome is not None:
            if lap.outcome == "completed":
                self._end_lap(LapState.COMPLETED, LapReason.NONE)
            elif lap.failed_on == "time":
                self._end_lap(LapState.FAILED, LapReason.LAP_TIMEOUT)
            else:  # either deviation limit, |e_y| or |e_psi| (the DBC's DEVIATION_LIMIT)
                self._end_lap(LapState.FAILED, LapReason.DEVIATION_LIMIT)
        else:
            self._lap_time = lap.loop.k * self._dt
        return 0.0

    def _send_sample(self, sample: LapSample, length: float) -> None:
        k = sample.k
        faults = self._lap_faults
        if faults.silent_from is not None and k >= faults.silent_from:
            self._muted = True
        counter = k & 0xFFFF
        r = self._ranges
        values = (
            {"sample_counter": counter, "e_y": _clip(sample.e_y, r["e_y"]),
             "e_psi": _clip(sample.e_psi, r["e_psi"])},
            {"sample_counter": counter, "delta": _clip(sample.delta, r["delta"])},
            {"sample_counter": counter, "progress": _clip(100.0 * sample.s / length, r["progress"]),
             "speed": _clip(sample.v, r["speed"])},
        )
        encode = self.codec.encode
        if not faults.any_telemetry:
            for name, signals in zip(TELEMETRY_MESSAGES, values):
                self._send(encode(name, signals))
        else:
            for name, signals in zip(TELEMETRY_MESSAGES, values):
                self._send_faulty(name, encode(name, signals), k, faults)
            self._flush_held(k)
            if faults.hits_sample("error_frames", k):
                self._send(can.Message(is_error_frame=True, is_extended_id=False, dlc=0))
        self.stats.samples_sent += 1
        self._lap_sent += 1

    def _send_faulty(self, name: str, frame: can.Message, k: int, faults: LapFaults) -> None:
        if faults.hits_frame("corrupt", name, k):
            bit = faults.corrupt_bit(name, k, frame.dlc)
            data = bytearray(frame.data)
            data[bit // 8] ^= 1 << (bit % 8)
            frame.data = data
        if faults.hits_frame("drop", name, k):
            return
        copies = 2 if faults.hits_frame("duplicate", name, k) else 1
        if faults.hits_frame("reorder", name, k):
            self._held.extend((k, frame) for _ in range(copies))
            return
        for _ in range(copies):
            self._send(frame)

    def _flush_held(self, k: int | None) -> None:
        """Send frames held back from samples before ``k`` (all of them if ``k`` is None)."""
        if not self._held:
            return
        keep = [(j, f) for j, f in self._held if k is not None and j >= k]
        for j, frame in self._held:
            if k is None or j < k:
                self._send(frame)
        self._held = keep
