"""Fixtures shared by several test modules."""

from __future__ import annotations

import gc
import threading
import time
from collections.abc import Iterator

import pytest


@pytest.fixture(autouse=True)
def _frozen_heap() -> None:
    """Freeze what earlier tests left on the heap, as the lap drivers do in an application.

    One pytest process holds far more than any application (torch, Textual apps, hundreds of
    tests' leftovers), and a full GC pass over it held the GIL past the ECU's 0.2 s heartbeat
    watchdog. The apps freeze their own heap (tested with :func:`long_gc_passes`, whose heap is
    built after this freeze); this keeps a test's GC passes to what the test itself made.
    """
    gc.freeze()


@pytest.fixture
def long_gc_passes() -> Iterator[list[float]]:
    """A heap whose full collection holds the GIL longer than the ECU's 0.2 s heartbeat watchdog,
    and a full collection every 0.3 s from another thread while the test runs; yields the
    durations of those collections. Code that drives a lap must freeze the heap
    (:func:`hil_bridge.heap_freeze.freeze_heap`) or the car aborts the lap with HEARTBEAT_LOST."""
    junk: list[list[int]] = []
    pause = 0.0
    while pause < 0.3 and len(junk) < 20_000_000:
        junk.extend([i] for i in range(1_000_000))
        t0 = time.perf_counter()
        gc.collect()
        pause = time.perf_counter() - t0
    assert pause >= 0.3, "could not build a heap slow enough to collect"
    stop, passes = threading.Event(), []

    def collect_often() -> None:
        while not stop.wait(0.3):
            t0 = time.perf_counter()
            gc.collect()
            passes.append(time.perf_counter() - t0)

    collector = threading.Thread(target=collect_often, name="long-gc-passes")
    collector.start()
    try:
        yield passes
    finally:
        stop.set()
        collector.join()
        gc.unfreeze()
        del junk


def _bench_script(name: str):
    """bench/<name>.py as a module (bench/ holds scripts, not a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def emukit_compare():
    """bench/emukit_compare.py: its designs, cases and cache keys, for tests that check against
    or reuse them. Emukit itself is imported only inside its functions, so loading needs no
    Emukit."""
    return _bench_script("emukit_compare")


@pytest.fixture(scope="session")
def optimum_basins():
    """bench/optimum_basins.py: how near the LF sets come to the optima."""
    return _bench_script("optimum_basins")


@pytest.fixture(scope="session")
def few_hf_fits():
    """bench/few_hf_fits.py: AR1 on a study's LF set with its first 2–3 laps."""
    return _bench_script("few_hf_fits")
