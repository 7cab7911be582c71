"""`hil-tune console`: the operator TUI for a stage-2 session (simulated car by default)."""

from __future__ import annotations

import argparse
from pathlib import Path

from dbc.argtypes import non_negative_float
from hil_bridge.errors import UserError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "console",
        help="the operator console (TUI) for a tuning session",
        description="Run a stage-2 tuning session from the keyboard: propose θ, write it to the "
        "ECU, drive laps, abort, mark outcomes. With no --interface the simulated car "
        "(test-vehicle) runs on an in-process virtual bus. Keys: n next proposal, w write θ "
        "(y confirms), s start lap, a abort, f/d failure/discard after an abort, b baseline, "
        "q quit.",
    )
    p.add_argument("--session", default="session.db", metavar="F.db",
                   help="session file (default ./session.db; created if missing)")
    p.add_argument("--interface", help="python-can interface of a real bus (e.g. socketcan)")
    p.add_argument("--channel", help="channel of that bus (e.g. can0)")
    p.add_argument("--time-scale", type=non_negative_float, default=1.0, metavar="X",
                   help="embedded car only: lap speed-up (1 = real time, 0 = as fast as possible)")
    p.add_argument("--scenario", default=None,
                   help="embedded car only: the simulated car (default test-vehicle)")
    p.add_argument("--write-protocol", choices=("dbc", "xcp"), default="dbc",
                   help="how θ is written: DBC PARAM_SET handshake (default) or XCP with the A2L")
    p.add_argument("--a2l", metavar="FILE",
                   help="--write-protocol xcp: the ECU's A2L (default: the packaged one)")
    p.add_argument("--log-format", choices=("mcap", "mf4"), default="mcap",
                   help="per-lap logs: MCAP (default) or ASAM MDF 4 (.mf4)")
    p.set_defaults(func=run)


def check_args(args: argparse.Namespace) -> Path:
    """The session path, or UserError for arguments that cannot work together."""
    from hil_bridge.cliargs import check_scenario

    if (args.interface is None) != (args.channel is None):
        raise UserError("--interface and --channel go together (or give neither for the "
                        "embedded simulated car)")
    if args.scenario is not None:
        if args.interface is not None:
            raise UserError("--scenario applies only to the embedded simulated car (no --interface)")
        check_scenario(args.scenario)
    path = Path(args.session)
    if path.exists() and not path.is_file():
        raise UserError(f"--session {path} is not a file")
    if not path.exists() and not path.parent.is_dir():
        raise UserError(f"--session: directory {str(path.parent)!r} does not exist")
    return path


def run(args: argparse.Namespace) -> int:
    path = check_args(args)
    from hil_bridge.can_config import resolve_bus
    from hil_bridge.console import ConsoleApp

    # no --interface: python-can's configuration (environment, config file), else the embedded car
    choice = resolve_bus(args.interface, args.channel)
    app = ConsoleApp(path, interface=choice.interface, channel=choice.channel,
                     time_scale=args.time_scale, scenario=args.scenario,
                     write_protocol=args.write_protocol, a2l=args.a2l,
                     log_format=args.log_format, bus_source=choice.source)
    app.run()
    # run() returns the app's return *value*; the status is return_code (Textual sets 1 when
    # the app ended on an unhandled exception, after printing it)
    return int(app.return_code or 0)
