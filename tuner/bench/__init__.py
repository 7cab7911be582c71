"""Benchmarks of the tuner (proposal latency, sample efficiency); the CLI wires them in."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def single_threaded() -> Iterator[None]:
    """torch and the BLAS pools under scipy/numpy on one thread each, for the block.

    On a shared 2-core host OpenBLAS's idle-spinning worker makes each tiny scipy L-BFGS-B step
    ~9 ms instead of ~0.1 ms (measured: AR1's HF-stage fit 3.3 s → 0.39 s), so benchmarks would time
    thread contention, not the algorithms. threadpoolctl is optional (scikit-learn's helper), and
    lowering a running pool does not stop all of it: ``hil-tune`` also sets OPENBLAS_NUM_THREADS=1
    before numpy loads (hil_bridge/cli.py), which does.
    """
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - not installed: torch alone
        limits = contextlib.nullcontext()
    else:
        limits = threadpool_limits(limits=1)
    try:
        with limits:
            yield
    finally:
        torch.set_num_threads(threads)
