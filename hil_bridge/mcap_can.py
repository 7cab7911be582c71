"""python-can file-format plugins for our MCAP logs, so ``can.LogReader("x.mcap")``,
``can.Logger("x.mcap")``, ``python -m can.logger -f x.mcap`` and ``python -m can.player x.mcap``
work on session logs.

pyproject.toml registers them under the entry-point groups ``can.io.message_reader`` and
``can.io.message_writer`` with the key ``.mcap`` (python-can 4.6 matches the lower-cased file
suffix, dot included, against the key). Both are thin adapters over :mod:`hil_bridge.mcap_log`,
so a file written by either side has the one channel format (``/can/raw``).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import can
from can.io.generic import MessageReader, SizedMessageWriter
from can.typechecking import StringPathLike

from hil_bridge.mcap_log import McapLogReader, McapLogWriter


class MCAPCanWriter(SizedMessageWriter):
    """A python-can listener that writes every received frame to an MCAP session log."""

    def __init__(self, file: StringPathLike, append: bool = False, **kwargs: Any) -> None:
        if append:
            raise ValueError("appending to an MCAP log is not supported; write a new file")
        if not isinstance(file, (str, bytes)) and not hasattr(file, "__fspath__"):
            raise TypeError("MCAPCanWriter needs a file name, not an open file object")
        options = {k: kwargs[k] for k in ("flush_interval_s", "chunk_size") if k in kwargs}
        self._log = McapLogWriter(file, **options)

    def on_message_received(self, msg: can.Message) -> None:
        self._log.log_frame(msg)

    def file_size(self) -> int:
        return self._log.file_size()

    def stop(self) -> None:
        self._log.close()


class MCAPCanReader(MessageReader):
    """Iterates the raw frames of an MCAP session log (a truncated log up to its last flush)."""

    def __init__(self, file: StringPathLike, **kwargs: Any) -> None:
        if not isinstance(file, (str, bytes)) and not hasattr(file, "__fspath__"):
            raise TypeError("MCAPCanReader needs a file name, not an open file object")
        self._log = McapLogReader(file)

    @property
    def report(self):
        """How much of the file the last iteration read (see :class:`SalvageReport`)."""
        return self._log.report

    def __iter__(self) -> Iterator[can.Message]:
        return self._log.frames()

    def stop(self) -> None:
        """Nothing to release: every iteration opens and closes the file itself."""
