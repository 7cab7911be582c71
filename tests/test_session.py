"""The stage-2 session engine on a real SQLite file: write before act, every outcome, what the
model sees, resume after SIGKILL, exports, and errors for bad files."""

from __future__ import annotations

import csv
import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from tuner import store
from tuner.feasibility import FAILED_USAGE
from tuner.lf_dataset import LFDataset
from tuner.objective import CostTerms
from tuner.session import CSV_COLUMNS, MANUAL_THETA, Session, SessionConfig, SessionError

ROOT = Path(__file__).resolve().parents[1]


def make_lf(n: int = 12, seed: int = 0) -> LFDataset:
    rng = np.random.default_rng(seed)
    theta = rng.random((n, 6))
    cost = 0.1 + 0.3 * rng.random(n)
    completed = np.ones(n, bool)
    completed[-1] = False
    cost[-1] = 0.5  # a failed simulated run carries the simulation failure cost
    terms = {"e_y_rms": rng.random(n), "e_psi_rms": rng.random(n), "ddelta_rms": rng.random(n)}
    acq = ["init"] * 4 + ["ipv"] * 4 + ["ei"] * (n - 8)
    return LFDataset(
        theta,
        cost,
        completed,
        terms,
        scenario="nominal",
        seed=7,
        acquisition=acq,
        versions={"botorch": "0.18.1"},
    )


class RecordingProposer:
    """Deterministic stand-in for tuner.propose.propose_next that records what it was given."""

    def __init__(self) -> None:
        self.calls: list[dict] = []

    def __call__(self, X_lf, Y_lf, X_hf, Y_hf, *, kind, acquisition, seed, **failure_aware):
        self.calls.append(
            {
                "X_lf": X_lf.copy(),
                "Y_lf": Y_lf.copy(),
                "X_hf": X_hf.copy(),
                "Y_hf": Y_hf.copy(),
                "kind": kind,
                "acquisition": acquisition,
                "seed": seed,
                **failure_aware,
            }
        )
        theta = (np.arange(6) * 0.1 + seed * 0.037) % 1.0
        return SimpleNamespace(
            theta=theta,
            mean=0.2,
            std=0.05,
            acq_value=None if not len(X_hf) else -1.5,
            rho=0.9,
            kind=kind,
            fit_seconds=0.01,
            acq_seconds=0.02,
        )


@pytest.fixture
def proposer() -> RecordingProposer:
    return RecordingProposer()


@pytest.fixture
def session(tmp_path, proposer):
    s = Session.create(
        tmp_path / "s.db", SessionConfig(scenario="nominal", seed=100), proposer=proposer
    )
    s.set_lf_data(make_lf())
    yield s
    s.close()


def drive(s: Session, outcome: str, **kw):
    """Propose, start and tell one lap."""
    t = s.propose()
    s.mark_running(t.number, log_path=f"lap{t.number}.mcap")
    return s.tell(t.number, outcome, **kw)


# ------------------------------------------------------------------ write before act


def test_proposal_is_committed_as_pending_before_it_is_returned(session, proposer):
    t = session.propose()
    # another connection (as another process would) already sees it, before anyone acts on it
    with Session.open(session.path, readonly=True) as reader:
        [seen] = reader.trials()
    assert seen.status == "pending" and seen.kind == "proposal"
    assert seen.theta == t.theta
    assert seen.pred_mean == 0.2 and seen.pred_std == 0.05 and seen.rho == 0.9
    assert seen.acq_value is None  # first proposal: LF data only
    assert proposer.calls[0]["X_hf"].shape == (0, 6)
    assert proposer.calls[0]["kind"] == "ar1" and proposer.calls[0]["acquisition"] == "logei"


def test_pending_proposal_is_returned_again_instead_of_a_new_one(session, proposer):
    first = session.propose()
    again = session.propose()
    assert again == first
    assert len(proposer.calls) == 1
    assert len(session.trials()) == 1


