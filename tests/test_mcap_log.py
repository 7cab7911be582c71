"""The MCAP session log on real files: round trip, schemas, crash salvage, python-can plugins."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader

from dbc import Codec, LapState
from hil_bridge.mcap_can import MCAPCanReader, MCAPCanWriter
from hil_bridge.mcap_log import (
    DECODED_TOPIC,
    EVENTS_TOPIC,
    RAW_TOPIC,
    SCHEMAS,
    EventKind,
    McapLogError,
    McapLogReader,
    McapLogWriter,
    SessionEvent,
)

ROOT = Path(__file__).resolve().parents[1]


def _frames(n: int, t0: float = 1_700_000_000.123456789) -> list[can.Message]:
    codec = Codec()
    out = []
    for k in range(n):
        frame = codec.encode("TELEM_TRACKING", {"sample_counter": k, "e_y": 0.01 * k, "e_psi": 0.0})
        frame.timestamp = t0 + k * 0.01 + 1e-7 * (k % 3)
        frame.channel = "vcan0"
        out.append(frame)
    return out


def _same(a: can.Message, b: can.Message) -> bool:
    return a.equals(b, timestamp_delta=0.0, check_channel=True, check_direction=True)


def test_round_trip_frames_events_and_decoded_in_order(tmp_path):
    path = tmp_path / "s.mcap"
    frames = _frames(50)
    odd = [
        can.Message(
            timestamp=3.5,
            is_error_frame=True,
            arbitration_id=0x20000004,
            dlc=8,
            data=bytes(8),
            channel=0,
        ),
        can.Message(
            timestamp=3.6,
            arbitration_id=0x1ABCDE01,
            is_extended_id=True,
            is_remote_frame=True,
            dlc=4,
            channel=None,
            is_rx=False,
        ),
        can.Message(timestamp=3.7, arbitration_id=0x7FF, data=b"", is_extended_id=False),
    ]
    with McapLogWriter(path) as log:
        log.log_event(EventKind.PARAM_WRITE, {"set_id": 3, "theta": [0.1] * 6}, timestamp=1.0)
        for f in frames:
            log.log_frame(f)
        log.log_decoded("LAP_STATUS", {"state": LapState.RUNNING, "lap_time": 1.5}, 2.0)
        for f in odd:
            log.log_frame(f)
        log.log_event("lap_end", {"cost": 0.123}, timestamp=4.0)
    reader = McapLogReader(path)
    entries = list(reader.entries())
    assert isinstance(entries[0], SessionEvent) and entries[0].data["set_id"] == 3
    back = [e for e in entries if isinstance(e, can.Message)]
    assert len(back) == len(frames) + len(odd)
    assert all(_same(a, b) for a, b in zip(frames + odd, back))
    assert [b.timestamp for b in back[:50]] == [f.timestamp for f in frames]  # exact floats
    decoded = entries[51]
    assert decoded.message == "LAP_STATUS" and decoded.signals["state"] == LapState.RUNNING
    assert entries[-1].kind is EventKind.LAP_END
    assert reader.report.complete and reader.report.error is None
    assert (reader.report.frames, reader.report.events, reader.report.decoded) == (53, 2, 1)


def test_channels_carry_json_schemas_readable_by_the_mcap_library(tmp_path):
    path = tmp_path / "s.mcap"
    with McapLogWriter(path) as log:
        log.log_frame(_frames(1)[0])
        log.log_event(EventKind.OPERATOR, {"action": "pause"}, timestamp=1.0)
        log.log_decoded("HB_ECU", {"mode": 0, "active_set_id": 0}, 1.0)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {RAW_TOPIC, DECODED_TOPIC, EVENTS_TOPIC}
        for channel in topics.values():
            assert channel.message_encoding == "json"
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data) == SCHEMAS[schema.name]
        for _schema, channel, message in reader.iter_messages():
            obj = json.loads(message.data)
            props = SCHEMAS[summary.schemas[channel.schema_id].name]
            assert set(props["required"]) <= set(obj) <= set(props["properties"])


def test_event_kind_must_be_known(tmp_path):
    with McapLogWriter(tmp_path / "s.mcap") as log, pytest.raises(ValueError):
        log.log_event("coffee_break", {})


def test_not_an_mcap_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"Timestamp: 0 ID: 123\n" * 10)
    with pytest.raises(McapLogError, match="not an MCAP file"):
        list(McapLogReader(bad).frames())
    with pytest.raises(FileNotFoundError, match="no such MCAP log"):
        McapLogReader(tmp_path / "missing.mcap")


_CHILD = r"""
import sys, time, can
from hil_bridge.mcap_log import McapLogWriter
path, mode = sys.argv[1], sys.argv[2]
# explicit mode: no periodic flush within the test, only the explicit flushes count
log = McapLogWriter(path, flush_interval_s=3600.0 if mode == "explicit" else 0.3)
def frame(k):
    return can.Message(timestamp=1000.0 + k * 0.01, arbitration_id=0x110,
                       data=k.to_bytes(4, "little") * 2, is_extended_id=False)
