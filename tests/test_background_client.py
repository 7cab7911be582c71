"""The ECU client on a loop of its own (the console's and the demo's): the application's loop
may stall, on a render or a disk write, without the tool's heartbeat noticing."""

from __future__ import annotations

import time

from hil_bridge.background_client import BackgroundClient
from hil_bridge.simulated_car import embedded_car
from tests.test_client import GOOD


async def test_an_application_loop_stuck_past_the_lease_leaves_the_heartbeat_alone():
    with embedded_car("test-vehicle", 10.0) as car:  # the ECU's real 0.2 s timeout
        client = BackgroundClient(car.bus)
        await client.start()
        try:
            written = await client.write_params(GOOD)
            time.sleep(1.5)  # noqa: ASYNC251 - the application's loop is stuck (a slow commit)
            result = await client.run_lap()
            health = client.health
        finally:
            await client.close()
    # an EcuClient on this loop would have withheld its beats (test_client's stuck-loop test)
    assert health.heartbeats_skipped == 0 and health.ecu_mode == "NORMAL"
    assert result.status == "completed", result.reason
    assert result.set_id == written.set_id  # the ECU never fell back: no second write
