"""`hil-tune session show|export` on real session files, and its errors for bad paths."""

from __future__ import annotations

import csv
import json
import sqlite3
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from hil_bridge.cli import main
from tuner.lf_dataset import LFDataset
from tuner.session import Session, SessionConfig

ROOT = Path(__file__).resolve().parents[1]


def _proposer(X_lf, Y_lf, X_hf, Y_hf, *, kind, acquisition, seed, **_failure_aware):
    theta = np.linspace(0.1, 0.6, 6) + 0.01 * len(X_hf)
    return SimpleNamespace(
        theta=theta,
        mean=0.2,
        std=0.05,
        acq_value=None,
        rho=None,
        kind=kind,
        fit_seconds=0.0,
        acq_seconds=0.0,
    )


@pytest.fixture
def session_file(tmp_path) -> Path:
    """A session with LF data, a completed, a failed and an abandoned lap, and a pending one."""
    rng = np.random.default_rng(3)
    lf = LFDataset(
        theta=rng.random((10, 6)),
        cost=np.linspace(0.4, 0.13, 10),
        completed=np.ones(10, bool),
        terms={},
        scenario="nominal",
        seed=1,
        acquisition=["init"] * 10,
        versions={},
    )
    path = tmp_path / "run.db"
    with Session.create(path, SessionConfig(scenario="nominal"), proposer=_proposer) as s:
        s.set_lf_data(lf)
        for outcome, kw in [
            ("completed", {"cost": 0.2345}),
            ("failed", {}),
            ("abandoned", {"note": "wet track"}),
        ]:
            t = s.propose()
            s.mark_running(t.number)
            s.tell(t.number, outcome, **kw)
        s.propose()
    return path


def test_show_prints_config_lf_summary_and_every_trial(session_file, capsys):
    assert main(["session", "show", str(session_file)]) == 0
    out = capsys.readouterr().out
    assert "scenario=nominal" in out and "model=ar1" in out and "failure cost=1" in out
    assert "LF set: 10 runs (0 failed), scenario nominal, best J 0.1300" in out
    rows = [
        line.split()
        for line in out.splitlines()
        if line.split()[:1] in (["1"], ["2"], ["3"], ["4"])
    ]
    assert [(r[0], r[1], r[2]) for r in rows] == [
        ("1", "proposal", "completed"),
        ("2", "proposal", "failed"),
        ("3", "proposal", "abandoned"),
        ("4", "proposal", "pending"),
    ]
    assert rows[0][3:9] == ["0.10", "0.20", "0.30", "0.40", "0.50", "0.60"]
    assert rows[0][9] == "0.2345" and rows[1][10] == "1.0000"  # failed: model J = failure cost
    assert rows[2][-2:] == ["wet", "track"]
    assert "best: trial 1 (proposal) J 0.2345" in out


def test_show_json_is_the_session_summary(session_file, capsys):
    assert main(["session", "show", str(session_file), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["config"]["model_kind"] == "ar1" and doc["lf"]["n"] == 10
    assert [t["status"] for t in doc["trials"]] == ["completed", "failed", "abandoned", "pending"]
    assert doc["trials"][2]["note"] == "wet track"
    assert doc["trials"][1]["theta"] == pytest.approx(np.linspace(0.1, 0.6, 6) + 0.01)


def test_show_does_not_disturb_a_running_lap(session_file, capsys):
    with Session.open(session_file, proposer=_proposer) as owner:
        owner.mark_running(4)
        assert main(["session", "show", str(session_file), "--json"]) == 0  # while the owner runs
        assert json.loads(capsys.readouterr().out)["trials"][3]["status"] == "running"
        owner.tell(4, "completed", cost=0.19)


def test_export_writes_csv_and_json(session_file, tmp_path):
    csv_out, json_out = tmp_path / "t.csv", tmp_path / "t.json"
    assert (
        main(
            ["session", "export", str(session_file), "--csv", str(csv_out), "--json", str(json_out)]
        )
        == 0
    )
    with csv_out.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["status"] for r in rows] == ["completed", "failed", "abandoned", "pending"]
    assert float(rows[0]["cost"]) == 0.2345
    doc = json.loads(json_out.read_text())
    assert len(doc["lf_points"]) == 10 and len(doc["trials"]) == 4


def _error(argv, capsys) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    return err


def test_errors_for_bad_paths(tmp_path, session_file, capsys):
    assert "no such session file" in _error(["session", "show", str(tmp_path / "nope.db")], capsys)
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"\x00garbage" * 200)
    assert "not a hil-tune session file" in _error(["session", "show", str(junk)], capsys)
    plain = tmp_path / "plain.db"
    sqlite3.connect(plain).execute("CREATE TABLE x (a)").connection.close()
    assert "not a hil-tune session file" in _error(
        ["session", "export", str(plain), "--csv", "o.csv"], capsys
    )
    assert "--csv F and/or --json F" in _error(["session", "export", str(session_file)], capsys)
    assert "cannot write" in _error(
        ["session", "export", str(session_file), "--csv", str(tmp_path / "no" / "x.csv")], capsys
    )


def test_newer_schema_is_a_clear_error(session_file, capsys):
    conn = sqlite3.connect(session_file)
    conn.execute("UPDATE meta SET value='99' WHERE key='schema_version'")
    conn.commit()
    conn.close()
    err = _error(["session", "show", str(session_file)], capsys)
    assert "schema version 99" in err and "upgrade hil-tuner" in err


def test_console_script_lists_session_without_importing_torch():
    code = (
        "import sys; from hil_bridge.cli import main\n"
        "try:\n    main(['session', '--help'])\nexcept SystemExit:\n    pass\n"
        "print('torch' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True
    )
    assert "show" in out.stdout and "export" in out.stdout
    assert out.stdout.strip().splitlines()[-1] == "False"
