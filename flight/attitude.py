"""The onboard attitude loop: quaternion LQR (eq. 15) -> torques -> allocation (eq. 11 inverse) -> PWM.

This runs in every vehicle's firmware at the control rate (200 Hz by default): `AttitudeLqr.update` in a compiled
kernel (flight.attitude_kernel) over the whole fleet; the numpy methods below are the same law, and its test oracle.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from flight.lqr import attitude_model, lqr_gain
from model import quaternion as quat
from model.airframe import Airframe


@dataclasses.dataclass
class AttitudeThrustSetpoint:
    """The cascade's contract between the position loop and the attitude loop (arrays of shape (N, ...))."""

    q_wxyz: np.ndarray
    """Desired attitude, body FRD -> NED, unit, (N, 4)."""
    thrust_n: np.ndarray
    """Desired collective thrust along -z_body, N, (N,)."""
    omega_ff_frd_rad_s: np.ndarray | None = None
    """Body-rate feed-forward, FRD, rad/s, (N, 3); None = zero."""


@dataclasses.dataclass(frozen=True)
class AttitudeLqrWeights:
    """Q = diag(q_att, q_att, q_att_yaw, q_rate, q_rate, q_rate_yaw), R = r * I (paper eq. 17)."""

    q_att: float = 250.0
    q_att_yaw: float = 62.5
    q_rate: float = 0.05
    q_rate_yaw: float = 0.05
    r: float = 1.0e3

    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        q = np.diag([self.q_att, self.q_att, self.q_att_yaw, self.q_rate, self.q_rate, self.q_rate_yaw])
        return q, self.r * np.eye(3)


class ControlAllocator:
    """Inverse of the eq. 11 mixer with rotor thrust limits [0, T_max].

    Priorities when the demand is infeasible: roll and pitch torque first (scaled down only when their own
    spread exceeds the thrust range), then collective thrust (shifted only as far as needed to fit), then
    yaw torque (scaled into the headroom that remains).  Feasible demands are met exactly.
    """

    def __init__(self, airframe: Airframe) -> None:
        self.airframe = airframe
        self.t_max = airframe.max_rotor_thrust_n
        minv = airframe.mixer_inverse
        self.col_rp = minv[:, 1:3]  # (4, 2): per-motor thrust per unit roll/pitch torque
        self.col_yaw = minv[:, 3]  # (4,)

    def allocate(self, thrust_n: np.ndarray, torque_frd_nm: np.ndarray) -> np.ndarray:
        """Collective thrust (N,) and torques (N, 3) -> rotor thrusts (N, 4) within [0, T_max]."""
        t_max = self.t_max
        base = np.minimum(np.maximum(np.asarray(thrust_n, float), 0.0), 4.0 * t_max) * 0.25
        rp = torque_frd_nm[:, 0:2] @ self.col_rp.T  # (N, 4)
        yaw = torque_frd_nm[:, 2:3] * self.col_yaw[None, :]  # (N, 4)
        exact = base[:, None] + rp + yaw
        tol = 1e-9 * t_max
        feasible = ((exact >= -tol) & (exact <= t_max + tol)).all(axis=1)
        exact = np.minimum(np.maximum(exact, 0.0), t_max)
        if feasible.all():
            return exact  # every demand feasible: met exactly (to rounding)
        spread = rp.max(axis=1) - rp.min(axis=1)
        scale = np.where(spread > t_max, t_max / np.maximum(spread, 1e-300), 1.0)
        rp = rp * scale[:, None]
        lo = -rp.min(axis=1)  # base must be >= lo so that no rotor goes below 0
        hi = t_max - rp.max(axis=1)
        base = np.minimum(np.maximum(base, lo), hi)
        t = base[:, None] + rp
        # Largest k in [0, 1] with 0 <= t + k yaw <= t_max for every rotor.
        with np.errstate(divide="ignore", invalid="ignore"):
            room = np.where(yaw > 0, (t_max - t) / yaw, np.where(yaw < 0, -t / yaw, np.inf))
        k = np.minimum(np.maximum(np.min(room, axis=1), 0.0), 1.0)
        prioritised = np.minimum(np.maximum(t + k[:, None] * yaw, 0.0), t_max)
        return np.where(feasible[:, None], exact, prioritised)


