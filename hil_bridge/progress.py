"""A plain progress line on stderr for long work (no dependency, safe when not a TTY)."""

from __future__ import annotations

import sys
import time


class ProgressLine:
    def __init__(self, total: int, label: str, stream=None) -> None:
        # sys.stderr looked up now, not bound at import: it may have been replaced since
        # (pytest's capture does that per test, and closes the old one)
        self.stream = stream = sys.stderr if stream is None else stream
        self.total, self.label = total, label
        self.t0 = time.monotonic()
        self.tty = getattr(stream, "isatty", lambda: False)()
        self._last = -1.0

    def update(self, done: int, note: str = "") -> None:
        now = time.monotonic()
        if not self.tty and done < self.total and now - self._last < 2.0:
            return  # a log, not a terminal: a line every 2 s at most
        self._last = now
        width = 24
        filled = int(width * done / max(self.total, 1))
        bar = "#" * filled + "-" * (width - filled)
        text = f"{self.label} [{bar}] {done}/{self.total} {now - self.t0:5.1f}s {note}"
        end = "\r" if self.tty and done < self.total else "\n"
        self.stream.write(text + end)
        self.stream.flush()
