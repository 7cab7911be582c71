"""The product on real SocketCAN: the simulated ECU as its own process on vcan0, the bridge in
another (this test process, or a `hil-tune lap` child), can-utils as independent clients.

Why here and not only on python-can's virtual bus: the car's bus is SocketCAN. These tests show
that the protocol holds across processes and the kernel (kernel timestamps, one socket per node,
frames from foreign senders), and that the bus is readable by tools that know only the DBC.

Budget: the guest runs Python ~12x slower and each child Python costs ~13 s of imports, so one
ECU process serves the whole module, one full lap is checked by several tests, and the ECU paces
laps at TIME_SCALE.

What is on the wire is checked with :class:`BusWatch`, an independent socket that decodes with
plain cantools (no E2E checks), never with the product's own view of what it did.
"""

from __future__ import annotations

import itertools
import json
import re
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Self

import can
import numpy as np
import pytest
from cantools.errors import Error as CantoolsError
from guest_timing import child_start_timeout, guest_timing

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
    dbc_path,
    e2e,
    load_database,
    quantise,
    set_crc,
)
from dbc.database import data_id, message
from dbc.theta import to_normalised, to_physical
from hil_bridge.client import LOOP_STALE_S, SyncEcuClient
from hil_bridge.recorder import LapResult
from hil_bridge.replay import replay_file
from sim_ecu.lap import simulate_laps
from sim_ecu.scenarios import get_scenario

if TYPE_CHECKING:
    from conftest import CanUtils, ChildProcess

SCENARIO = "test-vehicle"
THETA = (0.3, 0.1, 0.3, 0.7, 0.6, 0.3)  # completes a test-vehicle lap (34.8 s, 3480 samples)
THETA_ARG = ",".join(f"{v:g}" for v in THETA)
# Lap pace: 2x real time (a 36 s lap in 18 s of wall time at best). The guest's ECU manages ~4x
# on an idle host, but with the host loaded by other jobs it ran at ~1x even when asked for 4x;
# at 2x the ECU and the bridge need half the CPU per second that 4x needs.
TIME_SCALE = 2.0
# Every limit below comes from the guest's timing measured at the start of the session
# (conftest.GuestTiming): tolerances the product must meet are 10x the longest scheduling stall
# measured (at least the floor given), hang guards scale with the measured slowdown.
TIMING = guest_timing()
# The ECU's heartbeat timeout, and the bridge's lease (how long its event loop may stall before
# its heartbeat stops), for tests that are not about the car's 0.2 s: the fallback itself is
# the same with any timeout. (With the bridge's old heartbeat thread, gaps of up to 248 ms were
# measured on the wire in the loaded guest, and a CI run lost its lap to HEARTBEAT_LOST with 1 s;
# the heartbeat is now sent by the kernel, see hil_bridge/heartbeat.py.)
HEARTBEAT_TIMEOUT_S = TIMING.tolerance(1.0)
BRIDGE_LEASE_S = TIMING.tolerance(1.0)
# The bridge's default ack timeout (0.6 s: the set window + 0.1 s) is as tight; a retry would
# hide what test 1 checks.
ACK_TIMEOUT_S = TIMING.tolerance(1.0)
CHILD_START_S = child_start_timeout()
LAP_WALL_LIMIT_S = TIMING.hang_guard(60.0)
WAIT_S = TIMING.hang_guard(10.0)  # for a frame that must come (hang guard)
CLIENT = {"ack_timeout": ACK_TIMEOUT_S, "loop_stale_s": BRIDGE_LEASE_S}
TELEMETRY = ("TELEM_TRACKING", "TELEM_STEER", "TELEM_PROGRESS")


# -- an independent observer on the bus ----------------------------------------------------------


@dataclass(frozen=True)
class Seen:
    """One frame another node put on the bus, decoded by plain cantools."""

    index: int  # position in the order this socket received frames
    name: str
    signals: dict[str, float]
    timestamp: float  # kernel receive timestamp (time.time() clock)


class BusWatch:
    """A socket of its own that records chosen messages (kernel filters), decoded with cantools
    only: what really was on the wire, independent of the product's codec and counters."""

    def __init__(self, channel: str, *names: str) -> None:
        self._db = load_database()
        self._ids = {message(n).frame_id: n for n in names}
        filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in self._ids]
        self.bus = can.Bus(interface="socketcan", channel=channel, can_filters=filters)
        self._seen: list[Seen] = []
        self._changed = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bus-watch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            frame = self.bus.recv(0.05)
            if frame is None or frame.arbitration_id not in self._ids:
                continue
            try:
                signals = self._db.decode_message(
                    frame.arbitration_id, bytes(frame.data), decode_choices=False
                )
            except (CantoolsError, ValueError):  # a malformed foreign frame: not recorded
                continue
            with self._changed:
                name = self._ids[frame.arbitration_id]
                self._seen.append(Seen(len(self._seen), name, dict(signals), frame.timestamp))
                self._changed.notify_all()

    def frames(
        self, *names: str, after: Seen | None = None, since: float = 0.0
    ) -> list[Seen]:
        """Recorded frames of `names` (all if none given) after a frame / from a kernel time."""
        first = after.index + 1 if after is not None else 0
        with self._changed:
            return [
                s for s in self._seen[first:]
                if (not names or s.name in names) and s.timestamp >= since
            ]

    def wait_for(
        self,
        name: str,
        *,
        after: Seen | None = None,
        since: float = 0.0,
        timeout: float = WAIT_S,
        **expected: float,
    ) -> Seen:
        """The first frame of `name` with the `expected` signal values (after/since as in
        :meth:`frames`); fails with what was seen if none comes within `timeout`."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while True:
                for s in self.frames(name, after=after, since=since):
                    if all(s.signals.get(k) == v for k, v in expected.items()):
                        return s
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    tail = [(s.name, s.signals) for s in self.frames(name)[-5:]]
                    pytest.fail(f"no {name} with {expected} within {timeout} s; last seen: {tail}")
                self._changed.wait(min(remaining, 0.1))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.bus.shutdown()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- the ECU process, shared by the module ------------------------------------------------------


class EcuService:
    """`python -m sim_ecu` on the test channel, started on first use and kept for the module.

    Why stoppable: the fault-injection test runs an ECU of its own on the same bus, and two
    ECUs would both answer the bridge.
    """

    def __init__(self, spawn: Callable[..., ChildProcess], channel: str) -> None:
        self._spawn = spawn
        self._channel = channel
        self.child: ChildProcess | None = None

    def ensure_running(self) -> ChildProcess:
        child = self.child
        if child is not None and child.popen.poll() is not None:
            pytest.fail(f"the sim-ecu process died ({child.popen.returncode}):\n{child.output}")
        if child is None:
            child = self._spawn(
                "-m", "sim_ecu", "--interface", "socketcan", "--channel", self._channel,
                "--scenario", SCENARIO, "--time-scale", f"{TIME_SCALE:g}",
                "--heartbeat-timeout", f"{HEARTBEAT_TIMEOUT_S:g}",
            )
            child.wait_for_line(r"^sim-ecu ready on socketcan:", timeout=CHILD_START_S)
            self.child = child
        return child

    def stop(self) -> None:
        if self.child is not None:
            status = self.child.stop()
            output = self.child.output
            self.child = None
            assert status == 0, f"sim-ecu did not stop cleanly ({status}):\n{output}"
            assert re.search(r"sim-ecu stopped: .* 0 send errors", output), output


@pytest.fixture(scope="module")
def ecu_service(spawn_python_for_module, vcan_channel: str) -> Iterator[EcuService]:
    service = EcuService(spawn_python_for_module, vcan_channel)
    yield service
    service.stop()


@pytest.fixture
def ecu_process(ecu_service: EcuService) -> ChildProcess:
    """The simulated ECU running as its own process on the bus."""
    return ecu_service.ensure_running()


@pytest.fixture
def bus_without_ecu_process(ecu_service: EcuService, vcan_channel: str) -> None:
    """No ECU process on the bus (checked: no HB_ECU for 0.5 s)."""
    ecu_service.stop()
    with BusWatch(vcan_channel, "HB_ECU") as watch:
        time.sleep(0.5)
        assert not watch.frames(), "another node sends HB_ECU on the test channel"


#: The kernel's default receive buffer (~0.2 MB, ~270 CAN frames, < 0.5 s of a 2x lap) overflowed
#: on the bridge's socket when the loaded guest starved the bridge (measured: 118 and 256 samples
#: lost in a lap). The bridge's buses here get room for seconds of telemetry.
BRIDGE_RCVBUF_BYTES = 8 * 1024 * 1024
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # Linux; root may exceed rmem_max


def with_large_receive_buffer(bus: can.BusABC) -> can.BusABC:
    """`bus` (socketcan) with a receive buffer of BRIDGE_RCVBUF_BYTES (root in the guest)."""
    sock = bus.socket  # type: ignore[attr-defined]
    sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, BRIDGE_RCVBUF_BYTES)
    assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= BRIDGE_RCVBUF_BYTES
    return bus


@dataclass(frozen=True)
class Simulated:
    """What `simulate_laps` gives for THETA as the ECU applies it (quantised)."""

    cost: float
    n_samples: int
    lap_time: float


@pytest.fixture(scope="module")
def simulated() -> Simulated:
    applied = quantise(to_physical(np.array(THETA)).tolist())
    theta = np.clip(to_normalised(np.array(applied)), 0.0, 1.0)
    sc = get_scenario(SCENARIO)
    res = simulate_laps(np.array([theta]), sc.params, effects=sc.effects)
    assert bool(res.completed[0])
    return Simulated(float(res.cost[0]), int(res.n_samples[0]), float(res.lap_time[0]))


def hil_tune_lap(spawn: Callable[..., ChildProcess], channel: str) -> ChildProcess:
    """`hil-tune lap` as the bridge process on the bus."""
    return spawn(
        "-m", "hil_bridge.cli", "lap", "--interface", "socketcan", "--channel", channel,
        "--theta", THETA_ARG, "--json",
    )


def lap_end(watch: BusWatch, running: Seen) -> Seen:
    """The ECU's first end-of-lap status after `running`."""
    ends = (LapState.COMPLETED, LapState.FAILED, LapState.ABORTED)
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        for s in watch.frames("LAP_STATUS", after=running):
            if s.signals["state"] in ends:
                return s
        time.sleep(0.05)
    pytest.fail(f"the lap did not end: last status {watch.frames('LAP_STATUS')[-1].signals}")


