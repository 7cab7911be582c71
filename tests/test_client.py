"""The ECU client against the real simulated ECU (sim_ecu.ecu.SimEcu) on a python-can virtual bus.

Every test drives the whole protocol through the real codec and DBC; faults come from the ECU's
own fault injection, and what is on the bus is checked with an independent bus object (a
sniffer) on the same channel. Laps run as fast as the ECU can go (time_scale 0) unless the test
needs time to act mid-lap.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
import threading
import time
from contextlib import asynccontextmanager

import can
import numpy as np
import pytest

from dbc import AbortReason, Codec, LapCommand, LapReason, LapState, NackReason, quantise
from dbc.database import message
from dbc.envelope import Envelope, EnvelopeError
from dbc.lap_contract import FAIL_E_PSI, FAIL_E_Y, limit_crossed
from dbc.param_set import ASSEMBLY_TIMEOUT_S
from dbc.theta import to_normalised, to_physical
from hil_bridge.client import (
    ACK_TIMEOUT_S,
    START_TIMEOUT_S,
    AckTimeout,
    EcuClient,
    NoConfirmedSet,
    ParamRejected,
    SyncEcuClient,
)
from hil_bridge.mcap_log import EventKind, McapLogReader, McapLogWriter
from hil_bridge.recorder import LapRecorder
from hil_bridge.simulated_car import embedded_car
from sim_ecu.faults import NO_FAULTS, FaultInjection
from sim_ecu.lap import LapSetup, simulate_laps
from sim_ecu.scenarios import get_scenario

GOOD = [0.3, 0.1, 0.3, 0.7, 0.6, 0.3]  # completes a test-vehicle lap (|e_ψ| ≤ 0.08 rad)
FAILING = [0.5] * 6  # weaves: |e_ψ| > 0.12 rad after about 7.5 s (|e_y| < 0.3 m; > 3 m at 15.1 s)
# stiff, weak heading loop: beyond the heading limit at ~4.3 s, > 3 m at ~5.7 s without it (no θ
# leaves the 3 m corridor before it points 0.12 rad off: e_y-only failures need the limit raised)
DRIFTING = [0.91, 0.06, 0.31, 0.03, 0.3, 0.81]
NO_HEADING_LIMIT = LapSetup(fail_e_psi=100.0)


class Sniffer:
    """An independent node on the channel: records (monotonic arrival time, frame)."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.frames: list[tuple[float, can.Message]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None:
                self.frames.append((time.monotonic(), msg))

    def ids(self, arbitration_id: int) -> list[tuple[float, can.Message]]:
        return [(t, m) for t, m in self.frames if m.arbitration_id == arbitration_id]

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.bus.shutdown()


#: The ECU's heartbeat timeout in tests that are not about the heartbeat: on a loaded CI machine a
#: lap test was seen ABORTED, as a process stalled past the real 0.2 s loses its heartbeat and
#: the ECU rightly aborts (HEARTBEAT_LOST) — which is not what those tests check.
RELAXED_HEARTBEAT_S = 1.0


@asynccontextmanager
async def connected(faults: FaultInjection = NO_FAULTS, *, time_scale: float = 0.0,
                    sniff: bool = False, setup: LapSetup = LapSetup(),
                    heartbeat_timeout: float = RELAXED_HEARTBEAT_S, **client_kwargs):
    with embedded_car("test-vehicle", time_scale, faults=faults, setup=setup,
                      heartbeat_timeout=heartbeat_timeout) as car:
        sniffer = Sniffer(car.channel) if sniff else None
        client = EcuClient(car.bus, **client_kwargs)
        await client.start()
        try:
            yield client, car, sniffer
        finally:
            await client.close()
            if sniffer:
                sniffer.close()


def simulated_cost(theta_normalised) -> float:
    sc = get_scenario("test-vehicle")
    res = simulate_laps(np.array([theta_normalised]), sc.params, effects=sc.effects)
    return float(res.cost[0])


@pytest.fixture(scope="module")
def clean_cost() -> float:
    """J of the GOOD θ as the ECU applies it (quantised to the DBC resolution)."""
    applied = quantise(to_physical(np.array(GOOD)).tolist())
    return simulated_cost(np.clip(to_normalised(np.array(applied)), 0, 1))


