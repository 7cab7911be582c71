"""The codec over the real DBC: E2E counter/CRC, counted rejections, θ writes, telemetry precision."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest
from cantools.autosar.end_to_end import check_profile2_crc
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc import (
    AckStatus,
    Codec,
    EncodeError,
    LapCommand,
    LapState,
    NackReason,
    ParamSetAssembler,
    param_set_frames,
    quantise,
    set_crc,
)
from dbc.database import data_id, load_database, message
from dbc.param_set import PARAM_FRAMES
from dbc.theta import THETA_NAMES
from tuner.objective import cost_terms

THETA = (0.8, 0.05, 0.3, 1.2345678, 0.02, 0.15)


def _rejections(stats) -> dict[str, int]:
    d = stats.as_dict()
    return {k: v for k, v in d.items() if k not in ("counter_jumps", "lost_frames")}


def test_round_trip_physical_values_and_enums():
    tx, rx = Codec(), Codec()
    frame = tx.encode(
        "LAP_STATUS", {"state": LapState.RUNNING, "set_id": 9, "reason": 0, "lap_time": 61.234}
    )
    assert frame.arbitration_id == 0x108 and not frame.is_extended_id and frame.dlc == 8
    name, signals = rx.decode(frame)
    assert name == "LAP_STATUS"
    assert signals["state"] == LapState.RUNNING and signals["set_id"] == 9
    assert signals["lap_time"] == pytest.approx(61.234, abs=5e-4)
    assert "e2e_crc" not in signals and "e2e_counter" not in signals


def test_crc_is_autosar_profile2_with_the_dbc_data_id():
    frame = Codec().encode("HB_TOOL")
    msg = message("HB_TOOL")
    assert check_profile2_crc(bytes(frame.data), data_id(msg))
    assert not check_profile2_crc(bytes(frame.data), data_id(msg) ^ 1)


def test_counter_rolls_per_message_and_wraps():
    codec = Codec()
    counters = [codec.encode("HB_TOOL").data[1] & 0xF for _ in range(18)]
    assert counters == [i % 16 for i in range(18)]
    # another message has its own counter
    assert codec.encode("LAP_CMD", {"command": 1, "set_id": 1, "reason": 0}).data[1] & 0xF == 0


def test_duplicate_is_dropped_and_counted():
    tx, rx = Codec(), Codec()
    frame = tx.encode("HB_TOOL")
    assert rx.decode(frame) is not None
    assert rx.decode(frame) is None
    assert rx.stats.duplicate == 1 and rx.stats.decoded == 1


def test_counter_jump_counts_lost_frames_but_keeps_the_frame():
    tx, rx = Codec(), Codec()
    frames = [tx.encode("HB_ECU", {"mode": 0, "active_set_id": 3}) for _ in range(6)]
    rx.decode(frames[0])
    assert rx.decode(frames[4]) is not None  # 1, 2, 3 lost
    assert (rx.stats.counter_jumps, rx.stats.lost_frames, rx.stats.decoded) == (1, 3, 2)
    assert rx.decode(frames[5]) is not None
    assert rx.stats.counter_jumps == 1


def test_bad_crc_wrong_dlc_unknown_id_and_non_data_frames_are_counted():
    tx, rx = Codec(), Codec()
    good = tx.encode("HB_ECU", {"mode": 1, "active_set_id": 0})
    corrupt = bytearray(good.data)
    corrupt[3] ^= 0x10
    assert (
        rx.decode(
            can.Message(arbitration_id=good.arbitration_id, data=corrupt, is_extended_id=False)
        )
        is None
    )
    assert (
        rx.decode(
            can.Message(
                arbitration_id=good.arbitration_id, data=good.data[:3], is_extended_id=False
            )
        )
        is None
    )
    assert (
        rx.decode(can.Message(arbitration_id=0x7FF, data=good.data, is_extended_id=False)) is None
    )
    assert (
        rx.decode(
            can.Message(arbitration_id=good.arbitration_id, data=good.data, is_extended_id=True)
        )
        is None
    )
    assert rx.decode(can.Message(is_error_frame=True)) is None
    assert (
        rx.decode(
            can.Message(
                arbitration_id=good.arbitration_id,
                is_remote_frame=True,
                dlc=4,
                is_extended_id=False,
            )
        )
        is None
    )
    s = rx.stats
    assert (s.bad_crc, s.wrong_dlc, s.unknown_id, s.not_data_frame, s.decoded) == (1, 1, 2, 2, 0)
    assert s.rejected == 6
    # the receiver state is untouched by rejects: the good frame still decodes
    assert rx.decode(good) is not None


_IDS = [m.frame_id for m in load_database().messages]


@settings(max_examples=400, deadline=None)
@given(
    arb=st.one_of(st.sampled_from(_IDS), st.integers(0, 0x1FFFFFFF)),
    data=st.binary(min_size=0, max_size=8),
    extended=st.booleans(),
    error=st.booleans(),
    remote=st.booleans(),
)
def test_fuzz_decoder_never_raises_and_counts_one_outcome(arb, data, extended, error, remote):
    rx = Codec()
    frame = can.Message(
        arbitration_id=arb if extended else arb & 0x7FF,
        data=data,
        is_extended_id=extended,
        is_error_frame=error,
        is_remote_frame=remote,
        check=False,
    )
    result = rx.decode(frame)
    outcomes = _rejections(rx.stats)
    assert sum(outcomes.values()) == 1
    if result is not None:
        msg = load_database().get_message_by_frame_id(frame.arbitration_id)
        assert len(data) == msg.length and check_profile2_crc(data, data_id(msg))
        assert outcomes["decoded"] == 1


@settings(max_examples=200, deadline=None)
@given(
    name=st.sampled_from([m.name for m in load_database().messages]),
    payload=st.binary(min_size=8, max_size=8),
)
def test_fuzz_random_payloads_with_valid_crc_decode_or_count_malformed(name, payload):
    """A garbage payload that happens to carry a right CRC is decoded like any other frame
    (or counted), never an exception; with a fixed-up CRC this exercises cantools' decode."""
    from dbc import e2e

    msg = message(name)
    data = e2e.protect(payload[: msg.length], data_id(msg))
    rx = Codec()
    result = rx.decode(can.Message(arbitration_id=msg.frame_id, data=data, is_extended_id=False))
    assert result is not None or rx.stats.malformed == 1
    if result is not None:
        assert result.name == name


