"""The onboard attitude loop compiled (numba, cached on disk in __pycache__): quaternion error, attitude LQR,
allocation with its priorities, and the ESC's inverse map to PWM, vehicle by vehicle over the whole fleet.

flight.attitude's numpy methods (`AttitudeLqr.torque`, `ControlAllocator.allocate`) are the same law written as
array operations and stay as the test oracle (tests/test_kernels.py); `AttitudeLqr.update` runs this kernel.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from model.airframe import PWM_MAX_US, PWM_MIN_US


@nb.njit(cache=True, nogil=True)
def attitude_pwm(q_d, q, omega, omega_ff, thrust_n, kq, kw, j, col_rp, col_yaw, t_max, pwm_out):
    """Setpoints and states of N vehicles -> pwm_out (N, 4), us (flight.attitude: eq. 15 and the allocator).

    q_d, q (N, 4) scalar first; omega, omega_ff (N, 3) FRD; thrust_n (N,); kq, kw (3, 3) the gain's transposed
    blocks (tau = -(q_e,v kq + w_e kw) + omega x J omega); j (3,) inertia; col_rp (4, 2), col_yaw (4,) the
    mixer inverse's torque columns; t_max the rotor thrust limit.
    """
    n = q.shape[0]
    rp = np.empty(4)
    yaw = np.empty(4)
    t = np.empty(4)
    tol = 1e-9 * t_max
    for i in range(n):
        # q_e = q_d^* ⊗ q, the short way round
        pw, px, py, pz = q_d[i, 0], -q_d[i, 1], -q_d[i, 2], -q_d[i, 3]
        qw, qx, qy, qz = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        ew = pw * qw - px * qx - py * qy - pz * qz
        ex = pw * qx + px * qw + py * qz - pz * qy
        ey = pw * qy - px * qz + py * qw + pz * qx
        ez = pw * qz + px * qy - py * qx + pz * qw
        if ew < 0.0:
            ex, ey, ez = -ex, -ey, -ez
        wx, wy, wz = omega[i, 0], omega[i, 1], omega[i, 2]
        ux, uy, uz = wx - omega_ff[i, 0], wy - omega_ff[i, 1], wz - omega_ff[i, 2]
        tau0 = -((ex * kq[0, 0] + ey * kq[1, 0] + ez * kq[2, 0]) + (ux * kw[0, 0] + uy * kw[1, 0] + uz * kw[2, 0]))
        tau1 = -((ex * kq[0, 1] + ey * kq[1, 1] + ez * kq[2, 1]) + (ux * kw[0, 1] + uy * kw[1, 1] + uz * kw[2, 1]))
        tau2 = -((ex * kq[0, 2] + ey * kq[1, 2] + ez * kq[2, 2]) + (ux * kw[0, 2] + uy * kw[1, 2] + uz * kw[2, 2]))
        tau0 += (j[2] - j[1]) * wy * wz
        tau1 += (j[0] - j[2]) * wz * wx
        tau2 += (j[1] - j[0]) * wx * wy
        # allocation (flight.attitude.ControlAllocator)
        base = min(max(thrust_n[i], 0.0), 4.0 * t_max) * 0.25
        feasible = True
        for c in range(4):
            rp[c] = tau0 * col_rp[c, 0] + tau1 * col_rp[c, 1]
            yaw[c] = tau2 * col_yaw[c]
            e = base + rp[c] + yaw[c]
            if not (e >= -tol and e <= t_max + tol):
                feasible = False
            t[c] = min(max(e, 0.0), t_max)
        if not feasible:
            spread = max(max(rp[0], rp[1]), max(rp[2], rp[3])) - min(min(rp[0], rp[1]), min(rp[2], rp[3]))
            scale = t_max / max(spread, 1e-300) if spread > t_max else 1.0
            for c in range(4):
                rp[c] = rp[c] * scale
            lo = -min(min(rp[0], rp[1]), min(rp[2], rp[3]))
            hi = t_max - max(max(rp[0], rp[1]), max(rp[2], rp[3]))
            b = min(max(base, lo), hi)
            room = np.inf
            for c in range(4):
                t[c] = b + rp[c]
                if yaw[c] > 0.0:
                    room = min(room, (t_max - t[c]) / yaw[c])
                elif yaw[c] < 0.0:
                    room = min(room, -t[c] / yaw[c])
            k = min(max(room, 0.0), 1.0)
            for c in range(4):
                t[c] = min(max(t[c] + k * yaw[c], 0.0), t_max)
        for c in range(4):  # the ESC's steady-state inverse (model.airframe.thrust_to_pwm_us)
            u = min(max(t[c] / t_max, 0.0), 1.0)
            pwm_out[i, c] = PWM_MIN_US + (PWM_MAX_US - PWM_MIN_US) * u
