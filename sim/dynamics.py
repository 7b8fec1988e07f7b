"""Rigid-body and rotor dynamics of N quadrotors (paper eqs. 7-10), and one RK4 step, in numpy.

The fleet steps with the compiled kernel of the same equations (sim.kernels); this array formulation is its
test oracle (tests/test_kernels.py) and the reference for reading the model.

The state of the fleet is one array ``X`` of shape (17, N), one row per state component so that each row
is contiguous (the fleet exposes (N, ...) views of it):

    X[0:3]    pos_ned_m          position of the centre of mass, NED, m
    X[3:6]    vel_ned_m_s        velocity, NED, m/s
    X[6:10]   q_wxyz             attitude, body (FRD) -> world (NED), unit quaternion
    X[10:13]  omega_frd_rad_s    body angular rate, FRD, rad/s
    X[13:17]  rotor_speed_rad_s  rotor speeds, paper eq. 11 order (FL, FR, RR, RL), rad/s

Equations (NED, so gravity is +g on z and thrust acts along -z_body):

    p'   = v
    v'   = R(q) [0, 0, -sum T_i] / m + [0, 0, g] + F_ext / m                             (eq. 7)
    q'   = 1/2 q ⊗ [0, omega]                                                              (eq. 8)
    J w' = tau_u + tau_ext - omega x J omega                                               (eq. 9)
    w_i' = (w_cmd,i - w_i) / tau_m        T_i = kT w_i^2,  Q_i = kD w_i^2                   (eq. 10)

with [U1, tau_u] = M T from the mixer of eq. 11 (model.airframe).  F_ext and tau_ext come from the disturbances
(sim.disturbances), wind drag among them.

Every bilinear term (the body z axis from q q^T, q' from q omega^T, the gyroscopic term from omega omega^T)
is one constant matrix times the outer product of z = [q, omega] with itself, so one derivative costs about
fifteen numpy calls whatever N is: numpy call overhead, not arithmetic, sets the pace of a small fleet.
"""
from __future__ import annotations

import numpy as np

from model.airframe import Airframe

STATE_SIZE = 17


def _quat_rate_matrix() -> np.ndarray:
    """C (4, 12) with q' = 1/2 C vec(q omega^T) for q' = 1/2 q ⊗ [0, omega]."""
    c = np.zeros((4, 4, 3))
    # q ⊗ (0, w): w-part = -qv.w ; v-part = q0 w + qv x w
    for k in range(3):
        c[0, 1 + k, k] = -1.0
        c[1 + k, 0, k] = 1.0
    # qv x w: (qy wz - qz wy, qz wx - qx wz, qx wy - qy wx); qv index j=1..3 -> x,y,z
    c[1, 2, 2], c[1, 3, 1] = 1.0, -1.0
    c[2, 3, 0], c[2, 1, 2] = 1.0, -1.0
    c[3, 1, 1], c[3, 2, 0] = 1.0, -1.0
    return 0.5 * c.reshape(4, 12)


def _body_z_matrix() -> np.ndarray:
    """Z (3, 16) with R(q)[:, 2] = Z vec(q q^T) (the body z axis in NED)."""
    z = np.zeros((3, 4, 4))
    # 2 (qx qz + qw qy), 2 (qy qz - qw qx), qw^2 - qx^2 - qy^2 + qz^2
    z[0, 1, 3] = z[0, 3, 1] = 1.0
    z[0, 0, 2] = z[0, 2, 0] = 1.0
    z[1, 2, 3] = z[1, 3, 2] = 1.0
    z[1, 0, 1] = z[1, 1, 0] = -1.0
    z[2, 0, 0], z[2, 1, 1], z[2, 2, 2], z[2, 3, 3] = 1.0, -1.0, -1.0, 1.0
    return z.reshape(3, 16)


def _gyro_matrix(j: np.ndarray) -> np.ndarray:
    """G (3, 9) with omega x (J omega) = G vec(omega omega^T), J = diag(j)."""
    jx, jy, jz = j
    g = np.zeros((3, 3, 3))
    g[0, 1, 2], g[1, 2, 0], g[2, 0, 1] = jz - jy, jx - jz, jy - jx
    return g.reshape(3, 9)


