"""TIMESYNC in real time over UDP: two swarm-sitl processes whose world clocks differ by a known amount (their
--world-epoch differ by CLOCK_DIFF_S) and the real ground station (gcs Station on udpin): the difference the
GCS measures by TIMESYNC is the true one within BOUND_S.  About 8 s of wall time."""
from __future__ import annotations

import math
import subprocess
import sys
import time

import pytest

from gcs.link import GcsLink
from gcs.station import Station
from tests.processes import stop
from tests.test_gcs_e2e import ROOT, free_port_block, free_udp_port

pytestmark = pytest.mark.network

CLOCK_DIFF_S = 3.7
"""Process b's epoch is this much later than a's: at speedup 1 its clock reads this much less."""
BOUND_S = 0.010
"""The measured difference against the truth: each process steps its ticks (5 ms) at its world instant or later
(late by up to a tick, more on a loaded machine: docs/architecture.md, Time), each answer is quantised to a tick
(agents/vehicle.py), and the loopback's RTT is a fraction of a millisecond; two ticks for both."""


def sitl(tmp_path, name, sysid, gcs_port, epoch):
    cmd = [sys.executable, "-m", "agents.cli", "-n", "1", "--sysid-base", str(sysid), "--gcs", f"127.0.0.1:{gcs_port}",
           "--bind", "127.0.0.1", "--base-port", str(free_port_block(1)), "--world-epoch", repr(epoch), "--quiet",
           "--duration", "60"]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=open(tmp_path / f"{name}.log", "w"), stderr=subprocess.STDOUT)


def test_the_gcs_measures_two_world_clocks_difference_by_timesync(tmp_path):
    port = free_udp_port()
    epoch = time.time() - 20.0
    procs = [sitl(tmp_path, "a", 1, port, epoch), sitl(tmp_path, "b", 2, port, epoch + CLOCK_DIFF_S)]
    st = Station(GcsLink.open([f"udpin:127.0.0.1:{port}"]))
    fleet = st.fleet
    fleet.timesync_sysids = frozenset({1, 2})  # (as gcs.mission does for the vehicles it flies)
    fleet.timesync_align = True  # (off by default: gcs.fleet Fleet.timesync_align)
    asked: dict[int, float] = {}
    try:
        t_end = time.monotonic() + 30.0
        while time.monotonic() < t_end:
            st.poll()
            for v in fleet.by_slot:  # positions at 50 Hz, asked again until they come (refused while it boots)
                if v.last_vehicle_stamp_s == -math.inf and st.wall() - asked.get(v.sysid, -math.inf) > 0.5:
                    st.send_message_interval(v, 32, 50.0)
                    asked[v.sysid] = st.wall()
            d = [fleet.vehicles[s].domain for s in (1, 2) if s in fleet.vehicles]
            if len(d) == 2 and all(x is not None and x.sync is not None and x.sync.converged for x in d) \
                    and min(x.sync.accepted for x in d) >= 14:
                break
            st.wait(0.01)
        wall = st.wall()
        da, db = fleet.vehicles[1].domain, fleet.vehicles[2].domain
        assert da is not db and da.sync.converged and db.sync.converged, fleet.clock_report()
        measured = db.sync.vehicle_time_s(wall) - da.sync.vehicle_time_s(wall)  # b's clock - a's, by TIMESYNC
        report = fleet.clock_report()
        print(f"TIMESYNC: b - a = {measured:+.6f} s (truth {-CLOCK_DIFF_S:+.6f}), error {measured + CLOCK_DIFF_S:+.6f} s;"
              f" fleet mapping {db.offset_s - da.offset_s:+.6f} s; {report}")
        assert abs(measured + CLOCK_DIFF_S) <= BOUND_S
        # the fleet maps b's clock onto a's by TIMESYNC, or by arrival where that agrees with TIMESYNC
        row = next(r for r in report if r["aligned_by"] != "reference")
        assert abs((db.offset_s - da.offset_s) - measured) <= row["timesync_tolerance_s"] + 1e-3
        for x in (da, db):
            q = x.sync.quality()
            assert q["rtt_s"] < 0.05 and q["jumps"] == 0
    finally:
        st.close()
        for p in procs:
            stop(p)
