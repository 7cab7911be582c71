"""Bridge benchmark on the host's python-can virtual bus: throughput, latency, abort latency.

- ``max_rate_hz_zero_loss``: a raw sender (its own bus object and thread) streams pre-encoded
  telemetry frames (the three TELEM_* messages in turn) at stepped rates; the highest rate at
  which the client decoded every frame with no E2E counter gap, the sender achieved ≥ 95 % of
  the rate, and the client kept pace: it had handled the last frame within 50 ms of its send
  (no backlog growing over the step).
- ``latency_p50_ms`` / ``latency_p99_ms``: frame send (virtual-bus timestamp) → handled on the
  client's event loop, at ``latency_rate_hz``.
- ``abort_latency_ms``: ``EcuClient.abort()`` call → the ABORT frame received by an independent
  bus object, during laps of the embedded simulated car (median of several; max reported too).

Targets: ≥ 2 kHz zero loss, p99 ≤ 2 ms, abort ≤ 20 ms. Wired to ``hil-tune bench bridge``.
"""

from __future__ import annotations

import asyncio
import threading
import time
import uuid
from typing import Any

import can
import numpy as np

from dbc import Codec
from hil_bridge.client import EcuClient
from hil_bridge.simulated_car import embedded_car

RATES_HZ = (1_000, 2_000, 5_000, 10_000, 20_000, 40_000)
STEP_S = 0.5
LATENCY_RATE_HZ = 1_000
LATENCY_S = 1.0
LATENCY_ROUNDS = 5  # p99 of one second is one hiccup's worth: quote the median of rounds
ABORT_REPEATS = 5
THETA = (0.5, 0.1, 0.5, 0.5, 0.3, 0.05)  # completes a test-vehicle lap


class _TimedClient(EcuClient):
    """The real client, recording send→handle latency of every frame it handles."""

    def __init__(self, bus: can.BusABC) -> None:
        super().__init__(bus)
        self.latencies: list[float] = []
        self.last_handled = 0.0

    def _on_frame(self, msg: can.Message) -> None:
        self.last_handled = now = time.time()
        self.latencies.append(now - msg.timestamp)
        super()._on_frame(msg)


