"""Benchmark: tool heartbeat (HB_TOOL) inter-frame gaps as a separate receiver sees them.

    python -m hil_bridge.bench_heartbeat --interface socketcan --channel vcan0 --out F.json
    python -m hil_bridge.bench_heartbeat --interface virtual --out F.json

For each way of sending the heartbeat and each load of the tool's process, an
:class:`~hil_bridge.client.SyncEcuClient` runs (its event loop in a thread, as in ``hil-tune
lap``) for ``--seconds`` while a receiver records HB_TOOL, and the gaps between consecutive
frames are reported (max, p99, median, how many exceed the ECU's 200 ms timeout) together with
E2E counter steps other than +1. All combinations run in one process, one after the other, so
they share the machine's load.

- Ways: ``thread`` (the client's heartbeat thread, the only way before the kernel heartbeat) and
  ``kernel`` (the kernel's broadcast manager, SocketCAN only); on other buses also
  ``python-can-task`` (python-can's thread-based ``send_periodic`` of the same 16 frames).
- Loads: ``idle``; ``gil-hog``: two threads in the tool's process, one pure-Python busy loop and
  one that holds the GIL in single C calls (``list.sort`` of a list sized at start-up so that
  one call takes ``--hold-ms``, as a cyclic GC pass of a big heap does), then sleeps as long.
- Receiver: on SocketCAN ``candump -L`` (a process of its own, kernel timestamps); on the
  in-process virtual bus a bus object of its own in this process (python-can's virtual bus
  stamps a frame when it is sent, so the receiver's own scheduling does not shift the stamps).
"""

from __future__ import annotations

import argparse
import itertools
import json
import random
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Self

import can

from dbc.lap_contract import HEARTBEAT_TIMEOUT_S
from hil_bridge.client import SyncEcuClient
from hil_bridge.heartbeat import HB_TOOL_ID, heartbeat_frames

PERIOD_S = 0.1


class GilHog:
    """Threads that keep the GIL busy: a pure-Python spinner and long single C calls."""

    def __init__(self, hold_s: float) -> None:
        self._stop = threading.Event()
        self.hold_s = hold_s
        self.data = self._calibrate(hold_s)
        self.hold_measured_s: list[float] = []
        self._threads = [
            threading.Thread(target=self._spin, daemon=True),
            threading.Thread(target=self._hold, daemon=True),
        ]

    @staticmethod
    def _calibrate(hold_s: float) -> list[float]:
        n = 20_000
        while True:
            data = [random.random() for _ in range(n)]
            t0 = time.perf_counter()
            sorted(data)
            took = time.perf_counter() - t0
            if took >= hold_s / 4 or n > 50_000_000:
                return [random.random() for _ in range(int(n * hold_s / max(took, 1e-6)))]
            n *= 4

    def _spin(self) -> None:
        x = 0
        while not self._stop.is_set():
            for _ in range(10_000):
                x += 1

    def _hold(self) -> None:
        while not self._stop.is_set():
            t0 = time.perf_counter()
            sorted(self.data)  # one C call: holds the GIL throughout
            self.hold_measured_s.append(time.perf_counter() - t0)
            self._stop.wait(self.hold_s)

    def __enter__(self) -> Self:
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for t in self._threads:
            t.join()


class CandumpReceiver:
    """candump -L on the channel, HB_TOOL only: (kernel time, counter) of every frame."""

    def __init__(self, channel: str) -> None:
        if shutil.which("candump") is None:
            sys.exit("bench_heartbeat: candump (can-utils) not found")
        self._file = tempfile.NamedTemporaryFile("w+", suffix=".log")  # noqa: SIM115 - closed in stop()
        self._popen = subprocess.Popen(
            ["candump", "-L", f"{channel},{HB_TOOL_ID:03X}:7FF"],
            stdout=self._file, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
        )
        time.sleep(1.0)  # candump gives no sign that its socket is bound

    def stop(self) -> list[tuple[float, int]]:
        self._popen.terminate()
        self._popen.wait(10)
        self._file.seek(0)
        out = []
        for line in self._file:
            parts = line.split()
            if len(parts) >= 3 and parts[2].startswith(f"{HB_TOOL_ID:03X}#"):
                data = bytes.fromhex(parts[2].split("#")[1])
                out.append((float(parts[0].strip("()")), data[1] & 0x0F))
        self._file.close()
        return out