def heartbeat_gaps(watch: BusWatch, since: Seen) -> str:
    """The longest gaps between tool heartbeats on the wire (diagnosis of a fallback)."""
    stamps = [b.timestamp for b in watch.frames("HB_TOOL", after=since)]
    gaps = sorted((b - a for a, b in itertools.pairwise(stamps)), reverse=True)[:5]
    return f"{len(stamps)} HB_TOOL seen, longest gaps (ms): {[round(g * 1e3) for g in gaps]}"


# -- 1. parameter write ------------------------------------------------------------------------


def test_a_parameter_write_is_acknowledged_with_the_crc_of_the_applied_set(
    ecu_process, open_bus, vcan_channel: str
) -> None:
    applied = quantise(to_physical(np.array(THETA)).tolist())
    with (
        BusWatch(vcan_channel, "PARAM_ACK", "HB_ECU") as watch,
        SyncEcuClient(open_bus(), **CLIENT) as client,
    ):
        written = client.write_params(THETA)
        ack = watch.wait_for("PARAM_ACK", set_id=written.set_id)
        heartbeat = watch.wait_for("HB_ECU", after=ack, active_set_id=written.set_id)
    # first attempt: the ECU forgot the previous tool's E2E counters, nothing was a "duplicate"
    assert written.attempts == 1
    assert written.theta_physical == tuple(applied)
    assert written.set_crc == set_crc(written.set_id, applied)
    # the ECU process really sent that acknowledgement, with the CRC of what it applied
    assert ack.signals["status"] == AckStatus.ACCEPTED
    assert ack.signals["reason"] == NackReason.NONE
    assert ack.signals["set_crc"] == written.set_crc
    assert heartbeat.signals["mode"] == EcuMode.NORMAL


# -- 1b. the same write over XCP on CAN (pyxcp master, the packaged A2L) ---------------------------


