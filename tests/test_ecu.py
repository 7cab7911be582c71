"""The simulated ECU on a python-can virtual bus, driven by raw frames from a dbc.Codec as the tool.

The tool here is deliberately not the bridge: an independent, minimal implementation of the
protocol's tool side checks the ECU against the protocol itself (sets, acks, lap commands,
telemetry, heartbeat fallback, injected faults).
"""

from __future__ import annotations

import ctypes
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import numpy as np
import pytest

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
from dbc.lap_contract import FAIL_E_PSI, FAIL_E_Y
from dbc.param_set import ASSEMBLY_TIMEOUT_S
from dbc.theta import SAFE_THETA_NORMALISED, THETA_NAMES, THETA_TABLE, to_normalised, to_physical
from sim_ecu.ecu import SAFE_THETA, SimEcu
from sim_ecu.faults import FaultInjection, SampleSelection
from sim_ecu.lap import LapSetup, simulate_laps, simulate_scenario
from sim_ecu.scenarios import get_scenario
from tuner.objective import lap_cost

REPO = Path(__file__).resolve().parents[1]
TELEMETRY = ("TELEM_TRACKING", "TELEM_STEER", "TELEM_PROGRESS")
GOOD_THETA = SAFE_THETA_NORMALISED  # normalised; completes the lap in every scenario
# weaves: |e_ψ| > 0.12 rad after ~6.5 s, |e_y| < 0.5 m; it would leave the path (|e_y| > 3 m)
# after ~8 s if the heading limit did not stop it
UNSTABLE_THETA = (1.0, 1.0, 0.0, 0.0, 0.0, 1.0)
TIMEOUT = 10.0


def physical(theta_normalised) -> list[float]:
    return to_physical(np.array(theta_normalised)).tolist()


class Tool:
    """The tool end of the bus: sends with its own codec, records every frame it receives."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.codec = Codec()
        self.received: list[tuple[float, str, dict]] = []  # (arrival time, name, signals)
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self.heartbeat_on = threading.Event()
        self.heartbeat_on.set()
        self.last_heartbeat = 0.0
        self._threads = [
            threading.Thread(target=self._receive, daemon=True),
            threading.Thread(target=self._heartbeat, daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _receive(self) -> None:
        while not self._stop.is_set():
            frame = self.bus.recv(0.02)
            if frame is None:
                continue
            decoded = self.codec.decode(frame)
            if decoded is not None:
                with self._cond:
                    self.received.append((time.monotonic(), decoded.name, decoded.signals))
                    self._cond.notify_all()

    def _heartbeat(self) -> None:
        while not self._stop.wait(0.05):
            if self.heartbeat_on.is_set():
                self.send("HB_TOOL")
                self.last_heartbeat = time.monotonic()

    def send(self, name: str, signals: dict | None = None) -> None:
        self.bus.send(self.codec.encode(name, signals or {}))

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        self.bus.shutdown()

    # -- waiting for frames ------------------------------------------------------------------

    def mark(self) -> int:
        with self._cond:
            return len(self.received)

    def wait_for(self, name: str, pred: Callable[[dict], bool] = lambda s: True,
                 since: int = 0, timeout: float = TIMEOUT) -> tuple[int, dict]:
        """The first frame ``name`` at index >= since matching ``pred``: (index, signals)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for i in range(since, len(self.received)):
                    _, n, sig = self.received[i]
                    if n == name and pred(sig):
                        return i, sig
                since = len(self.received)
                left = deadline - time.monotonic()
                if left <= 0:
                    names = sorted({n for _, n, _ in self.received})
                    raise AssertionError(f"no matching {name} within {timeout} s (saw {names})")
                self._cond.wait(left)

    def frames(self, name: str, since: int = 0, until: int | None = None) -> list[dict]:
        with self._cond:
            return [s for _, n, s in self.received[since:until] if n == name]

    # -- protocol steps ----------------------------------------------------------------------

    def write_set(self, theta_phys, set_id: int) -> dict:
        since = self.mark()
        for frame in param_set_frames(self.codec, theta_phys, set_id):
            self.bus.send(frame)
        return self.wait_for("PARAM_ACK", lambda s: s["set_id"] == set_id, since)[1]

    def lap_cmd(self, command: int, set_id: int = 0, reason: int = 0) -> int:
        since = self.mark()
        self.send("LAP_CMD", {"command": int(command), "set_id": set_id, "reason": int(reason)})
        return since

    def wait_state(self, state: int, since: int = 0, timeout: float = TIMEOUT) -> tuple[int, dict]:
        return self.wait_for("LAP_STATUS", lambda s: s["state"] == state, since, timeout)

    def run_lap(self, theta_normalised, set_id: int = 1, timeout: float = 30.0) -> tuple[int, int, dict]:
        """Write, arm, start; wait for the lap to end. (index of START, index of end, status)."""
        ack = self.write_set(physical(theta_normalised), set_id)
        assert ack["status"] == AckStatus.ACCEPTED
        self.wait_state(LapState.ARMED, self.lap_cmd(LapCommand.ARM, set_id))
        start = self.lap_cmd(LapCommand.START)
        end, status = self.wait_for(
            "LAP_STATUS", lambda s: s["state"] in (LapState.COMPLETED, LapState.FAILED,
                                                   LapState.ABORTED), start, timeout)
        return start, end, status


