"""flight.lqr, flight.attitude, flight.position: LQR gains against the Riccati equation, allocation with
saturation, attitude-loop convergence from any attitude, and the exact inversion of a commanded
acceleration into attitude and thrust."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

from flight.attitude import AttitudeLqr, AttitudeLqrWeights, AttitudeThrustSetpoint, ControlAllocator
from flight.lqr import attitude_model, lqr_gain, position_model
from flight.position import PositionLqr, PositionLqrWeights, ThrustLimits, acceleration_to_attitude_thrust
from model import quaternion as quat
from model.airframe import Airframe
from sim.fleet import Fleet

AF = Airframe()


def _care_gain(a, b, q, r):
    p = scipy.linalg.solve_continuous_are(a, b, q, r)
    return np.linalg.solve(r, b.T @ p)


# ---- LQR -----------------------------------------------------------------------------------------------
@pytest.mark.timeout(20)
def test_attitude_lqr_gain_matches_riccati_solution():
    ctl = AttitudeLqr(AF)
    a, b = attitude_model(AF.inertia_diag)
    # eq. 15: q_vec' = omega / 2, J omega' = tau
    np.testing.assert_array_equal(a[0:3, 3:6], 0.5 * np.eye(3))
    np.testing.assert_array_equal(b[3:6], np.diag(1.0 / AF.inertia_diag))
    q, r = AttitudeLqrWeights().matrices()
    k_ref = _care_gain(a, b, q, r)
    assert ctl.gain.shape == (3, 6)
    np.testing.assert_allclose(ctl.gain, k_ref, rtol=1e-8, atol=1e-12 * np.abs(k_ref).max())
    poles = np.linalg.eigvals(a - b @ ctl.gain)
    assert np.all(poles.real < 0)


@pytest.mark.timeout(20)
def test_position_lqr_gain_matches_riccati_solution():
    ctl = PositionLqr(AF)
    a, b = position_model()
    q, r = PositionLqrWeights().matrices()
    k_ref = _care_gain(a, b, q, r)
    np.testing.assert_allclose(ctl.gain, k_ref, rtol=1e-8, atol=1e-12 * np.abs(k_ref).max())
    # decoupled double integrators: per axis K = [sqrt(q_p / r), sqrt(q_v / r + 2 sqrt(q_p / r))]
    w = PositionLqrWeights()
    kp = math.sqrt(w.q_pos_xy / w.r)
    kv = math.sqrt(w.q_vel_xy / w.r + 2.0 * kp)
    np.testing.assert_allclose(ctl.gain, np.hstack((kp * np.eye(3), kv * np.eye(3))), rtol=1e-8, atol=1e-9)
    poles = np.linalg.eigvals(a - b @ ctl.gain)
    assert np.all(poles.real < 0)


@pytest.mark.timeout(60)
def test_cached_gains_are_control_lqr_s_and_cover_the_default_designs():
    """Every cached design is a default one, and its gain is what control.lqr computes now."""
    from flight.lqr import CACHED_GAINS, _design_key, _solve

    defaults = [(*attitude_model(AF.inertia_diag), *AttitudeLqrWeights().matrices()),
                (*position_model(), *PositionLqrWeights().matrices())]
    assert set(CACHED_GAINS) == {_design_key(*d) for d in defaults}
    for d in defaults:
        np.testing.assert_allclose(lqr_gain(*d), _solve(*d), rtol=1e-12, atol=1e-15)
        assert lqr_gain(*d).shape == (3, 6)
    assert AttitudeLqr(AF).gain.tolist() == lqr_gain(*defaults[0]).tolist()


def _heavy_modules_after(setup: str) -> list[str]:
    """Which of python-control and numba a fresh interpreter has loaded after running `setup`."""
    import ast
    import subprocess
    import sys

    code = f"import sys\n{setup}\nprint(sorted(m for m in ('control', 'numba') if m in sys.modules))\n"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=50)
    assert out.returncode == 0, out.stderr[-2000:]
    return ast.literal_eval(out.stdout.strip().splitlines()[-1])


@pytest.mark.network
@pytest.mark.timeout(60)
def test_start_up_does_not_import_python_control():
    """The vehicles', the ground station's and the offline runner's start-up designs come from the cache.  (The
    ground station loads numba since its safety filter's dual ascent is a compiled kernel, flight/safety_kernel.py,
    cached on disk like the others; python-control stays out of every start-up.)"""
    everything = ("import agents.cli, gcs.cli, scenarios.cli\n"
                  "from flight.fleet_control import FleetController\n"
                  "FleetController()\n"
                  "from scenarios.offline import OfflineSwarm\n"
                  "from scenarios.spec import load\n"
                  "agents.cli.build_swarm(agents.cli.make_parser().parse_args(['-n', '2', '--gcs', 'none']))\n"
                  "OfflineSwarm(load('paper-s1'))")
    assert "control" not in _heavy_modules_after(everything)
    assert _heavy_modules_after("import gcs.cli\nfrom flight.fleet_control import FleetController\nFleetController()") \
        == ["numba"]


@pytest.mark.timeout(20)
def test_scalar_lqr_closed_form():
    rng = np.random.default_rng(20)
    for _ in range(30):
        q, r = rng.uniform(0.01, 100.0), rng.uniform(0.01, 100.0)
        k = lqr_gain(np.zeros((1, 1)), np.ones((1, 1)), np.array([[q]]), np.array([[r]]))
        assert k.shape == (1, 1)
        assert float(k[0, 0]) == pytest.approx(math.sqrt(q / r), rel=1e-8)
        a, bb = rng.uniform(-3, 3), rng.uniform(0.2, 3)
        k = lqr_gain(np.array([[a]]), np.array([[bb]]), np.array([[q]]), np.array([[r]]))
        # a p + p a - p^2 b^2 / r + q = 0, K = b p / r
        assert float(k[0, 0]) == pytest.approx((a + math.sqrt(a * a + bb * bb * q / r)) / bb, rel=1e-8)


@pytest.mark.timeout(30)
def test_lqr_random_weights_match_care_and_are_stabilising():
    rng = np.random.default_rng(21)
    a_att, b_att = attitude_model(AF.inertia_diag)
    a_pos, b_pos = position_model()
    for _ in range(20):
        for a, b in ((a_att, b_att), (a_pos, b_pos)):
            q = np.diag(rng.uniform(0.01, 500.0, 6))
            r = np.diag(rng.uniform(0.01, 1e3, 3))
            k = lqr_gain(a, b, q, r)
            k_ref = _care_gain(a, b, q, r)
            np.testing.assert_allclose(k, k_ref, rtol=1e-7, atol=1e-10 * np.abs(k_ref).max())
            assert np.max(np.linalg.eigvals(a - b @ k).real) < 0


# ---- allocation ---------------------------------------------------------------------------------------------
def _demands(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    u = t @ AF.mixer_matrix.T
    return u[:, 0], u[:, 1:]


@pytest.mark.timeout(20)
def test_allocator_meets_interior_demands_exactly():
    """Demands whose thrust-plus-roll/pitch part alone already fits the rotor range are met exactly."""
    al = ControlAllocator(AF)
    t_max = AF.max_rotor_thrust_n
    rng = np.random.default_rng(22)
    t = rng.uniform(0.25 * t_max, 0.75 * t_max, (5000, 4))
    thrust, torque = _demands(t)
    out = al.allocate(thrust, torque)
    np.testing.assert_allclose(out @ AF.mixer_matrix.T, np.column_stack((thrust, torque)), rtol=0, atol=1e-9)
    np.testing.assert_allclose(out, t, rtol=0, atol=1e-9)


@pytest.mark.timeout(20)
def test_allocator_meets_every_feasible_demand_exactly():
    al = ControlAllocator(AF)
    t_max = AF.max_rotor_thrust_n
    rng = np.random.default_rng(23)
    t = rng.uniform(0.0, t_max, (5000, 4))  # every such demand is feasible by construction
    t[0] = np.array([1.0, 0.7, 0.0, 0.7]) * t_max  # a hand-made one: pitch + roll + yaw, one rotor at each limit
    thrust, torque = _demands(t)
    out = al.allocate(thrust, torque)
    np.testing.assert_allclose(out @ AF.mixer_matrix.T, np.column_stack((thrust, torque)), rtol=0, atol=1e-9)


@pytest.mark.timeout(30)
def test_allocator_never_leaves_the_rotor_range():
    al = ControlAllocator(AF)
    t_max = AF.max_rotor_thrust_n
    rng = np.random.default_rng(24)
    n = 20000
    thrust = rng.uniform(-2.0, 3.0, n) * AF.weight_n
    torque = rng.normal(size=(n, 3)) * rng.choice([0.01, 0.1, 1.0, 10.0], size=(n, 1))
    out = al.allocate(thrust, torque)
    assert out.shape == (n, 4)
    assert np.all(np.isfinite(out))
    assert np.all(out >= 0.0) and np.all(out <= t_max)


@pytest.mark.timeout(20)
def test_allocator_keeps_roll_pitch_and_thrust_over_yaw_when_yaw_saturates():
    al = ControlAllocator(AF)
    t_max = AF.max_rotor_thrust_n
    a = AF.moment_arm_m
    rng = np.random.default_rng(25)
    n = 3000
    thrust = rng.uniform(0.3, 0.7, n) * 4.0 * t_max
    rp = rng.uniform(-1.0, 1.0, (n, 2)) * 0.25 * t_max * a  # roll/pitch that fit at that thrust
    yaw = rng.choice([-1.0, 1.0], n) * rng.uniform(1.0, 50.0, n) * 4.0 * t_max * AF.yaw_coeff_m  # beyond reach
    out = al.allocate(thrust, np.column_stack((rp, yaw)))
    u = out @ AF.mixer_matrix.T
    assert np.all(out >= -1e-12) and np.all(out <= t_max + 1e-12)
    np.testing.assert_allclose(u[:, 1:3], rp, rtol=0, atol=1e-9)
    np.testing.assert_allclose(u[:, 0], thrust, rtol=0, atol=1e-9)
    assert np.all(np.sign(u[:, 3]) == np.sign(yaw))
    assert np.all(np.abs(u[:, 3]) < np.abs(yaw))
    # as much yaw as fits: some rotor sits at a limit
    at_limit = np.min(np.minimum(out, t_max - out), axis=1)
    np.testing.assert_allclose(at_limit, 0.0, atol=1e-9)


# ---- attitude loop -----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def attitude_run():
    """Every case stepped as one fleet, high up, ground off, hover thrust, for 4 s; angle errors logged."""
    rng = np.random.default_rng(26)
    n_rand = 120
    q0_r, qd_r = quat.random_unit(rng, n_rand), quat.random_unit(rng, n_rand)
    # big tilts, up to 170 degrees, about random horizontal axes, from a level setpoint of random heading
    tilts = np.radians(np.linspace(90.0, 170.0, 17))
    ang = rng.uniform(0.0, 2 * np.pi, tilts.size)
    axes = np.stack((np.cos(ang), np.sin(ang), np.zeros(tilts.size)), axis=1)
    yaw = rng.uniform(-np.pi, np.pi, tilts.size)
    qd_t = quat.from_euler(np.zeros(tilts.size), np.zeros(tilts.size), yaw)
    q0_t = quat.multiply(qd_t, quat.from_axis_angle(axes, tilts))
    # antipodal: q = -q_d (the same rotation), and half turns about each axis, both signs
    qa = quat.random_unit(rng, 3)
    level = np.tile(quat.IDENTITY_WXYZ, (6, 1))
    halves = np.array([quat.from_euler(np.pi, 0.0, 0.0), -quat.from_euler(np.pi, 0.0, 0.0),
                       quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.pi),
                       -quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.pi),
                       quat.from_euler(0.0, 0.0, np.pi), -quat.from_euler(0.0, 0.0, np.pi)])
    q0 = np.vstack((q0_r, q0_t, -qa, halves))
    qd = np.vstack((qd_r, qd_t, qa, level))
    n = q0.shape[0]
    fleet = Fleet(n, AF, ground=False, pos0_ned_m=np.tile([0.0, 0.0, -1e4], (n, 1)))
    fleet.hover_state()
    fleet.x[6:10] = q0.T
    ctl = AttitudeLqr(AF)
    sp = AttitudeThrustSetpoint(qd, np.full(n, AF.weight_n))
    errs = []
    for _ in range(int(4.0 * fleet.control_hz)):
        st = fleet.state
        fleet.step(ctl.update(st.q_wxyz, st.omega_frd_rad_s, sp))
        errs.append(np.degrees(quat.angle_between(fleet.state.q_wxyz, qd)))
    return dict(q0=q0, qd=qd, errs=np.array(errs), dt=fleet.dt_s, n_rand=n_rand, n_tilt=tilts.size,
                final=fleet.state)


@pytest.mark.timeout(60)
def test_attitude_loop_converges_from_any_attitude(attitude_run):
    errs, dt = attitude_run["errs"], attitude_run["dt"]
    init = np.degrees(quat.angle_between(attitude_run["q0"], attitude_run["qd"]))
    assert errs.shape[1] >= 100 + 17 + 9
    assert init[attitude_run["n_rand"]:attitude_run["n_rand"] + attitude_run["n_tilt"]].max() == pytest.approx(170.0)
    assert np.sum(init > 90.0) >= 40  # the random set really contains large errors
    k3 = int(round(3.0 / dt)) - 1
    # within 2 degrees at 3 s, and staying there to the end of the run
    assert errs[k3:].max() < 2.0, np.argmax(errs[k3:].max(axis=0))
    assert np.all(np.isfinite(attitude_run["final"].omega_frd_rad_s))
    assert np.abs(attitude_run["final"].omega_frd_rad_s).max() < 0.05


@pytest.mark.timeout(60)
def test_attitude_loop_antipodal_cases(attitude_run):
    errs = attitude_run["errs"]
    base = attitude_run["n_rand"] + attitude_run["n_tilt"]
    # q = -q_d is already at the setpoint: it must not turn at all (no unwinding)
    assert errs[:, base:base + 3].max() < 1e-6
    # half turns (error exactly 180 degrees) leave the singular point and converge
    np.testing.assert_allclose(np.degrees(quat.angle_between(attitude_run["q0"][base + 3:],
                                                             attitude_run["qd"][base + 3:])), 180.0)
    assert errs[-1, base + 3:].max() < 2.0


@pytest.mark.timeout(20)
def test_attitude_torque_is_minus_k_x_plus_gyro():
    ctl = AttitudeLqr(AF)
    rng = np.random.default_rng(27)
    n = 200
    q, qd = quat.random_unit(rng, n), quat.random_unit(rng, n)
    w, wff = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    sp = AttitudeThrustSetpoint(qd, np.full(n, AF.weight_n), wff)
    x = ctl.error_state(q, w, sp)
    qe = quat.canonical(quat.multiply(quat.conjugate(qd), q))
    np.testing.assert_allclose(x[:, :3], qe[:, 1:], atol=1e-14)
    np.testing.assert_allclose(x[:, 3:], w - wff, atol=1e-14)
    jw = w * AF.inertia_diag
    np.testing.assert_allclose(ctl.torque(q, w, sp), -(x @ ctl.gain.T) + np.cross(w, jw), rtol=1e-10, atol=1e-14)
    # error state invariant to the sign of either quaternion
    np.testing.assert_allclose(ctl.error_state(-q, w, sp), x, atol=1e-14)
    # at the setpoint with zero rate: no torque, equal pulses giving the thrust setpoint
    sp0 = AttitudeThrustSetpoint(q, np.full(n, AF.weight_n))
    pwm = ctl.update(q, np.zeros((n, 3)), sp0)
    np.testing.assert_allclose(pwm, AF.hover_pwm_us, atol=1e-9)


# ---- acceleration inversion -----------------------------------------------------------------------------------
def _thrust_acc(sp: AttitudeThrustSetpoint) -> np.ndarray:
    n = sp.q_wxyz.shape[0]
    b3 = quat.rotate(sp.q_wxyz, np.tile([0.0, 0.0, 1.0], (n, 1)))
    return -b3 * (sp.thrust_n / AF.mass_kg)[:, None] + np.array([0.0, 0.0, AF.gravity_m_s2])


@pytest.mark.timeout(20)
def test_acceleration_inversion_is_exact_within_the_tilt_limit():
    lim = ThrustLimits()
    rng = np.random.default_rng(28)
    g = AF.gravity_m_s2
    acc, yaw = [], []
    while len(acc) < 3000:
        a = rng.uniform(-8.0, 8.0, 3)
        a[2] = rng.uniform(-4.0, 0.5 * g)
        f = AF.mass_kg * (a - np.array([0.0, 0.0, g]))
        tilt = math.atan2(math.hypot(f[0], f[1]), -f[2])
        if tilt < lim.tilt_max_rad - 1e-6 and np.linalg.norm(f) < lim.thrust_max_fraction * AF.max_collective_thrust_n:
            acc.append(a)
            yaw.append(rng.uniform(-np.pi, np.pi))
    acc, yaw = np.array(acc), np.array(yaw)
    sp = acceleration_to_attitude_thrust(acc, yaw, AF, lim)
    np.testing.assert_allclose(np.linalg.norm(sp.q_wxyz, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(_thrust_acc(sp), acc, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.cos(quat.yaw_of(sp.q_wxyz) - yaw), 1.0, atol=1e-12)
    # zero acceleration: level at the commanded heading, hover thrust (the paper's eq. 6 with psi)
    sp0 = acceleration_to_attitude_thrust(np.zeros((1, 3)), np.array([0.7]), AF, lim)
    assert sp0.thrust_n[0] == pytest.approx(AF.weight_n, rel=1e-14)
    np.testing.assert_allclose(quat.canonical(sp0.q_wxyz), quat.from_euler(0.0, 0.0, 0.7)[None], atol=1e-14)


@pytest.mark.timeout(20)
def test_acceleration_inversion_beyond_the_tilt_limit_keeps_vertical_acceleration():
    lim = ThrustLimits()
    rng = np.random.default_rng(29)
    g = AF.gravity_m_s2
    n = 2000
    heading = rng.uniform(0.0, 2 * np.pi, n)
    mag = rng.uniform(1.0, 10.0, n) * g * math.tan(lim.tilt_max_rad) * 1.5
    acc = np.column_stack((mag * np.cos(heading), mag * np.sin(heading), rng.uniform(-3.0, 3.0, n)))
    yaw = rng.uniform(-np.pi, np.pi, n)
    sp = acceleration_to_attitude_thrust(acc, yaw, AF, lim)
    b3 = quat.rotate(sp.q_wxyz, np.tile([0.0, 0.0, 1.0], (n, 1)))
    tilt = np.arccos(np.clip(b3[:, 2], -1.0, 1.0))
    np.testing.assert_allclose(tilt, lim.tilt_max_rad, rtol=0, atol=1e-9)
    got = _thrust_acc(sp)
    np.testing.assert_allclose(got[:, 2], acc[:, 2], rtol=0, atol=1e-9)
    # the horizontal part keeps its direction
    np.testing.assert_allclose(np.arctan2(got[:, 1], got[:, 0]), np.arctan2(acc[:, 1], acc[:, 0]), atol=1e-9)
    # descent acceleration is capped, thrust is capped
    sp = acceleration_to_attitude_thrust(np.array([[0.0, 0.0, 2.0 * g], [0.0, 0.0, -5.0 * g]]), 0.0, AF, lim)
    assert _thrust_acc(sp)[0, 2] == pytest.approx(lim.descent_acc_max_m_s2, abs=1e-9)
    assert sp.thrust_n[1] == pytest.approx(lim.thrust_max_fraction * AF.max_collective_thrust_n, rel=1e-14)


@pytest.mark.timeout(10)
def test_acceleration_inversion_nan_gives_finite_level_setpoint():
    acc = np.array([[np.nan, 0.0, 0.0], [1.0, 2.0, -1.0], [0.0, np.inf, 0.0], [0.5, 0.0, 0.0]])
    yaw = np.array([0.3, 0.2, -1.0, np.nan])
    sp = acceleration_to_attitude_thrust(acc, yaw, AF)
    assert np.all(np.isfinite(sp.q_wxyz)) and np.all(np.isfinite(sp.thrust_n))
    for i in (0, 2, 3):
        roll, pitch, _ = quat.to_euler(sp.q_wxyz[i])
        assert abs(roll) < 1e-12 and abs(pitch) < 1e-12
        assert sp.thrust_n[i] == pytest.approx(AF.weight_n, rel=1e-12)
    # a bad row does not disturb the good one
    good = acceleration_to_attitude_thrust(acc[1:2], yaw[1:2], AF)
    np.testing.assert_array_equal(sp.q_wxyz[1], good.q_wxyz[0])
    np.testing.assert_array_equal(sp.thrust_n[1], good.thrust_n[0])


@pytest.mark.timeout(20)
def test_position_lqr_feedforward_and_closed_loop_double_integrator():
    ctl = PositionLqr(AF)
    rng = np.random.default_rng(30)
    n = 50
    p_ref, v_ref, a_ref = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    # on the reference: the command is the reference acceleration, exactly
    np.testing.assert_array_equal(ctl.acceleration(p_ref, v_ref, p_ref, v_ref, a_ref), a_ref)
    # small errors: a = a_ref - K [ep, ev]
    ep, ev = 0.01 * rng.normal(size=(n, 3)), 0.01 * rng.normal(size=(n, 3))
    a = ctl.acceleration(p_ref + ep, v_ref + ev, p_ref, v_ref, a_ref)
    np.testing.assert_allclose(a, a_ref - np.column_stack((ep, ev)) @ ctl.gain.T, atol=1e-12)
    # big errors: feedback limited in norm
    fb = ctl.acceleration(p_ref + 100.0, v_ref, p_ref, v_ref)
    np.testing.assert_allclose(np.linalg.norm(fb, axis=1), ctl.acc_max_m_s2, rtol=1e-12)
    # closed loop on a double integrator from 1 m errors: converges (LQR poles)
    p, v = rng.uniform(-1, 1, (n, 3)), np.zeros((n, 3))
    dt = 0.005
    for _ in range(int(6.0 / dt)):
        acc = ctl.acceleration(p, v, np.zeros((n, 3)), np.zeros((n, 3)))
        p, v = p + v * dt + 0.5 * acc * dt * dt, v + acc * dt
    assert np.abs(p).max() < 1e-3 and np.abs(v).max() < 1e-3
