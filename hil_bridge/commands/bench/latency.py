"""`hil-tune bench latency`: proposal latency of SFGP / AR1 / NARGP against plain BoTorch."""

from __future__ import annotations

import argparse

from dbc.argtypes import int_at_least
from hil_bridge.commands.bench.output import add_output_args, out_path, write_result


def register(bsub: argparse._SubParsersAction) -> None:
    lat = bsub.add_parser("latency", help="proposal latency: SFGP/AR1/NARGP vs plain BoTorch")
    lat.add_argument("--repeats", type=int_at_least(1), default=10,
                     help="proposals timed per setting (default 10)")
    add_output_args(lat, "latency.json", run)


def run(args: argparse.Namespace) -> int:
    from tuner.bench.latency import run_latency

    out_path(args)
    res = run_latency(repeats=args.repeats)
    if not args.json:
        for n, r in res["results"].items():
            times = "  ".join(f"{m} {r[m]['median_s']:.3f}/{r[m]['p95_s']:.3f}s"
                              for m in ("ar1", "nargp", "sfgp", "stgp_all"))
            ratio = r["paired_ratio_to_stgp_all"]["ar1"]
            print(f"80 LF + {n:>2} HF: {times}  ar1/stgp {ratio:.2f} (median of pairs)")
    write_result(args, res)
    return 0