@pytest.fixture
def channel() -> str:
    return f"ecu-test-{uuid.uuid4().hex}"


@pytest.fixture
def rig(channel: str) -> Iterator[Callable[..., tuple[SimEcu, Tool]]]:
    """Factory: a started SimEcu on its own virtual bus and a Tool on the same channel."""
    made: list[tuple[SimEcu, can.BusABC, Tool]] = []

    def _make(**kwargs) -> tuple[SimEcu, Tool]:
        kwargs.setdefault("scenario", "nominal")
        kwargs.setdefault("time_scale", 0.0)
        # a shared machine can stall the process past the real 0.2 s, and the ECU then rightly
        # aborts (HEARTBEAT_LOST); only the heartbeat test asks for the real timeout
        kwargs.setdefault("heartbeat_timeout", 1.0)
        tool = Tool(channel)
        ecu_bus = can.Bus(interface="virtual", channel=channel)
        ecu = SimEcu(ecu_bus, **kwargs).start()
        made.append((ecu, ecu_bus, tool))
        tool.wait_for("HB_ECU")
        return ecu, tool

    yield _make
    for ecu, bus, tool in made:
        ecu.stop()
        tool.close()
        bus.shutdown()
        assert ecu.stats.handler_errors == 0, ecu.stats.last_error


def samples_of(tool: Tool, since: int, until: int | None = None) -> dict[str, list[dict]]:
    return {m: tool.frames(m, since, until) for m in TELEMETRY}


# -- import hygiene and the command line -----------------------------------------------------


def test_ecu_and_its_cli_import_neither_torch_nor_the_application():
    code = (
        "import sys, runpy\n"
        "sys.argv = ['sim_ecu', '--interface', 'socketcan', '--channel', 'vcan0']\n"
        "import sim_ecu.ecu\n"
        "assert 'torch' not in sys.modules, 'import sim_ecu.ecu pulled in torch'\n"
        "try:\n"
        "    runpy.run_module('sim_ecu', run_name='__main__')\n"
        "except SystemExit as e:\n"
        "    code = e.code\n"
        "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith('hil_bridge'))\n"
        "print('EXIT', code, 'BAD', bad)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], check=False, cwd=REPO, capture_output=True, text=True,
                         timeout=60)
    assert "EXIT 2 BAD []" in out.stdout, out.stdout + out.stderr
    # the socketcan failure of this kernel is one clear line, no traceback
    assert "Traceback" not in out.stderr
    assert "no SocketCAN support" in out.stderr


def test_cli_errors_are_one_line_without_traceback():
    for args, expected in (
        (["--scenario", "no-such-car"], "unknown scenario 'no-such-car'"),
        (["--interface", "no-such-if"], 'Unknown interface type "no-such-if"'),
    ):
        argv = ["--interface", "virtual", "--channel", "x", *args]
        out = subprocess.run([sys.executable, "-m", "hil_bridge.cli", "sim-ecu", *argv],
                             check=False, cwd=REPO, capture_output=True, text=True,
                             timeout=60)
        assert out.returncode == 2
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and expected in lines[0], out.stderr


