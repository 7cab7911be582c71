"""`hil-tune lap`: one lap over CAN from the command line, its JSON, exit codes and errors."""

from __future__ import annotations

import json
import re
import uuid

import can
import numpy as np
import pytest

from dbc import quantise
from dbc.theta import to_normalised, to_physical
from hil_bridge.cli import main
from hil_bridge.mcap_log import EventKind, McapLogReader
from sim_ecu.ecu import SimEcu
from sim_ecu.lap import simulate_laps
from sim_ecu.scenarios import get_scenario

GOOD = "0.3,0.1,0.3,0.7,0.6,0.3"
FAILING = "0.5,0.5,0.5,0.5,0.5,0.5"  # weaves: |e_ψ| > 0.12 rad after ~7.5 s


def simulated_cost(theta: str, scenario: str = "test-vehicle") -> float:
    """J of ``theta`` as the ECU applies it (quantised to the DBC) in the simulation."""
    applied = quantise(to_physical(np.array([float(v) for v in theta.split(",")])).tolist())
    sc = get_scenario(scenario)
    return float(simulate_laps(np.clip(to_normalised(np.array([applied])), 0, 1), sc.params,
                               effects=sc.effects).cost[0])


def run_json(capsys, *argv: str) -> tuple[int, dict]:
    code = main(["lap", *argv, "--json"])
    return code, json.loads(capsys.readouterr().out)


def test_completed_lap_json_matches_the_simulation_and_logs(capsys, tmp_path):
    log = tmp_path / "lap.mcap"
    code, row = run_json(capsys, "--theta", GOOD, "--log", str(log))
    assert code == 0, row
    for key in ("cost", "completed", "e_y_rms", "e_psi_rms", "ddelta_rms", "lap_time",
                "max_abs_e_y", "status", "stats"):
        assert key in row
    assert row["status"] == "completed" and row["completed"] is True
    assert row["cost"] == pytest.approx(simulated_cost(GOOD), rel=1e-3)
    assert row["stats"]["lost_samples"] == 0
    ends = [e for e in McapLogReader(log).events() if e.kind is EventKind.LAP_END]
    assert len(ends) == 1 and ends[0].data["cost"] == row["cost"]


def test_failed_lap_exits_1_with_the_failure_cost(capsys):
    code, row = run_json(capsys, "--theta", FAILING, "--failure-cost", "0.5")
    assert code == 1
    assert row["status"] == "failed" and row["completed"] is False
    assert row["cost"] == 0.5 and row["reason"] == "DEVIATION_LIMIT"  # weaves beyond |e_ψ| 0.12 rad


def test_human_output(capsys):
    assert main(["lap", "--theta", GOOD]) == 0
    out = capsys.readouterr().out
    head = re.match(r"completed  J = (\d\.\d{5})  lap time ", out)
    assert head and float(head[1]) == pytest.approx(simulated_cost(GOOD), rel=1e-3), out
    assert "0 samples lost" in out


def test_an_ecu_on_a_named_bus(capsys):
    """--interface/--channel: the ECU is another node (here a SimEcu on a shared virtual channel)."""
    channel = f"lap-cli-{uuid.uuid4().hex[:8]}"
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    try:
        with SimEcu(ecu_bus, scenario="nominal", time_scale=0.0):
            code, row = run_json(capsys, "--theta", GOOD, "--interface", "virtual",
                                 "--channel", channel)
    finally:
        ecu_bus.shutdown()
    assert code == 0 and row["status"] == "completed"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--theta", GOOD, "--envelope", "k_p=0.08:0.1"], "k_p = 0.148 is above the maximum 0.1"),
        (["--theta", GOOD, "--envelope", "k_q=0:0.01"], "--envelope: unknown parameter"),
        (["--theta", "0.5,0.5"], "--theta"),
        (["--theta", GOOD, "--scenario", "mars"], "unknown scenario"),
        (["--theta", GOOD, "--interface", "socketcan"], "--interface and --channel go together"),
        (["--theta", GOOD, "--interface", "socketcan", "--channel", "vcan0"], "no SocketCAN"),
        (["--theta", GOOD, "--interface", "virtual", "--channel", "x", "--scenario", "nominal"],
         "only to the embedded"),
        (["--theta", GOOD, "--log", "/no/such/dir/x.mcap"], "does not exist"),
        (["--theta", GOOD, "--time-scale", "-1"], "--time-scale"),
    ],
)
def test_user_errors_exit_2_with_one_line(capsys, argv, message):
    assert main(["lap", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1



def test_a_long_gc_pass_during_the_lap_does_not_lose_the_heartbeat(capsys, long_gc_passes):
    """``hil-tune lap`` freezes the heap before the lap (a long test process lost a lap this way)."""
    code, row = run_json(capsys, "--theta", GOOD, "--time-scale", "10")
    assert code == 0, row
    assert len(long_gc_passes) >= 5 and max(long_gc_passes) < 0.1, long_gc_passes
