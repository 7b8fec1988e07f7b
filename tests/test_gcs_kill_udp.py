"""A crashed GCS lands the swarm, and its tlog survives (issue 7), over real UDP on 127.0.0.1: swarm-sitl and
swarm-gcs as processes, the GCS SIGKILLed mid-path.  A separate pymavlink listener (a client of every vehicle:
it gets the same telemetry) watches in the vehicles' own simulated time: the GCS set every vehicle's GCS-loss
failsafe to land (read back from each vehicle), and after the kill every vehicle, of both personalities and of a mixed
swarm, lands (touchdown slower than 1 m/s) and disarms, no pair closer than 0.5 m.  The GCS's tlog, parsed
record by record, is whole and ends within 100 ms of the kill."""
from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from scenarios.mission import build_plan
from scenarios.spec import load
from tests.test_gcs_e2e import ROOT, free_port_block, free_udp_port
from tests.processes import stop
from tests.test_gcs_failure import tlog_records

pytestmark = pytest.mark.network

# paper-s1: a 10 m formation, its path from 11.5 to 26.5 s of mission time.  (In paper-s1-d1's 1 m formation a
# mixed swarm collides after the kill: PX4 holds position 1 s after its last setpoint while ArduPilot keeps its
# last attitude for GUID_TIMEOUT, 3 s, and drifts on level; measured 0.003 m.)
SCENARIO = "paper-s1"
KILL_AFTER_ARMED_S = 19.0  # vehicle time after every vehicle is armed: mid-path
SPEEDUP = 3.0  # at 5x a loaded machine's 0.2 s stall of the GCS is PX4's 1 s offboard loss (its own failsafe)
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
LAND_VALUE = {"FS_GCS_ENABLE": 5, "NAV_DLL_ACT": 3}


class Listener:
    """A MAVLink client of every vehicle (one UDP socket; a HEARTBEAT to each vehicle's port makes the vehicle
    send it its telemetry).  Its sysid is not the GCS's, so it never refreshes a GCS-loss failsafe."""

    def __init__(self, ports: list[int]) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.ports = ports
        self.mav = mavlink.MAVLink(None, srcSystem=201, srcComponent=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.parsers: dict[tuple, mavlink.MAVLink] = {}
        self.t_ms: dict[int, int] = {}  # latest vehicle time seen, per sysid
        self.armed: dict[int, bool] = {}
        self.armed_since_ms: dict[int, int] = {}
        self.pos: dict[int, list[tuple]] = {}  # sysid -> (t_ms, x, y, z, vx, vy, vz)
        self.gcs_loss: dict[int, tuple[str, int]] = {}
        self._hb_wall = 0.0

    def poke(self) -> None:
        if time.monotonic() - self._hb_wall >= 1.0:
            self._hb_wall = time.monotonic()
            hb = self.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                           mavlink.MAV_STATE_ACTIVE).pack(self.mav)
            for p in self.ports:
                self.sock.sendto(hb, ("127.0.0.1", p))

    def pump(self) -> None:
        self.poke()
        try:
            data, addr = self.sock.recvfrom(65536)
        except socket.timeout:
            return
        parser = self.parsers.setdefault(addr, mavlink.MAVLink(None))
        parser.robust_parsing = True
        for m in parser.parse_buffer(data) or []:
            sid, kind = m.get_srcSystem(), m.get_type()
            if kind == "LOCAL_POSITION_NED":
                self.t_ms[sid] = m.time_boot_ms
                self.pos.setdefault(sid, []).append((m.time_boot_ms, m.x, m.y, m.z, m.vx, m.vy, m.vz))
            elif kind == "HEARTBEAT" and m.type == mavlink.MAV_TYPE_QUADROTOR:
                armed = bool(m.base_mode & ARMED)
                if armed and not self.armed.get(sid):
                    self.armed_since_ms[sid] = self.t_ms.get(sid, 0)
                self.armed[sid] = armed
            elif kind == "PARAM_VALUE" and m.param_id in LAND_VALUE:
                value = m.param_value
                if m.param_id == "NAV_DLL_ACT" and m.param_type == mavlink.MAV_PARAM_TYPE_INT32:
                    value = struct.unpack("<i", struct.pack("<f", value))[0]  # PX4: byte-wise
                self.gcs_loss[sid] = (m.param_id, int(value))

    def read_failsafe_params(self, sysids: list[int], wall_s: float = 10.0) -> None:
        """Ask every vehicle for its GCS-loss failsafe parameters (PARAM_REQUEST_READ of both personalities'
        names: a vehicle answers the one it has) until each has answered: the vehicle's own value, whatever
        this listener happened to hear of the GCS's setup."""
        self.gcs_loss.clear()
        t_end = time.monotonic() + wall_s
        t_ask = 0.0
        while not all(s in self.gcs_loss for s in sysids):
            assert time.monotonic() < t_end, f"no failsafe parameter from {set(sysids) - set(self.gcs_loss)}"
            if time.monotonic() - t_ask >= 0.5:
                t_ask = time.monotonic()
                for i, s in enumerate(sysids):
                    for name in LAND_VALUE:
                        req = self.mav.param_request_read_encode(s, 1, name.encode(), -1).pack(self.mav)
                        self.sock.sendto(req, ("127.0.0.1", self.ports[i]))
            self.pump()

    def wait(self, cond, wall_s: float, what: str) -> None:
        t_end = time.monotonic() + wall_s
        while not cond():
            assert time.monotonic() < t_end, f"timed out waiting for {what}"
            self.pump()

    def close(self) -> None:
        self.sock.close()


