"""python-can on real SocketCAN: the behaviour the bridge and the simulated ECU rely on.

Two processes on one bus with kernel timestamps (ECU and bridge are separate processes), kernel
receive filters (the bridge listens only to the ECU's ids), not hearing one's own frames, and
interop with can-utils (cansend, candump -L logs read back by can.LogReader, as `replay` does).
"""

from __future__ import annotations

import itertools
import json
import time

import can
from guest_timing import guest_timing

#: how long a frame that must come may take (a hang guard, from the guest's measured timing)
RECV_S = guest_timing().hang_guard(5.0)
REQUEST_ID = 0x100
REPLY_ID = 0x101

# The child echoes each request's data back under REPLY_ID and reports the kernel timestamps of
# the requests it received. It imports only python-can: the guest's Python is slow.
ECHO_CHILD = r"""
import json, sys, can
channel, request_id, reply_id, count = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
wait_s = float(sys.argv[5])
only_requests = [{"can_id": request_id, "can_mask": 0x7FF, "extended": False}]
with can.Bus(interface="socketcan", channel=channel, can_filters=only_requests) as bus:
    print("ready", flush=True)
    stamps = []
    for _ in range(count):
        request = bus.recv(timeout=wait_s)
        if request is None:
            sys.exit(f"echo child: no request within {wait_s:g} s")
        stamps.append(request.timestamp)
        bus.send(can.Message(arbitration_id=reply_id, data=request.data, is_extended_id=False))
    print("stamps " + json.dumps(stamps), flush=True)
"""


def test_two_processes_exchange_frames_with_increasing_kernel_timestamps(
    open_bus, spawn_python, vcan_channel: str
) -> None:
    count = 50
    bus = open_bus(can_filters=[{"can_id": REPLY_ID, "can_mask": 0x7FF, "extended": False}])
    child = spawn_python("-c", ECHO_CHILD, vcan_channel, str(REQUEST_ID), str(REPLY_ID), str(count),
                         f"{RECV_S:g}")
    child.wait_for_line(r"^ready$")

    sent_at: list[float] = []
    replies: list[can.Message] = []
    for i in range(count):
        payload = i.to_bytes(2, "big") + bytes([0xA5, i % 256])
        sent_at.append(time.time())
        bus.send(can.Message(arbitration_id=REQUEST_ID, data=payload, is_extended_id=False))
        reply = bus.recv(timeout=RECV_S)
        received_at = time.time()
        assert reply is not None, f"no reply to request {i}:\n{child.output}"
        assert reply.arbitration_id == REPLY_ID
        assert bytes(reply.data) == payload
        assert sent_at[-1] <= reply.timestamp <= received_at, "not a kernel receive timestamp"
        replies.append(reply)

    request_stamps = json.loads(child.wait_for_line(r"^stamps (.*)$").group(1))
    assert child.wait() == 0, child.output
    reply_stamps = [reply.timestamp for reply in replies]
    assert len(request_stamps) == count
    assert all(a < b for a, b in itertools.pairwise(request_stamps))
    assert all(a < b for a, b in itertools.pairwise(reply_stamps))
    # Causality across the two processes, on the kernel's clock: send < request rx < reply rx.
    for sent, request_rx, reply_rx in zip(sent_at, request_stamps, reply_stamps):
        assert sent <= request_rx < reply_rx


def test_kernel_receive_filters_pass_only_matching_frames(open_bus) -> None:
    receiver = open_bus(
        can_filters=[
            {"can_id": 0x123, "can_mask": 0x7FF, "extended": False},  # exactly 0x123, 11-bit
            {"can_id": 0x200, "can_mask": 0x7F0, "extended": False},  # 0x200..0x20F, 11-bit
        ]
    )
    sender = open_bus()
    frames = [
        (0x122, False),
        (0x123, False),
        (0x124, False),
        (0x123, True),  # same number, 29-bit: a different frame, must be dropped
        (0x1FF, False),
        (0x200, False),
        (0x20F, False),
        (0x210, False),
        (0x123, False),  # last: once it is in, everything sent before it has been decided
    ]
    for index, (can_id, extended) in enumerate(frames):
        sender.send(can.Message(arbitration_id=can_id, is_extended_id=extended, data=[index]))

    received: list[tuple[int, bool, int]] = []
    while not received or received[-1][2] != len(frames) - 1:
        message = receiver.recv(timeout=RECV_S)
        assert message is not None, f"filtered receiver got only {received}"
        received.append((message.arbitration_id, message.is_extended_id, message.data[0]))
    assert receiver.recv(timeout=0.2) is None
    assert received == [(0x123, False, 1), (0x200, False, 5), (0x20F, False, 6), (0x123, False, 8)]