async def test_completed_lap_scores_like_the_simulation_and_is_logged(tmp_path, clean_cost):
    path = tmp_path / "lap.mcap"
    with McapLogWriter(path) as log:
        async with connected(log=log) as (client, car, _):
            written = await client.write_params(GOOD)
            assert written.attempts == 1 and client.confirmed == written
            health = client.health
            seen = []
            result = await client.run_lap(on_sample=seen.append)
            health_after = client.health
    assert result.status == "completed", result.reason
    assert result.cost == pytest.approx(clean_cost, rel=1e-3)
    assert result.n_samples == len(seen) == car.ecu.stats.samples_sent
    assert [s.k for s in seen] == list(range(result.n_samples))
    assert result.set_id == written.set_id and result.stats.lost_samples == 0
    assert health.ecu_mode == "NORMAL" and health.ecu_heartbeat_age_s < 0.3
    assert health_after.ecu_active_set_id == written.set_id
    assert health_after.ecu_lap_state == "COMPLETED"

    reader = McapLogReader(path)
    kinds = [e.kind for e in reader.events()]
    for kind in (EventKind.PARAM_WRITE, EventKind.PARAM_ACK, EventKind.LAP_ARM,
                 EventKind.LAP_START, EventKind.LAP_END):
        assert kind in kinds
    end = [e for e in reader.events() if e.kind is EventKind.LAP_END][-1]
    assert end.data["cost"] == result.cost
    assert reader.report.complete
    # replay: the raw frames of the log, decoded again, give exactly the live J
    codec, rec = Codec(), LapRecorder()
    sent_by_tool = 0
    for frame in reader.frames():
        if not frame.is_rx:
            sent_by_tool += 1
            continue
        decoded = codec.decode(frame)
        if decoded is not None:
            rec.feed(decoded.name, decoded.signals, frame.timestamp)
    assert sent_by_tool >= 6  # PARAM_SET_A/B/C, ARM, START, heartbeats
    assert rec.result("completed", lap_time=result.lap_time).cost == result.cost


@pytest.mark.parametrize(
    "faults", [FaultInjection(wrong_crc_sets=1), FaultInjection(unanswered_sets=1)],
    ids=["wrong-ack-crc", "lost-ack"],
)
async def test_a_bad_or_missing_ack_is_retried_with_a_new_set_id(faults):
    async with connected(faults, sniff=True, ack_timeout=0.5) as (client, car, sniffer):
        written = await client.write_params(GOOD)
        await asyncio.sleep(0.05)
    codec = Codec()
    set_ids = [codec.decode(m).signals["set_id"] for _, m in sniffer.ids(0x200)]
    assert written.attempts == 2
    assert len(set_ids) == 2 and set_ids[0] != set_ids[1]
    assert set_ids[-1] == written.set_id == car.ecu.active_set_id


async def test_no_valid_ack_after_all_retries_leaves_no_confirmed_set():
    faults = FaultInjection(unanswered_sets=5)
    async with connected(faults, ack_timeout=0.05, retries=2) as (client, _, _):
        with pytest.raises(AckTimeout, match="after 3 attempts"):
            await client.write_params(GOOD)
        assert client.confirmed is None
        with pytest.raises(NoConfirmedSet):
            await client.run_lap()