def test_encode_refuses_bad_values_with_a_clear_message_and_keeps_the_counter():
    codec = Codec()
    with pytest.raises(EncodeError, match="missing reason"):
        codec.encode("LAP_CMD", {"command": 1, "set_id": 1})
    with pytest.raises(EncodeError, match="unknown colour"):
        codec.encode("LAP_CMD", {"command": 1, "set_id": 1, "reason": 0, "colour": 2})
    with pytest.raises(EncodeError, match="filled by the codec"):
        codec.encode("HB_TOOL", {"e2e_counter": 3})
    with pytest.raises(EncodeError, match="finite"):
        codec.encode("TELEM_STEER", {"sample_counter": 0, "delta": math.nan})
    with pytest.raises(EncodeError, match="delta"):
        codec.encode("TELEM_STEER", {"sample_counter": 0, "delta": 1.7})
    with pytest.raises(EncodeError, match="no message 'NOPE'"):
        codec.encode("NOPE", {})
    assert codec.encode("HB_TOOL").data[1] & 0xF == 0


# -- parameter sets -----------------------------------------------------------------------


def _deliver(frames, rx: Codec, assembler: ParamSetAssembler, t0: float = 0.0, dt: float = 0.001):
    verdicts = []
    for i, frame in enumerate(frames):
        decoded = rx.decode(frame)
        assert decoded is not None
        verdict = assembler.feed(decoded.name, decoded.signals, t0 + i * dt)
        if verdict is not None:
            verdicts.append(verdict)
    return verdicts


