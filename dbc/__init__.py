"""The contract between the tool and the car: the CAN database (``hil_tuner.dbc``), the one
codec over it, and everything both ends share.

Both ends of the bus (``sim_ecu.ecu`` and the bridge) use this package and nothing else to build
or read frames. Light on imports: cantools and python-can only, never torch — and the modules
that hold plain facts import neither, so the simulator core and the tuner can use them:

- :mod:`dbc.theta` — the θ table, its physical map and validation, the safe set (numpy only);
- :mod:`dbc.lap_contract` — sample period, telemetry messages, failure threshold, heartbeat
  timeout (no imports);
- :mod:`dbc.errors` — :class:`HilTunerError`, the project's root exception (no imports);
- :mod:`dbc.database` — the loaded DBC, enums from its value tables, cycle times, bus load;
- :mod:`dbc.e2e` — the per-frame CRC and rolling counter (AUTOSAR E2E profile 2 style);
- :mod:`dbc.codec` — :class:`Codec`: encode by name with counter + CRC, decode with counted
  rejections (:class:`DecodeStats`);
- :mod:`dbc.param_set` — θ to frames, the set reassembler, the set CRC for the ack;
- :mod:`dbc.bus` — opening a python-can bus, :class:`BusError`;
- :mod:`dbc.argtypes` — argparse number types for both ends' command lines.

The names below are loaded on first use (PEP 562), so ``import dbc.theta`` does not load
cantools.
"""

from __future__ import annotations

import importlib

_EXPORTS: dict[str, str] = {
    **dict.fromkeys(("Codec", "Decoded", "DecodeStats", "EncodeError"), "dbc.codec"),
    **dict.fromkeys(
        ("AbortReason", "AckStatus", "EcuMode", "FaultCode", "LapCommand", "LapReason",
         "LapState", "NackReason", "cycle_time_s", "dbc_path", "load_database"),
        "dbc.database"),
    **dict.fromkeys(
        ("AssembledSet", "ParamSetAssembler", "param_set_frames", "quantise", "set_crc"),
        "dbc.param_set"),
}

__all__ = list(_EXPORTS)


def __getattr__(name: str) -> object:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'dbc' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