@pytest.mark.parametrize("lost, reason", [
    (("PARAM_SET_B",), NackReason.INCOMPLETE),
    (("PARAM_SET_C",), NackReason.TIMEOUT),
    (("PARAM_SET_B", "PARAM_SET_C"), NackReason.TIMEOUT),
], ids=["B lost", "C lost", "B and C lost"])
async def test_a_lost_set_frame_is_nacked_and_the_write_retried(lost, reason):
    """With the default ack wait (longer than the ECU's set window) the bridge sees the ECU's
    answer to the broken first set before it writes the next one."""
    assert ACK_TIMEOUT_S > ASSEMBLY_TIMEOUT_S
    faults = FaultInjection(lost_tool_frames={(name, 0) for name in lost})
    async with connected(faults, sniff=True) as (client, car, sniffer):
        written = await client.write_params(GOOD)
        await asyncio.sleep(0.05)
    codec = Codec()
    seen = [(t, d) for t, m in sniffer.frames if (d := codec.decode(m)) is not None]
    writes = [(t, sig["set_id"]) for t, (name, sig) in seen if name == "PARAM_SET_A"]
    acks = [(t, sig) for t, (name, sig) in seen if name == "PARAM_ACK"]
    assert written.attempts == 2 and written.set_id == writes[1][1] == car.ecu.active_set_id
    assert [(sig["set_id"], sig["reason"]) for _, sig in acks] == [
        (writes[0][1], reason), (written.set_id, NackReason.NONE)]
    assert acks[0][0] < writes[1][0]  # the NACK came, and was seen, before the retry


async def test_a_write_whose_frames_keep_getting_lost_says_so():
    faults = FaultInjection(lost_tool_frames={("PARAM_SET_C", 0), ("PARAM_SET_C", 1)})
    async with connected(faults, retries=1) as (client, _, _):
        with pytest.raises(AckTimeout, match="after 2 attempts") as info:
            await client.write_params(GOOD)
        assert client.confirmed is None
    assert str(info.value).count("rejected TIMEOUT (not complete within 0.5 s") == 2, info.value


async def test_a_lost_start_ends_the_lap_as_an_error_and_aborts_it():
    """START lost on the bus: the ECU stays ARMED and keeps reporting it every 100 ms (so the
    silence watchdog never fires). The lap must end, not wait for ever."""
    faults = FaultInjection(lost_tool_frames={("LAP_CMD", 1)})  # ARM is frame 0, START frame 1
    async with connected(faults, sniff=True) as (client, car, sniffer):
        await client.write_params(GOOD)
        t0 = time.monotonic()
        result = await asyncio.wait_for(client.run_lap(), 5.0)
        elapsed = time.monotonic() - t0
        await asyncio.sleep(0.05)
    assert result.status == "error" and "did not start the lap" in result.reason, result.reason
    assert "ARMED" in result.reason and result.n_samples == 0
    assert START_TIMEOUT_S < elapsed < START_TIMEOUT_S + 0.5
    assert car.ecu.stats.laps_started == 0
    commands = [(m.data[1] >> 4, m.data[3]) for _, m in sniffer.ids(0x100)]
    assert commands == [(LapCommand.ARM, 0), (LapCommand.START, 0),
                        (LapCommand.ABORT, AbortReason.TOOL_ERROR)]
    assert car.ecu.state == LapState.ABORTED  # not left ARMED, waiting for a START


async def test_a_rejected_set_is_not_retried():
    async with connected(FaultInjection(nack_sets=1), sniff=True) as (client, _, sniffer):
        with pytest.raises(ParamRejected) as info:
            await client.write_params(GOOD)
        await asyncio.sleep(0.05)
    assert info.value.reason is NackReason.INTERNAL
    assert len(sniffer.ids(0x200)) == 1


async def test_envelope_refusal_sends_nothing():
    narrow = Envelope.from_mapping({"k_p": [0.08, 0.1]})
    async with connected(sniff=True, envelope=narrow) as (client, _, sniffer):
        with pytest.raises(EnvelopeError, match="k_p = 0.148"):
            await client.write_params(GOOD)  # k_p = 0.04 + 0.3 · 0.36
        await asyncio.sleep(0.05)
    assert not [m for _, m in sniffer.frames if 0x200 <= m.arbitration_id <= 0x202]


