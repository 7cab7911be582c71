"""The headless demo end to end (tiny stage 1, few laps), and resuming its session."""

import json

import pytest

from dbc.theta import SAFE_THETA_NORMALISED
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
    assert summary["laps"] == 2  # two proposals driven to an outcome, whatever was lost
    assert summary["baseline_manual"]["theta"] == list(SAFE_THETA_NORMALISED)
    with Session.open(out / "session.db", readonly=True) as s:
        trials = s.trials()
        kinds = [t.kind for t in trials]
        assert kinds[:2] == ["baseline-manual", "baseline-sim"]
        assert sum(t.kind == "proposal" and t.status in ("completed", "failed")
                   for t in trials) == 2
        assert all(t.log_path and (out / "logs").exists() for t in trials)
        n_lf = s.lf_summary()["n"]
    # resume: one more lap, no new stage 1, no new baselines
    assert main(args + ["--laps", "3", "--json"]) == 0
    capsys.readouterr()
    with Session.open(out / "session.db", readonly=True) as s:
        trials = s.trials()
        assert sum(t.kind == "proposal" and t.status in ("completed", "failed")
                   for t in trials) == 3
        assert [t.kind for t in trials].count("baseline-manual") == 1
        assert s.lf_summary()["n"] == n_lf


def test_demo_refuses_bad_arguments(tmp_path, capsys):
    assert main(["demo", "--laps", "0", "--out", str(tmp_path / "x")]) == 2
    assert "--laps" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path / "missing" / "deeper")]) == 2
    assert "does not exist" in capsys.readouterr().err



def test_demo_refuses_a_file_that_is_no_session_before_it_starts_any_work(tmp_path, capsys,
                                                                          monkeypatch):
    from hil_bridge.proposer_process import PrecomputedProposer

    started = []
    monkeypatch.setattr(PrecomputedProposer, "warm_up", lambda self: started.append(1))
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"\x93not sqlite at all" * 100)
    assert main(["demo", "--session", str(junk), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "not a hil-tune session file" in err and "Traceback" not in err
    assert started == []  # the model worker (20 s to start on a loaded machine) never started


@pytest.mark.slow
def test_resume_drives_an_interrupted_baseline_again_and_counts_only_outcomes(tmp_path, capsys):
    import numpy as np

    from tuner.lf_dataset import LFDataset
    from tuner.session import SessionConfig

    path = tmp_path / "s.db"
    rng = np.random.default_rng(0)
    theta = rng.random((12, 6))
    with Session.create(path, SessionConfig(scenario="nominal", seed=0)) as s:
        s.set_lf_data(LFDataset(theta, 0.2 + 0.1 * theta.sum(axis=1), np.ones(12, bool),
                                scenario="nominal", seed=0))
        manual = s.add_baseline("baseline-manual")
        s.mark_running(manual.number, None)  # the process dies mid-lap: no outcome told
    out = tmp_path / "out"
    assert main(["demo", "--session", str(path), "--out", str(out), "--laps", "1",
                 "--time-scale", "20", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    with Session.open(path, readonly=True) as s:
        trials = s.trials()
    manuals = [t for t in trials if t.kind == "baseline-manual"]
    assert manuals[0].status == "interrupted"
    assert manuals[-1].status in ("completed", "failed")  # driven again until it had an outcome
    assert summary["baseline_manual"]["trial"] == manuals[-1].number
    assert summary["laps"] == 1
    assert any(x["trial"] == manuals[0].number for x in summary["lost_laps"])
