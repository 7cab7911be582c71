"""The demo's session on many seeds, each lap simulated in-process instead of driven over CAN.

Issue 12 judges the demo by three goals: a proposal better than both baselines by the 3rd, at
most 2 failed laps of 15, and a best J within 5 % of the test vehicle's J*. The demo itself
(:mod:`hil_bridge.demo`) drives every lap over the virtual bus at 10× real time, 3–10 min a seed,
so the goals were seen on 10 seeds at most. Everything that decides them is the session's — its
stage-1 data, the two baselines, :meth:`tuner.session.Session.propose` and what
:meth:`~tuner.session.Session.tell` records — and the bus only carries θ and telemetry. Here the
same session (a real SQLite file, the demo's configuration) gets each lap from the simulated
ECU's plant on its day (``simulate_scenario(θ, "test-vehicle", days=1)``): about a minute a seed.
One θ runs on ``SingleLap``, the stepping the ECU uses; the bridge's J, from telemetry at the
DBC's signal resolution, differs by about 1e-6.

Also reported: how the model's prediction at each completed proposal compares with the lap
(z = (J − mean) / std), the measure behind the optimism noted in the README.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hil_bridge.demo import DemoSettings, open_session, outcome_summary
from hil_bridge.simulated_car import DEFAULT_SCENARIO as CAR_SCENARIO
from tuner.objective import weighted_cost

#: The issue's demo goals.
BY_PROPOSAL, MAX_FAILED, BEST_OVER_J_STAR = 3, 2, 1.05
BASELINES = ("baseline-manual", "baseline-sim")


def drive_lap(session, trial_no: int, theta) -> Any:
    """One lap of θ on the simulated car's plant on the ECU's day, told to ``session``."""
    from sim_ecu.lap import simulate_scenario

    c = session.config
    r = simulate_scenario(np.atleast_2d(theta), CAR_SCENARIO, days=1,
                          failure_cost=c.failure_cost, weights=c.weights)
    session.mark_running(trial_no)
    peaks = {"max_abs_e_y": float(r.max_abs_e_y[0]), "max_abs_e_psi": float(r.max_abs_e_psi[0])}
    if not bool(r.completed[0]):
        return session.tell(trial_no, "failed", **peaks)
    terms = {k: float(getattr(r, k)[0]) for k in ("e_y_rms", "e_psi_rms", "ddelta_rms")}
    return session.tell(trial_no, "completed", cost=weighted_cost(**terms, weights=c.weights),
                        terms=terms, lap_time=float(r.lap_time[0]), **peaks)


def run_session(session, laps: int) -> None:
    """The demo's order: each baseline once, then ``laps`` proposals."""
    for kind in BASELINES:
        t = session.add_baseline(kind)
        drive_lap(session, t.number, t.theta)
    for _ in range(laps):
        t = session.propose()
        drive_lap(session, t.number, t.theta)


def seed_row(session, j_star: float) -> dict[str, Any]:
    """One seed's goals and calibration, from its finished session."""
    out = outcome_summary(session)
    props = [t for t in session.trials() if t.kind == "proposal"]
    z = [(t.cost - t.pred_mean) / t.pred_std for t in props
         if t.status == "completed" and t.pred_mean is not None and t.pred_std]
    best = out["best"]["cost"] if out["best"] else None
    return {
        "failures": out["failures"],
        "first_lap_better_than_both": out.get("first_lap_better_than_both"),
        "baseline_costs": {k: out[k]["cost"] if out[k] else None
                           for k in ("baseline_manual", "baseline_sim")},
        "best_cost": best,
        "best_over_j_star": None if best is None else best / j_star,
        "costs": [t.model_cost for t in props],
        "z_mean": float(np.mean(z)) if z else None,
        "z_above_share": float(np.mean(np.array(z) > 0)) if z else None,
    }


def goals(rows: list[dict[str, Any]]) -> dict[str, int]:
    """How many seeds meet each demo goal."""
    return {
        "better_than_both_by_3rd": sum(
            r["first_lap_better_than_both"] is not None
            and r["first_lap_better_than_both"] <= BY_PROPOSAL for r in rows),
        "at_most_2_failed": sum(r["failures"] <= MAX_FAILED for r in rows),
        "best_within_5pct_of_j_star": sum(
            r["best_over_j_star"] is not None and r["best_over_j_star"] <= BEST_OVER_J_STAR
            for r in rows),
    }


def run_demo_goals(seeds: list[int], laps: int, j_star: float, lf_dataset: Callable[[int], Any],
                   progress: Callable[[str], None] = lambda msg: None) -> dict[str, Any]:
    """The demo's session on each seed (stage-1 data from ``lf_dataset(seed)``); per-seed rows,
    the goal counts and the median z."""
    from tuner.bench import single_threaded

    rows = []
    with single_threaded(), tempfile.TemporaryDirectory(prefix="demo-goals-") as tmp:
        for seed in seeds:
            path = Path(tmp) / f"seed{seed}.db"
            session = open_session(DemoSettings(out=Path(tmp), session=path, seed=seed))
            try:
                session.set_lf_data(lf_dataset(seed))
                run_session(session, laps)
                row = {"seed": seed, **seed_row(session, j_star)}
            finally:
                session.close()
            rows.append(row)
            first = row["first_lap_better_than_both"]
            progress(f"seed {seed}: first better than both {first or '—'}, "
                     f"failed {row['failures']}, best {row['best_over_j_star'] or float('nan'):.2f} J*")
    z = [r["z_mean"] for r in rows if r["z_mean"] is not None]
    return {"seeds": seeds, "laps": laps, "car": CAR_SCENARIO, "test_vehicle_j_star": j_star,
            "goals": goals(rows), "of": len(rows),
            "z_mean_median": float(np.median(z)) if z else None, "runs": rows}