async def test_abort_mid_lap_is_on_the_bus_at_once_and_ends_the_lap():
    async with connected(time_scale=10.0, sniff=True) as (client, car, sniffer):
        await client.write_params(GOOD)
        called: list[float] = []

        def on_sample(sample):
            if sample.k == 100 and not called:
                called.append(time.monotonic())
                asyncio.get_running_loop().create_task(client.abort())

        result = await client.run_lap(on_sample=on_sample)
        await asyncio.sleep(0.05)
    assert result.status == "aborted" and result.reason == "OPERATOR"
    aborts = [(t, m) for t, m in sniffer.ids(0x100) if (m.data[1] >> 4) == 3]
    assert len(aborts) == 1
    latency = aborts[0][0] - called[0]
    print(f"abort: frame seen by an independent node {latency * 1e3:.2f} ms after the call")
    # "at once": sent by the call itself, not on a later tick (the heartbeat watchdog is 200 ms).
    # The bound leaves room for a loaded CI host (26 ms seen beside a benchmark); the latency
    # itself is measured by `hil-tune bench bridge` (0.67 ms).
    assert latency < 0.1
    assert 100 <= result.n_samples < 130  # telemetry stopped right after the abort
    assert car.ecu.stats.last_lap_samples < 130


async def test_deviation_beyond_3_m_fails_the_lap(clean_cost):
    """ECU and bridge with the heading limit raised: the 3 m limit alone ends the lap."""
    async with connected(setup=NO_HEADING_LIMIT, fail_e_psi=100.0) as (client, _, _):
        await client.write_params(DRIFTING)
        result = await client.run_lap()
    assert result.status == "failed" and result.reason == "DEVIATION_LIMIT"
    assert result.cost is None and result.max_abs_e_y > 3.0
    assert abs(result.e_y[-1]) > 3.0  # the failing sample itself arrived
    assert np.all(np.abs(result.e_y[:-1]) <= FAIL_E_Y)


async def test_heading_beyond_the_limit_fails_the_lap_with_the_same_reason(clean_cost):
    async with connected() as (client, _, _):
        await client.write_params(FAILING)
        result = await client.run_lap()
    assert result.status == "failed" and result.reason == "DEVIATION_LIMIT"
    assert result.cost is None and result.max_abs_e_y < FAIL_E_Y
    assert abs(result.e_psi[-1]) > FAIL_E_PSI  # the failing sample itself arrived
    assert np.all(np.abs(result.e_psi[:-1]) <= FAIL_E_PSI)


@pytest.mark.parametrize(
    "faults, status, check",
    [
        (FaultInjection(drop=[500]), "invalid", lambda s: s.lost_samples == 1),
        (FaultInjection(corrupt=[500]), "invalid", lambda s: s.crc_errors == 3),
        (FaultInjection(duplicate=[500, 501]), "completed", lambda s: s.duplicate_frames == 6),
        (FaultInjection(reorder=[500]), "completed", lambda s: s.out_of_order == 3),
    ],
    ids=["drop", "corrupt", "duplicate", "reorder"],
)
async def test_injected_telemetry_faults_are_detected(faults, status, check, clean_cost):
    async with connected(faults) as (client, _, _):
        await client.write_params(GOOD)
        result = await client.run_lap()
    assert result.status == status, result.reason
    assert check(result.stats), result.stats
    if status == "completed":
        assert result.cost == pytest.approx(clean_cost, rel=1e-3)
    else:
        assert result.cost is None


async def test_error_frames_are_counted_and_do_not_spoil_the_lap():
    async with connected(FaultInjection(error_frames=[10, 20])) as (client, _, _):
        await client.write_params(GOOD)
        result = await client.run_lap()
        assert client.health.error_frames == 2
    assert result.status == "completed"


async def test_a_silent_ecu_ends_the_lap_with_error_and_an_abort():
    async with connected(FaultInjection(silent_from=300), sniff=True) as (client, _, sniffer):
        await client.write_params(GOOD)
        t0 = time.monotonic()
        result = await client.run_lap()
        elapsed = time.monotonic() - t0
        await asyncio.sleep(0.05)
    assert result.status == "error" and "silent" in result.reason
    assert result.n_samples == 300
    assert 1.0 < elapsed < 2.0
    reasons = [m.data[3] for _, m in sniffer.ids(0x100) if (m.data[1] >> 4) == 3]
    assert reasons == [int(AbortReason.TOOL_ERROR)]


