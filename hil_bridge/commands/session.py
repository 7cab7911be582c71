"""`hil-tune session show|export` — what a stage-2 session file holds, for people and scripts.

Opens the file read-only (no writer lock, no recovery), so it can be used while a console or demo
runs the session; a trial shown ``running`` may then really be running.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from hil_bridge.errors import UserError


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "session",
        help="inspect a stage-2 session file (show, export)",
        description="Inspect a stage-2 session file: configuration, LF data set, every trial.",
    )
    sub = parser.add_subparsers(dest="session_command", metavar="ACTION", required=True)
    show = sub.add_parser("show", help="print config, LF summary and every trial")
    show.add_argument("path", metavar="F.db", help="session file")
    show.add_argument("--json", dest="as_json", action="store_true", help="machine-readable output")
    export = sub.add_parser("export", help="write the trials as CSV and/or everything as JSON")
    export.add_argument("path", metavar="F.db", help="session file")
    export.add_argument("--csv", dest="csv_path", metavar="F", help="one row per trial")
    export.add_argument("--json", dest="json_path", metavar="F", help="config, LF set and trials")
    export.add_argument("--dcm", dest="dcm_path", metavar="F.dcm",
                        help="θ of one trial as a DCM parameter file (CANape/INCA import): "
                        "physical values under the A2L names")
    export.add_argument("--trial", type=int, metavar="N",
                        help="with --dcm: the trial to export (default: the best completed one)")
    export.add_argument("--a2l", metavar="FILE",
                        help="with --dcm: the A2L whose names and units to use (default: packaged)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tuner.session import Session, SessionError

    if args.session_command == "export" and not (args.csv_path or args.json_path
                                                 or args.dcm_path):
        raise UserError("export needs --csv F and/or --json F and/or --dcm F")
    if args.session_command == "export" and not args.dcm_path and (args.trial or args.a2l):
        raise UserError("--trial and --a2l go with --dcm")
    try:
        with Session.open(args.path, readonly=True) as session:
            if args.session_command == "show":
                summary = session.summary()
                print(json.dumps(summary, indent=2) if args.as_json else format_summary(summary))
            else:
                if args.csv_path:
                    session.export_csv(args.csv_path)
                if args.json_path:
                    session.export_json(args.json_path)
                if args.dcm_path:
                    export_dcm(session, args.dcm_path, args.trial, args.a2l)
    except SessionError as exc:
        raise UserError(str(exc)) from None
    return 0


def export_dcm(session, path: str, trial_no: int | None, a2l_path: str | None) -> None:
    """One trial's θ, as the ECU applied it (physical, quantised), to a DCM file."""
    import numpy as np

    from dbc import quantise
    from dbc.a2l import A2lError, load_a2l
    from dbc.theta import to_physical
    from hil_bridge.cliargs import writable_path
    from hil_bridge.dcm import write_dcm

    trial = session.trial(trial_no) if trial_no is not None else session.best()
    if trial is None:
        raise UserError("the session has no completed trial; name one with --trial N")
    try:
        a2l = load_a2l(a2l_path)
    except A2lError as exc:
        raise UserError(f"--a2l: {exc}") from None
    physical = quantise(to_physical(np.asarray(trial.theta, dtype=float)).tolist())
    cost = f"J = {trial.cost:.6g}" if trial.cost is not None else "J unknown"
    write_dcm(writable_path(path, "--dcm"), physical, a2l=a2l, comments=[
        f"session {session.path}, trial {trial.number} ({trial.kind}, {trial.status}, {cost})",
        "theta normalised: " + ", ".join(f"{v!r}" for v in trial.theta),
    ])


def _num(value: float | None, width: int = 8, digits: int = 4) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:>{width}.{digits}f}"


def format_summary(s: dict[str, Any]) -> str:
    """The human form of :meth:`tuner.session.Session.summary`."""
    c = s["config"]
    lines = [
        f"session {s['path']}  (schema {s['schema_version']}, created {s['created_at']})",
        (
            f"config: scenario={c['scenario']}  model={c['model_kind']}  acquisition={c['acquisition']}"
            f"  seed={c['seed']}  weights={','.join(f'{w:g}' for w in c['weights'])}"
            f"  failure cost={c['failure_cost']:g}"
        ),
        f"  manual θ: {' '.join(f'{v:.2f}' for v in c['manual_theta'])}",
        "  failures: " + ("failure-aware proposals, P(complete) >= "
                          f"{c['p_min']:g}" if c.get("failure_handling") == "aware"
                          else "fixed cost only (the paper's)"),
    ]
    if c["envelope"] is not None:
        lines.append(f"  envelope: {json.dumps(c['envelope'])}")
    lf = s["lf"]
    if lf is None:
        lines.append("LF set: none yet")
    else:
        lines.append(
            f"LF set: {lf['n']} runs ({lf['n_failed']} failed), scenario {lf['scenario']}, "
            f"best J {lf['best_cost']:.4f} at θ {' '.join(f'{v:.2f}' for v in lf['best_theta'])}"
        )
    counts = ", ".join(f"{n} {k}" for k, n in sorted(s["status_counts"].items()))
    lines.append(f"trials: {s['n_trials']}" + (f" ({counts})" if counts else ""))
    if s["trials"]:
        head = f"{'#':>4}  {'kind':<15} {'status':<11} " + " ".join(
            f"{'θ' + str(i + 1):>5}" for i in range(6)
        )
        lines.append(head + f" {'J':>8} {'model J':>8}  note")
        for t in s["trials"]:
            theta = " ".join(f"{v:5.2f}" for v in t["theta"])
            lines.append(
                f"{t['number']:>4}  {t['kind']:<15} {t['status']:<11} {theta} "
                f"{_num(t['cost'])} {_num(t['model_cost'])}  {t['note'] or ''}".rstrip()
            )
    best = s["best"]
    if best is not None:
        lines.append(f"best: trial {best['number']} ({best['kind']}) J {best['cost']:.4f}")
    return "\n".join(lines)
