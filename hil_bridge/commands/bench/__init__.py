"""`hil-tune bench …`: the benchmarks whose JSON results are committed under bench/results/.

One module per benchmark, each with ``register(bsub)`` and its ``run``; :mod:`.output` holds
what they share (the results folder, ``--out``/``--json``, writing a result).
"""

from __future__ import annotations

import argparse

from hil_bridge.commands.bench import (
    bridge,
    demo_goals,
    durability,
    latency,
    optima,
    regret,
    sim_speed,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark and write its JSON result",
                       description="Benchmarks (results go to bench/results/ by default).")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for module in (sim_speed, optima, regret, demo_goals, latency, bridge, durability):
        module.register(bsub)
