"""flight.planner: closed-form quintic values, continuity, derivative consistency, the paper's rectangle."""
from __future__ import annotations

import math

import numpy as np
import pytest

from flight import planner
from flight.planner import (
    HoldSegment,
    MinJerkSegment,
    Trajectory,
    build_mission,
    hold_segment,
    landing,
    min_jerk_segment,
    paper_mission,
    paper_rectangle,
    takeoff,
    timed_for_limits,
    waypoint_path,
)

A = np.array([1.0, -2.0, -3.0])
B = np.array([4.0, 2.0, -1.5])


def _mixed_mission() -> Trajectory:
    return build_mission(
        (0.5, -0.5, 0.0), 2.0, [(3.0, 4.0, -2.0), (3.0, 4.0, -3.0), (-1.0, 0.0, -2.5)],
        v_max_m_s=1.0, a_max_m_s2=1.5, hold_before_s=1.0, hold_after_s=0.5,
        yaw_mode="along-path", yaw_rad=math.radians(170.0), dwell_s=0.3,
    )


@pytest.mark.timeout(5)
def test_quintic_boundary_values_exact():
    seg = MinJerkSegment(A, B, 2.5, yaw_start_rad=0.3, yaw_delta_rad=-0.7)
    tr = Trajectory((seg,), t0_s=1.0)
    s0, s1 = tr.sample(1.0), tr.sample(3.5 - 1e-15)
    np.testing.assert_array_equal(s0.pos_ned_m, A)
    np.testing.assert_array_equal(s0.vel_ned_m_s, 0.0)
    np.testing.assert_array_equal(s0.acc_ned_m_s2, 0.0)
    np.testing.assert_allclose(s1.pos_ned_m, B, atol=1e-12)
    np.testing.assert_allclose(s1.vel_ned_m_s, 0.0, atol=1e-12)
    np.testing.assert_allclose(s1.acc_ned_m_s2, 0.0, atol=1e-12)
    # At the end itself and after: at rest at B.
    for t in (3.5, 10.0):
        s = tr.sample(t)
        np.testing.assert_array_equal(s.pos_ned_m, B)
        np.testing.assert_array_equal(s.vel_ned_m_s, 0.0)
        np.testing.assert_array_equal(s.acc_ned_m_s2, 0.0)
        np.testing.assert_array_equal(s.jerk_ned_m_s3, 0.0)
        assert s.yaw_rad == pytest.approx(-0.4, abs=1e-15) and s.yaw_rate_rad_s == 0.0
    # Before the start: at rest at A.
    s = tr.sample(-5.0)
    np.testing.assert_array_equal(s.pos_ned_m, A)
    np.testing.assert_array_equal(s.jerk_ned_m_s3, 0.0)
    assert s.yaw_rad == 0.3
    # Midpoint: s(1/2) = 1/2, s'(1/2) = 1.875 / T, s''(1/2) = 0, s'''(1/2) = -30 / T^3.
    m = tr.sample(1.0 + 1.25)
    np.testing.assert_allclose(m.pos_ned_m, (A + B) / 2, atol=1e-14)
    np.testing.assert_allclose(m.vel_ned_m_s, 1.875 / 2.5 * (B - A), atol=1e-14)
    np.testing.assert_allclose(m.acc_ned_m_s2, 0.0, atol=1e-14)
    np.testing.assert_allclose(m.jerk_ned_m_s3, -30.0 / 2.5**3 * (B - A), atol=1e-13)


@pytest.mark.timeout(5)
def test_timed_for_limits_hits_the_binding_peak():
    L = 2.0
    # Speed-bound: T = 1.875 L / v.
    T = timed_for_limits(L, 0.5, 100.0)
    assert T == pytest.approx(1.875 * L / 0.5)
    # Acceleration-bound: T = sqrt(5.7735 L / a).
    T2 = timed_for_limits(L, 100.0, 0.2)
    assert T2 == pytest.approx(math.sqrt(10.0 / math.sqrt(3.0) * L / 0.2))
    assert timed_for_limits(0.0, 1.0, 1.0) == 0.0
    for v, a in ((0.5, 100.0), (100.0, 0.2), (0.7, 0.9)):
        T = timed_for_limits(L, v, a)
        tr = Trajectory((MinJerkSegment(A, A + np.array([L, 0, 0]), T),))
        d = tr.sample_many(np.linspace(0.0, T, 20001))
        speed = np.linalg.norm(d["vel_ned_m_s"], axis=1)
        acc = np.linalg.norm(d["acc_ned_m_s2"], axis=1)
        assert speed.max() <= v * (1 + 1e-12) and acc.max() <= a * (1 + 1e-9)
        # One limit is met (to the grid's resolution).
        assert max(speed.max() / v, acc.max() / a) == pytest.approx(1.0, rel=1e-6)


