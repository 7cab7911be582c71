"""Fixtures for tests on real SocketCAN: the `vcan0` that tests/vcan/run_vm.sh makes in its VM.

Why these helpers: the product talks to the car through the kernel's CAN stack, so these tests
put independent processes on one bus (a simulated ECU, the bridge, can-utils) the way the car
will. The guest runs Python about 12x slower than the host, and much slower again when other jobs
load the host: every wait here is derived from a calibration at the start of the session
(:class:`GuestTiming`, printed in pytest's header), not guessed.

On a machine without SocketCAN every test here is skipped with the reason; inside the VM
(VCAN_REQUIRED=1, set by run_vm.sh) the same condition is an error, so a broken VM cannot pass.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest
from guest_timing import child_start_timeout, guest_timing, stop_timeout

REPO_ROOT = Path(__file__).resolve().parents[2]
VCAN_CHANNEL = os.environ.get("VCAN_CHANNEL", "vcan0")


def pytest_report_header(config: pytest.Config) -> str | None:
    if socketcan_unavailable_reason(VCAN_CHANNEL) is not None:
        return None
    t = guest_timing()
    startup = "unknown" if t.startup_s is None else f"{t.startup_s:.0f} s"
    return (f"guest timing: workload {t.workload_s:.3f} s (x{t.speed_factor:.2f} of an idle "
            f"guest), longest 10 ms-sleep stall {t.stall_s * 1e3:.0f} ms, pytest start-up "
            f"{startup}; child start limit {child_start_timeout():.0f} s")


def socketcan_unavailable_reason(channel: str) -> str | None:
    """Why SocketCAN on `channel` cannot be used here, or None when it can."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN support"
    try:
        probe = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as error:
        return f"the kernel has no SocketCAN ({error}); run tests/vcan/run_vm.sh"
    with probe:
        try:
            probe.bind((channel,))
        except OSError as error:
            return f"no CAN interface {channel!r} ({error}); run tests/vcan/run_vm.sh"
    return None


def _require(reason: str | None) -> None:
    """Skip on an ordinary machine; fail inside the VM, where SocketCAN must work."""
    if reason is None:
        return
    if os.environ.get("VCAN_REQUIRED") == "1":
        pytest.fail(f"SocketCAN required but unusable: {reason}", pytrace=False)
    pytest.skip(reason)


@pytest.fixture(scope="session", autouse=True)
def _socketcan_present() -> None:
    _require(socketcan_unavailable_reason(VCAN_CHANNEL))


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    """The SocketCAN interface the tests share (vcan0 unless VCAN_CHANNEL says otherwise)."""
    return VCAN_CHANNEL


@pytest.fixture
def open_bus(vcan_channel: str) -> Iterator[Callable[..., can.BusABC]]:
    """Factory for python-can socketcan buses on the test channel, all shut down afterwards."""
    buses: list[can.BusABC] = []

    def _open(**kwargs: object) -> can.BusABC:
        bus = can.Bus(interface="socketcan", channel=vcan_channel, **kwargs)
        buses.append(bus)
        return bus

    yield _open
    for bus in buses:
        bus.shutdown()


