"""flight.fleet_control: slot assignment and polar slot transitions (analytic and property checks)."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flight.fleet_control import SlotTransition, assign_slots, leader_at


@pytest.mark.timeout(20)
def test_assignment_is_the_brute_force_optimum():
    rng = np.random.default_rng(3)
    for _ in range(20):
        cur = rng.normal(size=(5, 3))
        tgt = rng.normal(size=(5, 3))
        perm = assign_slots(cur, tgt)
        cost = np.sum((cur - tgt[perm]) ** 2)
        best = min(np.sum((cur - tgt[list(p)]) ** 2) for p in itertools.permutations(range(5)))
        assert cost == pytest.approx(best)


@pytest.mark.timeout(20)
def test_transition_derivatives_match_finite_differences_and_end_at_rest():
    start = np.array([[-0.8, -0.5, 0.0], [0.5, 1.2, -0.3]])
    goal = np.array([[-1.0, 0.5, 0.0], [2.0, -0.4, 0.0]])
    tr = SlotTransition.plan(start, goal, 3.0, v_max_m_s=1.0, a_max_m_s2=1.0)
    h = 1e-5
    for t in np.linspace(3.0, 3.0 + tr.duration_s, 7)[1:-1]:
        r0, r1, rm = tr.reference(t - h), tr.reference(t + h), tr.reference(t)
        np.testing.assert_allclose((r1.offset_frd_m - r0.offset_frd_m) / (2 * h), rm.rate_frd_m_s, atol=1e-6)
        np.testing.assert_allclose((r1.rate_frd_m_s - r0.rate_frd_m_s) / (2 * h), rm.acc_frd_m_s2, atol=1e-5)
    end = tr.reference(3.0 + tr.duration_s + 1.0)
    np.testing.assert_allclose(end.offset_frd_m, goal, atol=1e-12)
    assert np.abs(end.rate_frd_m_s).max() == 0.0 and tr.done(3.0 + tr.duration_s)
    np.testing.assert_allclose(tr.reference(0.0).offset_frd_m, start, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.floats(0.5, 20.0), st.floats(0.5, 20.0), st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi))
@pytest.mark.timeout(30)
def test_a_slot_never_comes_closer_to_the_leader_than_its_end_radii(r0, r1, b0, b1):
    start = np.array([[r0 * np.cos(b0), r0 * np.sin(b0), 0.0]])
    goal = np.array([[r1 * np.cos(b1), r1 * np.sin(b1), 0.0]])
    tr = SlotTransition.plan(start, goal, 0.0, 2.0, 1.0)
    radii = [np.hypot(*tr.reference(t).offset_frd_m[0, :2]) for t in np.linspace(0, tr.duration_s, 50)]
    assert min(radii) >= min(r0, r1) - 1e-9


@pytest.mark.timeout(10)
def test_leader_extrapolation_is_constant_acceleration():
    p, v = leader_at(np.array([1.0, 2.0, -1.0]), np.array([0.5, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]),
                     np.array([0.0, 0.2, -0.1]))
    np.testing.assert_allclose(p[1], [1.1, 2.02, -1.0])
    np.testing.assert_allclose(v[2], [0.5, -0.1, 0.0])


@pytest.mark.timeout(30)
def test_after_a_promotion_the_shape_is_taken_only_when_its_move_ends_in_time():
    """The lattice's lower half (flight.shapes' hex, 2 m) left with one of its own promoted: the move to a hex about
    it is the optimal assignment's (the same as `SlotTransition.plan` of it), taken when it ends REFORM_STEADY_S
    before the landing; one second later it is not, and the followers keep their places: a move of their 5 cm
    offsets from them, in under 1.5 s, every pair as far apart as in the kept lattice."""
    from flight.fleet_control import REFORM_STEADY_S, reform_after_promotion
    from flight.shapes import formation_slots

    s = formation_slots("hex", 99, 2.0)
    lattice = np.vstack([np.zeros(3), np.column_stack((s.offset_fr_m, s.dz_m))])
    half = lattice[lattice[:, 0] < -1e-9]  # the followers behind the old leader
    new = int(np.argmin(np.linalg.norm(half, axis=1)))
    kept = np.delete(half, new, axis=0) - half[new]
    rng = np.random.default_rng(3)
    cur = kept + rng.normal(scale=0.05, size=kept.shape)  # where they are: their tracking errors
    g = formation_slots("hex", kept.shape[0], 2.0)
    shape = np.column_stack((g.offset_fr_m, g.dz_m))
    want = SlotTransition.plan(cur, shape[assign_slots(cur, shape)], 10.0, 2.0, 1.0)
    end = want.t0_s + want.duration_s
    chosen, to_shape = reform_after_promotion(cur, kept, shape, 10.0, 2.0, 1.0, end + REFORM_STEADY_S)
    assert chosen is to_shape and to_shape.duration_s == want.duration_s > 5.0
    np.testing.assert_array_equal(chosen.goal_frd_m, want.goal_frd_m)
    chosen, to_shape = reform_after_promotion(cur, kept, shape, 10.0, 2.0, 1.0, end + REFORM_STEADY_S - 1.0)
    assert chosen is not to_shape and to_shape.duration_s == want.duration_s
    np.testing.assert_array_equal(chosen.goal_frd_m, kept)
    assert chosen.duration_s < 1.5  # (the least a transition takes is 1 s)
    d = np.linalg.norm(kept[:, None] - kept[None], axis=2) + np.eye(kept.shape[0]) * 99.0
    assert d.min() > 2.0 - 1e-9 and np.linalg.norm(kept, axis=1).min() > 2.0 - 1e-9  # and from the new leader
