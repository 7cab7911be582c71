"""What a lap is on the bus, as tool and ECU agree on it: the sample period and counter, the
telemetry messages of one sample, the deviation limits that make a lap fail (the one check of
them, :func:`limit_crossed`, and the one measure of how much of them a lap used,
:func:`limit_usage`), and the tool heartbeat the ECU supervises. Plain Python (no
cantools, no numpy), so the simulator core can use it; ``tests/test_dbc.py`` checks the
constants against the DBC's cycle times and comments.
"""

from __future__ import annotations

import math

#: Controller period, s: telemetry sample k is at k·DT (GenMsgCycleTime of TELEM_* = 10 ms).
DT = 0.01
#: The ECU's 16-bit sample counter wraps here (655 s of driving).
SAMPLE_COUNTER_MODULO = 65536
#: The telemetry messages of one sample, in sending order.
TRACKING, STEER, PROGRESS = "TELEM_TRACKING", "TELEM_STEER", "TELEM_PROGRESS"
TELEMETRY_MESSAGES: tuple[str, ...] = (TRACKING, STEER, PROGRESS)
#: A lap fails as soon as |e_y| exceeds this (m). The ECU enforces it and so does the bridge.
FAIL_E_Y = 3.0
#: A lap fails as soon as |e_ψ| exceeds this (rad, 6.9°), enforced like FAIL_E_Y: at 40 m/s a car
#: pointing 0.12 rad off the path drifts sideways at 4.8 m/s — it is sliding or weaving, and
#: leaves a 3 m corridor within a second. It makes an oscillating controller fail on a documented
#: criterion instead of finishing a lap that costs more than a failure.
FAIL_E_PSI = 0.12
#: The measured value each limit applies to, as :func:`limit_crossed` names it (the DBC signal
#: of TELEM_TRACKING), with its unit.
LIMIT_UNITS = {"e_y": "m", "e_psi": "rad"}
#: The ECU's default tool-heartbeat watchdog, s: no HB_TOOL for longer aborts an armed or
#: running lap and applies the safe set (DBC comment on node TOOL).
HEARTBEAT_TIMEOUT_S = 0.2


def limit_crossed(e_y: float, e_psi: float, fail_e_y: float = FAIL_E_Y,
                  fail_e_psi: float = FAIL_E_PSI) -> str | None:
    """Which deviation limit one measured sample is beyond: ``"e_y"`` (|e_y| > ``fail_e_y``,
    checked first), ``"e_psi"`` (|e_ψ| > ``fail_e_psi``), or None — the lap goes on.

    The one check of the failure rule, used by the simulated lap (and so the simulated ECU,
    which reports either as DEVIATION_LIMIT) and by the bridge's recorder, live and in replay.
    The simulator's numpy batch applies the same two comparisons to every car at once.
    A NaN is beyond no limit.
    """
    if abs(e_y) > fail_e_y:
        return "e_y"
    if abs(e_psi) > fail_e_psi:
        return "e_psi"
    return None


def limit_usage(max_abs_e_y: float, max_abs_e_psi: float | None = None,
                fail_e_y: float = FAIL_E_Y, fail_e_psi: float = FAIL_E_PSI) -> float:
    """The share of the deviation limits a lap used: the larger of its peak |e_y| / ``fail_e_y``
    and its peak |e_ψ| / ``fail_e_psi`` (1: at a limit, above: beyond it — which limit a lap
    fails on, it is the one it used most of).

    A peak |e_ψ| of None or NaN is unknown (a lap recorded before it was kept): the usage is then
    the |e_y| share alone (an unknown |e_y| peak, NaN, gives NaN). The one formula of what
    failure-aware proposals model (:func:`tuner.feasibility.feasibility_target`).
    """
    usage = max_abs_e_y / fail_e_y
    if max_abs_e_psi is not None and not math.isnan(max_abs_e_psi):
        usage = max(usage, max_abs_e_psi / fail_e_psi)
    return usage
