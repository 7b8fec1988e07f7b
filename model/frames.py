"""Frame conversions, in one place.

Inside QuadSwarm the world is NED (x north, y east, z down) and the body is FRD.  The paper writes z up
(its altitude is ``-z_ned``) and measures its formation angle alpha counter-clockwise from the leader's
x axis towards its left; we measure bearings clockwise (towards the right wing), as NED yaw is.
"""
from __future__ import annotations

import numpy as np

GRAVITY_M_S2 = 9.80665


def paper_zup_to_ned(p_xyz_up: np.ndarray) -> np.ndarray:
    """The paper's (x, y, z-up) coordinates -> NED.

    The paper's Fig. 1 draws x forward, y left and z up (a FLU-like ENU frame rotated so x is north).  Its
    rectangle and its altitudes map to NED as north = x, east = -y, down = -z.
    """
    p = np.asarray(p_xyz_up, dtype=float)
    return np.stack((p[..., 0], -p[..., 1], -p[..., 2]), axis=-1)


def ned_to_paper_zup(p_ned: np.ndarray) -> np.ndarray:
    p = np.asarray(p_ned, dtype=float)
    return np.stack((p[..., 0], -p[..., 1], -p[..., 2]), axis=-1)


def yaw_rotation_2d(yaw_rad) -> np.ndarray:
    """R(psi) of shape (..., 2, 2): leader-heading frame (forward, right) -> NED (north, east)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.stack((np.stack((c, -s), axis=-1), np.stack((s, c), axis=-1)), axis=-2)


def wrap_pi(angle_rad):
    """Wrap an angle to [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi
