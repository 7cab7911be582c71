"""`hil-tune sim` and `hil-tune stage1`, and the CLI's handling of user mistakes."""

import json
import subprocess
import sys

import numpy as np
import pytest

from dbc.theta import SAFE_THETA_NORMALISED
from hil_bridge.cli import main
from sim_ecu.lap import simulate_scenario
from tuner.lf_dataset import LFDataset

MANUAL = ",".join(str(v) for v in SAFE_THETA_NORMALISED)


def test_sim_json_has_the_contract_keys_and_matches_the_library(capsys):
    assert main(["sim", "--scenario", "study1", "--theta", MANUAL, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("cost", "completed", "e_y_rms", "e_psi_rms", "ddelta_rms", "lap_time", "max_abs_e_y"):
        assert key in out
    ref = simulate_scenario([[float(v) for v in MANUAL.split(",")]], "study1")
    assert out["cost"] == pytest.approx(float(ref.cost[0]), rel=1e-12)


def test_sim_writes_traces_and_plot(tmp_path):
    npz, png = tmp_path / "lap.npz", tmp_path / "lap.png"
    assert main(["sim", "--theta", MANUAL, "--traces", str(npz), "--plot", str(png)]) == 0
    tr = np.load(npz)
    assert {"t", "e_y", "e_psi", "delta"} <= set(tr.files)
    assert len(tr["t"]) > 3000
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "theta, msg",
    [
        ("0.1,0.2", "6 values"),
        ("0.1,0.2,0.3,0.4,0.5,1.2", "[0, 1]"),
        ("0.1,0.2,0.3,0.4,0.5,nan", "NaN"),
        ("a,b,c,d,e,f", "comma-separated numbers"),
    ],
)
def test_malformed_theta_is_a_one_line_error(theta, msg, capsys):
    assert main(["sim", "--theta", theta]) == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_unknown_scenario_lists_the_known_ones(capsys):
    assert main(["sim", "--theta", MANUAL, "--scenario", "mars"]) == 2
    err = capsys.readouterr().err
    assert "unknown scenario 'mars'" in err and "test-vehicle" in err


def test_console_script_runs_and_helps():
    out = subprocess.run([sys.executable, "-m", "hil_bridge.cli", "sim", "--help"],
                         capture_output=True, text=True, check=True).stdout
    assert "--theta" in out and "k_psi" in out


def test_stage1_command_scores_with_its_weights_and_records_them(tmp_path, capsys):
    out = tmp_path / "lf.json"
    w = (1.0, 2.0, 0.05)
    argv = ["stage1", "--scenario", "nominal", "--init", "3", "--ipv", "0", "--ei", "1",
            "--weights", "1,2,0.05", "--out", str(out)]
    assert main(argv) == 0
    lf = LFDataset.load(out)
    assert len(lf) == 4 and lf.weights == w
    again = simulate_scenario(lf.theta, "nominal", weights=w)
    np.testing.assert_allclose(lf.cost, again.cost, rtol=1e-12)


def test_traces_go_to_exactly_the_path_given(tmp_path):
    target = tmp_path / "lap-traces"  # no .npz suffix: numpy would add one to a name
    assert main(["sim", "--theta", MANUAL, "--traces", str(target)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lap-traces"]
    assert "e_y" in np.load(target)
