"""Work the console keeps off its UI event loop: the ECU client, and the model fit.

Textual renders on its event loop, and one screen update with live plots can take tens of
milliseconds (more on a loaded machine). The ECU drops to its safe set when the tool's
heartbeat is late by 200 ms, so the client must never wait for a render: it runs on an event
loop of its own in a background thread (:class:`BackgroundClient`), like
:class:`hil_bridge.client.SyncEcuClient`, but awaitable from the UI's loop. Abort still goes
straight out from the caller's thread (``EcuClient.abort_now`` is thread-safe).

The session's SQLite connection belongs to the UI thread, while a model fit takes seconds of
GIL-holding Python: :class:`PrecomputedProposer` fits in a worker process and hands the result
to ``Session.propose`` on the UI thread.
"""

from __future__ import annotations

import asyncio
import hashlib
import os
import threading
from collections.abc import Callable, Coroutine
from concurrent.futures import Future, ProcessPoolExecutor
from functools import partial
from multiprocessing import get_context
from typing import Any, TypeVar

import numpy as np

from dbc import AbortReason
from tuner.proposal import Proposal

T = TypeVar("T")

#: Longest the UI thread waits for the client's loop to take a log hand-over (it takes ~ms).
_HANDOVER_TIMEOUT_S = 2.0


class BackgroundClient:
    """An :class:`~hil_bridge.client.EcuClient` on its own loop thread, awaitable from another
    loop. Offers what :mod:`hil_bridge.stage2` and the console use: ``write_params``,
    ``run_lap``, ``abort``, ``log``, ``health``, ``confirmed``. ``on_sample`` callbacks of
    ``run_lap`` run in the client's thread. Cancelling an awaiting ``run_lap`` cancels the lap
    (the client then aborts it with reason SHUTDOWN)."""

    def __init__(self, bus: Any, **client_kwargs: Any) -> None:
        from hil_bridge.client import EcuClient

        self.client = EcuClient(bus, **client_kwargs)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="hil-console-ecu",
                                        daemon=True)
        self._thread.start()
        self._closed = False

    def _on_loop(self, coro: Coroutine[Any, Any, T]) -> asyncio.Future[T]:
        return asyncio.wrap_future(asyncio.run_coroutine_threadsafe(coro, self._loop))

    async def start(self) -> None:
        await self._on_loop(self.client.start())

    async def close(self) -> None:
        """Close the client (aborting a running lap) and stop its thread. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            await self._on_loop(self.client.close())
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            await asyncio.to_thread(self._thread.join, 5.0)
            self._loop.close()

    async def write_params(self, theta_normalised: Any) -> Any:
        return await self._on_loop(self.client.write_params(theta_normalised))

    async def run_lap(self, **kwargs: Any) -> Any:
        return await self._on_loop(self.client.run_lap(**kwargs))

    def abort_now(self, reason: int = AbortReason.OPERATOR) -> None:
        """LAP_CMD ABORT on the bus before this returns, from the calling thread."""
        self.client.abort_now(reason)

    async def abort(self, reason: int = AbortReason.OPERATOR) -> None:
        self.abort_now(reason)

    @property
    def log(self) -> Any:
        return self.client.log

    @log.setter
    def log(self, writer: Any) -> None:
        """Swap the MCAP log between two frames of the client's loop, so that a log closed right
        after the swap (``stage2.detach_lap_log``) is never written to again."""

        async def swap() -> None:
            self.client.log = writer

        if self._closed or not self._thread.is_alive():
            self.client.log = writer
            return
        asyncio.run_coroutine_threadsafe(swap(), self._loop).result(_HANDOVER_TIMEOUT_S)

    @property
    def health(self) -> Any:
        return self.client.health

    @property
    def confirmed(self) -> Any:
        return self.client.confirmed


class PrecomputedProposer:
    """Fits the model in a worker *process* while ``Session.propose`` runs on the UI thread.

    A process, not a thread: a GP fit is seconds of Python (botorch, gpytorch) that would hold
    the GIL against the client's heartbeat thread — measured gaps of 0.3 s, enough for the ECU
    to drop to its safe set. :meth:`prepare` computes the proposal for the data and seed the
    session will use; the session then calls this object as its proposer and gets that result.
    If the session asks with other data or another seed, it is computed afresh (in-process):
    never a stale proposal.
    """

    def __init__(self, compute: Callable[..., Any] | None = None) -> None:
        self._compute = compute or _propose_next
        self._ready: tuple[str, Any] | None = None
        self._pool: ProcessPoolExecutor | None = None
        self._warm: Future[None] | None = None

    def warm_up(self) -> None:
        """Start the worker process and run two tiny fits in it, ahead of need.

        The first fit in a fresh process (imports, JIT) stalled the *console's* process for
        0.15–0.25 s on the test machines, enough to drop the car's heartbeat; warm fits did not
        (< 5 ms). So the console opens the bus only after :meth:`ready`.
        """
        if self._pool is not None:
            return
        saved = {k: os.environ.get(k) for k in _ONE_THREAD_ENV}
        os.environ.update(_ONE_THREAD_ENV)  # inherited by the spawned worker only
        try:
            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn"),
                                             initializer=_worker_init)
            self._warm = self._pool.submit(_warm_up_fits)  # starts the process now
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    async def ready(self, timeout: float) -> None:
        """Wait for :meth:`warm_up` to finish; TimeoutError / the worker's error otherwise."""
        self.warm_up()
        assert self._warm is not None
        await asyncio.wait_for(asyncio.wrap_future(self._warm), timeout)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    @staticmethod
    def _key(X_lf: Any, Y_lf: Any, X_hf: Any, Y_hf: Any, **kwargs: Any) -> str:
        h = hashlib.sha256()
        for a in (X_lf, Y_lf, X_hf, Y_hf):
            h.update(np.ascontiguousarray(a, dtype=float).tobytes())
            h.update(b"|")
        h.update(repr(sorted(kwargs.items())).encode())
        return h.hexdigest()

    async def prepare(self, X_lf: Any, Y_lf: Any, X_hf: Any, Y_hf: Any, **kwargs: Any) -> None:
        self.warm_up()
        job = partial(self._compute, X_lf, Y_lf, X_hf, Y_hf, **kwargs)
        result = await asyncio.get_running_loop().run_in_executor(self._pool, job)
        self._ready = (self._key(X_lf, Y_lf, X_hf, Y_hf, **kwargs), result)

    def __call__(self, X_lf: Any, Y_lf: Any, X_hf: Any, Y_hf: Any, **kwargs: Any) -> Any:
        ready, self._ready = self._ready, None
        if ready is not None and ready[0] == self._key(X_lf, Y_lf, X_hf, Y_hf, **kwargs):
            return ready[1]
        return self._compute(X_lf, Y_lf, X_hf, Y_hf, **kwargs)


