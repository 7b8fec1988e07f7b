"""The fleet's physics compiled (numba, cached on disk in __pycache__): ESC map, RK4 of the rigid body and the
rotors (sim.dynamics' equations), and ground contact, vehicle by vehicle over the whole fleet in one call.

sim.dynamics.Dynamics (numpy) is the same model written as array operations; it stays as the test oracle
(tests/test_kernels.py: the compiled fleet matches it to 1e-12 on every state over whole scenarios).  The
arithmetic is written out per vehicle in the oracle's order where it matters; the remaining differences are
rounding (a few ulp per step).

Numba, not Cython or a C extension: it compiles these loops from the same Python source at first use with no
build step on install, caches the machine code next to the source (`cache=True`), and is the field's usual
choice for array kernels (listed on PyPI, wheels for every platform CI uses).
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from model.airframe import PWM_MAX_US, PWM_MIN_US, Airframe

# params: the airframe's constants, packed for the kernel (`physics_params`)
_P_INV_MASS, _P_G, _P_JX, _P_JY, _P_JZ, _P_KT, _P_INV_TAU, _P_W_MAX = range(8)


def physics_params(airframe: Airframe) -> tuple[np.ndarray, np.ndarray]:
    """(params (8,), mixer (4, 4)) for `fleet_substeps`: the airframe's constants and its eq. 11 mixer."""
    j = airframe.inertia_diag
    p = np.array([1.0 / airframe.mass_kg, airframe.gravity_m_s2, j[0], j[1], j[2], airframe.k_thrust_n_per_rad2_s2,
                  1.0 / airframe.motor_time_constant_s, airframe.max_rotor_speed_rad_s])
    return p, np.ascontiguousarray(airframe.mixer_matrix, dtype=np.float64)


@nb.njit(cache=True, nogil=True)
def _derivative(s, w_cmd, fx, fy, fz, tx, ty, tz, p, mixer, d):
    """d = x' for one vehicle's state s (17,) (sim.dynamics, eqs. 7-10)."""
    inv_m, kt = p[_P_INV_MASS], p[_P_KT]
    qw, qx, qy, qz = s[6], s[7], s[8], s[9]
    wx, wy, wz = s[10], s[11], s[12]
    t0 = kt * (s[13] * s[13])
    t1 = kt * (s[14] * s[14])
    t2 = kt * (s[15] * s[15])
    t3 = kt * (s[16] * s[16])
    u1 = mixer[0, 0] * t0 + mixer[0, 1] * t1 + mixer[0, 2] * t2 + mixer[0, 3] * t3
    u2 = mixer[1, 0] * t0 + mixer[1, 1] * t1 + mixer[1, 2] * t2 + mixer[1, 3] * t3
    u3 = mixer[2, 0] * t0 + mixer[2, 1] * t1 + mixer[2, 2] * t2 + mixer[2, 3] * t3
    u4 = mixer[3, 0] * t0 + mixer[3, 1] * t1 + mixer[3, 2] * t2 + mixer[3, 3] * t3
    d[0], d[1], d[2] = s[3], s[4], s[5]
    # R(q) [0, 0, -U1] / m: the body z axis times -U1 / m
    bx = 2.0 * (qx * qz + qw * qy)
    by = 2.0 * (qy * qz - qw * qx)
    bz = qw * qw - qx * qx - qy * qy + qz * qz
    d[3] = -inv_m * bx * u1 + fx * inv_m
    d[4] = -inv_m * by * u1 + fy * inv_m
    d[5] = -inv_m * bz * u1 + p[_P_G] + fz * inv_m
    # q' = 1/2 q ⊗ [0, omega]
    d[6] = 0.5 * (-qx * wx - qy * wy - qz * wz)
    d[7] = 0.5 * (qw * wx + qy * wz - qz * wy)
    d[8] = 0.5 * (qw * wy + qz * wx - qx * wz)
    d[9] = 0.5 * (qw * wz + qx * wy - qy * wx)
    jx, jy, jz = p[_P_JX], p[_P_JY], p[_P_JZ]
    # J w' = tau_u + tau_ext - omega x J omega
    d[10] = (u2 - (jz - jy) * wy * wz + tx) * (1.0 / jx)
    d[11] = (u3 - (jx - jz) * wz * wx + ty) * (1.0 / jy)
    d[12] = (u4 - (jy - jx) * wx * wy + tz) * (1.0 / jz)
    inv_tau = p[_P_INV_TAU]
    for c in range(4):
        d[13 + c] = (w_cmd[c] - s[13 + c]) * inv_tau