def test_param_set_round_trip_and_ack_echo_verifies():
    tool, ecu = Codec(), Codec()
    frames = param_set_frames(tool, THETA, set_id=7)
    assert [f.arbitration_id for f in frames] == [0x200, 0x201, 0x202]
    [verdict] = _deliver(frames, ecu, ParamSetAssembler())
    assert verdict.accepted and verdict.set_id == 7
    assert np.max(np.abs(np.subtract(verdict.theta, THETA))) <= 0.5e-6 + 1e-12
    assert verdict.theta == pytest.approx(quantise(THETA), abs=1e-12)
    # the ECU acks; the tool decodes the ack and checks the echo against its own CRC
    ack = tool.decode(ecu.encode("PARAM_ACK", verdict.ack_signals()))
    assert ack.signals["status"] == AckStatus.ACCEPTED
    assert ack.signals["set_crc"] == set_crc(7, THETA)


def test_numpy_theta_gives_the_same_frames_and_crc_as_floats():
    as_list = param_set_frames(Codec(), THETA, set_id=2)
    for arr in (np.array(THETA), np.array(THETA, dtype=np.float32).astype(np.float64)):
        frames = param_set_frames(Codec(), arr, set_id=2)
        assert [bytes(f.data) for f in frames] == [bytes(f.data) for f in as_list]
    assert set_crc(2, np.array(THETA)) == set_crc(2, THETA)
    tel = Codec().encode("TELEM_STEER", {"sample_counter": np.int64(5), "delta": np.float32(0.1)})
    assert Codec().decode(tel).signals["sample_counter"] == 5


def test_set_crc_changes_with_any_single_quantum_or_set_id():
    base = set_crc(7, THETA)
    assert set_crc(8, THETA) != base
    for i in range(len(THETA)):
        bumped = list(THETA)
        bumped[i] = round(bumped[i] + 1e-6, 6)
        assert set_crc(7, bumped) != base, THETA_NAMES[i]


def test_missing_middle_frame_is_nacked_once_as_incomplete():
    tool, ecu, asm = Codec(), Codec(), ParamSetAssembler()
    a, _, c = param_set_frames(tool, THETA, set_id=3)
    verdicts = _deliver([a, c], ecu, asm)
    assert [(v.set_id, v.reason) for v in verdicts] == [(3, NackReason.INCOMPLETE)]
    assert ecu.stats.lost_frames == 0  # separate messages: loss shows up as the broken set
    # a retry with a fresh set goes through
    [ok] = _deliver(param_set_frames(tool, THETA, set_id=4), ecu, asm)
    assert ok.accepted


def test_orphan_frames_after_a_lost_first_frame_give_one_nack():
    tool, ecu, asm = Codec(), Codec(), ParamSetAssembler()
    _, b, c = param_set_frames(tool, THETA, set_id=5)
    verdicts = _deliver([b, c], ecu, asm)
    assert [(v.set_id, v.reason) for v in verdicts] == [(5, NackReason.INCOMPLETE)]


def test_mixed_set_ids_are_incomplete_and_slow_sets_time_out():
    tool, ecu, asm = Codec(), Codec(), ParamSetAssembler()
    a1, _, _ = param_set_frames(tool, THETA, set_id=1)
    _, b2, c2 = param_set_frames(tool, THETA, set_id=2)
    [v] = _deliver([a1, b2, c2], ecu, asm)
    assert v.reason == NackReason.INCOMPLETE and v.theta is None
    [slow] = _deliver(param_set_frames(tool, THETA, set_id=9), ecu, asm, dt=0.3)
    assert (slow.set_id, slow.reason) == (9, NackReason.TIMEOUT)
    ack = slow.ack_signals()
    assert ack["status"] == AckStatus.REJECTED and ack["reason"] == NackReason.TIMEOUT


