"""`hil-tune lap`: write θ to the ECU, drive one lap over CAN, print the scored result.

With no ``--interface`` the simulated car (``--scenario``, default test-vehicle) runs on an
in-process virtual bus; its lap then runs as fast as the machine allows (``--time-scale 0``,
about a second), because a CLI user wants the number, not the wait; ``--time-scale 1`` drives it
in real time (36 s), with a progress line on a terminal. With ``--interface`` the ECU on that
bus (the car, or ``hil-tune sim-ecu``) decides the pace.

Exit codes: 0 lap completed, 1 failed/aborted/invalid/timeout/error, 2 user error (bad θ,
θ outside the envelope, bus not available, parameter set refused).
"""

from __future__ import annotations

import argparse
import sys
from contextlib import ExitStack

from dbc.argtypes import int_at_least, non_negative_float, positive_float
from hil_bridge.cliargs import (
    add_theta_arg,
    check_scenario,
    parse_theta,
    print_json,
    theta_table_help,
    writable_path,
)
from hil_bridge.errors import UserError
from tuner.objective import CAR_FAILURE_COST


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "lap",
        help="write θ to the ECU and drive one lap over CAN",
        description="Write θ to the ECU (checked against the safe envelope, acknowledged with "
        "its CRC), arm and start one lap, record the telemetry and print J. With no "
        "--interface the simulated car runs on an in-process virtual bus.",
        epilog=theta_table_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_theta_arg(p)
    p.add_argument("--interface", help="python-can interface of a real bus (e.g. socketcan)")
    p.add_argument("--channel", help="channel of that bus (e.g. can0, vcan0)")
    p.add_argument("--bitrate", type=int_at_least(1), default=None, help="bit rate, if the interface needs it")
    p.add_argument("--scenario", default=None,
                   help="embedded car only: the simulated plant (default test-vehicle)")
    p.add_argument("--time-scale", type=non_negative_float, default=None,
                   help="embedded car only: 1 = real time, 0 = as fast as possible (default 0)")
    p.add_argument("--log", metavar="F.mcap", help="write every frame and event to an MCAP log "
                   "(or an ASAM MDF 4 log for a .mf4 name)")
    p.add_argument("--log-format", choices=("mcap", "mf4"), default=None,
                   help="log format (default: by the --log suffix, MCAP otherwise)")
    p.add_argument("--write-protocol", choices=("dbc", "xcp"), default="dbc",
                   help="how θ is written: the DBC's PARAM_SET handshake (default) or XCP on CAN "
                   "with the A2L's parameters, read back by upload before the lap is armed")
    p.add_argument("--a2l", metavar="FILE",
                   help="--write-protocol xcp: the ECU's A2L (default: the packaged hil_tuner.a2l)")
    p.add_argument("--envelope", metavar="SPEC",
                   help="narrower safe envelope, physical units: k_p=0:0.05,t_d=0.01:0.2 or JSON")
    p.add_argument("--timeout", type=positive_float, default=120.0,
                   help="give up (and abort) if the lap has not ended after this many s")
    p.add_argument("--max-lost", type=int_at_least(0), default=0,
                   help="telemetry samples a lap may lose and still be scored (default 0)")
    p.add_argument("--failure-cost", type=positive_float, default=CAR_FAILURE_COST,
                   help=f"cost reported for a failed lap (default {CAR_FAILURE_COST:g})")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run)


def _check_args(args: argparse.Namespace) -> None:
    if (args.interface is None) != (args.channel is None):
        raise UserError("--interface and --channel go together")
    if args.interface is not None and (args.scenario or args.time_scale is not None):
        raise UserError("--scenario and --time-scale apply only to the embedded simulated car "
                        "(no --interface); the ECU on a real bus decides its own pace")


