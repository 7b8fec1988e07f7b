"""Bad links and rejoin over real UDP, swarm-sitl in its own processes: paper-s1 with `swarm-sitl --link-impair`
(20 % loss, 50 ms and 10 ms jitter both ways, in the SITL's simulated time), and a follower's process killed in
flight and started again with its sysid (`swarm-sitl -n 1 --sysid-base 3`), rejoining the formation."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from gcs.cli import main
from gcs.link import GcsLink, TlogWriter
from gcs.mission import Mission, MissionConfig, Phase
from gcs.station import Station
from link.transport import free_udp_port, free_udp_port_block
from scenarios.mission import build_plan
from scenarios.spec import load
from tests.test_gcs_e2e import ROOT, start_sitl
from tests.processes import fly_then_stop, stop

pytestmark = pytest.mark.network

SPEEDUP = 3.0


@pytest.mark.timeout(150)
def test_paper_s1_over_udp_through_an_impaired_sitl(tmp_path, capsys):
    gcs_port = free_udp_port()
    sitl = start_sitl(tmp_path, "paper-s1", gcs_port, SPEEDUP, "ardupilot",
                      ("--link-impair", "loss=0.2,delay=50ms,jitter=10ms,seed=1"))
    out = tmp_path / "run"
    try:
        code = main(["run", "paper-s1", "--out", str(out), "--connect", f"udpin:127.0.0.1:{gcs_port}", "--quiet",
                     "--no-plots", "--wait-timeout", "30"])
    finally:
        stop(sitl)
    text = capsys.readouterr()
    m = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else {}
    assert code == 0, text.err + json.dumps(m) + (tmp_path / "sitl.log").read_text()[-2000:]
    print(f"\nover UDP at {SPEEDUP:g}x, 20 % loss + 50 ms + 10 ms both ways (the GCS's telemetry figures): formation "
          f"RMS {m['formation_rms_m'] * 100:.2f} / max {m['formation_max_m'] * 100:.2f} cm, leader RMS "
          f"{m['leader_tracking_rms_m'] * 100:.2f} cm")
    assert m["outcome"] == "COMPLETE" and m["lost"] == []
    # the telemetry figures (a lost sample held counts its motion as error: 0.5-0.7 cm RMS in the harness), with
    # the UDP tests' 2x slack for the machine's load
    assert m["formation_rms_m"] < 2 * 0.01 and m["leader_tracking_rms_m"] < 2 * 0.01


REJOIN_SPEEDUP = 2.0  # the restarted process boots in 2-5 s of wall time here: at 3x the formation had flown too far


def _sitl(tmp_path: Path, name: str, pads, sysid_base: int, port_base: int, gcs_port: int) -> subprocess.Popen:
    f = tmp_path / f"{name}.json"
    f.write_text(json.dumps(pads))
    cmd = [sys.executable, "-m", "agents.cli", "-n", str(len(pads)), "--sysid-base", str(sysid_base),
           "--layout", str(f), "--speedup", str(REJOIN_SPEEDUP), "--quiet", "--duration", "400", "--gcs",
           f"127.0.0.1:{gcs_port}", "--bind", "127.0.0.1", "--base-port", str(port_base)]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=open(tmp_path / f"{name}.log", "w"), stderr=subprocess.STDOUT)


@pytest.mark.timeout(150)
def test_a_killed_sitl_restarted_with_the_same_sysid_rejoins_over_udp(tmp_path):
    pads = build_plan(load("paper-s1")).spawn_ned_m.tolist()
    port = free_udp_port()
    base = free_udp_port_block(3)  # one block for both processes: two blocks drawn unbound could overlap
    procs = [_sitl(tmp_path, "a", pads[:2], 1, base, port), _sitl(tmp_path, "b", pads[2:], 3, base + 2, port)]
    link = GcsLink.open([f"udpin:127.0.0.1:{port}"], tlog=TlogWriter(tmp_path / "flight.tlog"))
    st = Station(link, lost_timeout_s=1.5)
    m = Mission(st, load("paper-s1"), MissionConfig(wait_timeout_s=30.0))  # the safety filter on
    state: dict = {}

    def on_step(mission):
        tm = mission.mission_time()
        if mission.phase == Phase.FLY and "killed" not in state and tm >= 3.0:  # climbing, near the end of take-off
            procs[1].send_signal(signal.SIGKILL)
            procs[1].wait(timeout=5)
            state["killed"] = tm
        if "killed" in state and "restarted" not in state and 3 in mission.formation.dropped:
            procs.append(_sitl(tmp_path, "b2", pads[2:], 3, free_udp_port_block(1), port))
            state["restarted"] = tm

    fly_then_stop(st, m, procs, max_wall_s=120.0, on_step=on_step)
    events = [e.line() for e in m.events]
    # lost once when killed, and maybe again while the new process boots (its boot HEARTBEAT is 1 Hz of wall time)
    assert m.phase == Phase.DONE and set(m.lost_ever) == {3} and m.rejoined == [3], (m.error, events)
    assert [f.sysid for f in m.followers] == [2, 3] and set(m.end_state.values()) == {"disarmed"}, m.end_state
    assert any("vehicle 3 rejoined the formation" in e for e in events)
    assert m.succeeded and m.lost_for_good == [], (m.error, events)  # lost, back and flown: the mission completes
    print(f"\nrejoin over UDP: killed at {state['killed']:.1f} s, restarted at {state['restarted']:.1f} s; "
          + "; ".join(e for e in events if "vehicle 3" in e or "formation" in e))
    tr = m.formation.transition
    if tr.t0_s + tr.duration_s <= m.formation.plan.t_land_start_s:
        assert m.form_err_m[3] < 0.05  # in its new slot when the flight ended
    else:  # the restarted process booted slowly (a loaded machine): still on its way when the landing began
        print(f"(its transition ends at {tr.t0_s + tr.duration_s:.1f} s, after the landing starts: slot not checked;"
              f" the harness test checks it)")
