"""The durability benchmark reads a kill's phase from the session file alone (no hook in the
product): each phase of a lap as a real session file shows it to another process."""

from __future__ import annotations

import random
import time

from hil_bridge.bench_durability import AIMED, PHASES, _aim, _read, classify
from tests.test_session import RecordingProposer, make_lf
from tuner.session import Session, SessionConfig


def test_each_phase_of_a_lap_is_read_from_the_session_file(tmp_path):
    path = tmp_path / "s.db"
    assert classify(_read(path)) == "stage1"  # no file yet
    with Session.create(path, SessionConfig(scenario="nominal", seed=3),
                        proposer=RecordingProposer()) as s:
        assert classify(_read(path)) == "stage1"  # no LF set stored
        s.set_lf_data(make_lf())
        assert classify(_read(path)) == "model_fit"
        t = s.propose()
        assert classify(_read(path)) == "write"  # committed, θ not yet on the car
        s.mark_running(t.number, log_path=str(tmp_path / "lap.mcap"))
        assert classify(_read(path)) == "arm"
        time.sleep(0.35)
        assert classify(_read(path)) == "mid_lap"
        s.tell(t.number, "completed", cost=0.25)
        assert classify(_read(path)) == "model_fit"


def test_aimed_kills_go_to_the_least_hit_short_phase():
    rng = random.Random(0)
    counts = dict.fromkeys(PHASES, 0) | {"write": 2, "arm": 0, "commit": 1}
    aims = [_aim(counts, rng) for _ in range(400)]
    assert set(aims) == {None, "arm"}  # arm is the one never hit
    assert 0.2 < aims.count("arm") / len(aims) < 0.4  # AIM_SHARE of the rounds
    assert all(p in PHASES for p in AIMED)
