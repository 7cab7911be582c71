"""The lap recorder: sample assembly by the ECU's counter, loss accounting, and J.

Telemetry goes through the real codec and DBC (encode as the ECU does, decode as the bridge
does) wherever the test is about what the bridge receives; the wrap-around test feeds decoded
values directly because 200 k frames through cantools would take too long.
"""

from __future__ import annotations

import numpy as np
import pytest

from dbc import Codec, DecodeStats
from dbc.lap_contract import FAIL_E_PSI, FAIL_E_Y
from hil_bridge.recorder import LapRecorder, LimitCrossing, decode_stats_delta
from sim_ecu.lap import SingleLap, simulate_laps
from sim_ecu.scenarios import get_scenario
from tuner.objective import cost_terms

THETA = np.array([0.3, 0.1, 0.3, 0.7, 0.6, 0.3])  # completes the test-vehicle lap
WEAVING = np.array([0.5] * 6)  # test vehicle: |e_ψ| > 0.12 rad after ~7.5 s, |e_y| still < 1 m


@pytest.fixture(scope="module")
def lap():
    """Samples of one real test-vehicle lap, its lap time, and simulate_laps' J."""
    sc = get_scenario("test-vehicle")
    single = SingleLap(THETA[None, :], sc.params, sc.effects)
    samples = []
    while (s := single.step()) is not None:
        samples.append(s)
    ref = simulate_laps(THETA[None, :], sc.params, effects=sc.effects)
    assert single.outcome == "completed" and bool(ref.completed[0])
    return samples, single.lap_time, float(ref.cost[0]), single.length


def telemetry_signals(k: int, e_y: float, e_psi: float, delta: float, progress: float, speed: float):
    c = k % 65536
    return [
        ("TELEM_TRACKING", {"sample_counter": c, "e_y": e_y, "e_psi": e_psi}),
        ("TELEM_STEER", {"sample_counter": c, "delta": delta}),
        ("TELEM_PROGRESS", {"sample_counter": c, "progress": progress, "speed": speed}),
    ]


def frames_of(samples, length: float):
    """The ECU side: every sample as its three encoded frames, in sending order."""
    tx = Codec()
    out = []
    for s in samples:
        progress = min(max(100.0 * s.s / length, 0.0), 100.0)
        for name, sig in telemetry_signals(s.k, s.e_y, s.e_psi, s.delta, progress, s.v):
            out.append(tx.encode(name, sig))
    return out


def feed_frames(rec: LapRecorder, frames, rx: Codec | None = None):
    rx = rx or Codec()
    completed = []
    for i, frame in enumerate(frames):
        decoded = rx.decode(frame)
        if decoded is not None:
            sample = rec.feed(decoded.name, decoded.signals, float(i))
            if sample is not None:
                completed.append(sample)
    return rx, completed


def test_completed_lap_through_the_codec_scores_like_the_simulation(lap):
    samples, lap_time, j_sim, length = lap
    rec = LapRecorder(set_id=7, theta=tuple(THETA))
    rx, emitted = feed_frames(rec, frames_of(samples, length))
    res = rec.result("completed", lap_time=lap_time, decode_stats=rx.stats)
    assert res.status == "completed" and res.completed
    assert res.n_samples == len(samples) == len(emitted)
    assert [s.k for s in emitted] == list(range(len(samples)))
    np.testing.assert_array_equal(res.k, np.arange(len(samples)))
    assert res.cost == pytest.approx(j_sim, rel=1e-3)
    assert res.stats.lost_samples == res.stats.duplicated == res.stats.out_of_order == 0
    assert res.set_id == 7 and res.theta == tuple(THETA)
    assert res.max_abs_e_y == pytest.approx(np.max(np.abs([s.e_y for s in samples])), abs=1e-4)
    assert res.max_abs_e_psi == pytest.approx(np.max(np.abs([s.e_psi for s in samples])), abs=1e-5)
    assert res.summary()["max_abs_e_psi"] == res.max_abs_e_psi
    # J is exactly the one cost function over the arrays the result returns
    t = cost_terms(res.e_y, res.e_psi, res.delta, 0.01)
    assert (res.cost, res.e_y_rms, res.e_psi_rms, res.ddelta_rms) == (
        t.cost, t.e_y_rms, t.e_psi_rms, t.ddelta_rms)
    assert res.summary()["stats"]["telemetry_frames"] == 3 * len(samples)


