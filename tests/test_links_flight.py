"""paper-s1 over the links real ground stations use, swarm-sitl and the ground station in separate processes:
one vehicle on a serial radio (a pty pair joined by a rate-limited relay, tests/relays.py) and two on UDP; one
vehicle on TCP whose connection is cut mid-flight and restored before its failsafe; MAVProxy on swarm-sitl --tcp.

Speedup and baud: the SITL runs at SPEEDUP simulated seconds per wall second, so a radio of B baud is a line of
B x SPEEDUP baud in wall time (the relay forwards B / 10 x SPEEDUP bytes per wall second, and both ends' serial
ports are opened at B x SPEEDUP, so their pacing matches): per simulated second the vehicle and the ground
station have exactly the radio's byte rate.  Byte rates below are per simulated second (the vehicles' clock)."""
from __future__ import annotations

import json
import os
import select
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs.link import GcsLink, TlogWriter
from gcs.mission import Mission, MissionConfig, Phase
from gcs.report import build_log, compute
from gcs.station import Station
from link.transport import free_tcp_port_block, free_udp_port, free_udp_port_block
from scenarios.mission import build_plan
from scenarios.spec import load
from tests.mavproxy_support import MavproxyShell, needs_mavproxy
from tests.relays import Radio, TcpRelay
from tests.test_gcs_e2e import ROOT, check_thresholds
from tests.processes import fly_then_stop, stop

pytestmark = pytest.mark.network

SPEEDUP = 4.0


def sitl(tmp_path: Path, name: str, pads, sysid_base: int, *link_args: str) -> subprocess.Popen:
    f = tmp_path / f"{name}.json"
    f.write_text(json.dumps(pads))
    cmd = [sys.executable, "-m", "agents.cli", "-n", str(len(pads)), "--sysid-base", str(sysid_base),
           "--layout", str(f), "--speedup", str(SPEEDUP), "--quiet", "--duration", "400", *link_args]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=open(tmp_path / f"{name}.log", "w"), stderr=subprocess.STDOUT)


def udp_sitl(tmp_path: Path, pads, gcs_port: int) -> subprocess.Popen:
    return sitl(tmp_path, "udp", pads, 1, "--gcs", f"127.0.0.1:{gcs_port}", "--bind", "127.0.0.1",
                "--base-port", str(free_udp_port_block(len(pads))))


def fly_mixed(tmp_path: Path, connections: list[str], procs: list[subprocess.Popen], *, on_step=None,
              lost_timeout_s: float = 1.5):
    """Fly paper-s1 with the vehicles `procs` run, over `connections`; returns (mission, link, sim seconds)."""
    spec = load("paper-s1")
    warnings: list[str] = []
    link = GcsLink.open(connections, tlog=TlogWriter(tmp_path / "flight.tlog"), on_warning=warnings.append)
    st = Station(link, lost_timeout_s=lost_timeout_s)
    m = Mission(st, spec, MissionConfig(wait_timeout_s=30.0))
    t_first: list[float] = []

    def hook(mission):
        if not t_first and st.fleet.t_s > 0:
            t_first.append(st.fleet.t_s)
        if on_step is not None:
            on_step(mission, st)

    fly_then_stop(st, m, procs, max_wall_s=100.0, on_step=hook)
    logs = "".join((tmp_path / f).read_text()[-1500:] for f in os.listdir(tmp_path) if f.endswith(".log"))
    assert m.phase == Phase.DONE and m.succeeded, f"{m.error} {m.events[-5:]}\n{logs}"
    assert warnings == [], warnings
    return m, link, st.fleet.t_s - (t_first[0] if t_first else 0.0)


def paper_s1_thresholds(m: Mission, tlog: Path) -> dict:
    """The core paper-s1 figures with the UDP tests' 2x slack; the formation RMS with 4x (a radio's latency
    and the test machine's load show there first)."""
    metrics = compute(m, build_log(m))
    check_thresholds(metrics, tlog, {
        "leader RMS": metrics["leader_tracking_rms_m"] < 2 * 0.01,
        "formation RMS": metrics["formation_rms_m"] < 4 * 0.01,
        "settle": metrics["formation_settle_s"] < 2 * 15.0,
        "spacing": metrics["min_pair_distance_after_settle_m"] > 10.0 - 0.15,
        "no collision": metrics["min_pair_distance_m"] > 0.5})
    return metrics


@pytest.mark.timeout(150)
@pytest.mark.parametrize("baud", [57600, 115200])
def test_paper_s1_with_one_vehicle_on_a_serial_radio_and_two_on_udp(tmp_path, baud):
    pads = build_plan(load("paper-s1")).spawn_ned_m.tolist()
    radio = Radio(baud / 10 * SPEEDUP)
    line = str(int(baud * SPEEDUP))
    port = free_udp_port()
    try:
        procs = [udp_sitl(tmp_path, pads[:2], port),
                 sitl(tmp_path, "serial", pads[2:], 3, "--serial", f"{radio.vehicle_device}:{line}")]
        m, link, sim_s = fly_mixed(tmp_path, [f"udpin:127.0.0.1:{port}", f"serial:{radio.gcs_device}:{line}"],
                                   procs)
    finally:
        radio.close()
    ser = link.channels[1]
    assert {v.sysid: link.routes[v.sysid][0].index for v in m.participants} == {1: 0, 2: 0, 3: 1}
    down, up = ser.transport.rx_bytes / sim_s, ser.transport.tx_bytes / sim_s
    print(f"\n{baud} baud radio, per simulated second: vehicle->GCS {down:.0f} B/s, GCS->vehicle {up:.0f} B/s "
          f"(line {baud / 10:.0f} B/s each way)")
    # both directions fit the line, nothing was dropped on the way or over the budget
    assert down < baud / 10 and up < baud / 10
    assert radio.dropped == [0, 0] and link.counters.not_sent["over_budget"] == 0
    assert ser.transport.send_errors == 0
    assert link.counters.dropped.total == 0
    paper_s1_thresholds(m, tmp_path / "flight.tlog")


