"""swarm-gcs against swarm-sitl over Zenoh on one host (the issue's sections 1, 3 and 6): paper-s1 over a TLS
endpoint (a certificate the test makes) meets the UDP figures; Zenoh and UDP vehicles in
one ground station; a SITL process killed mid-flight is reported lost within 50 ms of wall time by its
liveliness token and the mission promotes a follower; a hung (SIGSTOPped) one within the lease it announced.

SITL and router run as subprocesses (the GCS never imports agents); every process is stopped and every session
closed in `finally`."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gcs.cli import main
from gcs.link import GcsLink, TlogWriter
from gcs.mission import Mission, MissionConfig, Phase
from gcs.station import Station
from link.transport import free_udp_port
from scenarios.mission import build_plan
from scenarios.spec import load
from tests.test_gcs_e2e import check_thresholds, paper_s1_checks
from tests.zenoh_support import ROOT, free_tcp_port, router, tls_configs, wait_until
from tests.processes import fly_then_stop, stop

pytestmark = pytest.mark.network


def sitl(tmp_path: Path, name: str, scenario: str, first: int, count: int, link_args: list[str],
         speedup: float = 5.0, personality: str = "ardupilot,px4") -> subprocess.Popen:
    """Vehicles first .. first + count - 1 (0-based) of the scenario's pads, sysids from first + 1."""
    pads = tmp_path / "pads.json"
    if not pads.exists():
        pads.write_text(json.dumps(build_plan(load(scenario)).spawn_ned_m.tolist()))
    cmd = [sys.executable, "-m", "agents.cli", "-n", str(count), "--sysid-base", str(first + 1),
           "--index-offset", str(first), "--layout", str(pads), "--speedup", str(speedup),
           "--personality", personality, "--quiet", "--duration", "400", *link_args]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=open(tmp_path / f"{name}.log", "w"), stderr=subprocess.STDOUT)


def fly_run(tmp_path: Path, capsys, scenario: str, connects: list[str], procs, extra=()) -> tuple[dict, Path]:
    out = tmp_path / "run"
    try:
        code = main(["run", scenario, "--out", str(out), *[a for c in connects for a in ("--connect", c)],
                     "--quiet", "--no-plots", "--wait-timeout", "30", *extra])
    finally:
        for p in procs:
            stop(p)
    text = capsys.readouterr()
    f = out / "metrics.json"
    m = json.loads(f.read_text()) if f.exists() else {}
    logs = "".join((tmp_path / n).read_text()[-1500:] for n in ("a.log", "b.log") if (tmp_path / n).exists())
    assert code == 0, text.err + json.dumps(m) + logs
    return m, out


@pytest.mark.timeout(120)
def test_paper_s1_over_zenoh_tls_meets_the_udp_figures(tmp_path, capsys):
    """Peer to peer over TLS: the SITL listens on tls/127.0.0.1 with the test's certificate, the ground station
    connects to tls/localhost (the certificate's name) trusting the test's CA.  (swarm-router is in the loss
    tests: on this loaded machine its third process's scheduling shows in the leader's max error.)"""
    listen_cfg, connect_cfg = tls_configs(tmp_path)
    port = free_tcp_port()
    a = sitl(tmp_path, "a", "paper-s1", 0, 3, ["--zenoh-listen", f"tls/127.0.0.1:{port}", "--group", "s1",
                                               "--zenoh-config", str(listen_cfg)])
    m, out = fly_run(tmp_path, capsys, "paper-s1", [f"zenoh:s1@tls/localhost:{port}"], [a],
                     ["--zenoh-config", str(connect_cfg)])
    assert m["outcome"] == "COMPLETE" and m["min_pair_distance_m"] > 0.5
    assert (m["min_pair_distance_after_settle_m"] or 0) > 10.0 - 0.15, json.dumps(m)
    assert m["bad_frames"] == 0 and m["tlog_frames"] == m["frames_sent"] + m["frames_received"] > 1000
    check_thresholds(m, out / "flight.tlog", paper_s1_checks(m))