#: BLAS/OpenMP pools spin on idle cores; one thread each keeps the fit to one core.
_ONE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: The fit yields the CPU to the console and the bus I/O (a late heartbeat drops the car's set).
_WORKER_NICENESS = 10


def _worker_init() -> None:
    os.nice(_WORKER_NICENESS)


def _warm_up_fits() -> None:
    """One LF-only and one multi-fidelity proposal on a tiny synthetic problem."""
    rng = np.random.default_rng(0)
    X = rng.random((8, 6))
    Y = X.sum(axis=1)
    _propose_next(X, Y, np.zeros((0, 6)), np.zeros(0), kind="ar1", acquisition="logei", seed=0)
    _propose_next(X[:6], Y[:6], X[6:], Y[6:], kind="ar1", acquisition="logei", seed=0)


def _propose_next(X_lf: Any, Y_lf: Any, X_hf: Any, Y_hf: Any, **kwargs: Any) -> Proposal:
    """The tuner's proposer, torch on one thread (the worker shares the machine with the car)."""
    import torch

    from tuner.propose import propose_next

    torch.set_num_threads(1)
    # a tuner.proposal.Proposal: plain fields, so that unpickling it in the console does not
    # import tuner.propose and torch (a second-long, GIL-holding import that stalled the heartbeat)
    return propose_next(X_lf, Y_lf, X_hf, Y_hf, **kwargs)
