"""The guest's timing, measured once at the start of a VM test session; every limit the VM
tests use is derived from it (imported by conftest.py and the test modules).

The emulated guest runs Python ~12x slower than the host on an idle machine, and far slower
when other jobs load the host (a CI run took 427 s instead of 130 s). Timeouts are therefore
not guessed: the first use runs a calibration, and the limits are derived from what it saw.
"""

from __future__ import annotations

import functools
import os
import socket
import time
from dataclasses import dataclass


@dataclass(frozen=True)
class GuestTiming:
    """What the calibration measured, and the limits derived from it.

    ``speed_factor``: the calibration workload's time here over its time on an idle guest
    (CALIBRATION_IDLE_GUEST_S), floored at 1: how much slower than "normal" this run is.
    ``stall_s``: the longest time a 10 ms sleep overslept during the calibration (how long this
    guest leaves a runnable Python thread unscheduled).
    """

    workload_s: float
    speed_factor: float
    stall_s: float
    #: seconds from launching pytest's Python (run_vm.sh stamps it) to the calibration: what a
    #: Python start-up with imports costs here (9p file system, no bytecode); None if unknown
    startup_s: float | None = None

    def hang_guard(self, seconds: float) -> float:
        """A limit that only ends a hung test: ``seconds`` on an idle guest, scaled by the
        measured slowdown and doubled for load that comes up later in the run."""
        return seconds * 2.0 * self.speed_factor

    def start_up_guard(self, seconds: float) -> float:
        """A limit for starting a child Python: as :meth:`hang_guard`, and at least 4x the
        start-up this session's own Python took (imports dominate, and over 9p on a loaded
        host they took minutes where an idle guest needs ~13 s)."""
        measured = 4.0 * self.startup_s if self.startup_s is not None else 0.0
        return max(self.hang_guard(seconds), measured)

    def tolerance(self, floor: float) -> float:
        """A limit that the product's own timing must meet (heartbeat gaps, acknowledgements):
        ``floor``, or 10x the longest stall measured, whichever is longer."""
        return max(floor, 10.0 * self.stall_s)


#: A fixed pure-Python workload (the guest's speed for the code under test) ...
CALIBRATION_LOOPS = 200_000
#: ... and what it takes on an idle guest: 12x (docs/vcan.md) the host's best of 0.021 s
#: (measured in a loaded guest: 0.169 s best of three, so the guest's speed is not overstated).
CALIBRATION_IDLE_GUEST_S = 0.25
_CALIBRATION_SLEEPS = 100


def _calibration_workload() -> float:
    t0 = time.perf_counter()
    acc = 0
    for i in range(CALIBRATION_LOOPS):
        acc += (i * 7) % 13
    return time.perf_counter() - t0


def measure_guest_timing() -> GuestTiming:
    """Time the workload (median of three), the worst oversleep of 10 ms sleeps (the guest's
    scheduling stalls) for about a second, and how long this Python took to get here."""
    launched = os.environ.get("VCAN_PYTHON_LAUNCHED")
    startup = time.time() - float(launched) if launched else None
    workload = sorted(_calibration_workload() for _ in range(3))[1]
    stall = 0.0
    for _ in range(_CALIBRATION_SLEEPS):
        t0 = time.monotonic()
        time.sleep(0.01)
        stall = max(stall, time.monotonic() - t0 - 0.01)
    return GuestTiming(workload, max(1.0, workload / CALIBRATION_IDLE_GUEST_S), stall, startup)


def _socketcan_usable() -> bool:
    channel = os.environ.get("VCAN_CHANNEL", "vcan0")
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as probe:
            probe.bind((channel,))
    except (OSError, AttributeError):
        return False
    return True


@functools.cache
def guest_timing() -> GuestTiming:
    """The calibration, run once per session on first use. On a machine without SocketCAN the
    tests are skipped: no calibration, the idle guest's figures."""
    if not _socketcan_usable():
        return GuestTiming(CALIBRATION_IDLE_GUEST_S, 1.0, 0.0)
    return measure_guest_timing()


def child_start_timeout() -> float:
    """A child Python in the guest needs seconds just to import python-can (numpy+cantools:
    ~13 s on an idle guest)."""
    return guest_timing().start_up_guard(45.0)


def stop_timeout() -> float:
    return guest_timing().hang_guard(5.0)
