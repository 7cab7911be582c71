"""The progress line writes to the stderr of the moment, and throttles when it is not a terminal."""

import io

from hil_bridge.progress import ProgressLine


def test_it_writes_to_the_current_stderr_not_the_one_at_import(monkeypatch):
    now = io.StringIO()
    monkeypatch.setattr("sys.stderr", now)  # e.g. pytest's capture, or a redirected CLI
    bar = ProgressLine(2, "stage 1")
    bar.update(2, "done")
    assert "stage 1 [" in now.getvalue() and "2/2" in now.getvalue()


def test_a_log_gets_a_line_every_two_seconds_and_the_last_one():
    out = io.StringIO()
    bar = ProgressLine(100, "x", stream=out)
    for i in range(1, 101):
        bar.update(i)
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("x [") and "1/100" in lines[0]
    assert "100/100" in lines[-1] and len(lines) == 2  # not a terminal: no line per update
