"""The headless demo: the paper's whole two-stage workflow against the simulated car over CAN.

Stage 1 on the nominal simulation → a session with that LF data → the two baselines (the
manually tuned θ and the best θ from simulation) → ``laps`` AR1GP-BO proposals, each written to
the simulated ``test-vehicle`` ECU over the in-process virtual bus and driven as a lap (time
accelerated) → a report: ``summary.json``, Fig. 8 (simulated vs. true cost of every lap),
Fig. 9 (cost per query with the baseline lines) and Tab. 3 (manual / best from simulation / best
from experiment). An existing session resumes where it stopped.
"""

from __future__ import annotations

import asyncio
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil_bridge.proposer_process import PrecomputedProposer, propose_off_loop
from hil_bridge.sim_objective import LF_SCENARIO
from hil_bridge.simulated_car import DEFAULT_SCENARIO as CAR_SCENARIO
from hil_bridge.stage2 import drive_trial, write_trial
from tuner.feasibility import DEFAULT_P_MIN


@dataclass
class DemoSettings:
    out: Path
    session: Path
    laps: int = 15
    time_scale: float = 0.0  # 0: as fast as the bus allows
    seed: int = 0
    n_ipv: int = 40
    n_ei: int = 40
    log_format: str = "mcap"  # per-lap logs: "mcap" or "mf4" (ASAM MDF 4)
    failure_handling: str = "aware"  # failure-aware proposals, or "fixed" (the paper's)
    p_min: float = DEFAULT_P_MIN  # least P(complete) of a failure-aware proposal


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _stage1(s: DemoSettings):
    from hil_bridge.progress import ProgressLine
    from hil_bridge.sim_objective import sim_objective
    from tuner.stage1 import run_stage1

    total = 8 + s.n_ipv + s.n_ei
    bar = ProgressLine(total, "stage 1 (simulation)")
    return run_stage1(sim_objective(LF_SCENARIO), n_ipv=s.n_ipv, n_ei=s.n_ei, seed=s.seed,
                      scenario=LF_SCENARIO, progress=lambda i, n, rec: bar.update(i))


def open_session(s: DemoSettings, proposer=None):
    from tuner.session import Session, SessionConfig

    if s.session.exists():
        session = Session.open(s.session, proposer=proposer)
        say(f"resuming session {s.session}: {len(session.trials())} trials so far")
    else:
        config = SessionConfig(scenario=LF_SCENARIO, seed=s.seed,
                               failure_handling=s.failure_handling, p_min=s.p_min)
        session = Session.create(s.session, config, proposer=proposer)
    return session


def ensure_lf_data(session, s: DemoSettings) -> None:
    """Run stage 1 and store its LF set, unless the session has one already (a resume)."""
    if session.lf_dataset() is None:
        t0 = time.perf_counter()
        lf = _stage1(s)
        session.set_lf_data(lf)
        say(f"stage 1: {len(lf)} simulated laps in {time.perf_counter() - t0:.0f} s, "
            f"best simulated J = {lf.best()[1]:.4f}")


async def _drive(session, client, trial, s: DemoSettings, label: str):
    await write_trial(client, trial, log_dir=s.out / "logs", log_format=s.log_format)
    t, _ = await drive_trial(session, client, trial, log_dir=s.out / "logs",
                             log_format=s.log_format)
    j = f"{t.cost:.4f}" if t.cost is not None else "—"
    say(f"  lap {t.number:2d} {label:22s} {t.status:10s} J = {j}")
    return t


#: Longest wait for the model worker's start (imports torch: over 20 s on a loaded host).
WORKER_START_TIMEOUT_S = 120.0
#: Statuses that are an outcome of the controller on the car (the model learns from them).
OUTCOMES = ("completed", "failed")
#: Laps lost (invalid, abandoned, interrupted) a run may spend beyond its N laps before it gives up
#: and reports: enough for a loaded host, not an endless loop when the car cannot be reached.
MAX_LOST_LAPS = 10


def _has_outcome(session, kind: str) -> bool:
    return any(t.kind == kind and t.status in OUTCOMES for t in session.trials())


def _outcomes(session, kind: str) -> int:
    return sum(t.kind == kind and t.status in OUTCOMES for t in session.trials())


def _lost(session) -> int:
    return sum(t.status in ("invalid", "abandoned", "interrupted") for t in session.trials())


async def run_stage2(session, s: DemoSettings, proposer) -> None:
    """Drive the baselines and proposals until each baseline has an outcome and ``s.laps``
    proposals have one (completed or failed). A lap lost to anything but the controller
    (invalid telemetry, an abort for an external reason, a crash) is driven again: a pending
    trial as it is, an interrupted baseline as a new baseline trial, a lost proposal by the next
    proposal (the model did not learn from it and the session seeds it by its data, so it is
    that θ again)."""
    from hil_bridge.background_client import BackgroundClient
    from hil_bridge.simulated_car import open_embedded_bus

    (s.out / "logs").mkdir(parents=True, exist_ok=True)
    await proposer.ready(WORKER_START_TIMEOUT_S)  # before the bus: the worker's start-up is heavy
    with open_embedded_bus(scenario=CAR_SCENARIO, time_scale=s.time_scale) as bus:
        client = BackgroundClient(bus)  # its loop never waits for the session's disk writes
        await client.start()
        try:
            for t in session.trials():  # written but never driven before the crash
                if t.status == "pending":
                    await _drive(session, client, t, s, "(resumed)")
            lost_at_start = _lost(session)

            def may_go_on() -> bool:
                if _lost(session) - lost_at_start < MAX_LOST_LAPS:
                    return True
                say(f"stopping: {MAX_LOST_LAPS} laps lost in this run (see the report)")
                return False

            for kind, label in (("baseline-manual", "manual θ"), ("baseline-sim", "best θ from sim")):
                while not _has_outcome(session, kind) and may_go_on():
                    await _drive(session, client, session.add_baseline(kind), s, label)
            while _outcomes(session, "proposal") < s.laps and may_go_on():
                trial = await propose_off_loop(session, proposer)
                await _drive(session, client, trial, s, "AR1GP-BO proposal")
        finally:
            await client.close()


