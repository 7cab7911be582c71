"""Durability: kill the demo with SIGKILL at random moments, resume it each time, check the session.

The promise under test (``tuner.session``): write before act, so a killed run resumes with no
completed lap lost and none counted twice, and ``--laps N`` ends with N proposals that have an
outcome. Each round starts ``hil-tune demo`` on one session, waits a random time (or, for a
share of the rounds, until the session shows a short phase that random times seldom hit),
classifies the phase the run is in from the session file itself (no hook in the product), kills
it with SIGKILL, and checks the session against what it held before: every completed trial is still
there, completed, with the same J. After the kills, a last run finishes the job.

Phases, as the session file shows them at the kill:
- ``stage1``: no LF data set stored yet;
- ``model_fit``: no open trial (proposing: the fit, or between laps);
- ``write``: a trial pending (committed, θ being written, not yet running);
- ``arm``: a trial running for under 0.3 s (ARM / START);
- ``mid_lap``: a trial running longer;
- ``commit``: the lap's log already ends with the lap's end while its trial is still running.
"""

from __future__ import annotations

import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Any

PHASES = ("stage1", "model_fit", "write", "arm", "mid_lap", "commit")
OUTCOMES = ("completed", "failed")
ARM_WINDOW_S = 0.3


def _read(session: Path) -> tuple[bool, list[dict[str, Any]]] | None:
    """(LF stored, trials) from the session file read-only, or None if it cannot be read yet."""
    if not session.exists():
        return None
    try:
        conn = sqlite3.connect(f"file:{session}?mode=ro", uri=True, timeout=2.0)
        try:
            conn.row_factory = sqlite3.Row
            lf = conn.execute("SELECT COUNT(*) FROM lf_points").fetchone()[0] > 0
            trials = [dict(r) for r in conn.execute(
                "SELECT number, kind, status, cost, started_at, log_path FROM trials ORDER BY number")]
        finally:
            conn.close()
    except sqlite3.Error:
        return None
    return lf, trials


def _log_has_lap_end(path: str | None) -> bool:
    if not path or not Path(path).exists():
        return False
    from hil_bridge.mcap_log import EventKind, McapLogReader

    try:
        return any(e.kind is EventKind.LAP_END for e in McapLogReader(path).events())
    except Exception:  # noqa: BLE001 - a log cut mid-record is simply not at its end
        return False


def classify(state: tuple[bool, list[dict[str, Any]]] | None) -> str:
    """The phase a run is in, from what its session file holds (see the module docstring)."""
    if state is None or not state[0]:
        return "stage1"
    open_trials = [t for t in state[1] if t["status"] in ("pending", "running")]
    if not open_trials:
        return "model_fit"
    t = open_trials[0]
    if t["status"] == "pending":
        return "write"
    if _log_has_lap_end(t["log_path"]):
        return "commit"
    started = datetime.fromisoformat(t["started_at"]).timestamp() if t["started_at"] else 0.0
    return "arm" if time.time() - started < ARM_WINDOW_S else "mid_lap"


def _completed(trials: list[dict[str, Any]]) -> dict[int, float]:
    return {t["number"]: t["cost"] for t in trials if t["status"] == "completed"}


def run_durability(*, kills: int = 50, laps: int = 6, seed: int = 0, workdir: Path,
                   delay_range: tuple[float, float] = (0.0, 6.0),
                   progress: Callable[[str], None] = lambda _m: None) -> dict[str, Any]:
    """Kill the demo ``kills`` times at random moments, resume after each; the result dict."""
    rng = random.Random(seed)
    session, out = workdir / "session.db", workdir / "out"
    cmd = [sys.executable, "-m", "hil_bridge.cli", "demo", "--session", str(session),
           "--out", str(out), "--laps", str(laps), "--ipv", "4", "--ei", "4",
           "--seed", str(seed)]
    by_phase = dict.fromkeys(PHASES, 0)
    lost: list[dict[str, Any]] = []
    runs_finished = 0
    done_kills = 0
    while done_kills < kills:
        before = _read(session)
        completed_before = _completed(before[1]) if before else {}
        # a process group of its own: the kill takes the model worker along, as a crash would
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)
        aim = "stage1" if by_phase["stage1"] == 0 else _aim(by_phase, rng)
        _wait_for_kill(proc, session, rng, delay_range, aim)
        if proc.poll() is not None:  # the run finished before the kill: start the job afresh
            if proc.returncode != 0:
                raise RuntimeError(f"the demo failed on its own (exit {proc.returncode}): run "
                                   f"{' '.join(cmd)} to see why")
            runs_finished += 1
            after = _read(session)
            lost += _check(completed_before, after)
            progress(f"run finished before its kill ({runs_finished}); a new session")
            _archive(session, workdir, runs_finished)
            continue
        phase = classify(_read(session))
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        done_kills += 1
        by_phase[phase] += 1
        problems = _check(completed_before, _read(session))
        lost += problems
        progress(f"kill {done_kills}/{kills} in {phase}" + (f": {problems}" if problems else ""))
    final = subprocess.run(cmd + ["--json"], capture_output=True, text=True, timeout=1800,
                           check=False)
    state = _read(session)
    trials = state[1] if state else []
    outcomes = sum(t["kind"] == "proposal" and t["status"] in OUTCOMES for t in trials)
    baselines_ok = all(
        sum(t["kind"] == k and t["status"] in OUTCOMES for t in trials) == 1
        for k in ("baseline-manual", "baseline-sim"))
    # a lap counted twice shows as more outcomes than asked for, or a baseline with two
    extra = max(0, outcomes - laps) + sum(
        max(0, sum(t["kind"] == k and t["status"] in OUTCOMES for t in trials) - 1)
        for k in ("baseline-manual", "baseline-sim"))
    return {
        "benchmark": "durability: SIGKILL the demo at random moments, resume each time",
        "kills": done_kills,
        "kills_by_phase": by_phase,
        "completed_lost": len(lost),
        "lost_detail": lost,
        "duplicated": extra,
        "final_outcomes_ok": final.returncode == 0 and outcomes == laps and baselines_ok,
        "final_run_exit": final.returncode,
        "final_run_stderr_tail": final.stderr.strip().splitlines()[-3:],
        "final_proposal_outcomes": outcomes,
        "laps": laps,
        "trials_in_session": len(trials),
        "runs_finished_before_their_kill": runs_finished,
        "seed": seed,
        "command": f"hil-tune bench durability --kills {kills} --laps {laps} --seed {seed}",
    }


