"""The model fit in a worker process, for the event loops that drive the car.

A GP fit is seconds of GIL-holding Python (botorch, gpytorch): in the process that sends the
tool heartbeat it delays the beats (measured gaps of 0.3 s; the ECU drops to its safe set
after 0.2 s), and on the event loop that drives the car it stops the loop outright. The
session's SQLite connection belongs to the caller's thread, so :class:`PrecomputedProposer`
fits in a worker process and hands the result to ``Session.propose`` on that thread. Used by
the console and the headless demo.
"""

from __future__ import annotations

import asyncio
import hashlib
import os
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from functools import partial
from multiprocessing import get_context
from typing import Any

import numpy as np

from tuner.proposal import Proposal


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


async def propose_off_loop(session: Any, proposer: PrecomputedProposer) -> Any:
    """The session's next proposal, fitted in the worker while the caller's loop runs on
    (a pending proposal is returned as it is)."""
    if not any(t.status == "pending" for t in session.trials()):
        req = session.proposal_request()
        await proposer.prepare(*req.data, **req.options)
    return session.propose()
