"""flight.formation: leader-frame errors (eqs. 19-20), the sliding surface (eq. 21), the reaching law (eq. 22)
met by the derived follower acceleration (eq. 23), and the attitude-copy law (eq. 24)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from flight.formation import AttitudeCopyLaw, FormationGains, FormationSmc, LeaderState, SlotReference
from model import quaternion as quat


def _leader(pos, vel, yaw, yaw_rate, acc=None, yaw_acc=0.0) -> LeaderState:
    pos = np.asarray(pos, float)
    return LeaderState(pos, np.asarray(vel, float), np.zeros_like(pos) if acc is None else np.asarray(acc, float),
                       np.asarray(yaw, float), np.asarray(yaw_rate, float), np.asarray(yaw_acc, float))


@pytest.mark.timeout(10)
def test_relative_offset_is_in_the_leader_heading_frame():
    smc = FormationSmc()
    # leader facing east (yaw 90 deg): a follower 1 m east is 1 m forward, 1 m south is 1 m to the right
    lead = _leader([[10.0, 5.0, -1.0]], [[0.0, 0.0, 0.0]], np.array([math.pi / 2]), np.array([0.0]))
    fol = np.array([[10.0, 6.0, -1.0], [9.0, 5.0, -1.0], [10.0, 5.0, -3.0]])
    r, r_dot = smc.relative(lead, fol, np.zeros((3, 3)))
    np.testing.assert_allclose(r, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -2.0]], atol=1e-15)
    np.testing.assert_allclose(r_dot, 0.0, atol=1e-15)


@pytest.mark.timeout(20)
def test_relative_rate_matches_finite_differences():
    smc = FormationSmc()
    rng = np.random.default_rng(40)
    m = 200
    pl, vl = rng.normal(size=(m, 3)), rng.normal(size=(m, 3))
    pf, vf = rng.normal(size=(m, 3)) * 5, rng.normal(size=(m, 3))
    yaw, yaw_rate = rng.uniform(-np.pi, np.pi, m), rng.uniform(-1.0, 1.0, m)
    h = 1e-6

    def r_at(t):
        lead = _leader(pl + vl * t, vl, yaw + yaw_rate * t, yaw_rate)
        return smc.relative(lead, pf + vf * t, vf)

    r0, rd0 = r_at(0.0)
    fd = (r_at(h)[0] - r_at(-h)[0]) / (2 * h)
    np.testing.assert_allclose(rd0, fd, rtol=0, atol=1e-6)


@pytest.mark.timeout(10)
def test_rigid_formation_gets_centripetal_acceleration():
    """On its slot and moving rigidly with a turning leader, e = e' = s = 0 and a_F = a_L - psi'^2 dp_h."""
    smc = FormationSmc()
    rng = np.random.default_rng(41)
    m = 100
    yaw, w = rng.uniform(-np.pi, np.pi, m), rng.uniform(-1.0, 1.0, m)
    slot = rng.normal(size=(m, 3)) * 3.0
    pl, vl, al = rng.normal(size=(m, 3)), rng.normal(size=(m, 3)), rng.normal(size=(m, 3))
    c, s = np.cos(yaw), np.sin(yaw)
    dp = np.column_stack((c * slot[:, 0] - s * slot[:, 1], s * slot[:, 0] + c * slot[:, 1], slot[:, 2]))
    omega = np.column_stack((np.zeros(m), np.zeros(m), w))
    vf = vl + np.cross(omega, dp)
    out = smc.update(_leader(pl, vl, yaw, w, al), pl + dp, vf, SlotReference(slot))
    np.testing.assert_allclose(out.error_frd_m, 0.0, atol=1e-12)
    np.testing.assert_allclose(out.sliding_frd_m_s, 0.0, atol=1e-12)
    expect = al - (w * w)[:, None] * np.column_stack((dp[:, 0], dp[:, 1], np.zeros(m)))
    np.testing.assert_allclose(out.acc_ned_m_s2, expect, atol=1e-12)


@pytest.mark.timeout(10)
def test_reaching_law_holds_when_unsaturated():
    """e'' = -fb with the derived a_F, so s' = -k s - eta sat(s / Phi) (eq. 22), checked by differentiating."""
    g = FormationGains()
    smc = FormationSmc(g)
    rng = np.random.default_rng(42)
    m = 100
    yaw, w = rng.uniform(-np.pi, np.pi, m), rng.uniform(-0.5, 0.5, m)
    pl, vl = rng.normal(size=(m, 3)), rng.normal(size=(m, 3))
    slot = rng.normal(size=(m, 3)) * 3.0
    c, sn = np.cos(yaw), np.sin(yaw)
    dp = np.column_stack((c * slot[:, 0] - sn * slot[:, 1], sn * slot[:, 0] + c * slot[:, 1], slot[:, 2]))
    pf, vf = pl + dp + rng.normal(size=(m, 3)) * 0.3, vl + rng.normal(size=(m, 3)) * 0.3
    lead0 = _leader(pl, vl, yaw, w)
    out0 = smc.update(lead0, pf, vf, SlotReference(slot))
    a_f = out0.acc_ned_m_s2
    h = 1e-5
    lead1 = _leader(pl + vl * h, vl, yaw + w * h, w)
    out1 = smc.update(lead1, pf + vf * h + 0.5 * a_f * h * h, vf + a_f * h, SlotReference(slot))
    s0 = out0.sliding_frd_m_s
    s_dot = (out1.sliding_frd_m_s - s0) / h
    law = -g.k_s * s0 - g.eta_m_s2 * np.clip(s0 / g.phi_m_s, -1.0, 1.0)
    e_dot = s0 - g.lambda_s * out0.error_frd_m
    fb = g.lambda_s * e_dot + g.k_s * s0 + g.eta_m_s2 * np.clip(s0 / g.phi_m_s, -1.0, 1.0)
    unsat = np.linalg.norm(fb, axis=1) < g.acc_max_m_s2
    assert unsat.sum() > 50
    np.testing.assert_allclose(s_dot[unsat], law[unsat], rtol=0, atol=1e-3)