@nb.njit(cache=True, nogil=True)
def fleet_substeps(x, pwm_us, force, torque, dt, substeps, ground, on_ground, touchdown_speed, acc, p, mixer):
    """Advance every vehicle `substeps` RK4 steps of dt with its pulses and external force and torque held.

    x (17, N) is updated in place; pwm_us (N, 4) already clipped to 1000-2000; force (3, N) NED and torque
    (3, N) FRD (zeros for none); with `ground`, contact after every substep updates on_ground (N,) bool and
    touchdown_speed (N,); acc (3, N) receives the NED acceleration of the last substep.
    """
    n = x.shape[1]
    s = np.empty(17)
    k = np.empty(17)
    total = np.empty(17)
    stage = np.empty(17)
    w_cmd = np.empty(4)
    half = 0.5 * dt
    for i in range(n):
        for c in range(4):  # the ESC map: rotor speed command from the pulse
            u = (pwm_us[i, c] - PWM_MIN_US) / (PWM_MAX_US - PWM_MIN_US)
            u = min(max(u, 0.0), 1.0)
            w_cmd[c] = p[_P_W_MAX] * math.sqrt(u)
        fx, fy, fz = force[0, i], force[1, i], force[2, i]
        tx, ty, tz = torque[0, i], torque[1, i], torque[2, i]
        for r in range(17):
            s[r] = x[r, i]
        grounded = on_ground[i]
        v0, v1, v2 = s[3], s[4], s[5]
        for _ in range(substeps):
            v0, v1, v2 = s[3], s[4], s[5]
            _derivative(s, w_cmd, fx, fy, fz, tx, ty, tz, p, mixer, k)
            for r in range(17):
                total[r] = k[r]
                stage[r] = s[r] + half * k[r]
            _derivative(stage, w_cmd, fx, fy, fz, tx, ty, tz, p, mixer, k)
            for r in range(17):
                total[r] += 2.0 * k[r]
                stage[r] = k[r] * half + s[r]
            _derivative(stage, w_cmd, fx, fy, fz, tx, ty, tz, p, mixer, k)
            for r in range(17):
                total[r] += 2.0 * k[r]
                stage[r] = k[r] * dt + s[r]
            _derivative(stage, w_cmd, fx, fy, fz, tx, ty, tz, p, mixer, k)
            for r in range(17):
                s[r] = (total[r] + k[r]) * (dt / 6.0) + s[r]
            norm = math.sqrt(s[6] * s[6] + s[7] * s[7] + s[8] * s[8] + s[9] * s[9])
            for r in range(6, 10):
                s[r] /= norm
            if ground:
                hit = s[2] >= 0.0
                if hit:
                    if not grounded:
                        touchdown_speed[i] = math.sqrt(s[3] * s[3] + s[4] * s[4] + s[5] * s[5])
                    s[2] = 0.0
                    for r in (3, 4, 5, 10, 11, 12):
                        s[r] = 0.0
                    # levelled, yaw kept (sim.fleet)
                    qw, qx, qy, qz = s[6], s[7], s[8], s[9]
                    yaw = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
                    s[6], s[7], s[8], s[9] = math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)
                grounded = hit
        acc[0, i] = (s[3] - v0) / dt
        acc[1, i] = (s[4] - v1) / dt
        acc[2, i] = (s[5] - v2) / dt
        for r in range(17):
            x[r, i] = s[r]
        on_ground[i] = grounded
