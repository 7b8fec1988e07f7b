"""MAVProxy, a real ground station, flies a swarm-sitl vehicle: it connects to one vehicle's own port
(udpout), sees an ArduCopter, and `mode GUIDED` and `arm throttle` succeed.  MAVProxy runs without a terminal:
its shell reads commands from a pipe, and the test sends each one when MAVProxy's output shows the previous step
done (no sleeps as synchronisation)."""
from __future__ import annotations

import pytest

from tests.mavproxy_support import MavproxyShell, needs_mavproxy, start_sitl, stop_sitl
from tests.test_agents_support import free_port_block

pytestmark = pytest.mark.network


@pytest.mark.timeout(60)
@needs_mavproxy
def test_mavproxy_sees_a_copter_sets_guided_and_arms(tmp_path):
    port = free_port_block(1)
    sitl = start_sitl(port)
    mp = MavproxyShell(f"udpout:127.0.0.1:{port}", tmp_path)
    try:
        mp.wait("Detected vehicle 1:1")
        mp.wait("STABILIZE>")  # MAVProxy knows it as an ArduCopter (its Copter mode table)
        mp.wait("parameters")  # the PARAM_* download after the MAVFTP NAK (the ftp module tries first)
        mp.send("mode GUIDED")
        mp.wait("DO_SET_MODE: ACCEPTED")
        mp.wait("GUIDED>")
        mp.send("arm throttle")
        mp.wait("COMPONENT_ARM_DISARM: ACCEPTED")
        mp.wait("ARMED")
        assert "Arming checks disabled" not in mp.text
    finally:
        mp.close()
        rc = stop_sitl(sitl)
    assert rc == 0, sitl.stderr.read().decode()