@pytest.mark.timeout(10)
def test_continuity_across_every_join():
    tr = _mixed_mission()
    assert len(tr.segments) >= 8
    for name, t0, t1 in tr.segment_times()[1:]:
        lo, hi = tr.sample(t0 - 1e-9), tr.sample(t0 + 1e-9)
        np.testing.assert_allclose(lo.pos_ned_m, hi.pos_ned_m, atol=1e-8, err_msg=name)
        np.testing.assert_allclose(lo.vel_ned_m_s, hi.vel_ned_m_s, atol=1e-7, err_msg=name)
        np.testing.assert_allclose(lo.acc_ned_m_s2, hi.acc_ned_m_s2, atol=1e-6, err_msg=name)
        assert abs(math.remainder(lo.yaw_rad - hi.yaw_rad, 2 * math.pi)) < 1e-8
        assert lo.yaw_rate_rad_s == pytest.approx(hi.yaw_rate_rad_s, abs=1e-7)
        # Rest-to-rest: every join is at rest.
        np.testing.assert_allclose(hi.vel_ned_m_s, 0.0, atol=1e-7)


@pytest.mark.timeout(10)
def test_finite_differences_match_derivatives():
    tr = _mixed_mission()
    h = 1e-4
    t = np.linspace(tr.t0_s - 1.0, tr.t_end_s + 1.0, 4001)
    d, dp, dm = tr.sample_many(t), tr.sample_many(t + h), tr.sample_many(t - h)
    for x, dx in (("pos_ned_m", "vel_ned_m_s"), ("vel_ned_m_s", "acc_ned_m_s2")):
        fd = (dp[x] - dm[x]) / (2 * h)
        np.testing.assert_allclose(fd, d[dx], atol=1e-4, err_msg=dx)
    fd_yaw = np.array([math.remainder(a, 2 * math.pi) for a in dp["yaw_rad"] - dm["yaw_rad"]]) / (2 * h)
    np.testing.assert_allclose(fd_yaw, d["yaw_rate_rad_s"], atol=1e-4)
    fd_yaw_rate = (dp["yaw_rate_rad_s"] - dm["yaw_rate_rad_s"]) / (2 * h)
    np.testing.assert_allclose(fd_yaw_rate, d["yaw_acc_rad_s2"], atol=1e-4)
    # Jerk, checked inside one segment (it jumps at joins).
    seg_tr = Trajectory((MinJerkSegment(A, B, 3.0),))
    ts = np.linspace(0.01, 2.99, 500)
    fd_acc = (seg_tr.sample_many(ts + h)["acc_ned_m_s2"] - seg_tr.sample_many(ts - h)["acc_ned_m_s2"]) / (2 * h)
    np.testing.assert_allclose(fd_acc, seg_tr.sample_many(ts)["jerk_ned_m_s3"], atol=1e-6)


@pytest.mark.timeout(5)
def test_sample_equals_sample_many():
    tr = _mixed_mission()
    ts = np.linspace(-2.0, tr.t_end_s + 2.0, 97)
    d = tr.sample_many(ts)
    for i, t in enumerate(ts):
        s = tr.sample(t)
        np.testing.assert_array_equal(s.pos_ned_m, d["pos_ned_m"][i])
        np.testing.assert_array_equal(s.acc_ned_m_s2, d["acc_ned_m_s2"][i])
        assert s.yaw_rad == d["yaw_rad"][i]


