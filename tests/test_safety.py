"""The collision-avoidance safety filter (flight.safety): the QP's analytic answer, properties on a double
integrator, obstacles, the k-d tree against all pairs; the built-in conflict scenarios offline with the filter
on and off; one of them through the real firmware and ground station (tests/harness.py)."""
from __future__ import annotations

import json
import os
import types
from pathlib import Path

import numpy as np
import pytest

import flight.safety as safety
from flight.safety import (Box, Cylinder, SafetyConfig, SafetyFilter, UncontrolledVehicles, default_r_safe_m,
                           nearest_on_obstacles)
from model.airframe import Airframe
from scenarios import cli
from scenarios.offline import run_scenario
from scenarios.spec import ScenarioError, load

R_SAFE = default_r_safe_m()


def test_default_r_safe_is_half_a_metre_plus_the_airframe():
    assert R_SAFE == pytest.approx(0.5 + 2 * Airframe().arm_length_m)
    assert SafetyConfig().r_safe_m == pytest.approx(R_SAFE)


def test_nothing_near_leaves_every_command_bit_for_bit():
    pos = np.array([[0.0, 0.0, -1.0], [5.0, 0.0, -1.0], [0.0, 5.0, -1.0]])
    vel = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    u0 = np.array([[0.3, -0.2, 0.1], [1.0, 2.0, -0.5], [0.0, 0.0, 0.0]])
    out = SafetyFilter().filter(pos, vel, u0)
    assert out.acc_ned_m_s2 is u0 and not out.changed.any() and out.constraints == 0


def test_one_active_constraint_is_the_analytic_projection():
    """Two vehicles closing head-on: one constraint each, so the QP's answer is the projection of u0 onto its
    half-space, u = u0 - max(0, g.u0 - b) g, with b from the barrier's closed form."""
    cfg = SafetyConfig(right_hand_acc_m_s2=0.0)
    pos = np.array([[0.0, 0.0, -1.0], [1.2, 0.1, -1.0]])
    vel = np.array([[0.8, 0.0, 0.0], [-0.8, 0.0, 0.0]])
    u0 = np.array([[1.0, 0.5, 0.0], [-1.0, 0.0, 0.0]])
    out = SafetyFilter(cfg).filter(pos, vel, u0)
    dp = pos[0] - pos[1]
    d = np.linalg.norm(dp)
    n = dp / d
    dv = vel[0] - vel[1]
    alpha = 2 * cfg.brake_acc_m_s2
    tau = cfg.reaction_s
    closing = -(n @ dv)
    assert closing > 0
    h = d - cfg.d_s_m - tau * closing - closing ** 2 / (2 * alpha)
    b = 0.5 * ((cfg.gamma_s * h - closing) / (tau + closing / alpha) + (dv @ dv - closing ** 2) / d)
    g = -n
    expect = u0[0] - max(0.0, g @ u0[0] - b) * g
    assert g @ u0[0] > b  # the nominal command breaks the barrier
    np.testing.assert_allclose(out.acc_ned_m_s2[0], expect, atol=1e-9)
    assert out.changed.all() and out.change_m_s2[0] == pytest.approx(np.linalg.norm(expect - u0[0]))


def _double_integrator(filt: SafetyFilter, pos, goal, steps=1500, dt=0.01, others=None):
    """Vehicles p'' = u on a saturated PD towards their goals, through the filter; min pair distance, final error."""
    pos = np.array(pos, float)
    vel = np.zeros_like(pos)
    d_min = np.inf
    iu = np.triu_indices(len(pos), 1)
    for _ in range(steps):
        u0 = np.clip(2.0 * (goal - pos) - 2.5 * vel, -4.0, 4.0)
        u = filt.filter(pos, vel, u0, others=others).acc_ned_m_s2
        vel = vel + u * dt
        pos = pos + vel * dt
        d_min = min(d_min, np.linalg.norm(pos[:, None] - pos[None], axis=-1)[iu].min())
    return d_min, float(np.abs(pos - goal).max()), pos


@pytest.mark.timeout(30)
def test_random_crossings_keep_r_safe_and_still_arrive():
    """Property over seeded random conflicts: six vehicles swap to random goals through one 3 m square; the filter
    keeps every pair r_safe apart at every step, and everyone still reaches its goal."""
    rng = np.random.default_rng(12)
    for _ in range(3):
        start = np.column_stack((rng.permutation(6) * 1.0, np.zeros(6), -np.ones(6)))
        goal = np.column_stack((rng.permutation(6) * 1.0, np.full(6, 3.0), -np.ones(6)))
        goal = goal[::-1].copy()
        start[:, 1] = rng.uniform(-0.1, 0.1, 6)  # break the symmetry a little: still head-on conflicts
        d_min, err, _ = _double_integrator(SafetyFilter(), start, goal, steps=2500)
        assert d_min >= R_SAFE
        assert err < 0.05


def test_without_the_filter_the_same_crossing_collides():
    start = np.array([[0.0, 0.0, -1.0], [2.0, 0.0, -1.0]])
    goal = start[::-1].copy()

    class Off(SafetyFilter):
        def filter(self, pos, vel, u0, rows=None, others=None):
            return safety.SafetyOutput(u0, np.zeros(len(u0), bool), np.zeros(len(u0)), 0)

    assert _double_integrator(Off(), start, goal)[0] < 0.1
    assert _double_integrator(SafetyFilter(), start, goal)[0] >= R_SAFE