class Inputs:
    """What is held over one physics step (arrays of shape (k, N)): rotor speed commands (4, N) and, when
    present, external force (3, N, NED) and torque (3, N, FRD)."""

    __slots__ = ("rotor_speed_cmd_rad_s", "force_ned_n", "torque_frd_nm")

    def __init__(self, rotor_speed_cmd_rad_s, force_ned_n=None, torque_frd_nm=None):
        self.rotor_speed_cmd_rad_s = rotor_speed_cmd_rad_s
        self.force_ned_n = force_ned_n
        self.torque_frd_nm = torque_frd_nm


class Dynamics:
    """The derivative of the fleet state for one airframe, with constants precomputed."""

    def __init__(self, airframe: Airframe) -> None:
        self.airframe = airframe
        self.inv_mass = 1.0 / airframe.mass_kg
        self.g = airframe.gravity_m_s2
        self.j = airframe.inertia_diag
        self.inv_j = (1.0 / self.j)[:, None]
        self.kt = airframe.k_thrust_n_per_rad2_s2
        self.mixer = airframe.mixer_matrix  # [U1, tau_x, tau_y, tau_z] = M T
        self.inv_tau_m = 1.0 / airframe.motor_time_constant_s
        self.cq = _quat_rate_matrix()
        self.zq = _body_z_matrix() * (-self.inv_mass)
        self.gyro = _gyro_matrix(self.j)
        self.gravity = np.array([0.0, 0.0, self.g])[:, None]
        # One (10, 49) matrix on vec(z z^T), z = [q (4), omega (3)]: rows 0-2 body z axis * (-1/m), rows 3-6 q',
        # rows 7-9 omega x J omega.
        big = np.zeros((10, 7, 7))
        big[0:3, 0:4, 0:4] = self.zq.reshape(3, 4, 4)
        big[3:7, 0:4, 4:7] = self.cq.reshape(4, 4, 3)
        big[7:10, 4:7, 4:7] = self.gyro.reshape(3, 3, 3)
        self.bilinear = big.reshape(10, 49)
        self.mixer_kt = self.mixer * self.kt

    def rotor_thrusts_n(self, rotor_speed_rad_s: np.ndarray) -> np.ndarray:
        return self.kt * rotor_speed_rad_s * rotor_speed_rad_s

    def derivative(self, x: np.ndarray, u: Inputs) -> np.ndarray:
        n = x.shape[1]
        z = x[6:13]  # q (4) and omega (3), contiguous rows
        bil = self.bilinear @ (z[:, None, :] * z[None, :, :]).reshape(49, n)  # (10, N)
        rotor = x[13:17]
        wrench = self.mixer_kt @ (rotor * rotor)  # (4, N): U1, tau_x, tau_y, tau_z from T_i = kT w_i^2
        dx = np.empty_like(x)
        dx[0:3] = x[3:6]
        acc = dx[3:6]
        np.multiply(bil[0:3], wrench[0], out=acc)
        acc += self.gravity
        if u.force_ned_n is not None:
            acc += u.force_ned_n * self.inv_mass
        dx[6:10] = bil[3:7]
        tau = wrench[1:4] - bil[7:10]
        if u.torque_frd_nm is not None:
            tau += u.torque_frd_nm
        np.multiply(tau, self.inv_j, out=dx[10:13])
        np.multiply(u.rotor_speed_cmd_rad_s - rotor, self.inv_tau_m, out=dx[13:17])
        return dx

    def rk4_step(self, x: np.ndarray, u: Inputs, dt: float) -> np.ndarray:
        """One classical Runge-Kutta step of length dt with inputs held; the quaternion is renormalised.

        x + dt/6 (k1 + 2 k2 + 2 k3 + k4), accumulated in place (fewer temporaries for a large fleet).
        """
        half = 0.5 * dt
        k = self.derivative(x, u)
        total = k.copy()
        stage = x + half * k
        k = self.derivative(stage, u)
        total += 2.0 * k
        np.multiply(k, half, out=stage)
        stage += x
        k = self.derivative(stage, u)
        total += 2.0 * k
        np.multiply(k, dt, out=stage)
        stage += x
        total += self.derivative(stage, u)
        total *= dt / 6.0
        total += x
        q = total[6:10]
        q /= np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        return total