def test_an_xcp_write_is_applied_and_read_back_over_socketcan(
    ecu_process, open_bus, vcan_channel: str
) -> None:
    """θ written by the bridge's pyxcp master to the ECU process's XCP slave over vcan0: the ECU
    announces the set in HB_ECU, and an independent socket sees only positive XCP responses."""
    from dbc.xcp import CAN_ID_MASTER, CAN_ID_SLAVE, PID_RES
    from hil_bridge.xcp_writer import XcpParamWriter

    applied = quantise(to_physical(np.array(THETA)).tolist())
    xcp_ids = [{"can_id": i, "can_mask": 0x7FF, "extended": False}
               for i in (CAN_ID_MASTER, CAN_ID_SLAVE)]
    raw = can.Bus(interface="socketcan", channel=vcan_channel, can_filters=xcp_ids)
    try:
        with (
            BusWatch(vcan_channel, "HB_ECU") as watch,
            SyncEcuClient(open_bus(), writer=XcpParamWriter(timeout=2.0)) as client,
        ):
            written = client.write_params(THETA)
            watch.wait_for("HB_ECU", active_set_id=written.set_id, timeout=5.0)
        frames = []
        while (frame := raw.recv(0.5)) is not None:
            frames.append(frame)
    finally:
        raw.shutdown()
    assert written.theta_physical == tuple(applied)
    commands = [f for f in frames if f.arbitration_id == CAN_ID_MASTER]
    answers = [f for f in frames if f.arbitration_id == CAN_ID_SLAVE]
    # CONNECT, SET_MTA, 7 DOWNLOADs, 7 SHORT_UPLOADs, DISCONNECT: one answer each, all positive
    assert len(commands) == len(answers) == 17
    assert all(f.data[0] == PID_RES for f in answers)


# -- 2 and 6. one full lap, captured by candump, with bad frames injected by cansend ---------------
#
# The bridge here is this test process (SyncEcuClient, no MCAP log), which also gives the
# bridge's own samples to compare with. `hil-tune lap --log` as the bridge could not keep up in
# the guest at 2x real time (measured: batches of 128 frames took up to 0.9 s with the log, so
# the client withheld its heartbeat and the ECU aborted the lap, HEARTBEAT_LOST).


@dataclass(frozen=True)
class DrivenLap:
    result: LapResult  # what the bridge made of the lap
    capture: Path  # `candump -L` of the whole bus meanwhile
    injected: tuple[str, ...]  # frames sent with cansend during the lap
    running_at: float  # kernel timestamps of the ECU's RUNNING and COMPLETED status
    completed_at: float
    heartbeat: str  # how the bridge sent HB_TOOL (its health report)
    beats: tuple[Seen, ...]  # HB_TOOL on the wire from RUNNING to the end of the lap


def _bad_crc_tracking_frame() -> str:
    """A TELEM_TRACKING frame (counter outside any lap) whose E2E CRC is wrong."""
    frame = Codec().encode("TELEM_TRACKING", {"sample_counter": 65000, "e_y": 1.0, "e_psi": 0.1})
    data = bytearray(frame.data)
    data[0] ^= 0xFF
    assert not e2e.crc_ok(data, data_id(message("TELEM_TRACKING")))
    return f"{frame.arbitration_id:03X}#{data.hex().upper()}"


@pytest.fixture(scope="module")
def driven_lap(
    ecu_service: EcuService, can_utils_for_module: CanUtils, vcan_channel: str
) -> DrivenLap:
    ecu_service.ensure_running()
    injected = (
        _bad_crc_tracking_frame(),
        f"{message('TELEM_STEER').frame_id:03X}#0A0B0C",  # 3 bytes: wrong DLC
    )
    capture = can_utils_for_module.candump(name="lap.log")
    bus = with_large_receive_buffer(can.Bus(interface="socketcan", channel=vcan_channel))
    with (
        BusWatch(vcan_channel, "LAP_STATUS", "HB_TOOL") as watch,
        SyncEcuClient(bus, **CLIENT) as client,
        ThreadPoolExecutor(1) as pool,
    ):
        written = client.write_params(THETA)
        t0 = time.time()
        lap = pool.submit(client.run_lap, timeout=LAP_WALL_LIMIT_S)
        running = watch.wait_for("LAP_STATUS", since=t0, state=LapState.RUNNING)
        for frame in injected:
            can_utils_for_module.cansend(frame)
        result = lap.result()
        heartbeat = client.health.heartbeat
        end = lap_end(watch, running)
        if end.signals["state"] != LapState.COMPLETED:
            pytest.fail(f"the lap ended {end.signals}: {result.summary()}; "
                        f"{heartbeat_gaps(watch, running)}", pytrace=False)
        capture.sync(watch.bus)  # everything sent before is in the capture file now
    bus.shutdown()
    capture.stop()
    assert result.set_id == written.set_id
    print(f"full lap: {end.timestamp - running.timestamp:.2f} s wall at time scale "
          f"{TIME_SCALE:g}; {heartbeat_gaps(watch, running)}")
    beats = tuple(b for b in watch.frames("HB_TOOL", after=running) if b.index < end.index)
    return DrivenLap(result, capture.path, injected, running.timestamp, end.timestamp,
                     heartbeat, beats)


