"""MAVProxy flies a signed swarm-sitl vehicle: `signing setup PASSPHRASE` (MAVProxy's SETUP_SIGNING) gives the
vehicle the key SHA-256(PASSPHRASE), both then sign; MAVProxy's signed mode change and arming are obeyed, an
unsigned forced disarm from elsewhere is refused and reported by STATUSTEXT, and the vehicle keeps the key and its
timestamp in its state file at exit (what `--signing-key FILE` with the passphrase in FILE also gives)."""
from __future__ import annotations

import socket

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from link.signing import key_from_text, load_state
from tests.mavproxy_support import MavproxyShell, needs_mavproxy, start_sitl, stop_sitl
from tests.test_agents_support import free_port_block

pytestmark = pytest.mark.network


@pytest.mark.timeout(90)
@needs_mavproxy
def test_mavproxy_signing_setup_then_signed_flight_and_unsigned_refused(tmp_path):
    port = free_port_block(1)
    state = tmp_path / "signing.json"
    sitl = start_sitl(port, "--signing-state", str(state))
    mp = MavproxyShell(f"udpout:127.0.0.1:{port}", tmp_path, modules="cmdlong,param,mode,arm,misc,signing")
    try:
        mp.wait("Detected vehicle 1:1")
        mp.wait("STABILIZE>")
        mp.send("signing setup quadswarm-passphrase")
        mp.wait("Sent secret_key")
        mp.wait("Signing key")  # the vehicle's STATUSTEXT, signed with the new key, shown by MAVProxy
        mp.send("mode GUIDED")
        mp.wait("GUIDED>")
        mp.send("arm throttle")
        mp.wait("ARMED")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # an unsigned forced disarm from elsewhere
            mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
            s.sendto(mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0,
                                             0).pack(mav), ("127.0.0.1", port))
        mp.wait("Signing: refused 1 (unsigned)")
        mp.send("mode LOITER")  # MAVProxy's signed commands still obeyed, after the forged frame (same socket order)
        mp.wait("LOITER>")
        assert "DISARMED" not in mp.text.split("ARMED")[-1]
    finally:
        mp.close()
        rc = stop_sitl(sitl)
    assert rc == 0, sitl.stderr.read().decode()
    saved = load_state(state)
    assert saved[1]["key"] == key_from_text("quadswarm-passphrase") and saved[1]["timestamp"] > 0
