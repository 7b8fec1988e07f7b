"""The GCS mission end to end against tests/fake_swarm.py's fake vehicles on an in-memory network, stepped in turn in
simulated time (deterministic: no sockets, no wall clock): phases, metrics from telemetry, mixed ArduPilot/PX4,
follower loss, leader promotion, Ctrl-C landing, shape change."""
from __future__ import annotations

import json

import numpy as np
import pytest

from gcs import report
from gcs.link import GcsLink, TlogWriter
from gcs.mission import Mission, MissionConfig, Phase
from gcs.station import Station
from link.transport import MemoryNetwork
from scenarios.metrics import pair_distances
from scenarios.mission import build_plan
from scenarios.spec import load
from tests.clock import SimClock
from tests.fake_swarm import FakeSwarm


def rig(spec, personalities=None, spawn=None, tlog=None, cfg=None, clock=None):
    net = MemoryNetwork()
    clock = clock or SimClock()
    st = Station(GcsLink.open(["mem:gcs:14550"], network=net, tlog=tlog), wall_clock=clock)
    n = spec.n_vehicles
    spawn = build_plan(spec).spawn_ned_m if spawn is None else spawn
    swarm = FakeSwarm([net.endpoint(("veh", 18570 + i)) for i in range(n)], ("gcs", 14550),
                      personalities=personalities, spawn_ned_m=spawn)
    m = Mission(st, spec, cfg or MissionConfig(control_hz=50.0))
    return st, swarm, clock, m


def fly(st, swarm, clock, m, t_max_s, dt_s=0.005, hook=None):
    """Step vehicles and GCS in turn until the mission ends (bounded by t_max_s simulated)."""
    positions = []
    for k in range(int(t_max_s / dt_s)):
        swarm.step(dt_s)
        clock.t = swarm.t_s
        m.step(st.poll())
        if k % 4 == 0:
            positions.append(swarm.pos.copy())
        if hook is not None:
            hook(m, swarm)
        if m.finished:
            break
    return np.array(positions)


@pytest.mark.timeout(60)
def test_paper_s1_mixed_ardupilot_px4_meets_thresholds(tmp_path):
    spec = load("paper-s1")
    clock = SimClock()
    tlog = TlogWriter(tmp_path / "flight.tlog", wall_clock=clock)
    st, swarm, clock, m = rig(spec, personalities=["ardupilot", "px4", "ardupilot"], tlog=tlog, clock=clock)
    pos = fly(st, swarm, clock, m, 60.0)
    assert m.phase == Phase.DONE, (m.error, m.events[-3:])
    assert m.succeeded and not swarm.armed.any()
    metrics, written = report.write_outputs(m, tmp_path, plots=False)
    st.close()
    assert metrics["outcome"] == "COMPLETE"
    # the core issue's thresholds (the fake vehicles' attitude loop is ideal; these are not 2x-slack figures)
    assert metrics["leader_tracking_rms_m"] < 0.01 and metrics["leader_tracking_max_m"] < 0.03
    assert metrics["formation_settle_s"] < 15.0
    assert metrics["formation_rms_m"] < 0.01 and metrics["formation_max_m"] < 0.05
    assert metrics["min_pair_distance_after_settle_m"] > spec.spacing_m - 0.15
    assert pair_distances(pos).min() > 0.5  # co-located start (pads 0.8 m) included
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["vehicles"] == [1, 2, 3] or sorted(saved["vehicles"]) == [1, 2, 3]


@pytest.mark.timeout(60)
def test_follower_loss_reported_and_others_keep_formation():
    # safety filter off: at d = 1 m it would (rightly) move the others away from the lost follower, an obstacle
    # of growing uncertainty (tests/test_safety.py); here the others must keep their own slots
    spec = load("paper-s1-d1").replace(safety=False)
    st, swarm, clock, m = rig(spec, personalities=["px4", "ardupilot", "ardupilot"])
    state = {}

    def hook(m, swarm):
        tm = m.mission_time()
        if m.phase == Phase.FLY and tm > 12.0 and "silenced" not in state:
            state["silenced"] = swarm.t_s
            victim = m.followers[0].sysid
            state["victim"] = victim
            swarm.silent[victim - 1] = True
            swarm.deaf[victim - 1] = True
        if "silenced" in state and "reported" not in state and state["victim"] in m.lost_ever:
            state["reported"] = swarm.t_s - state["silenced"]
        if "reported" in state and m.phase == Phase.FLY and m.followers:
            state.setdefault("errs", []).append(max(m.form_err_m[f.sysid] for f in m.followers))

    fly(st, swarm, clock, m, 60.0, hook=hook)
    assert state["reported"] < 3.0
    assert m.phase == Phase.DONE and not m.succeeded  # landed, but a vehicle was lost
    assert max(state["errs"]) < 0.05
    assert [f.sysid for f in m.followers] and state["victim"] not in [f.sysid for f in m.followers]


