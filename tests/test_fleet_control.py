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
