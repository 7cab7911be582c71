"""Keep python-can from importing asammdf (and pandas) in processes that never touch MDF 4.

python-can's ``can.io.mf4`` imports asammdf at ``import can`` whenever asammdf is installed:
measured 1.0 s more per process on an idle host (``import sim_ecu.ecu`` 1.5 s instead of 0.46 s),
3.3 s on a loaded one, and the vcan VM runs Python about 12× slower. The command line and the
ECU process therefore *defer* it (:func:`defer_asammdf`, before anything imports ``can``), and
everything that writes or reads ``.mf4`` calls :func:`ensure_asammdf` first, which imports
asammdf and re-runs ``can.io.mf4`` so that python-can's MF4 reader and writer work as usual.

This module must not import ``can`` itself.
"""

from __future__ import annotations

import importlib
import sys


def defer_asammdf() -> None:
    """Before the first ``import can``: python-can then skips asammdf (no effect afterwards)."""
    if "can" not in sys.modules:
        sys.modules.setdefault("asammdf", None)  # type: ignore[arg-type]


def ensure_asammdf() -> None:
    """Make python-can's MF4 support available (a no-op unless :func:`defer_asammdf` ran)."""
    if "asammdf" in sys.modules and sys.modules["asammdf"] is None:
        del sys.modules["asammdf"]
        import can.io.mf4

        importlib.reload(can.io.mf4)  # its module globals now hold asammdf: old classes work too