def test_values_beyond_4_on_the_wire_are_nacked_out_of_range():
    """The raw field reaches 4.194303; a foreign tool could send that, the ECU must refuse."""
    asm = ParamSetAssembler()
    for i, (name, params) in enumerate(PARAM_FRAMES):
        signals = {"set_id": 11, **{p: 1.0 for p in params}}
        if name == "PARAM_SET_B":
            signals["k_psi"] = 4.1
        verdict = asm.feed(name, signals, 0.001 * i)
    assert verdict.reason == NackReason.OUT_OF_RANGE


def test_param_set_frames_refuse_bad_input():
    codec = Codec()
    with pytest.raises(EncodeError, match="set id"):
        param_set_frames(codec, THETA, set_id=0)
    with pytest.raises(EncodeError, match="t_out"):
        param_set_frames(codec, THETA[:5] + (4.5,), set_id=1)
    with pytest.raises(EncodeError, match="6 values"):
        param_set_frames(codec, THETA[:5], set_id=1)


def test_lap_command_abort_round_trip():
    frame = Codec().encode("LAP_CMD", {"command": LapCommand.ABORT, "set_id": 4, "reason": 1})
    _, sig = Codec().decode(frame)
    assert sig == {"command": LapCommand.ABORT, "set_id": 4, "reason": 1}


# -- telemetry precision --------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    e_y=st.floats(-6.0, 6.0),
    e_psi=st.floats(-1.5, 1.5),
    delta=st.floats(-0.7, 0.7),
    k=st.integers(0, 65535),
)
def test_telemetry_quantisation_within_half_a_step(e_y, e_psi, delta, k):
    tx, rx = Codec(), Codec()
    _, tr = rx.decode(
        tx.encode("TELEM_TRACKING", {"sample_counter": k, "e_y": e_y, "e_psi": e_psi})
    )
    _, st_ = rx.decode(tx.encode("TELEM_STEER", {"sample_counter": k, "delta": delta}))
    assert tr["sample_counter"] == k == st_["sample_counter"]
    assert abs(tr["e_y"] - e_y) <= 0.5e-4 + 1e-12
    assert abs(tr["e_psi"] - e_psi) <= 0.5e-5 + 1e-12
    assert abs(st_["delta"] - delta) <= 0.5e-7 + 1e-12


def test_lap_cost_over_can_matches_simulation_within_0_1_percent():
    """A smooth 60 s lap at 100 Hz: J from decoded frames equals J from the float signals."""
    dt, n = 0.01, 6000
    t = np.arange(n) * dt
    rng = np.random.default_rng(1)
    e_y = 0.05 * np.sin(0.7 * t) + 0.002 * rng.standard_normal(n).cumsum() / 30
    e_psi = 0.01 * np.cos(0.9 * t)
    delta = 0.02 * np.sin(0.5 * t) + 0.005 * np.sin(3.1 * t)
    tx, rx = Codec(), Codec()
    got = {"e_y": [], "e_psi": [], "delta": []}
    for k in range(n):
        for name, sig in (
            ("TELEM_TRACKING", {"e_y": e_y[k], "e_psi": e_psi[k]}),
            ("TELEM_STEER", {"delta": delta[k]}),
        ):
            _, values = rx.decode(tx.encode(name, {"sample_counter": k % 65536, **sig}))
            for key in sig:
                if key in got:
                    got[key].append(values[key])
    sim = cost_terms(e_y, e_psi, delta, dt)
    can_ = cost_terms(np.array(got["e_y"]), np.array(got["e_psi"]), np.array(got["delta"]), dt)
    assert abs(can_.cost - sim.cost) <= 1e-3 * sim.cost
    assert abs(can_.ddelta_rms - sim.ddelta_rms) <= 1e-3 * sim.ddelta_rms
    assert rx.stats.rejected == 0 and rx.stats.lost_frames == 0
