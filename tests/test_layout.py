"""The dependency direction of the layout, checked in fresh interpreters: on the test track there
is no simulator, the optimiser knows nothing of CAN, and the CAN side never loads torch."""

from __future__ import annotations

import subprocess
import sys

import pytest

#: The car path: everything the tool runs against a real ECU.
CAR_PATH = (
    "hil_bridge.client", "hil_bridge.recorder", "dbc.envelope", "hil_bridge.replay",
    "hil_bridge.mcap_log", "hil_bridge.stage2", "hil_bridge.cliargs", "hil_bridge.commands.lap",
    "hil_bridge.commands.console", "hil_bridge.commands.replay", "hil_bridge.commands.session",
    "hil_bridge.console.app", "hil_bridge.console.screens", "hil_bridge.console.widgets",
    "dbc.bus", "dbc.codec", "dbc.param_set", "dbc.xcp", "dbc.a2l", "hil_bridge.xcp_writer",
    "hil_bridge.mdf_log", "hil_bridge.dcm", "hil_bridge.can_config",
)


def loaded_after(imports: tuple[str, ...], watch: tuple[str, ...]) -> set[str]:
    """Which of the ``watch`` top-level packages a fresh interpreter holds after ``imports``."""
    code = (f"import importlib, sys\nfor m in {list(imports)!r}: importlib.import_module(m)\n"
            f"print(' '.join(w for w in {list(watch)!r} if w in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    return set(out.stdout.split())


def test_the_car_path_imports_no_simulator():
    assert loaded_after(CAR_PATH, ("sim_ecu",)) == set()


def test_the_watcher_sees_an_import():  # the check above can fail
    assert loaded_after(("hil_bridge.simulated_car",), ("sim_ecu",)) == {"sim_ecu"}


@pytest.mark.parametrize("module", ["tuner.session", "tuner.lf_dataset", "tuner.stage1"])
def test_the_tuner_imports_nothing_of_can(module):
    assert loaded_after((module,), ("can", "cantools", "sim_ecu", "hil_bridge")) == set()


@pytest.mark.parametrize("module", ["sim_ecu.lap", "dbc.theta", "dbc.lap_contract", "dbc.errors"])
def test_plain_facts_and_the_simulator_core_load_no_can_library(module):
    assert loaded_after((module,), ("can", "cantools", "torch")) == set()


def test_the_can_side_loads_no_torch():
    assert loaded_after(("sim_ecu.ecu", "hil_bridge.client", "hil_bridge.replay"), ("torch",)) == set()
