"""Signing over the Zenoh link (one process, the sessions of tests/test_zenoh_link's `pair`): the vehicle's
MAVLink endpoint and the ground station's GcsLink sign and check exactly as over UDP; frames put on a vehicle's
key unsigned or with another key are refused and counted on both sides."""
from __future__ import annotations

import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents.mavlink_endpoint import MavlinkEndpoint
from link.signing import Signing, key_from_text
from tests.test_zenoh_link import pair
from tests.zenoh_support import wait_until

pytestmark = pytest.mark.network
__all__ = ["pair"]  # the fixture, shared with tests/test_zenoh_link.py

KEY = key_from_text("zenoh swarm")
WRONG = key_from_text("zenoh intruder")


@pytest.mark.timeout(30)
def test_signed_both_ways_over_zenoh_and_forgeries_refused(pair):
    vlink, gcs = pair
    gcs.signing = Signing(KEY, clock=time.time)
    v1 = vlink.transport(1)
    tr = gcs.channels[0].transport
    wait_until(lambda: 1 in tr.alive, "the vehicle's liveliness token", tr)
    e1 = MavlinkEndpoint(v1, 1, gcs_address=vlink.gcs_address, signing=Signing(KEY, clock=time.time))
    forger = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                           3, 3)
    v1.send(hb.pack(forger), vlink.gcs_address)  # unsigned, on the vehicle's own key
    v1.send(Signing(WRONG, clock=time.time).pack(forger, hb), vlink.gcs_address)
    e1.send(hb)
    e1.flush(0.0)
    got: list = []
    wait_until(lambda: got.extend(gcs.receive()) or got, "the signed HEARTBEAT", tr)
    wait_until(lambda: got.extend(gcs.receive()) or gcs.signing.counters.rejected == 2, "the two refusals", tr)
    assert [m.get_type() for m, _c, _a in got] == ["HEARTBEAT"] and got[0][0].get_msgbuf()[2] & 1
    c = gcs.signing.counters
    assert (c["accepted"], c["unsigned"], c["bad_signature"]) == (1, 1, 1) and gcs.counters.refused["signing"] == 2
    # down: the ground station's signed command is taken; the same command unsigned, put on the key, is not
    cmd = gcs.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
    assert gcs.send(cmd, 1)
    intruder = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    tr.send(cmd.pack(intruder), ("quadswarm/g", 1))
    rx: list = []
    wait_until(lambda: rx.extend(e1.receive(0.0)) or e1.counters.signing_rejected == 1 and rx, "both frames", tr)
    assert [m.get_type() for m, _ in rx] == ["COMMAND_LONG"] and e1.signing.counters["unsigned"] == 1