def test_nearest_points_on_cylinders_and_boxes():
    cyl = Cylinder((1.0, 2.0), 0.5, height_m=3.0)
    box = Box((4.0, -1.0, -2.0), (5.0, 1.0, 0.0))
    p = np.array([[1.0, 4.0, -1.0], [1.0, 2.0, -5.0], [3.0, 0.0, -1.0], [6.0, 2.0, -3.0]])
    _, d = nearest_on_obstacles(p, (cyl,), (box,))
    assert d[0, 0] == pytest.approx(1.5)  # beside the cylinder
    assert d[1, 0] == pytest.approx(2.0)  # above its top at 3 m
    assert d[2, 1] == pytest.approx(1.0)  # beside the box
    assert d[3, 1] == pytest.approx(np.sqrt(1.0 + 1.0 + 1.0))  # off a corner


def test_a_vehicle_stops_short_of_a_pillar_and_goes_round_it():
    filt = SafetyFilter(cylinders=(Cylinder((2.5, 0.0), 0.2),))
    pos = np.array([[0.0, 0.0, -1.0]])
    goal = np.array([[5.0, 0.0, -1.0]])
    vel = np.zeros((1, 3))
    closest = np.inf
    for _ in range(2000):
        u0 = np.clip(2.0 * (goal - pos) - 2.5 * vel, -4.0, 4.0)
        u = filt.filter(pos, vel, u0).acc_ned_m_s2
        vel = vel + u * 0.01
        pos = pos + vel * 0.01
        closest = min(closest, float(nearest_on_obstacles(pos, filt.cylinders, ())[1].min()))
    assert closest >= R_SAFE
    assert np.abs(pos - goal).max() < 0.05  # the right-hand rule took it round


def test_an_uncontrolled_vehicle_is_kept_clear_of_with_its_uncertainty():
    """A lost vehicle last seen hovering at (2, 0): a vehicle flying through its spot keeps r_safe plus the
    uncertainty radius from it."""
    cfg = SafetyConfig()
    filt = SafetyFilter(cfg)
    pos = np.array([[0.0, 0.0, -1.0]])
    vel = np.zeros((1, 3))
    goal = np.array([[4.0, 0.0, -1.0]])
    lost = np.array([2.0, 0.0, -1.0])
    worst = np.inf
    for k in range(2000):
        age = 0.5 + 0.01 * k
        others = UncontrolledVehicles(lost[None], np.zeros((1, 3)), np.array([age]))
        u0 = np.clip(2.0 * (goal - pos) - 2.5 * vel, -4.0, 4.0)
        u = filt.filter(pos, vel, u0, others=others).acc_ned_m_s2
        vel = vel + u * 0.01
        pos = pos + vel * 0.01
        radius = cfg.lost_growth_max_m
        worst = min(worst, float(np.linalg.norm(pos[0] - lost)) - radius)
    assert worst >= R_SAFE


def test_a_lost_vehicle_is_predicted_by_its_own_failsafe():
    """UncontrolledVehicles with a failsafe (the ground station's view of a lost ArduPilot vehicle): its last
    acceleration held 3 s, its speed kept until 5 s (or 1 s earlier), then a brake to a stop; the closed form of
    that flight, the radius's growth, and once it may be landing, the ground below it within reach."""
    cfg = SafetyConfig()
    filt = SafetyFilter(cfg)
    p0, v0, a0 = np.array([0.0, 0.0, -3.0]), np.array([0.5, 0.0, 0.0]), np.array([0.2, 0.0, 0.0])

    def lost(age):
        return UncontrolledVehicles(p0[None], v0[None], np.array([age]), a0[None], np.array([3.0]), np.array([5.0]),
                                    np.array([1.0]), np.array([4.0]), np.array([0.0]))

    pos, vel, radius, _ = filt.predict(lost(2.0))  # holding its last acceleration
    np.testing.assert_allclose(pos[0], p0 + v0 * 2.0 + 0.5 * a0 * 4.0)
    np.testing.assert_allclose(vel[0], v0 + a0 * 2.0)
    assert radius[0] == pytest.approx(cfg.lost_growth_max_m + cfg.lost_acc_uncertainty_m_s2 * 0.5 * 4.0)
    v3 = v0 + a0 * 3.0  # 1.1 m/s from 3 s on; braked at 4 s or at 5 s: the centre between the two
    stop = v3 * (np.linalg.norm(v3) / (2.0 * cfg.lost_brake_m_s2))
    early, late = p0 + v0 * 3.0 + 0.5 * a0 * 9.0 + v3 + stop, p0 + v0 * 3.0 + 0.5 * a0 * 9.0 + 2.0 * v3 + stop
    pos, vel, radius, growing = filt.predict(lost(9.0))
    np.testing.assert_allclose(pos[0], 0.5 * (early + late))
    np.testing.assert_allclose(vel[0], 0.0, atol=1e-12)
    assert radius[0] == pytest.approx(0.5 * np.linalg.norm(late - early) + cfg.lost_growth_max_m
                                      + cfg.lost_acc_uncertainty_m_s2 * (4.5 + 3.0 * 2.0))
    assert growing[0] == 0.0
    # landing: a vehicle at ground level below its last height is within reach, before the land time not
    below = np.array([[pos[0, 0], pos[0, 1], -0.3]])
    zero = np.zeros((1, 3))
    nominal = np.array([[0.0, 0.0, 0.0]])
    assert filt.filter(below, zero, nominal, others=lost(9.0)).changed.all()  # inside its column: pushed out
    far_up = lost(9.0)
    far_up.land_s = np.array([20.0])
    assert not filt.filter(below, zero, nominal, others=far_up).changed.any()  # 2.7 m below a hovering one


