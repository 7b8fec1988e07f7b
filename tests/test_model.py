"""model: the Table I airframe (ESC map, hover, eq. 11 mixer and its inverse, motor geometry), quaternion
algebra and frames.  Analytic values and seeded random properties."""
from __future__ import annotations

import math

import numpy as np
import pytest

from model import quaternion as quat
from model.airframe import Airframe, AirframeError
from model.geometry import GRAVITY_M_S2, ned_to_paper_zup, paper_zup_to_ned, wrap_pi, yaw_rotation_2d

AF = Airframe()


# ---- ESC map and hover -------------------------------------------------------------------------------
@pytest.mark.timeout(10)
def test_hover_pwm_is_1500_for_table_i_with_twr_2():
    assert AF.thrust_to_weight == 2.0
    assert AF.hover_pwm_us == pytest.approx(1500.0, abs=1e-9)
    assert AF.hover_rotor_thrust_n == pytest.approx(AF.mass_kg * GRAVITY_M_S2 / 4.0, rel=1e-15)
    assert AF.max_rotor_thrust_n == pytest.approx(2.0 * AF.hover_rotor_thrust_n, rel=1e-15)
    # the rotor speed the ESC drives to at the hover pulse gives exactly the hover thrust
    w = AF.pwm_to_rotor_speed_cmd(AF.hover_pwm_us)
    assert float(w) == pytest.approx(AF.hover_rotor_speed_rad_s, rel=1e-12)
    assert AF.k_thrust_n_per_rad2_s2 * float(w) ** 2 == pytest.approx(AF.weight_n / 4.0, rel=1e-12)


@pytest.mark.timeout(10)
@pytest.mark.parametrize("twr", [1.5, 2.0, 3.0, 4.0])
def test_hover_pwm_follows_documented_mapping(twr):
    af = Airframe(thrust_to_weight=twr)
    assert af.hover_pwm_us == pytest.approx(1000.0 + 1000.0 / twr, abs=1e-9)


@pytest.mark.timeout(10)
def test_esc_map_end_points_and_linearity():
    kt = AF.k_thrust_n_per_rad2_s2
    thrust = lambda pwm: kt * np.asarray(AF.pwm_to_rotor_speed_cmd(pwm)) ** 2  # noqa: E731
    assert float(thrust(1000.0)) == 0.0
    assert float(thrust(2000.0)) == pytest.approx(AF.max_rotor_thrust_n, rel=1e-12)
    assert float(thrust(1500.0)) == pytest.approx(AF.hover_rotor_thrust_n, rel=1e-12)
    # pulses outside 1000-2000 are clipped
    assert float(thrust(900.0)) == 0.0
    assert float(thrust(2500.0)) == pytest.approx(AF.max_rotor_thrust_n, rel=1e-12)
    rng = np.random.default_rng(1)
    pwm = rng.uniform(1000.0, 2000.0, 500)
    np.testing.assert_allclose(thrust(pwm), AF.max_rotor_thrust_n * (pwm - 1000.0) / 1000.0, rtol=1e-12, atol=1e-15)
    # thrust_to_pwm_us is the steady-state inverse
    np.testing.assert_allclose(AF.thrust_to_pwm_us(thrust(pwm)), pwm, rtol=0, atol=1e-9)
    assert float(AF.thrust_to_pwm_us(-1.0)) == 1000.0
    assert float(AF.thrust_to_pwm_us(10 * AF.max_rotor_thrust_n)) == 2000.0


