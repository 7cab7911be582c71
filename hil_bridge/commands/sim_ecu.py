"""`hil-tune sim-ecu`: run the simulated ECU on a CAN bus (the same command as `python -m sim_ecu`;
the arguments are defined once, in :mod:`sim_ecu.ecu_cli`)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from sim_ecu.ecu_cli import DESCRIPTION, add_arguments

    p = sub.add_parser("sim-ecu", help="run the simulated ECU on a CAN bus",
                       description=DESCRIPTION)
    add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sim_ecu.ecu_cli import run as run_ecu

    return run_ecu(args)  # its errors are HilTunerErrors: the CLI prints them as one line