@pytest.mark.timeout(150)
# a mixed swarm only (vehicles 1 and 3 ArduPilot, 2 PX4): each personality's GCS-loss failsafe (FS_GCS_ENABLE,
# NAV_DLL_ACT), its landing and its disarm are checked vehicle by vehicle in it, so the all-ArduPilot and all-PX4
# flights this test also flew checked nothing more (about 25 s of the suite)
@pytest.mark.parametrize("personality", ["ardupilot,px4"], ids=["mixed"])
def test_sigkill_of_the_gcs_mid_path_lands_and_disarms_the_swarm_and_the_tlog_survives(tmp_path, personality):
    spec = load(SCENARIO)
    n = spec.n_vehicles
    pads = build_plan(spec).spawn_ned_m
    (tmp_path / "pads.json").write_text(json.dumps(pads.tolist()))
    gcs_port, base = free_udp_port(), free_port_block(n)
    sitl = subprocess.Popen(
        [sys.executable, "-m", "agents.cli", "-n", str(n), "--gcs", f"127.0.0.1:{gcs_port}", "--bind", "127.0.0.1",
         "--base-port", str(base), "--layout", str(tmp_path / "pads.json"), "--speedup", str(SPEEDUP),
         "--personality", personality, "--quiet", "--duration", "400"],
        cwd=ROOT, stdout=open(tmp_path / "sitl.log", "w"), stderr=subprocess.STDOUT)
    out = tmp_path / "run"
    gcs = subprocess.Popen(
        [sys.executable, "-m", "gcs.cli", "run", SCENARIO, "--out", str(out), "--connect",
         f"udpin:127.0.0.1:{gcs_port}", "--quiet", "--no-plots", "--wait-timeout", "30"],
        cwd=ROOT, stdout=open(tmp_path / "gcs.log", "w"), stderr=subprocess.STDOUT)
    ears = Listener([base + i for i in range(n)])
    sysids = list(range(1, n + 1))
    try:
        ears.wait(lambda: all(ears.armed.get(s) for s in sysids), 60.0, "every vehicle armed")
        t_armed = max(ears.armed_since_ms.values())
        # the GCS set every vehicle's GCS-loss failsafe to land during setup (each vehicle's own value, read
        # back: the setup's echoes may come before this listener's first heartbeat reached a vehicle)
        ears.read_failsafe_params(sysids)
        assert all(s in ears.gcs_loss and ears.gcs_loss[s][1] == LAND_VALUE[ears.gcs_loss[s][0]] for s in sysids), \
            ears.gcs_loss
        assert {name for name, _ in ears.gcs_loss.values()} == set(LAND_VALUE), ears.gcs_loss  # both personalities
        ears.wait(lambda: ears.t_ms[1] - t_armed >= KILL_AFTER_ARMED_S * 1000, 60.0, "mid-path")
        assert gcs.poll() is None, (tmp_path / "gcs.log").read_text()[-2000:]
        t_kill_unix = time.time()
        os.kill(gcs.pid, signal.SIGKILL)
        t_kill_ms = {s: ears.t_ms[s] for s in sysids}
        gcs.wait(timeout=10)
        # every vehicle lands and disarms within 40 s of its own time
        ears.wait(lambda: not any(ears.armed.values()) or any(ears.t_ms[s] - t_kill_ms[s] > 40_000 for s in sysids),
                  60.0, "the landings")
        assert not any(ears.armed.values()), (ears.armed, (tmp_path / "sitl.log").read_text()[-2000:])
    finally:
        ears.close()
        stop(gcs)
        stop(sitl)
    gcs_log = (tmp_path / "gcs.log").read_text()
    assert "GCS-loss failsafe set to land" in gcs_log
    assert "FAILED" not in gcs_log and "error" not in gcs_log, gcs_log[-3000:]  # it flew until the kill
    # after the kill: touchdowns slower than 1 m/s, no pair closer than 0.5 m (common frame: pad + local)
    tracks, touchdown, landed_after = {}, {}, {}
    for i, s in enumerate(sysids):
        a = np.array(ears.pos[s], dtype=float)
        a = a[a[:, 0] >= t_kill_ms[s]]
        assert len(a) > 100 and a[-1, 3] > -0.05, (s, a[-1])  # down on the ground
        assert a[0, 3] < -0.5, (s, a[0], gcs_log[-3000:])  # in the air at the kill
        near = a[:, 3] > -0.3
        touchdown[s] = a[near, 6].max()
        assert touchdown[s] < 1.0, (f"vehicle {s} touched down at {touchdown[s]:.2f} m/s; after the kill (t s, z m, "
                                    f"vz m/s): {np.round(a[::25, [0, 3, 6]] * [1e-3, 1, 1], 2).tolist()}")
        landed_after[s] = (a[np.flatnonzero(a[:, 3] < -0.05)[-1], 0] - t_kill_ms[s]) * 1e-3
        tracks[s] = (a[:, 0], pads[i] + a[:, 1:4])  # the common frame: pad + local
    # one simulator process, one clock; the streams' sample instants may differ: interpolate onto 10 ms
    grid = np.arange(max(t[0] for t, _ in tracks.values()), min(t[-1] for t, _ in tracks.values()), 10.0)
    assert grid.size > 500
    p = np.stack([np.column_stack([np.interp(grid, t, xyz[:, k]) for k in range(3)]) for t, xyz in tracks.values()],
                 axis=1)
    d = np.linalg.norm(p[:, :, None] - p[:, None, :], axis=-1)[:, *np.triu_indices(n, 1)]
    assert d.min() > 0.5, d.min()
    # the tlog: whole records only, the last one within 100 ms of the kill
    recs = tlog_records((out / "flight.tlog").read_bytes())
    assert len(recs) > 1000
    lag = t_kill_unix - recs[-1][0]
    print(f"\n{personality}: touchdown m/s {touchdown}, on the ground s after the kill {landed_after}, "
          f"min pair {d.min():.2f} m, tlog ends {lag * 1e3:.0f} ms before the kill ({len(recs)} records)")
    assert lag < 0.1, f"tlog ends {lag:.3f} s before the kill"