def test_no_proposal_while_a_lap_is_running_or_a_baseline_is_open(session):
    t = session.propose()
    session.mark_running(t.number)
    with pytest.raises(SessionError, match="running"):
        session.propose()
    session.tell(t.number, "completed", cost=0.3)
    b = session.add_baseline("baseline-manual")
    with pytest.raises(SessionError, match="baseline-manual"):
        session.propose()
    session.tell(b.number, "abandoned", note="track closed")
    assert session.propose().number == b.number + 1


def test_the_seed_counts_the_model_data_so_a_lost_lap_is_proposed_again(session, proposer):
    drive(session, "completed", cost=0.3)
    session.add_baseline("baseline-manual")
    session.tell(2, "abandoned", note="driver break")
    lost = drive(session, "abandoned", note="traffic on the track")
    again = drive(session, "completed", cost=0.25)
    after = session.propose()
    # trial 4 was driven with the same data as the lost trial 3: the same seed, so the same θ
    assert [c["seed"] for c in proposer.calls] == [101, 102, 102, 103]
    assert again.theta == lost.theta and after.theta != again.theta
    assert [t.seed for t in session.trials()] == [101, None, 102, 102, 103]


def test_mark_running_needs_a_pending_trial_and_records_log_path(session):
    t = drive(session, "completed", cost=0.3)
    assert t.log_path == "lap1.mcap" and t.started_at is not None and t.finished_at is not None
    with pytest.raises(SessionError, match="completed"):
        session.mark_running(1)
    with pytest.raises(SessionError, match="no trial 9"):
        session.mark_running(9)


# ------------------------------------------------------------------ outcomes and model data


@pytest.mark.parametrize(
    ("outcome", "kw", "model_cost"),
    [
        (
            "completed",
            {"cost": 0.31, "terms": CostTerms(0.31, 0.1, 0.05, 2.0), "lap_time": 61.5},
            0.31,
        ),
        ("failed", {"cost": 4.2, "note": "left the track at s=812 m"}, 1.0),
        ("abandoned", {"note": "rain"}, None),
        ("invalid", {"cost": 0.3, "stats": {"lost": 17, "duplicated": 0}}, None),
    ],
)
def test_every_outcome_is_recorded(session, outcome, kw, model_cost):
    t = drive(session, outcome, **kw)
    assert t.status == outcome
    assert t.model_cost == model_cost
    assert t.finished_at is not None
    stored = Session.open(session.path, readonly=True)
    try:
        assert stored.trial(t.number) == t
        assert stored.trial(t.number).stats == kw.get("stats")
    finally:
        stored.close()
    if outcome == "completed":
        assert (t.e_y_rms, t.e_psi_rms, t.ddelta_rms, t.lap_time) == (0.1, 0.05, 2.0, 61.5)


def test_model_sees_completed_and_failed_only_with_the_failure_cost(tmp_path, proposer):
    cfg = SessionConfig(failure_cost=0.8)
    s = Session.create(tmp_path / "m.db", cfg, proposer=proposer)
    lf = make_lf()
    s.set_lf_data(lf)
    drive(s, "completed", cost=0.30)  # 1
    drive(s, "failed", cost=3.5)  # 2 → failure cost
    drive(s, "abandoned", note="red flag")  # 3
    drive(s, "invalid", cost=0.01, stats={"lost": 3})  # 4 (a too-good J: not data)
    t5 = s.propose()
    s.mark_running(t5.number)
    s.close()
    s = Session.open(tmp_path / "m.db", proposer=proposer)  # 5 → interrupted
    b = s.add_baseline("baseline-manual")  # 6
    s.mark_running(b.number)
    s.tell(b.number, "completed", cost=0.42)
    assert [t.status for t in s.trials()] == [
        "completed",
        "failed",
        "abandoned",
        "invalid",
        "interrupted",
        "completed",
    ]

    X_lf, Y_lf, X_hf, Y_hf = s.training_data()
    np.testing.assert_array_equal(X_lf, lf.theta)
    np.testing.assert_array_equal(Y_lf, lf.cost)
    trials = s.trials()
    np.testing.assert_array_equal(X_hf, np.array([trials[i].theta for i in (0, 1, 5)]))
    np.testing.assert_array_equal(Y_hf, [0.30, 0.8, 0.42])
    np.testing.assert_array_equal(X_hf[2], MANUAL_THETA)

    s.propose()  # the proposer is given exactly that
    np.testing.assert_array_equal(proposer.calls[-1]["Y_hf"], [0.30, 0.8, 0.42])
    np.testing.assert_array_equal(proposer.calls[-1]["X_hf"], X_hf)
    s.close()