def test_a_lap_over_socketcan_scores_like_the_simulation(
    driven_lap: DrivenLap, simulated: Simulated
) -> None:
    result = driven_lap.result
    assert result.status == "completed", result.reason
    assert result.n_samples == simulated.n_samples
    assert list(result.k) == list(range(simulated.n_samples))
    assert result.stats.lost_samples == 0
    assert result.lap_time == pytest.approx(simulated.lap_time, abs=1e-3)
    assert result.cost == pytest.approx(simulated.cost, rel=1e-3)
    print(f"J over CAN {result.cost:.6f}, simulate_laps {simulated.cost:.6f} "
          f"(rel. diff {abs(result.cost / simulated.cost - 1):.2e})")


def test_malformed_frames_injected_with_cansend_are_counted_and_ignored(
    driven_lap: DrivenLap,
) -> None:
    result = driven_lap.result
    stats = result.stats
    assert result.status == "completed"
    assert stats.crc_errors == 1
    assert stats.rejected_frames == 2  # the bad CRC and the wrong DLC, nothing else
    assert stats.lost_samples == 0 and stats.duplicated == 0
    assert stats.telemetry_frames == 3 * result.n_samples  # neither reached the lap
    # they really were on the bus during the lap
    with can.LogReader(driven_lap.capture) as reader:
        logged = {
            f"{m.arbitration_id:03X}#{bytes(m.data).hex().upper()}": m.timestamp for m in reader
        }
    for frame in driven_lap.injected:
        assert driven_lap.running_at < logged[frame] < driven_lap.completed_at, frame


def _cantools_decode(capture: Path) -> dict[str, dict[int, dict[str, float]]]:
    """`cantools decode --single-line` (the CLI) over a candump log: message -> counter ->
    signals of the first frame with that counter, for the telemetry frames."""
    cantools_cli = Path(sys.executable).with_name("cantools")
    with capture.open() as stdin:
        out = subprocess.run(
            [str(cantools_cli), "decode", "--single-line", str(dbc_path())],
            stdin=stdin, capture_output=True, text=True, check=True,
            # a Python start-up (cantools' imports) plus decoding ~11,000 lines
            timeout=CHILD_START_S + TIMING.hang_guard(60.0),
        ).stdout
    decoded: dict[str, dict[int, dict[str, float]]] = {name: {} for name in TELEMETRY}
    pattern = re.compile(r" :: (TELEM_\w+)\((.*)\)$")
    for line in out.splitlines():
        if not (match := pattern.search(line)):
            continue
        signals = {}
        for field in match.group(2).split(", "):
            key, value = field.split(": ")
            signals[key] = float(value.split()[0])
        decoded[match.group(1)].setdefault(int(signals["sample_counter"]), signals)
    return decoded