def test_arrival_order_does_not_change_the_lap_only_the_counts(lap):
    samples, _, _, length = lap
    frames = frames_of(samples[:400], length)
    in_order = LapRecorder()
    feed_frames(in_order, frames)
    # reverse the order within blocks of 3 samples (9 frames): every message arrives out of
    # order, but never with its previous E2E counter (which the codec would drop as a repeat)
    shuffled = [f for i in range(0, len(frames), 9) for f in reversed(frames[i : i + 9])]
    rec = LapRecorder()
    feed_frames(rec, shuffled)
    a = in_order.result("completed", lap_time=None)
    b = rec.result("completed", lap_time=None)
    assert b.status == "completed"
    assert b.cost == a.cost
    np.testing.assert_array_equal(b.k, np.arange(400))
    np.testing.assert_array_equal(b.delta, a.delta)
    assert b.stats.out_of_order > 100
    assert b.stats.lost_samples == 0


def test_sample_counter_wraps_around_and_is_unwrapped():
    n = 70_000  # > 65536: the 16-bit counter wraps once
    rng = np.random.default_rng(0)
    e_y = rng.normal(0, 0.2, n)
    e_psi = rng.normal(0, 0.01, n)
    delta = np.cumsum(rng.normal(0, 1e-4, n))
    rec = LapRecorder()
    for k in range(n):
        for name, sig in telemetry_signals(k, e_y[k], e_psi[k], delta[k], 50.0, 30.0):
            rec.feed(name, sig, 0.0)
    res = rec.result("completed", lap_time=(n - 0.5) * 0.01)
    assert res.status == "completed"
    np.testing.assert_array_equal(res.k, np.arange(n))
    assert res.cost == cost_terms(e_y, e_psi, delta, 0.01).cost


def test_a_lost_frame_makes_the_lap_invalid_unless_allowed(lap):
    samples, lap_time, _, length = lap
    frames = frames_of(samples, length)
    del frames[3 * 1000 + 1]  # TELEM_STEER of sample 1000
    strict = LapRecorder()
    rx, _ = feed_frames(strict, frames)
    res = strict.result("completed", lap_time=lap_time, decode_stats=rx.stats)
    assert res.status == "invalid" and res.cost is None
    assert res.stats.lost_samples == 1
    assert res.stats.counter_jumps == 1 and res.stats.lost_frames == 1  # seen by the codec too
    assert 1000 not in res.k and res.n_samples == len(samples) - 1
    tolerant = LapRecorder(max_lost=1)
    feed_frames(tolerant, frames)
    ok = tolerant.result("completed", lap_time=lap_time)
    assert ok.status == "completed" and ok.cost is not None


def test_a_lost_tail_is_found_from_the_lap_time(lap):
    samples, lap_time, _, length = lap
    rec = LapRecorder()
    feed_frames(rec, frames_of(samples[:-5], length))
    res = rec.result("completed", lap_time=lap_time)
    assert res.status == "invalid"
    assert res.stats.lost_samples == 5


def test_the_lap_time_bound_never_invents_a_lost_sample(lap):
    """lap_time ∈ [(N−1)·dt, N·dt], sent with 1 ms resolution: any such value must pass."""
    samples, _, _, length = lap
    rec = LapRecorder()
    feed_frames(rec, frames_of(samples[:50], length))
    for lap_time in (0.49, 0.4905, 0.4995, 0.5, 0.5005):
        assert rec.result("completed", lap_time=lap_time).status == "completed", lap_time
    assert rec.result("completed", lap_time=0.52).stats.lost_samples == 2


