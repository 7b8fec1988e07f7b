"""sim.dynamics and sim.fleet: analytic equilibria and motions (hover, free fall, Euler's equations with the
gyroscopic term, first-order motor lag), unit quaternions under tumbling, ground contact, fleet validation,
and the fleet = N single vehicles equivalence with the attitude loop closed."""
from __future__ import annotations

import numpy as np
import pytest

from flight.attitude import AttitudeLqr, AttitudeThrustSetpoint
from model import quaternion as quat
from model.airframe import Airframe
from sim.dynamics import STATE_SIZE, Dynamics, Inputs
from sim.fleet import Fleet, hover_pwm

AF = Airframe()
G = AF.gravity_m_s2


def _air_fleet(n: int, z: float = -100.0, **kw) -> Fleet:
    return Fleet(n, AF, ground=False, pos0_ned_m=np.tile([0.0, 0.0, z], (n, 1)), **kw)


# ---- hover and free fall --------------------------------------------------------------------------------
@pytest.mark.timeout(30)
def test_hover_is_an_equilibrium_at_hover_pwm():
    rng = np.random.default_rng(10)
    n = 4
    p0 = rng.uniform(-10, 10, (n, 3))
    p0[:, 2] = -rng.uniform(5.0, 50.0, n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    fleet = Fleet(n, AF, pos0_ned_m=p0, yaw0_rad=yaw)  # ground on, but everyone in the air
    fleet.hover_state()
    q0 = fleet.state.q_wxyz.copy()
    pwm = hover_pwm(fleet)
    np.testing.assert_array_equal(pwm, 1500.0)
    for _ in range(int(10.0 * fleet.control_hz)):
        fleet.step(pwm)
    st = fleet.state
    assert fleet.t_s == pytest.approx(10.0, abs=1e-12)
    np.testing.assert_allclose(st.pos_ned_m, p0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(st.vel_ned_m_s, 0.0, atol=1e-9)
    np.testing.assert_allclose(st.omega_frd_rad_s, 0.0, atol=1e-12)
    np.testing.assert_allclose(st.q_wxyz, q0, atol=1e-12)
    np.testing.assert_allclose(st.rotor_speed_rad_s, AF.hover_rotor_speed_rad_s, rtol=1e-12)
    assert not fleet.on_ground.any()


@pytest.mark.timeout(30)
def test_free_fall_accelerates_at_g():
    fleet = _air_fleet(2, z=-500.0)
    fleet.x[3, 1] = 1.5  # a horizontal velocity does not change the vertical motion
    pwm = np.full((2, 4), 1000.0)
    z0 = -500.0
    for k in range(1, int(3.0 * fleet.control_hz) + 1):
        fleet.step(pwm)
        t = k * fleet.dt_s
        np.testing.assert_allclose(fleet.state.pos_ned_m[:, 2], z0 + 0.5 * G * t * t, rtol=0, atol=1e-9)
        np.testing.assert_allclose(fleet.state.vel_ned_m_s[:, 2], G * t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fleet.state.pos_ned_m[1, 0], 1.5 * 3.0, atol=1e-9)
    np.testing.assert_allclose(fleet.acc_ned_m_s2[:, 2], G, atol=1e-9)
    np.testing.assert_array_equal(fleet.state.rotor_speed_rad_s, 0.0)


# ---- rotational dynamics -----------------------------------------------------------------------------------
def _state(n: int, rng: np.random.Generator, omega_scale: float = 5.0) -> np.ndarray:
    x = np.zeros((STATE_SIZE, n))
    x[0:3] = rng.normal(size=(3, n))
    x[3:6] = rng.normal(size=(3, n))
    x[6:10] = quat.random_unit(rng, n).T
    x[10:13] = rng.normal(scale=omega_scale, size=(3, n))
    return x


@pytest.mark.timeout(10)
def test_pure_torque_obeys_euler_equations_with_gyroscopic_term():
    dyn = Dynamics(AF)
    rng = np.random.default_rng(11)
    n = 300
    x = _state(n, rng)
    x[10:13, 0] = 0.0  # one case with omega = 0: J omega' = tau
    tau = rng.normal(scale=0.01, size=(3, n))
    d = dyn.derivative(x, Inputs(np.zeros((4, n)), torque_frd_nm=tau))
    jd = AF.inertia_diag
    for i in range(n):
        w = x[10:13, i]
        expect = (tau[:, i] - np.cross(w, jd * w)) / jd
        np.testing.assert_allclose(d[10:13, i], expect, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(d[10:13, 0] * jd, tau[:, 0], rtol=1e-14)
    # with rotors stopped there is no thrust: pure gravity; p' = v; q' = 1/2 q (x) (0, omega); rotors stay
    np.testing.assert_array_equal(d[0:3], x[3:6])
    np.testing.assert_allclose(d[3:6], np.array([[0.0], [0.0], [G]]) * np.ones(n), atol=1e-15)
    w4 = np.concatenate((np.zeros((1, n)), x[10:13]))
    np.testing.assert_allclose(d[6:10], 0.5 * quat.multiply(x[6:10].T, w4.T).T, atol=1e-14)
    np.testing.assert_array_equal(d[13:17], 0.0)


@pytest.mark.timeout(10)
def test_torque_free_gyroscopic_term_by_hand():
    """Euler's equations written out: Ixx wx' = (Iyy - Izz) wy wz, etc., with tau = 0."""
    dyn = Dynamics(AF)
    ixx, iyy, izz = AF.inertia_kg_m2
    w = np.array([1.0, 2.0, 3.0])
    x = np.zeros((STATE_SIZE, 1))
    x[6] = 1.0
    x[10:13, 0] = w
    d = dyn.derivative(x, Inputs(np.zeros((4, 1)), torque_frd_nm=np.zeros((3, 1))))[10:13, 0]
    expect = np.array([(iyy - izz) * w[1] * w[2] / ixx, (izz - ixx) * w[2] * w[0] / iyy,
                       (ixx - iyy) * w[0] * w[1] / izz])
    assert abs(expect[0]) > 1.0  # the gyroscopic term really matters here
    np.testing.assert_allclose(d, expect, rtol=1e-13)
    # and it is energy-conserving: omega . J omega' = 0
    assert float(np.dot(w * AF.inertia_diag, d)) == pytest.approx(0.0, abs=1e-15)


@pytest.mark.timeout(10)
def test_rotor_wrench_in_derivative_follows_mixer_and_geometry():
    dyn = Dynamics(AF)
    n = 3
    x = np.zeros((STATE_SIZE, n))
    x[6] = 1.0
    t_hover = AF.hover_rotor_thrust_n
    thrusts = np.array([[1.0, 1.0, 1.2, 1.2],   # rear motors stronger
                        [1.0, 1.2, 1.2, 1.0],   # right motors stronger
                        [1.2, 1.0, 1.2, 1.0]]) * t_hover  # clockwise motors stronger
    x[13:17] = np.sqrt(thrusts / AF.k_thrust_n_per_rad2_s2).T
    d = dyn.derivative(x, Inputs(x[13:17].copy()))
    wdot = d[10:13]
    assert wdot[1, 0] < 0 and abs(wdot[0, 0]) < 1e-12 and abs(wdot[2, 0]) < 1e-12  # nose down
    assert wdot[0, 1] < 0 and abs(wdot[1, 1]) < 1e-12 and abs(wdot[2, 1]) < 1e-12  # left wing down
    assert wdot[2, 2] < 0 and abs(wdot[0, 2]) < 1e-12 and abs(wdot[1, 2]) < 1e-12  # yaw left
    u = thrusts @ AF.mixer_matrix.T
    np.testing.assert_allclose(wdot.T, u[:, 1:] / AF.inertia_diag, rtol=1e-12, atol=1e-12)
    # level attitude: thrust acts straight up
    np.testing.assert_allclose(d[5], G - u[:, 0] / AF.mass_kg, rtol=1e-12)
    np.testing.assert_allclose(d[3:5], 0.0, atol=1e-15)
    np.testing.assert_array_equal(d[13:17], 0.0)  # commanded = actual speed


@pytest.mark.timeout(20)
def test_thrust_acts_along_minus_body_z():
    dyn = Dynamics(AF)
    rng = np.random.default_rng(12)
    n = 200
    x = _state(n, rng, omega_scale=0.0)
    x[13:17] = rng.uniform(0.0, AF.max_rotor_speed_rad_s, (4, n))
    d = dyn.derivative(x, Inputs(x[13:17].copy()))
    total = AF.k_thrust_n_per_rad2_s2 * np.sum(x[13:17] ** 2, axis=0)
    b3 = quat.rotate(x[6:10].T, np.tile([0.0, 0.0, 1.0], (n, 1)))
    expect = -b3 * (total / AF.mass_kg)[:, None] + np.array([0.0, 0.0, G])
    np.testing.assert_allclose(d[3:6].T, expect, rtol=1e-12, atol=1e-12)


@pytest.mark.timeout(20)
def test_motor_lag_is_first_order():
    fleet = Fleet(1, AF)  # on the ground: hover pulses never lift it, the rotors spin up freely
    w_cmd = float(AF.pwm_to_rotor_speed_cmd(1500.0))
    tau_m = AF.motor_time_constant_s
    h = fleet.dt_physics_s / tau_m
    rk4_factor = 1.0 - h + h * h / 2.0 - h ** 3 / 6.0 + h ** 4 / 24.0  # RK4 on w' = (w_cmd - w) / tau, exactly
    for k in range(1, 41):
        fleet.step(np.full((1, 4), 1500.0))
        t = k * fleet.dt_s
        w = fleet.state.rotor_speed_rad_s
        np.testing.assert_allclose(w, w_cmd * (1.0 - rk4_factor ** (k * fleet.substeps)), rtol=1e-12)
        np.testing.assert_allclose(w, w_cmd * (1.0 - np.exp(-t / tau_m)), rtol=1e-4)
    np.testing.assert_array_equal(fleet.state.pos_ned_m, 0.0)


@pytest.mark.timeout(60)
def test_quaternions_stay_unit_over_60_s_of_tumbling():
    rng = np.random.default_rng(13)
    n = 8
    fleet = _air_fleet(n, z=-1000.0)
    fleet.hover_state()
    fleet.x[6:10] = quat.random_unit(rng, n).T
    fleet.x[10:13] = rng.uniform(-10.0, 10.0, (3, n))
    worst = 0.0
    pwm = None
    for k in range(int(60.0 * fleet.control_hz)):
        if k % 100 == 0:  # a new random PWM differential every half second
            pwm = 1500.0 + rng.uniform(-40.0, 40.0, (n, 4))
        fleet.step(pwm)
        worst = max(worst, float(np.max(np.abs(np.linalg.norm(fleet.state.q_wxyz, axis=1) - 1.0))))
    assert worst < 1e-9
    assert np.all(np.isfinite(fleet.x))
    assert np.max(np.abs(fleet.state.omega_frd_rad_s)) > 1.0  # it really tumbled


@pytest.mark.timeout(20)
def test_rk4_conserves_angular_momentum_when_torque_free():
    """Torque-free tumbling (rotors stopped): |J omega| is conserved by the exact motion."""
    rng = np.random.default_rng(14)
    n = 5
    fleet = _air_fleet(n, z=-1e4)
    fleet.x[6:10] = quat.random_unit(rng, n).T
    fleet.x[10:13] = rng.uniform(-4.0, 4.0, (3, n))

    def momentum_world():
        st = fleet.state
        return quat.rotate(st.q_wxyz, st.omega_frd_rad_s * AF.inertia_diag)

    h0 = momentum_world()
    pwm = np.full((n, 4), 1000.0)
    for _ in range(int(5.0 * fleet.control_hz)):
        fleet.step(pwm)
    np.testing.assert_allclose(momentum_world(), h0, rtol=1e-6, atol=1e-8)


# ---- ground -------------------------------------------------------------------------------------------
@pytest.mark.timeout(20)
def test_ground_holds_a_landed_vehicle_and_releases_it_above_weight():
    fleet = Fleet(2, AF)
    assert fleet.on_ground.all()
    for _ in range(400):  # PWM 1000 and PWM 1400 (thrust below weight): it stays
        fleet.step(np.array([[1000.0] * 4, [1400.0] * 4]))
        assert np.all(fleet.state.pos_ned_m[:, 2] == 0.0)
    np.testing.assert_array_equal(fleet.state.vel_ned_m_s, 0.0)
    assert fleet.on_ground.all()
    zs = []
    for _ in range(400):  # PWM 1600 on vehicle 1: thrust 1.2 W > W, it lifts off and climbs
        fleet.step(np.array([[1000.0] * 4, [1600.0] * 4]))
        zs.append(fleet.state.pos_ned_m[1, 2])
        assert fleet.state.pos_ned_m[0, 2] == 0.0
    zs = np.array(zs)
    assert zs[-1] < -0.5
    assert np.all(np.diff(zs) <= 0.0)
    assert not fleet.on_ground[1] and fleet.on_ground[0]
    # late in the climb the acceleration is (1.2 - 1) g upwards
    assert fleet.acc_ned_m_s2[1, 2] == pytest.approx(-0.2 * G, rel=1e-6)


@pytest.mark.timeout(20)
def test_a_falling_vehicle_never_goes_below_ground():
    rng = np.random.default_rng(15)
    fleet = Fleet(3, AF, pos0_ned_m=np.array([[0.0, 0.0, -2.0], [1.0, 0.0, -0.3], [2.0, 0.0, -5.0]]))
    fleet.x[6:10, 2] = quat.random_unit(rng, 1)[0]  # tumbling as it hits
    fleet.x[10:13, 2] = [3.0, -2.0, 1.0]
    for _ in range(600):
        fleet.step(np.full((3, 4), 1000.0))
        assert np.all(fleet.state.pos_ned_m[:, 2] <= 0.0)
    assert fleet.on_ground.all()
    np.testing.assert_array_equal(fleet.state.pos_ned_m[:, 2], 0.0)
    np.testing.assert_array_equal(fleet.state.vel_ned_m_s, 0.0)
    # landed level (roll and pitch zero), and the touchdown speed of a 2 m drop is about sqrt(2 g h)
    roll, pitch, _ = quat.to_euler(fleet.state.q_wxyz)
    np.testing.assert_allclose(np.stack((roll, pitch)), 0.0, atol=1e-12)
    assert fleet.touchdown_speed_m_s[0] == pytest.approx(np.sqrt(2 * G * 2.0), rel=0.02)


@pytest.mark.timeout(10)
def test_fleet_input_validation():
    with pytest.raises(ValueError):
        Fleet(0, AF)
    with pytest.raises(ValueError):
        Fleet(2, AF, physics_hz=300.0, control_hz=200.0)
    with pytest.raises(ValueError):
        Fleet(1, AF, pos0_ned_m=[[0.0, 0.0, 1.0]])  # below the ground
    fleet = Fleet(2, AF)
    with pytest.raises(ValueError):
        fleet.step(np.full((3, 4), 1500.0))
    # NaN pulses are treated as 1000 and pulses are clipped
    fleet.step(np.array([[np.nan, 2500.0, 500.0, 1500.0], [1500.0] * 4]))
    np.testing.assert_array_equal(fleet.pwm_us[0], [1000.0, 2000.0, 1000.0, 1500.0])
    assert np.all(np.isfinite(fleet.x))


# ---- equivalence -------------------------------------------------------------------------------------------
@pytest.mark.timeout(60)
def test_fleet_of_n_equals_n_single_vehicle_runs():
    rng = np.random.default_rng(16)
    n = 6
    q0, qd = quat.random_unit(rng, n), quat.random_unit(rng, n)
    w0 = rng.normal(0.0, 2.0, (n, 3))
    p0 = rng.uniform(-5.0, 5.0, (n, 3))
    p0[:, 2] -= 100.0
    thrust = rng.uniform(0.8, 1.3, n) * AF.weight_n
    ctl = AttitudeLqr(AF)

    def make(idx):
        f = Fleet(len(idx), AF, ground=False, pos0_ned_m=p0[idx])
        f.hover_state()
        f.x[6:10] = q0[idx].T
        f.x[10:13] = w0[idx].T
        return f

    big = make(np.arange(n))
    singles = [make(np.array([i])) for i in range(n)]
    sp_big = AttitudeThrustSetpoint(qd, thrust)
    sp_one = [AttitudeThrustSetpoint(qd[i:i + 1], thrust[i:i + 1]) for i in range(n)]
    for _ in range(int(2.0 * big.control_hz)):
        st = big.state
        big.step(ctl.update(st.q_wxyz, st.omega_frd_rad_s, sp_big))
        for f, sp in zip(singles, sp_one):
            st = f.state
            f.step(ctl.update(st.q_wxyz, st.omega_frd_rad_s, sp))
    for i, f in enumerate(singles):
        np.testing.assert_allclose(big.x[:, i], f.x[:, 0], rtol=0, atol=1e-12)
    # the runs did something: attitudes reached their different setpoints
    assert np.degrees(quat.angle_between(big.state.q_wxyz, qd)).max() < 2.0
    assert np.degrees(quat.angle_between(q0, qd)).min() > 2.0


@pytest.mark.timeout(20)
def test_state_views_stay_valid_across_steps():
    """Fleet.state returns views that follow the fleet as it steps (the state array is updated in place)."""
    from sim.fleet import Fleet, hover_pwm

    f = Fleet(2, pos0_ned_m=np.array([[0.0, 0.0, -5.0], [1.0, 0.0, -5.0]]))
    st = f.state
    for _ in range(20):
        f.step(np.full((2, 4), 1000.0))
    assert np.array_equal(st.pos_ned_m, f.state.pos_ned_m)
    assert st.pos_ned_m[0, 2] > -5.0  # it fell, and the old view saw it
    assert hover_pwm(f).shape == (2, 4)