def test_a_grounded_vehicle_under_a_descending_neighbour_is_not_tilted_and_the_neighbour_gives_way():
    """Vehicle 0 on its pad, about to climb (with a sideways nominal), vehicle 1 above and beside it descending
    towards it: both nominals break the barrier.  Grounded, vehicle 0 keeps its horizontal command bit for bit
    and only its climb is held back (u_z raised to its half of the constraint's bound, at most hover thrust);
    vehicle 1 takes the whole constraint, as with an obstacle (its own braking: the closed-form projection).
    Not grounded (as before), vehicle 0 would be pushed sideways on its pad."""
    cfg = SafetyConfig(right_hand_acc_m_s2=0.0)
    filt = SafetyFilter(cfg)
    pos = np.array([[0.0, 0.0, 0.0], [0.5, 0.3, -0.9]])
    vel = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.8]])
    u0 = np.array([[0.4, -0.3, -2.0], [0.0, 0.0, 0.0]])
    out = filt.filter(pos, vel, u0, grounded=np.array([True, False]))
    dp = pos[0] - pos[1]
    d = np.linalg.norm(dp)
    n = dp / d  # from vehicle 1 to vehicle 0
    dv = vel[0] - vel[1]
    closing = -(n @ dv)
    tangential = (dv @ dv - closing ** 2) / d

    def bound(alpha):
        h = d - cfg.d_s_m - cfg.reaction_s * closing - closing ** 2 / (2 * alpha)
        return (cfg.gamma_s * h - closing) / (cfg.reaction_s + closing / alpha) + tangential

    half, whole = 0.5 * bound(2 * cfg.brake_acc_m_s2), bound(cfg.brake_acc_m_s2)
    assert -n @ u0[0] > half and n @ u0[1] > whole  # both nominals break it
    assert out.changed.all()
    assert out.acc_ned_m_s2[0, 0] == u0[0, 0] and out.acc_ned_m_s2[0, 1] == u0[0, 1]  # no tilt from the filter
    climb = (half + n[0] * u0[0, 0] + n[1] * u0[0, 1]) / -n[2]  # -n . u <= half by u_z alone
    assert out.acc_ned_m_s2[0, 2] == pytest.approx(min(max(u0[0, 2], climb), 0.0))
    assert u0[0, 2] < out.acc_ned_m_s2[0, 2] <= 0.0  # the climb held back, never pressed into the ground
    g = n  # vehicle 1's row: -n1 . u <= whole, n1 = -n
    np.testing.assert_allclose(out.acc_ned_m_s2[1], u0[1] - max(0.0, g @ u0[1] - whole) * g, atol=1e-9)
    before = filt.filter(pos, vel, u0)  # nobody grounded: vehicle 0 pushed sideways on its pad
    assert np.abs(before.acc_ned_m_s2[0, :2] - u0[0, :2]).max() > 0.1


def test_a_vehicle_heard_on_its_pad_does_not_push_a_hovering_neighbour():
    """A vehicle the ground station does not command, heard at the control rate on its pad (every report 10 ms
    old), 1.28 m below and beside a hovering one at rest: its uncertainty radius is whole from its report on,
    not grown towards the neighbour at 1 m/s (which made a barrier push the hoverer 2.3 m/s^2 away)."""
    cfg = SafetyConfig()
    filt = SafetyFilter(cfg)
    heard = UncontrolledVehicles(np.zeros((1, 3)), np.zeros((1, 3)), np.array([0.01]))
    _, _, radius, growing = filt.predict(heard)
    assert radius[0] == cfg.lost_growth_max_m and growing[0] == 0.0
    u0 = np.zeros((1, 3))
    out = filt.filter(np.array([[0.69, -0.4, -1.0]]), np.zeros((1, 3)), u0, others=heard)
    assert out.constraints == 1 and not out.changed.any() and out.acc_ned_m_s2 is u0


def test_a_rejoined_vehicle_is_a_member_of_the_scene_never_its_own_ghost():
    """The ground station's scene (gcs.commander): vehicle 3 lost and heard again from a new process on its pad.
    Out of the formation (being set up) it is an obstacle for the others, at its latest report; back in the
    formation it is a member (one slot per sysid: its state is the new process's), never an obstacle to itself,
    and grounded on its pad; the hovering leader is not."""
    from types import SimpleNamespace

    from gcs.commander import Commander
    from gcs.fleet import Fleet
    from gcs.roles import Formation

    fleet = Fleet()
    v1, v2, v3 = (fleet._add(s, 1, 3, 2) for s in (1, 2, 3))
    for v in (v1, v2, v3):  # armed (the hovering two are; vehicle 3 armed on its pad, about to lift off)
        v.armed = True
    fleet.t_s = 10.0
    fleet.local_ned_m[:3] = [[0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0]]
    fleet.origin_ned_m[:3] = [[0.69, -0.4, 0.0], [-7.0, -5.0, 0.0], [0.0, 0.0, 0.0]]
    fleet.pos_ned_m[:3] = fleet.local_ned_m[:3] + fleet.origin_ned_m[:3]
    fleet.vel_ned_m_s[:3] = 0.0
    fleet.pos_t_s[:3] = 10.0
    fm = Formation()
    fm.leader, fm.followers = v1, [v2]
    spec = load("paper-s1")
    cmd = Commander(SimpleNamespace(fleet=fleet, heartbeat_period_s=1.0), spec, Airframe(), fm, {}, stale_s=0.1,
                    cross_domain_stale_s=0.5, recording=None)
    setting_up = cmd._safety_scene(10.0, [v1.slot])
    np.testing.assert_allclose(setting_up.others.pos_ned_m, [[0.0, 0.0, 0.0]])  # vehicle 3, where it now is
    assert not cmd.ctrl.safety.filter(setting_up.pos_ned_m, setting_up.vel_ned_m_s, np.zeros((1, 3)),
                                      setting_up.rows, setting_up.others, grounded=setting_up.grounded).changed.any()
    fm.followers = [v2, v3]  # rejoined
    for slots in ([v3.slot], [v1.slot], [v2.slot, v3.slot]):
        scene = cmd._safety_scene(10.0, slots)
        assert len(scene.others.pos_ned_m) == 0  # every vehicle heard is a member: no ghost
        np.testing.assert_allclose(scene.pos_ned_m, fleet.pos_ned_m[[v1.slot, v2.slot, v3.slot]])
        assert scene.grounded.tolist() == [False, False, True]