def test_duplicates_are_counted_and_do_not_change_j(lap):
    samples, _, _, length = lap
    frames = frames_of(samples[:300], length)
    ref = LapRecorder()
    feed_frames(ref, frames)
    rec = LapRecorder()
    rx = Codec()
    tx = Codec()  # a sender that repeats sample 10 with fresh E2E counters
    feed_frames(rec, frames, rx)
    s = samples[10]
    for name, sig in telemetry_signals(s.k, s.e_y, s.e_psi, s.delta, 1.0, s.v):
        decoded = rx.decode(tx.encode(name, sig))
        if decoded:
            rec.feed(decoded.name, decoded.signals, 0.0)
    res = rec.result("completed")
    assert res.stats.duplicated >= 1
    assert res.status == "completed" and res.cost == ref.result("completed").cost


def test_deviation_beyond_3_m_fails_the_lap_without_the_ecu():
    rec = LapRecorder()
    for k in range(20):
        e_y = 3.2 if k == 12 else 0.1
        for name, sig in telemetry_signals(k, e_y, 0.0, 0.0, 1.0, 20.0):
            rec.feed(name, sig, 0.0)
    assert rec.failure == LimitCrossing(12, 3.2, 0.0, "e_y")
    res = rec.result("completed", lap_time=0.2)
    assert res.status == "failed" and "DEVIATION_LIMIT" in res.reason
    assert res.cost is None and res.max_abs_e_y == pytest.approx(3.2)
    assert res.max_abs_e_psi == 0.0
    assert res.n_samples == 20  # samples are still there for plots


def test_heading_beyond_the_limit_fails_the_lap_from_decoded_frames():
    """|e_ψ| > 0.12 rad in one TELEM_TRACKING frame (through the codec) fails a lap whose |e_y|
    never leaves 0.1 m; the first crossing by k wins, whichever limit and arrival order."""
    tx = Codec()
    frames = []
    for k in [*range(15, 20), *range(15)]:  # k = 15 (|e_y| = 3.5 m) arrives before k = 12
        e_y, e_psi = (3.5, 0.0) if k == 15 else (0.1, 0.13 if k == 12 else 0.01)
        for name, sig in telemetry_signals(k, e_y, e_psi, 0.0, 1.0, 20.0):
            frames.append(tx.encode(name, sig))
    rec = LapRecorder()
    feed_frames(rec, frames)
    assert rec.failure.k == 12 and rec.failure.limit == "e_psi"
    assert rec.failure.e_psi == pytest.approx(0.13, abs=1e-5) and rec.failure.e_y == pytest.approx(0.1)
    res = rec.result("completed", lap_time=0.2)
    assert res.status == "failed" and res.cost is None
    assert res.reason == "DEVIATION_LIMIT (bridge: |e_psi| = 0.130 rad at k = 12)"
    # the peaks are over every sample received, the failing one included
    assert res.max_abs_e_psi == pytest.approx(0.13, abs=1e-5)
    assert res.max_abs_e_y == pytest.approx(3.5)
    assert res.summary()["max_abs_e_psi"] == res.max_abs_e_psi
    # below the limit it is an ordinary lap; a looser limit lets the same frames complete
    loose = LapRecorder(fail_e_psi=0.2, fail_e_y=4.0)
    feed_frames(loose, frames)
    assert loose.failure is None and loose.result("completed", lap_time=0.2).status == "completed"


def test_a_real_weaving_lap_fails_on_the_heading_limit_at_the_simulators_failing_sample():
    """The simulator (SingleLap, what the ECU steps) and the bridge apply one rule: the recorder
    flags exactly the sample at which the simulated lap failed, on e_ψ, with |e_y| far below 3 m."""
    sc = get_scenario("test-vehicle")
    single = SingleLap(WEAVING[None, :], sc.params, sc.effects)
    samples = []
    while (s := single.step()) is not None:
        samples.append(s)
    assert single.outcome == "failed" and single.failed_on == "e_psi"
    assert abs(samples[-1].e_psi) > FAIL_E_PSI and max(abs(s.e_y) for s in samples) < FAIL_E_Y / 2
    rec = LapRecorder()
    feed_frames(rec, frames_of(samples, single.length))
    assert rec.failure.k == samples[-1].k == single.n_samples and rec.failure.limit == "e_psi"
    # an ECU that does not enforce it reports COMPLETED; the bridge still fails the lap
    res = rec.result("completed", lap_time=single.lap_time)
    assert res.status == "failed" and res.cost is None and "|e_psi|" in res.reason
    # its peak |e_ψ| is the failing sample's, as the simulated lap reports it
    sim = simulate_laps(WEAVING[None, :], sc.params, effects=sc.effects)
    assert res.max_abs_e_psi == pytest.approx(abs(samples[-1].e_psi), abs=1e-5)
    assert res.max_abs_e_psi > FAIL_E_PSI
    assert res.max_abs_e_psi == pytest.approx(sim.max_abs_e_psi[0], abs=1e-5)
    # the bridge's own abort after it saw the crossing (a replayed log) is a failure too
    aborted = rec.result("aborted", reason="TOOL_SAFETY")
    assert aborted.status == "failed" and aborted.reason == rec.failure.reason(aborted=True)
    assert rec.result("aborted", reason="OPERATOR").status == "aborted"  # an operator's is not


