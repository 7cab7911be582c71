"""`hil-tune replay`: re-score logged laps offline (and optionally import them into a session)."""

from __future__ import annotations

import argparse
import sys

from dbc.argtypes import int_at_least
from hil_bridge.cliargs import parse_weights_arg, print_json
from hil_bridge.errors import UserError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="re-score the laps of a CAN log (MCAP, BLF, ASC, candump .log)",
        description="Read a log's raw CAN frames back through the DBC, split them into laps by "
        "the ECU's lap status, and score each lap with J (optionally other weights).",
    )
    p.add_argument("log", metavar="LOG", help="a .mcap log of ours, or a python-can .blf/.asc/.log")
    p.add_argument("--weights", help="cost weights w1,w2,w3 (default 1,3,0.03)")
    p.add_argument("--max-lost", type=int_at_least(0), default=0, help="lost samples before a lap is invalid")
    p.add_argument("--session", metavar="F.db", help="import the laps into this session")
    p.add_argument("--json", action="store_true", help='print {"laps": [...]} as JSON')
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil_bridge.replay import ReplayError, replay_file
    from tuner.objective import DEFAULT_WEIGHTS

    weights = parse_weights_arg(args.weights) or DEFAULT_WEIGHTS
    try:
        laps, note = replay_file(args.log, weights=weights, max_lost=args.max_lost)
    except ReplayError as exc:
        raise UserError(str(exc)) from None
    rows = []
    for lap in laps:
        r = lap.result
        rows.append({"lap": lap.index, **r.summary(), "salvaged": lap.salvaged})
    imported = _import(args.session, args.log, laps) if args.session else []
    if args.json:
        print_json({"log": args.log, "weights": list(weights), "salvage": note, "laps": rows,
                    "imported_trials": imported})
        return 0
    if note:
        print(f"note: {note}", file=sys.stderr)
    if not laps:
        print(f"{args.log}: no laps found")
    for row in rows:
        j = "—" if row.get("cost") is None else f"{row['cost']:.5f}"
        print(f"lap {row['lap']}: {row['status']:9s} J = {j}  samples {row.get('n_samples')}  "
              f"lost {row.get('stats', {}).get('lost_samples', 0)}")
    if imported:
        print(f"imported into {args.session}: trials {', '.join(map(str, imported))}")
    return 0


def _import(session_path: str, log: str, laps) -> list[int]:
    from hil_bridge.stage2 import import_replayed_lap
    from tuner.session import Session, SessionError

    try:
        session = Session.open(session_path)
    except (SessionError, OSError) as exc:
        raise UserError(f"--session: {exc}") from None
    try:
        return [import_replayed_lap(session, lap.result, log) for lap in laps
                if lap.result.theta is not None]
    except SessionError as exc:
        raise UserError(f"--session: {exc}") from None
    finally:
        session.close()