@pytest.mark.timeout(5)
def test_paper_rectangle_peak_speed_and_corners():
    segs = paper_rectangle()
    tr = Trajectory(tuple(segs))
    d = tr.sample_many(np.linspace(tr.t0_s, tr.t_end_s, 40001))
    speed = np.linalg.norm(d["vel_ned_m_s"], axis=1)
    assert speed.max() <= 0.5 + 1e-12
    assert speed.max() > 0.49
    np.testing.assert_array_equal(d["yaw_rad"], 0.0)
    np.testing.assert_allclose(d["pos_ned_m"][:, 2], -1.0)
    corners = np.array(planner.PAPER_RECTANGLE_NED_M)
    np.testing.assert_array_equal(corners, [[0, 0, -1], [1, 0, -1], [1, 1, -1], [0, 1, -1], [0, 0, -1]])
    # Each corner is reached (exactly, at a segment end).
    ends = [tr.sample(t1).pos_ned_m for _, _, t1 in tr.segment_times()]
    np.testing.assert_allclose(ends, corners[1:], atol=1e-15)
    # The path never leaves the unit square.
    assert d["pos_ned_m"][:, :2].min() >= -1e-12 and d["pos_ned_m"][:, :2].max() <= 1 + 1e-12
    # A lower speed limit is respected too.
    tr2 = Trajectory(tuple(paper_rectangle(v_max_m_s=0.2)))
    d2 = tr2.sample_many(np.linspace(0, tr2.t_end_s, 20001))
    assert np.linalg.norm(d2["vel_ned_m_s"], axis=1).max() <= 0.2 + 1e-12


@pytest.mark.timeout(5)
def test_paper_mission_phases():
    tr = paper_mission(hold_before_s=2.0, hold_after_s=1.0)
    phases = tr.phase_times()
    assert [p[0] for p in phases] == ["takeoff", "hold", "path", "hold", "land"]
    assert phases[0][1] == tr.t0_s and phases[-1][2] == pytest.approx(tr.t_end_s)
    for (_, _, b), (_, a, _) in zip(phases, phases[1:]):
        assert a == pytest.approx(b)
    np.testing.assert_array_equal(tr.sample(-1.0).pos_ned_m, [0, 0, 0])
    np.testing.assert_allclose(tr.sample(phases[0][2]).pos_ned_m, [0, 0, -1], atol=1e-15)
    np.testing.assert_allclose(tr.sample(phases[-1][1]).pos_ned_m, [0, 0, -1], atol=1e-12)
    np.testing.assert_array_equal(tr.sample(tr.t_end_s + 1).pos_ned_m, [0, 0, 0])
    assert tr.duration_s == pytest.approx(tr.t_end_s - tr.t0_s)


@pytest.mark.timeout(5)
def test_yaw_wraps_the_short_way():
    seg = hold_segment((0, 0, -1), 2.0, yaw_start_rad=math.radians(170), yaw_end_rad=math.radians(-170))
    assert seg.yaw_delta_rad == pytest.approx(math.radians(20))
    tr = Trajectory((seg,))
    d = tr.sample_many(np.linspace(0, 2.0, 2001))
    assert np.all(d["yaw_rate_rad_s"] >= 0.0)
    # Passes through 180 deg (wrapped: -pi) at the midpoint, never through 0.
    assert abs(tr.sample(1.0).yaw_rad) == pytest.approx(math.pi)
    assert np.all(np.abs(d["yaw_rad"]) >= math.radians(170) - 1e-12)
    assert tr.sample(2.0).yaw_rad == pytest.approx(math.radians(-170))
    # The other direction, and the reported yaw stays in [-pi, pi).
    seg2 = min_jerk_segment(A, B, 3.0, yaw_start_rad=math.radians(-170), yaw_end_rad=math.radians(170))
    assert seg2.yaw_delta_rad == pytest.approx(math.radians(-20))
    d2 = Trajectory((seg2,)).sample_many(np.linspace(0, 3, 301))
    assert np.all(d2["yaw_rad"] >= -math.pi) and np.all(d2["yaw_rad"] < math.pi)


@pytest.mark.timeout(5)
def test_along_path_yaw_faces_each_leg():
    segs = waypoint_path((0, 0, -1), [(0, 2, -1), (0, 2, -2), (-1, 2, -2)], 1.0, 1.0,
                         yaw_mode="along-path", yaw_rad=0.0)
    moves = [s for s in segs if isinstance(s, MinJerkSegment)]
    turns = [s for s in segs if isinstance(s, HoldSegment)]
    assert [s.yaw_start_rad for s in moves] == pytest.approx([math.pi / 2, math.pi / 2, math.pi])
    assert all(s.yaw_delta_rad == 0.0 for s in moves)
    assert len(turns) == 2
    tr = Trajectory(tuple(segs))
    d = tr.sample_many(np.linspace(0, tr.t_end_s, 5001))
    assert np.abs(d["yaw_rate_rad_s"]).max() <= 1.0 + 1e-12
    assert np.abs(d["yaw_acc_rad_s2"]).max() <= 2.0 + 1e-9
    # Hold mode never turns.
    held = Trajectory(tuple(waypoint_path((0, 0, -1), [(0, 2, -1), (-1, 2, -2)], 1.0, 1.0, yaw_rad=0.4)))
    np.testing.assert_allclose(held.sample_many(np.linspace(0, held.t_end_s, 101))["yaw_rad"], 0.4)