def test_without_a_crossing_a_tool_safety_abort_stays_an_abort():
    rec = LapRecorder()
    for k in range(10):
        for name, sig in telemetry_signals(k, 0.1, 0.01, 0.0, 1.0, 20.0):
            rec.feed(name, sig, 0.0)
    res = rec.result("aborted", reason="TOOL_SAFETY")
    assert res.status == "aborted" and res.reason == "TOOL_SAFETY"


@pytest.mark.parametrize("status", ["failed", "aborted", "timeout", "error"])
def test_only_a_completed_lap_has_a_cost(status):
    rec = LapRecorder()
    for k in range(10):
        for name, sig in telemetry_signals(k, 0.1, 0.0, 0.0, 1.0, 20.0):
            rec.feed(name, sig, 0.0)
    res = rec.result(status, reason="because")
    assert res.status == status and res.cost is None and res.reason == "because"
    assert res.n_samples == 10


def test_frames_from_before_the_lap_are_stray_and_other_messages_ignored():
    rec = LapRecorder()
    for name, sig in telemetry_signals(65530, 0.1, 0.0, 0.0, 99.0, 20.0):  # k = −6
        rec.feed(name, sig, 0.0)
    assert rec.feed("LAP_STATUS", {"state": 2}, 0.0) is None
    for k in range(5):
        for name, sig in telemetry_signals(k, 0.1, 0.0, 0.0, 1.0, 20.0):
            rec.feed(name, sig, 0.0)
    res = rec.result("completed")
    assert res.stats.stray == 3
    np.testing.assert_array_equal(res.k, np.arange(5))


def test_unknown_status_is_refused():
    with pytest.raises(ValueError, match="unknown lap status"):
        LapRecorder().result("done")


def test_decode_stats_delta_counts_only_the_lap():
    before = DecodeStats(decoded=10, bad_crc=1)
    after = DecodeStats(decoded=25, bad_crc=4, lost_frames=2, counter_jumps=1)
    d = decode_stats_delta(before, after)
    assert (d.decoded, d.bad_crc, d.lost_frames, d.counter_jumps) == (15, 3, 2, 1)


def _feed(rec: LapRecorder, k: int) -> None:
    for name, sig in telemetry_signals(k, 0.1, 0.0, 0.0, 1.0, 20.0):
        rec.feed(name, sig, 0.0)


def test_a_wild_sample_counter_is_stray_and_does_not_grow_the_lap():
    rec = LapRecorder()
    for k in range(10):
        _feed(rec, k)
    # one CRC-valid frame far ahead, as a corrupt-but-valid counter would be
    rec.feed("TELEM_TRACKING", {"sample_counter": 30_000, "e_y": 0.0, "e_psi": 0.0}, 0.0)
    for k in range(10, 20):
        _feed(rec, k)
    res = rec.result("completed", lap_time=0.2)
    assert res.stats.stray == 1 and res.status == "completed"
    np.testing.assert_array_equal(res.k, np.arange(20))


def test_samples_beyond_the_lap_window_are_stray():
    rec = LapRecorder(max_samples=100)
    for k in range(150):
        _feed(rec, k)
    res = rec.result("completed", lap_time=1.0)
    assert res.stats.stray == 150 and len(res.k) == 100