class ChildProcess:
    """A child process on the bus whose merged stdout/stderr is collected line by line.

    Why a reader thread: a child that fills an unread pipe blocks, and a test must be able to
    wait for a readiness line with a deadline instead of hanging.
    """

    def __init__(self, argv: list[str], env: dict[str, str] | None = None) -> None:
        self.argv = argv
        self._lines: list[str] = []
        self._changed = threading.Condition()
        self.popen = subprocess.Popen(
            argv,
            cwd=REPO_ROOT,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            with self._changed:
                self._lines.append(line.rstrip("\n"))
                self._changed.notify_all()
        with self._changed:
            self._changed.notify_all()

    @property
    def output(self) -> str:
        """Everything the child printed so far."""
        with self._changed:
            return "\n".join(self._lines)

    def wait_for_line(self, pattern: str, timeout: float | None = None) -> re.Match:
        """Wait until a line matches `pattern` (re.search); fail with the output otherwise.
        The default limit is :func:`child_start_timeout` (a child's start-up)."""
        timeout = child_start_timeout() if timeout is None else timeout
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout
        seen = 0
        with self._changed:
            while True:
                for line in self._lines[seen:]:
                    if match := regex.search(line):
                        return match
                seen = len(self._lines)
                if not self._reader.is_alive():
                    pytest.fail(
                        f"{self.argv} exited ({self.popen.poll()}) before printing "
                        f"/{pattern}/:\n{self.output}",
                        pytrace=False,
                    )
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    pytest.fail(
                        f"{self.argv} printed no /{pattern}/ within {timeout} s:\n{self.output}",
                        pytrace=False,
                    )
                self._changed.wait(min(remaining, 0.5))

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the child to exit by itself; its exit status."""
        timeout = child_start_timeout() if timeout is None else timeout
        try:
            status = self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{self.argv} still running after {timeout} s:\n{self.output}")
        self._reader.join(stop_timeout())
        return status

    def stop(self) -> int:
        """End the child (SIGTERM, then SIGKILL); its exit status."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(stop_timeout())
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(stop_timeout())
        self._reader.join(stop_timeout())
        return self.popen.returncode


def _python_spawner() -> Iterator[Callable[..., ChildProcess]]:
    """A factory of `python ARGS...` children that stops them all when the generator ends."""
    children: list[ChildProcess] = []

    def _spawn(*args: str, env: dict[str, str] | None = None) -> ChildProcess:
        child = ChildProcess([sys.executable, *args], env=env)
        children.append(child)
        return child

    yield _spawn
    for child in children:
        child.stop()


@pytest.fixture
def spawn_python() -> Iterator[Callable[..., ChildProcess]]:
    """Factory: run `python ARGS...` (this interpreter, repo root as cwd), stopped at teardown.

    E.g. spawn_python("-m", "sim_ecu", "--interface", "socketcan", "--channel", "vcan0").
    """
    yield from _python_spawner()


@pytest.fixture(scope="module")
def spawn_python_for_module() -> Iterator[Callable[..., ChildProcess]]:
    """Like `spawn_python`, but the children live until the test module ends: a child Python
    costs ~13 s of imports in the guest, so a module's tests share one (e.g. the ECU)."""
    yield from _python_spawner()


class CandumpCapture:
    """`candump -L` writing the channel's traffic to a file in candump's .log format.

    Why the sync frames: candump gives no sign when its socket is bound, so the capture counts
    as started only once a frame of SYNC_ID sent after launch shows up in the file. Sync lines
    are excluded from `frame_lines()`; read the file itself (e.g. can.LogReader) to see all.
    """

    SYNC_ID = 0x1FFFFFF0  # extended id, not used by the product's database

    def __init__(self, channel: str, path: Path, filters: tuple[str, ...]) -> None:
        self.path = path
        spec = channel
        if filters:
            spec = ",".join([channel, *filters, f"{self.SYNC_ID:08X}:DFFFFFFF"])
        self._file = path.open("w")
        self.popen = subprocess.Popen(
            ["stdbuf", "-oL", "candump", "-L", spec],
            stdin=subprocess.DEVNULL,
            stdout=self._file,
            stderr=subprocess.PIPE,
            text=True,
        )
        self._channel = channel

    def _lines(self) -> list[str]:
        return [line for line in self.path.read_text().splitlines() if line.strip()]

    def _is_sync(self, line: str) -> bool:
        fields = line.split()
        return len(fields) >= 3 and fields[2].split("#")[0] == f"{self.SYNC_ID:08X}"

    def wait_ready(self, timeout: float | None = None) -> None:
        """Send sync frames until candump has logged one: from then on nothing is missed."""
        timeout = guest_timing().hang_guard(10.0) if timeout is None else timeout
        deadline = time.monotonic() + timeout
        with can.Bus(interface="socketcan", channel=self._channel) as bus:
            while not any(self._is_sync(line) for line in self._lines()):
                if self.popen.poll() is not None:
                    pytest.fail(f"candump exited {self.popen.returncode}: {self._stderr()}")
                if time.monotonic() > deadline:
                    pytest.fail(f"candump logged no sync frame within {timeout} s")
                bus.send(can.Message(arbitration_id=self.SYNC_ID, is_extended_id=True))
                time.sleep(0.1)

    def sync(self, bus: can.BusABC, timeout: float | None = None) -> None:
        """Send a unique sync frame through `bus` and wait until candump has logged it.

        Frames from one socket arrive in order, so everything sent through `bus` before is
        in the file when this returns (whether it passed candump's filters or not).
        """
        timeout = guest_timing().hang_guard(10.0) if timeout is None else timeout
        nonce = os.urandom(8)
        marker = f"{self.SYNC_ID:08X}#{nonce.hex().upper()}"
        bus.send(can.Message(arbitration_id=self.SYNC_ID, data=nonce, is_extended_id=True))
        deadline = time.monotonic() + timeout
        while not any(line.split()[2:3] == [marker] for line in self._lines()):
            if time.monotonic() > deadline:
                pytest.fail(f"candump did not log the sync frame {marker} within {timeout} s")
            time.sleep(0.05)

    def frame_lines(self) -> list[str]:
        """The logged lines other than sync frames."""
        return [line for line in self._lines() if not self._is_sync(line)]

    def wait_for_frames(
        self, count: int, timeout: float | None = None
    ) -> list[str]:
        """Wait until at least `count` non-sync frames are logged; those lines."""
        timeout = guest_timing().hang_guard(10.0) if timeout is None else timeout
        deadline = time.monotonic() + timeout
        while len(lines := self.frame_lines()) < count:
            if time.monotonic() > deadline:
                pytest.fail(f"candump logged {len(lines)} of {count} frames in {timeout} s")
            time.sleep(0.05)
        return lines

    def _stderr(self) -> str:
        return self.popen.stderr.read() if self.popen.stderr else ""

    def stop(self) -> None:
        """End candump (it flushes on SIGINT like on Ctrl-C) and close the file."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)
            try:
                self.popen.wait(stop_timeout())
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(stop_timeout())
        if self.popen.stderr:
            self.popen.stderr.close()
        self._file.close()


class CanUtils:
    """The can-utils command-line tools on the test channel: independent clients for interop."""

    def __init__(self, channel: str, directory: Path) -> None:
        self.channel = channel
        self.directory = directory
        self._captures: list[CandumpCapture] = []

    def cansend(self, frame: str) -> None:
        """Send one frame in cansend's notation, e.g. '123#DEADBEEF' or '1F334455#R'."""
        result = subprocess.run(
            ["cansend", self.channel, frame],
            check=False,
            capture_output=True,
            text=True,
            timeout=guest_timing().hang_guard(15.0),
        )
        if result.returncode != 0:
            pytest.fail(f"cansend {self.channel} {frame} failed: {result.stderr.strip()}")

    def candump(self, *filters: str, name: str = "candump.log") -> CandumpCapture:
        """Start a `candump -L` capture (optional filters like '123:7FF'); ready on return."""
        capture = CandumpCapture(self.channel, self.directory / name, filters)
        self._captures.append(capture)
        capture.wait_ready()
        return capture

    def close(self) -> None:
        for capture in self._captures:
            capture.stop()


def _can_utils(channel: str, directory: Path) -> Iterator[CanUtils]:
    missing = [tool for tool in ("cansend", "candump", "stdbuf") if shutil.which(tool) is None]
    _require(f"can-utils missing: {', '.join(missing)}" if missing else None)
    tools = CanUtils(channel, directory)
    yield tools
    tools.close()


@pytest.fixture
def can_utils(vcan_channel: str, tmp_path: Path) -> Iterator[CanUtils]:
    """can-utils on the test channel, captures in the test's tmp dir, stopped afterwards."""
    yield from _can_utils(vcan_channel, tmp_path)


@pytest.fixture(scope="module")
def can_utils_for_module(
    vcan_channel: str, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[CanUtils]:
    """Like `can_utils`, for module-scoped fixtures (e.g. one lap that several tests check)."""
    yield from _can_utils(vcan_channel, tmp_path_factory.mktemp("can-utils"))
