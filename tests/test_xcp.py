"""XCP on CAN: the A2L against the θ table, the ECU's slave, the pyxcp write path, a full lap."""

from __future__ import annotations

import json
import logging
import struct
import time

import numpy as np
import pytest

from dbc import quantise
from dbc.a2l import A2lError, a2l_path, load_a2l, render_a2l
from dbc.envelope import Envelope, EnvelopeError
from dbc.theta import THETA_NAMES, THETA_TABLE, to_physical
from dbc.xcp import (
    CAL_BASE,
    CAN_ID_MASTER,
    CAN_ID_SLAVE,
    PARAM_ADDRESSES,
    PID_ERR,
    PID_RES,
    SET_ID_ADDRESS,
    Cmd,
    Err,
)
from hil_bridge.cli import main
from hil_bridge.client import SyncEcuClient
from hil_bridge.simulated_car import embedded_car
from hil_bridge.xcp_writer import XcpParamWriter, XcpWriteError
from sim_ecu.xcp_slave import XcpSlave

GOOD = (0.3, 0.1, 0.3, 0.7, 0.6, 0.3)


# -- the A2L ------------------------------------------------------------------------------------


def test_a2l_limits_names_units_equal_the_theta_table():
    """Fails when the θ table changes and the shipped A2L was not regenerated
    (``python -m dbc.a2l``)."""
    a2l = load_a2l()
    for spec in THETA_TABLE:
        c = a2l[spec.name]
        assert (c.lower, c.upper) == (spec.low, spec.high), spec.name
        assert c.unit == spec.unit.replace("·", "*")
        assert c.address == PARAM_ADDRESSES[spec.name] and c.data_type == "ULONG"
        assert c.to_phys(c.to_raw(spec.high)) == pytest.approx(spec.high, abs=1e-12)
    assert (a2l.can_id_master, a2l.can_id_slave) == (CAN_ID_MASTER, CAN_ID_SLAVE)
    assert a2l["cal_set_id"].address == SET_ID_ADDRESS and a2l.byte_order == "<"
    assert a2l_path().read_text() == render_a2l(THETA_TABLE)


def test_a2l_conversion_is_the_dbc_quantisation():
    a2l = load_a2l()
    phys = to_physical(np.array(GOOD))
    via_a2l = tuple(a2l[n].to_phys(a2l[n].to_raw(v)) for n, v in zip(THETA_NAMES, phys))
    assert via_a2l == quantise(phys.tolist())


def test_a2l_reader_errors(tmp_path):
    bad = tmp_path / "bad.a2l"
    bad.write_text('/begin PROJECT p ""\n /begin MODULE m ""\n /end PROJECT\n')
    with pytest.raises(A2lError, match="does not close"):
        load_a2l(bad)
    with pytest.raises(A2lError, match="cannot read"):
        load_a2l(tmp_path / "missing.a2l")
    text = a2l_path().read_text().replace("CAN_ID_MASTER 0x6F0", "")
    bad.write_text(text)
    with pytest.raises(A2lError, match="CAN_ID_MASTER"):
        load_a2l(bad)


# -- the slave on its own -----------------------------------------------------------------------


def _slave(check=None):
    applied = {}

    def commit(set_id, theta):
        applied[set_id] = theta

    theta = quantise(to_physical(np.array(GOOD)).tolist())
    in_table = (lambda t: None if all(s.low - 1e-9 <= v <= s.high + 1e-9
                                      for s, v in zip(THETA_TABLE, t)) else Err.ERR_OUT_OF_RANGE)
    slave = XcpSlave(theta, check=check or in_table, commit=commit, active_set_id=lambda: 7)
    return slave, applied


def _one(slave, *payload: int | bytes) -> bytes:
    data = b"".join(p if isinstance(p, bytes) else bytes([p]) for p in payload)
    (out,) = slave.handle(data)
    return out


def test_slave_ignores_everything_before_connect_and_answers_connect():
    slave, _ = _slave()
    assert slave.handle(bytes([Cmd.GET_STATUS])) == []
    res = _one(slave, Cmd.CONNECT, 0)
    assert res[0] == PID_RES and res[3] == 8  # MAX_CTO
    assert _one(slave, Cmd.GET_STATUS)[0] == PID_RES
    assert _one(slave, Cmd.DISCONNECT) == bytes([PID_RES])
    assert slave.handle(bytes([Cmd.GET_STATUS])) == []


@pytest.mark.parametrize("payload, code", [
    # SHORT_UPLOAD outside the calibration page / straddling its end / with address extension
    ((Cmd.SHORT_UPLOAD, 4, 0, 0, struct.pack("<I", 0x2000_0000)), Err.ERR_ACCESS_DENIED),
    ((Cmd.SHORT_UPLOAD, 4, 0, 0, struct.pack("<I", SET_ID_ADDRESS - 1)), Err.ERR_ACCESS_DENIED),
    ((Cmd.SHORT_UPLOAD, 4, 0, 1, struct.pack("<I", CAL_BASE)), Err.ERR_ACCESS_DENIED),
    # lengths beyond MAX_CTO
    ((Cmd.SHORT_UPLOAD, 8, 0, 0, struct.pack("<I", CAL_BASE)), Err.ERR_OUT_OF_RANGE),
    ((Cmd.DOWNLOAD, 7, bytes(6)), Err.ERR_OUT_OF_RANGE),
    ((Cmd.UPLOAD, 0), Err.ERR_OUT_OF_RANGE),
    ((Cmd.SHORT_DOWNLOAD, 1, 0, 0, struct.pack("<I", CAL_BASE)), Err.ERR_OUT_OF_RANGE),
    # malformed and unknown
    ((Cmd.SET_MTA, 0, 0), Err.ERR_CMD_SYNTAX),
    ((Cmd.DOWNLOAD, 4, 0, 0), Err.ERR_CMD_SYNTAX),
    ((0xD0,), Err.ERR_CMD_UNKNOWN),
])
def test_slave_error_packets_change_nothing(payload, code):
    slave, applied = _slave()
    _one(slave, Cmd.CONNECT, 0)
    page = bytes(slave.page)
    assert _one(slave, *payload) == bytes([PID_ERR, code])
    assert bytes(slave.page) == page and not applied


def test_slave_refuses_values_outside_the_table_and_set_id_0():
    slave, applied = _slave()
    _one(slave, Cmd.CONNECT, 0)
    page = bytes(slave.page)
    t_d_max = THETA_TABLE[4].high
    _one(slave, Cmd.SET_MTA, 0, 0, 0, struct.pack("<I", PARAM_ADDRESSES["t_d"]))
    too_big = struct.pack("<I", round((t_d_max + 0.01) / 1e-6))
    assert _one(slave, Cmd.DOWNLOAD, 4, too_big) == bytes([PID_ERR, Err.ERR_OUT_OF_RANGE])
    _one(slave, Cmd.SET_MTA, 0, 0, 0, struct.pack("<I", SET_ID_ADDRESS))
    assert _one(slave, Cmd.DOWNLOAD, 1, 0) == bytes([PID_ERR, Err.ERR_OUT_OF_RANGE])
    assert bytes(slave.page) == page and not applied
    # a good write, applied by cal_set_id; UPLOAD in block mode reads the page and the set id
    _one(slave, Cmd.SET_MTA, 0, 0, 0, struct.pack("<I", PARAM_ADDRESSES["t_d"]))
    ok = struct.pack("<I", round(t_d_max / 1e-6))
    assert _one(slave, Cmd.DOWNLOAD, 4, ok) == bytes([PID_RES])
    assert _one(slave, Cmd.GET_STATUS)[1] & 0x01  # STORE_CAL_REQ: written, not applied yet
    _one(slave, Cmd.SET_MTA, 0, 0, 0, struct.pack("<I", SET_ID_ADDRESS))
    assert _one(slave, Cmd.DOWNLOAD, 1, 42) == bytes([PID_RES])
    assert applied[42][4] == pytest.approx(t_d_max)
    _one(slave, Cmd.SET_MTA, 0, 0, 0, struct.pack("<I", CAL_BASE))
    frames = slave.handle(bytes([Cmd.UPLOAD, 25]))
    assert len(frames) == 4 and all(f[0] == PID_RES for f in frames)
    data = b"".join(f[1:] for f in frames)
    assert data[:24] == bytes(slave.page[:24]) and data[24] == 7  # the ECU's active set id


# -- on the bus: the bridge's pyxcp writer, a second pyxcp master, the lap ------------------------


def _pyxcp_master(channel: str):
    """A plain pyxcp master of its own, configured here in code, on the car's virtual channel."""
    from pyxcp.config import create_application_from_config
    from pyxcp.master import Master

    app = create_application_from_config({
        "Transport": {"CAN": {"interface": "virtual", "channel": channel,
                              "can_id_master": CAN_ID_MASTER, "can_id_slave": CAN_ID_SLAVE}},
        "General": {"disable_error_handling": True},
    }, log_level=logging.ERROR)
    app.transport.layer = "CAN"
    app.transport.timeout = 1.0
    master = Master("can", app)
    master.transport.connect()
    master.connect()
    return master


def _upload_theta(master) -> tuple[float, ...]:
    a2l = load_a2l()
    return tuple(a2l[n].decode(bytes(master.shortUpload(4, a2l[n].address))[:4])
                 for n in THETA_NAMES)


def test_full_lap_with_theta_written_over_xcp_and_read_back_by_a_second_master():
    from pyxcp.types import XcpResponseError

    with embedded_car("test-vehicle", 0.0, heartbeat_timeout=1.0) as car:
        with SyncEcuClient(car.bus, writer=XcpParamWriter()) as client:
            written = client.write_params(GOOD)
            assert written.theta_physical == quantise(to_physical(np.array(GOOD)).tolist())
            assert car.ecu.active_set_id == written.set_id
            assert car.ecu.active_theta == written.theta_physical
            assert car.ecu.xcp.stats.commits == 1 and car.ecu.xcp.stats.errors == 0
            result = client.run_lap(timeout=60)
        assert result.status == "completed", result.summary()
        assert result.set_id == written.set_id and result.n_samples > 3000

        master = _pyxcp_master(car.channel)
        try:
            assert _upload_theta(master) == written.theta_physical
            page = bytes(car.ecu.xcp.page)
            a2l = load_a2l()
            k_p = a2l["k_p"]
            master.setMta(k_p.address)
            with pytest.raises(XcpResponseError) as err:  # out of range for the θ table
                master.download(struct.pack("<I", k_p.to_raw(k_p.upper + 0.01)))
            assert int(err.value.get_error_code()) == Err.ERR_OUT_OF_RANGE
            with pytest.raises(XcpResponseError) as err:  # no memory there
                master.shortUpload(4, 0x2000_0000)
            assert int(err.value.get_error_code()) == Err.ERR_ACCESS_DENIED
            master.setMta(0x2000_0000)
            with pytest.raises(XcpResponseError) as err:
                master.download(struct.pack("<I", 1))
            assert int(err.value.get_error_code()) == Err.ERR_ACCESS_DENIED
            assert bytes(car.ecu.xcp.page) == page
            assert car.ecu.active_theta == written.theta_physical
            assert _upload_theta(master) == written.theta_physical
            master.disconnect()
        finally:
            master.close()


def test_xcp_and_dbc_writes_drive_the_same_lap():
    costs = []
    for writer in (None, XcpParamWriter()):
        with (embedded_car("nominal", 0.0, heartbeat_timeout=1.0) as car,
              SyncEcuClient(car.bus, writer=writer) as client):
            client.write_params(GOOD)
            costs.append(client.run_lap(timeout=60).cost)
    assert costs[0] == costs[1]


def test_envelope_and_ecu_refusals_on_the_xcp_path():
    with embedded_car("nominal", 0.0, heartbeat_timeout=1.0) as car:
        env = Envelope.parse("k_p=0.08:0.1")
        with SyncEcuClient(car.bus, envelope=env, writer=XcpParamWriter()) as client:
            with pytest.raises(EnvelopeError):
                client.write_params(GOOD)
            assert car.ecu.xcp.stats.commands == 0  # refused before any XCP traffic
            assert client.confirmed is None
        # the ECU refuses what its own table does not allow even if the A2L is wider
        a2l = load_a2l()
        wide = dict(a2l.characteristics)
        wide["k_p"] = type(wide["k_p"])(**{**wide["k_p"].__dict__, "upper": 1.0})
        writer = XcpParamWriter(type(a2l)(a2l.path, wide, a2l.can_id_master, a2l.can_id_slave,
                                          a2l.byte_order))
        with SyncEcuClient(car.bus, envelope=Envelope(), writer=writer) as client:
            theta = list(GOOD)
            with pytest.raises(XcpWriteError, match="ERR_OUT_OF_RANGE") as err:
                client.client.writer.write_sync((0.5, *quantise(
                    to_physical(np.array(theta)).tolist())[1:]), 9)
            assert err.value.code == "ERR_OUT_OF_RANGE"
            assert car.ecu.active_set_id != 9


def test_an_xcp_lap_replays_with_its_theta_and_j(tmp_path):
    from hil_bridge.mcap_log import McapLogWriter
    from hil_bridge.replay import replay_file

    log = tmp_path / "xcp.mcap"
    with (embedded_car("nominal", 0.0, heartbeat_timeout=1.0) as car,
          McapLogWriter(log) as writer,
          SyncEcuClient(car.bus, log=writer, writer=XcpParamWriter()) as client):
        written = client.write_params(GOOD)
        live = client.run_lap(timeout=60)
    assert live.status == "completed", live.summary()
    (lap,), _ = replay_file(log)  # θ recovered from the logged XCP writes, J as live
    assert lap.result.theta_physical == written.theta_physical
    assert lap.result.cost == pytest.approx(live.cost, rel=1e-12)


def test_lap_cli_write_protocol_xcp(capsys, tmp_path):
    code = main(["lap", "--theta", ",".join(map(str, GOOD)), "--write-protocol", "xcp",
                 "--scenario", "nominal", "--json"])
    row = json.loads(capsys.readouterr().out)
    assert code == 0 and row["status"] == "completed" and row["write_protocol"] == "xcp", row
    missing = tmp_path / "none.a2l"
    assert main(["lap", "--theta", ",".join(map(str, GOOD)), "--write-protocol", "xcp",
                 "--a2l", str(missing)]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert main(["lap", "--theta", ",".join(map(str, GOOD)), "--a2l", str(missing)]) == 2


def test_a_calibration_write_during_a_lap_is_refused_and_changes_nothing():
    from concurrent.futures import ThreadPoolExecutor

    from pyxcp.types import XcpResponseError

    from dbc import LapState

    with (embedded_car("nominal", 10.0, heartbeat_timeout=1.0) as car,
          SyncEcuClient(car.bus) as client, ThreadPoolExecutor(1) as pool):
        written = client.write_params(GOOD)  # the DBC path; XCP sees the same set
        lap = pool.submit(client.run_lap, timeout=60)
        deadline = time.monotonic() + 10
        while car.ecu.state != LapState.RUNNING and time.monotonic() < deadline:
            time.sleep(0.01)
        master = _pyxcp_master(car.channel)
        try:
            assert _upload_theta(master) == written.theta_physical
            k_p = load_a2l()["k_p"]
            master.setMta(k_p.address)
            with pytest.raises(XcpResponseError) as err:
                master.download(k_p.encode(0.01))
            assert int(err.value.get_error_code()) == Err.ERR_RESOURCE_TEMPORARY_NOT_ACCESSIBLE
            assert car.ecu.active_theta == written.theta_physical
            master.disconnect()
        finally:
            master.close()
            client.abort()
        assert lap.result().status == "aborted"