@pytest.mark.timeout(60)
def test_the_compiled_dual_ascent_matches_its_numpy_oracle():
    """flight.safety_kernel.hildreth against hildreth_numpy on seeded random QPs (feasible and not, up to 12
    constraints per vehicle, every multiplier active or not): the same answers to 1e-12, and feasible ones."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        a, r = int(rng.integers(1, 40)), int(rng.integers(1, 13))
        g = rng.normal(size=(a, r, 3))
        g /= np.linalg.norm(g, axis=-1, keepdims=True)
        b = rng.normal(0.0, 1.0, (a, r))
        valid = rng.random((a, r)) < 0.8
        u0 = rng.normal(0.0, 2.0, (a, 3))
        got = safety.hildreth(g, np.where(valid, b, 0.0), valid, u0.copy(), 40)
        want = safety.hildreth_numpy(g, np.where(valid, b, 0.0), valid, u0.copy(), 40)
        np.testing.assert_allclose(got, want, rtol=0.0, atol=1e-12)
    # one feasible QP to convergence: every constraint met
    g = rng.normal(size=(5, 8, 3))
    g /= np.linalg.norm(g, axis=-1, keepdims=True)
    b = np.abs(rng.normal(0.0, 1.0, (5, 8)))  # u = 0 is feasible
    u = safety.hildreth(g, b, np.ones((5, 8), bool), rng.normal(0.0, 3.0, (5, 3)), 10_000)
    assert (np.einsum("ark,ak->ar", g, u) - b).max() < 1e-7


def test_the_kd_tree_finds_the_same_neighbours_as_all_pairs(monkeypatch):
    rng = np.random.default_rng(3)
    n = 60
    grid = np.stack(np.meshgrid(np.arange(10), np.arange(6)), -1).reshape(-1, 2) * 1.1
    pos = np.column_stack((grid + rng.uniform(-0.1, 0.1, (n, 2)), -np.ones(n)))  # feasible: none too close
    vel = rng.normal(0.0, 0.3, (n, 3))
    u0 = rng.normal(0.0, 1.0, (n, 3))
    tree = SafetyFilter().filter(pos, vel, u0)
    monkeypatch.setattr(safety, "ALL_PAIRS_MAX_N", 10**6)
    brute = SafetyFilter().filter(pos, vel, u0)
    assert tree.changed.any() and tree.constraints == brute.constraints
    np.testing.assert_array_equal(tree.changed, brute.changed)
    np.testing.assert_allclose(tree.acc_ned_m_s2, brute.acc_ned_m_s2, atol=1e-9)
    # a subset of rows (the ground station's batches) sees the same constraints as the whole fleet
    rows = np.arange(0, n, 3)
    sub = SafetyFilter().filter(pos, vel, u0[rows], rows=rows)
    np.testing.assert_allclose(sub.acc_ned_m_s2, brute.acc_ned_m_s2[rows], atol=1e-9)



@pytest.mark.parametrize("n", [2, 40], ids=["all-pairs", "k-d-tree"])
def test_a_pair_closing_fast_is_seen_before_the_range(n):
    """A pair 3.5 m apart (beyond neighbour_radius_m = 3 m) closing at 4 m/s needs tau s + s^2 / (2 alpha_i) =
    0.4 + 4 m to stop: it is seen, and braked, now; at rest, or opening, at the same distance it is not
    (colocated-20 over UDP: a pair first seen at 2.75 m closing at 3.5 m/s came to 0.43 m)."""
    pos = np.zeros((n, 3)) - [0.0, 0.0, 1.0]
    pos[2:, 0] = 20.0 + 4.0 * np.arange(n - 2)  # the others far away (the k-d tree above ALL_PAIRS_MAX_N)
    pos[1, 1] = 3.5
    u0 = np.zeros((n, 3))
    for v_e, seen in ((2.0, True), (0.0, False), (-2.0, False)):
        vel = np.zeros((n, 3))
        vel[0, 1], vel[1, 1] = v_e, -v_e
        out = SafetyFilter().filter(pos, vel, u0)
        assert (out.constraints == 2) is seen and bool(out.changed[0]) is seen, (v_e, out)
        if seen:
            assert out.acc_ned_m_s2[0, 1] < -1.0 and out.acc_ned_m_s2[1, 1] > 1.0  # both brake

# ---- the built-in conflict scenarios, offline --------------------------------------------------------------
@pytest.fixture(scope="module")
def conflict_runs():
    """The offline runs of the conflict scenarios, each flown once.  Under `make test` (QS_SHARED_RUNS, a
    folder of that run only) their metrics are kept there too, so that the real-time part's UDP tests read the
    runs the parallel offline part flew instead of flying them again."""
    cache: dict = {}
    shared = os.environ.get("QS_SHARED_RUNS")

    def get(name: str, on: bool):
        if (name, on) not in cache:
            path = Path(shared) / f"conflict-{name}-{'on' if on else 'off'}.json" if shared else None
            if path is not None and path.exists():
                cache[(name, on)] = types.SimpleNamespace(metrics=json.loads(path.read_text()))
            else:
                cache[(name, on)] = run_scenario(load(name).replace(safety=on))
                if path is not None:
                    path.write_text(json.dumps(cache[(name, on)].metrics, default=float))
        return cache[(name, on)]

    return get


CONFLICTS = ("swap-4", "cross-10", "reshape-10", "colocated-20", "pillars")


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", CONFLICTS)
def test_conflict_scenario_with_and_without_the_filter(conflict_runs, name):
    on = conflict_runs(name, True).metrics
    off = conflict_runs(name, False).metrics
    r_safe = on["r_safe_m"]
    assert r_safe == pytest.approx(R_SAFE)
    # filter on: separation at every sample, the mission complete, the formation steady, on time
    assert on["outcome"] == "COMPLETE" and on["safety_filter"] is True
    assert on["min_pair_distance_m"] >= r_safe
    assert on["min_obstacle_distance_m"] is None or on["min_obstacle_distance_m"] >= r_safe
    assert on["formation_rms_m"] < 0.01
    assert on["t_complete_s"] is not None and off["t_complete_s"] is not None
    assert on["t_complete_s"] <= 1.3 * off["t_complete_s"]  # off: the same plan, nothing in its way
    assert 0.0 < on["safety_active_fraction"] < 0.5 and on["safety_max_change_m_s2"] > 0.0
    # filter off: the same plan breaches r_safe
    assert off["safety_filter"] is False and off["safety_active_fraction"] == 0.0
    obstacle = off["min_obstacle_distance_m"]
    breach = off["min_pair_distance_m"] < r_safe or (obstacle is not None and obstacle < r_safe)
    assert breach


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_paper_scenario_is_untouched_by_the_filter():
    """Nothing comes near in the paper's scenarios: the filter never acts (and the run is the one
    tests/test_scenarios.py checks, filter on by default)."""
    m = run_scenario(load("paper-s1-d1")).metrics
    assert m["safety_filter"] is True and m["safety_active_fraction"] == 0.0 and m["safety_max_change_m_s2"] == 0.0


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_cli_no_safety_flag_and_metrics(tmp_path, capsys):
    rc = cli.main(["run", "swap-4", "--out", str(tmp_path), "--quiet", "--no-safety", "--no-plots"])
    assert rc == 1  # COLLISION
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["outcome"] == "COLLISION" and m["safety_filter"] is False
    for key in ("safety_active_fraction", "safety_max_change_m_s2", "min_obstacle_distance_m", "r_safe_m",
                "t_complete_s", "min_pair_distance_m"):
        assert key in m
    rc = cli.main(["run", "swap-4", "--out", str(tmp_path), "--quiet", "--r-safe", "-1"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("swarm-sim: error:") and "r_safe_m" in err and "\n" not in err


@pytest.mark.parametrize("text, hint", [
    ('[[obstacles]]\nkind = "cone"\n', "cylinder or box"),
    ('[[obstacles]]\nkind = "cylinder"\ncenter_ne_m = [1, 2]\nradius_m = -1\n', "radius_m"),
    ('[[obstacles]]\nkind = "box"\nmin_ned_m = [0, 0, -1]\nmax_ned_m = [1, 1, -2]\n', "below"),
    ('[[reshape]]\nshape = "blob"\n', "reshape shape"),
    ('[[reshape]]\nleg = 7\nshape = "line"\n', "leg"),
    ('slots_frd_m = [[1, 2, 0]]\n', "slots_frd_m"),
    ('safety = "yes"\n', "safety"),
])
def test_bad_safety_keys_are_one_line_errors(tmp_path, text, hint):
    p = tmp_path / "bad.toml"
    p.write_text('base = "paper-s1"\n' + text)
    with pytest.raises(ScenarioError) as exc:
        load(p)
    assert hint in str(exc.value) and "\n" not in str(exc.value)


def test_obstacles_and_reshapes_from_toml(tmp_path):
    p = tmp_path / "ok.toml"
    p.write_text('base = "paper-s1"\n[[obstacles]]\nkind = "cylinder"\ncenter_ne_m = [1, 2]\nradius_m = 0.3\n'
                 '[[obstacles]]\nkind = "box"\nmin_ned_m = [3, 3, -2]\nmax_ned_m = [4, 4, 0]\n'
                 '[[reshape]]\nshape = "line"\nt_after_path_start_s = 2\n')
    spec = load(p)
    cyl, box = spec.static_obstacles()
    assert cyl == (Cylinder((1.0, 2.0), 0.3),) and box == (Box((3.0, 3.0, -2.0), (4.0, 4.0, 0.0)),)
    from scenarios.mission import build_plan

    plan = build_plan(spec)
    (move,) = plan.reshapes
    assert move.t0_s == pytest.approx(plan.t_path_start_s + 2.0)
    np.testing.assert_allclose(plan.slot_end_frd_m, move.goal_frd_m)
    np.testing.assert_allclose(plan.slot_reference(move.t0_s + move.duration_s + 1.0).offset_frd_m, move.goal_frd_m)
    np.testing.assert_allclose(plan.slot_reference(move.t0_s - 1.0).offset_frd_m, plan.slot_final_frd_m)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_swap_4_through_the_real_firmware_and_ground_station(conflict_runs, harness_flights, tmp_path):
    """swap-4 flown by the real SITL firmware and the real GCS (its filter hook in gcs.mission / controller) on
    the in-memory MAVLink link (the session's flight, shared with tests/test_golden.py): separation at every
    control period, COMPLETE, steady formation, on time."""
    from gcs import report
    from scenarios.metrics import pair_distances

    f = harness_flights.fly("swap-4")
    pos, mission = f["positions"], f["mission"]
    assert mission.finished and mission.succeeded, (mission.error, mission.events[-3:])
    m, _ = report.write_outputs(mission, tmp_path, plots=True)
    assert pair_distances(pos).min() >= R_SAFE  # the SITL's own state, every control period
    assert m["outcome"] == "COMPLETE" and m["min_pair_distance_m"] >= R_SAFE
    assert m["formation_rms_m"] < 0.01
    assert m["t_complete_s"] <= 1.3 * conflict_runs("swap-4", False).metrics["t_complete_s"]
    assert m["safety_filter"] is True and 0.0 < m["safety_active_fraction"] < 0.5
    assert (tmp_path / "top_view.png").stat().st_size > 1000


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_leader_loss_hover_offline_with_and_without_the_filter():
    """The built-in leader-loss-hover offline: the leader falls silent at 5 s and holds where it is (then lands),
    the first follower is promoted and flies the rest of the path shifted to where it is, the other re-forms
    about it; both paths run through the silent leader.  With the filter (the silent leader an obstacle of
    growing uncertainty) every live vehicle keeps r_safe from it and the line re-forms 1.5 m apart at the end
    of the path; without, they fly into it."""
    spec = load("leader-loss-hover")
    (ev,) = spec.events

    def stop_at(t_stop_s):  # the filter-off run ends once it has breached (13.9 s): run_scenario's early end
        def progress(t_s, _total_s):
            if t_s >= t_stop_s:
                raise KeyboardInterrupt
        return progress

    for on in (True, False):
        r = run_scenario(spec.replace(safety=on), progress=None if on else stop_at(ev.t_s + 11.0))
        pos, t = r.log.pos_ned_m, r.log.t_s
        after = t >= ev.t_s
        to_silent = np.linalg.norm(pos[after][:, 1:] - pos[after][:, :1], axis=-1).min()
        assert r.metrics["promotions"] == [{"t_s": pytest.approx(ev.t_s, abs=0.01), "lost": 1, "promoted": 2}]
        if on:
            assert to_silent >= R_SAFE and r.metrics["outcome"] == "COMPLETE"
            assert r.metrics["safety_active_fraction"] > 0.0
            k = np.searchsorted(t, r.plan.t_land_start_s)  # re-formed: the line 1.5 m apart, 3 m west of the spot
            np.testing.assert_allclose(pos[k, 1, :2], (0.0, -4.5), atol=0.05)
            np.testing.assert_allclose(pos[k, 2, :2], (0.0, -3.0), atol=0.05)
        else:
            assert to_silent < R_SAFE and r.metrics["min_pair_distance_m"] < R_SAFE


def _fly_leader_loss(spec, t_loss_s: float, stop_below_m: float | None = None):
    """The harness with a PX4 leader (offboard loss: HOLD where it is, then LAND) that falls silent and deaf at
    mission time t_loss_s; returns the mission and the smallest distance from any other vehicle to it."""
    from tests import harness

    h = harness.build(spec, personalities=["px4", "ardupilot", "ardupilot"])
    lead = h.swarm.vehicles[0].endpoint.transport
    lost = False
    d_min = np.inf
    try:
        for _ in range(int(60.0 * spec.control_hz)):
            h.swarm.step()
            h.clock.t = h.swarm.t_s
            h.mission.step(h.station.poll())
            if not lost and h.mission.phase.value == "fly" and h.mission.mission_time() > t_loss_s:
                lost = True
                lead.send = lambda data, addr: False  # silent
                lead.receive = lambda max_datagrams=1024: []  # and deaf
            if lost:
                p = h.swarm.fleet.state.pos_ned_m
                d_min = min(d_min, float(np.linalg.norm(p[1:] - p[0], axis=1).min()))
                if stop_below_m is not None and d_min < stop_below_m:
                    break
            if h.mission.finished:
                break
        return h.mission, d_min
    finally:
        h.close()


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_leader_loss_hover_without_the_filter_the_reformed_swarm_flies_into_the_silent_leader():
    """leader-loss-hover through the real firmware and ground station on the harness: a line of three, 1.5 m apart;
    the leader falls silent while hovering, the ground station promotes the first follower, and the re-formed
    swarm's path (3 m west, and the other follower's move to its new slot) runs through where the old leader
    hovers on its own failsafe.  Without the filter they fly into it.  (With the filter the same happens over
    UDP and they keep r_safe from it: test_leader_loss_hover_over_udp_a_relay_silences_the_leader; this test
    flew that half on the harness too until it did.)"""
    spec = load("paper-s1-d1").replace(name="leader-loss-hover", shape="line", spacing_m=1.5,
                                       path_ned_m=((0.0, -3.0, -1.0),), hold_after_spread_s=4.0)
    m, d_off = _fly_leader_loss(spec.replace(safety=False), 5.0, stop_below_m=R_SAFE)
    assert m.promotions and m.promotions[0][1:] == (1, 2)
    assert d_off < R_SAFE


UDP_SPEEDUP = 3.0
"""The scenarios of three or four vehicles fly over UDP at 3x."""
LINK_ALLOWANCE = ("--safety-link-delay", "0.1")
"""The conflict flights over UDP allow the filter 0.1 s for the link (docs/safety.md: the default 0 keeps the
paper's 1 m formations untouched)."""


def _udp_meets_every_criterion(m: dict, off_plan: dict) -> None:
    """The issue's criteria on a ground station's metrics: r_safe at every sample (pairs and obstacles),
    COMPLETE, the steady formation, on time against the same plan with nothing in its way."""
    assert m["outcome"] == "COMPLETE" and m["safety_filter"] is True, m
    assert m["min_pair_distance_m"] >= R_SAFE, m
    assert m["min_obstacle_distance_m"] is None or m["min_obstacle_distance_m"] >= R_SAFE, m
    assert m["formation_rms_m"] is not None and m["formation_rms_m"] < 0.01, m
    assert m["t_complete_s"] is not None and m["t_complete_s"] <= 1.3 * off_plan["t_complete_s"], m
    assert 0.0 < m["safety_active_fraction"] < 0.5, m


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.timeout(120)
@pytest.mark.parametrize("on", [True, False], ids=["filter-on", "filter-off"])
def test_swap_4_over_udp_with_and_without_the_filter(conflict_runs, tmp_path, capsys, on):
    """swap-4 with swarm-sitl in its own process and `swarm-gcs run` over UDP on 127.0.0.1 (tests/test_gcs_e2e.py's
    fly_over_udp), mixed personalities: with the filter every pair stays r_safe apart in the vehicles' telemetry,
    the mission completes, the formation is steady and on time; with --no-safety the same plan breaches r_safe
    (the outcome COLLISION)."""
    from tests.test_gcs_e2e import fly_over_udp

    if not on:  # the GCS judges the breach a COLLISION and exits 1
        m, _ = fly_over_udp(tmp_path, capsys, "swap-4", UDP_SPEEDUP, "ardupilot,px4", ("--no-safety",), expect_exit=1)
        assert m["outcome"] == "COLLISION" and m["safety_filter"] is False, m
        assert m["min_pair_distance_m"] < R_SAFE and m["safety_active_fraction"] == 0.0, m
        return
    m, _ = fly_over_udp(tmp_path, capsys, "swap-4", UDP_SPEEDUP, "ardupilot,px4", LINK_ALLOWANCE)
    _udp_meets_every_criterion(m, conflict_runs("swap-4", False).metrics)


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.timeout(180)
@pytest.mark.parametrize("name, speedup", [("pillars", UDP_SPEEDUP), ("cross-10", 1.0), ("reshape-10", 1.0)])
def test_conflict_scenario_over_udp_with_the_filter(conflict_runs, tmp_path, capsys, name, speedup):
    """The other conflict scenarios the same way, filter on (their filter-off breach is shown offline, by
    test_conflict_scenario_with_and_without_the_filter, on the same plan): every criterion of the issue in the
    vehicles' own telemetry.  Ten vehicles fly in real time: at 2x or 3x on a loaded machine the ground station
    (pymavlink's decoding, the laws and the filter: about half a core per simulated second for ten vehicles)
    falls behind, and its commands reach the vehicles 0.1-0.3 s after their samples, beyond the filter's
    allowance for the link (docs/safety.md)."""
    from tests.test_gcs_e2e import fly_over_udp

    m, _ = fly_over_udp(tmp_path, capsys, name, speedup, "ardupilot,px4", LINK_ALLOWANCE)
    _udp_meets_every_criterion(m, conflict_runs(name, False).metrics)


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.timeout(180)
def test_leader_loss_hover_over_udp_a_relay_silences_the_leader(tmp_path):
    """leader-loss-hover over real UDP: swarm-sitl (a PX4 leader, ArduPilot and PX4 followers) talks to the ground
    station through a relay (tests/relays.py UdpRelay), which realises the scenario's [[events]] silence: at its
    mission time the relay drops everything from and to the leader, which flies on by its own failsafe (PX4's
    offboard loss: HOLD, then LAND) while the ground station hears nothing of it; the relay keeps its telemetry
    for the oracle.  The ground station (which knows nothing of the event) promotes the first follower within 3 s,
    re-forms the line 1.5 m apart on the rest of the path, and keeps both live vehicles >= r_safe from the silent
    leader at every sample (its true track from what the relay kept) and from each other."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from gcs import report
    from gcs.link import GcsLink, TlogWriter
    from gcs.mission import Mission, MissionConfig, Phase
    from gcs.station import Station
    from tests.processes import fly_then_stop
    from tests.relays import UdpRelay
    from tests.test_gcs_e2e import free_udp_port, start_sitl

    spec = load("leader-loss-hover")
    (ev,) = spec.events
    port = free_udp_port()
    relay = UdpRelay(("127.0.0.1", port))
    sitl = start_sitl(tmp_path, "leader-loss-hover", relay.port, UDP_SPEEDUP, "px4,ardupilot")
    st = Station(GcsLink.open([f"udpin:127.0.0.1:{port}"], tlog=TlogWriter(tmp_path / "flight.tlog")))
    m = Mission(st, spec, MissionConfig(wait_timeout_s=30.0, safety_link_delay_s=float(LINK_ALLOWANCE[1])))
    cut: dict = {}

    def hook(m):
        if not cut and m.phase == Phase.FLY and m.mission_time() >= ev.t_s:
            lead = m.leader
            cut.update(t=m.mission_time(), sysid=lead.sysid, origin=st.fleet.origin_ned_m[lead.slot].copy(),
                       offset=lead.clock_offset_s)
            relay.cut(lead.sysid)

    try:
        fly_then_stop(st, m, [sitl], max_wall_s=120.0, on_step=hook)
    finally:
        relay.close()
    metrics, _ = report.write_outputs(m, tmp_path / "run", plots=False)
    assert cut and m.phase == Phase.DONE, (m.error, m.events[-5:])
    assert relay.dropped[0] > 0 and relay.dropped[1] > 0  # silent and deaf
    (t_promo, lost, new), = m.promotions
    assert lost == cut["sysid"] == 1 and new == 2 and t_promo - cut["t"] < 3.0
    # the silent leader's true track, from what the relay kept (its own clock and frame -> the fleet's)
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    track = np.array([(msg.time_boot_ms / 1000.0 - cut["offset"], msg.x, msg.y, msg.z)
                      for data in relay.kept[1] for msg in (mav.parse_buffer(data) or [])
                      if msg.get_type() == "LOCAL_POSITION_NED"])
    track[:, 1:] += cut["origin"]
    assert track[-1, 0] - track[0, 0] > 10.0 and track[:, 3].min() < -0.8  # it flew on, hovering, for a while
    worst = np.inf
    for sysid in (2, 3):
        p = np.array(m.rec.pos[sysid])[:, :4]
        p = p[(p[:, 0] >= track[0, 0]) & (p[:, 0] <= track[-1, 0])]
        silent = np.column_stack([np.interp(p[:, 0], track[:, 0], track[:, k]) for k in (1, 2, 3)])
        worst = min(worst, float(np.linalg.norm(p[:, 1:] - silent, axis=1).min()))
    assert worst >= R_SAFE, worst
    assert metrics["min_pair_distance_m"] >= R_SAFE, metrics
    assert m.commander.ctrl.stats.changed > 0
    # re-formed: at the landing's start the line 1.5 m apart (the other follower 1.5 m east of the new leader)
    t_land = m.t0_s + m.plan.t_land_start_s
    p2, p3 = (np.array(m.rec.pos[s])[:, :4] for s in (2, 3))
    at = [p[np.searchsorted(p[:, 0], t_land), 1:3] for p in (p2, p3)]
    np.testing.assert_allclose(at[1] - at[0], (0.0, 1.5), atol=0.05)


@pytest.mark.parametrize("value", ["soon", "-0.1", "nan", "3"])
def test_the_ground_stations_link_allowance_is_seconds_or_measured(tmp_path, capsys, value):
    from gcs.cli import main

    assert main(["run", "swap-4", "--out", str(tmp_path), "--safety-link-delay", value]) == 2
    err = capsys.readouterr().err.strip()
    assert "--safety-link-delay must be 'measured' or within 0..2 s" in err and "\n" not in err


@pytest.mark.timeout(10)
def test_the_clear_landing_shift_is_the_smallest_on_its_grid():
    """flight.safety.clear_landing_shift: zero when every spot is clear; against one resting place 0.5 m north of
    the only spot, with 1 m clearance, 0.5 m south (the first clear radius, the heading away); the smallest over
    the grid against random places (brute force); None when the spots are ringed in beyond its reach."""
    from flight.safety import clear_landing_shift

    assert clear_landing_shift(np.zeros((1, 2)), np.array([[3.0, 0.0]]), np.array([1.0])).tolist() == [0.0, 0.0]
    np.testing.assert_allclose(clear_landing_shift(np.zeros((1, 2)), np.array([[0.5, 0.0]]), np.array([1.0])),
                               [-0.5, 0.0], atol=1e-12)
    rng = np.random.default_rng(5)
    ang = 2.0 * np.pi * np.arange(32) / 32
    grid = np.vstack([np.zeros((1, 2))] + [r * np.column_stack((np.cos(ang), np.sin(ang)))
                                           for r in np.arange(1, 61) * 0.25])
    for _ in range(20):
        live = rng.uniform(-3, 3, size=(6, 2))
        rest = rng.uniform(-3, 3, size=(5, 2))
        need = rng.uniform(0.5, 1.5, size=5)
        got = clear_landing_shift(live, rest, need)
        ok = [np.all(np.linalg.norm(live[:, None] + d - rest[None], axis=2) >= need) for d in grid]
        want = grid[int(np.argmax(ok))] if any(ok) else None
        assert (got is None and want is None) or np.array_equal(got, want)
    ring = 10.0 * np.column_stack((np.cos(ang), np.sin(ang)))  # every point within 15 m is 5.5 m from one
    assert clear_landing_shift(np.zeros((1, 2)), np.vstack([np.zeros((1, 2)), ring]), np.full(33, 5.5)) is None
