"""The tool heartbeat (hil_bridge/heartbeat.py): its frames, the kernel op it asks for, the thread.

The host kernel has no SocketCAN, so the kernel heartbeat is checked here by what it sends to
the broadcast manager (a recording stand-in for the BCM socket); that the kernel does what it
was asked (counters stepping by one on the wire, a stopped or killed bridge's heartbeat ending)
is shown on real SocketCAN in tests/vcan/test_ecu_bridge.py.
"""

from __future__ import annotations

import asyncio
import ctypes
import itertools
import time

import can
import pytest
from can.interfaces.socketcan import constants as bcm
from can.interfaces.socketcan import socketcan as socketcan_module

from dbc import Codec
from hil_bridge.client import LOOP_STALE_S, EcuClient
from hil_bridge.heartbeat import HB_TOOL_ID, KernelHeartbeat, heartbeat_frames
from hil_bridge.simulated_car import embedded_car

HEAD_SIZE = ctypes.sizeof(socketcan_module.BcmMsgHead)
FRAME_SIZE = 16  # struct can_frame


class RecordingBcmSocket:
    """Stands in for a connected BCM socket: records every message sent to the kernel."""

    def __init__(self) -> None:
        self.sent: list[bytes] = []
        self.closed = False

    def send(self, data: bytes) -> int:
        if self.closed:
            raise OSError(9, "closed")
        self.sent.append(bytes(data))
        return len(data)

    def close(self) -> None:
        self.closed = True

    def head(self, i: int):
        return socketcan_module.BcmMsgHead.from_buffer_copy(self.sent[i][:HEAD_SIZE])

    def frames(self, i: int) -> list[can.Message]:
        body = self.sent[i][HEAD_SIZE:]
        out = []
        for k in range(0, len(body), FRAME_SIZE):
            can_id, dlc, _flags, data = socketcan_module.dissect_can_frame(body[k:k + FRAME_SIZE])
            out.append(can.Message(arbitration_id=can_id, is_extended_id=False,
                                   data=data[:dlc]))
        return out


@pytest.fixture
def bcm_socket(monkeypatch) -> RecordingBcmSocket:
    sock = RecordingBcmSocket()
    monkeypatch.setattr(socketcan_module, "create_bcm_socket", lambda channel: sock)
    return sock


def test_the_heartbeat_frames_are_one_e2e_counter_cycle_the_ecu_accepts_in_turn():
    frames = heartbeat_frames()
    assert [f.arbitration_id for f in frames] == [HB_TOOL_ID] * 16
    assert [f.data[1] & 0x0F for f in frames] == list(range(16))
    ecu_side = Codec()
    # two full cycles, as the BCM sends them: every frame valid, none a duplicate or a jump
    for frame in frames + frames:
        assert ecu_side.decode(frame) is not None
    stats = ecu_side.stats
    assert (stats.decoded, stats.rejected, stats.counter_jumps) == (32, 0, 0)


def test_the_kernel_heartbeat_is_a_counted_lease_that_renewals_extend_without_a_restart(
    bcm_socket, monkeypatch
):
    now = [100.0]
    monkeypatch.setattr(time, "monotonic", lambda: now[0])
    beat = KernelHeartbeat("vcan0", period=0.1, lease_s=1.0)
    beat.start()
    head = bcm_socket.head(0)
    assert head.opcode == bcm.CAN_BCM_TX_SETUP
    assert head.flags == bcm.SETTIMER | bcm.STARTTIMER  # first frame at once, then timed
    # a finite count at ival1 and no ival2: the kernel stops by itself after 10 beats
    assert (head.count, head.ival1_tv_sec, head.ival1_tv_usec) == (10, 0, 100_000)
    assert (head.ival2_tv_sec, head.ival2_tv_usec) == (0, 0)
    assert head.can_id == HB_TOOL_ID and head.nframes == 16
    assert [bytes(f.data) for f in bcm_socket.frames(0)] == [
        bytes(f.data) for f in heartbeat_frames()
    ]

    now[0] += 0.05  # the loop renews: only the count, the timer's phase and frame index stay
    beat.renew()
    head = bcm_socket.head(1)
    assert head.flags == bcm.SETTIMER and head.count == 10 and head.nframes == 16
    assert not head.flags & bcm.TX_RESET_MULTI_IDX
    assert (beat.restarts, beat.skipped) == (0, 0)

    now[0] += 0.79  # still well inside the lease: a plain renewal
    beat.renew()
    assert bcm_socket.head(2).flags == bcm.SETTIMER

    now[0] += 2.5  # the loop was stuck: the lease ran out, the kernel stopped beating
    beat.renew()
    head = bcm_socket.head(3)
    assert head.flags == bcm.SETTIMER | bcm.STARTTIMER  # restarted
    assert beat.restarts == 1 and beat.skipped == 15  # 25 periods, 10 of them beaten

    beat.close()
    assert bcm_socket.head(4).opcode == bcm.CAN_BCM_TX_DELETE
    assert bcm_socket.closed


def test_the_lease_follows_the_clients_loop_stale_time(bcm_socket):
    beat = KernelHeartbeat("vcan0", period=0.1, lease_s=2.45)
    beat.start()
    assert bcm_socket.head(0).count == 25
    assert KernelHeartbeat("vcan0", 0.1, LOOP_STALE_S).lease_frames == 10


async def test_on_a_virtual_bus_the_heartbeat_is_a_thread_with_one_counter_sequence():
    with embedded_car("test-vehicle", 0.0, heartbeat_timeout=1.0) as car:
        sniffer = can.Bus(interface="virtual", channel=car.channel)
        client = EcuClient(car.bus)
        await client.start()
        try:
            assert client.health.heartbeat == "thread"
            await client.write_params([0.3, 0.1, 0.3, 0.7, 0.6, 0.3])
            await asyncio.sleep(2.0)
        finally:
            await client.close()
        beats = []
        while (msg := sniffer.recv(0)) is not None:
            if msg.arbitration_id == HB_TOOL_ID:
                beats.append(msg.data[1] & 0x0F)
        sniffer.shutdown()
        assert car.ecu.codec.stats.duplicate == 0
    assert len(beats) >= 10
    assert {(b - a) % 16 for a, b in itertools.pairwise(beats)} == {1}


async def test_a_kernel_heartbeat_is_refused_on_a_bus_that_has_no_kernel():
    bus = can.Bus(interface="virtual", channel="hb-kernel-refused-virtual")
    client = EcuClient(bus, heartbeat="kernel")
    try:
        with pytest.raises(can.CanOperationError, match="SocketCAN"):
            await client.start()
    finally:
        await client.close()
        bus.shutdown()


def test_a_bad_heartbeat_setting_is_refused():
    bus = can.Bus(interface="virtual", channel="hb-bad-setting-virtual")
    try:
        with pytest.raises(ValueError, match="heartbeat"):
            EcuClient(bus, heartbeat="bcm")
        with pytest.raises(ValueError, match="loop_stale_s"):
            EcuClient(bus, loop_stale_s=0)
    finally:
        bus.shutdown()