async def test_a_receive_error_does_not_stop_reception():
    async with connected() as (client, car, _):
        real = car.bus._recv_internal
        calls = {"n": 0}

        def flaky(timeout):
            calls["n"] += 1
            if calls["n"] == 1:
                raise can.CanOperationError("simulated receive failure")
            return real(timeout)

        car.bus._recv_internal = flaky
        await asyncio.sleep(0.3)
        assert client.health.rx_errors == 1
        assert "simulated receive failure" in client.health.last_error
        written = await client.write_params(GOOD)  # reception works again
        assert written.attempts == 1


def test_sync_client_runs_a_lap_and_aborts_from_another_thread():
    with embedded_car("test-vehicle", 20.0, heartbeat_timeout=RELAXED_HEARTBEAT_S) as car, \
            SyncEcuClient(car.bus) as client:
        client.write_params(GOOD)
        timer = threading.Timer(0.3, client.abort, args=(AbortReason.TOOL_SAFETY,))
        timer.start()
        result = client.run_lap()
        timer.join()
    assert result.status == "aborted" and result.reason == "TOOL_SAFETY"
    assert 0 < result.n_samples < 3000


def test_importing_the_client_does_not_import_torch():
    code = "import sys, hil_bridge.client, hil_bridge.simulated_car; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


async def test_a_stuck_event_loop_makes_the_ecu_fall_back_and_the_lap_write_its_set_again():
    async with connected(heartbeat_timeout=0.2) as (client, car, _):  # the ECU's default
        written = await client.write_params(GOOD)
        time.sleep(1.4)  # noqa: ASYNC251 - the application blocks its own loop on purpose
        await asyncio.sleep(0.3)  # loop back: heartbeats resume, the ECU reports the fallback
        health = client.health
        assert health.heartbeats_skipped >= 1
        assert car.ecu.active_set_id == 0  # the ECU applied its safe set and dropped ours
        # the lap writes the same θ again (a new set id) rather than ARM a set the ECU dropped
        result = await client.run_lap()
    assert result.status == "completed", result.reason
    assert result.set_id != written.set_id and client.confirmed.theta == written.theta


async def test_a_heartbeat_lapsed_between_laps_costs_no_lap(tmp_path):
    """The loop stuck past the lease while no lap runs (between two laps): the ECU falls back,
    and the write and ARM that follow at once must wait for the heartbeat to bring it back to
    NORMAL, not be refused HEARTBEAT_LOST."""
    path = tmp_path / "lap.mcap"
    with McapLogWriter(path) as log:
        async with connected(heartbeat_timeout=0.2, sniff=True, log=log) as (client, _, sniff):
            time.sleep(1.4)  # noqa: ASYNC251 - the application blocks its own loop on purpose
            await client.write_params(GOOD)
            result = await client.run_lap()
            skipped = client.health.heartbeats_skipped
    fault = message("ECU_FAULT")
    fallbacks = [s for s in (fault.decode(m.data) for _, m in sniff.ids(fault.frame_id))
                 if s["fault_code"] == "HEARTBEAT_LOST_FALLBACK" and s["fault_active"] == 1]
    assert skipped >= 1 and fallbacks  # the heartbeat lapsed and the ECU fell back
    assert result.status == "completed", result.reason
    notes = [e.data for e in McapLogReader(path).events() if e.kind is EventKind.NOTE]
    assert any(n.get("loop_stuck_s", 0) > 1.0 for n in notes)  # the log says why
    assert any(n.get("restored") for n in notes)


@pytest.mark.parametrize("theta, limit, bridge_e_psi", [(DRIFTING, "e_y", 100.0),
                                                        (FAILING, "e_psi", FAIL_E_PSI)],
                         ids=["e_y beyond 3 m", "e_psi beyond 0.12 rad"])
