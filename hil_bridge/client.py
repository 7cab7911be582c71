"""The ECU client: the TOOL side of the hil-tuner bus protocol (write θ, drive a lap, abort).

:class:`EcuClient` is asyncio-first. A python-can Notifier's reader thread puts received
frames into an inbox that the event loop drains in bounded batches, so that everything reacting
to frames runs on the loop (no locks around the client's state) AND the loop's timers (tool
heartbeat, watchdogs) still run every few milliseconds while the ECU floods the bus: with one
loop callback per frame, a slow consumer (e.g. MCAP logging) let a backlog grow until the
heartbeat was late and the ECU fell back to its safe set. The pitfalls of python-can are
handled here, not left to callers:

- the Notifier's reader thread dies on the first receive error unless a listener handles it:
  ours does (counted, throttled, reported in ``health``), and a supervisor task replaces a
  Notifier whose thread died anyway;
- the tool heartbeat must not depend on what else the process does (:mod:`hil_bridge.heartbeat`):
  on SocketCAN the kernel's broadcast manager sends it (no thread, no GIL on its path) under a
  lease of ``LOOP_STALE_S`` that the supervisor task on the event loop renews, so a loop stuck
  (or a process stopped) for longer lets the kernel stop beating and the ECU fall back, and a
  dead process's socket takes the beat with it. On other buses (the in-process ``virtual``
  one) it is a thread of our own, gated on the loop being alive for ``LOOP_STALE_S``, that
  counts send errors and keeps going (python-can's cyclic task stops on its first error);
- the frame handler never lets an exception escape into the Notifier.

Safety rules the client enforces whatever its caller does: θ outside the safe envelope is
refused before a frame is built (:class:`~dbc.envelope.EnvelopeError`); a lap is only
armed on a set whose acknowledgement echoed the expected set CRC; :meth:`EcuClient.abort` sends
LAP_CMD ABORT before anything else (thread-safe as :meth:`EcuClient.abort_now`), and every way a
lap can go wrong on the tool side (deviation seen in the telemetry, ECU silence, timeout, a
failing ``on_sample`` callback, cancellation) ends with an ABORT on the bus.

:class:`SyncEcuClient` wraps it for scripts: its own event loop in a background thread, the same
methods, blocking. Importing this module does not import torch.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import copy
import enum
import math
import threading
import time
from collections.abc import Callable, Coroutine, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Self, TypeVar

import can
import numpy as np

from dbc import (
    AbortReason,
    AckStatus,
    Codec,
    EcuMode,
    FaultCode,
    LapCommand,
    LapReason,
    LapState,
    NackReason,
    param_set_frames,
    quantise,
    set_crc,
)
from dbc.envelope import Envelope
from dbc.errors import HilTunerError
from dbc.lap_contract import DT, FAIL_E_PSI, TELEMETRY_MESSAGES
from dbc.param_set import ASSEMBLY_TIMEOUT_S
from dbc.theta import to_normalised, to_physical, validate_theta
from hil_bridge.heartbeat import (
    HB_TOOL_ID,
    KernelHeartbeat,
    ThreadHeartbeat,
    socketcan_channel,
)
from hil_bridge.mcap_log import EventKind, McapLogWriter
from hil_bridge.recorder import (
    MAX_LAP_SAMPLES,
    LapRecorder,
    LapResult,
    Sample,
    decode_stats_delta,
)

#: No telemetry and no LAP_STATUS for this long during a lap: the ECU is taken for dead.
ECU_SILENCE_S = 1.0
#: After the bridge saw a sample beyond a deviation limit (|e_y| or |e_ψ|), how long it waits for
#: the ECU's FAILED status.
FAILURE_GRACE_S = 0.3
#: After an abort, how long the lap waits for the ECU to confirm ABORTED.
ABORT_CONFIRM_S = 0.5
#: Longest wait for ARMED after LAP_CMD ARM; after an explicit refusal, how long to still wait
#: (a periodic status sent just before the ECU handled ARM may show an old refusal).
ARM_TIMEOUT_S = 1.0
ARM_REFUSAL_WAIT_S = 0.15
#: Longest wait after LAP_CMD START for the lap to show it runs (LAP_STATUS RUNNING or telemetry);
#: the ECU answers START at once, as it answers ARM. Without it a lost START left the lap waiting
#: for ever: the ECU's periodic ARMED status keeps the silence watchdog quiet.
START_TIMEOUT_S = ARM_TIMEOUT_S
#: ...and the ARMED statuses of the lap's set the ECU must have sent since START before the tool
#: calls START lost: a second of the 10 Hz LAP_STATUS. Counting frames, not only the clock, keeps a
#: tool whose own loop stalled (and has a queue of RUNNING frames to read) from calling it lost.
START_LOST_STATUSES = 10
#: How much later than the close of the ECU's set window a REJECTED TIMEOUT may arrive.
ACK_MARGIN_S = 0.1
#: Default PARAM_ACK wait per write attempt: longer than the ECU's set window, so that a set whose
#: last frames were lost on the bus is seen answered REJECTED TIMEOUT, not unanswered.
ACK_TIMEOUT_S = ASSEMBLY_TIMEOUT_S + ACK_MARGIN_S
SEND_TIMEOUT_S = 0.05
_WATCH_PERIOD_S = 0.02
#: Frames handled per loop callback: bounds how long a telemetry burst delays the loop's timers.
#: The loop handles received frames for at most this long per callback, then lets timers run.
DRAIN_BUDGET_S = 0.02
_SUPERVISE_PERIOD_S = 0.05
#: The heartbeat stops when the event loop has not ticked (renewed its lease) for this long.
LOOP_STALE_S = 1.0
#: Before a write or an ARM while the ECU reports FALLBACK, how long to wait for the restored
#: heartbeat to bring it back to NORMAL (the next beat comes within one period, and the ECU
#: answers it with HB_ECU at once).
HEARTBEAT_RESTORE_S = 1.0
#: How the tool heartbeat is sent: "auto" (kernel BCM on SocketCAN, else a thread), or forced.
HEARTBEAT_KINDS = ("auto", "kernel", "thread")

#: The rejections a write retries (with a new set id), with what they say about the bus.
_RETRIED_NACKS = {
    NackReason.INCOMPLETE: "a PARAM_SET frame lost or out of order",
    NackReason.TIMEOUT: f"not complete within {ASSEMBLY_TIMEOUT_S:g} s: PARAM_SET_B/C lost",
}
_ARM_REFUSALS = (LapReason.NO_CONFIRMED_SET, LapReason.HEARTBEAT_LOST, LapReason.NOT_ARMED)

T = TypeVar("T")


class ParamWriteError(HilTunerError):
    """A parameter set could not be confirmed by the ECU."""


class AckTimeout(ParamWriteError, TimeoutError):
    """No attempt got a valid acknowledgement (none arrived, or its set CRC did not match)."""


class ParamRejected(ParamWriteError):
    """The ECU refused the set; ``reason`` is the :class:`~dbc.NackReason`."""

    def __init__(self, reason: int, set_id: int) -> None:
        self.reason = NackReason(reason)
        self.set_id = set_id
        super().__init__(f"ECU rejected parameter set {set_id}: {self.reason.name}")


class NoConfirmedSet(HilTunerError):
    """run_lap was called before a parameter set was written and confirmed."""


class ClientStateError(HilTunerError):
    """The client is not started, already closed, or already running a lap."""


@dataclass(frozen=True)
class WriteResult:
    """A confirmed parameter set: what the ECU applied (quantised) and how it got there."""

    set_id: int
    theta: tuple[float, ...]  # normalised, of the quantised physical values
    theta_physical: tuple[float, ...]  # as applied by the ECU (DBC resolution)
    set_crc: int
    attempts: int
    elapsed_s: float


@dataclass(frozen=True)
class BridgeHealth:
    """A snapshot of the link to the ECU (for the console's status bar and for diagnostics)."""

    started: bool
    ecu_heartbeat_age_s: float | None  # None: no HB_ECU seen yet
    ecu_mode: str | None
    ecu_active_set_id: int | None
    ecu_lap_state: str | None
    confirmed_set_id: int | None
    rx_frames: int
    tx_frames: int
    rx_rate_hz: float  # over the last full second
    tx_rate_hz: float
    error_frames: int
    tx_errors: int
    rx_errors: int
    heartbeats_skipped: int  # beats withheld because the event loop was stuck
    heartbeat: str  # how HB_TOOL is sent: "kernel-bcm" or "thread"
    handler_errors: int
    notifier_restarts: int
    last_error: str | None
    ecu_faults: dict[str, int]  # active ECU_FAULT codes -> detail
    decode: dict[str, int]  # the codec's DecodeStats since start
    bus_state: str


class _RateMeter:
    """Events per second over the last complete one-second window."""

    def __init__(self) -> None:
        self._window = int(time.monotonic())
        self._count = 0
        self._last_rate = 0.0

    def tick(self, now: float) -> None:
        w = int(now)
        if w != self._window:
            self._last_rate = float(self._count) if w == self._window + 1 else 0.0
            self._window, self._count = w, 0
        self._count += 1

    def rate(self, now: float) -> float:
        w = int(now)
        if w == self._window:
            return self._last_rate
        return float(self._count) if w == self._window + 1 else 0.0


@dataclass
class _End:
    status: str
    reason: str | None = None
    lap_time: float | None = None


class _Phase(enum.Enum):
    ARMING = "arming"
    RUNNING = "running"


@dataclass
class _LapRun:
    """State of the lap in progress (touched only on the event loop)."""

    recorder: LapRecorder
    set_id: int
    on_sample: Callable[[Sample], object] | None
    end: asyncio.Future[_End]
    armed: asyncio.Future[None]
    phase: _Phase = _Phase.ARMING
    started: bool = False  # the ECU showed the lap runs (RUNNING status or telemetry)
    armed_since_start: int = 0  # LAP_STATUS ARMED of this set received after START
    last_rx: float = field(default_factory=time.monotonic)
    refusal: str | None = None
    refusal_at: float = 0.0
    failure_deadline: float | None = None
    abort_reason: int | None = None
    abort_deadline: float | None = None

    def finish(self, end: _End) -> None:
        if not self.end.done():
            self.end.set_result(end)


def _reader_alive(notifier: can.Notifier) -> bool:
    """Whether every reader thread of a Notifier still runs (fd readers count as alive)."""
    readers = getattr(notifier, "_readers", [])
    return all(r.is_alive() for r in readers if isinstance(r, threading.Thread))


def _name(enum_type: type[enum.IntEnum], value: int) -> str:
    try:
        return enum_type(value).name
    except ValueError:
        return str(value)


class _Listener(can.Listener):
    """Runs in the Notifier's thread: hands frames to the client's inbox, handles receive
    errors (so the thread survives them) and never raises."""

    def __init__(self, client: EcuClient) -> None:
        self._client = client

    def on_message_received(self, msg: can.Message) -> None:
        tap = self._client._tap
        if tap is not None and tap.wants(msg):
            tap.put(msg)  # XCP response for the writer's pyxcp master (still logged below)
        self._client._enqueue(msg)

    def on_error(self, exc: Exception) -> None:
        self._client._rx_errors += 1
        self._client._last_error = f"receive: {exc!r}"
        time.sleep(0.01)  # a bus that keeps failing must not spin the reader thread


class EcuClient:
    """Talks to one ECU over one python-can bus (the caller owns the bus and the log)."""

    def __init__(
        self,
        bus: can.BusABC,
        *,
        envelope: Envelope | None = None,
        log: McapLogWriter | None = None,
        ack_timeout: float = ACK_TIMEOUT_S,
        retries: int = 3,
        max_lost: int = 0,
        heartbeat_period: float = 0.1,
        writer: Any = None,
        heartbeat: str = "auto",
        loop_stale_s: float = LOOP_STALE_S,
        fail_e_psi: float = FAIL_E_PSI,
    ) -> None:
        """``writer``: None to write θ with the DBC's PARAM_SET handshake, or another write path
        (:class:`~hil_bridge.xcp_writer.XcpParamWriter`: XCP on CAN with an A2L).
        ``ack_timeout``: PARAM_ACK wait per attempt; one shorter than the ECU's set window
        (:data:`~dbc.param_set.ASSEMBLY_TIMEOUT_S`) takes a set whose last frames were lost for
        an unanswered one (retried all the same, reported as "no PARAM_ACK").
        ``fail_e_psi``: the heading limit the bridge enforces itself (the contract's, by default;
        |e_y| > 3 m always fails). Raised only to study a car whose own rule differs."""
        if ack_timeout <= 0 or heartbeat_period <= 0 or loop_stale_s <= 0:
            raise ValueError("ack_timeout, heartbeat_period and loop_stale_s must be > 0")
        if heartbeat not in HEARTBEAT_KINDS:
            raise ValueError(f"heartbeat must be one of {', '.join(HEARTBEAT_KINDS)}")
        if retries < 0 or max_lost < 0:
            raise ValueError("retries and max_lost must be >= 0")
        self.bus = bus
        self.envelope = envelope or Envelope()
        self.log = log
        self.ack_timeout = float(ack_timeout)
        self.retries = int(retries)
        self.max_lost = int(max_lost)
        self.fail_e_psi = float(fail_e_psi)
        self.heartbeat_period = float(heartbeat_period)
        self.heartbeat_kind = heartbeat
        #: how long the event loop may stall before the heartbeat stops (the kernel's lease)
        self.loop_stale_s = float(loop_stale_s)
        self.codec = Codec()
        self.writer = writer
        self._tap = writer.bind(self._send) if writer is not None else None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._notifier: can.Notifier | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._heartbeat: KernelHeartbeat | ThreadHeartbeat | None = None
        self._loop_tick = 0.0
        self._closed = False
        self._confirmed: WriteResult | None = None
        self._next_id = 1
        self._ack_waiter: tuple[int, asyncio.Future[dict[str, Any]]] | None = None
        self._lap: _LapRun | None = None
        # what the ECU told us
        self._ecu_hb_at: float | None = None
        self._ecu_mode: int | None = None
        self._ecu_fallbacks = 0  # times HB_ECU reported the mode turn to FALLBACK
        self._fallbacks_at_write = 0  # ...when the confirmed set's write began
        self._ecu_set: int | None = None
        self._ecu_state: int | None = None
        self._ecu_faults: dict[str, int] = {}
        # counters
        self._rx = self._tx = self._error_frames = self._tx_errors = self._rx_errors = 0
        self._inbox: collections.deque[can.Message] = collections.deque()
        self._drain_scheduled = False
        self._handler_errors = self._notifier_restarts = 0
        self._rx_rate, self._tx_rate = _RateMeter(), _RateMeter()
        self._last_error: str | None = None
        #: (monotonic time, LapCommand) of the last lap command sent (for latency measurements)
        self.last_command_sent: tuple[float, int] | None = None

    # -- life cycle ------------------------------------------------------------------------

    async def start(self) -> None:
        """Start receiving, the tool heartbeat and the supervisor (on the running loop)."""
        if self._loop is not None:
            raise ClientStateError("EcuClient already started")
        self._loop = asyncio.get_running_loop()
        self._notifier = can.Notifier(self.bus, [_Listener(self)])
        self._loop_tick = time.monotonic()
        self._tasks = [asyncio.create_task(self._supervise(), name="hil-client-supervisor")]
        self._heartbeat = self._start_heartbeat()

    def _start_heartbeat(self) -> KernelHeartbeat | ThreadHeartbeat:
        """The kernel's broadcast manager on SocketCAN (unless told otherwise), else a thread;
        started. Raises can.CanError when "kernel" is asked for and the bus cannot do it."""
        channel = socketcan_channel(self.bus)
        if self.heartbeat_kind != "thread" and channel is not None:
            beat = None
            try:
                beat = KernelHeartbeat(channel, self.heartbeat_period, self.loop_stale_s)
                beat.start()
                return beat
            except OSError as exc:
                if beat is not None:
                    beat.close()
                if self.heartbeat_kind == "kernel":
                    raise can.CanOperationError(f"no kernel heartbeat on {channel}: {exc}") from exc
                self._last_error = f"kernel heartbeat unavailable ({exc}); using a thread"
        elif self.heartbeat_kind == "kernel":
            raise can.CanOperationError("the kernel heartbeat needs a SocketCAN bus")
        beat = ThreadHeartbeat(self._send, lambda: self._loop_tick, self.heartbeat_period,
                               self.loop_stale_s)
        beat.start()
        return beat

    async def close(self) -> None:
        """Stop heartbeat and reception (a running lap is aborted first). Idempotent."""
        if self._closed or self._loop is None:
            self._closed = True
            return
        if self._lap is not None:
            self._safe_abort(AbortReason.SHUTDOWN)
        self._closed = True
        if self._heartbeat is not None:
            self._heartbeat.close()
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if self.writer is not None:
            await asyncio.to_thread(self.writer.close)
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
        if self.log is not None:
            self.log.flush()

    async def __aenter__(self) -> Self:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    def _require_started(self) -> asyncio.AbstractEventLoop:
        if self._loop is None or self._closed:
            raise ClientStateError("EcuClient is not running: call start() first")
        return self._loop

    # -- sending ---------------------------------------------------------------------------

    def _send(self, frame: can.Message) -> None:
        """Send one frame and log it; raises can.CanError if the bus refuses it."""
        frame.timestamp = time.time()
        try:
            self.bus.send(frame, timeout=SEND_TIMEOUT_S)
        except can.CanError as exc:
            self._tx_errors += 1
            self._last_error = f"send: {exc}"
            raise
        self._tx += 1
        self._tx_rate.tick(time.monotonic())
        log = self.log  # once: the loop may swap it (a lap's log closes) while a thread sends
        if log is not None:
            sent = copy.copy(frame)
            sent.is_rx = False
            try:
                log.log_frame(sent)
            except ValueError:  # that log closed after the swap: the frame is on the bus only
                pass

    def _event(self, kind: EventKind, data: dict[str, Any]) -> None:
        if self.log is not None:
            self.log.log_event(kind, data)

    def _tick(self) -> None:
        """Loop: stamp the loop alive and renew the heartbeat's lease (the heartbeat beats while
        the stamp is younger than ``loop_stale_s``). A stamp older than that means the loop was
        stuck and the heartbeat withheld: noted in the log, so a fallback it caused is explained."""
        now = time.monotonic()
        stuck = now - self._loop_tick
        self._loop_tick = now
        if stuck > self.loop_stale_s:
            self._last_error = f"event loop stuck for {stuck:.2f} s: heartbeat withheld"
            self._event(EventKind.NOTE, {"loop_stuck_s": stuck})
        if self._heartbeat is not None and not self._closed:
            try:
                self._heartbeat.renew(now)
            except OSError as exc:  # e.g. the interface went down: try again next tick
                self._tx_errors += 1
                self._last_error = f"heartbeat renewal: {exc}"

    async def _supervise(self) -> None:
        """Tick the loop-alive stamp and renew the heartbeat's lease; replace a Notifier whose
        reader thread died (python-can gives no callback for that)."""
        while True:
            await asyncio.sleep(_SUPERVISE_PERIOD_S)
            self._tick()
            notifier = self._notifier
            if notifier is None or self._closed or _reader_alive(notifier):
                continue
            self._last_error = f"receive thread died ({notifier.exception!r}); restarted"
            notifier.stop(timeout=0.5)
            self._notifier_restarts += 1
            self._notifier = can.Notifier(self.bus, [_Listener(self)])

    # -- receiving ---------------------------------------------------------------------------

    def _enqueue(self, msg: can.Message) -> None:
        """Notifier thread: queue the frame; wake the loop unless a drain is already due."""
        self._inbox.append(msg)
        if not self._drain_scheduled:
            self._drain_scheduled = True
            loop = self._loop
            if loop is not None and not loop.is_closed():
                loop.call_soon_threadsafe(self._drain)

    def _drain(self) -> None:
        """Loop: handle frames for up to DRAIN_BUDGET_S, then let timers run before the rest
        (a time budget, not a frame count: a frame's cost varies with logging and machine load)."""
        self._drain_scheduled = False  # before popping: a frame queued from now on re-wakes us
        inbox = self._inbox
        deadline = time.perf_counter() + DRAIN_BUDGET_S
        while time.perf_counter() < deadline:
            try:
                msg = inbox.popleft()
            except IndexError:
                return
            self._handle(msg)
        if inbox and not self._drain_scheduled:
            self._drain_scheduled = True
            asyncio.get_running_loop().call_soon(self._drain)

    async def _heartbeat_restored(self, before: str) -> None:
        """Loop: if the ECU reports FALLBACK, wait up to ``HEARTBEAT_RESTORE_S`` for NORMAL.

        The loop stuck for more than ``loop_stale_s`` while no lap ran (between laps: a disk
        that is slow to sync, a loaded host) withholds the heartbeat and the ECU falls back. The
        loop runs again now, so the heartbeat does; without this wait the write and the ARM that
        follow at once reach the ECU before the next beat does, and the ARM is refused
        (HEARTBEAT_LOST): a lap lost to a stall that happened while no lap ran. If the ECU stays
        in FALLBACK, the write or ARM goes ahead and the ECU's answer says why it failed."""
        self._catch_up()
        if self._ecu_mode != EcuMode.FALLBACK:
            return
        self._tick()  # the heartbeat may beat now, not only after the supervisor's next tick
        t0 = time.monotonic()
        while self._ecu_mode == EcuMode.FALLBACK and time.monotonic() - t0 < HEARTBEAT_RESTORE_S:
            await asyncio.sleep(_WATCH_PERIOD_S)
            self._catch_up()
        self._event(EventKind.NOTE, {
            "ecu_fallback_before": before, "waited_s": time.monotonic() - t0,
            "restored": self._ecu_mode != EcuMode.FALLBACK})

    def _catch_up(self) -> None:
        """Loop: handle every frame that had arrived by now, before a deadline is judged.

        After the loop stalled (a GC pause, a descheduled process), the watch may run before the
        scheduled drain; judged on stale stamps, a lap whose frames sit in the inbox would look
        "silent". Bounded by the backlog at the call: frames arriving meanwhile wait their turn.
        """
        inbox = self._inbox
        for _ in range(len(inbox)):
            self._handle(inbox.popleft())

    def _handle(self, msg: can.Message) -> None:
        try:
            self._on_frame(msg)
        except Exception as exc:  # noqa: BLE001 - a handler bug must not stop reception
            self._handler_errors += 1
            self._last_error = f"frame handler: {exc!r}"

    def _on_frame(self, msg: can.Message) -> None:
        now = time.monotonic()
        log = self.log
        if msg.arbitration_id == HB_TOOL_ID and not msg.is_extended_id and isinstance(
            self._heartbeat, KernelHeartbeat
        ):
            # our own kernel-sent heartbeat, seen by our raw socket (with the kernel's time of
            # sending): logged as sent, like every frame the client sends itself
            self._tx += 1
            self._tx_rate.tick(now)
            if log is not None:
                msg.is_rx = False
                log.log_frame(msg)
            return
        self._rx += 1
        self._rx_rate.tick(now)
        if log is not None:
            log.log_frame(msg)
        if msg.is_error_frame:
            self._error_frames += 1
            return
        decoded = self.codec.decode(msg)
        if decoded is None:
            return
        name, signals = decoded
        if log is not None:
            log.log_decoded(name, signals, msg.timestamp)
        if name in TELEMETRY_MESSAGES:
            self._on_telemetry(name, signals, msg.timestamp, now)
        elif name == "LAP_STATUS":
            self._on_status(signals, now)
        elif name == "PARAM_ACK":
            waiter = self._ack_waiter
            if waiter is not None and waiter[0] == int(signals["set_id"]) and not waiter[1].done():
                waiter[1].set_result(signals)
        elif name == "HB_ECU":
            self._ecu_hb_at = now
            mode = int(signals["mode"])
            if mode == EcuMode.FALLBACK and self._ecu_mode != EcuMode.FALLBACK:
                self._ecu_fallbacks += 1
            self._ecu_mode = mode
            self._ecu_set = int(signals["active_set_id"])
        elif name == "ECU_FAULT":
            code = _name(FaultCode, int(signals["fault_code"]))
            if signals["fault_active"]:
                self._ecu_faults[code] = int(signals["fault_detail"])
            else:
                self._ecu_faults.pop(code, None)

    def _on_telemetry(self, name: str, signals: dict[str, Any], ts: float, now: float) -> None:
        lap = self._lap
        if lap is None or lap.phase is not _Phase.RUNNING or lap.end.done():
            return
        lap.last_rx = now
        lap.started = True
        sample = lap.recorder.feed(name, signals, ts)
        if lap.recorder.failure is not None and lap.failure_deadline is None:
            lap.failure_deadline = now + FAILURE_GRACE_S
        if sample is not None and lap.on_sample is not None:
            try:
                lap.on_sample(sample)
            except Exception as exc:  # noqa: BLE001 - any callback failure ends the lap safely
                self._safe_abort(AbortReason.TOOL_ERROR)
                lap.finish(_End("error", f"on_sample raised {exc!r}"))

    def _on_status(self, signals: dict[str, Any], now: float) -> None:
        state, reason = int(signals["state"]), int(signals["reason"])
        self._ecu_state = state
        lap = self._lap
        if lap is None or lap.end.done():
            return
        lap.last_rx = now
        lap_time = float(signals["lap_time"])
        same_set = int(signals["set_id"]) == lap.set_id
        if lap.phase is _Phase.ARMING:
            if state == LapState.ARMED and same_set:
                if not lap.armed.done():
                    lap.armed.set_result(None)
            elif state == LapState.IDLE and reason in _ARM_REFUSALS:
                if lap.refusal is None:  # the first refusal starts the wait, repeats do not
                    lap.refusal_at = now
                lap.refusal = _name(LapReason, reason)
            elif state == LapState.ABORTED and lap.abort_reason is not None:
                lap.finish(_End("aborted", _name(LapReason, reason), lap_time))
            return
        if state == LapState.RUNNING and same_set:
            lap.started = True
        elif state == LapState.ARMED and same_set:
            lap.armed_since_start += 1
        elif state == LapState.COMPLETED and same_set:
            lap.finish(_End("completed", None, lap_time))
        elif state == LapState.FAILED and same_set:
            lap.finish(_End("failed", _name(LapReason, reason), lap_time))
        elif state == LapState.ABORTED:
            lap.finish(_End("aborted", _name(LapReason, reason), lap_time))
        elif state == LapState.IDLE:
            lap.finish(_End("error", f"ECU went back to IDLE ({_name(LapReason, reason)})"))

    # -- parameter sets --------------------------------------------------------------------

    def _take_set_id(self) -> int:
        set_id = self._next_id
        if set_id == self._ecu_set:  # never reuse the id the ECU has applied right now
            set_id = set_id % 255 + 1
        self._next_id = set_id % 255 + 1
        return set_id

    async def write_params(self, theta_normalised: Sequence[float]) -> WriteResult:
        """Write θ (normalised [0,1]⁶) and wait until the ECU confirms exactly these values.

        Raises ValueError (θ malformed), :class:`~dbc.envelope.EnvelopeError` (outside
        the safe envelope: nothing is sent), :class:`ParamRejected` (the ECU refused; INCOMPLETE
        and TIMEOUT are retried), :class:`AckTimeout` (no valid ack after 1 + ``retries``
        attempts, each with a new set id). After any failure there is no confirmed set.
        """
        loop = self._require_started()
        theta = validate_theta(theta_normalised)[0]
        physical = to_physical(theta)
        self.envelope.check(physical)
        applied = quantise(physical.tolist())
        self._confirmed = None
        await self._heartbeat_restored("write")
        self._fallbacks_at_write = self._ecu_fallbacks
        t0 = time.monotonic()
        if self.writer is not None:
            self._confirmed = await self._write_with_writer(applied, t0)
            return self._confirmed
        problems: list[str] = []
        for attempt in range(1, self.retries + 2):
            set_id = self._take_set_id()
            expected = set_crc(set_id, applied)
            future: asyncio.Future[dict[str, Any]] = loop.create_future()
            self._ack_waiter = (set_id, future)
            self._event(EventKind.PARAM_WRITE, {
                "set_id": set_id, "attempt": attempt, "theta": [float(v) for v in theta],
                "theta_physical": list(applied), "set_crc": expected,
            })
            try:
                for frame in param_set_frames(self.codec, applied, set_id):
                    self._send(frame)
                ack = await asyncio.wait_for(future, self.ack_timeout)
            except TimeoutError:
                problems.append(f"set {set_id}: no PARAM_ACK within {self.ack_timeout:g} s")
                self._event(EventKind.PARAM_ACK, {"set_id": set_id, "ok": False, "timeout": True})
                continue
            except can.CanError as exc:
                problems.append(f"set {set_id}: send failed ({exc})")
                continue
            finally:
                self._ack_waiter = None
            status, reason, crc = int(ack["status"]), int(ack["reason"]), int(ack["set_crc"])
            ok = status == AckStatus.ACCEPTED and crc == expected
            self._event(EventKind.PARAM_ACK, {
                "set_id": set_id, "ok": ok, "status": _name(AckStatus, status),
                "reason": _name(NackReason, reason), "set_crc": crc, "expected_crc": expected,
            })
            if ok:
                result = WriteResult(
                    set_id=set_id,
                    theta=tuple(float(v) for v in np.clip(to_normalised(np.array(applied)), 0, 1)),
                    theta_physical=tuple(applied),
                    set_crc=crc,
                    attempts=attempt,
                    elapsed_s=time.monotonic() - t0,
                )
                self._confirmed = result
                return result
            if status == AckStatus.ACCEPTED:
                problems.append(f"set {set_id}: ack CRC {crc:#010x} != expected {expected:#010x}")
            elif reason in _RETRIED_NACKS:
                problems.append(f"set {set_id}: rejected {_name(NackReason, reason)} "
                                f"({_RETRIED_NACKS[reason]})")
            else:
                raise ParamRejected(reason, set_id)
        raise AckTimeout(
            f"parameter set not confirmed after {self.retries + 1} attempts: " + "; ".join(problems)
        )

    async def _write_with_writer(self, applied: tuple[float, ...], t0: float) -> WriteResult:
        """θ (quantised, inside the envelope) through ``self.writer``, read back by it."""
        set_id = self._take_set_id()
        protocol = getattr(self.writer, "protocol", "writer")
        self._event(EventKind.PARAM_WRITE, {
            "set_id": set_id, "attempt": 1, "protocol": protocol,
            "theta_physical": list(applied), "set_crc": set_crc(set_id, applied),
        })
        try:
            written = await self.writer.write(applied, set_id)
        except Exception as exc:
            self._event(EventKind.PARAM_ACK, {"set_id": set_id, "ok": False,
                                              "protocol": protocol, "error": str(exc)})
            raise
        back = tuple(written.theta_physical)
        self._event(EventKind.PARAM_ACK, {"set_id": set_id, "ok": True, "protocol": protocol,
                                          "theta_physical": list(back)})
        return WriteResult(
            set_id=set_id,
            theta=tuple(float(v) for v in np.clip(to_normalised(np.array(back)), 0, 1)),
            theta_physical=back, set_crc=set_crc(set_id, back), attempts=1,
            elapsed_s=time.monotonic() - t0,
        )

    @property
    def confirmed(self) -> WriteResult | None:
        """The set the ECU last confirmed (None before a write, or after a failed one)."""
        return self._confirmed

    # -- laps ------------------------------------------------------------------------------

    def _send_command(self, command: int, set_id: int, reason: int = 0) -> None:
        frame = self.codec.encode(
            "LAP_CMD", {"command": int(command), "set_id": set_id, "reason": int(reason)}
        )
        self._send(frame)
        self.last_command_sent = (time.monotonic(), int(command))

    def abort_now(self, reason: int = AbortReason.OPERATOR) -> None:
        """Send LAP_CMD ABORT at once, from any thread; a running ``run_lap`` then returns
        "aborted". Raises can.CanError if the bus refused the frame."""
        lap = self._lap
        self._send_command(LapCommand.ABORT, lap.set_id if lap else 0, int(reason))
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            self._after_abort(int(reason))
        else:
            loop.call_soon_threadsafe(self._after_abort, int(reason))

    async def abort(self, reason: int = AbortReason.OPERATOR) -> None:
        """Abort the lap: the ABORT frame is sent before this coroutine yields."""
        self.abort_now(reason)

    def _after_abort(self, reason: int) -> None:
        self._event(EventKind.LAP_ABORT, {"reason": _name(AbortReason, reason)})
        lap = self._lap
        if lap is not None and not lap.end.done() and lap.abort_reason is None:
            lap.abort_reason = reason
            lap.abort_deadline = time.monotonic() + ABORT_CONFIRM_S

    def _safe_abort(self, reason: int) -> None:
        """Abort on the tool's own initiative; a bus error is recorded, never raised."""
        try:
            self.abort_now(reason)
        except can.CanError:
            pass

    async def run_lap(
        self,
        *,
        on_sample: Callable[[Sample], object] | None = None,
        timeout: float | None = None,
    ) -> LapResult:
        """ARM the confirmed set, START, record the telemetry, return the scored lap.

        ``on_sample(sample)`` is called on the event loop for every complete sample (keep it
        quick; if it raises, the lap is aborted and ends "error"). ``timeout`` (s, from START)
        ends the lap as "timeout" (and aborts it). Raises :class:`NoConfirmedSet` without a
        confirmed set; everything that goes wrong during the lap is in the result's status. If
        the ECU fell back since the write (the tool's heartbeat lapsed), it dropped the set: the
        same θ is written again first, and a failure of that write raises as in write_params.
        """
        loop = self._require_started()
        if self._lap is not None:
            raise ClientStateError("a lap is already running")
        confirmed = self._confirmed
        if confirmed is None:
            raise NoConfirmedSet("no confirmed parameter set: write_params() must succeed first")
        await self._heartbeat_restored("arm")
        if self._ecu_fallbacks != self._fallbacks_at_write:
            # the ECU fell back since the write and dropped the set (protocol §8): the tool's
            # lapse, not the θ's doing, so the same θ is written again (a new set id)
            self._event(EventKind.NOTE, {"rewrite_after_fallback": confirmed.set_id})
            confirmed = await self.write_params(confirmed.theta)
        lap = _LapRun(
            recorder=LapRecorder(
                set_id=confirmed.set_id, theta=confirmed.theta,
                theta_physical=confirmed.theta_physical, max_lost=self.max_lost,
                fail_e_psi=self.fail_e_psi,
                # the lap's window: no sample beyond the timeout (plus a second) can be genuine
                max_samples=(MAX_LAP_SAMPLES if timeout is None
                             else min(MAX_LAP_SAMPLES, math.ceil(timeout / DT) + 100)),
            ),
            set_id=confirmed.set_id,
            on_sample=on_sample,
            end=loop.create_future(),
            armed=loop.create_future(),
        )
        before = replace(self.codec.stats)
        self._lap = lap
        try:
            end = await self._drive(lap, timeout)
        except asyncio.CancelledError:
            self._safe_abort(AbortReason.SHUTDOWN)
            raise
        finally:
            self._lap = None
        result = lap.recorder.result(
            end.status, lap_time=end.lap_time, reason=end.reason,
            decode_stats=decode_stats_delta(before, self.codec.stats),
        )
        self._event(EventKind.LAP_END, result.summary())
        return result

    async def _drive(self, lap: _LapRun, timeout: float | None) -> _End:
        self._event(EventKind.LAP_ARM, {"set_id": lap.set_id})
        t0 = time.monotonic()
        self._send_command(LapCommand.ARM, lap.set_id)
        while not lap.armed.done() and not lap.end.done():
            await asyncio.wait({lap.armed, lap.end}, timeout=_WATCH_PERIOD_S)
            self._catch_up()
            if lap.armed.done() or lap.end.done():
                break
            now = time.monotonic()
            if lap.refusal and now - lap.refusal_at > ARM_REFUSAL_WAIT_S:
                return _End("error", f"ECU refused to arm: {lap.refusal}")
            if now - t0 > ARM_TIMEOUT_S:
                state = _name(LapState, self._ecu_state) if self._ecu_state is not None else "none"
                return _End("error", f"ECU did not arm within {ARM_TIMEOUT_S:g} s (state {state})")
            self._check_abort(lap, now)
        if lap.end.done():
            return lap.end.result()
        lap.phase = _Phase.RUNNING
        lap.last_rx = t_start = time.monotonic()
        self._send_command(LapCommand.START, lap.set_id)
        self._event(EventKind.LAP_START, {"set_id": lap.set_id})
        while not lap.end.done():
            await asyncio.wait({lap.end}, timeout=_WATCH_PERIOD_S)
            self._catch_up()
            if lap.end.done():
                break
            self._judge(lap, time.monotonic(), t_start, timeout)
        return lap.end.result()

    def _judge(self, lap: _LapRun, now: float, t_start: float, timeout: float | None) -> None:
        """The running lap's deadlines: START unanswered, bridge-seen failure, ECU silence, the
        wall timeout."""
        self._check_abort(lap, now)
        if (not lap.started and now - t_start > START_TIMEOUT_S
                and lap.armed_since_start >= START_LOST_STATUSES):
            self._safe_abort(AbortReason.TOOL_ERROR)
            state = _name(LapState, self._ecu_state) if self._ecu_state is not None else "none"
            lap.finish(_End("error", f"ECU did not start the lap within {START_TIMEOUT_S:g} s of "
                                     f"START (state {state}; START lost?)"))
        elif lap.failure_deadline is not None and now > lap.failure_deadline:
            self._safe_abort(AbortReason.TOOL_SAFETY)
            # an abort after a crossing: the recorder's result() makes it the failure it is
            k = lap.recorder.failure.k  # set with the deadline
            lap.finish(_End("aborted", AbortReason.TOOL_SAFETY.name, (k + 1) * lap.recorder.dt))
        elif now - lap.last_rx > ECU_SILENCE_S:
            self._safe_abort(AbortReason.TOOL_ERROR)
            lap.finish(_End("error", f"ECU silent for more than {ECU_SILENCE_S:g} s"))
        elif timeout is not None and now - t_start > timeout:
            self._safe_abort(AbortReason.TOOL_ERROR)
            lap.finish(_End("timeout", f"lap not finished within {timeout:g} s"))

    @staticmethod
    def _check_abort(lap: _LapRun, now: float) -> None:
        if lap.abort_deadline is not None and now > lap.abort_deadline:
            reason = _name(AbortReason, lap.abort_reason or 0)
            lap.finish(_End("aborted", f"{reason} (ECU did not confirm the abort)"))

    # -- health ----------------------------------------------------------------------------

    @property
    def health(self) -> BridgeHealth:
        now = time.monotonic()
        try:
            bus_state = self.bus.state.name
        except (NotImplementedError, AttributeError, can.CanError):
            bus_state = "unknown"
        return BridgeHealth(
            started=self._loop is not None and not self._closed,
            ecu_heartbeat_age_s=None if self._ecu_hb_at is None else now - self._ecu_hb_at,
            ecu_mode=None if self._ecu_mode is None else _name(EcuMode, self._ecu_mode),
            ecu_active_set_id=self._ecu_set,
            ecu_lap_state=None if self._ecu_state is None else _name(LapState, self._ecu_state),
            confirmed_set_id=self._confirmed.set_id if self._confirmed else None,
            rx_frames=self._rx,
            tx_frames=self._tx,
            rx_rate_hz=self._rx_rate.rate(now),
            tx_rate_hz=self._tx_rate.rate(now),
            error_frames=self._error_frames,
            tx_errors=self._tx_errors,
            rx_errors=self._rx_errors,
            heartbeats_skipped=self._heartbeat.skipped if self._heartbeat else 0,
            heartbeat=self._heartbeat.kind if self._heartbeat else "none",
            handler_errors=self._handler_errors,
            notifier_restarts=self._notifier_restarts,
            last_error=self._last_error,
            ecu_faults=dict(self._ecu_faults),
            decode=self.codec.stats.as_dict(),
            bus_state=bus_state,
        )


class ClientLoopThread:
    """An event loop run forever in a daemon thread of its own: where the client lives for a
    caller whose own thread does other work (a script computing, another loop rendering or
    writing to disk), so that its heartbeat never waits for that work. Used by
    :class:`SyncEcuClient` and :class:`hil_bridge.background_client.BackgroundClient`."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="hil-ecu-client",
                                        daemon=True)
        self._thread.start()

    def submit(self, coro: Coroutine[Any, Any, T]) -> concurrent.futures.Future[T]:
        """Run ``coro`` on the loop; from any other thread."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def stop(self) -> None:
        """Stop the loop, wait (up to 5 s) for its thread, close the loop. Blocks."""
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(5.0)
        self.loop.close()


class SyncEcuClient:
    """Blocking facade over :class:`EcuClient` for scripts: the client lives on an event loop
    in a background thread (:class:`ClientLoopThread`), so heartbeats keep going while the
    script computes.

    ``on_sample`` callbacks run in that background thread. :meth:`abort` may be called from any
    thread (e.g. a signal handler or a UI thread) while :meth:`run_lap` blocks another.
    """

    def __init__(self, bus: can.BusABC, **kwargs: Any) -> None:
        self.client = EcuClient(bus, **kwargs)
        self._runner = ClientLoopThread()
        self._closed = False

    def _call(self, coro: Coroutine[Any, Any, T]) -> T:
        if self._closed:
            coro.close()
            raise ClientStateError("SyncEcuClient is closed")
        return self._runner.submit(coro).result()

    def start(self) -> SyncEcuClient:
        self._call(self.client.start())
        return self

    def close(self) -> None:
        if self._closed:
            return
        try:
            self._call(self.client.close())
        finally:
            self._closed = True
            self._runner.stop()

    def write_params(self, theta_normalised: Sequence[float]) -> WriteResult:
        return self._call(self.client.write_params(theta_normalised))

    def run_lap(
        self,
        *,
        on_sample: Callable[[Sample], object] | None = None,
        timeout: float | None = None,
    ) -> LapResult:
        future = self._runner.submit(self.client.run_lap(on_sample=on_sample, timeout=timeout))
        try:
            return future.result()
        except KeyboardInterrupt:
            self.client.abort_now(AbortReason.OPERATOR)
            future.result(timeout=2 * ABORT_CONFIRM_S + 1.0)
            raise

    def abort(self, reason: int = AbortReason.OPERATOR) -> None:
        self.client.abort_now(reason)

    @property
    def confirmed(self) -> WriteResult | None:
        return self.client.confirmed

    @property
    def health(self) -> BridgeHealth:
        return self.client.health

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
