"""`python -m sim_ecu`: the simulated ECU on a CAN bus (same arguments as `hil-tune sim-ecu`)."""

import sys

from sim_ecu.ecu_cli import main

sys.exit(main())
