"""Keep the tool's heartbeat on time in a Python process: no long GIL-holding GC pauses.

The ECU drops to its safe set when the tool's heartbeat (every 0.1 s) is missing for 0.2 s, and
the heartbeat is sent by a Python thread. A full cyclic-GC pass holds the GIL for as long as it
scans the heap: 0.11–0.14 s for the console's heap (Textual, Rich, cantools), 0.1 s with torch
imported, over 0.2 s in a long test process — one such pass and a lap is aborted with
HEARTBEAT_LOST (seen in CI). Freezing the heap before a lap keeps the passes during the lap to
the objects made since.
"""

from __future__ import annotations

import gc


def freeze_heap() -> None:
    """Move every object alive now out of the cyclic GC's reach (``gc.freeze``).

    Called after start-up and before each lap. Cost: cyclic garbage made before a freeze is
    never reclaimed (objects whose reference count drops to zero still are), a small leak per lap.
    """
    gc.freeze()