def test_best_is_the_lowest_completed_cost_never_a_failed_or_invalid_one(session):
    assert session.best() is None
    drive(session, "completed", cost=0.30)
    drive(session, "failed", cost=0.05)
    drive(session, "invalid", cost=0.01)
    drive(session, "completed", cost=0.20)
    assert session.best().number == 4


def test_tell_rejects_wrong_calls(session):
    t = session.propose()
    with pytest.raises(SessionError, match="mark it running"):
        session.tell(t.number, "completed", cost=0.3)
    session.mark_running(t.number)
    with pytest.raises(SessionError, match="outcome must be"):
        session.tell(t.number, "interrupted")
    with pytest.raises(SessionError, match="needs its cost"):
        session.tell(t.number, "completed")
    with pytest.raises(SessionError, match="finite"):
        session.tell(t.number, "completed", cost=float("nan"))
    with pytest.raises(SessionError, match="weights"):  # J computed with other weights
        session.tell(
            t.number,
            "completed",
            cost=0.3,
            terms={"e_y_rms": 0.1, "e_psi_rms": 0.1, "ddelta_rms": 1.0},
        )
    with pytest.raises(SessionError, match="note"):
        session.tell(t.number, "abandoned")
    with pytest.raises(SessionError, match="JSON"):
        session.tell(t.number, "invalid", stats={"lost": float("nan")})
    assert session.trial(t.number).status == "running"  # none of that changed anything
    session.tell(
        t.number,
        "completed",
        cost=0.1 + 0.3 + 0.03,
        terms={"e_y_rms": 0.1, "e_psi_rms": 0.1, "ddelta_rms": 1.0},
    )
    with pytest.raises(SessionError, match="final"):
        session.tell(t.number, "failed")


def test_an_interrupted_lap_can_be_settled_later_from_its_log(session):
    t = session.propose()
    session.mark_running(t.number, "lap1.mcap")
    session.close()
    s = Session.open(session.path)
    assert s.trial(1).status == "interrupted"
    assert s.training_data()[3].size == 0
    s.tell(1, "completed", cost=0.27, note="re-scored from lap1.mcap")
    assert s.training_data()[3].tolist() == [0.27]
    s.close()


# ------------------------------------------------------------------ baselines and LF data


def test_baselines_default_theta_and_are_idempotent_while_pending(session):
    m = session.add_baseline("baseline-manual")
    assert m.theta == MANUAL_THETA and m.kind == "baseline-manual" and m.status == "pending"
    assert session.add_baseline("baseline-manual") == m
    with pytest.raises(SessionError, match="pending"):
        session.add_baseline("baseline-sim")
    session.mark_running(m.number)
    session.tell(m.number, "completed", cost=0.4)
    sim = session.add_baseline("baseline-sim")
    lf = make_lf()
    ok = np.flatnonzero(lf.completed)
    best = ok[np.argmin(lf.cost[ok])]
    np.testing.assert_allclose(sim.theta, lf.theta[best])
    with pytest.raises(SessionError, match="baseline kind"):
        session.add_baseline("proposal")


def test_theta_out_of_range_is_refused(session):
    session.add_baseline("baseline-manual")
    with pytest.raises(SessionError, match=r"\[0, 1\]"):
        session.add_baseline("baseline-sim", [0.1, 0.2, 0.3, 0.4, 0.5, 1.2])
    with pytest.raises(SessionError, match="6 entries"):
        SessionConfig(manual_theta=(0.5,) * 5)