@pytest.mark.timeout(60)
def test_sliding_variable_enters_boundary_layer_in_bounded_time():
    """100 random cases: the follower a double integrator obeying a_F, the leader at a random constant velocity
    and a constant yaw rate.  Every |s| enters the layer within 10 s, stays, and the error then drops below 1 cm."""
    g = FormationGains()
    smc = FormationSmc(g)
    rng = np.random.default_rng(43)
    m = 100
    p_l = rng.uniform(-10, 10, (m, 3))
    v_l = rng.uniform(-1.0, 1.0, (m, 3))
    v_l[:, 2] *= 0.2
    yaw = rng.uniform(-np.pi, np.pi, m)
    yaw_rate = rng.uniform(-0.3, 0.3, m)
    slot = rng.uniform(-5.0, 5.0, (m, 3))
    slot[:, 2] = rng.uniform(-1.0, 1.0, m)
    p_f = p_l + rng.uniform(-8.0, 8.0, (m, 3))
    v_f = v_l + rng.uniform(-3.0, 3.0, (m, 3))
    dt, t_end = 0.005, 20.0
    steps = int(round(t_end / dt))
    entered = np.full(m, np.nan)
    left_after_entry = np.zeros(m, dtype=bool)
    err_norm = np.zeros((steps, m))
    s_initial = None
    for k in range(steps):
        t = k * dt
        lead = _leader(p_l + v_l * t, v_l, yaw + yaw_rate * t, yaw_rate)
        out = smc.update(lead, p_f, v_f, SlotReference(slot))
        s_max = np.max(np.abs(out.sliding_frd_m_s), axis=1)
        if s_initial is None:
            s_initial = s_max
        inside = s_max < g.phi_m_s
        new = inside & np.isnan(entered)
        entered[new] = t
        left_after_entry |= ~inside & ~np.isnan(entered)
        err_norm[k] = np.linalg.norm(out.error_frd_m, axis=1)
        a = out.acc_ned_m_s2
        p_f = p_f + v_f * dt + 0.5 * a * dt * dt
        v_f = v_f + a * dt
    assert np.median(s_initial) > 5 * g.phi_m_s  # the cases start well outside the layer
    assert not np.isnan(entered).any()
    assert np.max(entered) < 10.0
    assert not left_after_entry.any()
    # after entering, the error converges: below 1 cm by 10 s after entry and for the rest of the run
    for i in range(m):
        k0 = int(round((entered[i] + 10.0) / dt))
        assert err_norm[k0:, i].max() < 0.01, (i, entered[i], err_norm[k0:, i].max())


@pytest.mark.timeout(10)
def test_attitude_copy_law_copies_the_leader():
    law = AttitudeCopyLaw()
    rng = np.random.default_rng(44)
    m = 50
    roll, pitch, yaw = rng.uniform(-0.5, 0.5, m), rng.uniform(-0.5, 0.5, m), rng.uniform(-3, 3, m)
    q_l = quat.from_euler(roll, pitch, yaw)
    rates = rng.normal(size=(m, 3))
    thrust = rng.uniform(1.0, 4.0, m)
    sp = law.update(q_l, rates, rates, thrust)
    np.testing.assert_allclose(np.degrees(quat.angle_between(sp.q_wxyz, q_l)), 0.0, atol=1e-5)
    np.testing.assert_array_equal(sp.thrust_n, thrust)
    # rate difference feeds pitch and roll with lambda
    sp = law.update(q_l, rates, rates - np.array([1.0, 2.0, 0.0]), thrust)
    r2, p2, y2 = quat.to_euler(sp.q_wxyz)
    np.testing.assert_allclose(r2, roll + law.lambda_phi_s * 1.0, atol=1e-12)
    np.testing.assert_allclose(p2, pitch + law.lambda_theta_s * 2.0, atol=1e-12)
    np.testing.assert_allclose(np.cos(y2 - yaw), 1.0, atol=1e-12)


@pytest.mark.timeout(10)
def test_formation_gains_validation():
    for bad in (dict(lambda_s=0.0), dict(eta_m_s2=-1.0), dict(phi_m_s=float("nan")), dict(k_s=-0.1),
                dict(acc_max_m_s2=float("inf"))):
        with pytest.raises(ValueError):
            FormationGains(**bad)
    FormationGains(k_s=0.0)  # a pure switching law is allowed
