"""Leader-follower formation: the sliding-mode follower law (paper eqs. 19-23, eq. 23 derived here) and the
attitude-copy law of eq. 24.

Errors in the leader's heading frame (eqs. 19-20).  With R = Rz(psi_L) (leader heading frame -> NED) and
Delta p = p_F - p_L, the follower's actual offset seen from the leader is r = R^T Delta p: r_x forward,
r_y right (NED: the paper's d_x, and minus its d_y, since its y points left), r_z down.  The slot is r_d
(from flight.shapes, possibly moving during a transition with r_d', r_d'').  Per axis

    e = r_d - r,        s = e' + lambda e                                             (eq. 21, n = 2)

Differentiating r = R^T Delta p with (R^T)' = psi' J R^T, J = [[0, 1, 0], [-1, 0, 0], [0, 0, 0]]:

    r'  = psi' J r + R^T Delta v
    r'' = psi'' J r + 2 psi' J r' + psi'^2 P r + R^T Delta a,       P = diag(1, 1, 0)

The reaching law  s' = -k s - eta sat(s / Phi)  gives  (1/2) d(s^2)/dt = -k s^2 - eta |s| <= -eta |s|
outside the boundary layer |s| < Phi (eq. 22), and exponential convergence inside it (no chattering).
Since s' = e'' + lambda e' = r_d'' - r'' + lambda e', solving for the follower's acceleration:

    a_F = a_L + R [ r_d'' + lambda e' + k s + eta sat(s / Phi) - psi'' J r - 2 psi' J r' - psi'^2 P r ]   (eq. 23)

a_F is the follower's commanded acceleration; the position loop's exact inversion
(flight.position.acceleration_to_attitude_thrust) turns it into the attitude and thrust setpoint.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from flight.attitude import AttitudeThrustSetpoint
from model import quaternion as quat
from model.geometry import heading_rotation, rotate_cs


@dataclasses.dataclass(frozen=True)
class FormationGains:
    lambda_s: float = 2.0
    """Sliding surface slope lambda (1/s): on the surface, e decays as exp(-lambda t)."""
    k_s: float = 2.0
    """Proportional reaching gain k (1/s)."""
    eta_m_s2: float = 0.5
    """Switching gain eta (m/s^2) of eq. 22."""
    phi_m_s: float = 0.2
    """Boundary-layer half-width Phi (m/s)."""
    acc_max_m_s2: float = 6.0
    """Bound on the feedback part of the commanded acceleration."""

    def __post_init__(self) -> None:
        for name in ("lambda_s", "k_s", "eta_m_s2", "phi_m_s", "acc_max_m_s2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0 if name != "k_s" else math.isfinite(v) and v >= 0):
                raise ValueError(f"formation gain {name} must be positive and finite, got {v!r}")


@dataclasses.dataclass
class LeaderState:
    """What a follower's law needs of its leader; arrays broadcast against the followers (M, ...)."""

    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    acc_ned_m_s2: np.ndarray
    yaw_rad: np.ndarray
    yaw_rate_rad_s: np.ndarray
    yaw_acc_rad_s2: np.ndarray


@dataclasses.dataclass
class SlotReference:
    """The desired offset of each follower in the leader's heading frame (forward, right, down), (M, 3),
    with its first and second time derivatives (zero for a fixed formation)."""

    offset_frd_m: np.ndarray
    rate_frd_m_s: np.ndarray | None = None
    acc_frd_m_s2: np.ndarray | None = None


@dataclasses.dataclass
class FormationOutput:
    acc_ned_m_s2: np.ndarray
    """Commanded follower accelerations (M, 3), NED."""
    error_frd_m: np.ndarray
    """e = r_d - r (M, 3), leader heading frame."""
    sliding_frd_m_s: np.ndarray
    """s = e' + lambda e (M, 3)."""


