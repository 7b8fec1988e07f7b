"""flight.shapes: separation invariant, closed-form slots, polar/Cartesian consistency, errors."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flight.shapes import SHAPES, FormationSlots, formation_slots
from model.geometry import yaw_rotation_2d

S3 = math.sqrt(3.0)


def _min_separation_m(slots: FormationSlots) -> float:
    pts = np.vstack(([0.0, 0.0], slots.offset_fr_m))  # the leader at the origin
    diff = pts[:, None, :] - pts[None, :, :]
    dist = np.hypot(diff[..., 0], diff[..., 1])
    return float(dist[np.triu_indices(len(pts), k=1)].min())


@pytest.mark.timeout(10)
@settings(max_examples=40, deadline=None)
@given(spacing_m=st.floats(min_value=0.05, max_value=50.0, allow_nan=False, allow_infinity=False))
def test_every_shape_keeps_the_spacing(spacing_m):
    for shape in SHAPES:
        for n in range(1, 21):
            slots = formation_slots(shape, n, spacing_m)
            assert slots.offset_fr_m.shape == (n, 2) and slots.n == n
            sep = _min_separation_m(slots)
            assert sep >= spacing_m * (1 - 1e-9), (shape, n, sep)


@pytest.mark.timeout(5)
def test_spacing_is_tight_for_each_shape():
    # The nearest pair is exactly d apart (the shapes are not needlessly loose).
    for shape in SHAPES:
        for n in range(1, 21):
            assert _min_separation_m(formation_slots(shape, n, 3.0)) == pytest.approx(3.0, rel=1e-12), (shape, n)


@pytest.mark.timeout(5)
def test_triangle_with_two_followers_is_equilateral():
    d = 10.0  # the paper's d
    s = formation_slots("triangle", 2, d)
    np.testing.assert_allclose(s.offset_fr_m, [[-d * S3 / 2, -d / 2], [-d * S3 / 2, d / 2]], rtol=0, atol=1e-12)
    pts = np.vstack(([0.0, 0.0], s.offset_fr_m))
    sides = [np.linalg.norm(pts[i] - pts[j]) for i, j in ((0, 1), (0, 2), (1, 2))]
    np.testing.assert_allclose(sides, d, rtol=1e-15)
    np.testing.assert_allclose(s.bearing_rad, [-5 * math.pi / 6, 5 * math.pi / 6], atol=1e-15)


@pytest.mark.timeout(5)
def test_closed_form_slots():
    d = 2.0
    tri = formation_slots("triangle", 5, d).offset_fr_m
    np.testing.assert_allclose(tri[2:], [[-d * S3, 0.0], [-d * S3, -d], [-d * S3, d]], atol=1e-12)
    line = formation_slots("line", 4, d).offset_fr_m
    np.testing.assert_allclose(line, [[0, d], [0, -d], [0, 2 * d], [0, -2 * d]], atol=0)
    v = formation_slots("v", 4, d)
    np.testing.assert_allclose(v.bearing_rad, np.radians([135, -135, 135, -135]), atol=1e-15)
    np.testing.assert_allclose(v.distance_m, [d, d, 2 * d, 2 * d], rtol=1e-15)
    dia = formation_slots("diamond", 3, d)
    h = d / math.sqrt(2)
    np.testing.assert_allclose(dia.offset_fr_m, [[-h, -h], [-h, h], [-2 * h, 0.0]], atol=1e-15)  # left, right, rear
    # The three with the leader make a square of edge d.
    pts = np.vstack(([0, 0], dia.offset_fr_m))
    edges = [np.linalg.norm(pts[i] - pts[j]) for i, j in ((0, 1), (0, 2), (1, 3), (2, 3))]
    np.testing.assert_allclose(edges, d, rtol=1e-15)
    for n in (1, 2, 3, 6, 7, 12):
        c = formation_slots("circle", n, d)
        radius = max(d, d / (2 * math.sin(math.pi / n))) if n > 1 else d
        np.testing.assert_allclose(c.distance_m, radius, rtol=1e-14)
        gaps = np.diff(np.unwrap(c.bearing_rad))
        np.testing.assert_allclose(gaps, 2 * math.pi / n, atol=1e-12)
    assert formation_slots("circle", 1, d).bearing_rad[0] == pytest.approx(math.pi)


@pytest.mark.timeout(5)
def test_polar_and_cartesian_agree():
    for shape in SHAPES:
        s = formation_slots(shape, 13, 1.7)
        back = np.column_stack((s.distance_m * np.cos(s.bearing_rad), s.distance_m * np.sin(s.bearing_rad)))
        np.testing.assert_allclose(back, s.offset_fr_m, atol=1e-12)
        assert np.all(s.bearing_rad > -math.pi) and np.all(s.bearing_rad <= math.pi)
        assert np.all(s.distance_m >= 1.7 * (1 - 1e-12))


@pytest.mark.timeout(5)
def test_bearing_is_clockwise_and_ned_offsets():
    s = formation_slots("line", 2, 1.0)
    # First follower on the right: bearing +90 deg (clockwise from the heading).
    assert s.bearing_rad[0] == pytest.approx(math.pi / 2)
    # Leader heading east (yaw +90 deg): its right wing points south.
    np.testing.assert_allclose(s.offsets_ned_m(math.pi / 2), [[-1, 0, 0], [1, 0, 0]], atol=1e-15)
    tri = formation_slots("triangle", 3, 2.0, dz_m=[0.0, -0.5, 0.5])
    ned = tri.offsets_ned_m(0.3)
    np.testing.assert_allclose(ned[:, :2], tri.offset_fr_m @ yaw_rotation_2d(0.3).T)
    np.testing.assert_array_equal(ned[:, 2], [0.0, -0.5, 0.5])
    np.testing.assert_allclose(np.linalg.norm(ned[:, :2], axis=1), tri.distance_m)


@pytest.mark.timeout(5)
def test_zero_followers_and_read_only():
    for shape in SHAPES:
        s = formation_slots(shape, 0, 1.0)
        assert s.offset_fr_m.shape == (0, 2) and s.distance_m.shape == (0,) and s.bearing_rad.shape == (0,)
    s = formation_slots("v", 3, 1.0)
    with pytest.raises(ValueError):
        s.offset_fr_m[0, 0] = 5.0
    np.testing.assert_array_equal(s.dz_m, 0.0)


@pytest.mark.timeout(5)
@pytest.mark.parametrize(
    "args, match",
    [
        (("hexagon", 3, 1.0), "valid shapes: triangle, line, v, diamond, circle"),
        (("triangle", -1, 1.0), "n_followers"),
        (("triangle", 2.5, 1.0), "n_followers"),
        (("triangle", True, 1.0), "n_followers"),
        (("line", 3, 0.0), "spacing_m"),
        (("line", 3, -2.0), "spacing_m"),
        (("line", 3, float("nan")), "spacing_m"),
        (("line", 3, float("inf")), "spacing_m"),
        (("line", 3, "far"), "spacing_m"),
        (("circle", 3, 1.0, [0.0, 1.0]), "dz_m"),
        (("circle", 2, 1.0, [0.0, float("nan")]), "dz_m"),
    ],
)
def test_bad_input_raises_value_error(args, match):
    with pytest.raises(ValueError, match=match):
        formation_slots(*args)