@pytest.mark.timeout(5)
def test_takeoff_and_landing():
    up = takeoff((1.0, 2.0, 0.0), 1.5, 0.5, 1.0)
    np.testing.assert_array_equal(up.end_ned_m, [1.0, 2.0, -1.5])
    assert up.duration_s == pytest.approx(timed_for_limits(1.5, 0.5, 1.0))
    down = landing((1.0, 2.0, -1.5), 0.3, 1.0)
    np.testing.assert_array_equal(down.end_ned_m, [1.0, 2.0, 0.0])
    assert down.duration_s == pytest.approx(1.875 * 1.5 / 0.3)
    tr = Trajectory((up, down))
    np.testing.assert_array_equal(tr.sample_many(np.linspace(0, tr.t_end_s, 101))["pos_ned_m"][:, :2],
                                  np.tile([1.0, 2.0], (101, 1)))


@pytest.mark.timeout(5)
def test_dwell_and_repeated_waypoints():
    segs = waypoint_path((0, 0, -1), [(1, 0, -1), (1, 0, -1)], 0.5, 0.5, dwell_s=0.7)
    assert [type(s).__name__ for s in segs] == ["MinJerkSegment", "HoldSegment", "HoldSegment"]
    assert Trajectory(tuple(segs)).duration_s == pytest.approx(3.75 + 1.4)
    assert waypoint_path((0, 0, -1), [], 1.0, 1.0) == []


@pytest.mark.timeout(5)
@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: MinJerkSegment(A, B, -1.0), "duration_s"),
        (lambda: MinJerkSegment(A, B, 0.0), "zero duration"),
        (lambda: HoldSegment(A, float("nan")), "duration_s"),
        (lambda: MinJerkSegment((0, float("nan"), 0), B, 1.0), "finite"),
        (lambda: MinJerkSegment((0, 0), B, 1.0), "3-vector"),
        (lambda: waypoint_path(A, [(1, 2, 3), (float("nan"), 0, 0)], 1.0, 1.0), r"waypoint\(s\) \[1\]"),
        (lambda: waypoint_path(A, [(1, 2)], 1.0, 1.0), "shape"),
        (lambda: waypoint_path(A, [B], 0.0, 1.0), "v_max_m_s"),
        (lambda: waypoint_path(A, [B], -1.0, 1.0), "v_max_m_s"),
        (lambda: waypoint_path(A, [B], 1.0, 0.0), "a_max_m_s2"),
        (lambda: waypoint_path(A, [B], 1.0, 1.0, yaw_mode="spin"), "yaw_mode"),
        (lambda: waypoint_path(A, [B], 1.0, 1.0, dwell_s=-1.0), "dwell_s"),
        (lambda: timed_for_limits(-1.0, 1.0, 1.0), "length_m"),
        (lambda: timed_for_limits(1.0, float("nan"), 1.0), "v_max_m_s"),
        (lambda: timed_for_limits(1.0, 1.0, float("inf")), "a_max_m_s2"),
        (lambda: takeoff((0, 0, 0), 0.0, 1.0, 1.0), "altitude_m"),
        (lambda: takeoff((0, 0, -2), 1.0, 1.0, 1.0), "climb"),
        (lambda: landing((0, 0, 0), 1.0, 1.0), "above the ground"),
        (lambda: Trajectory(()), "at least one"),
        (lambda: Trajectory((MinJerkSegment(A, B, 1.0), HoldSegment(A, 1.0))), "away from"),
        (lambda: Trajectory((HoldSegment(A, 1.0, 0.0), HoldSegment(A, 1.0, 1.0))), "away from"),
        (lambda: Trajectory((HoldSegment(A, 1.0),)).sample(float("nan")), "finite"),
        (lambda: build_mission((0, 0, 0), 1.0, [(1, 0, -1)], hold_before_s=-2.0), "hold_before_s"),
    ],
)
def test_bad_input_raises_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()