def test_a_candump_capture_decodes_with_the_cantools_cli_to_the_bridges_samples(
    driven_lap: DrivenLap,
) -> None:
    result = driven_lap.result
    by_cantools = _cantools_decode(driven_lap.capture)
    tracking, steer = by_cantools["TELEM_TRACKING"], by_cantools["TELEM_STEER"]
    assert set(result.k) <= set(tracking) and set(result.k) <= set(steer)
    # every sample, not just a few: both decode the same bits with the same DBC
    for i, k in enumerate(result.k):
        assert (tracking[k]["e_y"], tracking[k]["e_psi"], steer[k]["delta"]) == pytest.approx(
            (result.e_y[i], result.e_psi[i], result.delta[i]), abs=1e-12
        ), k
    some = [0, len(result.k) // 2, len(result.k) - 1]
    print("k, e_y, e_psi, delta by the cantools CLI:", [
        (k, tracking[k]["e_y"], tracking[k]["e_psi"], steer[k]["delta"]) for k in some
    ])


def test_the_candump_capture_replays_to_the_live_cost(driven_lap: DrivenLap) -> None:
    live = driven_lap.result
    laps, note = replay_file(driven_lap.capture)
    assert note is None, note
    assert len(laps) == 1, [lap.result.summary() for lap in laps]
    replayed = laps[0].result
    assert replayed.status == "completed", replayed.reason
    assert replayed.cost == live.cost  # exactly: the same frames through the same codec
    assert replayed.n_samples == live.n_samples
    assert replayed.theta_physical == live.theta_physical  # θ read back from PARAM_SET frames
    assert (replayed.stats.crc_errors, replayed.stats.rejected_frames) == (1, 2)


def test_the_kernel_sends_the_bridges_heartbeat_with_its_e2e_counter_stepping_by_one(
    driven_lap: DrivenLap,
) -> None:
    """On SocketCAN the bridge's HB_TOOL comes from the kernel's broadcast manager, cycling
    through the 16 precomputed frames of one counter cycle; renewing its lease (every ~50 ms)
    must neither reset nor skip the frame index, or the ECU would drop duplicates."""
    assert driven_lap.heartbeat == "kernel-bcm"
    beats = driven_lap.beats
    lap_s = driven_lap.completed_at - driven_lap.running_at
    assert len(beats) >= 0.9 * lap_s / 0.1  # one per 100 ms, the whole lap long
    steps = [(b.signals["e2e_counter"] - a.signals["e2e_counter"]) % 16
             for a, b in itertools.pairwise(beats)]
    assert set(steps) == {1}, steps
    gaps = sorted(b.timestamp - a.timestamp for a, b in itertools.pairwise(beats))
    print(f"kernel heartbeat over a {lap_s:.1f} s lap: {len(beats)} frames, gaps max "
          f"{gaps[-1] * 1e3:.0f} ms, median {gaps[len(gaps) // 2] * 1e3:.0f} ms")


# -- 3. operator abort ---------------------------------------------------------------------------

ABORT_AT_SAMPLE = 200


def test_an_operator_abort_mid_lap_ends_it_and_stops_the_telemetry(
    ecu_process, open_bus, vcan_channel: str
) -> None:
    with (
        BusWatch(vcan_channel, "LAP_CMD", "LAP_STATUS", "HB_ECU", *TELEMETRY) as watch,
        SyncEcuClient(open_bus(), **CLIENT) as client,
    ):
        client.write_params(THETA)

        def on_sample(sample) -> None:
            if sample.k == ABORT_AT_SAMPLE:
                client.abort(AbortReason.OPERATOR)

        result = client.run_lap(on_sample=on_sample, timeout=LAP_WALL_LIMIT_S)
        abort = watch.wait_for("LAP_CMD", command=LapCommand.ABORT)
        aborted = watch.wait_for("LAP_STATUS", after=abort, state=LapState.ABORTED)
        # frames of one sender arrive in order: once an HB_ECU sent after ABORTED is here, any
        # telemetry the ECU sent before it is here too
        later = watch.wait_for("HB_ECU", since=aborted.timestamp + 0.3)
    assert result.status == "aborted" and result.reason == "OPERATOR"
    assert abort.signals["reason"] == AbortReason.OPERATOR
    assert aborted.signals["reason"] == LapReason.OPERATOR  # echoed
    assert ABORT_AT_SAMPLE <= result.n_samples < 3000
    # nothing between ABORTED and a heartbeat 0.3 s later: the stream stopped, the ECU went on
    assert [s for s in watch.frames(*TELEMETRY, after=aborted) if s.index < later.index] == []
    sent = [s.signals["sample_counter"] for s in watch.frames("TELEM_TRACKING", after=abort)]
    latency = aborted.timestamp - abort.timestamp
    print(f"abort: ABORTED {latency * 1e3:.1f} ms after LAP_CMD ABORT (kernel timestamps), "
          f"{len(sent)} samples in between")
    assert latency < TIMING.tolerance(0.25)  # the ECU handles ABORT between two samples


# -- 4. heartbeat fallback -----------------------------------------------------------------------


def test_a_killed_bridge_makes_the_ecu_abort_and_fall_back_to_its_safe_set(
    ecu_process, spawn_python, open_bus, vcan_channel: str
) -> None:
    names = ("HB_TOOL", "HB_ECU", "LAP_STATUS", "ECU_FAULT", *TELEMETRY)
    with BusWatch(vcan_channel, *names) as watch:
        t0 = time.time()
        bridge = hil_tune_lap(spawn_python, vcan_channel)
        running = watch.wait_for(
            "LAP_STATUS", since=t0, state=LapState.RUNNING, timeout=CHILD_START_S
        )
        watch.wait_for("TELEM_TRACKING", after=running, sample_counter=100)
        killed_at = time.time()
        bridge.popen.kill()  # SIGKILL: no abort, no goodbye; its sockets close, so the
        bridge.popen.wait(WAIT_S)  # kernel's heartbeat op goes with them
        aborted = watch.wait_for("LAP_STATUS", after=running, state=LapState.ABORTED)
        fault = watch.wait_for("ECU_FAULT", after=running,
                               fault_code=FaultCode.HEARTBEAT_LOST_FALLBACK)
        fallback = watch.wait_for("HB_ECU", after=aborted, mode=EcuMode.FALLBACK)
        beats = [b for b in watch.frames("HB_TOOL", after=running) if b.index < aborted.index]
        last_beat = beats[-1]
        later = watch.wait_for("HB_ECU", since=fallback.timestamp + 0.3)
        telemetry_after = [s for s in watch.frames(*TELEMETRY, after=aborted)
                           if s.index < later.index]

        # the tool comes back: NORMAL again, but the safe set stays until a new write
        with SyncEcuClient(open_bus(), **CLIENT) as client:
            cleared = watch.wait_for("ECU_FAULT", after=fault, fault_active=0,
                                     fault_code=FaultCode.HEARTBEAT_LOST_FALLBACK)
            normal = watch.wait_for("HB_ECU", after=cleared, mode=EcuMode.NORMAL)
            written = client.write_params(THETA)

    assert bridge.popen.returncode == -9
    assert aborted.signals["reason"] == LapReason.HEARTBEAT_LOST
    gap = aborted.timestamp - last_beat.timestamp
    print(f"fallback: lap ABORTED {gap * 1e3:.0f} ms after the last tool heartbeat "
          f"(timeout {HEARTBEAT_TIMEOUT_S * 1e3:.0f} ms)")
    # never before the timeout; after it by no more than the guest's scheduling allows
    assert HEARTBEAT_TIMEOUT_S <= gap < HEARTBEAT_TIMEOUT_S + TIMING.tolerance(0.5)
    assert last_beat.timestamp < killed_at + TIMING.tolerance(0.5)  # the kernel stopped too
    assert fault.signals["fault_active"] == 1 and fault.index > last_beat.index
    assert fallback.signals["active_set_id"] == 0
    assert telemetry_after == []
    assert normal.signals["active_set_id"] == 0
    assert written.attempts == 1  # a new tool process is not taken for a duplicate


def test_a_stuck_bridge_is_beaten_for_by_the_kernel_only_for_its_lease(
    ecu_process, open_bus, vcan_channel: str
) -> None:
    """The bridge's event loop blocks mid-lap (as a hung application would; a stopped process,
    SIGSTOP, renews nothing either). Its kernel heartbeat op has a lease that only the loop
    renews: the kernel goes on beating for LOOP_STALE_S, then stops, and the ECU falls back.
    (In-process: a child bridge would cost minutes of imports in a loaded guest.)"""
    block_s = LOOP_STALE_S + HEARTBEAT_TIMEOUT_S + TIMING.tolerance(1.0)
    blocked_at: list[float] = []

    def block_the_loop() -> None:
        blocked_at.append(time.time())
        time.sleep(block_s)  # on the event loop: nothing renews the lease meanwhile

    bus = with_large_receive_buffer(open_bus())
    with (
        BusWatch(vcan_channel, "HB_TOOL", "LAP_STATUS", "HB_ECU", "TELEM_TRACKING") as watch,
        SyncEcuClient(bus, ack_timeout=ACK_TIMEOUT_S) as client,  # the product's lease
        ThreadPoolExecutor(1) as pool,
    ):
        assert client.health.heartbeat == "kernel-bcm"
        client.write_params(THETA)
        t0 = time.time()
        lap = pool.submit(client.run_lap, timeout=LAP_WALL_LIMIT_S)
        running = watch.wait_for("LAP_STATUS", since=t0, state=LapState.RUNNING)
        watch.wait_for("TELEM_TRACKING", after=running, sample_counter=100)
        client._runner.loop.call_soon_threadsafe(block_the_loop)
        aborted = watch.wait_for("LAP_STATUS", after=running, state=LapState.ABORTED,
                                 timeout=WAIT_S + block_s)
        fallback = watch.wait_for("HB_ECU", after=aborted, mode=EcuMode.FALLBACK)
        result = lap.result()
    assert blocked_at, "the loop never ran the blocking call"
    after_block = [b for b in watch.frames("HB_TOOL", since=blocked_at[0])
                   if b.index < aborted.index]
    assert aborted.signals["reason"] == LapReason.HEARTBEAT_LOST
    assert fallback.signals["active_set_id"] == 0
    assert (result.status, result.reason) == ("aborted", "HEARTBEAT_LOST"), result.reason
    # the lease is 10 beats, renewed every ~50 ms: the kernel beats on for about 1 s ...
    assert len(after_block) >= 3, after_block
    beaten_for = after_block[-1].timestamp - blocked_at[0]
    print(f"stuck bridge: {len(after_block)} kernel heartbeats in {beaten_for * 1e3:.0f} ms "
          f"after its loop blocked (lease {LOOP_STALE_S:g} s), then the ECU aborted "
          f"{(aborted.timestamp - after_block[-1].timestamp) * 1e3:.0f} ms after the last")
    # ... and no longer (nothing in the process stopped it: the lease ran out in the kernel)
    assert beaten_for < LOOP_STALE_S + TIMING.tolerance(0.5)
    steps = {(b.signals["e2e_counter"] - a.signals["e2e_counter"]) % 16
             for a, b in itertools.pairwise(after_block)}
    assert steps == {1}


# -- 5. loss detection -----------------------------------------------------------------------------

# The ECU's fault injection is not on its CLI, and kernel filters can only remove whole message
# ids, not single samples. So a small child runs SimEcu with FaultInjection on its own socket: a
# process of its own, like the ECU process elsewhere (SimEcu in a thread of this process shares
# one GIL with the bridge and starves it).
FAULTY_ECU = r"""
import json, signal, sys
from sim_ecu.ecu import SimEcu
from sim_ecu.faults import FaultInjection, SampleSelection

channel, scenario, time_scale, heartbeat_timeout = sys.argv[1:5]
drop = SampleSelection(at=frozenset({500, 1500, 1501}), messages=("TELEM_STEER", "TELEM_PROGRESS"))
ecu = SimEcu(interface="socketcan", channel=channel, scenario=scenario,
             time_scale=float(time_scale), heartbeat_timeout=float(heartbeat_timeout),
             faults=FaultInjection(drop=drop))
signal.signal(signal.SIGTERM, lambda *_: ecu.stop())
print("faulty ecu ready", flush=True)
ecu.run_forever()
print("stats " + json.dumps(ecu.stats.as_dict()), flush=True)
"""
DROPPED_SAMPLES = 3  # k = 500, 1500, 1501, each without its TELEM_STEER and TELEM_PROGRESS


def test_frames_lost_on_the_bus_make_the_lap_invalid_with_the_losses_counted(
    bus_without_ecu_process, spawn_python, open_bus, vcan_channel: str, simulated: Simulated
) -> None:
    ecu = spawn_python("-c", FAULTY_ECU, vcan_channel, SCENARIO, f"{TIME_SCALE:g}",
                       f"{HEARTBEAT_TIMEOUT_S:g}")
    ecu.wait_for_line(r"^faulty ecu ready$", timeout=CHILD_START_S)
    bus = with_large_receive_buffer(open_bus())
    with SyncEcuClient(bus, **CLIENT) as client:
        client.write_params(THETA)
        result = client.run_lap(timeout=LAP_WALL_LIMIT_S)
    assert ecu.stop() == 0, ecu.output
    ecu_stats = json.loads(ecu.wait_for_line(r"^stats (.*)$").group(1))
    stats = result.stats
    assert ecu_stats["samples_sent"] == simulated.n_samples  # the ECU drove the whole lap
    assert ecu_stats["send_errors"] == 0
    assert result.status == "invalid", result.summary()
    assert result.cost is None
    assert result.reason.startswith(f"{DROPPED_SAMPLES} samples lost")
    assert stats.lost_samples == DROPPED_SAMPLES
    assert result.n_samples == simulated.n_samples - DROPPED_SAMPLES
    # per message (STEER, PROGRESS): one gap at 500, one of two frames at 1500-1501
    assert (stats.counter_jumps, stats.lost_frames) == (4, 6)
    assert stats.telemetry_frames == 3 * simulated.n_samples - 6
    assert stats.crc_errors == 0 and stats.duplicated == 0
