"""The headless demo end to end (tiny stage 1, few laps), and resuming its session."""

import json

import pytest

from hil_bridge.cli import main
from tuner.session import Session


@pytest.mark.slow
def test_demo_writes_its_report_and_resumes(tmp_path, capsys):
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--ipv", "2", "--ei", "2", "--time-scale", "20"]
    assert main(args + ["--laps", "2", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    for f in ("summary.json", "fig8_sim_vs_true.png", "fig9_cost_per_query.png", "tab3.md", "session.db"):
        assert (out / f).exists(), f
    assert summary["laps"] + summary["invalid_or_abandoned"] == 2
    assert summary["baseline_manual"]["theta"] == [0.49, 0.42, 0.82, 0.73, 0.32, 0.28]
    with Session.open(out / "session.db", readonly=True) as s:
        trials = s.trials()
        kinds = [t.kind for t in trials]
        assert kinds[:2] == ["baseline-manual", "baseline-sim"]
        assert kinds.count("proposal") == 2
        assert all(t.log_path and (out / "logs").exists() for t in trials)
        n_lf = s.lf_summary()["n"]
    # resume: one more lap, no new stage 1, no new baselines
    assert main(args + ["--laps", "3", "--json"]) == 0
    capsys.readouterr()
    with Session.open(out / "session.db", readonly=True) as s:
        kinds = [t.kind for t in s.trials()]
        assert kinds.count("proposal") == 3 and kinds.count("baseline-manual") == 1
        assert s.lf_summary()["n"] == n_lf


def test_demo_refuses_bad_arguments(tmp_path, capsys):
    assert main(["demo", "--laps", "0", "--out", str(tmp_path / "x")]) == 2
    assert "--laps" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path / "missing" / "deeper")]) == 2
    assert "does not exist" in capsys.readouterr().err