def test_a_proposer_returning_theta_outside_the_box_records_nothing(tmp_path):
    bad = lambda *a, **k: SimpleNamespace(
        theta=np.full(6, 1.5),
        mean=0,
        std=0,
        acq_value=None,
        rho=None,
        kind="ar1",
        fit_seconds=0,
        acq_seconds=0,
    )
    with Session.create(tmp_path / "b.db", proposer=bad) as s:
        s.set_lf_data(make_lf())
        with pytest.raises(SessionError, match="proposer returned"):
            s.propose()
        assert s.trials() == []


def test_lf_data_is_set_once_and_stored_with_its_metadata(session):
    session.set_lf_data(make_lf())  # the same data again: no-op (a resumed demo may do that)
    with pytest.raises(SessionError, match="different LF"):
        session.set_lf_data(make_lf(seed=1))
    lf = session.lf_summary()
    assert lf["n"] == 12 and lf["n_failed"] == 1 and lf["scenario"] == "nominal" and lf["seed"] == 7
    assert lf["versions"] == {"botorch": "0.18.1"}
    points = session.lf_points()
    src = make_lf()
    assert [p["acquisition"] for p in points] == src.acquisition
    assert points[3]["terms"]["e_psi_rms"] == pytest.approx(src.terms["e_psi_rms"][3])
    assert points[-1]["completed"] is False


def test_lf_dataset_comes_back_as_it_was_given(session, tmp_path):
    src = make_lf()
    src.terms["e_y_rms"][2] = np.nan  # a term the simulator did not produce for a run
    back = session.lf_dataset()
    np.testing.assert_array_equal(back.theta, src.theta)
    np.testing.assert_array_equal(back.cost, src.cost)
    np.testing.assert_array_equal(back.completed, src.completed)
    assert back.acquisition == src.acquisition
    assert (back.scenario, back.seed, back.versions) == ("nominal", 7, {"botorch": "0.18.1"})
    assert set(back.terms) == set(src.terms)
    for name in src.terms:
        np.testing.assert_array_equal(back.terms[name], make_lf().terms[name])
    with Session.create(tmp_path / "nan.db") as other:  # NaN terms are stored as "not there"
        other.set_lf_data(src)
        np.testing.assert_array_equal(other.lf_dataset().terms["e_y_rms"], src.terms["e_y_rms"])


def test_lf_data_must_exist_and_fit_the_session(tmp_path, proposer):
    with Session.create(
        tmp_path / "n.db", SessionConfig(scenario="study1"), proposer=proposer
    ) as s:
        with pytest.raises(SessionError, match="no LF data"):
            s.propose()
        with pytest.raises(SessionError, match="scenario 'nominal'"):
            s.set_lf_data(make_lf())
        lf = make_lf()
        lf.scenario, lf.theta = "study1", lf.theta[:, :5]
        with pytest.raises(SessionError, match=r"\[n, 6\]"):
            s.set_lf_data(lf)
        lf = make_lf()
        lf.scenario, lf.weights = "study1", (1.0, 3.0, 0.1)
        with pytest.raises(SessionError, match="weights"):
            s.set_lf_data(lf)  # J would mean different things in the two fidelities
        assert s.lf_summary() is None


# ------------------------------------------------------------------ crash and resume

