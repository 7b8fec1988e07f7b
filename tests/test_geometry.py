"""model.geometry: the heading rotation and the flat-earth conversion.  Analytic values, round trips over
seeded random cases, and the equivalence with the rotation matrix of a yaw-only quaternion."""
from __future__ import annotations

import math

import numpy as np
import pytest

from model import quaternion as quat
from model.geometry import (EARTH_RADIUS_M, heading_rotation, heading_to_ned, lla_to_ned, ned_to_heading,
                            ned_to_lla, rotate_cs, yaw_rotation_2d)

pytestmark = pytest.mark.timeout(10)


def test_heading_rotation_analytic():
    # heading east (+90 deg): forward is east, right is south
    np.testing.assert_allclose(heading_to_ned(math.pi / 2, [1.0, 0.0, 3.0]), [0.0, 1.0, 3.0], atol=1e-15)
    np.testing.assert_allclose(heading_to_ned(math.pi / 2, [0.0, 1.0, 0.0]), [-1.0, 0.0, 0.0], atol=1e-15)
    # heading north-east: a point 1 m north is ahead-left
    h = ned_to_heading(math.pi / 4, [1.0, 0.0])
    np.testing.assert_allclose(h, [math.sqrt(0.5), -math.sqrt(0.5)], atol=1e-15)
    # yaw 0 is the identity, bit for bit
    v = np.array([[1.5, -2.25, 0.5]])
    np.testing.assert_array_equal(heading_to_ned(0.0, v), v)


def test_heading_rotation_round_trips_and_matches_quaternion():
    rng = np.random.default_rng(11)
    yaw = rng.uniform(-7.0, 7.0, 200)
    v = rng.normal(size=(200, 3)) * 50.0
    ned = heading_to_ned(yaw, v)
    np.testing.assert_allclose(ned_to_heading(yaw, ned), v, atol=1e-12)
    np.testing.assert_array_equal(ned[:, 2], v[:, 2])
    r = quat.to_rotation_matrix(quat.from_euler(np.zeros(200), np.zeros(200), yaw))
    np.testing.assert_allclose(ned, np.einsum("nij,nj->ni", r, v), atol=1e-12)
    np.testing.assert_allclose(ned[:, :2], np.einsum("nij,nj->ni", yaw_rotation_2d(yaw), v[:, :2]), atol=1e-12)
    # lengths are kept; 2-vectors rotate like the first two components of 3-vectors, bit for bit
    np.testing.assert_allclose(np.linalg.norm(ned, axis=1), np.linalg.norm(v, axis=1), rtol=1e-13)
    np.testing.assert_array_equal(heading_to_ned(yaw, v[:, :2]), ned[:, :2])
    c, s = heading_rotation(yaw)
    np.testing.assert_array_equal(rotate_cs(c, s, v), ned)
    np.testing.assert_array_equal(rotate_cs(c, -s, ned), ned_to_heading(yaw, ned))


def test_heading_rotation_broadcasts_headings_against_slots():
    rng = np.random.default_rng(12)
    yaw = rng.uniform(-4.0, 4.0, 5)
    slots = rng.normal(size=(3, 3))
    out = heading_to_ned(yaw[:, None], slots)
    assert out.shape == (5, 3, 3)
    for k in range(5):
        np.testing.assert_array_equal(out[k], heading_to_ned(yaw[k], slots))


def test_flat_earth_analytic():
    ref = (47.397742, 8.545594, 488.0)
    # one degree of latitude is R * pi / 180 north; at 60 deg latitude a degree of longitude is half that east
    np.testing.assert_allclose(lla_to_ned(48.397742, 8.545594, 478.0, ref),
                               [EARTH_RADIUS_M * math.pi / 180.0, 0.0, 10.0], rtol=1e-12)
    ned = lla_to_ned(60.0, 1.0, 0.0, (60.0, 0.0, 0.0))
    np.testing.assert_allclose(ned, [0.0, 0.5 * EARTH_RADIUS_M * math.pi / 180.0, 0.0], rtol=1e-12)
    lat, lon, alt = ned_to_lla([0.0, 0.0, -5.0], ref)
    assert (lat, lon, alt) == (ref[0], ref[1], 493.0)


def test_flat_earth_round_trips():
    rng = np.random.default_rng(13)
    for _ in range(50):
        ref = (rng.uniform(-80.0, 80.0), rng.uniform(-180.0, 180.0), rng.uniform(-100.0, 3000.0))
        p = rng.uniform(-2000.0, 2000.0, size=(20, 3))
        lat, lon, alt = ned_to_lla(p, ref)
        assert lat.shape == lon.shape == alt.shape == (20,)
        np.testing.assert_allclose(lla_to_ned(lat, lon, alt, ref), p, atol=1e-6)
        one = lla_to_ned(float(lat[0]), float(lon[0]), float(alt[0]), ref)
        assert one.shape == (3,)
        np.testing.assert_array_equal(one, lla_to_ned(lat, lon, alt, ref)[0])
