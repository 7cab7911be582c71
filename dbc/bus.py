"""Opening a python-can bus for either end of the protocol, with errors a user can act on.

SocketCAN sockets get a large receive buffer: the kernel default (~212 kB, about 270 frames at
100 Hz × 3 telemetry frames) overflows within a second when the process is not scheduled; on the
car PC raise ``net.core.rmem_max`` to allow it without root.
"""

from __future__ import annotations

import errno
import socket

import can

from dbc.errors import HilTunerError

SOCKETCAN_RCVBUF = 8 * 1024 * 1024


class BusError(HilTunerError):
    """The bus cannot be opened; the message says why and what to do."""


def _enlarge_receive_buffer(bus: can.BusABC) -> None:
    sock = getattr(bus, "socket", None)
    if sock is None:
        return
    for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, SOCKETCAN_RCVBUF)
            return
        except OSError:
            continue  # SO_RCVBUFFORCE needs CAP_NET_ADMIN; SO_RCVBUF is capped by rmem_max


def open_bus(interface: str, channel: str, bitrate: int | None = None,
             **kwargs: object) -> can.BusABC:
    """A python-can bus, or :class:`BusError` with a message that says why not."""
    if bitrate:
        kwargs["bitrate"] = bitrate
    try:
        bus = can.Bus(interface=interface, channel=channel, **kwargs)
        if interface == "socketcan":
            _enlarge_receive_buffer(bus)
        return bus
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT and interface == "socketcan":
            raise BusError(
                f"cannot open socketcan:{channel}: this kernel has no SocketCAN support "
                "(CONFIG_CAN is not set); use --interface virtual, or run inside the vcan VM "
                "(tests/vcan/run_vm.sh, see docs/vcan.md)"
            ) from None
        raise BusError(f"cannot open {interface}:{channel}: {exc.strerror or exc}") from None
    except (can.CanError, ValueError, ImportError) as exc:
        raise BusError(f"cannot open {interface}:{channel}: {exc}") from None
