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
aborted       left ``running`` for the operator: :func:`resolve_abort` marks it a controller
              failure or abandons it for an external reason (with a note)
============  =============================================================
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tuner.objective import cost_terms

LAP_TO_OUTCOME = {"completed": "completed", "failed": "failed", "invalid": "invalid",
                  "timeout": "invalid", "error": "invalid"}


def lap_log_path(log_dir: str | Path | None, trial_no: int) -> Path | None:
    """Where trial n's MCAP log goes (one file per lap)."""
    if log_dir is None:
        return None
    return Path(log_dir) / f"lap_{trial_no:03d}.mcap"


async def write_trial(client, trial) -> Any:
    """Write the trial's θ to the ECU and wait for the matching acknowledgement."""
    return await client.write_params(np.asarray(trial.theta, dtype=float))


def rescore(result, weights) -> tuple[float, Any] | None:
    """J and its terms of a completed lap with the given weights (the bridge scored with defaults)."""
    if result.status != "completed" or len(result.e_y) < 3:
        return None
    t = cost_terms(result.e_y, result.e_psi, result.delta, 0.01, weights)
    return t.cost, t


async def drive_trial(session, client, trial, *, log_dir: str | Path | None = None,
                      on_sample: Callable | None = None):
    """mark running → drive the lap → tell the outcome. Returns ``(trial, lap_result)``."""
    log_path = lap_log_path(log_dir, trial.number)
    session.mark_running(trial.number, str(log_path) if log_path else None)
    result = await client.run_lap(on_sample=on_sample, log_path=log_path)
    return tell_result(session, trial.number, result), result


def tell_result(session, trial_no: int, result):
    """Record a lap result in the session (see the table in the module docstring)."""
    if result.status == "aborted":
        return session.trial(trial_no)
    outcome = LAP_TO_OUTCOME.get(result.status, "invalid")
    stats = result.stats.as_dict()
    if outcome == "completed":
        cost, terms = rescore(result, session.config.weights)
        return session.tell(trial_no, "completed", cost=cost, terms=terms,
                            lap_time=result.lap_time, stats=stats)
    note = None if outcome == "failed" else f"lap {result.status}: {result.reason}"
    return session.tell(trial_no, outcome, lap_time=result.lap_time, stats=stats, note=note)


def resolve_abort(session, trial_no: int, *, as_failure: bool, note: str | None = None):
    """After an abort: a controller failure (failure cost) or discarded for an external reason."""
    if as_failure:
        return session.tell(trial_no, "failed", note=note or "aborted by the operator: controller failure")
    return session.tell(trial_no, "abandoned", note=note or "aborted by the operator: external reason")