def outcome_summary(session) -> dict[str, Any]:
    """What a demo session achieved: best proposal, the baselines, failures, lost laps, and the
    first proposal better than both baselines (issue 12's demo goals). Shared by the report and
    ``hil-tune bench demo-goals``."""
    trials = session.trials()
    props = [t for t in trials if t.kind == "proposal"]
    base = {t.kind: t for t in trials if t.kind.startswith("baseline") and t.status in OUTCOMES}
    done = [t for t in props if t.status in OUTCOMES]  # the laps driven to an outcome
    lost = [t for t in trials if t.status in ("invalid", "abandoned", "interrupted")]
    best = min((t for t in props if t.status == "completed"), key=lambda t: t.cost, default=None)

    def row(t):
        return None if t is None else {"trial": t.number, "status": t.status, "cost": t.cost,
                                       "theta": list(t.theta)}

    summary = {
        "best": None if best is None else {**row(best), "lap": done.index(best) + 1},
        "baseline_manual": row(base.get("baseline-manual")),
        "baseline_sim": row(base.get("baseline-sim")),
        "laps": len(done),
        "failures": sum(t.status == "failed" for t in props),
        "invalid_or_abandoned": len(lost),
        "lost_laps": [{"trial": t.number, "kind": t.kind, "status": t.status,
                       "why": t.note or t.status} for t in lost],
    }
    refs = baseline_costs(summary)
    if best is not None and refs:
        costs = [c for c in refs.values() if c is not None]  # a failed baseline is beaten by any lap
        summary["best_beats_both_baselines"] = all(best.cost < c for c in costs)
        summary["first_lap_better_than_both"] = next(
            (i + 1 for i, t in enumerate(done)
             if t.status == "completed" and all(t.cost < c for c in costs)), None)
    return summary


def baseline_costs(summary: dict[str, Any]) -> dict[str, float | None]:
    """The baselines' J by label (those driven), from :func:`outcome_summary`."""
    return {k: v["cost"] for k, v in (("manual", summary["baseline_manual"]),
                                      ("best from sim", summary["baseline_sim"])) if v}


def report(session, s: DemoSettings, wall: float) -> dict[str, Any]:
    from hil_bridge.plots import plot_cost_per_query, plot_sim_vs_true
    from hil_bridge.sim_objective import sim_cost

    trials = session.trials()
    props = [t for t in trials if t.kind == "proposal"]
    done = [t for t in props if t.status in OUTCOMES]
    sim_costs = sim_cost(LF_SCENARIO)(np.array([t.theta for t in trials]))
    summary = {
        **outcome_summary(session),
        "failure_handling": session.config.failure_handling,
        "p_min": session.config.p_min if session.config.failure_handling == "aware" else None,
        # what the feasibility model predicted for each lap, against what the lap did
        "p_complete_vs_outcome": [{"lap": i + 1, "p_complete": t.p_complete,
                                   "completed": t.status == "completed"}
                                  for i, t in enumerate(done) if t.p_complete is not None],
        "wall_time_s": round(wall, 1),
        "car": CAR_SCENARIO,
        "lf_scenario": LF_SCENARIO,
        "session": str(s.session),
    }
    plot_sim_vs_true(trials, sim_costs, s.out / "fig8_sim_vs_true.png")
    plot_cost_per_query(props, baseline_costs(summary), s.out / "fig9_cost_per_query.png")
    table = tab3(summary)
    (s.out / "tab3.md").write_text(table + "\n")
    (s.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def tab3(summary: dict[str, Any]) -> str:
    """Tab. 3 of the paper: manual, best from simulation, best from experiment, with θ and J."""
    head = "| | " + " | ".join(f"θ{i + 1}" for i in range(6)) + " | J |"
    lines = [head, "|---" * 8 + "|"]
    for label, key in (("Manual", "baseline_manual"), ("Best from simulation", "baseline_sim"),
                       ("Best from experiment", "best")):
        r = summary.get(key)
        if r is None:
            continue
        j = "—" if r["cost"] is None else f"{r['cost']:.4f}"
        lines.append(f"| {label} | " + " | ".join(f"{v:.2f}" for v in r["theta"]) + f" | {j} |")
    return "\n".join(lines)


def run_demo(s: DemoSettings) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)
    s.out.mkdir(exist_ok=True)  # the command line checked it (cliargs.output_dir)
    t0 = time.perf_counter()
    proposer = PrecomputedProposer()
    try:
        # the session first: a file that is not one is refused at once, not after the worker's
        # start-up (20 s on a loaded machine)
        session = open_session(s, proposer)
        try:
            proposer.warm_up()  # starts the worker now; stage 1 runs meanwhile
            ensure_lf_data(session, s)
            asyncio.run(run_stage2(session, s, proposer))
            return report(session, s, time.perf_counter() - t0)
        finally:
            session.close()
    finally:
        proposer.close()
