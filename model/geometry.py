"""Frames and the conversions between them, in one place.

Inside QuadSwarm the world is NED (x north, y east, z down) and the body is FRD.  Three more frames appear:

* the heading frame of a vehicle at yaw psi: (forward, right, down), the NED frame turned by psi about the
  down axis.  A formation's slots, a follower's offset and error live in its leader's heading frame
  (`heading_to_ned`, `ned_to_heading`);
* geodetic (latitude, longitude in degrees, altitude AMSL in metres), as MAVLink's GLOBAL_POSITION_INT and
  HOME_POSITION carry it; near a reference point it maps to NED by the flat-earth (equirectangular)
  approximation on a sphere of the WGS-84 equatorial radius (`ned_to_lla`, `lla_to_ned`), as ArduPilot's
  `Location::get_distance_NE` and PX4's `map_projection` do over a swarm's few hundred metres;
* the paper's axes: it writes z up (its altitude is ``-z_ned``) and measures its formation angle alpha
  counter-clockwise from the leader's x axis towards its left; we measure bearings clockwise (towards the
  right wing), as NED yaw is (`paper_zup_to_ned`).

Every function takes arrays (or scalars) and broadcasts; the heading rotations are written element by element
(``c x - s y``), never as a matrix product, so a rotation gives the same bits wherever it is computed.
"""
from __future__ import annotations

import numpy as np

GRAVITY_M_S2 = 9.80665
EARTH_RADIUS_M = 6378137.0
"""The sphere of the flat-earth conversion: WGS-84's equatorial radius."""


def _rotate(c, s, v) -> np.ndarray:
    """(x, y[, z]) -> (c x - s y, s x + c y[, z]) over the last axis, c and s broadcasting against v[..., 0]."""
    v = np.asarray(v, dtype=float)
    x, y = v[..., 0], v[..., 1]
    a = c * x - s * y
    b = s * x + c * y
    if v.shape[-1] == 2:
        return np.stack((a, b), axis=-1)
    return np.stack((a, b, np.broadcast_to(v[..., 2], a.shape)), axis=-1)


def heading_to_ned(yaw_rad, v_frd) -> np.ndarray:
    """Vectors (..., 2) or (..., 3) in the heading frame of yaw ``yaw_rad`` (forward, right[, down]) -> NED.

    ``yaw_rad`` broadcasts against ``v_frd[..., 0]``: a scalar, one per row (M,), or (K, 1) against slots
    (M, 3) for (K, M, 3).  The down component is unchanged."""
    yaw = np.asarray(yaw_rad, dtype=float)
    return _rotate(np.cos(yaw), np.sin(yaw), v_frd)


def ned_to_heading(yaw_rad, v_ned) -> np.ndarray:
    """NED vectors (..., 2) or (..., 3) -> the heading frame of yaw ``yaw_rad``; the inverse of `heading_to_ned`."""
    yaw = np.asarray(yaw_rad, dtype=float)
    return _rotate(np.cos(yaw), -np.sin(yaw), v_ned)


def heading_rotation(yaw_rad):
    """(cos psi, sin psi) of a heading, for a caller that rotates many vectors by it (`rotate_cs`)."""
    yaw = np.asarray(yaw_rad, dtype=float)
    return np.cos(yaw), np.sin(yaw)


def rotate_cs(c, s, v) -> np.ndarray:
    """`heading_to_ned` given cos and sin; ``rotate_cs(c, -s, v)`` is `ned_to_heading`."""
    return _rotate(c, s, v)


def yaw_rotation_2d(yaw_rad) -> np.ndarray:
    """R(psi) of shape (..., 2, 2): heading frame (forward, right) -> NED (north, east), as a matrix."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.stack((np.stack((c, -s), axis=-1), np.stack((s, c), axis=-1)), axis=-2)


def wrap_pi(angle_rad):
    """Wrap an angle to [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


def ned_to_lla(pos_ned_m, ref_lla):
    """Flat-earth NED (m) about ``ref_lla`` = (lat_deg, lon_deg, alt_m) -> (lat_deg, lon_deg, alt_m).

    ``pos_ned_m`` is (3,) or (N, 3); each returned coordinate is a scalar or (N,) accordingly."""
    lat0, lon0, alt0 = ref_lla
    p = np.asarray(pos_ned_m, dtype=float)
    lat = lat0 + np.degrees(p[..., 0] / EARTH_RADIUS_M)
    lon = lon0 + np.degrees(p[..., 1] / (EARTH_RADIUS_M * np.cos(np.radians(lat0))))
    return lat, lon, alt0 - p[..., 2]


def lla_to_ned(lat_deg, lon_deg, alt_m, ref_lla) -> np.ndarray:
    """(lat_deg, lon_deg, alt_m) -> flat-earth NED (m) about ``ref_lla``; the inverse of `ned_to_lla`.

    Scalars give (3,), arrays of shape (N,) give (N, 3)."""
    lat0, lon0, alt0 = ref_lla
    north = np.radians(np.asarray(lat_deg, dtype=float) - lat0) * EARTH_RADIUS_M
    east = np.radians(np.asarray(lon_deg, dtype=float) - lon0) * EARTH_RADIUS_M * np.cos(np.radians(lat0))
    return np.stack((north, east, alt0 - np.asarray(alt_m, dtype=float)), axis=-1)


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
