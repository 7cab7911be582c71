"""Which CAN bus the bridge uses, and where that choice came from.

As python-can's own tools (``can.logger``, ``can.viewer``) do: ``--interface``/``--channel`` on
the command line win; otherwise python-can's configuration — the environment (``CAN_INTERFACE``,
``CAN_CHANNEL``, ``CAN_BITRATE``, ``CAN_CONFIG`` as JSON) and then its config file (``~/can.conf``,
``/etc/can.conf``, ``~/.can``, ``~/.canrc`` on Linux; section ``[default]``, keys ``interface``,
``channel``, ``bitrate``, …); with none of these, the embedded default (the simulated car on an
in-process virtual bus). The adapter is configured once, as engineers are used to.

Options the configuration holds beyond interface and channel (bitrate, fd, data_bitrate, …) reach
the adapter because python-can's ``can.Bus`` merges the same configuration itself.

Import-light: python-can only.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import can.util

COMMAND_LINE = "command line"
EMBEDDED = "embedded default"


@dataclass(frozen=True)
class BusChoice:
    """``interface`` None: the embedded simulated car."""

    interface: str | None
    channel: str | None
    source: str  # COMMAND_LINE, "environment (CAN_INTERFACE, …)", "python-can config <file>", EMBEDDED
    options: dict[str, Any] = field(default_factory=dict)  # bitrate etc. (informational)

    @property
    def embedded(self) -> bool:
        return self.interface is None

    def describe(self) -> str:
        if self.embedded:
            return f"embedded simulated car ({self.source})"
        return f"{self.interface}:{self.channel} (from {self.source})"


def _environment(env: Mapping[str, str]) -> dict[str, Any]:
    import json

    cfg: dict[str, Any] = {}
    raw = env.get("CAN_CONFIG")
    if raw:
        try:
            loaded = json.loads(raw)
        except ValueError as exc:
            raise ValueError(f"CAN_CONFIG is not JSON: {exc}") from None
        if isinstance(loaded, dict):
            cfg.update(loaded)
    for key, var in (("interface", "CAN_INTERFACE"), ("channel", "CAN_CHANNEL"),
                     ("bitrate", "CAN_BITRATE")):
        if env.get(var):
            cfg[key] = can.util.cast_from_string(env[var])
    if "bustype" in cfg and not cfg.get("interface"):
        cfg["interface"] = cfg.pop("bustype")
    return cfg


def _config_file() -> tuple[dict[str, Any], str | None]:
    """python-can's config file(s), merged as it merges them; and the last file that set
    something."""
    merged: dict[str, Any] = {}
    source = None
    for path in can.util.CONFIG_FILES:
        full = os.path.expanduser(path)
        if not os.path.isfile(full):
            continue
        cfg = can.util.load_file_config(full)
        if "bustype" in cfg and not cfg.get("interface"):
            cfg["interface"] = cfg.pop("bustype")
        if cfg:
            merged.update({k: can.util.cast_from_string(v) for k, v in cfg.items()})
            source = full
    return merged, source


def resolve_bus(interface: str | None = None, channel: str | None = None, *,
                env: Mapping[str, str] | None = None) -> BusChoice:
    """The bus to use (see the module doc). ``env`` defaults to ``os.environ``."""
    if interface is not None or channel is not None:
        return BusChoice(interface, channel, COMMAND_LINE)
    env = os.environ if env is None else env
    from_env = _environment(env)
    if from_env.get("interface"):
        names = [v for v in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG")
                 if env.get(v)]
        from_file, _ = _config_file()
        opts = {**from_file, **from_env}
        return BusChoice(str(opts.pop("interface")), _channel(opts.pop("channel", None)),
                         f"environment ({', '.join(names)})", opts)
    from_file, path = _config_file()
    if from_file.get("interface"):
        opts = {**from_file, **from_env}
        return BusChoice(str(opts.pop("interface")), _channel(opts.pop("channel", None)),
                         f"python-can config {path}", opts)
    return BusChoice(None, None, EMBEDDED)


def _channel(value: Any) -> str | None:
    return None if value is None else str(value)
