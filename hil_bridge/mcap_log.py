"""The session's MCAP log: every raw CAN frame, decoded signals and session events, crash-safe.

Three JSON channels, each with a JSON schema (schema encoding ``jsonschema``, message encoding
``json``) so any MCAP tool (Foxglove, ``mcap cat --json``) can read them without our code:

- ``/can/raw`` (schema ``hil_tuner.CanFrame``): one message per frame with every field of a
  python-can ``Message``; ``timestamp`` keeps the original float exactly (JSON floats round-trip),
  ``log_time`` is the same instant in ns. Replay reads these back through the DBC, so a replayed
  lap scores exactly as it did live.
- ``/can/decoded`` (``hil_tuner.DecodedFrame``): message name + physical signals, for humans/tools.
- ``/events`` (``hil_tuner.SessionEvent``): parameter writes, acks, lap arm/start/end/abort,
  operator actions, notes; ``kind`` is one of :class:`EventKind`.

Durability: chunks are small and the writer flushes (finishes the chunk and flushes the file) at
least every ``flush_interval_s`` (0.5 s) from a background thread, and with fsync as soon as a
lap end or abort is logged: that thread is woken for it, so the caller (the event loop that
drives the lap) never waits for the disk. A killed process therefore loses at most the last half
second, and the file up to the last flush is readable by the non-seeking reader;
:class:`McapLogReader` salvages such a file and reports how much it got (:class:`SalvageReport`).

Import-light: mcap and python-can only (no torch, no sim_ecu, no tuner).
"""

from __future__ import annotations

import collections
import enum
import json
import os
import struct
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Self

import can
from mcap.exceptions import InvalidMagic, McapError
from mcap.records import Channel, Footer, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from dbc.errors import HilTunerError

RAW_TOPIC = "/can/raw"
DECODED_TOPIC = "/can/decoded"
EVENTS_TOPIC = "/events"
RAW_SCHEMA = "hil_tuner.CanFrame"
DECODED_SCHEMA = "hil_tuner.DecodedFrame"
EVENT_SCHEMA = "hil_tuner.SessionEvent"
PROFILE = "hil-tuner"

DEFAULT_FLUSH_INTERVAL_S = 0.5
WRITE_INTERVAL_S = 0.05  # s, how often the writer thread serialises queued records
DEFAULT_CHUNK_SIZE = 32 * 1024


class EventKind(str, enum.Enum):
    """What a session event records."""

    SESSION_START = "session_start"
    SESSION_END = "session_end"
    PARAM_WRITE = "param_write"
    PARAM_ACK = "param_ack"
    LAP_ARM = "lap_arm"
    LAP_START = "lap_start"
    LAP_END = "lap_end"
    LAP_ABORT = "lap_abort"
    OPERATOR = "operator"
    NOTE = "note"


#: Events after which the writer thread flushes and fsyncs at once (the lap is then on disk).
DURABLE_EVENTS = frozenset({EventKind.LAP_END, EventKind.LAP_ABORT, EventKind.SESSION_END})