class VirtualReceiver:
    """A bus object of its own on the virtual channel: (send time, counter) of every HB_TOOL."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self._seen: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None and msg.arbitration_id == HB_TOOL_ID:
                self._seen.append((msg.timestamp, msg.data[1] & 0x0F))

    def stop(self) -> list[tuple[float, int]]:
        self._stop.set()
        self._thread.join()
        self.bus.shutdown()
        return self._seen


def summarise(seen: list[tuple[float, int]]) -> dict:
    stamps = [t for t, _ in seen]
    gaps = sorted(b - a for a, b in itertools.pairwise(stamps))
    steps = [(b - a) % 16 for (_, a), (_, b) in itertools.pairwise(seen)]
    if not gaps:
        return {"frames": len(seen)}
    p99 = gaps[min(len(gaps) - 1, round(0.99 * (len(gaps) - 1)))]
    return {
        "frames": len(seen),
        "gap_max_ms": round(gaps[-1] * 1e3, 1),
        "gap_p99_ms": round(p99 * 1e3, 1),
        "gap_median_ms": round(statistics.median(gaps) * 1e3, 1),
        "gaps_over_ecu_timeout": sum(g > HEARTBEAT_TIMEOUT_S for g in gaps),
        "counter_steps_not_one": sum(s != 1 for s in steps),
    }


def run_one(interface: str, channel: str, way: str, load: str, seconds: float,
            hold_s: float) -> dict:
    if interface == "socketcan":
        receiver: CandumpReceiver | VirtualReceiver = CandumpReceiver(channel)
        bus = can.Bus(interface="socketcan", channel=channel)
    else:
        channel = f"hb-bench-{uuid.uuid4().hex[:8]}-virtual"
        receiver = VirtualReceiver(channel)
        bus = can.Bus(interface="virtual", channel=channel)
    hog = GilHog(hold_s) if load == "gil-hog" else None
    task = None
    client = None
    withheld: dict[str, int] = {}
    try:
        if way == "python-can-task":
            task = bus.send_periodic(heartbeat_frames(), PERIOD_S)
        else:
            client = SyncEcuClient(bus, heartbeat=way).start()
            assert client.health.heartbeat == ("kernel-bcm" if way == "kernel" else "thread")
        if hog is not None:
            with hog:
                time.sleep(seconds)
        else:
            time.sleep(seconds)
        if client is not None:  # beats not sent because the loop was stuck > LOOP_STALE_S
            beat = client.client._heartbeat
            withheld = {"beats_withheld_loop_stuck": client.health.heartbeats_skipped,
                        "lease_restarts": getattr(beat, "restarts", 0)}
    finally:
        if task is not None:
            task.stop()
        if client is not None:
            client.close()
        bus.shutdown()
    result = {"way": way, "load": load, "seconds": seconds, **summarise(receiver.stop()),
              **withheld}
    if hog is not None and hog.hold_measured_s:
        result["gil_hold_ms_median"] = round(statistics.median(hog.hold_measured_s) * 1e3, 1)
        result["gil_hold_ms_max"] = round(max(hog.hold_measured_s) * 1e3, 1)
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--interface", default="virtual", choices=("virtual", "socketcan"))
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--hold-ms", type=float, default=150.0)
    ap.add_argument("--ways", default=None, help="comma-separated (default: all for the bus)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.out is not None and not args.out.parent.is_dir():
        ap.error(f"--out: directory {args.out.parent} does not exist")
    default_ways = "thread,kernel" if args.interface == "socketcan" else "thread,python-can-task"
    ways = (args.ways or default_ways).split(",")
    rows = []
    for load in ("idle", "gil-hog"):
        for way in ways:
            row = run_one(args.interface, args.channel, way, load, args.seconds,
                          args.hold_ms / 1e3)
            print(json.dumps(row), flush=True)
            rows.append(row)
    result = {
        "benchmark": "heartbeat-gaps", "interface": args.interface, "period_ms": PERIOD_S * 1e3,
        "ecu_timeout_ms": HEARTBEAT_TIMEOUT_S * 1e3, "hold_ms": args.hold_ms,
        "command": "python -m hil_bridge.bench_heartbeat " + " ".join(argv or sys.argv[1:]),
        "rows": rows,
    }
    if args.out is not None:
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
