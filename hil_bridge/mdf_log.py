"""ASAM MDF 4 logs (``.mf4``): the raw CAN frames of a lap in the format CANape, INCA and
asammdf open, through python-can's MF4 writer (asammdf underneath).

:class:`MdfLogWriter` has the log interface of :class:`~hil_bridge.mcap_log.McapLogWriter`
(``log_frame``, ``log_decoded``, ``log_event``, ``flush``, ``close``), so the client, ``hil-tune
lap``, the console and the demo log to either. What an MF4 log holds: every raw frame, both
directions (``CAN_DataFrame`` bus-logging channel group with ``Dir``), the error frames, and the
DBC attached to the file so asammdf / CANape can decode the signals (``e_y``, ``e_psi``,
``delta``, …) with no other file. Session events and decoded signals are MCAP-only (MDF's bus
logging format has no place for them); :func:`open_log` picks the format.

Durability differs from MCAP: python-can's MF4 writer keeps the measurement in a temporary file
and writes the ``.mf4`` when the log is closed (every lap's log is closed at the lap's end), so a
killed process loses the lap being logged. MCAP stays the default for that reason.

Replay reads ``.mf4`` through python-can's ``can.LogReader`` (:mod:`hil_bridge.replay`); a replayed
lap scores as it did live because J uses the ECU's sample counter, not the timestamps.

Writing a frame only queues it (the caller may be the event loop or the heartbeat thread); a
background thread hands the frames to the MF4 writer, which costs tens of µs per frame.
"""

from __future__ import annotations

import collections
import os
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Self

import can

from hil_bridge.mcap_log import EventKind

MDF_SUFFIXES = (".mf4",)
LOG_FORMATS = ("mcap", "mf4")
_DRAIN_PERIOD_S = 0.05


def log_format(path: str | os.PathLike[str], requested: str | None = None) -> str:
    """``requested`` if given, else by the file suffix (``.mf4`` → mf4), else mcap."""
    if requested is not None:
        if requested not in LOG_FORMATS:
            raise ValueError(f"log format {requested!r}: use one of {', '.join(LOG_FORMATS)}")
        return requested
    return "mf4" if Path(path).suffix.lower() in MDF_SUFFIXES else "mcap"


def open_log(path: str | os.PathLike[str], fmt: str | None = None, **options: Any):
    """A log writer for ``path``: :class:`MdfLogWriter` or
    :class:`~hil_bridge.mcap_log.McapLogWriter` (see :func:`log_format`)."""
    if log_format(path, fmt) == "mf4":
        return MdfLogWriter(path)
    from hil_bridge.mcap_log import McapLogWriter

    return McapLogWriter(path, **options)


class MdfLogWriter:
    """An MDF 4 log of every frame (see the module doc)."""

    def __init__(self, path: str | os.PathLike[str], *, attach_dbc: bool = True) -> None:
        from dbc import dbc_path
        from hil_bridge.lazy_mdf import ensure_asammdf

        ensure_asammdf()
        from can.io.mf4 import MF4Writer

        self.path = Path(path)
        self._writer = MF4Writer(str(self.path), database=str(dbc_path()) if attach_dbc else None)
        self._queue: collections.deque[can.Message] = collections.deque()
        self._lock = threading.Lock()
        self._closed = False
        self.frames_written = 0
        self.events_dropped = 0  # session events: MCAP only
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain_periodically, daemon=True,
                                        name=f"mf4-log:{self.path.name}")
        self._thread.start()

    def log_frame(self, frame: can.Message) -> None:
        if self._closed:
            raise ValueError(f"MDF log {self.path} is closed")
        self._queue.append(frame)  # deque.append is thread-safe
        self.frames_written += 1

    def log_decoded(self, name: str, signals: Mapping[str, float], timestamp: float) -> None:
        """Decoded signals are not stored: asammdf decodes the raw frames with the attached DBC."""

    def log_event(self, kind: EventKind | str, data: Mapping[str, Any] | None = None,
                  timestamp: float | None = None) -> None:
        self.events_dropped += 1

    def _write_queued(self) -> None:
        queue, on_message = self._queue, self._writer.on_message_received
        while queue:
            on_message(queue.popleft())

    def _drain_periodically(self) -> None:
        while not self._stop.wait(_DRAIN_PERIOD_S):
            with self._lock:
                if not self._closed:
                    self._write_queued()

    def flush(self, fsync: bool = False) -> None:
        """Hand queued frames to the MF4 writer (the file itself is written on close)."""
        with self._lock:
            if not self._closed:
                self._write_queued()

    def file_size(self) -> int:
        with self._lock:
            return self.path.stat().st_size if self._closed else self._writer.file_size()

    def close(self) -> None:
        """Write the .mf4 file (idempotent)."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join()
        with self._lock:
            if self._closed:
                return
            self._write_queued()
            self._closed = True
            self._writer.stop()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
