"""The GCS mission end to end against the real firmware (agents.SwarmSitl) on the in-memory link of the deterministic
harness (tests/harness.py), stepped in turn in simulated time (no sockets, no wall clock): phases, metrics from
telemetry, mixed ArduPilot/PX4, follower loss, leader promotion, Ctrl-C landing, shape change."""
from __future__ import annotations

import json

import numpy as np
import pytest

from gcs import report
from gcs.mission import Phase
from scenarios.metrics import pair_distances
from scenarios.spec import load
from tests import harness


def fly(h: harness.Harness, t_max_s: float, hook=None) -> np.ndarray:
    """Step vehicles and GCS in turn until the mission ends (bounded by t_max_s simulated); `hook(m)` after each
    step; returns the true positions (every 4th step)."""
    return h.run(t_max_s, before_step=None if hook is None else (lambda k: k and hook(h.mission)))


def pos(h: harness.Harness) -> np.ndarray:
    return h.swarm.fleet.state.pos_ned_m


@pytest.mark.timeout(240)
def test_paper_s1_mixed_ardupilot_px4_meets_thresholds(harness_flights):
    """The harness's mixed-personality paper-s1 flight (the session's, shared with tests/test_golden.py: the same
    deterministic run), with the core issue's thresholds and the failsafe and hover checks."""
    f = harness_flights.fly("paper-s1", ["ardupilot", "px4", "ardupilot"])
    spec, m, metrics, p = f["spec"], f["mission"], f["metrics"], f["positions"]
    assert m.phase == Phase.DONE, (m.error, m.events[-3:])
    assert m.succeeded and not any(f["armed"])
    assert metrics["outcome"] == "COMPLETE"
    # the failsafe timeouts as read from each firmware's typed parameters (PX4's COM_DL_LOSS_T is an INT32)
    assert any("FS_GCS_ENABLE=5 after 5 s" in e and "NAV_DLL_ACT=3 after 10 s" in e for e in metrics["events"])
    assert abs(metrics["pwm_hover_us"] - 1500.0) < 20.0
    assert metrics["leader_tracking_rms_m"] < 0.01 and metrics["leader_tracking_max_m"] < 0.03
    assert metrics["formation_settle_s"] < 15.0
    assert metrics["formation_rms_m"] < 0.01 and metrics["formation_max_m"] < 0.05
    assert metrics["min_pair_distance_after_settle_m"] > spec.spacing_m - 0.15
    assert pair_distances(p).min() > 0.5  # co-located start (pads 0.8 m) included
    saved = json.loads((f["out"] / "metrics.json").read_text())
    assert sorted(saved["vehicles"]) == [1, 2, 3]
    # a perfect link: every position sample is fresh at every instant, so the figures over fresh samples only
    # are the figures (the lossy link's are in tests/test_link_impair_flight.py)
    assert metrics["formation_rms_fresh_m"] == metrics["formation_rms_m"]
    assert metrics["formation_max_fresh_m"] == metrics["formation_max_m"]
    assert "formation max at fresh samples" in report.summary_table(metrics)  # (swarm-sim's have no such key)


@pytest.mark.timeout(10)
def test_the_age_of_a_held_sample_is_the_time_since_it_was_taken():
    samples = [(10.5, 1.0), (10.25, 0.0), (10.625, 2.0)]  # (receive time, value), in any order: t0 = 10.0
    grid = np.array([0.0, 0.25, 0.375, 0.5, 0.625, 0.75, 1.0])  # (binary fractions: exact)
    held, age = report._zoh(samples, grid, 1, 10.0, with_age=True)
    assert np.isinf(age[0]) and list(age[1:]) == [0.0, 0.125, 0.0, 0.0, 0.125, 0.375]
    assert list(held[:, 0]) == [0.0, 0.0, 0.0, 1.0, 2.0, 2.0, 2.0]  # the same hold (before the first: the first)
    assert np.array_equal(held, report._zoh(samples, grid, 1, 10.0))
    assert np.all(np.isinf(report._zoh([], grid, 1, 10.0, with_age=True)[1]))