def run(args: argparse.Namespace) -> int:
    from dbc.bus import open_bus
    from dbc.envelope import Envelope, EnvelopeError, EnvelopeSpecError
    from hil_bridge.can_config import resolve_bus
    from hil_bridge.client import ParamWriteError, SyncEcuClient
    from hil_bridge.heap_freeze import freeze_heap
    from hil_bridge.mdf_log import open_log
    from hil_bridge.xcp_writer import make_writer

    _check_args(args)
    theta = parse_theta(args.theta)
    try:
        envelope = Envelope.parse(args.envelope) if args.envelope else Envelope()
    except EnvelopeSpecError as exc:
        raise UserError(f"--envelope: {exc}") from None
    log_path = writable_path(args.log, "--log") if args.log else None
    time_scale = args.time_scale if args.time_scale is not None else 0.0
    writer = make_writer(args.write_protocol, args.a2l)
    # --scenario / --time-scale ask for the embedded car; else python-can's configuration counts
    embedded_asked = args.scenario is not None or args.time_scale is not None
    choice = None if embedded_asked else resolve_bus(args.interface, args.channel)

    with ExitStack() as stack:
        if choice is None or choice.embedded:
            from hil_bridge.simulated_car import DEFAULT_SCENARIO, open_embedded_bus

            scenario = check_scenario(args.scenario or DEFAULT_SCENARIO)
            bus = stack.enter_context(open_embedded_bus(scenario, time_scale))
            where = f"simulated {scenario} (time scale {time_scale:g})"
        else:
            bus = open_bus(choice.interface, choice.channel, args.bitrate)
            stack.callback(bus.shutdown)
            where = choice.describe()
        log = stack.enter_context(open_log(log_path, args.log_format)) if log_path else None
        client = stack.enter_context(
            SyncEcuClient(bus, envelope=envelope, log=log, max_lost=args.max_lost, writer=writer)
        )
        try:
            written = client.write_params(theta)
        except EnvelopeError as exc:
            raise UserError(f"refused by the safe envelope: {exc}") from None
        except ParamWriteError as exc:
            raise UserError(f"parameter write failed: {exc}") from None
        if not args.json:
            how = "written over XCP and read back" if writer else \
                f"confirmed after {written.attempts} attempt(s)"
            print(f"{where}: set {written.set_id} {how}; driving the lap …", file=sys.stderr)
        on_sample, finish_progress = _progress_view()
        freeze_heap()  # no long GC pause may delay the heartbeat during the lap
        result = client.run_lap(on_sample=on_sample, timeout=args.timeout)
        finish_progress()

    row = result.summary()
    if result.status == "failed":
        row["cost"] = args.failure_cost
    row["write_protocol"] = args.write_protocol
    if log_path:
        row["log"] = str(log_path)
    if args.json:
        print_json(row)
    else:
        _print_result(row)
    return 0 if result.completed else 1


def _progress_view():
    """(on_sample callback, finish) drawing a progress line on a terminal; (None, no-op)
    when stderr is not a terminal."""
    if not sys.stderr.isatty():
        return None, lambda: None
    from hil_bridge.progress import ProgressLine

    line = ProgressLine(100, "lap")
    last = [-1]

    def on_sample(sample) -> None:
        pct = int(sample.progress)
        if pct != last[0]:
            last[0] = pct
            line.update(pct, f"e_y {sample.e_y:+.3f} m  v {sample.speed:.1f} m/s")

    def finish() -> None:
        if last[0] >= 0:
            line.update(100, "")  # ends the line

    return on_sample, finish


def _print_result(row: dict) -> None:
    status = row["status"]
    stats = row["stats"]
    if status == "completed":
        print(f"completed  J = {row['cost']:.5f}  lap time {row['lap_time']:.2f} s  "
              f"({row['n_samples']} samples, set {row['set_id']})")
        print(f"  RMS e_y {row['e_y_rms']:.4f} m   RMS e_psi {row['e_psi_rms']:.5f} rad   "
              f"RMS ddelta {row['ddelta_rms']:.4f} rad/s²   max |e_y| {row['max_abs_e_y']:.3f} m")
    else:
        cost = f"  J = {row['cost']:g} (failure cost)" if status == "failed" else ""
        print(f"{status.upper()}: {row['reason']}{cost}")
    print(f"  frames: {stats['telemetry_frames']} telemetry, {stats['lost_samples']} samples lost, "
          f"{stats['duplicated'] + stats['duplicate_frames']} duplicates, "
          f"{stats['out_of_order']} out of order, {stats['crc_errors']} CRC errors")
    if row.get("log"):
        print(f"  log: {row['log']}")