@pytest.mark.timeout(60)
def test_leader_loss_promotes_follower_and_reforms_within_10_s():
    spec = load("paper-s1-d1")
    st, swarm, clock, m = rig(spec)
    state = {}

    def hook(m, swarm):
        if m.phase == Phase.FLY and m.mission_time() > 14.0 and "silenced" not in state:
            state["silenced"] = m.mission_time()
            swarm.silent[m.leader.sysid - 1] = True
            swarm.deaf[m.leader.sysid - 1] = True
        if m.promotions and "promoted" not in state:
            state["promoted"] = m.mission_time()
        if "promoted" in state and m.transition is not None and "formed" not in state:
            f = m.followers[0]
            if m.transition.done(m.mission_time()) and m.form_err_m.get(f.sysid, 1.0) < 0.1:
                state["formed"] = m.mission_time()
        if "silenced" in state and m.phase == Phase.FLY:
            live = [i for i in range(3) if not swarm.silent[i]]
            state["min_d"] = min(state.get("min_d", 99.0), float(np.linalg.norm(swarm.pos[live[0]] - swarm.pos[live[1]])))

    fly(st, swarm, clock, m, 70.0, hook=hook)
    assert state["promoted"] - state["silenced"] < 3.0
    assert state["formed"] - state["silenced"] < 10.0
    assert state["min_d"] > 0.5
    assert m.phase == Phase.DONE and not any(swarm.armed[i] for i in range(3) if not swarm.silent[i])


@pytest.mark.timeout(30)
def test_ctrl_c_lands_in_formation_and_disarms():
    spec = load("paper-s1-d1")
    st, swarm, clock, m = rig(spec)

    def hook(m, swarm):
        if m.phase == Phase.FLY and m.mission_time() > 10.0 and not m.landing_requested:
            m.request_land()

    t0 = swarm.t_s
    fly(st, swarm, clock, m, 40.0, hook=hook)
    assert m.phase == Phase.DONE and m.aborted and not m.succeeded
    assert not swarm.armed.any() and np.all(swarm.pos[:, 2] > -0.05)
    assert swarm.t_s - t0 < 25.0  # well before the 36 s mission would have ended


@pytest.mark.timeout(30)
def test_shape_change_in_flight_keeps_pairs_apart():
    spec = load("paper-s1-d1").replace(n_vehicles=4)
    st, swarm, clock, m = rig(spec)
    state = {"min_d": 99.0}

    def hook(m, swarm):
        if m.phase == Phase.FLY and m.mission_time() > 9.0 and "changed" not in state:
            state["changed"] = True
            m.set_formation("line", 1.5)
        if "changed" in state:
            d = swarm.pos[:, None, :] - swarm.pos[None, :, :]
            dist = np.sqrt((d * d).sum(-1)) + np.eye(4) * 99
            state["min_d"] = min(state["min_d"], float(dist.min()))
            if m.transition is not None and m.transition.done(m.mission_time()) and "err" not in state \
                    and m.mission_time() > m.transition.t0_s + m.transition.duration_s + 2:
                state["err"] = max(m.form_err_m.values())

    fly(st, swarm, clock, m, 30.0, hook=hook)
    assert state["min_d"] > 0.5
    assert state["err"] < 0.05


@pytest.mark.timeout(60)
def test_single_vehicle_and_extra_vehicles_left_alone():
    # one vehicle: the leader alone flies the path
    spec = load("paper-s1").replace(n_vehicles=1)
    st, swarm, clock, m = rig(spec)
    fly(st, swarm, clock, m, 60.0)
    assert m.succeeded, (m.error, m.events[-3:])
    log = report.build_log(m)
    assert report.compute(m, log)["leader_tracking_max_m"] < 0.03
    # four vehicles heard, the scenario needs three: the fourth is never commanded nor armed
    spec = load("paper-s1-d1")
    spawn = np.vstack((build_plan(spec).spawn_ned_m, [[5.0, 5.0, 0.0]]))
    net = MemoryNetwork()
    clock = SimClock()
    st = Station(GcsLink.open(["mem:gcs:14550"], network=net), wall_clock=clock)
    swarm = FakeSwarm([net.endpoint(("veh", 18570 + i)) for i in range(4)], ("gcs", 14550), spawn_ned_m=spawn)
    m = Mission(st, spec, MissionConfig(control_hz=50.0))
    fly(st, swarm, clock, m, 60.0)
    assert m.succeeded and [v.sysid for v in m.participants] == [1, 2, 3]
    assert swarm.setpoints[3] == 0 and swarm.mode[3] == 0 and swarm.params[3]["GUID_OPTIONS"] == 0.0


@pytest.mark.timeout(30)
def test_ctrl_c_during_the_spread_freezes_the_slots():
    spec = load("paper-s1")
    st, swarm, clock, m = rig(spec)
    state = {}

    def hook(m, swarm):
        if m.phase == Phase.FLY and m.mission_time() > 4.0 and not m.landing_requested:
            m.request_land()
            state["d"] = np.linalg.norm(swarm.pos[1:, :2] - swarm.pos[0, :2], axis=1)

    fly(st, swarm, clock, m, 40.0, hook=hook)
    assert m.phase == Phase.DONE and not swarm.armed.any()
    final = np.linalg.norm(swarm.pos[1:, :2] - swarm.pos[0, :2], axis=1)
    assert np.all(final < state["d"] + 0.5) and np.all(final < 5.0)  # stopped spreading (10 m otherwise)
