"""The simulated ECU's command line, defined once for `python -m sim_ecu` and `hil-tune sim-ecu`.

Why one definition: both entry points must accept exactly the same arguments, and ``python -m
sim_ecu`` must not import the application (``hil_bridge``), so the parser lives here and the
hil-tune command module only registers it. Heavy imports stay inside :func:`run`.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from dbc.argtypes import int_at_least, non_negative_float, positive_float
from dbc.lap_contract import HEARTBEAT_TIMEOUT_S

DESCRIPTION = (
    "Run the simulated controller ECU on a CAN bus: it accepts parameter sets, drives laps of "
    "the chosen scenario on command and streams e_y, e_psi, delta telemetry (hil_tuner.dbc). "
    "Stop it with Ctrl-C or SIGTERM."
)

def add_arguments(p: argparse.ArgumentParser) -> None:
    """The simulated ECU's options (shared by both entry points)."""
    from sim_ecu.scenarios import SCENARIO_NAMES, TEST_VEHICLE

    p.add_argument("--interface", required=True,
                   help="python-can interface, e.g. socketcan (real bus, vcan0/can0) or virtual")
    p.add_argument("--channel", required=True, help="bus channel, e.g. vcan0")
    p.add_argument("--scenario", default=TEST_VEHICLE,
                   help=f"plant the ECU drives (default {TEST_VEHICLE}; "
                   f"one of {', '.join(SCENARIO_NAMES).replace('%', '%%')})")
    p.add_argument("--time-scale", type=non_negative_float, default=1.0, metavar="X",
                   help="lap speed: 1 = real time (default), >1 faster, 0 = as fast as possible")
    p.add_argument("--heartbeat-timeout", type=positive_float, default=HEARTBEAT_TIMEOUT_S,
                   metavar="S",
                   help="seconds without a tool heartbeat before the ECU aborts the lap and "
                   "falls back to its safe set (default 0.2)")
    p.add_argument("--bitrate", type=int_at_least(1), default=None,
                   help="bus bit rate in bit/s, for interfaces that set it (default: leave as is)")


def build_parser(prog: str = "python -m sim_ecu") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=DESCRIPTION)
    add_arguments(parser)
    return parser


def run(args: argparse.Namespace) -> int:
    """Open the bus, print the ready line, serve until SIGINT/SIGTERM. Raises
    :class:`sim_ecu.ecu.SimEcuError` (one-line message) if the ECU cannot start."""
    from sim_ecu.ecu import SimEcu

    bus_kwargs = {} if args.bitrate is None else {"bitrate": args.bitrate}
    ecu = SimEcu(
        interface=args.interface,
        channel=args.channel,
        scenario=args.scenario,
        time_scale=args.time_scale,
        heartbeat_timeout=args.heartbeat_timeout,
        **bus_kwargs,
    )
    previous = _install_stop_handlers(ecu.stop)
    try:
        print(
            f"sim-ecu ready on {args.interface}:{args.channel} (scenario {ecu.scenario.name}, "
            f"time scale {args.time_scale:g}, heartbeat timeout {args.heartbeat_timeout:g} s)",
            flush=True,
        )
        ecu.run_forever()
    finally:
        _restore_handlers(previous)
    s = ecu.stats
    print(f"sim-ecu stopped: {s.laps_started} laps, {s.frames_sent} frames sent, "
          f"{s.send_errors} send errors, {ecu.codec.stats.rejected} frames rejected", flush=True)
    return 0


def _install_stop_handlers(stop) -> dict:
    """SIGINT and SIGTERM stop the ECU loop cleanly (only possible in the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda _signum, _frame: stop())
    return previous


def _restore_handlers(previous: dict) -> None:
    for sig, handler in previous.items():
        signal.signal(sig, handler)


def main(argv: list[str] | None = None) -> int:
    """`python -m sim_ecu`: errors a user can cause are one line on stderr, exit status 2."""
    from dbc.errors import HilTunerError

    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except HilTunerError as exc:
        print(f"sim-ecu: error: {exc}", file=sys.stderr)
        return 2
