"""The CAN database of hil-tuner (``hil_tuner.dbc``) and the one codec over it.

Both ends of the bus (``sim_ecu.ecu`` and the bridge) use this package and nothing else to build
or read frames. Light on imports: cantools and python-can only, never torch.

- :mod:`dbc.database` — the loaded DBC, enums from its value tables, cycle times, bus load;
- :mod:`dbc.e2e` — the per-frame CRC and rolling counter (AUTOSAR E2E profile 2 style);
- :mod:`dbc.codec` — :class:`Codec`: encode by name with counter + CRC, decode with counted
  rejections (:class:`DecodeStats`);
- :mod:`dbc.param_set` — θ to frames, the ECU's reassembler, the set CRC for the ack.
"""

from dbc.codec import Codec, Decoded, DecodeStats, EncodeError
from dbc.database import (
    AbortReason,
    AckStatus,
    EcuMode,
    FaultCode,
    LapCommand,
    LapReason,
    LapState,
    NackReason,
    cycle_time_s,
    dbc_path,
    load_database,
)
from dbc.param_set import (
    PARAM_NAMES,
    AssembledSet,
    ParamSetAssembler,
    param_set_frames,
    quantise,
    set_crc,
)

__all__ = [
    "PARAM_NAMES",
    "AbortReason",
    "AckStatus",
    "AssembledSet",
    "Codec",
    "DecodeStats",
    "Decoded",
    "EcuMode",
    "EncodeError",
    "FaultCode",
    "LapCommand",
    "LapReason",
    "LapState",
    "NackReason",
    "ParamSetAssembler",
    "cycle_time_s",
    "dbc_path",
    "load_database",
    "param_set_frames",
    "quantise",
    "set_crc",
]
