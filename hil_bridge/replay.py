"""Offline replay: logged CAN frames back through the DBC, split into laps, re-scored.

Reads our MCAP logs (raw-frame channel), ASAM MDF 4 (``.mf4``) and python-can's BLF, ASC and
candump ``.log`` files, so laps recorded by any CAN tool can be scored. The frames go through the same :class:`dbc.Codec`
and the same :class:`~hil_bridge.recorder.LapRecorder` as live, so a replayed lap scores exactly
as it did live. Laps are delimited by the ECU's LAP_STATUS: a lap starts when the state becomes
RUNNING and ends at COMPLETED / FAILED / ABORTED; a log that ends mid-lap gives an "error" lap.
θ is recovered from the tool's PARAM_SET frames of the set the lap ran with, reassembled by the
ECU's own :class:`dbc.ParamSetAssembler` (a set the ECU would have refused is not taken), or
from its XCP writes (:class:`dbc.xcp.XcpSetTracker`) when θ went over XCP.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from dbc import Codec, LapReason, LapState, ParamSetAssembler
from dbc.errors import HilTunerError
from dbc.theta import THETA_NAMES, to_normalised
from hil_bridge.recorder import LapRecorder, LapResult, decode_stats_delta
from tuner.objective import DEFAULT_WEIGHTS

END_STATES = {LapState.COMPLETED: "completed", LapState.FAILED: "failed",
              LapState.ABORTED: "aborted"}
PYTHON_CAN_SUFFIXES = (".blf", ".asc", ".log", ".trc", ".csv", ".mf4")


class ReplayError(HilTunerError, ValueError):
    """The log cannot be read; the message says why."""


@dataclass
class ReplayedLap:
    index: int
    result: LapResult
    start_time: float  # timestamp of the RUNNING status frame
    salvaged: bool  # the log was cut short (crash): this lap may be incomplete


def read_frames(path: str | Path) -> tuple[Iterator[can.Message], object | None]:
    """Frames of a log file, oldest first, and (for MCAP) its salvage report."""
    p = Path(path)
    if not p.exists():
        raise ReplayError(f"{p}: no such file")
    suffix = p.suffix.lower()
    if suffix == ".mcap":
        from hil_bridge.mcap_log import McapLogError, McapLogReader

        try:
            reader = McapLogReader(p)
            return reader.frames(), reader
        except (McapLogError, OSError) as exc:
            raise ReplayError(f"{p}: not a readable MCAP log ({exc})") from None
    if suffix not in PYTHON_CAN_SUFFIXES:
        raise ReplayError(f"{p}: unknown log format {suffix!r} (use .mcap, .mf4, .blf, .asc or candump .log)")
    if suffix == ".mf4":
        from hil_bridge.lazy_mdf import ensure_asammdf

        ensure_asammdf()
    try:
        return iter(can.LogReader(str(p))), None
    except Exception as exc:  # noqa: BLE001 - python-can raises many kinds for a bad file
        raise ReplayError(f"{p}: cannot read as a python-can {suffix} log ({exc})") from None


def _safe(frames: Iterable[can.Message], path: str) -> Iterator[can.Message]:
    """Stop cleanly (not with a traceback) where a damaged log stops making sense."""
    it = iter(frames)
    while True:
        try:
            frame = next(it)
        except StopIteration:
            return
        except Exception as exc:  # noqa: BLE001 - any reader error means a damaged log
            raise ReplayError(f"{path}: log damaged after the frames read so far ({exc})") from None
        yield frame


def split_laps(frames: Iterable[can.Message], *, weights=DEFAULT_WEIGHTS, max_lost: int = 0,
               path: str = "log") -> list[ReplayedLap]:
    """Every lap in a frame stream, scored with ``weights``."""
    from dbc.xcp import CAN_ID_MASTER, CAN_ID_SLAVE, XcpSetTracker

    codec = Codec()
    assembler = ParamSetAssembler()
    sets: dict[int, tuple[float, ...]] = {}  # set id → physical θ written by the tool
    xcp = XcpSetTracker()  # sets written over XCP instead of PARAM_SET
    laps: list[ReplayedLap] = []
    rec: LapRecorder | None = None
    stats0 = None
    start = 0.0
    for frame in _safe(frames, path):
        if frame.arbitration_id in (CAN_ID_MASTER, CAN_ID_SLAVE) and not frame.is_extended_id:
            sid = xcp.feed(frame.arbitration_id, bytes(frame.data))
            if sid is not None:
                sets[sid] = tuple(xcp.sets[sid][n] for n in THETA_NAMES)
            continue
        d = codec.decode(frame)
        if d is None:
            continue
        name, sig = d
        if name.startswith("PARAM_SET_"):
            verdict = assembler.feed(name, sig, float(frame.timestamp))
            if verdict is not None and verdict.accepted:
                sets[verdict.set_id] = verdict.theta
        elif name == "LAP_STATUS":
            state = LapState(int(sig["state"]))
            if state == LapState.RUNNING and rec is None:
                sid = int(sig["set_id"])
                theta_phys = sets.get(sid)
                theta = (tuple(float(v) for v in np.clip(to_normalised(theta_phys), 0, 1))
                         if theta_phys else None)
                rec = LapRecorder(set_id=sid, theta=theta, theta_physical=theta_phys,
                                  max_lost=max_lost, weights=weights)
                stats0, start = copy.copy(codec.stats), float(frame.timestamp)
            elif state in END_STATES and rec is not None:
                reason = _reason(int(sig.get("reason", 0)))
                res = rec.result(END_STATES[state], lap_time=float(sig["lap_time"]), reason=reason,
                                 decode_stats=decode_stats_delta(stats0, codec.stats))
                laps.append(ReplayedLap(len(laps), res, start, False))
                rec = None
        elif rec is not None:
            rec.feed(name, sig, float(frame.timestamp))
    if rec is not None:
        res = rec.result("error", reason="log ends mid-lap",
                         decode_stats=decode_stats_delta(stats0, codec.stats))
        laps.append(ReplayedLap(len(laps), res, start, True))
    return laps


def _reason(code: int) -> str | None:
    if code == 0:
        return None
    try:
        return LapReason(code).name
    except ValueError:
        return f"reason {code}"


def replay_file(path: str | Path, *, weights=DEFAULT_WEIGHTS, max_lost: int = 0) -> tuple[list[ReplayedLap], str | None]:
    """Laps of one log file, and a salvage note when the file was cut short."""
    frames, reader = read_frames(path)
    laps = split_laps(frames, weights=weights, max_lost=max_lost, path=str(path))
    note = None
    report = getattr(reader, "report", None)
    if report is not None and not getattr(report, "complete", True):
        note = report.summary()
        for lap in laps:
            lap.salvaged = True
    return laps, note