k = 0
if mode == "explicit":
    # flush every 100 frames and tell the parent; keep writing unflushed frames in between
    while True:
        log.log_frame(frame(k)); k += 1
        if k % 100 == 0:
            log.flush()
            print(k, flush=True)
        if k % 100 == 50:
            time.sleep(0.01)
else:
    for k in range(250):
        log.log_frame(frame(k))
    print(250, flush=True)
    time.sleep(60)
"""


def _run_and_kill(path: Path, mode: str, wait_lines: int, linger_s: float) -> int:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path), mode],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        cwd=ROOT,
    )
    try:
        last = 0
        for _ in range(wait_lines):
            last = int(proc.stdout.readline())
        time.sleep(linger_s)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    return last


def test_killed_writer_file_is_salvaged_up_to_the_last_flush(tmp_path):
    path = tmp_path / "killed.mcap"
    flushed = _run_and_kill(path, "explicit", wait_lines=5, linger_s=0.0)
    reader = McapLogReader(path)
    frames = list(reader.frames())
    assert len(frames) >= flushed >= 500
    # exactly the frames written, in order, with their timestamps, no gaps
    for k, f in enumerate(frames):
        assert f.timestamp == 1000.0 + k * 0.01 and bytes(f.data) == k.to_bytes(4, "little") * 2
    assert not reader.report.complete
    assert "truncated" in reader.report.summary()
    # python-can's reader salvages the same file
    assert sum(1 for _ in can.LogReader(str(path))) == len(frames)


def test_periodic_flush_bounds_the_loss_of_an_idle_writer(tmp_path):
    path = tmp_path / "idle.mcap"
    _run_and_kill(path, "periodic", wait_lines=1, linger_s=0.8)  # > flush interval 0.3 s
    frames = list(McapLogReader(path).frames())
    assert len(frames) == 250


def test_lap_end_is_on_disk_before_close_synced_by_the_writer_thread(tmp_path, monkeypatch):
    path = tmp_path / "lap.mcap"
    log = McapLogWriter(path, flush_interval_s=3600)
    for f in _frames(20):
        log.log_frame(f)
    synced_on = []
    fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced_on.append(threading.current_thread()),
                                                 fsync(fd)))
    log.log_event(EventKind.LAP_END, {"cost": 0.2}, timestamp=5.0)
    try:
        for _ in range(200):  # the writer thread, woken by the lap end, syncs within moments
            if synced_on:
                break
            time.sleep(0.01)
        entries = list(McapLogReader(path).entries())  # read while the writer is still open
        assert len([e for e in entries if isinstance(e, can.Message)]) == 20
        assert entries[-1].kind is EventKind.LAP_END
        # the caller (the loop that drives the lap) never waited for the disk
        assert synced_on and threading.current_thread() not in synced_on
    finally:
        log.close()


def test_python_can_logger_and_logreader_use_the_plugins(tmp_path):
    path = tmp_path / "pc.mcap"
    frames = _frames(30)
    logger = can.Logger(str(path))
    assert isinstance(logger, MCAPCanWriter)
    for f in frames:
        logger(f)
    logger.stop()
    reader = can.LogReader(str(path))
    assert isinstance(reader, MCAPCanReader)
    with reader:
        back = list(reader)
    assert len(back) == 30 and all(_same(a, b) for a, b in zip(frames, back))
    assert reader.report.complete
    # the plugin writes the same format the session log reads
    assert len(list(McapLogReader(path).frames())) == 30
    with pytest.raises(ValueError, match="appending"):
        can.Logger(str(tmp_path / "other.mcap"), append=True)


def test_can_player_replays_an_mcap_log_onto_a_bus(tmp_path):
    path = tmp_path / "play.mcap"
    with McapLogWriter(path) as log:
        for f in _frames(5):
            log.log_frame(f)
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "can.player",
            "-i",
            "virtual",
            "-c",
            "play",
            "-vvv",
            "--ignore-timestamps",
            str(path),
        ],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("ID:      110") == 5


def test_can_side_imports_stay_free_of_torch_sim_ecu_and_tuner():
    code = (
        "import sys, dbc, dbc.codec, dbc.param_set, hil_bridge.mcap_log, hil_bridge.mcap_can\n"
        "bad = [m for m in ('torch', 'sim_ecu', 'tuner') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr
