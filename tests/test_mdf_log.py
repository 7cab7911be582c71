"""ASAM MDF 4 lap logs: written through python-can's MF4 writer, read here with asammdf's own API,
replayed to the live J."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dbc import dbc_path
from dbc.database import message
from hil_bridge.cli import main
from hil_bridge.mdf_log import MdfLogWriter, log_format, open_log
from hil_bridge.replay import replay_file

GOOD = "0.3,0.1,0.3,0.7,0.6,0.3"
TELEMETRY = ("TELEM_TRACKING", "TELEM_STEER", "TELEM_PROGRESS")


@pytest.fixture(scope="module")
def mf4_lap(tmp_path_factory):
    """One lap of the embedded car logged to .mf4 by ``hil-tune lap`` (live result as JSON)."""
    import contextlib
    import io

    path = tmp_path_factory.mktemp("mdf") / "lap.mf4"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["lap", "--theta", GOOD, "--scenario", "nominal", "--log", str(path),
                     "--json"])
    row = json.loads(out.getvalue())
    assert code == 0 and row["status"] == "completed", row
    return path, row


def test_mf4_opens_in_asammdf_with_every_telemetry_frame(mf4_lap):
    from asammdf import MDF

    path, row = mf4_lap
    n = row["n_samples"]
    with MDF(str(path)) as mdf:
        assert mdf.version.startswith("4.")
        ids = mdf.get("CAN_DataFrame.ID").samples
        for name in TELEMETRY:
            assert int(np.sum(ids == message(name).frame_id)) == n, name
        assert any(a.file_name == "hil_tuner.dbc" for a in mdf.attachments)
        # asammdf decodes the bus log with the DBC: e_y of every sample, in order, in metres
        decoded = mdf.extract_bus_logging({"CAN": [(str(dbc_path()), 0)]})
        e_y = decoded.get("e_y")
        counter = decoded.get("sample_counter", group=_group_of(decoded, "e_y"))
        assert len(e_y.samples) == n and e_y.unit == "m"
        assert np.array_equal(counter.samples, np.arange(n) & 0xFFFF)
        assert np.sqrt(np.mean(e_y.samples ** 2)) == pytest.approx(row["e_y_rms"], rel=1e-9)


def _group_of(mdf, channel: str) -> int:
    return next(i for i, g in enumerate(mdf.groups) if any(c.name == channel for c in g.channels))


def test_mf4_replay_scores_the_live_lap(mf4_lap, capsys):
    path, row = mf4_lap
    laps, note = replay_file(path)
    assert note is None and len(laps) == 1
    lap = laps[0].result
    assert lap.status == "completed" and lap.n_samples == row["n_samples"]
    assert lap.cost == pytest.approx(row["cost"], rel=1e-9)
    assert lap.theta_physical is not None  # θ from the logged PARAM_SET frames
    assert main(["replay", str(path), "--json"]) == 0
    replayed = json.loads(capsys.readouterr().out)["laps"][0]
    assert replayed["cost"] == pytest.approx(row["cost"], rel=1e-9)


def test_log_format_choice(tmp_path):
    assert log_format("a.mf4") == "mf4" and log_format("a.MF4") == "mf4"
    assert log_format("a.mcap") == "mcap" and log_format("a.log") == "mcap"
    assert log_format("a.mcap", "mf4") == "mf4"
    with pytest.raises(ValueError):
        log_format("a", "blf")
    with open_log(tmp_path / "x.dat", "mf4") as log:
        assert isinstance(log, MdfLogWriter)
    assert (tmp_path / "x.dat").stat().st_size > 0


def test_the_command_line_defers_asammdf_and_still_writes_and_replays_mf4(tmp_path):
    """python-can imports asammdf (and pandas) at ``import can``, ~1 s per process: the CLI and
    the ECU process defer it until an .mf4 is written or read."""
    import subprocess
    import sys
    from pathlib import Path

    from asammdf import MDF

    root = Path(__file__).resolve().parents[1]
    probe = ("import sys; import hil_bridge.cli; hil_bridge.cli.build_parser(); "
             "import sim_ecu.ecu; print(bool(sys.modules.get('asammdf')))")
    out = subprocess.run([sys.executable, "-c", probe], cwd=root, capture_output=True,
                         text=True, check=True)
    assert out.stdout.strip() == "False"
    log = tmp_path / "lap.mf4"
    # a fresh process that deferred asammdf (as the CLI does), with the ECU watchdog relaxed to
    # 1 s as in the other lap tests on this loaded host
    script = f"""
import json, sys
from hil_bridge.lazy_mdf import defer_asammdf
defer_asammdf()
from hil_bridge.client import SyncEcuClient
from hil_bridge.simulated_car import embedded_car
from hil_bridge.mdf_log import MdfLogWriter
before = bool(sys.modules.get("asammdf"))
with (embedded_car("nominal", 0.0, heartbeat_timeout=1.0) as car,
      MdfLogWriter({str(log)!r}) as log, SyncEcuClient(car.bus, log=log) as client):
    client.write_params([{GOOD}])
    r = client.run_lap(timeout=60)
print(json.dumps({{"before": before, "status": r.status, "cost": r.cost, "n": r.n_samples}}))
"""
    lap = subprocess.run([sys.executable, "-c", script], check=False, cwd=root,
                         capture_output=True, text=True)
    assert lap.returncode == 0, lap.stderr
    row = json.loads(lap.stdout)
    assert row["before"] is False and row["status"] == "completed", row
    with MDF(str(log)) as mdf:
        ids = mdf.get("CAN_DataFrame.ID").samples
        assert int(np.sum(ids == message("TELEM_STEER").frame_id)) == row["n"]
    rep = subprocess.run([sys.executable, "-m", "hil_bridge.cli", "replay", str(log), "--json"],
                         check=False, cwd=root, capture_output=True, text=True)
    assert rep.returncode == 0, rep.stderr
    assert json.loads(rep.stdout)["laps"][0]["cost"] == pytest.approx(row["cost"], rel=1e-9)
