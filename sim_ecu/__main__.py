"""`python -m sim_ecu`: the simulated ECU on a CAN bus (same arguments as `hil-tune sim-ecu`)."""

import sys

# The ECU never writes MDF 4: keep python-can from importing asammdf and pandas (~1 s per start,
# ~12 s in the vcan VM; see hil_bridge/lazy_mdf.py, which sim_ecu may not import).
if "can" not in sys.modules:
    sys.modules.setdefault("asammdf", None)  # type: ignore[arg-type]

from sim_ecu.ecu_cli import main

sys.exit(main())