@pytest.mark.timeout(120)
def test_zenoh_and_udp_vehicles_in_one_ground_station(tmp_path, capsys):
    """One SITL process (one world, one clock: the figures do not depend on how the bytes travel) whose leader
    is on Zenoh, peer to peer (its session listens), and whose followers are on UDP (tests/zenoh_mixed_sitl.py);
    one ground station with a zenoh: and a udpin: connection flies paper-s1 to the UDP figures."""
    zport, uport = free_tcp_port(), free_udp_port()
    pads = tmp_path / "pads.json"
    pads.write_text(json.dumps(build_plan(load("paper-s1")).spawn_ned_m.tolist()))
    a = subprocess.Popen([sys.executable, "-m", "tests.zenoh_mixed_sitl", f"tcp/127.0.0.1:{zport}", "mix", str(uport),
                          str(pads), "5"], cwd=ROOT, stdout=open(tmp_path / "a.log", "w"), stderr=subprocess.STDOUT)
    m, out = fly_run(tmp_path, capsys, "paper-s1", [f"zenoh:mix@tcp/127.0.0.1:{zport}", f"udpin:127.0.0.1:{uport}"],
                     [a])
    assert m["outcome"] == "COMPLETE" and m["vehicles"] == [1, 2, 3] and m["min_pair_distance_m"] > 0.5
    assert (m["min_pair_distance_after_settle_m"] or 0) > 10.0 - 0.15, json.dumps(m)
    check_thresholds(m, out / "flight.tlog", paper_s1_checks(m))


@pytest.mark.timeout(120)
def test_killed_sitl_is_lost_within_50_ms_and_a_follower_is_promoted(tmp_path):
    """The leader's process (A) is SIGKILLed in flight: its token goes, the ground station reports it lost
    within 50 ms of wall time (the MAVLink silence timeout is 1.5 s) and promotes a follower of process B."""
    spec = load("paper-s1-d1")
    with router() as ep:
        procs = [sitl(tmp_path, "a", "paper-s1-d1", 0, 1, ["--zenoh", ep, "--group", "k"]),
                 sitl(tmp_path, "b", "paper-s1-d1", 1, 2, ["--zenoh", ep, "--group", "k"])]
        st = Station(GcsLink.open([f"zenoh:k@{ep}"], tlog=TlogWriter(tmp_path / "flight.tlog")))
        m = Mission(st, spec, MissionConfig(wait_timeout_s=30.0))
        state: dict = {}

        def hook(m):
            if m.phase == Phase.FLY and m.mission_time() >= 6.0 and "killed" not in state:
                state["killed"] = time.monotonic()
                procs[0].send_signal(signal.SIGKILL)
            if "killed" in state and "lost" not in state and 1 in m.lost_ever:
                state["lost"] = time.monotonic()

        fly_then_stop(st, m, procs, max_wall_s=90.0, on_step=hook)
    assert "lost" in state, m.events
    assert m.lost_ever == [1] and m.promotions and m.promotions[0][1] == 1 and m.promotions[0][2] in (2, 3), m.events
    assert state["lost"] - state["killed"] < 0.050, f"reported lost {1e3 * (state['lost'] - state['killed']):.1f} ms"
    assert m.phase == Phase.DONE, m.error
    print(f"kill -> lost: {1e3 * (state['lost'] - state['killed']):.1f} ms wall")


@pytest.mark.timeout(60)
def test_hung_sitl_is_lost_within_its_lease(tmp_path):
    """SIGSTOP: the process holds its TCP connection but stops answering; the router expires its session after
    the lease it announced (--zenoh-lease 1) and the ground station's link reports both vehicles lost."""
    with router() as ep:
        a = sitl(tmp_path, "a", "paper-s1", 0, 2, ["--zenoh", ep, "--group", "h", "--zenoh-lease", "1"])
        link = GcsLink.open([f"zenoh:h@{ep}"])
        try:
            tr = link.channels[0].transport
            # both heard, so both routed here (their loss is this link's to report)
            wait_until(lambda: link.receive() is not None and {1, 2} <= set(link.routes), "both vehicles", tr, 30.0)
            a.send_signal(signal.SIGSTOP)
            t0 = time.monotonic()
            lost: list[int] = []
            wait_until(lambda: link.receive() is not None and lost.extend(link.take_lost()) is None
                       and len(lost) >= 2, "both losses", tr, 10.0)
            dt = time.monotonic() - t0
        finally:
            link.close()
            stop(a)
    assert sorted(lost) == [1, 2] and not tr.alive
    # not before the lease (a stopped process is not a dead one) and within it, with Zenoh's lease check
    # period and the machine's load as the margin
    assert 0.5 < dt < 1.5, f"lost after {dt:.2f} s"
    print(f"SIGSTOP -> lost: {dt * 1e3:.0f} ms wall (lease 1 s)")
