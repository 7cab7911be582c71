"""The operator console (Textual): ``hil-tune console``; :class:`ConsoleApp` for Pilot tests."""

from hil_bridge.console.app import ConsoleApp

__all__ = ["ConsoleApp"]
