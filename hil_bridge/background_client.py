"""The ECU client on an event loop of its own, for applications whose loop does other work.

The console renders on Textual's event loop (one screen update with live plots can take tens
of milliseconds, more on a loaded machine), and the headless demo's loop writes the session
(SQLite commits synced to disk) between laps. The ECU drops to its safe set when the tool's
heartbeat is late by 200 ms, and the heartbeat stops when the client's loop is stuck for its
1 s lease, so the client must never wait for a render or a disk: it runs on an event loop of
its own in a background thread (:class:`BackgroundClient`). It is
:class:`hil_bridge.client.SyncEcuClient` made awaitable from the application's loop (both run
on a :class:`~hil_bridge.client.ClientLoopThread`). Abort still goes straight out from the
caller's thread (``EcuClient.abort_now`` is thread-safe).

The model fit runs in a worker process: :class:`hil_bridge.proposer_process.PrecomputedProposer`.
"""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine
from typing import Any, TypeVar

from dbc import AbortReason

T = TypeVar("T")

#: Longest the application's thread waits for the client's loop to take a log hand-over (~ms).
_HANDOVER_TIMEOUT_S = 2.0


class BackgroundClient:
    """An :class:`~hil_bridge.client.EcuClient` on its own loop thread, awaitable from another
    loop. Offers what :mod:`hil_bridge.stage2`, the console and the demo use: ``write_params``,
    ``run_lap``, ``abort``, ``log``, ``health``, ``confirmed``. ``on_sample`` callbacks of
    ``run_lap`` run in the client's thread. Cancelling an awaiting ``run_lap`` cancels the lap
    (the client then aborts it with reason SHUTDOWN)."""

    def __init__(self, bus: Any, **client_kwargs: Any) -> None:
        from hil_bridge.client import ClientLoopThread, EcuClient

        self.client = EcuClient(bus, **client_kwargs)
        self._runner = ClientLoopThread()
        self._closed = False

    def _on_loop(self, coro: Coroutine[Any, Any, T]) -> asyncio.Future[T]:
        return asyncio.wrap_future(self._runner.submit(coro))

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
            await asyncio.to_thread(self._runner.stop)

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
        after the swap (``stage2.close_lap_log``) is never written to again."""

        async def swap() -> None:
            self.client.log = writer

        if self._closed or not self._runner.alive:
            self.client.log = writer
            return
        self._runner.submit(swap()).result(_HANDOVER_TIMEOUT_S)

    @property
    def health(self) -> Any:
        return self.client.health

    @property
    def confirmed(self) -> Any:
        return self.client.confirmed