def _telemetry_frames(n: int) -> list[can.Message]:
    codec = Codec()
    names = ("TELEM_TRACKING", "TELEM_STEER", "TELEM_PROGRESS")
    frames = []
    for i in range(n):
        k, name = (i // 3) & 0xFFFF, names[i % 3]
        if name == "TELEM_TRACKING":
            sig = {"sample_counter": k, "e_y": 0.1, "e_psi": 0.01}
        elif name == "TELEM_STEER":
            sig = {"sample_counter": k, "delta": 0.02}
        else:
            sig = {"sample_counter": k, "progress": 50.0, "speed": 30.0}
        frames.append(codec.encode(name, sig))
    return frames


def _send_paced(bus: can.BusABC, frames: list[can.Message], rate: float, slack: float = 0.002) -> float:
    """Send ``frames`` at ``rate`` per second (frames overdue after a late wake-up go at once);
    returns the achieved rate. It sleeps only when more than ``slack`` ahead: sleeps on a loaded
    machine overshoot by about a millisecond, so sleeping per frame would cap the rate at the
    sleep granularity rather than measure the receiver (frames then go in short bursts)."""
    t0 = time.perf_counter()
    for i, frame in enumerate(frames):
        due = t0 + i / rate
        now = time.perf_counter()
        if due - now > slack:
            time.sleep(due - now)  # never spin: a spinning sender holds the GIL for 5 ms slices
        bus.send(frame)
    elapsed = time.perf_counter() - t0
    return (len(frames) - 1) / elapsed if elapsed > 0 else float("inf")


async def _stream(rate: float, seconds: float, slack: float = 0.002) -> dict[str, Any]:
    channel = f"hil-bench-{uuid.uuid4().hex[:10]}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    try:
        client = _TimedClient(rx)
        await client.start()
        warm_up = _telemetry_frames(30)  # first decodes and thread start-up are not the rate
        await asyncio.to_thread(_send_paced, tx, warm_up, 1000.0)
        await asyncio.sleep(0.1)
        client.codec = Codec()
        client.latencies.clear()
        frames = _telemetry_frames(int(rate * seconds))
        achieved = await asyncio.to_thread(_send_paced, tx, frames, rate, slack)
        last_sent = time.time()
        deadline = time.monotonic() + 2.0
        while client.codec.stats.decoded < len(frames) and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        drain_ms = (client.last_handled - last_sent) * 1e3
        stats = client.codec.stats
        lat = np.array(client.latencies) * 1e3
        await client.close()
    finally:
        tx.shutdown()
        rx.shutdown()
    received = stats.decoded
    return {
        "rate_hz": rate,
        "achieved_hz": round(achieved, 1),
        "sent": len(frames),
        "received": received,
        "lost_frames": stats.lost_frames,
        "drain_ms": round(drain_ms, 3),
        "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
        "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
    }


def _sustained(step: dict[str, Any]) -> bool:
    return (
        step["received"] == step["sent"]
        and step["lost_frames"] == 0
        and step["achieved_hz"] >= 0.95 * step["rate_hz"]
        and step["drain_ms"] <= 50.0
    )


async def _abort_latencies(repeats: int) -> list[float]:
    out: list[float] = []
    with embedded_car(time_scale=5.0) as car:
        sniffer = can.Bus(interface="virtual", channel=car.channel)
        seen: list[float] = []
        stop = threading.Event()

        def sniff() -> None:
            while not stop.is_set():
                msg = sniffer.recv(0.05)
                if msg is not None and msg.arbitration_id == 0x100 and msg.data[1] >> 4 == 3:
                    seen.append(time.monotonic())

        thread = threading.Thread(target=sniff, daemon=True)
        thread.start()
        try:
            async with EcuClient(car.bus) as client:
                for _ in range(repeats):
                    await client.write_params(THETA)
                    lap = asyncio.create_task(client.run_lap())
                    await asyncio.sleep(0.2)
                    n_seen = len(seen)
                    t_call = time.monotonic()
                    await client.abort()
                    await lap
                    for _ in range(100):
                        if len(seen) > n_seen:
                            break
                        await asyncio.sleep(0.005)
                    out.append((seen[n_seen] - t_call) * 1e3)
        finally:
            stop.set()
            thread.join()
            sniffer.shutdown()
    return out


async def _bench() -> dict[str, Any]:
    steps = []
    best = 0.0
    for rate in RATES_HZ:
        step = await _stream(rate, STEP_S)
        step["sustained"] = _sustained(step)
        steps.append(step)
        if not step["sustained"]:
            break
        best = rate
    rounds = [await _stream(LATENCY_RATE_HZ, LATENCY_S, slack=0.0)  # one frame at a time
              for _ in range(LATENCY_ROUNDS)]
    aborts = await _abort_latencies(ABORT_REPEATS)
    return {
        "max_rate_hz_zero_loss": best,
        "latency_p50_ms": round(float(np.median([r["latency_p50_ms"] for r in rounds])), 3),
        "latency_p99_ms": round(float(np.median([r["latency_p99_ms"] for r in rounds])), 3),
        "latency_p99_ms_per_round": [round(r["latency_p99_ms"], 3) for r in rounds],
        "latency_rate_hz": LATENCY_RATE_HZ,
        "abort_latency_ms": round(float(np.median(aborts)), 3),
        "abort_latency_max_ms": round(max(aborts), 3),
        "targets": {"max_rate_hz_zero_loss": 2000, "latency_p99_ms": 2.0, "abort_latency_ms": 20.0},
        "steps": steps,
        "bus": "python-can virtual (in-process)",
    }


def run_bridge_bench() -> dict[str, Any]:
    """Run the bridge benchmark (about 10 s) and return its results (see module doc)."""
    return asyncio.run(_bench())


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(run_bridge_bench(), indent=2))