CHILD = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {tests!r})
    from test_session import make_lf, RecordingProposer
    from tuner.session import Session, SessionConfig
    s = Session.create({path!r}, SessionConfig(seed=5), proposer=RecordingProposer())
    s.set_lf_data(make_lf())
    t = s.propose()
    if {running!r}:
        s.mark_running(t.number, "lap.mcap")
    print(t.number, *t.theta, flush=True)
    time.sleep(60)
    """
)


def _run_and_kill(path: Path, running: bool) -> list[float]:
    code = CHILD.format(tests=str(ROOT / "tests"), path=str(path), running=running)
    child = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT
    )
    try:
        line = child.stdout.readline()
        assert line, "child process died before proposing"
        # while the child lives it owns the session: a second writer is refused
        with pytest.raises(SessionError, match="another process"):
            Session.open(path)
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
        child.stdout.close()
    return [float(x) for x in line.split()]


def test_resume_after_sigkill_returns_the_same_pending_proposal(tmp_path, proposer):
    path = tmp_path / "crash.db"
    number, *theta = _run_and_kill(path, running=False)
    with Session.open(path, proposer=proposer) as s:
        [t] = s.trials()
        assert (t.number, t.status, t.kind) == (number, "pending", "proposal")
        assert t.theta == pytest.approx(theta, abs=0)
        assert s.propose() == t
        assert proposer.calls == []  # nothing was re-fitted


def test_a_lap_running_when_the_process_was_killed_becomes_interrupted(tmp_path, proposer):
    path = tmp_path / "crash.db"
    _run_and_kill(path, running=True)
    with Session.open(path, readonly=True) as reader:  # a reader does not recover anything
        assert reader.trials()[0].status == "running"
    with Session.open(path, proposer=proposer) as s:
        [t] = s.trials()
        assert t.status == "interrupted" and t.log_path == "lap.mcap" and t.finished_at
        assert s.training_data()[2].shape == (0, 6)
        nxt = s.propose()  # nothing was learnt from the interrupted lap: its θ again
        assert nxt.number == 2 and nxt.seed == t.seed and nxt.theta == t.theta


# ------------------------------------------------------------------ the file


def test_file_is_wal_and_records_schema_version(session):
    conn = sqlite3.connect(session.path)
    try:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        meta = dict(conn.execute("SELECT key, value FROM meta").fetchall())
    finally:
        conn.close()
    assert meta["schema_version"] == str(store.SCHEMA_VERSION)
    assert SessionConfig.from_json(meta["config"]) == session.config


def test_config_round_trips_through_the_file(tmp_path):
    cfg = SessionConfig(
        scenario="test-vehicle",
        envelope={"normalised": {"lower": [0.1] * 6, "upper": [0.9] * 6}},
        weights=(1.0, 2.0, 0.05),
        failure_cost=1.5,
        model_kind="nargp",
        acquisition="ei",
        seed=3,
    )
    Session.create(tmp_path / "c.db", cfg).close()
    with Session.open(tmp_path / "c.db") as s:
        assert s.config == cfg


def test_create_refuses_to_overwrite(tmp_path):
    p = tmp_path / "x.db"
    p.write_text("precious")
    with pytest.raises(SessionError, match="already exists"):
        Session.create(p)
    assert p.read_text() == "precious"
    with pytest.raises(SessionError, match="does not exist"):
        Session.create(tmp_path / "nodir" / "x.db")


def test_open_errors_for_bad_files(tmp_path):
    with pytest.raises(SessionError, match="no such session file"):
        Session.open(tmp_path / "missing.db")
    text = tmp_path / "notes.txt"
    text.write_text("not a database at all, just some text that is long enough " * 20)
    with pytest.raises(SessionError, match="not a hil-tune session file"):
        Session.open(text, readonly=True)
    other = tmp_path / "other.db"
    sqlite3.connect(other).execute("CREATE TABLE t (x)").connection.close()
    with pytest.raises(SessionError, match="not a hil-tune session file"):
        Session.open(other)
    with pytest.raises(SessionError, match="is not a file"):
        Session.open(tmp_path)


def test_newer_schema_is_refused(tmp_path):
    p = tmp_path / "new.db"
    Session.create(p).close()
    conn = sqlite3.connect(p)
    newer = store.SCHEMA_VERSION + 1
    conn.execute("UPDATE meta SET value=? WHERE key='schema_version'", (str(newer),))
    conn.commit()
    conn.close()
    with pytest.raises(SessionError, match=f"schema version {newer}, newer"):
        Session.open(p)


def test_readonly_session_refuses_writes(session):
    with Session.open(session.path, readonly=True) as r:
        for call in (
            r.propose,
            lambda: r.add_baseline("baseline-manual"),
            lambda: r.tell(1, "failed"),
        ):
            with pytest.raises(SessionError, match="read-only"):
                call()


# ------------------------------------------------------------------ exports


def _filled(session: Session) -> None:
    drive(
        session,
        "completed",
        cost=0.3,
        terms={"e_y_rms": 0.15, "e_psi_rms": 0.04, "ddelta_rms": 1.0},
        lap_time=60.0,
        stats={"frames": 6000, "lost": 0},
    )
    drive(session, "failed", note='left track, "hard" at turn 2')
    drive(session, "abandoned", note="tyres, cold")
    session.propose()


def test_csv_export_round_trip(session, tmp_path):
    _filled(session)
    out = tmp_path / "trials.csv"
    session.export_csv(out)
    with out.open(newline="") as fh:
        reader = csv.DictReader(fh)
        assert reader.fieldnames == CSV_COLUMNS
        rows = list(reader)
    trials = session.trials()
    assert len(rows) == len(trials) == 4
    for row, t in zip(rows, trials):
        assert (
            int(row["number"]) == t.number and row["status"] == t.status and row["kind"] == t.kind
        )
        assert tuple(float(row[f"theta_{i + 1}"]) for i in range(6)) == t.theta  # exact repr
        assert (float(row["cost"]) if row["cost"] else None) == t.cost
        assert (float(row["model_cost"]) if row["model_cost"] else None) == t.model_cost
        assert (row["note"] or None) == t.note
        assert (json.loads(row["stats"]) if row["stats"] else None) == t.stats
    assert rows[1]["model_cost"] == "1.0" and rows[3]["status"] == "pending"


def test_json_export_round_trip(session, tmp_path):
    _filled(session)
    out = tmp_path / "s.json"
    session.export_json(out)
    doc = json.loads(out.read_text())
    assert doc["config"]["weights"] == [1.0, 3.0, 0.03]
    assert doc["config"]["manual_theta"] == list(MANUAL_THETA)
    assert len(doc["lf_points"]) == doc["lf"]["n"] == 12
    assert [t["status"] for t in doc["trials"]] == ["completed", "failed", "abandoned", "pending"]
    assert doc["trials"] == [t.to_dict() for t in session.trials()]
    assert doc["best"]["number"] == 1
    assert doc["status_counts"] == {"completed": 1, "failed": 1, "abandoned": 1, "pending": 1}


def test_export_to_an_unwritable_place_is_a_clear_error(session, tmp_path):
    with pytest.raises(SessionError, match="cannot write"):
        session.export_csv(tmp_path / "no" / "such" / "dir.csv")


# ------------------------------------------------------------------ import hygiene


def test_importing_the_session_engine_does_not_import_torch():
    out = subprocess.run(
        [sys.executable, "-c", "import sys, tuner.session; print('torch' in sys.modules)"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    assert out.stdout.strip() == "False"


# ------------------------------------------------------------------ with the real proposer


def _bowl(theta: np.ndarray, shift: float) -> np.ndarray:
    return 0.1 + np.sum((theta - 0.4 - shift) ** 2, axis=-1)


@pytest.mark.slow  # 3.5 s alone, ~8 s on a loaded machine (two real GP fits)
def test_end_to_end_with_the_default_proposer(tmp_path):
    """propose (LF only) → tell → propose (AR1 + LogEI) → tell → reopen → same pending trial."""
    import torch

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    theta = rng.random((20, 6))
    lf = LFDataset(theta, _bowl(theta, 0.0), np.ones(20, bool), scenario="nominal", seed=0)
    path = tmp_path / "real.db"
    with Session.create(path, SessionConfig(seed=11)) as s:
        s.set_lf_data(lf)
        first = s.propose()
        assert first.acq_value is None and first.rho is None and first.seed == 12
        assert first.fit_seconds > 0 and first.pred_std > 0
        s.mark_running(first.number)
        s.tell(first.number, "completed", cost=float(_bowl(np.array(first.theta), 0.05)))
        second = s.propose()
        assert second.number == 2 and second.status == "pending"
        assert second.acq_value is not None and second.rho is not None
        assert second.model_kind == "ar1"
        s.mark_running(second.number)
        s.tell(second.number, "failed")
        third = s.propose()
        assert all(0.0 <= v <= 1.0 for v in third.theta)
    with Session.open(path) as s:
        assert s.propose() == third
        assert s.training_data()[3].tolist() == [s.trial(1).cost, 1.0]


def test_failure_aware_request_carries_peaks_p_min_and_the_envelope_box(tmp_path, proposer):
    lf = make_lf()
    lf.terms["max_abs_e_y"] = np.linspace(0.3, 1.2, len(lf.cost))
    lf.terms["max_abs_e_y"][-1] = 3.05  # the failed run, stopped at the limit
    envelope = {"k_p": [0.1, 0.2], "t_d": [0.15, 0.25]}
    s = Session.create(tmp_path / "fa.db", SessionConfig(envelope=envelope, p_min=0.9),
                       proposer=proposer)
    s.set_lf_data(lf)
    drive(s, "completed", cost=0.2, max_abs_e_y=0.6)
    drive(s, "failed", max_abs_e_y=3.01)
    s.propose()
    call = proposer.calls[-1]
    np.testing.assert_allclose(call["G_lf"][:-1], np.log(lf.terms["max_abs_e_y"][:-1] / 3.0))
    assert call["G_lf"][-1] == pytest.approx(np.log(FAILED_USAGE))
    np.testing.assert_allclose(call["G_hf"], [np.log(0.6 / 3.0), np.log(FAILED_USAGE)])
    assert call["p_min"] == 0.9
    from dbc.theta import THETA_TABLE, to_normalised
    lo, hi = call["bounds"]
    phys_lo = [t.low for t in THETA_TABLE]
    phys_hi = [t.high for t in THETA_TABLE]
    phys_lo[0], phys_hi[0], phys_lo[4], phys_hi[4] = 0.1, 0.2, 0.15, 0.25
    np.testing.assert_allclose(lo, to_normalised(np.array(phys_lo)))
    np.testing.assert_allclose(hi, to_normalised(np.array(phys_hi)))
    assert s.trial(1).max_abs_e_y == pytest.approx(0.6)
    s.close()


def test_failure_aware_targets_use_the_peak_heading_where_it_is_known(tmp_path, proposer):
    """The usage is the share of the nearer limit, |e_y| / 3 m or |e_ψ| / 0.12 rad; LF points and
    trials without a peak |e_ψ| keep the |e_y| share."""
    lf = make_lf()
    n = len(lf.cost)
    lf.terms["max_abs_e_y"] = np.full(n, 0.3)
    lf.terms["max_abs_e_psi"] = np.full(n, 0.06)  # half the heading limit: nearer than 0.3 m
    lf.terms["max_abs_e_psi"][0] = np.nan  # not known for this run
    s = Session.create(tmp_path / "psi.db", SessionConfig(), proposer=proposer)
    s.set_lf_data(lf)
    drive(s, "completed", cost=0.2, max_abs_e_y=0.3, max_abs_e_psi=0.09)
    drive(s, "completed", cost=0.25, max_abs_e_y=0.6)  # told without its peak |e_ψ|
    drive(s, "failed", max_abs_e_y=0.4, max_abs_e_psi=0.125)  # failed on the heading limit
    with pytest.raises(SessionError, match="negative"):
        drive(s, "completed", cost=0.2, max_abs_e_y=0.3, max_abs_e_psi=-0.1)
    s.tell(4, "abandoned", note="told a negative peak")
    s.propose()
    call = proposer.calls[-1]
    np.testing.assert_allclose(call["G_lf"][:-1], np.log([0.1] + [0.5] * (n - 2)))
    assert call["G_lf"][-1] == pytest.approx(np.log(FAILED_USAGE))
    np.testing.assert_allclose(call["G_hf"], np.log([0.75, 0.2, FAILED_USAGE]))
    assert [s.trial(i).max_abs_e_psi for i in (1, 2, 3)] == [0.09, None, 0.125]
    s.close()
    with Session.open(tmp_path / "psi.db", readonly=True) as r:
        assert r.trial(3).max_abs_e_psi == 0.125 and r.trial(3).to_dict()["max_abs_e_psi"] == 0.125
        np.testing.assert_allclose(r.feasibility_data()[1], np.log([0.75, 0.2, FAILED_USAGE]))


def test_a_schema_2_file_is_upgraded_and_its_old_trials_keep_the_e_y_share(tmp_path, proposer):
    """A file of the release before the peak |e_ψ| was kept: reading works, a writable open adds
    the column; its trials have no peak |e_ψ| and count with their |e_y| share, new ones with
    both."""
    p = tmp_path / "v2.db"
    with Session.create(p, proposer=proposer) as s:
        s.set_lf_data(make_lf())
        drive(s, "completed", cost=0.2, max_abs_e_y=0.6)
    conn = sqlite3.connect(p)
    conn.execute("ALTER TABLE trials DROP COLUMN max_abs_e_psi")
    conn.execute("UPDATE meta SET value='2' WHERE key='schema_version'")
    conn.commit()
    conn.close()
    with Session.open(p, readonly=True) as r:
        assert r.trial(1).max_abs_e_psi is None and r.trial(1).max_abs_e_y == pytest.approx(0.6)
    with Session.open(p, proposer=proposer) as s:
        assert s.trial(1).max_abs_e_psi is None
        drive(s, "completed", cost=0.2, max_abs_e_y=0.3, max_abs_e_psi=0.09)
        assert s.trial(2).max_abs_e_psi == pytest.approx(0.09)
        np.testing.assert_allclose(s.feasibility_data()[1], np.log([0.2, 0.75]))
    conn = sqlite3.connect(p)
    assert conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0] == \
        str(store.SCHEMA_VERSION) == "3"
    conn.close()


def test_fixed_failure_handling_asks_the_paper_proposal(tmp_path, proposer):
    s = Session.create(tmp_path / "fx.db", SessionConfig(failure_handling="fixed"),
                       proposer=proposer)
    s.set_lf_data(make_lf())
    s.propose()
    assert "G_lf" not in proposer.calls[-1] and "bounds" not in proposer.calls[-1]
    s.close()
    with pytest.raises(SessionError, match="failure handling"):
        SessionConfig(failure_handling="clip")
    with pytest.raises(SessionError, match="p_min"):
        SessionConfig(p_min=1.5)


def test_a_schema_1_file_is_upgraded_and_its_config_reads_as_fixed(tmp_path, proposer):
    """A file of the previous release: no peak or P(complete) columns, no failure handling in
    its config. Reading works; a writable open adds the columns and keeps its mode."""
    p = tmp_path / "v1.db"
    Session.create(p, proposer=proposer).close()
    conn = sqlite3.connect(p)
    cfg = json.loads(conn.execute("SELECT value FROM meta WHERE key='config'").fetchone()[0])
    del cfg["failure_handling"], cfg["p_min"]
    conn.execute("UPDATE meta SET value=? WHERE key='config'", (json.dumps(cfg),))
    conn.execute("ALTER TABLE trials DROP COLUMN max_abs_e_y")
    conn.execute("ALTER TABLE trials DROP COLUMN p_complete")
    conn.execute("ALTER TABLE trials DROP COLUMN max_abs_e_psi")
    conn.execute("UPDATE meta SET value='1' WHERE key='schema_version'")
    conn.commit()
    conn.close()
    with Session.open(p, readonly=True) as r:
        assert r.config.failure_handling == "fixed"
    with Session.open(p, proposer=proposer) as s:
        s.set_lf_data(make_lf())
        drive(s, "completed", cost=0.2, max_abs_e_y=0.5)
        assert s.trial(1).max_abs_e_y == pytest.approx(0.5)
    conn = sqlite3.connect(p)
    assert conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0] == \
        str(store.SCHEMA_VERSION)
    conn.close()
