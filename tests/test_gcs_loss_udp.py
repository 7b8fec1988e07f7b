"""Vehicle loss over real UDP with swarm-sitl in separate processes: the vehicles that will go silent run in
their own swarm-sitl process, which the test kills mid-flight (a real, abrupt silence).  Two processes also
means two simulated clocks started at different wall times: the fleet maps both onto one fleet time."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from gcs.link import GcsLink
from gcs.mission import Mission, MissionConfig, Phase
from gcs.station import Station
from scenarios.mission import build_plan
from scenarios.spec import load
from gcs.link import TlogWriter
from tests.test_gcs_e2e import ROOT, check_thresholds, free_port_block, free_udp_port
from tests.processes import fly_then_stop

pytestmark = pytest.mark.network


def sitl(tmp_path, name, pads, sysid_base, gcs_port, speedup):
    f = tmp_path / f"{name}.json"
    f.write_text(json.dumps(pads))
    cmd = [sys.executable, "-m", "agents.cli", "-n", str(len(pads)), "--sysid-base", str(sysid_base),
           "--gcs", f"127.0.0.1:{gcs_port}", "--bind", "127.0.0.1", "--base-port", str(free_port_block(len(pads))),
           "--layout", str(f), "--speedup", str(speedup), "--quiet", "--duration", "400"]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=open(tmp_path / f"{name}.log", "w"), stderr=subprocess.STDOUT)


def run(tmp_path, scenario, split, kill_at_s, kill, speedup=5.0, safety=True):
    """Vehicles [0, split) in process A, [split, n) in process B; `kill` (0: A, 1: B) is killed at mission
    time kill_at_s.  The safety filter (on unless `safety` is False): a killed vehicle is an obstacle where its
    own failsafe would fly it (docs/safety.md, lost vehicles)."""
    spec = load(scenario).replace(safety=safety)
    pads = build_plan(spec).spawn_ned_m.tolist()
    port = free_udp_port()
    procs = [sitl(tmp_path, "a", pads[:split], 1, port, speedup),
             sitl(tmp_path, "b", pads[split:], split + 1, port, speedup)]
    st = Station(GcsLink.open([f"udpin:127.0.0.1:{port}"], tlog=TlogWriter(tmp_path / "flight.tlog")))
    m = Mission(st, spec, MissionConfig(wait_timeout_s=30.0))
    state = {}

    def hook(m):
        if m.phase == Phase.FLY and m.mission_time() >= kill_at_s and "killed" not in state:
            procs[kill].kill()
            state["killed"] = m.mission_time()
            state["victims"] = list(range(1, split + 1)) if kill == 0 else list(range(split + 1, spec.n_vehicles + 1))
        if "killed" in state and "reported" not in state and set(state["victims"]) <= set(m.lost_ever):
            state["reported"] = m.mission_time()

    fly_then_stop(st, m, procs, max_wall_s=90.0, on_step=hook)
    return m, state


@pytest.mark.timeout(120)
def test_follower_silent_is_reported_within_3_s_and_the_others_keep_formation(tmp_path):
    # the safety filter OFF (a loosening, named): killed mid-leg while the formation brakes, the follower
    # (ArduPilot) holds that braking attitude for GUID_TIMEOUT and flies back towards the leader; the filter
    # (rightly) moves the leader for it (the same loss on the harness: 2.9 cm of formation error), which this 5 cm
    # bound on the formation counts against it.  Filter on, after the fleet's clock tracking followed the second
    # process's drift (gcs/fleet.py): 6 of 6 runs within 5 cm at load 2.3-3.2 (0.63, 4.12, 4.85 cm in the three
    # printed), too near the bound for CI; before it, 1 of 4 at load 7-10 (13.5 cm in one).
    m, state = run(tmp_path, "paper-s1-d1", split=2, kill_at_s=14.0, kill=1, safety=False)
    assert m.phase == Phase.DONE, m.error
    assert state["reported"] - state["killed"] < 3.0
    assert [f.sysid for f in m.followers] == [2] and m.leader.sysid == 1
    # the remaining follower kept its slot: its formation error from 2 s after the loss to the landing
    t0 = m.t0_s + state["killed"] + 2.0
    t1 = m.t0_s + m.plan.t_land_start_s
    lead = np.array(m.rec.pos[1])
    fol = np.array(m.rec.pos[2])
    w = (fol[:, 0] > t0) & (fol[:, 0] < t1)
    assert w.sum() > 100
    # leader and follower of one process share sample times: compare sample by sample
    idx = np.searchsorted(lead[:, 0], fol[w, 0])
    d = fol[w, 1:3] - lead[np.clip(idx, 0, len(lead) - 1), 1:3]
    slot = m.plan.slot_final_frd_m[m.formation.rows[2], :2]
    err = float(np.max(np.linalg.norm(d - slot, axis=1)))
    print(f"\nformation max after the loss {100 * err:.2f} cm; reported lost "
          f"{state['reported'] - state['killed']:.2f} s after the kill")
    check_thresholds({"formation_max_after_loss_m": err}, tmp_path / "flight.tlog", {"formation max": err < 0.05})


@pytest.mark.timeout(120)
def test_leader_silent_a_follower_is_promoted_and_the_formation_reforms_within_10_s(tmp_path):
    kill_at = 6.0
    m, state = run(tmp_path, "paper-s1-d1", split=1, kill_at_s=kill_at, kill=0)
    assert m.promotions, m.events
    t_promo, lost, new = m.promotions[0]
    assert lost == 1 and new in (2, 3)
    other = 5 - new
    assert t_promo - kill_at < 3.0
    pl = np.array(m.rec.pos[new])
    po = np.array(m.rec.pos[other])
    n = min(len(pl), len(po))
    d = po[:n, 1:4] - pl[:n, 1:4]
    t = pl[:n, 0] - m.t0_s
    after = t > kill_at
    assert np.min(np.linalg.norm(d[after], axis=1)) > 0.5
    # re-formed: within 10 s of the loss the follower sits on its new slot (error < 10 cm) and stays there
    goal = m.transition.goal_frd_m[0]  # leader heading 0 in paper-s1-d1: heading frame = NED
    err = np.linalg.norm(d[:, :2] - goal[:2], axis=1)
    window = (t > kill_at + 10.0) & (t < m.plan.t_land_start_s)
    assert window.sum() > 50
    worst = float(err[window].max())
    check_thresholds({"reformed_error_m": worst}, tmp_path / "flight.tlog", {"re-formed": worst < 0.1})
    assert m.phase == Phase.DONE
