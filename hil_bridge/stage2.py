"""The stage-2 steps on the car — ONE implementation for the console and the headless demo.

A trial goes: proposed (``pending``, committed by the session) → θ written to the ECU and
acknowledged → ``running`` (committed before the lap starts) → the lap over CAN → its outcome
told to the session. Lap statuses map to session outcomes:

============  =============================================================
lap status    session outcome
============  =============================================================
completed     ``completed`` with J re-scored with the *session's* weights
failed        ``failed`` (the session feeds its failure cost to the model)
invalid       ``invalid`` (telemetry lost frames: reported, never modelled)
timeout/error ``invalid`` with the reason as note (the lap's J is unknown)
aborted       by the operator: left ``running`` for the operator to judge — :func:`resolve_abort`
              marks it a controller failure or abandons it for an external reason (a note);
              by anything else (ECU heartbeat watchdog, tool safety, shutdown): ``abandoned``
              with the reason — an external cause, not the controller's doing
============  =============================================================
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dbc.lap_contract import DT
from hil_bridge.heap_freeze import freeze_heap
from tuner.objective import cost_terms

LAP_TO_OUTCOME = {"completed": "completed", "failed": "failed", "invalid": "invalid",
                  "timeout": "invalid", "error": "invalid"}


def lap_log_path(log_dir: str | Path | None, trial_no: int,
                 log_format: str = "mcap") -> Path | None:
    """Where trial n's log goes (one file per lap; ``log_format`` "mcap" or "mf4")."""
    if log_dir is None:
        return None
    return Path(log_dir) / f"lap_{trial_no:03d}.{log_format}"


async def attach_lap_log(client, log_dir: str | Path | None, trial_no: int,
                         log_format: str = "mcap") -> Path | None:
    """Log everything on the bus from now on to trial n's log file (closing a previous one), so
    the file holds the θ write as well as the lap and replays on its own."""
    from hil_bridge.mdf_log import open_log

    await close_lap_log(client)
    path = lap_log_path(log_dir, trial_no, log_format)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        options = {"metadata": {"trial": str(trial_no)}} if log_format == "mcap" else {}
        client.log = open_log(path, log_format, **options)
    return path


async def close_lap_log(client) -> None:
    """Stop logging to the lap's file and close it, on a worker thread: a close writes the
    summary and syncs the file (an MF4 file is written whole), and the loop that drives the
    car must run on meanwhile (on a slow disk it would withhold the heartbeat)."""
    log, client.log = client.log, None
    if log is not None:
        await asyncio.to_thread(log.close)


async def write_trial(client, trial, *, log_dir: str | Path | None = None,
                      log_format: str = "mcap") -> Any:
    """Write the trial's θ to the ECU (logging from here on) and wait for the matching ack."""
    await attach_lap_log(client, log_dir, trial.number, log_format)
    return await client.write_params(np.asarray(trial.theta, dtype=float))


def rescore(result, weights) -> tuple[float, Any] | None:
    """J and its terms of a completed lap with the given weights (the bridge scored with defaults)."""
    if result.status != "completed" or len(result.e_y) < 3:
        return None
    t = cost_terms(result.e_y, result.e_psi, result.delta, DT, weights)
    return t.cost, t


async def drive_trial(session, client, trial, *, log_dir: str | Path | None = None,
                      on_sample: Callable | None = None, log_format: str = "mcap"):
    """mark running → drive the lap → tell the outcome. Returns ``(trial, lap_result)``.

    If driving raises (a CAN error at ARM, a closed client), the trial is told ``invalid`` with
    the error before it propagates: a trial left ``running`` would block the session until a
    reopen. Only a cancellation (quitting mid-lap) leaves it running, to show as interrupted."""
    log_path = lap_log_path(log_dir, trial.number, log_format)
    session.mark_running(trial.number, str(log_path) if log_path else None)
    freeze_heap()  # no long GC pause may delay the heartbeat during the lap
    try:
        result = await client.run_lap(on_sample=on_sample)
    except Exception as exc:
        session.tell(trial.number, "invalid", note=f"lap error: {exc!r}")
        raise
    finally:
        await close_lap_log(client)  # the lap is on disk before the session records it
    return tell_result(session, trial.number, result), result


def tell_result(session, trial_no: int, result):
    """Record a lap result in the session (see the table in the module docstring)."""
    if result.status == "aborted":
        if (result.reason or "OPERATOR").startswith("OPERATOR"):
            return session.trial(trial_no)
        return session.tell(trial_no, "abandoned", lap_time=result.lap_time,
                            stats=result.stats.as_dict(), note=f"lap aborted: {result.reason}")
    outcome = LAP_TO_OUTCOME.get(result.status, "invalid")
    stats = result.stats.as_dict()
    peak, peak_psi = (float(p) if p is not None and math.isfinite(p) else None
                      for p in (result.max_abs_e_y, result.max_abs_e_psi))
    if outcome == "completed":
        cost, terms = rescore(result, session.config.weights)
        return session.tell(trial_no, "completed", cost=cost, terms=terms,
                            lap_time=result.lap_time, stats=stats, max_abs_e_y=peak,
                            max_abs_e_psi=peak_psi)
    note = None if outcome == "failed" else f"lap {result.status}: {result.reason}"
    return session.tell(trial_no, outcome, lap_time=result.lap_time, stats=stats, note=note,
                        max_abs_e_y=peak, max_abs_e_psi=peak_psi)


def resolve_abort(session, trial_no: int, *, as_failure: bool, note: str | None = None):
    """After an abort: a controller failure (failure cost) or discarded for an external reason."""
    if as_failure:
        return session.tell(trial_no, "failed", note=note or "aborted by the operator: controller failure")
    return session.tell(trial_no, "abandoned", note=note or "aborted by the operator: external reason")


def import_replayed_lap(session, result, log_path: str | Path) -> int:
    """Put a replayed lap into a session: it settles the session's own trial that logged to this
    file if that one is still open or interrupted, else it is added as an ``imported`` trial."""
    log = str(Path(log_path).resolve())
    for t in session.trials():
        if t.log_path and str(Path(t.log_path).resolve()) == log:
            if t.status in ("running", "interrupted"):
                return tell_result(session, t.number, result).number
            return t.number  # already settled: importing it again would count the lap twice
    trial = session.add_imported(result.theta, log)
    if result.status == "aborted":
        return session.tell(trial.number, "abandoned", note="imported lap was aborted").number
    return tell_result(session, trial.number, result).number