_NUMBER = {"type": "number"}
_BOOL = {"type": "boolean"}
SCHEMAS: dict[str, dict[str, Any]] = {
    RAW_SCHEMA: {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": RAW_SCHEMA,
        "description": "One raw CAN frame as python-can's can.Message.",
        "type": "object",
        "properties": {
            "timestamp": {**_NUMBER, "description": "receive time, s (python-can timestamp)"},
            "arbitration_id": {"type": "integer", "minimum": 0, "maximum": 0x1FFFFFFF},
            "is_extended_id": _BOOL,
            "is_error_frame": _BOOL,
            "is_remote_frame": _BOOL,
            "is_fd": _BOOL,
            "is_rx": _BOOL,
            "bitrate_switch": _BOOL,
            "error_state_indicator": _BOOL,
            "dlc": {"type": "integer", "minimum": 0, "maximum": 64},
            "data": {"type": "string", "pattern": "^([0-9a-f]{2})*$", "description": "hex"},
            "channel": {"type": ["string", "integer", "null"]},
        },
        "required": [
            "timestamp",
            "arbitration_id",
            "is_extended_id",
            "is_error_frame",
            "is_remote_frame",
            "dlc",
            "data",
            "channel",
        ],
        "additionalProperties": False,
    },
    DECODED_SCHEMA: {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": DECODED_SCHEMA,
        "description": "A frame decoded through dbc/hil_tuner.dbc (physical values).",
        "type": "object",
        "properties": {
            "timestamp": _NUMBER,
            "message": {"type": "string"},
            "signals": {"type": "object", "additionalProperties": _NUMBER},
        },
        "required": ["timestamp", "message", "signals"],
        "additionalProperties": False,
    },
    EVENT_SCHEMA: {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": EVENT_SCHEMA,
        "description": "A session event (parameter write, ack, lap start/end/abort, operator).",
        "type": "object",
        "properties": {
            "timestamp": _NUMBER,
            "kind": {"type": "string", "enum": [k.value for k in EventKind]},
            "data": {"type": "object"},
        },
        "required": ["timestamp", "kind", "data"],
        "additionalProperties": False,
    },
}
_TOPICS = {RAW_SCHEMA: RAW_TOPIC, DECODED_SCHEMA: DECODED_TOPIC, EVENT_SCHEMA: EVENTS_TOPIC}


class McapLogError(HilTunerError, ValueError):
    """The file is not a readable MCAP log (wrong format, empty)."""


# -- record formats: the one implementation, shared with the python-can plugin -----------------


def frame_to_record(frame: can.Message) -> dict[str, Any]:
    """The JSON object of one raw frame (schema ``hil_tuner.CanFrame``)."""
    return {
        "timestamp": float(frame.timestamp),
        "arbitration_id": int(frame.arbitration_id),
        "is_extended_id": bool(frame.is_extended_id),
        "is_error_frame": bool(frame.is_error_frame),
        "is_remote_frame": bool(frame.is_remote_frame),
        "is_fd": bool(frame.is_fd),
        "is_rx": bool(frame.is_rx),
        "bitrate_switch": bool(frame.bitrate_switch),
        "error_state_indicator": bool(frame.error_state_indicator),
        "dlc": int(frame.dlc),
        "data": bytes(frame.data or b"").hex(),
        "channel": frame.channel,
    }


def frame_from_record(record: Mapping[str, Any]) -> can.Message:
    """The ``can.Message`` a raw-frame record describes (exact inverse of frame_to_record)."""
    return can.Message(
        timestamp=record["timestamp"],
        arbitration_id=record["arbitration_id"],
        is_extended_id=record["is_extended_id"],
        is_error_frame=record["is_error_frame"],
        is_remote_frame=record["is_remote_frame"],
        is_fd=record.get("is_fd", False),
        is_rx=record.get("is_rx", True),
        bitrate_switch=record.get("bitrate_switch", False),
        error_state_indicator=record.get("error_state_indicator", False),
        dlc=record["dlc"],
        data=bytes.fromhex(record["data"]),
        channel=record["channel"],
        check=False,
    )


def _ns(timestamp: float) -> int:
    return max(0, round(timestamp * 1e9))


def _dumps(obj: Mapping[str, Any]) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


# -- writing -----------------------------------------------------------------------------------