#: Share of kills aimed at stage 1 while it runs (it is short; the rest wait until it is done).
STAGE1_SHARE = 0.2
#: Share of stage-2 kills aimed at a phase that random times seldom hit (writing θ, ARM, the
#: commit: tens of milliseconds each), so that every phase is tried, not just mid-lap.
AIM_SHARE = 0.3
AIMED = ("write", "arm", "commit")
#: How long an aimed kill waits for its phase before it falls back to a random moment.
AIM_TIMEOUT_S = 30.0


def _aim(by_phase: dict[str, int], rng: random.Random) -> str | None:
    """The phase this round's kill waits for (the least-hit of :data:`AIMED`), or None for a
    random moment."""
    if rng.random() >= AIM_SHARE:
        return None
    return min(AIMED, key=lambda p: (by_phase[p], rng.random()))


def _wait_for_kill(proc: subprocess.Popen, session: Path, rng: random.Random,
                   delay_range: tuple[float, float], aim: str | None = None) -> None:
    """Wait before the kill: either within stage 1 (while no LF set is stored; always while no
    kill has hit it, ``aim`` = "stage1"), or until the run has started to change the session (its
    first stage-2 step) and then a random time, or until the session shows the ``aim`` phase, so
    that kills spread over stage 2's phases rather than landing in start-up (imports, the model
    worker's warm-up) or in a stage 1 that a killed run starts again."""
    state = _read(session)
    in_stage1 = state is None or not state[0]
    if in_stage1 and (aim == "stage1" or rng.random() < STAGE1_SHARE):
        deadline = time.monotonic() + rng.uniform(0.5, 8.0)
    else:
        start = state
        while proc.poll() is None:
            time.sleep(0.05)
            now = _read(session)
            if now is not None and now[0] and _stage2_step(start, now):
                break
        if aim in AIMED and _wait_for_phase(proc, session, aim):
            return
        deadline = time.monotonic() + rng.uniform(*delay_range)
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.01)


def _wait_for_phase(proc: subprocess.Popen, session: Path, phase: str) -> bool:
    """Poll the session (every few ms: a write lasts tens of them) until it shows ``phase``;
    False if the run ended or :data:`AIM_TIMEOUT_S` passed first."""
    deadline = time.monotonic() + AIM_TIMEOUT_S
    while time.monotonic() < deadline and proc.poll() is None:
        if classify(_read(session)) == phase:
            return True
        time.sleep(0.003)
    return False


def _stage2_step(start, now) -> bool:
    """Whether the session changed by the run's own work since ``start`` (not counting the
    reopen that turns a killed run's ``running`` trial into ``interrupted``)."""
    if start is None or not start[0]:
        return True  # stage 1 has just stored the LF set
    was = {t["number"]: t["status"] for t in start[1]}
    for t in now[1]:
        before = was.get(t["number"])
        if before is None or (before != t["status"]
                              and not (before == "running" and t["status"] == "interrupted")):
            return True
    return False


def _check(completed_before: dict[int, float], after) -> list[dict[str, Any]]:
    """Completed trials of before that are not completed with the same J after."""
    now = _completed(after[1]) if after else {}
    return [{"trial": n, "cost": c, "now": now.get(n)} for n, c in completed_before.items()
            if now.get(n) != c]


def _archive(session: Path, workdir: Path, i: int) -> None:
    for suffix in ("", "-wal", "-shm"):
        p = Path(str(session) + suffix)
        if p.exists():
            p.rename(workdir / f"finished_{i}.db{suffix}")


def write_json(result: dict[str, Any], path: Path) -> None:
    path.write_text(json.dumps(result, indent=2) + "\n")
