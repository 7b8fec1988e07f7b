"""flight.shapes: separation invariant, closed-form slots, polar/Cartesian consistency, errors; the compact
shapes (hex, rings) for large swarms: spacing and radius over many N up to 1000, and the co-located spread-out
from the pads to them keeping every pair apart at every sampled instant (k-d tree, vectorised)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scipy.spatial import cKDTree

from flight.shapes import SHAPES, FormationSlots, formation_slots, ring_capacity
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
        (("octagon", 3, 1.0), "valid shapes: triangle, line, v, diamond, circle, hex, rings"),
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


def _nearest_pair_m(pts_m: np.ndarray) -> float:
    """The smallest distance between two of the rows of `pts_m` (K, 2), by a k-d tree."""
    dist, _ = cKDTree(pts_m).query(pts_m, k=2)
    return float(dist[:, 1].min())


@pytest.mark.timeout(20)
def test_compact_shapes_keep_the_spacing_and_a_radius_bound_over_many_n():
    """Random N (vehicles, the leader included) from 2 to 1000: no pair closer than d (exactly d for the nearest:
    the shapes are tight), and every slot within the area bound of the shape's packing plus one d: the hex
    lattice holds 2 / (sqrt3 d^2) slots per m^2, the rings about 1 / d^2 (ring k, radius k d, about 2 pi k)."""
    rng = np.random.default_rng(1000)
    ns = np.unique(np.concatenate(([2, 3, 7, 8, 19, 20, 999, 1000], rng.integers(2, 1001, 40))))
    for n_vehicles in ns.tolist():
        for shape, per_d2 in (("hex", 2.0 / S3), ("rings", 1.0)):  # slots per d^2
            d = float(rng.uniform(0.3, 3.0))
            s = formation_slots(shape, n_vehicles - 1, d)
            assert s.n == n_vehicles - 1
            sep = _nearest_pair_m(np.vstack(([0.0, 0.0], s.offset_fr_m)))
            assert sep == pytest.approx(d, rel=1e-9), (shape, n_vehicles, sep / d)
            bound = d * (math.sqrt(n_vehicles / (math.pi * per_d2)) + 1.0)
            assert s.distance_m.max() <= bound, (shape, n_vehicles, s.distance_m.max() / d)
    # the figure: 1000 vehicles within about 35 m (at d = 1 m: 16.5 m and 18 m; at d = 2 m: 33 m, 36 m)
    assert formation_slots("hex", 999, 1.0).distance_m.max() == pytest.approx(16.52, abs=0.01)
    assert formation_slots("rings", 999, 1.0).distance_m.max() == pytest.approx(18.0, abs=1e-9)
    assert formation_slots("circle", 999, 1.0).distance_m.max() > 158.0  # the one ring it replaces


@pytest.mark.timeout(5)
def test_compact_shapes_closed_form():
    d = 2.0
    hexagon = formation_slots("hex", 6, d)  # the first ring of the lattice: a regular hexagon at d, from behind
    np.testing.assert_allclose(hexagon.distance_m, d, rtol=1e-12)
    np.testing.assert_allclose(np.sort(np.degrees(hexagon.bearing_rad)), [-120, -60, 0, 60, 120, 180], atol=1e-9)
    assert hexagon.bearing_rad[0] == pytest.approx(math.pi)
    assert [ring_capacity(k) for k in range(1, 6)] == [6, 12, 18, 25, 31]
    for k in range(1, 60):  # the most slots whose neighbours stay d apart on a ring of radius k d
        m = ring_capacity(k)
        assert 2 * k * math.sin(math.pi / m) >= 1 - 1e-12 > 2 * k * math.sin(math.pi / (m + 1))
    rings = formation_slots("rings", 6 + 12 + 5, d)
    np.testing.assert_allclose(rings.distance_m, [d] * 6 + [2 * d] * 12 + [3 * d] * 5, rtol=1e-12)
    np.testing.assert_allclose(np.diff(np.unwrap(rings.bearing_rad[18:])), 2 * math.pi / 5, atol=1e-12)


@pytest.mark.timeout(60)
@settings(max_examples=12, deadline=None)
@given(n_vehicles=st.integers(min_value=2, max_value=1000), shape=st.sampled_from(["hex", "rings"]),
       spacing_m=st.floats(min_value=0.5, max_value=3.0))
def test_spread_from_the_colocated_pads_keeps_every_pair_apart(n_vehicles, shape, spacing_m):
    """The mission plan's spread-out (scenarios.mission: the pads are the formation scaled to spawn_radius_m,
    then the formation grows about the leader on one minimum-jerk timing): at 41 instants from its start to its end,
    every pair, the leader included, is at least the pads' spacing min(spawn_radius_m, d) apart, the closest
    pair never comes closer than at the instant before, and it ends at d."""
    from scenarios.mission import build_plan
    from scenarios.spec import load

    spec = load("paper-s1").replace(n_vehicles=n_vehicles, shape=shape, spacing_m=spacing_m)
    plan = build_plan(spec)
    ts = np.linspace(plan.t_spread_start_s, plan.t_spread_end_s, 41)
    s, ds, dds = plan.slot_profile_many(ts)
    nearest = []
    for k in range(len(ts)):
        ref = plan.slot_reference_at(float(s[k]), float(ds[k]), float(dds[k]))
        nearest.append(_nearest_pair_m(np.vstack(([0.0, 0.0], ref.offset_frd_m[:, :2]))))
    pads_m = min(spec.spawn_radius_m, spacing_m)
    assert min(nearest) >= pads_m * (1 - 1e-9), (min(nearest), pads_m)
    assert np.all(np.diff(nearest) >= -1e-9) and nearest[-1] == pytest.approx(spacing_m, rel=1e-9)
