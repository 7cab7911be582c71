"""The tool heartbeat (HB_TOOL), isolated from what else the tool's process does.

The ECU aborts a lap and applies its safe set when HB_TOOL is missing for more than its
heartbeat timeout (200 ms on the car). So the heartbeat must keep its 100 ms period while the
tool's process is busy (console, recorder, MCAP writer, a model fit, a garbage-collector pass
that holds the GIL) and the machine is loaded; and it must STOP when the tool hangs, so that a
hung tool lets the car fall back. Two implementations, chosen by the bus:

- :class:`KernelHeartbeat` (SocketCAN, the car's bus): the kernel's CAN broadcast manager (BCM)
  sends the frames on a kernel timer, so no Python thread, no GIL and no scheduling of the
  tool's process is on the heartbeat's path. HB_TOOL carries a 4-bit E2E counter and a CRC, so
  the BCM op holds the 16 precomputed frames of one counter cycle and sends them in turn (the
  BCM's multi-frame sequence; its index survives updates, so the counter steps by one on the
  wire). **The liveness gate is a lease in the kernel**: the op sends only a finite count of
  frames (``lease_s / period``, 10 = 1 s) and the tool's event loop renews that count every
  few tens of milliseconds (:meth:`KernelHeartbeat.renew`, from the client's supervisor task).
  If the loop is stuck, the process is stopped (SIGSTOP, a debugger, Ctrl-Z) or deadlocked
  with the GIL held, nothing renews and the kernel stops beating after the lease; if the
  process dies, closing its BCM socket deletes the op. No watchdog thread is needed, and none
  could help: a thread that must take the GIL to stop an endless kernel task would fail in
  exactly the cases (GIL held, process stopped) it exists for. A renewal changes only the
  count (SETTIMER without STARTTIMER): the timer's phase is kept, no extra frame is sent.
- :class:`ThreadHeartbeat` (every other bus, e.g. python-can's in-process ``virtual``): a
  daemon thread of its own, gated on the event loop being alive (stale for more than
  ``lease_s``: beats are withheld and counted). It needs the GIL for every beat, so a GIL
  holder preempted by the OS delays it; on an in-process bus nothing can do better
  (python-can's own cyclic task is a thread as well, and stops on its first send error).

Only the heartbeat sends HB_TOOL, from frames built with a codec of its own: the client's codec
never encodes HB_TOOL, so no two senders share (or skip) a counter. Importing this module does
not import torch.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import can

from dbc import Codec
from dbc.database import COUNTER_MODULO, message

HB_TOOL_ID = message("HB_TOOL").frame_id


def heartbeat_frames() -> list[can.Message]:
    """The HB_TOOL frames of one E2E counter cycle (counter 0, 1, …, 15), CRC filled in."""
    codec = Codec()  # a codec of its own: the client's never encodes HB_TOOL
    return [codec.encode("HB_TOOL") for _ in range(COUNTER_MODULO)]


class KernelHeartbeat:
    """HB_TOOL sent by the kernel's broadcast manager on a SocketCAN channel, under a lease.

    ``start()`` sets up the BCM op (first frame at once, then one per ``period``) with a count of
    ``lease_frames``; ``renew()`` (call it often, from the loop whose liveness it stands for)
    restores that count; ``close()`` deletes the op and closes the BCM socket. Raises OSError /
    can.CanError if the kernel refuses the socket or the op.
    """

    kind = "kernel-bcm"

    def __init__(self, channel: str, period: float, lease_s: float) -> None:
        from can.interfaces.socketcan import constants as bcm
        from can.interfaces.socketcan.socketcan import (
            build_bcm_header,
            build_can_frame,
            create_bcm_socket,
        )

        self._bcm = bcm
        self._header = build_bcm_header
        self.period = float(period)
        self.lease_frames = max(2, math.ceil(lease_s / period))
        frames = heartbeat_frames()
        self._body = b"".join(build_can_frame(f) for f in frames)
        self._nframes = len(frames)
        self._socket = create_bcm_socket(channel)
        self._set_up_at: float | None = None  # monotonic time of the last start/renew
        self.restarts = 0  # the lease had (or might have) run out and the op was restarted
        self.skipped = 0  # beats the kernel did not send because the lease ran out

    def _setup(self, flags: int) -> None:
        seconds = int(self.period)
        usec = round((self.period - seconds) * 1e6)
        head = self._header(
            opcode=self._bcm.CAN_BCM_TX_SETUP, flags=flags, count=self.lease_frames,
            ival1_seconds=seconds, ival1_usec=usec, ival2_seconds=0, ival2_usec=0,
            can_id=HB_TOOL_ID, nframes=self._nframes,
        )
        self._socket.send(head + self._body)

    def start(self) -> None:
        self._setup(self._bcm.SETTIMER | self._bcm.STARTTIMER)
        self._set_up_at = time.monotonic()

    def renew(self, now: float | None = None) -> None:
        """Give the kernel another lease of ``lease_frames`` beats from now."""
        now = time.monotonic() if now is None else now
        last = self._set_up_at
        if last is None:
            return
        # The op counts down one per beat since `last`; with two beats of margin it certainly
        # still runs, so only the count is updated (timer phase and frame index kept). Else it
        # may have stopped: restart it (one frame at once), and count what the kernel withheld.
        if now - last < (self.lease_frames - 2) * self.period:
            self._setup(self._bcm.SETTIMER)
            self._set_up_at = now
            return
        self.skipped += max(0, int((now - last) / self.period) - self.lease_frames)
        self.restarts += 1
        self.start()

    def close(self) -> None:
        try:
            head = self._header(
                opcode=self._bcm.CAN_BCM_TX_DELETE, flags=0, count=0, ival1_seconds=0,
                ival1_usec=0, ival2_seconds=0, ival2_usec=0, can_id=HB_TOOL_ID, nframes=0,
            )
            self._socket.send(head)
        except OSError:
            pass  # closing the socket below deletes the op anyway
        finally:
            self._socket.close()
            self._set_up_at = None


class ThreadHeartbeat:
    """HB_TOOL from a thread of its own, every ``period`` while ``loop_tick()`` (monotonic
    time of the event loop's last tick) is younger than ``lease_s``.

    ``send(frame)`` sends and logs one frame and raises can.CanError on failure (counted by the
    caller); the thread keeps beating after errors and never bursts to catch up.
    """

    kind = "thread"

    def __init__(self, send: Callable[[can.Message], None], loop_tick: Callable[[], float],
                 period: float, lease_s: float) -> None:
        self._send = send
        self._loop_tick = loop_tick
        self.period = float(period)
        self.lease_s = float(lease_s)
        self._frames = heartbeat_frames()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.restarts = 0
        self.skipped = 0

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="hil-tool-heartbeat", daemon=True)
        self._thread.start()

    def renew(self, now: float | None = None) -> None:
        """Nothing to do: the thread reads the loop's tick itself."""

    def _run(self) -> None:
        index = 0
        next_at = time.monotonic()
        while not self._stop.wait(max(0.0, next_at - time.monotonic())):
            now = time.monotonic()
            if now - self._loop_tick() > self.lease_s:
                self.skipped += 1  # the application hangs: let the ECU fall back
            else:
                try:
                    self._send(self._frames[index])
                    index = (index + 1) % len(self._frames)
                except can.CanError:
                    pass  # counted by the caller; the next beat tries again
            next_at += self.period
            if next_at < now:  # we were not scheduled for a while: do not burst to catch up
                next_at = now + self.period

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)


def socketcan_channel(bus: can.BusABC) -> str | None:
    """The channel of a python-can SocketCAN bus, or None for any other bus."""
    try:
        from can.interfaces.socketcan import SocketcanBus
    except ImportError:  # pragma: no cover - python-can always ships it
        return None
    if isinstance(bus, SocketcanBus) and isinstance(getattr(bus, "channel", None), str):
        return bus.channel
    return None