@pytest.mark.timeout(10)
def test_a_lost_vehicle_leaves_the_pair_distances_until_it_is_heard_again():
    """Vehicle 2 reports from 3 m east of 1 and vehicle 3 from 0.2 m north of 1 until its last sample at 1.0 s;
    the GCS declares 3 lost at 1.5 s, and 3 reports again at 3.0 s (a rejoin) from 0.5 m north.  The pair distances
    leave 3 out from its loss until its next sample; min_distance_to_lost_m measures it apart."""
    grid = np.arange(0.0, 4.01, 0.5)  # mission time
    k = grid.size
    age = np.zeros((k, 3))
    age[:, 2] = np.where(grid < 3.0, grid - np.minimum(grid, 1.0), 0.0)  # held from 1.0 s until 3.0 s
    pos = np.zeros((k, 3, 3))
    pos[:, 1, 1] = 3.0
    pos[:, 2, 0] = np.where(grid < 3.0, 0.2, 0.5)
    log = report.GcsLog(grid, [1, 2, 3], pos, np.zeros((k, 3, 4)), np.zeros((k, 3, 4)), np.ones((k, 3), bool),
                        np.zeros((k, 3)), np.zeros(k), age)
    present = report.present_mask(log, [(1.5, 3), (0.7, 9)])  # (9: not in the log)
    assert present[:, :2].all()
    assert present[:, 2].tolist() == [g < 1.5 or g >= 3.0 for g in grid]
    d = pair_distances(pos, present)
    assert np.allclose(d[(grid < 1.5)], 0.2) and np.allclose(d[(grid >= 1.5) & (grid < 3.0)], 3.0)
    assert np.allclose(d[grid >= 3.0], 0.5)
    assert report.lost_clearance(pos, present) == pytest.approx(0.2)  # 1 to 3's last report
    assert report.lost_clearance(pos, np.ones((k, 3), bool)) is None
    age[:, 2] = np.where(grid < 3.0, age[:, 2], grid - np.minimum(grid, 3.0))  # silent again after 3.0 s
    lost_twice = report.present_mask(log, [(1.5, 3), (3.5, 3)])  # and lost again at 3.5 s
    assert lost_twice[:, 2].tolist() == [g < 1.5 or 3.0 <= g < 3.5 for g in grid]


@pytest.mark.timeout(10)
def test_the_leader_of_each_instant_is_the_one_that_flew_the_reference():
    """Vehicle 1 leads until 1.0 s, vehicle 3 after its promotion: the leader's positions (for the leader's
    tracking figures) are 1's, then 3's, by the recorded reference's sysid; None without a promotion."""
    from types import SimpleNamespace

    grid = np.arange(0.0, 2.01, 0.5)
    k = grid.size
    pos = np.zeros((k, 3, 3))
    pos[:, :, 0] = [1.0, 2.0, 3.0]  # north = the sysid
    log = report.GcsLog(grid, [1, 2, 3], pos, np.zeros((k, 3, 4)), np.zeros((k, 3, 4)), np.ones((k, 3), bool),
                        np.zeros((k, 3)), np.zeros(k), np.zeros((k, 3)))
    # (mission time, x, y, z, yaw, the leader's sysid), as gcs.commander records it
    rec = SimpleNamespace(leader_ref=[(0.25, 0, 0, 0, 0, 1), (0.75, 0, 0, 0, 0, 1), (1.0, 0, 0, 0, 0, 3),
                                      (1.5, 0, 0, 0, 0, 3)])
    m = SimpleNamespace(promotions=[(1.0, 1, 3)], rec=rec, t0_s=100.0)
    lead = report.leader_positions(log, m, pos)
    assert lead[:, 0].tolist() == [1.0, 1.0, 3.0, 3.0, 3.0]  # (before the first: the first)
    assert report.leader_positions(log, SimpleNamespace(promotions=[], rec=rec, t0_s=100.0), pos) is None


@pytest.mark.timeout(60)
def test_follower_loss_reported_and_others_keep_formation():
    # the safety filter on: the lost follower is an obstacle where its own failsafe flies it (flight.safety's
    # UncontrolledVehicles, docs/safety.md); the others keep their own slots
    spec = load("paper-s1-d1")
    h = harness.build(spec, personalities=["px4", "ardupilot", "ardupilot"])
    state = {}

    def hook(m):
        if m.phase == Phase.FLY and m.mission_time() > 12.0 and "silenced" not in state:
            state["silenced"] = h.swarm.t_s
            state["victim"] = m.followers[0].sysid
            h.cut(state["victim"])
        if "silenced" in state and "reported" not in state and state["victim"] in m.lost_ever:
            state["reported"] = h.swarm.t_s - state["silenced"]
        if "reported" in state and m.phase == Phase.FLY and m.followers:
            state.setdefault("errs", []).append(max(m.form_err_m[f.sysid] for f in m.followers))

    try:
        fly(h, 60.0, hook)
    finally:
        h.close()
    m = h.mission
    assert state["reported"] < 3.0
    assert m.phase == Phase.DONE and not m.succeeded  # landed, but a vehicle was lost
    assert max(state["errs"]) < 0.05
    assert [f.sysid for f in m.followers] and state["victim"] not in [f.sysid for f in m.followers]