async def test_the_bridge_fails_and_aborts_a_lap_beyond_a_limit_the_ecu_does_not_report(
        theta, limit, bridge_e_psi):
    """An ECU whose own deviation limits are off (here: the SimEcu's set to 100 m / 100 rad, as
    on a car whose firmware predates the heading limit) keeps driving; the bridge sees the
    first sample beyond a limit in the telemetry, fails the lap and aborts it itself.

    Paced at 10x real time: after the failing sample (k ≈ 550 or 750) the lap would go on for
    thousands of samples, seconds of wall time, far beyond the bridge's FAILURE_GRACE_S, so
    only the bridge's ABORT can end it (at time scale 0 a fast machine could finish the lap
    before the grace runs out, and the test would no longer be about the bridge's abort)."""
    setup = LapSetup(fail_e_y=100.0, fail_e_psi=100.0)
    async with connected(time_scale=10.0, sniff=True, setup=setup,
                         fail_e_psi=bridge_e_psi) as (client, car, sniffer):
        await client.write_params(theta)
        result = await client.run_lap()
        await asyncio.sleep(0.05)
    assert result.status == "failed" and "bridge" in result.reason, result.reason
    assert f"|{limit}| = " in result.reason and "lap aborted" in result.reason, result.reason
    assert result.cost is None and result.e_y_rms is None  # no J for the model
    beyond = [i for i in range(result.n_samples)
              if limit_crossed(result.e_y[i], result.e_psi[i], fail_e_psi=bridge_e_psi) is not None]
    assert limit_crossed(result.e_y[beyond[0]], result.e_psi[beyond[0]], fail_e_psi=bridge_e_psi) == limit
    k_fail = int(result.k[beyond[0]])
    assert f"at k = {k_fail};" in result.reason
    # the ECU really did not stop at the limit: it streamed samples beyond the failing one
    assert car.ecu.stats.last_lap_samples > k_fail + 1
    # what was on the bus, in order, decoded by an independent codec
    codec = Codec()
    seen = [(m, d) for _, m in sniffer.frames if (d := codec.decode(m)) is not None]
    failing_at = next(i for i, (_, (name, sig)) in enumerate(seen) if name == "TELEM_TRACKING"
                      and limit_crossed(sig["e_y"], sig["e_psi"], fail_e_psi=bridge_e_psi) is not None)
    aborts = [(i, sig) for i, (_, (name, sig)) in enumerate(seen)
              if name == "LAP_CMD" and sig["command"] == LapCommand.ABORT]
    assert [sig["reason"] for _, sig in aborts] == [int(AbortReason.TOOL_SAFETY)]
    assert aborts[0][0] > failing_at  # the bridge aborted after it saw the deviation
    ends = [sig for _, (name, sig) in seen
            if name == "LAP_STATUS" and sig["state"] in (LapState.COMPLETED, LapState.FAILED,
                                                          LapState.ABORTED)]
    assert ends and {sig["state"] for sig in ends} == {LapState.ABORTED}  # never FAILED
    assert ends[0]["reason"] == LapReason.TOOL_SAFETY  # the ECU echoed the bridge's reason
    assert car.ecu.state == LapState.ABORTED  # the ECU obeyed the bridge's abort


async def test_a_stalled_watch_handles_what_arrived_before_it_judges_silence(monkeypatch):
    """The process stalls 1.3 s mid-lap (> ECU_SILENCE_S) and the watch is the first thing to run
    afterwards — the order the event loop may pick after a stall. The frames that arrived during
    the stall sit in the inbox: the lap is alive, and must not end as "ECU silent".

    (CI saw it in the VM: a blocked loop's lap ended "error" instead of the ECU's ABORTED,
    whose status frame was waiting in the inbox.)"""
    import hil_bridge.client as client_module

    real_wait = client_module.asyncio.wait
    stall = {"armed": False, "done": False}

    async def wait_then_stall(*args, **kwargs):
        result = await real_wait(*args, **kwargs)
        if stall["armed"] and not stall["done"]:
            stall["done"] = True
            time.sleep(1.3)  # noqa: ASYNC251 - the watch step stalls: no drain before it judges
        return result

    def on_sample(sample) -> None:
        if sample.k == 100:
            stall["armed"] = True

    monkeypatch.setattr(client_module.asyncio, "wait", wait_then_stall)
    async with connected(time_scale=10.0, heartbeat_timeout=2.5) as (client, _, _):
        await client.write_params(GOOD)
        result = await client.run_lap(on_sample=on_sample)
    assert stall["done"], "the watch never stalled"
    assert result.status == "completed", result.reason