@pytest.mark.timeout(150)
def test_tcp_vehicle_cut_mid_flight_and_restored_within_its_failsafe_time_rejoins(tmp_path):
    """Three vehicles of one `swarm-sitl --tcp` (TCP ports BASE + 10 i, as ArduPilot's SITL), the GCS connected
    to each with tcp:; vehicle 3 (ArduPilot: GUID_TIMEOUT 3 s without setpoints before it levels and holds)
    through a relay that resets the connection at mission time 12 s and refuses new ones for 1 s of fleet time;
    the GCS's lost timeout is set to that failsafe time, so it waits for the link as long as the vehicle does."""
    pads = build_plan(load("paper-s1")).spawn_ned_m.tolist()
    base = free_tcp_port_block(3)
    procs = [sitl(tmp_path, "tcp", pads, 1, "--tcp", "--tcp-base-port", str(base), "--bind", "127.0.0.1")]
    relay = TcpRelay(("127.0.0.1", base + 20))
    state: dict = {}
    seen: list[float] = []  # vehicle 3's own time of each LOCAL_POSITION_NED

    def on_step(mission, st):
        if "hooked" not in state:
            state["hooked"] = True
            st.on_message.append(lambda msg: seen.append(msg.time_boot_ms / 1e3)
                                 if msg.get_srcSystem() == 3 and msg.get_type() == "LOCAL_POSITION_NED" else None)
        if mission.phase == Phase.FLY and mission.mission_time() >= 12.0 and "cut" not in state:
            relay.cut()
            state["cut"] = mission.mission_time()
        if "cut" in state and "restored" not in state and mission.mission_time() - state["cut"] >= 1.0:
            relay.restore()
            state["restored"] = mission.mission_time()

    try:
        m, link, _ = fly_mixed(tmp_path, [f"tcp:127.0.0.1:{base}", f"tcp:127.0.0.1:{base + 10}",
                                          f"tcp:127.0.0.1:{relay.port}"], procs, on_step=on_step, lost_timeout_s=3.0)
    finally:
        relay.close()
    assert {v.sysid: link.routes[v.sysid][0].index for v in m.participants} == {1: 0, 2: 1, 3: 2}
    tcp = link.channels[2].transport
    assert "restored" in state and tcp.disconnects >= 1 and tcp.connects >= 2 and relay.connections >= 2
    gaps = np.diff(np.array(seen))
    worst = float(gaps.max())
    print(f"\nTCP cut: vehicle 3 silent {worst:.2f} s of its time, {tcp.failed_attempts} refused reconnects, "
          f"{tcp.connects} connections (those during the cut reset by the relay at once)")
    assert 0.5 <= worst < 3.0  # the link really went silent, and came back before the vehicle's failsafe
    assert m.lost_ever == [] and {v.sysid for v in m.participants} == {1, 2, 3}
    assert [ch.transport.disconnects for ch in link.channels[:2]] == [0, 0]
    # the vehicle was commanded again after the restore: it flew the rest of the path and landed with the others
    metrics = compute(m, build_log(m))
    check_thresholds(metrics, tmp_path / "flight.tlog", {
        "leader RMS": metrics["leader_tracking_rms_m"] < 2 * 0.01,
        "spacing": metrics["min_pair_distance_after_settle_m"] > 10.0 - 0.3,
        "formation max": metrics["formation_max_m"] < 0.5,
        "no collision": metrics["min_pair_distance_m"] > 0.5})


@pytest.mark.timeout(60)
@needs_mavproxy
def test_mavproxy_connects_to_swarm_sitl_tcp(tmp_path):
    """MAVProxy's --master=tcp:127.0.0.1:PORT on swarm-sitl --tcp (two vehicles: the second on PORT + 10, as
    ArduPilot's SITL instances); it detects the copter and arms it in GUIDED."""
    port = free_tcp_port_block(2)
    sitl_p = subprocess.Popen([sys.executable, "-m", "agents.cli", "-n", "2", "--tcp", "--tcp-base-port", str(port),
                               "--bind", "127.0.0.1", "--speedup", "1"], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    table = b""
    while b"tcp 127.0.0.1:%d" % (port + 10) not in table:  # the vehicle table: both listen
        assert sitl_p.poll() is None, table.decode()
        r, _, _ = select.select([sitl_p.stdout], [], [], 10.0)
        assert r, table.decode()
        table += os.read(sitl_p.stdout.fileno(), 65536)
    mp = MavproxyShell(f"tcp:127.0.0.1:{port}", tmp_path)
    try:
        mp.wait("Detected vehicle 1:1")
        mp.wait("STABILIZE>")
        mp.send("mode GUIDED")
        mp.wait("GUIDED>")
        mp.send("arm throttle")
        mp.wait("ARMED")
    finally:
        mp.close()
        stop(sitl_p)
        sitl_p.stdout.close()
    assert sitl_p.returncode == 0
    assert "Detected vehicle 2:1" not in mp.text  # one TCP port, one vehicle