# ---- mixer ------------------------------------------------------------------------------------------
@pytest.mark.timeout(10)
@pytest.mark.parametrize("af", [Airframe(), Airframe(arm_length_m=0.3, k_drag_nm_per_rad2_s2=1e-4)])
def test_mixer_and_inverse_compose_to_identity(af):
    m, minv = af.mixer_matrix, af.mixer_inverse
    np.testing.assert_allclose(m @ minv, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(minv @ m, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(minv, np.linalg.inv(m), rtol=1e-12, atol=1e-12)
    rng = np.random.default_rng(2)
    for _ in range(200):
        t = rng.uniform(0.0, af.max_rotor_thrust_n, 4)
        np.testing.assert_allclose(minv @ (m @ t), t, rtol=0, atol=1e-12)


@pytest.mark.timeout(10)
def test_mixer_is_eq_11_with_x_frame_moment_arm():
    a = AF.arm_length_m / math.sqrt(2.0)
    c = AF.k_drag_nm_per_rad2_s2 / AF.k_thrust_n_per_rad2_s2
    assert AF.moment_arm_m == pytest.approx(a, rel=1e-15)
    # explicit r x F for motors at (+-a, +-a, 0) with thrust along -z body (FRD), motor order FL, FR, RR, RL
    pos = np.array([[a, -a, 0.0], [a, a, 0.0], [-a, a, 0.0], [-a, -a, 0.0]])
    spin = np.array([-1.0, 1.0, -1.0, 1.0])  # reaction yaw torque sign (CW motors 1, 3 give -z)
    rng = np.random.default_rng(3)
    for _ in range(50):
        t = rng.uniform(0.0, AF.max_rotor_thrust_n, 4)
        forces = np.zeros((4, 3))
        forces[:, 2] = -t
        tau = np.sum(np.cross(pos, forces), axis=0)
        tau[2] += np.sum(spin * c * t)
        u = AF.mixer_matrix @ t
        assert u[0] == pytest.approx(t.sum(), rel=1e-14)
        np.testing.assert_allclose(u[1:], tau, rtol=0, atol=1e-14)


@pytest.mark.timeout(10)
@pytest.mark.parametrize(
    "delta, axis, sign",
    [
        ((0, 0, 1, 1), 2, -1),  # rear motors (3, 4) stronger: nose down (negative pitch torque)
        ((1, 1, 0, 0), 2, +1),  # front motors stronger: nose up
        ((0, 1, 1, 0), 1, -1),  # right motors (2, 3) stronger: left wing down (negative roll torque)
        ((1, 0, 0, 1), 1, +1),  # left motors (1, 4) stronger: right wing down
        ((1, 0, 1, 0), 3, -1),  # clockwise motors (1, 3) stronger: yaw left
        ((0, 1, 0, 1), 3, +1),  # counter-clockwise motors (2, 4) stronger: yaw right
    ],
)
def test_motor_geometry_signs(delta, axis, sign):
    t = np.full(4, AF.hover_rotor_thrust_n) + 0.1 * np.asarray(delta, float)
    u = AF.mixer_matrix @ t
    assert np.sign(u[axis]) == sign
    others = [k for k in (1, 2, 3) if k != axis]
    np.testing.assert_allclose(u[others], 0.0, atol=1e-15)


@pytest.mark.timeout(10)
def test_airframe_validation_rejects_unphysical_values():
    for bad in (dict(mass_kg=0.0), dict(mass_kg=-1.0), dict(mass_kg=float("nan")), dict(thrust_to_weight=1.0),
                dict(inertia_kg_m2=(1e-3, 1e-3)), dict(inertia_kg_m2=(1e-3, -1e-3, 1e-3)),
                dict(motor_time_constant_s=0.0), dict(arm_length_m=float("inf"))):
        with pytest.raises(AirframeError):
            Airframe(**bad)


# ---- quaternions ------------------------------------------------------------------------------------
@pytest.mark.timeout(20)
def test_quaternion_rotation_matches_matrix_and_composition():
    rng = np.random.default_rng(4)
    p, q = quat.random_unit(rng, 500), quat.random_unit(rng, 500)
    v = rng.normal(size=(500, 3))
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 1.0, atol=1e-15)
    r = quat.to_rotation_matrix(q)
    np.testing.assert_allclose(quat.rotate(q, v), np.einsum("nij,nj->ni", r, v), atol=1e-12)
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", r, r), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    # v = q (x) v (x) q* literally
    v4 = np.concatenate((np.zeros((500, 1)), v), axis=1)
    lit = quat.multiply(quat.multiply(q, v4), quat.conjugate(q))
    np.testing.assert_allclose(lit[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(lit[:, 1:], quat.rotate(q, v), atol=1e-12)
    # composition: rotating by p (x) q is rotating by q then by p
    np.testing.assert_allclose(quat.rotate(quat.multiply(p, q), v), quat.rotate(p, quat.rotate(q, v)), atol=1e-12)
    np.testing.assert_allclose(quat.rotate_inverse(q, quat.rotate(q, v)), v, atol=1e-12)
    # from_rotation_matrix inverts to_rotation_matrix up to sign
    np.testing.assert_allclose(quat.from_rotation_matrix(r), quat.canonical(q), atol=1e-12)


@pytest.mark.timeout(10)
def test_euler_conventions_ned_frd():
    # yaw 90 deg: body x (forward) points east
    np.testing.assert_allclose(quat.rotate(quat.from_euler(0.0, 0.0, math.pi / 2), np.array([1.0, 0, 0])),
                               [0.0, 1.0, 0.0], atol=1e-15)
    # pitch +30 deg (nose up): body x points up, i.e. negative NED z
    fwd = quat.rotate(quat.from_euler(0.0, math.radians(30), 0.0), np.array([1.0, 0, 0]))
    np.testing.assert_allclose(fwd, [math.cos(math.radians(30)), 0.0, -0.5], atol=1e-15)
    # roll +30 deg (right wing down): body y points down, positive NED z
    right = quat.rotate(quat.from_euler(math.radians(30), 0.0, 0.0), np.array([0.0, 1.0, 0]))
    np.testing.assert_allclose(right, [0.0, math.cos(math.radians(30)), 0.5], atol=1e-15)
    rng = np.random.default_rng(5)
    roll, pitch, yaw = rng.uniform(-3.1, 3.1, 300), rng.uniform(-1.5, 1.5, 300), rng.uniform(-3.1, 3.1, 300)
    r2, p2, y2 = quat.to_euler(quat.from_euler(roll, pitch, yaw))
    np.testing.assert_allclose(np.stack((r2, p2, y2)), np.stack((roll, pitch, yaw)), atol=1e-9)
    q = quat.random_unit(rng, 300)
    np.testing.assert_allclose(quat.angle_between(q, -q), 0.0, atol=1e-7)
    rv = rng.normal(size=(300, 3))
    np.testing.assert_allclose(quat.angle_between(quat.IDENTITY_WXYZ, quat.from_rotation_vector(rv)),
                               np.minimum(np.linalg.norm(rv, axis=1) % (2 * np.pi),
                                          2 * np.pi - np.linalg.norm(rv, axis=1) % (2 * np.pi)), atol=1e-7)


@pytest.mark.timeout(10)
def test_scipy_order_conversion_round_trip():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(6)
    q = quat.random_unit(rng, 100)
    r = Rotation.from_quat(quat.to_scipy_xyzw(q)).as_matrix()
    np.testing.assert_allclose(r, quat.to_rotation_matrix(q), atol=1e-12)
    np.testing.assert_array_equal(quat.from_scipy_xyzw(quat.to_scipy_xyzw(q)), q)


@pytest.mark.timeout(10)
def test_frames_paper_zup_and_yaw_rotation():
    rng = np.random.default_rng(7)
    p = rng.normal(size=(50, 3))
    np.testing.assert_array_equal(ned_to_paper_zup(paper_zup_to_ned(p)), p)
    np.testing.assert_array_equal(paper_zup_to_ned(np.array([1.0, 2.0, 3.0])), [1.0, -2.0, -3.0])
    yaw = rng.uniform(-7, 7, 50)
    r2 = yaw_rotation_2d(yaw)
    r3 = quat.to_rotation_matrix(quat.from_euler(np.zeros(50), np.zeros(50), yaw))
    np.testing.assert_allclose(r2, r3[:, :2, :2], atol=1e-12)
    w = wrap_pi(yaw)
    assert np.all((w >= -np.pi) & (w < np.pi))
    np.testing.assert_allclose(np.cos(w), np.cos(yaw), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(yaw), atol=1e-12)
