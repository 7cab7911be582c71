"""DCM calibration export: a session trial's θ as a DAMOS DCM file, parsed back to the same θ."""

from __future__ import annotations

import numpy as np
import pytest

from dbc import quantise
from dbc.a2l import load_a2l
from dbc.theta import SAFE_THETA_NORMALISED, THETA_TABLE, to_physical
from hil_bridge.cli import main
from hil_bridge.dcm import DcmError, dcm_text, read_dcm, theta_from_dcm, write_dcm
from tests.test_session_cli import session_file  # noqa: F401 - the fixture
from tuner.session import Session


def test_round_trip_exact(tmp_path):
    theta = quantise(to_physical(np.array(SAFE_THETA_NORMALISED)).tolist())
    path = write_dcm(tmp_path / "x.dcm", theta, comments=["a test"])
    values = read_dcm(path)
    assert theta_from_dcm(values) == theta  # bit for bit
    a2l = load_a2l()
    for spec in THETA_TABLE:
        assert values[spec.name].unit == a2l[spec.name].unit
        assert values[spec.name].description == a2l[spec.name].description
    text = path.read_text()
    assert "KONSERVIERUNG_FORMAT 2.0" in text and "FESTWERT k_psi" in text


def test_parser_skips_other_blocks_and_reports_errors(tmp_path):
    text = dcm_text([0.01, 0.02, 0.03, 0.4, 0.05, 0.06]).replace(
        "KONSERVIERUNG_FORMAT 2.0",
        "KONSERVIERUNG_FORMAT 2.0\n\nFUNKTIONEN\n   FKT lat_ctrl \"1.0\" \"lateral\"\nEND\n\n"
        "KENNLINIE curve 2\n   ST/X 0 1\n   WERT 1 2\nEND\n! a comment")
    (tmp_path / "a.dcm").write_text(text)
    assert theta_from_dcm(read_dcm(tmp_path / "a.dcm")) == (0.01, 0.02, 0.03, 0.4, 0.05, 0.06)
    (tmp_path / "b.dcm").write_text("FESTWERT k_p\n WERT 1\nEND\n")
    with pytest.raises(DcmError, match="KONSERVIERUNG_FORMAT"):
        read_dcm(tmp_path / "b.dcm")
    (tmp_path / "c.dcm").write_text("KONSERVIERUNG_FORMAT 2.0\nFESTWERT k_p\n WERT x\nEND\n")
    with pytest.raises(DcmError, match="not a number"):
        read_dcm(tmp_path / "c.dcm")
    with pytest.raises(DcmError, match="lacks"):
        theta_from_dcm({})


def test_session_export_dcm_best_and_any_trial(session_file, tmp_path, capsys):  # noqa: F811
    best = tmp_path / "best.dcm"
    assert main(["session", "export", str(session_file), "--dcm", str(best)]) == 0
    with Session.open(session_file, readonly=True) as s:
        trial_best, trial_2 = s.best(), s.trial(2)
    expect = quantise(to_physical(np.array(trial_best.theta)).tolist())
    assert theta_from_dcm(read_dcm(best)) == expect
    assert f"trial {trial_best.number}" in best.read_text()
    other = tmp_path / "t2.dcm"
    assert main(["session", "export", str(session_file), "--dcm", str(other),
                 "--trial", "2"]) == 0
    assert theta_from_dcm(read_dcm(other)) == quantise(
        to_physical(np.array(trial_2.theta)).tolist())
    assert main(["session", "export", str(session_file), "--trial", "2"]) == 2
    assert "--dcm" in capsys.readouterr().err