class McapLogWriter:
    """Writes one session log. Thread-safe (a Notifier thread may log frames while the
    application logs events). Use as a context manager or call :meth:`close`.

    Logging only queues the record: serialising, compressing and syncing happen on the writer's
    own thread (every ``WRITE_INTERVAL_S``, at every flush, and at once for a durable event), so
    the bus threads and the event loop that log never wait for the file — at 300 frames/s in a
    slow VM that wait was long enough to delay heartbeats, and a lap end's sync long enough to
    withhold them. :meth:`close` waits for all of it (call it off the loop)."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        metadata: Mapping[str, str] | None = None,
    ) -> None:
        self.path = Path(path)
        self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="hil-tuner mcap_log")
        self._channels: dict[str, int] = {}
        for name, schema in SCHEMAS.items():
            schema_id = self._writer.register_schema(
                name=name, encoding="jsonschema", data=json.dumps(schema).encode()
            )
            self._channels[name] = self._writer.register_channel(
                topic=_TOPICS[name], message_encoding="json", schema_id=schema_id
            )
        if metadata:
            self._writer.add_metadata("session", dict(metadata))
        self._lock = threading.Lock()
        self._queue: collections.deque[tuple[str, float, Mapping[str, Any]]] = collections.deque()
        self._flush_interval = flush_interval_s
        self._dirty = False
        self._closed = False
        self.frames_written = 0
        self._sequence = 0
        self._wake = threading.Event()  # set to make the writer thread act now
        self._stopping = False
        self._sync_requested = False  # a durable event is queued: flush and fsync it now
        self._flusher = threading.Thread(
            target=self._flush_periodically,
            args=(flush_interval_s,),
            daemon=True,
            name=f"mcap-flush:{self.path.name}",
        )
        self._flusher.start()

    def log_frame(self, frame: can.Message) -> None:
        """Append one raw CAN frame with its own timestamp."""
        self._add(RAW_SCHEMA, frame.timestamp, frame_to_record(frame))
        self.frames_written += 1

    def log_decoded(self, name: str, signals: Mapping[str, float], timestamp: float) -> None:
        """Append one decoded frame (message name and physical values)."""
        record = {
            "timestamp": float(timestamp),
            "message": name,
            "signals": {k: float(v) for k, v in signals.items()},
        }
        self._add(DECODED_SCHEMA, timestamp, record)

    def log_event(
        self,
        kind: EventKind | str,
        data: Mapping[str, Any] | None = None,
        timestamp: float | None = None,
    ) -> None:
        """Append a session event; after a lap end/abort or session end the writer thread
        flushes and fsyncs at once (the caller does not wait for it)."""
        kind = EventKind(kind)
        ts = time.time() if timestamp is None else float(timestamp)
        self._add(EVENT_SCHEMA, ts, {"timestamp": ts, "kind": kind.value, "data": dict(data or {})})
        if kind in DURABLE_EVENTS:
            self._sync_requested = True
            self._wake.set()

    def _add(self, schema: str, timestamp: float, record: Mapping[str, Any]) -> None:
        if self._closed:
            raise ValueError(f"MCAP log {self.path} is closed")
        self._queue.append((schema, timestamp, record))  # deque.append is thread-safe

    def _write_queued(self) -> None:
        """Serialise and add every queued record (call with the lock held)."""
        queue = self._queue
        while queue:
            schema, timestamp, record = queue.popleft()
            self._sequence += 1
            ns = _ns(timestamp)
            self._writer.add_message(self._channels[schema], ns, _dumps(record), ns, self._sequence)
            self._dirty = True

    def flush(self, fsync: bool = False) -> None:
        """Finish the current chunk and push it to the OS (and to the disk with ``fsync``)."""
        with self._lock:
            if self._closed:
                return
            self._write_queued()
            if self._dirty:
                self._writer.flush()
                self._dirty = False
            if fsync:
                os.fsync(self._file.fileno())

    def file_size(self) -> int:
        """Bytes written to the file so far."""
        with self._lock:
            return self._file.tell() if not self._closed else self.path.stat().st_size

    def _flush_periodically(self, interval: float) -> None:
        last_flush = time.monotonic()
        while True:
            self._wake.wait(min(WRITE_INTERVAL_S, interval))
            self._wake.clear()
            if self._stopping:
                return  # close() writes the rest and syncs
            if self._sync_requested:
                self._sync_requested = False
                self.flush(fsync=True)
                last_flush = time.monotonic()
            elif time.monotonic() - last_flush >= interval:
                self.flush()
                last_flush = time.monotonic()
            else:
                with self._lock:
                    if not self._closed:
                        self._write_queued()

    def close(self) -> None:
        """Write the summary and footer and close the file (idempotent)."""
        self._stopping = True
        self._wake.set()
        if self._flusher.is_alive() and threading.current_thread() is not self._flusher:
            self._flusher.join()
        with self._lock:
            if self._closed:
                return
            self._write_queued()
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            self._closed = True

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- reading -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class SessionEvent:
    """One event read back from the log."""

    timestamp: float
    kind: EventKind
    data: dict[str, Any]


@dataclass(frozen=True)
class DecodedRecord:
    """One decoded frame read back from the log."""

    timestamp: float
    message: str
    signals: dict[str, float]


LogEntry = can.Message | SessionEvent | DecodedRecord


@dataclass
class SalvageReport:
    """What the last pass over a log got: complete file, or how much of a truncated one."""

    complete: bool = False  # the footer was reached: the writer closed the file
    messages: int = 0  # MCAP messages read (all channels)
    frames: int = 0
    events: int = 0
    decoded: int = 0
    bytes_total: int = 0
    error: str | None = None  # why reading stopped early (truncation, corruption)
    schemas: dict[str, str] = field(default_factory=dict)  # schema name -> encoding

    def summary(self) -> str:
        """One line for the operator / CLI."""
        state = "complete" if self.complete else f"truncated ({self.error})"
        return (
            f"{state}: {self.frames} frames, {self.events} events, {self.decoded} decoded "
            f"records salvaged from {self.bytes_total} bytes"
        )


_TRUNCATION_ERRORS = (McapError, EOFError, struct.error, ValueError, OSError)


class McapLogReader:
    """Reads a session log back, in file order, with the non-seeking MCAP reader so that a file
    whose writer was killed (no summary, cut mid-chunk) yields everything up to the last flush.

    Each iteration (:meth:`entries`, :meth:`frames`, :meth:`events`) is a fresh pass over the
    file; :attr:`report` describes the last pass once it has ended.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"no such MCAP log: {self.path}")
        self.report = SalvageReport()

    def entries(self) -> Iterator[LogEntry]:
        """Raw frames (``can.Message``), events and decoded records, in the order written."""
        report = SalvageReport(bytes_total=self.path.stat().st_size)
        self.report = report
        schemas: dict[int, str] = {}
        channels: dict[int, str] = {}
        with open(self.path, "rb") as stream:
            records = StreamReader(stream, validate_crcs=True).records
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    break
                except InvalidMagic as exc:
                    if report.messages == 0 and not schemas:
                        raise McapLogError(f"{self.path} is not an MCAP file") from exc
                    report.error = "bad trailing magic"
                    break
                except _TRUNCATION_ERRORS as exc:
                    report.error = (
                        f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                    )
                    break
                if isinstance(record, Schema):
                    schemas[record.id] = record.name
                    report.schemas[record.name] = record.encoding
                elif isinstance(record, Channel):
                    channels[record.id] = schemas.get(record.schema_id, "")
                elif isinstance(record, Footer):
                    report.complete = True
                elif isinstance(record, Message):
                    entry = self._entry(channels.get(record.channel_id, ""), record.data)
                    report.messages += 1
                    if entry is None:
                        continue
                    if isinstance(entry, can.Message):
                        report.frames += 1
                    elif isinstance(entry, SessionEvent):
                        report.events += 1
                    else:
                        report.decoded += 1
                    yield entry

    @staticmethod
    def _entry(schema: str, data: bytes) -> LogEntry | None:
        if schema not in SCHEMAS:
            return None  # a channel we did not write (foreign tool): skip it
        obj = json.loads(data)
        if schema == RAW_SCHEMA:
            return frame_from_record(obj)
        if schema == EVENT_SCHEMA:
            return SessionEvent(obj["timestamp"], EventKind(obj["kind"]), obj["data"])
        return DecodedRecord(obj["timestamp"], obj["message"], obj["signals"])

    def frames(self) -> Iterator[can.Message]:
        """Only the raw frames, with their original timestamps."""
        return (e for e in self.entries() if isinstance(e, can.Message))

    def events(self) -> Iterator[SessionEvent]:
        """Only the session events."""
        return (e for e in self.entries() if isinstance(e, SessionEvent))
