"""`hil-tune bench demo-goals`: the demo's session with laps simulated in-process must be the
demo's session (its baselines' and first proposal's J, to the bus's resolution), and count the
issue's goals right."""

import json

import pytest

from hil_bridge.bench_demo_goals import goals, run_demo_goals
from hil_bridge.cli import main
from tuner.session import Session


@pytest.mark.slow
def test_the_session_without_the_bus_is_the_demos_session(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--ipv", "2", "--ei", "2", "--time-scale", "20",
                 "--laps", "1", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    with Session.open(out / "session.db", readonly=True) as s:
        lf = s.lf_dataset()
        # a lap lost on the bus (a stall of the shared host) is driven again on the same θ: the
        # session seeds proposals by their data, so the laps with outcomes are the comparison
        demo = [t for t in s.trials() if t.status in ("completed", "failed")]
    res = run_demo_goals([0], 1, 0.2, lambda seed: lf)
    row = res["runs"][0]
    assert [t.kind for t in demo] == ["baseline-manual", "baseline-sim", "proposal"]
    # J as the bridge computes it from the ECU's telemetry, to its signal resolution; the later
    # proposals inherit that 1e-6 through the fit and drift apart (2e-3 in J by the 3rd), so
    # the first proposal is the one that must be the demo's
    assert list(row["baseline_costs"].values()) == pytest.approx(
        [t.model_cost for t in demo[:2]], abs=1e-5)
    assert row["costs"] == pytest.approx([demo[2].model_cost], abs=1e-4)
    assert row["failures"] == summary["failures"]
    assert row["first_lap_better_than_both"] == summary.get("first_lap_better_than_both")


def _row(first, failures, best_over):
    return {"first_lap_better_than_both": first, "failures": failures,
            "best_over_j_star": best_over}


def test_the_goals_count_each_seed_at_their_bounds():
    rows = [_row(3, 2, 1.05), _row(4, 3, 1.0501), _row(None, 0, None), _row(1, 0, 1.2)]
    assert goals(rows) == {"better_than_both_by_3rd": 2, "at_most_2_failed": 3,
                           "best_within_5pct_of_j_star": 1}


@pytest.mark.parametrize("seeds, msg", [("3-1", "runs upwards"), ("a", "numbers or ranges"),
                                        ("-2", "numbers or ranges")])
def test_bad_seeds_are_refused_with_a_message(seeds, msg, capsys):
    assert main(["bench", "demo-goals", "--seeds", seeds]) == 2
    assert msg in capsys.readouterr().err
