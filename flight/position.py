"""The outer position loop: LQR on x_P = [p, v] (paper eq. 16) with reference feed-forward, and the exact
inversion of a commanded acceleration into an attitude (eq. 6 with yaw) and a collective thrust.

In NED, a vehicle of mass m with collective thrust T along -z_body accelerates as
m a = -T b3 + m g e3 (b3 = body z axis in NED).  So the thrust vector needed for a commanded acceleration a
is f = m (a - g e3); T = |f|, b3 = -f / |f|.  With the commanded heading psi, the roll and pitch follow
from b3 expressed in the heading frame, b3_psi = Rz(psi)^T b3 = (cos phi sin theta, -sin phi, cos phi cos theta),
and q_d = from_euler(phi, theta, psi), which for psi = 0 is exactly the paper's eq. 6.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from flight.attitude import AttitudeThrustSetpoint
from flight.lqr import lqr_gain, position_model
from model import quaternion as quat
from model.airframe import Airframe
from model.geometry import ned_to_heading


@dataclasses.dataclass(frozen=True)
class PositionLqrWeights:
    """Q = diag(q_pos_xy, q_pos_xy, q_pos_z, q_vel_xy, q_vel_xy, q_vel_z), R = r * I (paper eq. 17)."""

    q_pos_xy: float = 81.0
    q_pos_z: float = 81.0
    q_vel_xy: float = 11.0
    q_vel_z: float = 11.0
    r: float = 1.0

    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        q = np.diag([self.q_pos_xy, self.q_pos_xy, self.q_pos_z, self.q_vel_xy, self.q_vel_xy, self.q_vel_z])
        return q, self.r * np.eye(3)


@dataclasses.dataclass(frozen=True)
class ThrustLimits:
    tilt_max_rad: float = math.radians(35.0)
    """Largest tilt the inversion commands; horizontal acceleration is cut first, vertical kept."""
    thrust_max_fraction: float = 0.9
    """Largest collective thrust commanded, as a fraction of the airframe's maximum."""
    descent_acc_max_m_s2: float = 0.6 * 9.80665
    """Largest downward acceleration commanded (keeps some thrust, hence attitude authority, in a descent)."""


def acceleration_to_attitude_thrust(acc_ned_m_s2: np.ndarray, yaw_rad: np.ndarray, airframe: Airframe,
                                    limits: ThrustLimits = ThrustLimits(),
                                    omega_ff_frd_rad_s: np.ndarray | None = None) -> AttitudeThrustSetpoint:
    """Commanded accelerations (N, 3) and headings (N,) -> attitude and collective thrust, exactly.

    Non-finite inputs give a level, hover-thrust setpoint for that vehicle (never NaN downstream).
    """
    acc = np.array(acc_ned_m_s2, dtype=float, copy=True)
    yaw = np.array(np.broadcast_to(np.asarray(yaw_rad, dtype=float), acc.shape[:1]))
    bad = ~np.isfinite(acc).all(axis=1) | ~np.isfinite(yaw)
    if bad.any():
        acc[bad] = 0.0
        yaw[bad] = 0.0
    m, g = airframe.mass_kg, airframe.gravity_m_s2
    fx = m * acc[:, 0]
    fy = m * acc[:, 1]
    fz = m * (np.minimum(acc[:, 2], limits.descent_acc_max_m_s2) - g)  # thrust vector needed, NED (fz < 0: up)
    fh2 = fx * fx + fy * fy
    fh_max = -fz * math.tan(limits.tilt_max_rad)
    over = fh2 > fh_max * fh_max
    if over.any():
        scale = np.where(over, fh_max / np.sqrt(np.maximum(fh2, 1e-300)), 1.0)
        fx = fx * scale
        fy = fy * scale
        fh2 = fx * fx + fy * fy
    thrust = np.sqrt(fh2 + fz * fz)
    thrust_cmd = np.minimum(thrust, limits.thrust_max_fraction * airframe.max_collective_thrust_n)
    # b3 = -f / |f| in the heading frame: (cos phi sin theta, -sin phi, cos phi cos theta)
    f_heading = ned_to_heading(yaw, np.stack((fx, fy), axis=-1))
    inv = -1.0 / thrust
    bx = f_heading[:, 0] * inv
    by = f_heading[:, 1] * inv
    bz = fz * inv
    roll = -np.arcsin(np.minimum(np.maximum(by, -1.0), 1.0))
    pitch = np.arctan2(bx, bz)
    q = quat.from_euler(roll, pitch, yaw)
    return AttitudeThrustSetpoint(q_wxyz=q, thrust_n=thrust_cmd, omega_ff_frd_rad_s=omega_ff_frd_rad_s)


class PositionLqr:
    """a_cmd = a_ref - K [p - p_ref, v - v_ref], then the exact inversion (module docstring)."""

    def __init__(self, airframe: Airframe | None = None, weights: PositionLqrWeights | None = None,
                 limits: ThrustLimits | None = None, acc_max_m_s2: float = 6.0) -> None:
        self.airframe = airframe or Airframe()
        self.weights = weights or PositionLqrWeights()
        self.limits = limits or ThrustLimits()
        self.acc_max_m_s2 = acc_max_m_s2
        self.a, self.b = position_model()
        q, r = self.weights.matrices()
        self.gain = lqr_gain(self.a, self.b, q, r)  # (3, 6)
        self._kp = self.gain[:, 0:3].T.copy()
        self._kv = self.gain[:, 3:6].T.copy()

    def acceleration(self, pos_ned_m, vel_ned_m_s, ref_pos_ned_m, ref_vel_ned_m_s=None,
                     ref_acc_ned_m_s2=None) -> np.ndarray:
        """Commanded acceleration (N, 3), NED, m/s^2 (feedback part limited to acc_max_m_s2 in norm)."""
        ep = np.asarray(pos_ned_m, float) - ref_pos_ned_m
        ev = np.asarray(vel_ned_m_s, float) - (0.0 if ref_vel_ned_m_s is None else ref_vel_ned_m_s)
        fb = -(ep @ self._kp + ev @ self._kv)
        n = np.linalg.norm(fb, axis=1)
        fb *= np.where(n > self.acc_max_m_s2, self.acc_max_m_s2 / np.maximum(n, 1e-300), 1.0)[:, None]
        return fb if ref_acc_ned_m_s2 is None else fb + ref_acc_ned_m_s2

    def update(self, pos_ned_m, vel_ned_m_s, ref_pos_ned_m, ref_vel_ned_m_s=None, ref_acc_ned_m_s2=None,
               yaw_rad=0.0) -> AttitudeThrustSetpoint:
        acc = self.acceleration(pos_ned_m, vel_ned_m_s, ref_pos_ned_m, ref_vel_ned_m_s, ref_acc_ned_m_s2)
        return acceleration_to_attitude_thrust(acc, yaw_rad, self.airframe, self.limits)
