"""The CAN database itself: readable by cantools' CLI, complete, fine enough, light on the bus."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dbc import e2e
from dbc.database import (
    COUNTER_SIGNAL,
    CRC_SIGNAL,
    bus_load,
    data_id,
    dbc_path,
    frame_bits_worst_case,
    load_database,
    message,
)
from dbc.param_set import ASSEMBLY_TIMEOUT_S, PARAM_FRAMES
from dbc.theta import THETA_NAMES

CANTOOLS = Path(sys.executable).with_name("cantools")


def test_cantools_cli_dumps_every_message():
    out = subprocess.run(
        [str(CANTOOLS), "dump", str(dbc_path())],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    for msg in load_database().messages:
        assert f"Name:           {msg.name}" in out.stdout


def test_dbc_is_package_data_next_to_the_code():
    import dbc

    assert dbc_path().parent == Path(dbc.__file__).parent
    assert dbc_path().is_file()


def test_all_frames_are_classic_can_with_e2e_header():
    db = load_database()
    ids = set()
    for msg in db.messages:
        assert not msg.is_fd and not msg.is_extended_frame and msg.length <= 8, msg.name
        crc = msg.get_signal_by_name(CRC_SIGNAL)
        counter = msg.get_signal_by_name(COUNTER_SIGNAL)
        assert (crc.start, crc.length, crc.byte_order) == (0, 8, "little_endian")
        assert (counter.start, counter.length) == (8, 4)
        ids.add(data_id(msg))
    assert len(ids) == len(db.messages), "E2E data ids must be unique per message"
    assert 0 not in ids


def test_e2e_crc_equals_cantools_profile2_helper():
    """Our table CRC is the AUTOSAR profile-2 CRC any cantools user computes."""
    from cantools.autosar.end_to_end import compute_profile2_crc

    rng = np.random.default_rng(0)
    for _ in range(2000):
        payload = bytes(rng.integers(0, 256, int(rng.integers(2, 9))).tolist())
        data_id_ = int(rng.integers(0, 256))
        assert e2e.crc(payload, data_id_) == compute_profile2_crc(payload, data_id_)
    with pytest.raises(ValueError):
        e2e.crc(b"\x00", 17)


def test_data_id_table_in_e2e_docstring_matches_dbc():
    rows = re.findall(r"^(\w+)\s+0x([0-9A-F]{3})\s+(\d+)$", e2e.__doc__, re.MULTILINE)
    assert {name: (int(i, 16), int(d)) for name, i, d in rows} == {
        m.name: (m.frame_id, data_id(m)) for m in load_database().messages
    }


@pytest.mark.parametrize(
    "name, resolution, half_range",
    [("e_y", 1e-4, 6.0), ("e_psi", 1e-5, 1.5), ("delta", 1e-6, 0.7)],
)
def test_telemetry_resolution_and_range(name, resolution, half_range):
    carriers = [m for m in load_database().messages if name in [s.name for s in m.signals]]
    assert len(carriers) == 1, f"{name} must be carried by exactly one message"
    msg = carriers[0]
    sig = msg.get_signal_by_name(name)
    assert msg.cycle_time == 10, "telemetry runs at the 100 Hz controller rate"
    assert sig.scale <= resolution * (1 + 1e-12)
    assert sig.is_signed
    raw_max = 2 ** (sig.length - 1) - 1
    assert raw_max * sig.scale >= half_range and sig.minimum <= -half_range
    assert "sample_counter" in [s.name for s in msg.signals]
    assert msg.get_signal_by_name("sample_counter").length >= 16


def test_telemetry_units():
    units = {"e_y": "m", "e_psi": "rad", "delta": "rad"}
    for msg in load_database().messages:
        for sig in msg.signals:
            if sig.name in units:
                assert sig.unit == units[sig.name]


def test_parameter_signals_cover_0_to_4_at_1e_minus_6():
    seen = []
    for frame_name, params in PARAM_FRAMES:
        msg = message(frame_name)
        assert "set_id" in [s.name for s in msg.signals]
        for p in params:
            sig = msg.get_signal_by_name(p)
            assert sig.scale <= 1e-6 * (1 + 1e-12)
            assert (sig.minimum, sig.maximum) == (0, 4)
            assert (2**sig.length - 1) * sig.scale >= 4.0
            assert sig.unit and sig.comment
            seen.append(p)
    assert tuple(seen) == THETA_NAMES


def test_enumerations_of_status_messages():
    state = message("LAP_STATUS").get_signal_by_name("state").choices
    assert {str(v) for v in state.values()} == {
        "IDLE",
        "ARMED",
        "RUNNING",
        "COMPLETED",
        "FAILED",
        "ABORTED",
    }
    cmd = message("LAP_CMD").get_signal_by_name("command").choices
    assert {"ARM", "START", "ABORT"} <= {str(v) for v in cmd.values()}
    ack = message("PARAM_ACK")
    assert ack.get_signal_by_name("set_crc").length == 32
    assert {str(v) for v in ack.get_signal_by_name("status").choices.values()} == {
        "ACCEPTED",
        "REJECTED",
    }
    faults = {
        str(v) for v in message("ECU_FAULT").get_signal_by_name("fault_code").choices.values()
    }
    assert {"HEARTBEAT_LOST_FALLBACK", "INVALID_SET", "INTERNAL"} <= faults


def test_heartbeats_both_ways():
    assert message("HB_TOOL").senders == ["TOOL"] and message("HB_TOOL").cycle_time
    assert message("HB_ECU").senders == ["ECU"] and message("HB_ECU").cycle_time


def test_worst_case_frame_bits_and_bus_load():
    assert frame_bits_worst_case(8) == 135  # 111 bits + 24 stuff bits
    assert frame_bits_worst_case(0) == 55
    load = bus_load()
    assert load <= 0.30
    # the figure documented in the DBC's header comment is the computed one
    text = dbc_path().read_text(encoding="cp1252")
    assert f"{100 * load:.2f} % of 500 kbit/s" in text


def test_the_lap_contract_matches_the_dbc():
    from dbc.lap_contract import DT, FAIL_E_PSI, FAIL_E_Y, HEARTBEAT_TIMEOUT_S, TELEMETRY_MESSAGES
    from dbc.theta import THETA_NAMES

    db = load_database()
    ten_ms = [m.name for m in db.messages if m.cycle_time and m.cycle_time / 1000.0 == DT]
    assert sorted(ten_ms) == sorted(TELEMETRY_MESSAGES)  # one sample = those frames, every DT
    tool = db.get_node_by_name("TOOL").comment
    assert f"more than {HEARTBEAT_TIMEOUT_S * 1000:.0f} ms (the default" in tool
    # both deviation limits end a lap FAILED with one reason, DEVIATION_LIMIT
    status = message("LAP_STATUS").comment
    assert (f"DEVIATION_LIMIT on the first sample with |e_y| > {FAIL_E_Y:g} m or "
            f"|e_psi| > {FAIL_E_PSI:g} rad") in status
    # the set window the ECU enforces (and answers REJECTED TIMEOUT when it closes)
    window = f"{ASSEMBLY_TIMEOUT_S * 1000:.0f} ms"
    set_a = message("PARAM_SET_A").comment
    assert f"within {window}." in set_a and f"not complete {window} after" in set_a
    carried = [s for name, _ in PARAM_FRAMES for s in message(name).signal_tree
               if s not in ("set_id", "e2e_crc", "e2e_counter")]
    assert tuple(carried) == THETA_NAMES  # the ECU maps DBC values onto the table by position