class FormationSmc:
    """The follower law of eq. 23 (module docstring), vectorised over M followers."""

    def __init__(self, gains: FormationGains | None = None) -> None:
        self.gains = gains or FormationGains()

    def relative(self, leader: LeaderState, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray):
        """(r, r') of every follower in its leader's heading frame, (M, 3) each."""
        c, s, yaw_rate, _ = self._heading(leader)
        dp = pos_ned_m - leader.pos_ned_m
        dv = vel_ned_m_s - leader.vel_ned_m_s
        r = rotate_cs(c, -s, dp)
        rv = rotate_cs(c, -s, dv)
        # r' = psi' J r + R^T dv, with J r = (r_y, -r_x, 0)
        rv[:, 0] += yaw_rate * r[:, 1]
        rv[:, 1] -= yaw_rate * r[:, 0]
        return r, rv

    @staticmethod
    def _heading(leader: LeaderState):
        c, s = heading_rotation(leader.yaw_rad)  # a scalar, or one per follower (M,)
        return c, s, np.asarray(leader.yaw_rate_rad_s, float), np.asarray(leader.yaw_acc_rad_s2, float)

    def update(self, leader: LeaderState, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray,
               slots: SlotReference) -> FormationOutput:
        g = self.gains
        pos = np.asarray(pos_ned_m, float)
        vel = np.asarray(vel_ned_m_s, float)
        c, s_, yaw_rate, yaw_acc = self._heading(leader)
        r, r_dot = self.relative(leader, pos, vel)
        e = slots.offset_frd_m - r
        e_dot = -r_dot if slots.rate_frd_m_s is None else slots.rate_frd_m_s - r_dot
        s = e_dot + g.lambda_s * e
        sat = np.minimum(np.maximum(s * (1.0 / g.phi_m_s), -1.0), 1.0)
        fb = g.lambda_s * e_dot + g.k_s * s + g.eta_m_s2 * sat
        n2 = np.sum(fb * fb, axis=1)
        if np.any(n2 > g.acc_max_m_s2 ** 2):
            fb = fb * np.minimum(1.0, g.acc_max_m_s2 / np.sqrt(np.maximum(n2, 1e-300)))[:, None]
        # psi'' J r + 2 psi' J r' + psi'^2 P r, with J v = (v_y, -v_x, 0)
        w2 = yaw_rate * yaw_rate
        kin_x = yaw_acc * r[:, 1] + 2.0 * yaw_rate * r_dot[:, 1] + w2 * r[:, 0]
        kin_y = -yaw_acc * r[:, 0] - 2.0 * yaw_rate * r_dot[:, 0] + w2 * r[:, 1]
        rel = fb if slots.acc_frd_m_s2 is None else fb + slots.acc_frd_m_s2
        rel[:, 0] -= kin_x
        rel[:, 1] -= kin_y
        acc = np.asarray(leader.acc_ned_m_s2, float) + rotate_cs(c, s_, rel)
        return FormationOutput(acc_ned_m_s2=acc, error_frd_m=e, sliding_frd_m_s=s)


class AttitudeCopyLaw:
    """Paper eq. 24: theta_F = theta_L + lambda_theta (theta_L' - theta_F'), phi likewise, psi_F = psi_L,
    thrust copied from the leader.

    This law has no position feedback at all: a follower that starts off its slot, or is pushed off it, stays
    off it (its offset drifts with every difference of attitude history).  It is offered as the paper states
    it, for comparison; the sliding-mode law above is what keeps a formation.
    """

    def __init__(self, lambda_theta_s: float = 0.05, lambda_phi_s: float = 0.05) -> None:
        self.lambda_theta_s = lambda_theta_s
        self.lambda_phi_s = lambda_phi_s

    def update(self, leader_q_wxyz, leader_euler_rate_rad_s, follower_euler_rate_rad_s,
               leader_thrust_n) -> AttitudeThrustSetpoint:
        """Leader attitude (M, 4), Euler-angle rates (M, 3) of leader and followers, leader thrust (M,)."""
        roll_l, pitch_l, yaw_l = quat.to_euler(np.asarray(leader_q_wxyz, float))
        lr = np.asarray(leader_euler_rate_rad_s, float)
        fr = np.asarray(follower_euler_rate_rad_s, float)
        pitch = pitch_l + self.lambda_theta_s * (lr[:, 1] - fr[:, 1])
        roll = roll_l + self.lambda_phi_s * (lr[:, 0] - fr[:, 0])
        q = quat.from_euler(roll, pitch, yaw_l)
        return AttitudeThrustSetpoint(q_wxyz=q, thrust_n=np.asarray(leader_thrust_n, float))