class AttitudeLqr:
    """Quaternion attitude LQR on x_A = [q_vec of the attitude error, omega - omega_ff] (paper eq. 15).

    The error quaternion is q_e = q_d^* ⊗ q (the current attitude seen from the desired one, body axes), taken
    with q_e,w >= 0 so the vehicle turns the short way; the torque is tau = -K x_A + omega x J omega (the
    gyroscopic term of eq. 9 is cancelled, so the loop sees the linear model of eq. 15).
    """

    def __init__(self, airframe: Airframe | None = None, weights: AttitudeLqrWeights | None = None) -> None:
        self.airframe = airframe or Airframe()
        self.weights = weights or AttitudeLqrWeights()
        a, b = attitude_model(self.airframe.inertia_diag)
        q, r = self.weights.matrices()
        self.gain = lqr_gain(a, b, q, r)  # (3, 6)
        self.a, self.b = a, b
        self.allocator = ControlAllocator(self.airframe)
        self._kq = self.gain[:, 0:3].T.copy()
        self._kw = self.gain[:, 3:6].T.copy()
        from flight.attitude_kernel import attitude_pwm  # numba: only where an attitude loop runs, not in the GCS

        self._kernel = attitude_pwm
        self._j = np.ascontiguousarray(self.airframe.inertia_diag, dtype=np.float64)
        self._col_rp = np.ascontiguousarray(self.allocator.col_rp)

    def error_state(self, q_wxyz: np.ndarray, omega_frd_rad_s: np.ndarray, sp: AttitudeThrustSetpoint) -> np.ndarray:
        """x_A of shape (N, 6)."""
        qe = quat.multiply(quat.conjugate(sp.q_wxyz), q_wxyz)
        qe = np.where(qe[:, :1] < 0.0, -qe, qe)
        w = omega_frd_rad_s if sp.omega_ff_frd_rad_s is None else omega_frd_rad_s - sp.omega_ff_frd_rad_s
        return np.concatenate((qe[:, 1:4], w), axis=1)

    def torque(self, q_wxyz: np.ndarray, omega_frd_rad_s: np.ndarray, sp: AttitudeThrustSetpoint) -> np.ndarray:
        """Body torques (N, 3), N m."""
        x = self.error_state(q_wxyz, omega_frd_rad_s, sp)
        w = omega_frd_rad_s
        jx, jy, jz = self._j
        tau = -(x[:, 0:3] @ self._kq + x[:, 3:6] @ self._kw)
        # + omega x J omega (cancels eq. 9's gyroscopic term)
        tau[:, 0] += (jz - jy) * w[:, 1] * w[:, 2]
        tau[:, 1] += (jx - jz) * w[:, 2] * w[:, 0]
        tau[:, 2] += (jy - jx) * w[:, 0] * w[:, 1]
        return tau

    def rotor_thrusts(self, q_wxyz, omega_frd_rad_s, sp: AttitudeThrustSetpoint) -> np.ndarray:
        return self.allocator.allocate(sp.thrust_n, self.torque(q_wxyz, omega_frd_rad_s, sp))

    def update(self, q_wxyz: np.ndarray, omega_frd_rad_s: np.ndarray, sp: AttitudeThrustSetpoint) -> np.ndarray:
        """State and setpoint -> ESC pulses (N, 4), us, paper motor order (FL, FR, RR, RL).

        The compiled kernel (flight.attitude_kernel) of `torque`, `allocate` and the ESC's inverse map."""
        q = np.ascontiguousarray(q_wxyz, dtype=np.float64)
        n = q.shape[0]
        ff = sp.omega_ff_frd_rad_s
        pwm = np.empty((n, 4))
        self._kernel(np.ascontiguousarray(sp.q_wxyz, dtype=np.float64), q,
                     np.ascontiguousarray(omega_frd_rad_s, dtype=np.float64),
                     np.zeros((n, 3)) if ff is None else np.ascontiguousarray(ff, dtype=np.float64),
                     np.ascontiguousarray(np.broadcast_to(np.asarray(sp.thrust_n, dtype=np.float64), (n,))),
                     self._kq, self._kw, self._j, self._col_rp, self.allocator.col_yaw, self.allocator.t_max, pwm)
        return pwm
