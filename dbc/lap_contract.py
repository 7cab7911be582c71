"""What a lap is on the bus, as tool and ECU agree on it: the sample period and counter, the
telemetry messages of one sample, the deviation limit that makes a lap fail, and the tool
heartbeat the ECU supervises. Plain constants (no cantools), so the simulator core can use
them; ``tests/test_dbc.py`` checks them against the DBC's cycle times and comments.
"""

from __future__ import annotations

#: Controller period, s: telemetry sample k is at k·DT (GenMsgCycleTime of TELEM_* = 10 ms).
DT = 0.01
#: The ECU's 16-bit sample counter wraps here (655 s of driving).
SAMPLE_COUNTER_MODULO = 65536
#: The telemetry messages of one sample, in sending order.
TRACKING, STEER, PROGRESS = "TELEM_TRACKING", "TELEM_STEER", "TELEM_PROGRESS"
TELEMETRY_MESSAGES: tuple[str, ...] = (TRACKING, STEER, PROGRESS)
#: A lap fails as soon as |e_y| exceeds this (m). The ECU enforces it and so does the bridge.
FAIL_E_Y = 3.0
#: The ECU's default tool-heartbeat watchdog, s: no HB_TOOL for longer aborts an armed or
#: running lap and applies the safe set (DBC comment on node TOOL).
HEARTBEAT_TIMEOUT_S = 0.2
