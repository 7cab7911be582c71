"""One root for every error the project raises on purpose, so a caller catches one class."""

from __future__ import annotations

import pytest

from dbc.a2l import A2lError
from dbc.bus import BusError
from dbc.codec import EncodeError
from dbc.envelope import EnvelopeError, EnvelopeSpecError
from dbc.errors import HilTunerError
from hil_bridge.client import AckTimeout, ClientStateError, NoConfirmedSet, ParamRejected
from hil_bridge.dcm import DcmError
from hil_bridge.errors import UserError
from hil_bridge.mcap_log import McapLogError
from hil_bridge.replay import ReplayError
from hil_bridge.xcp_writer import XcpWriteError
from sim_ecu.ecu import SimEcuError
from sim_ecu.xcp_slave import XcpError
from tuner.lf_dataset import LFDatasetError
from tuner.store import SessionError

ERRORS = (BusError, EncodeError, AckTimeout, ClientStateError, NoConfirmedSet, ParamRejected,
          EnvelopeError, EnvelopeSpecError, UserError, McapLogError, ReplayError, SimEcuError,
          LFDatasetError, SessionError, A2lError, DcmError, XcpWriteError, XcpError)


@pytest.mark.parametrize("cls", ERRORS, ids=lambda c: c.__name__)
def test_every_error_derives_from_the_root(cls):
    assert issubclass(cls, HilTunerError)


def test_waiting_for_the_ecu_in_vain_is_a_timeout():
    assert issubclass(AckTimeout, TimeoutError)


def test_a_bus_that_cannot_open_is_one_line_from_the_cli(capsys):
    from hil_bridge.cli import main

    code = main(["lap", "--theta", "0.3,0.1,0.3,0.7,0.6,0.3", "--interface", "nosuchiface",
                 "--channel", "x"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert err.startswith("hil-tune lap: error: cannot open nosuchiface:x")