@pytest.mark.timeout(60)
def test_leader_loss_promotes_follower_and_reforms_within_10_s():
    h = harness.build(load("paper-s1-d1"))
    state = {}

    def hook(m):
        if m.phase == Phase.FLY and m.mission_time() > 14.0 and "silenced" not in state:
            state["silenced"] = m.mission_time()
            state["victim"] = m.leader.sysid
            h.cut(m.leader.sysid)
        if m.promotions and "promoted" not in state:
            state["promoted"] = m.mission_time()
        if "promoted" in state and m.transition is not None and "formed" not in state:
            f = m.followers[0]
            if m.transition.done(m.mission_time()) and m.form_err_m.get(f.sysid, 1.0) < 0.1:
                state["formed"] = m.mission_time()
        if "silenced" in state and m.phase == Phase.FLY:
            live = [i for i in range(3) if i != state["victim"] - 1]
            state["min_d"] = min(state.get("min_d", 99.0), float(np.linalg.norm(pos(h)[live[0]] - pos(h)[live[1]])))

    try:
        fly(h, 70.0, hook)
    finally:
        h.close()
    assert state["promoted"] - state["silenced"] < 3.0
    assert state["formed"] - state["silenced"] < 10.0
    assert state["min_d"] > 0.5
    assert h.mission.phase == Phase.DONE and not any(a for i, a in enumerate(h.armed()) if i != state["victim"] - 1)


@pytest.mark.timeout(180)
def test_half_a_lattice_lost_with_its_leader_the_rest_keep_their_places_and_land_clear_of_it():
    """examples/hex-100.toml's lattice at 19 vehicles; at 12 s (on the path) vehicles 1-9, the leader among them,
    fall silent and deaf at once (a host's link gone) and fly on by ArduPilot's own failsafes: their last attitude
    target, then level at their speed, then LAND, through where the others are.  The ground station promotes
    vehicle 10 within 3 s; the hex about it would end after the landing has begun, so the others keep their places
    about it.  The safety filter keeps every live vehicle r_safe from the lost ones' true tracks; the followers it
    held back land where they are, moving with the leader and not towards their slots (in a flight of 37 losing
    18, one was flown across the ground to 0.107 m from a landed one: docs/safety.md), the formation's landing
    moves clear of where the lost ones may rest (3.5 m), and every live vehicle is down and disarmed by the mission
    (none left to its LAND mode).  metrics.json leaves the lost out of the pair distances from their loss on (their
    held samples are 10 s old by the end), measures the leader's tracking on vehicle 10 once it leads, and has the
    re-formed formation's figures."""
    n, k = 19, 9
    spec = load("examples/hex-100.toml").replace(n_vehicles=n)
    h = harness.build(spec)
    state = {}

    def hook(m):
        if m.phase == Phase.FLY and m.mission_time() > 12.0 and "cut" not in state:
            state["cut"] = m.mission_time()
            state["k"] = len(h.positions)
            for sid in range(1, k + 1):
                h.cut(sid)
        if "land" not in state and m.phase == Phase.FLY and m.mission_time() >= m.plan.t_land_start_s:
            state["land"] = pos(h).copy()  # (the truth as the landing begins)

    try:
        fly(h, 80.0, hook)
    finally:
        h.close()
    m = h.mission
    r_safe = spec.r_safe_for(m.cfg.airframe)
    metrics = report.compute(m, report.build_log(m))
    events = [e.line() for e in m.events]
    (t_promo, old, new), = m.promotions
    assert (old, new) == (1, k + 1) and t_promo - state["cut"] < 3.0, events
    assert any("keep their places about the new leader" in e for e in events), events
    assert any(f"clear of where the {k} vehicles" in e for e in events), events
    held = next(e for e in events if "land where they are" in e)
    held = [int(s) for s in held.split("followers ")[1].split(" are over")[0].split(", ")]
    moved = pos(h)[:, :2] - state["land"][:, :2]  # over the landing, the shift included
    assert len(held) >= 2 and np.abs(moved[np.array(held) - 1] - moved[k]).max() < 0.2, (held, moved)
    assert m.phase == Phase.DONE and not any("still in the air" in e for e in events), events
    assert not any(h.armed()) and np.all(pos(h)[k:, 2] > -0.05)  # every live vehicle down, disarmed
    p = np.array(h.positions[state["k"]:])  # the truth, every 4th step, from the cut on
    to_lost = np.linalg.norm(p[:, k:, None] - p[:, None, :k], axis=3)
    live = np.linalg.norm(p[:, k:, None] - p[:, None, k:], axis=3)[:, ~np.eye(n - k, dtype=bool)]
    assert to_lost.min() >= r_safe and live.min() >= r_safe, (to_lost.min(), live.min())
    assert np.linalg.norm(p[-1, k:, None, :2] - p[-1, None, :k, :2], axis=2).min() >= r_safe  # landed apart
    assert metrics["min_pair_distance_m"] >= r_safe and metrics["min_distance_to_lost_m"] is not None
    assert metrics["leader_tracking_max_m"] < 0.1  # the leader of the moment's (4.9 cm; the lost one's: metres)
    ref = metrics["reformed"]
    assert ref["leader"] == k + 1 and ref["followers"] == n - k - 1 and ref["formation_rms_m"] is not None