def test_a_bus_hears_its_own_frames_only_when_asked(open_bus) -> None:
    quiet = open_bus()
    echoing = open_bus(receive_own_messages=True)
    quiet.send(can.Message(arbitration_id=0x321, data=b"\x01", is_extended_id=False))
    echoing.send(can.Message(arbitration_id=0x322, data=b"\x02", is_extended_id=False))

    heard_by_echoing = [echoing.recv(timeout=RECV_S) for _ in range(2)]
    # On vcan every frame is sent on this host, so the kernel flags all of them as local
    # (MSG_DONTROUTE) and python-can reports is_rx=False even for another socket's frame:
    # is_rx cannot tell the ECU's frames from the bridge's own here; use ids.
    assert [(m.arbitration_id, m.is_rx) for m in heard_by_echoing] == [
        (0x321, False),
        (0x322, False),
    ]
    heard_by_quiet = quiet.recv(timeout=RECV_S)
    assert heard_by_quiet is not None and heard_by_quiet.arbitration_id == 0x322
    assert quiet.recv(timeout=0.2) is None  # its own 0x321 never comes back


def test_frames_from_cansend_reach_python_can(open_bus, can_utils, vcan_channel: str) -> None:
    bus = open_bus()
    for frame in ("123#DEADBEEF", "1F334455#1122334455667788", "7FF#", "123#R"):
        can_utils.cansend(frame)

    received = [bus.recv(timeout=RECV_S) for _ in range(4)]
    assert None not in received
    assert [
        (m.arbitration_id, m.is_extended_id, m.is_remote_frame, bytes(m.data), m.dlc, m.channel)
        for m in received
    ] == [
        (0x123, False, False, bytes.fromhex("DEADBEEF"), 4, vcan_channel),
        (0x1F334455, True, False, bytes.fromhex("1122334455667788"), 8, vcan_channel),
        (0x7FF, False, False, b"", 0, vcan_channel),
        (0x123, False, True, b"", 0, vcan_channel),
    ]


def test_python_can_frames_in_a_candump_log_read_back_with_logreader(
    open_bus, can_utils, vcan_channel: str
) -> None:
    capture = can_utils.candump()
    bus = open_bus()
    sent = [
        can.Message(arbitration_id=0x123, data=bytes.fromhex("DEADBEEF"), is_extended_id=False),
        can.Message(arbitration_id=0x1F334455, data=bytes(range(8)), is_extended_id=True),
        can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x010, data=b"\x00\xff", is_extended_id=False),
    ]
    started = time.time()
    for message in sent:
        bus.send(message)
    capture.wait_for_frames(len(sent))
    capture.stop()
    stopped = time.time()

    with can.LogReader(capture.path) as reader:
        logged = [m for m in reader if m.arbitration_id != capture.SYNC_ID]
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data), m.channel) for m in logged] == [
        (m.arbitration_id, m.is_extended_id, bytes(m.data), vcan_channel) for m in sent
    ]
    stamps = [m.timestamp for m in logged]
    assert all(a < b for a, b in itertools.pairwise(stamps))
    assert started <= stamps[0] and stamps[-1] <= stopped


def test_candump_filter_logs_only_the_selected_id(open_bus, can_utils) -> None:
    capture = can_utils.candump("123:7FF")
    bus = open_bus()
    for can_id in (0x122, 0x123, 0x124, 0x123):
        bus.send(can.Message(arbitration_id=can_id, data=[can_id & 0xFF], is_extended_id=False))
    capture.sync(bus)
    capture.stop()

    lines = capture.frame_lines()
    assert [line.split()[2] for line in lines] == ["123#23", "123#23"]
