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

from hil_bridge.errors import UserError
from hil_bridge.objectives import LF_SCENARIO
from hil_bridge.workflow import drive_trial, write_trial

CAR_SCENARIO = "test-vehicle"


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


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _stage1(s: DemoSettings):
    from hil_bridge.objectives import sim_objective
    from hil_bridge.progress import ProgressLine
    from tuner.stage1 import run_stage1

    total = 8 + s.n_ipv + s.n_ei
    bar = ProgressLine(total, "stage 1 (simulation)")
    return run_stage1(sim_objective(LF_SCENARIO), n_ipv=s.n_ipv, n_ei=s.n_ei, seed=s.seed,
                      scenario=LF_SCENARIO, progress=lambda i, n, rec: bar.update(i))


def open_session(s: DemoSettings):
    from tuner.session import Session, SessionConfig

    if s.session.exists():
        session = Session.open(s.session)
        say(f"resuming session {s.session}: {len(session.trials())} trials so far")
    else:
        session = Session.create(s.session, SessionConfig(scenario=LF_SCENARIO, seed=s.seed))
    if session.lf_dataset() is None:
        t0 = time.perf_counter()
        lf = _stage1(s)
        session.set_lf_data(lf)
        say(f"stage 1: {len(lf)} simulated laps in {time.perf_counter() - t0:.0f} s, "
            f"best simulated J = {lf.best()[1]:.4f}")
    return session


async def _drive(session, client, trial, s: DemoSettings, label: str):
    await write_trial(client, trial, log_dir=s.out / "logs", log_format=s.log_format)
    t, _ = await drive_trial(session, client, trial, log_dir=s.out / "logs",
                             log_format=s.log_format)
    j = f"{t.cost:.4f}" if t.cost is not None else "—"
    say(f"  lap {t.number:2d} {label:22s} {t.status:10s} J = {j}")
    return t


async def run_stage2(session, s: DemoSettings) -> None:
    from hil_bridge.client import EcuClient
    from hil_bridge.embedded import open_embedded_bus

    (s.out / "logs").mkdir(parents=True, exist_ok=True)
    with open_embedded_bus(scenario=CAR_SCENARIO, time_scale=s.time_scale) as bus:
        client = EcuClient(bus)
        await client.start()
        try:
            for t in session.trials():  # a lap interrupted by a crash is driven again
                if t.status in ("pending",):
                    await _drive(session, client, t, s, "(resumed)")
            kinds = {t.kind for t in session.trials()}
            if "baseline-manual" not in kinds:
                await _drive(session, client, session.add_baseline("baseline-manual"), s, "manual θ")
            if "baseline-sim" not in kinds:
                await _drive(session, client, session.add_baseline("baseline-sim"), s, "best θ from sim")
            while sum(t.kind == "proposal" and t.status not in ("pending",) for t in session.trials()) < s.laps:
                trial = session.propose()
                await _drive(session, client, trial, s, "AR1GP-BO proposal")
        finally:
            await client.close()


def report(session, s: DemoSettings, wall: float) -> dict[str, Any]:
    from hil_bridge.objectives import sim_cost
    from hil_bridge.plots import plot_cost_per_query, plot_sim_vs_true

    trials = session.trials()
    props = [t for t in trials if t.kind == "proposal"]
    base = {t.kind: t for t in trials if t.kind.startswith("baseline")}
    done = [t for t in props if t.status in ("completed", "failed")]
    sim = sim_cost(LF_SCENARIO)
    sim_costs = sim(np.array([t.theta for t in trials]))
    best = min((t for t in props if t.status == "completed"), key=lambda t: t.cost, default=None)

    def row(t):
        return None if t is None else {"trial": t.number, "status": t.status, "cost": t.cost,
                                       "theta": list(t.theta)}

    summary = {
        "best": None if best is None else {**row(best), "lap": props.index(best) + 1},
        "baseline_manual": row(base.get("baseline-manual")),
        "baseline_sim": row(base.get("baseline-sim")),
        "laps": len(done),
        "failures": sum(t.status == "failed" for t in props),
        "invalid_or_abandoned": sum(t.status in ("invalid", "abandoned", "interrupted") for t in props),
        "wall_time_s": round(wall, 1),
        "car": CAR_SCENARIO,
        "lf_scenario": LF_SCENARIO,
        "session": str(s.session),
    }
    refs = {k: v["cost"] for k, v in (("manual", summary["baseline_manual"]),
                                      ("best from sim", summary["baseline_sim"])) if v}
    if best is not None and refs:
        summary["best_beats_both_baselines"] = all(best.cost < c for c in refs.values() if c is not None)
        first = next((i + 1 for i, t in enumerate(props)
                      if t.status == "completed" and all(t.cost < c for c in refs.values() if c)), None)
        summary["first_lap_better_than_both"] = first
    plot_sim_vs_true(trials, sim_costs, s.out / "fig8_sim_vs_true.png")
    plot_cost_per_query(props, refs, s.out / "fig9_cost_per_query.png")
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
    if not s.out.parent.exists():
        raise UserError(f"--out: {str(s.out.parent)!r} does not exist")
    s.out.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    session = open_session(s)
    try:
        asyncio.run(run_stage2(session, s))
        return report(session, s, time.perf_counter() - t0)
    finally:
        session.close()