@pytest.mark.timeout(30)
def test_ctrl_c_lands_in_formation_and_disarms():
    h = harness.build(load("paper-s1-d1"))

    def hook(m):
        if m.phase == Phase.FLY and m.mission_time() > 10.0 and not m.landing_requested:
            m.request_land()

    try:
        fly(h, 40.0, hook)
    finally:
        h.close()
    m = h.mission
    assert m.phase == Phase.DONE and m.aborted and not m.succeeded
    assert not any(h.armed()) and np.all(pos(h)[:, 2] > -0.05)
    assert h.swarm.t_s < 25.0  # well before the 36 s mission would have ended


@pytest.mark.timeout(30)
def test_shape_change_in_flight_keeps_pairs_apart():
    h = harness.build(load("paper-s1-d1").replace(n_vehicles=4))
    state = {"min_d": 99.0}

    def hook(m):
        if m.phase == Phase.FLY and m.mission_time() > 9.0 and "changed" not in state:
            state["changed"] = True
            m.set_formation("line", 1.5)
        if "changed" in state:
            d = pos(h)[:, None, :] - pos(h)[None, :, :]
            dist = np.sqrt((d * d).sum(-1)) + np.eye(4) * 99
            state["min_d"] = min(state["min_d"], float(dist.min()))
            if m.transition is not None and m.transition.done(m.mission_time()) and "err" not in state \
                    and m.mission_time() > m.transition.t0_s + m.transition.duration_s + 2:
                state["err"] = max(m.form_err_m.values())

    try:
        fly(h, 30.0, hook)
    finally:
        h.close()
    assert state["min_d"] > 0.5
    assert state["err"] < 0.05


@pytest.mark.timeout(60)
def test_single_vehicle_and_extra_vehicles_left_alone():
    # one vehicle: the leader alone flies the path
    h = harness.build(load("paper-s1").replace(n_vehicles=1))
    try:
        fly(h, 60.0)
    finally:
        h.close()
    m = h.mission
    assert m.succeeded, (m.error, m.events[-3:])
    assert report.compute(m, report.build_log(m))["leader_tracking_max_m"] < 0.03
    # four vehicles heard, the scenario needs three: the fourth is never commanded nor armed
    h = harness.build(load("paper-s1-d1"), extra_spawn_ned_m=[[5.0, 5.0, 0.0]])
    fourth = h.swarm.vehicles[3]
    boot = (fourth.mode, fourth.params["GUID_OPTIONS"])
    try:
        fly(h, 60.0)
    finally:
        h.close()
    assert h.mission.succeeded and [v.sysid for v in h.mission.participants] == [1, 2, 3]
    assert fourth.setpoints.any_t_s == -np.inf and (fourth.mode, fourth.params["GUID_OPTIONS"]) == boot
    assert fourth.params.get("FS_GCS_ENABLE") == 0.0 and not fourth.armed and fourth.modes.armed_at_s == 0.0


@pytest.mark.timeout(30)
def test_ctrl_c_during_the_spread_freezes_the_slots():
    h = harness.build(load("paper-s1"))
    state = {}

    def hook(m):
        if m.phase == Phase.FLY and m.mission_time() > 4.0 and not m.landing_requested:
            m.request_land()
            state["d"] = np.linalg.norm(pos(h)[1:, :2] - pos(h)[0, :2], axis=1)

    try:
        fly(h, 40.0, hook)
    finally:
        h.close()
    assert h.mission.phase == Phase.DONE and not any(h.armed())
    final = np.linalg.norm(pos(h)[1:, :2] - pos(h)[0, :2], axis=1)
    assert np.all(final < state["d"] + 0.5) and np.all(final < 5.0)  # stopped spreading (10 m otherwise)