def test_both_entry_points_share_one_parser_and_help_works():
    helps = []
    for argv in (["-m", "sim_ecu", "--help"], ["-m", "hil_bridge.cli", "sim-ecu", "--help"]):
        out = subprocess.run([sys.executable, *argv], check=False, cwd=REPO, capture_output=True,
                             text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        helps.append(out.stdout.split("options:", 1)[1])
    assert helps[0] == helps[1]
    assert "--heartbeat-timeout" in helps[0] and "D+10%" in helps[0]


def test_cli_prints_ready_serves_the_bus_and_stops_cleanly_on_sigterm(channel):
    # a virtual bus only reaches this process, so the check is: ready line, alive, clean exit
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_ecu", "--interface", "virtual", "--channel", channel,
         "--scenario", "study1", "--time-scale", "0"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith(f"sim-ecu ready on virtual:{channel} (scenario study1"), line
        time.sleep(0.3)
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "sim-ecu stopped" in out and "Traceback" not in err


# -- cyclic frames -----------------------------------------------------------------------------


def test_heartbeat_and_status_every_100_ms_in_real_time(rig):
    _ecu, tool = rig(time_scale=1.0)
    since, t0 = tool.mark(), time.monotonic()
    time.sleep(0.55)
    until, periods = tool.mark(), (time.monotonic() - t0) / 0.1
    hb, status = tool.frames("HB_ECU", since, until), tool.frames("LAP_STATUS", since, until)
    assert abs(len(hb) - periods) <= 1.5 and abs(len(status) - periods) <= 1.5
    assert all(h["mode"] == EcuMode.NORMAL and h["active_set_id"] == 0 for h in hb)
    assert all(s["state"] == LapState.IDLE for s in status)


# -- parameter sets ----------------------------------------------------------------------------


def test_set_is_accepted_applied_and_acked_with_the_crc_of_the_quantised_values(rig):
    ecu, tool = rig()
    theta = [v + 1.234e-7 for v in physical(GOOD_THETA)]  # not on the 1e-6 grid
    ack = tool.write_set(theta, 42)
    assert ack["status"] == AckStatus.ACCEPTED and ack["reason"] == NackReason.NONE
    assert ack["set_crc"] == set_crc(42, quantise(theta))
    since = tool.mark()
    tool.wait_for("HB_ECU", lambda s: s["active_set_id"] == 42, since)
    assert ecu.active_theta == pytest.approx(quantise(theta), abs=1e-12)


def test_set_outside_the_controller_table_is_rejected_and_not_applied(rig):
    ecu, tool = rig()
    assert tool.write_set(physical(GOOD_THETA), 3)["status"] == AckStatus.ACCEPTED
    theta = physical(GOOD_THETA)
    theta[0] = THETA_TABLE[0].high + 0.1  # k_p: inside the DBC's [0, 4] but above THETA_TABLE
    ack = tool.write_set(theta, 4)
    assert ack["status"] == AckStatus.REJECTED and ack["reason"] == NackReason.OUT_OF_RANGE
    assert ecu.active_set_id == 3
    # the refused set cannot be armed; the applied one still can
    tool.wait_state(LapState.IDLE, tool.lap_cmd(LapCommand.ARM, 4))
    tool.wait_state(LapState.ARMED, tool.lap_cmd(LapCommand.ARM, 3))


def test_set_while_armed_or_running_is_rejected_lap_active(rig):
    ecu, tool = rig(time_scale=1.0)
    assert tool.write_set(physical(GOOD_THETA), 1)["status"] == AckStatus.ACCEPTED
    tool.wait_state(LapState.ARMED, tool.lap_cmd(LapCommand.ARM, 1))
    ack = tool.write_set(physical(UNSTABLE_THETA), 2)
    assert (ack["status"], ack["reason"]) == (AckStatus.REJECTED, NackReason.LAP_ACTIVE)
    tool.wait_state(LapState.RUNNING, tool.lap_cmd(LapCommand.START))
    ack = tool.write_set(physical(UNSTABLE_THETA), 3)
    assert (ack["status"], ack["reason"]) == (AckStatus.REJECTED, NackReason.LAP_ACTIVE)
    assert ack["set_crc"] == set_crc(3, quantise(physical(UNSTABLE_THETA)))  # what it received
    assert ecu.active_set_id == 1
    tool.wait_state(LapState.ABORTED, tool.lap_cmd(LapCommand.ABORT, reason=AbortReason.OPERATOR))


def test_arm_needs_the_confirmed_set_and_start_needs_armed(rig):
    ecu, tool = rig()
    _, status = tool.wait_state(LapState.IDLE, tool.lap_cmd(LapCommand.ARM, 5))
    assert status["reason"] == LapReason.NO_CONFIRMED_SET
    assert tool.write_set(physical(GOOD_THETA), 5)["status"] == AckStatus.ACCEPTED
    _, status = tool.wait_for("LAP_STATUS", lambda s: s["reason"] == LapReason.NO_CONFIRMED_SET,
                              tool.lap_cmd(LapCommand.ARM, 6))  # not the acknowledged id
    assert status["state"] == LapState.IDLE
    _, status = tool.wait_for("LAP_STATUS", lambda s: s["reason"] == LapReason.NOT_ARMED,
                              tool.lap_cmd(LapCommand.START))
    assert status["state"] == LapState.IDLE
    assert ecu.stats.laps_started == 0


# -- laps ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("scenario", ["nominal", "test-vehicle"])
def test_completed_lap_streams_every_sample_and_bridge_j_matches_the_simulation(rig, scenario):
    _ecu, tool = rig(scenario=scenario)
    start, end, status = tool.run_lap(GOOD_THETA)
    assert (status["state"], status["reason"]) == (LapState.COMPLETED, LapReason.NONE), status
    sc = get_scenario(scenario)
    theta_q = np.clip(to_normalised(np.array(quantise(physical(GOOD_THETA)))), 0.0, 1.0)
    sim = simulate_laps(theta_q[None, :], sc.params, effects=sc.effects)
    n = int(sim.n_samples[0])
    got = samples_of(tool, start, end)
    for name, frames in got.items():
        assert [f["sample_counter"] for f in frames] == list(range(n)), name
    assert not samples_of(tool, end)["TELEM_STEER"]  # nothing after the final status
    assert status["lap_time"] == pytest.approx(sim.lap_time[0], abs=1e-3)
    j_bus = lap_cost(
        np.array([f["e_y"] for f in got["TELEM_TRACKING"]]),
        np.array([f["e_psi"] for f in got["TELEM_TRACKING"]]),
        np.array([f["delta"] for f in got["TELEM_STEER"]]),
        dt=0.01,
    )
    assert j_bus == pytest.approx(sim.cost[0], rel=1e-3)
    progress = [f["progress"] for f in got["TELEM_PROGRESS"]]
    assert progress[0] < 1.0 and progress[-1] > 99.0 and np.all(np.diff(progress) >= 0)
    assert tool.codec.stats.rejected == 0 and tool.codec.stats.lost_frames == 0


def test_destabilising_theta_fails_with_deviation_limit_after_the_failing_sample(rig):
    _ecu, tool = rig(setup=LapSetup(fail_e_psi=10.0))  # the |e_y| limit alone
    start, end, status = tool.run_lap(UNSTABLE_THETA)
    assert (status["state"], status["reason"]) == (LapState.FAILED, LapReason.DEVIATION_LIMIT)
    tracking = tool.frames("TELEM_TRACKING", start, end)
    assert abs(tracking[-1]["e_y"]) > FAIL_E_Y and all(abs(f["e_y"]) <= FAIL_E_Y for f in tracking[:-1])
    assert [f["sample_counter"] for f in tracking] == list(range(len(tracking)))


def test_a_weaving_lap_fails_on_the_heading_limit_with_the_deviation_reason(rig):
    """|e_ψ| > 0.12 rad is a deviation limit like |e_y| > 3 m: FAILED (DEVIATION_LIMIT), not
    LAP_TIMEOUT, right after the first sample beyond it — which is sent."""
    _ecu, tool = rig()
    start, end, status = tool.run_lap(UNSTABLE_THETA)
    assert (status["state"], status["reason"]) == (LapState.FAILED, LapReason.DEVIATION_LIMIT)
    tracking = tool.frames("TELEM_TRACKING", start, end)
    assert abs(tracking[-1]["e_psi"]) > FAIL_E_PSI
    assert all(abs(f["e_psi"]) <= FAIL_E_PSI for f in tracking[:-1])
    assert all(abs(f["e_y"]) < FAIL_E_Y / 2 for f in tracking)  # far inside the 3 m corridor
    assert [f["sample_counter"] for f in tracking] == list(range(len(tracking)))
    assert status["lap_time"] == pytest.approx((len(tracking) - 1) * 0.01, abs=1e-3)


def test_a_lap_beyond_the_time_limit_fails_with_lap_timeout(rig):
    _ecu, tool = rig(setup=LapSetup(max_time_factor=0.05))  # ~1.8 s of a 36 s lap
    start, end, status = tool.run_lap(GOOD_THETA)
    assert (status["state"], status["reason"]) == (LapState.FAILED, LapReason.LAP_TIMEOUT)
    tracking = tool.frames("TELEM_TRACKING", start, end)
    assert all(abs(f["e_y"]) <= FAIL_E_Y and abs(f["e_psi"]) <= FAIL_E_PSI for f in tracking)


def test_a_finished_lap_returns_to_idle_on_the_next_arm_and_runs_again(rig):
    ecu, tool = rig()
    tool.run_lap(UNSTABLE_THETA, set_id=1)
    _, _, status = tool.run_lap(UNSTABLE_THETA, set_id=2)
    assert status["state"] == LapState.FAILED and ecu.stats.laps_started == 2


def test_abort_mid_lap_stops_telemetry_at_once_and_echoes_the_reason(rig):
    ecu, tool = rig(time_scale=5.0)  # 2 ms per sample
    assert tool.write_set(physical(GOOD_THETA), 9)["status"] == AckStatus.ACCEPTED
    tool.wait_state(LapState.ARMED, tool.lap_cmd(LapCommand.ARM, 9))
    start = tool.lap_cmd(LapCommand.START)
    tool.wait_for("TELEM_STEER", lambda s: s["sample_counter"] >= 50, start)
    sent_abort = tool.lap_cmd(LapCommand.ABORT, reason=AbortReason.TOOL_SAFETY)
    end, status = tool.wait_state(LapState.ABORTED, sent_abort)
    assert status["reason"] == AbortReason.TOOL_SAFETY
    time.sleep(0.2)
    assert not samples_of(tool, end)["TELEM_STEER"], "telemetry after ABORTED"
    late = tool.frames("TELEM_STEER", sent_abort, end)
    assert len(late) <= 25  # what was in flight (50 ms of samples), not the rest of the lap
    assert ecu.stats.last_lap_samples < 400  # of ~3600


STALL_HOLD_S = 0.4  # each stall of the test process: twice the ECU's heartbeat timeout


def _stall_the_process(seconds: float = STALL_HOLD_S) -> float:
    """Every Python thread of this process (the tool's heartbeat, the ECU) stops for ``seconds``,
    as in a stall of the embedded car's process: libc's usleep called through ``ctypes.PyDLL``,
    which keeps the GIL for the call (a wall-clock hold, whatever the machine's speed or load).
    Returns how long it held."""
    t0 = time.perf_counter()
    ctypes.PyDLL(None).usleep(int(seconds * 1e6))
    return time.perf_counter() - t0


def _lap_under_the_real_timeout(rig) -> tuple[SimEcu, Tool, int]:
    """A lap running (10 samples in) with the ECU's real 0.2 s timeout; the index of START."""
    ecu, tool = rig(time_scale=5.0, heartbeat_timeout=0.2)
    assert tool.write_set(physical(GOOD_THETA), 3)["status"] == AckStatus.ACCEPTED
    tool.wait_state(LapState.ARMED, tool.lap_cmd(LapCommand.ARM, 3))
    start = tool.lap_cmd(LapCommand.START)
    tool.wait_for("TELEM_STEER", lambda s: s["sample_counter"] >= 10, start)
    return ecu, tool, start


def test_a_stall_of_the_whole_process_is_not_taken_for_the_tools_silence(rig):
    # the embedded car shares its process with the tool: a stall stops the tool's heartbeat and
    # the car alike, and the lap (standing still meanwhile) must go on, not end HEARTBEAT_LOST
    ecu, tool, start = _lap_under_the_real_timeout(rig)
    holds = []
    for _ in range(4):
        holds.append(_stall_the_process())
        time.sleep(0.3)
    _, status = tool.wait_for("LAP_STATUS", lambda s: s["state"] != LapState.RUNNING, start, 30.0)
    assert (status["state"], status["reason"]) == (LapState.COMPLETED, LapReason.NONE)
    assert ecu.stats.stalled_s > 0.5 * sum(holds)


def test_a_silent_tool_is_still_caught_right_after_a_stall(rig):
    # the stall moves the deadline on by the stall alone: a tool that stopped its heartbeat just
    # before it is caught within the timeout after the process runs again
    _, tool, _ = _lap_under_the_real_timeout(rig)
    tool.heartbeat_on.clear()
    since = tool.mark()
    _stall_the_process()
    released = time.monotonic()
    i_abort, status = tool.wait_state(LapState.ABORTED, since)
    assert status["reason"] == LapReason.HEARTBEAT_LOST
    assert tool.received[i_abort][0] - released < 0.2 + 0.15


def test_heartbeat_loss_aborts_applies_the_safe_set_and_reports_the_fault(rig):
    ecu, tool = rig(time_scale=1.0, heartbeat_timeout=0.2)
    assert tool.write_set(physical(GOOD_THETA), 7)["status"] == AckStatus.ACCEPTED
    tool.wait_state(LapState.ARMED, tool.lap_cmd(LapCommand.ARM, 7))
    start = tool.lap_cmd(LapCommand.START)
    tool.wait_for("TELEM_STEER", lambda s: s["sample_counter"] >= 10, start)
    tool.heartbeat_on.clear()
    stopped = time.monotonic()
    since = tool.mark()
    i_abort, status = tool.wait_state(LapState.ABORTED, since)
    aborted_at = tool.received[i_abort][0]
    assert status["reason"] == LapReason.HEARTBEAT_LOST
    assert 0.2 - 0.06 < aborted_at - tool.last_heartbeat and aborted_at - stopped < 0.6
    _, fault = tool.wait_for("ECU_FAULT", since=since)
    assert fault["fault_code"] == FaultCode.HEARTBEAT_LOST_FALLBACK and fault["fault_active"] == 1
    tool.wait_for("HB_ECU", lambda s: s["mode"] == EcuMode.FALLBACK and s["active_set_id"] == 0,
                  since)
    assert ecu.active_theta == SAFE_THETA
    time.sleep(0.1)
    assert not tool.frames("TELEM_STEER", i_abort + 1), "telemetry after the heartbeat abort"
    # heartbeat back: fault cleared, NORMAL on the safe set; the old set must be written again
    back = tool.mark()
    tool.heartbeat_on.set()
    _, fault = tool.wait_for("ECU_FAULT", lambda s: s["fault_active"] == 0, back)
    tool.wait_for("HB_ECU", lambda s: s["mode"] == EcuMode.NORMAL and s["active_set_id"] == 0,
                  back)
    _, status = tool.wait_state(LapState.IDLE, tool.lap_cmd(LapCommand.ARM, 7))
    assert status["reason"] == LapReason.NO_CONFIRMED_SET


def test_safe_set_travels_unchanged_and_drives_a_lap():
    # what the ECU applies is exactly what a tool writing the contract's safe θ would get back
    frames = param_set_frames(Codec(), SAFE_THETA, 1)
    decoded = {k: v for f in frames for k, v in Codec().decode(f)[1].items() if k in THETA_NAMES}
    assert tuple(decoded[n] for n in THETA_NAMES) == SAFE_THETA
    assert max(abs(a - b) for a, b in zip(SAFE_THETA, physical(SAFE_THETA_NORMALISED))) <= 0.5e-6
    # a fallback set must be able to drive: it completes a lap on the nominal and emulated car
    for scenario in ("nominal", "test-vehicle"):
        assert simulate_scenario(np.array([SAFE_THETA_NORMALISED]), scenario).completed[0]


# -- fault injection ------------------------------------------------------------------------------


def _faulty_lap(rig, **faults) -> tuple[SimEcu, Tool, int, int]:
    ecu, tool = rig(faults=FaultInjection(**faults))
    start, end, status = tool.run_lap(UNSTABLE_THETA)  # a short lap: ~650 samples
    assert status["state"] == LapState.FAILED
    return ecu, tool, start, end


def _counters(tool: Tool, name: str, start: int, end: int) -> list[int]:
    return [f["sample_counter"] for f in tool.frames(name, start, end)]


def test_dropped_samples_are_missing_and_show_as_counter_jumps(rig):
    ecu, tool, start, end = _faulty_lap(rig, drop=SampleSelection(every=100))
    n = ecu.stats.last_lap_samples  # incl. the failing sample
    expected = [k for k in range(n) if k % 100 != 99]
    for name in TELEMETRY:
        assert _counters(tool, name, start, end) == expected
    assert tool.codec.stats.lost_frames == 3 * (n // 100)
    assert tool.codec.stats.counter_jumps == 3 * (n // 100)


def test_random_drops_are_seeded_and_match_the_resolved_plan(rig):
    faults = FaultInjection(seed=11, drop=SampleSelection(rate=0.02, messages=("TELEM_STEER",)))
    ecu, tool, start, end = _faulty_lap(rig, **vars(faults))
    n = ecu.stats.last_lap_samples
    plan = FaultInjection(seed=11, drop=SampleSelection(rate=0.02)).for_lap(0, 4000)
    dropped = {k for k in range(n) if plan.hits_frame("drop", "TELEM_STEER", k)}
    assert dropped, "rate 0.02 over ~780 samples should drop some"
    assert set(range(n)) - set(_counters(tool, "TELEM_STEER", start, end)) == dropped
    assert _counters(tool, "TELEM_TRACKING", start, end) == list(range(n))  # only STEER hit
    other = FaultInjection(seed=12, drop=SampleSelection(rate=0.02)).for_lap(0, 4000)
    assert other.hits["drop"] != plan.hits["drop"]


def test_duplicated_frames_are_detected_as_duplicates(rig):
    ecu, tool, start, end = _faulty_lap(rig, duplicate=[5, 9])
    n = ecu.stats.last_lap_samples
    for name in TELEMETRY:
        assert _counters(tool, name, start, end) == list(range(n))  # the copies were dropped
    assert tool.codec.stats.duplicate == 6


def test_reordered_neighbours_arrive_swapped(rig):
    _ecu, tool, start, end = _faulty_lap(rig, reorder=[7])
    got = _counters(tool, "TELEM_TRACKING", start, end)
    assert got[:10] == [0, 1, 2, 3, 4, 5, 6, 8, 7, 9]


def test_corrupted_frames_fail_the_crc_at_the_receiver(rig):
    _ecu, tool, start, end = _faulty_lap(rig, corrupt=SampleSelection(at=[3, 4], messages=(
        "TELEM_TRACKING", "TELEM_STEER")))
    got = _counters(tool, "TELEM_TRACKING", start, end)
    assert 3 not in got and 4 not in got and 5 in got
    assert 3 in _counters(tool, "TELEM_PROGRESS", start, end)
    assert tool.codec.stats.bad_crc == 4


def test_error_frames_reach_the_receiver_as_error_frames(channel, rig):
    # the virtual bus delivers error frames like any other; a raw listener sees their flag
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        _ecu, tool, _start, _end = _faulty_lap(rig, error_frames=[2, 3])
        seen = []
        while (frame := listener.recv(0.0)) is not None:
            seen.append(frame)
        assert sum(f.is_error_frame for f in seen) == 2
        assert tool.codec.stats.not_data_frame == 2  # counted by the codec, never raised
    finally:
        listener.shutdown()


def test_silent_ecu_stops_sending_everything_from_sample_k(rig):
    _ecu, tool = rig(faults=FaultInjection(silent_from=100))
    assert tool.write_set(physical(UNSTABLE_THETA), 1)["status"] == AckStatus.ACCEPTED
    tool.wait_state(LapState.ARMED, tool.lap_cmd(LapCommand.ARM, 1))
    start = tool.lap_cmd(LapCommand.START)
    tool.wait_for("TELEM_STEER", lambda s: s["sample_counter"] == 99, start)
    time.sleep(0.4)  # several heartbeat and status periods
    silent_from = tool.mark()
    time.sleep(0.3)
    assert tool.mark() == silent_from, "the silent ECU still sent frames"
    assert max(_counters(tool, "TELEM_STEER", start, silent_from)) == 99


def _ack_or_none(tool: Tool, theta, set_id: int) -> dict | None:
    since = tool.mark()
    for frame in param_set_frames(tool.codec, theta, set_id):
        tool.bus.send(frame)
    try:
        return tool.wait_for("PARAM_ACK", lambda s: s["set_id"] == set_id, since, timeout=0.3)[1]
    except AssertionError:
        return None


@pytest.mark.parametrize("fault", ["nack_sets", "unanswered_sets", "wrong_crc_sets"])
def test_parameter_set_faults_hit_the_next_set_only(rig, fault):
    ecu, tool = rig(faults=FaultInjection(**{fault: 1}))
    theta = physical(GOOD_THETA)
    first = _ack_or_none(tool, theta, 1)
    if fault == "nack_sets":
        assert (first["status"], first["reason"]) == (AckStatus.REJECTED, NackReason.INTERNAL)
        assert ecu.active_set_id == 0  # not applied
    elif fault == "unanswered_sets":
        assert first is None
    else:
        assert first["status"] == AckStatus.ACCEPTED
        assert first["set_crc"] != set_crc(1, quantise(theta))
    second = _ack_or_none(tool, theta, 2)
    assert second["status"] == AckStatus.ACCEPTED
    assert second["set_crc"] == set_crc(2, quantise(theta))


@pytest.mark.parametrize("sent", [1, 2], ids=["B and C lost", "C lost"])
def test_a_set_whose_last_frames_never_come_is_nacked_timeout_when_its_window_closes(rig, sent):
    """Every set started is answered: without the ECU's own expiry, a set whose PARAM_SET_C was
    lost was never answered at all (the window was only checked when a later frame came)."""
    ecu, tool = rig()
    frames = param_set_frames(tool.codec, physical(GOOD_THETA), 7)
    since, t0 = tool.mark(), time.monotonic()  # the window opens when the ECU gets A: later
    for frame in frames[:sent]:
        tool.bus.send(frame)
    i, ack = tool.wait_for("PARAM_ACK", lambda s: s["set_id"] == 7, since, timeout=2.0)
    at = tool.received[i][0] - t0
    assert (ack["status"], ack["reason"], ack["set_crc"]) == (AckStatus.REJECTED,
                                                             NackReason.TIMEOUT, 0)
    assert ASSEMBLY_TIMEOUT_S <= at < ASSEMBLY_TIMEOUT_S + 0.1, at  # as it closes (the bridge
    # allows 0.1 s: hil_bridge.client.ACK_MARGIN_S)
    assert ecu.active_set_id == 0  # nothing applied
    for frame in frames[sent:]:  # the rest of an answered set, arriving late: ignored
        tool.bus.send(frame)
    time.sleep(0.1)
    assert len(tool.frames("PARAM_ACK", since)) == 1


def test_frames_for_other_nodes_and_garbage_never_disturb_the_ecu(rig):
    ecu, tool = rig()
    tool.bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\x01"))  # unknown id
    tool.bus.send(can.Message(arbitration_id=0x1FFFFFF0, is_extended_id=True))  # other node
    bad = tool.codec.encode("LAP_CMD", {"command": int(LapCommand.ARM), "set_id": 1, "reason": 0})
    bad.data = bytearray(bad.data)
    bad.data[2] ^= 0xFF  # bad CRC
    tool.bus.send(bad)
    tool.bus.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=b"\x00"))  # LAP_CMD, wrong DLC
    assert tool.write_set(physical(GOOD_THETA), 1)["status"] == AckStatus.ACCEPTED
    assert ecu.codec.stats.bad_crc == 1 and ecu.codec.stats.wrong_dlc == 1
    assert ecu.stats.frames_ignored == 2
    assert ecu.state == LapState.IDLE
