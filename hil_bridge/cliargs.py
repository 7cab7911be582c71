"""Argument parsing shared by the subcommands: θ, scenario names, weights, output files."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from hil_bridge.errors import UserError


def parse_theta(text: str) -> np.ndarray:
    """``"t1,…,t6"`` → normalised θ [6]; UserError naming what is wrong."""
    from dbc.theta import THETA_TABLE, validate_theta

    parts = [p for p in text.replace(" ", "").split(",") if p != ""]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise UserError(f"--theta must be {len(THETA_TABLE)} comma-separated numbers, got {text!r}") from None
    try:
        return validate_theta(np.array(values))[0]
    except ValueError as exc:
        raise UserError(f"--theta {text!r}: {exc}") from None


def check_scenario(name: str) -> str:
    from sim_ecu.scenarios import get_scenario

    try:
        get_scenario(name)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    return name


def parse_weights_arg(text: str | None) -> tuple[float, float, float] | None:
    from tuner.objective import parse_weights

    if text is None:
        return None
    try:
        return parse_weights(text)
    except ValueError as exc:
        raise UserError(f"--weights: {exc}") from None


def add_theta_arg(p: argparse.ArgumentParser, required: bool = True) -> None:
    p.add_argument(
        "--theta",
        required=required,
        metavar="t1,..,t6",
        help="controller parameters, normalised to [0,1]: k_p,k_i,k_d,k_psi,t_d,t_out "
        "(ranges: see `hil-tune sim --help`)",
    )


def theta_table_help() -> str:
    from dbc.theta import THETA_TABLE

    ranges = [f"{t.low:g}…{t.high:g} {t.unit}" for t in THETA_TABLE]
    width = max(map(len, ranges))
    rows = [f"  θ{i + 1} {t.name:6s} {r:{width}s}  {t.meaning}"
            for i, (t, r) in enumerate(zip(THETA_TABLE, ranges))]
    return "θ normalised [0,1] maps linearly to:\n" + "\n".join(rows)


def writable_path(path: str, what: str) -> Path:
    """An output file the user named, checked before any work: its directory exists and is
    writable, and it is not itself a directory; UserError saying which it is otherwise."""
    p = Path(path)
    parent = p.parent
    if not parent.is_dir():
        state = "is not a directory" if parent.exists() else "does not exist"
        raise UserError(f"{what}: {str(parent)!r} {state}")
    if p.is_dir():
        raise UserError(f"{what}: {str(p)!r} is a directory, give a file name")
    if not os.access(p if p.exists() else parent, os.W_OK):
        raise UserError(f"{what}: {str(p if p.exists() else parent)!r} is not writable")
    return p


def output_dir(path: str, what: str) -> Path:
    """An output directory the user named, created now (its parent must exist): UserError if
    it cannot be, before any work."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UserError(f"{what}: {str(p)!r} exists and is not a directory")
    if not p.exists():
        writable_path(path, what)
        try:
            p.mkdir()
        except OSError as exc:
            raise UserError(f"{what}: cannot create {str(p)!r} ({exc.strerror})") from None
    if not os.access(p, os.W_OK):
        raise UserError(f"{what}: {str(p)!r} is not writable")
    return p


def print_json(obj) -> None:
    json.dump(obj, sys.stdout, indent=2, sort_keys=False)
    sys.stdout.write("\n")
