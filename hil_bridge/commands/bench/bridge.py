"""`hil-tune bench bridge`: telemetry rate with zero loss, end-to-end and abort latency."""

from __future__ import annotations

import argparse

from hil_bridge.commands.bench.output import add_output_args, out_path, write_result


def register(bsub: argparse._SubParsersAction) -> None:
    br = bsub.add_parser("bridge", help="telemetry rate with zero loss, latency, abort latency")
    add_output_args(br, "bridge.json", run)


def run(args: argparse.Namespace) -> int:
    from hil_bridge.bench_bridge import run_bridge_bench

    out_path(args)
    res = run_bridge_bench()
    if not args.json:
        print(f"max rate with zero loss {res['max_rate_hz_zero_loss']:.0f} frames/s, latency p50 "
              f"{res['latency_p50_ms']:.3f} ms p99 {res['latency_p99_ms']:.3f} ms, abort "
              f"{res['abort_latency_ms']:.2f} ms")
    write_result(args, res)
    return 0
