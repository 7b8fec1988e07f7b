"""gcs.timesync: the TIMESYNC estimator against analytic round trips and a simulated link (delay, jitter,
outliers, a clock jump), in ground-station seconds passed in (no clock, no socket)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs import timesync
from gcs.timesync import TimesyncEstimator


def round_trip(est, sent_s, offset_s, rate, up_s, down_s):
    """A request at sent_s reaches the vehicle after up_s, whose clock (offset_s + rate x GCS time) answers,
    and the answer arrives down_s later."""
    return est.observe(sent_s, offset_s + rate * (sent_s + up_s), sent_s + up_s + down_s)


def test_symmetric_round_trips_give_the_offset_exactly():
    est = TimesyncEstimator()
    for k in range(20):
        assert round_trip(est, 0.5 * k, 123.456, 1.0, 0.004, 0.004) == "accepted"
    assert est.converged
    assert est.offset_s(7.0) == pytest.approx(123.456, abs=1e-9)
    assert est.rate == pytest.approx(1.0, abs=1e-9)
    q = est.quality()
    assert q["rtt_s"] == pytest.approx(0.008)
    assert q["asymmetry_bound_s"] == pytest.approx(0.004)
    assert q["residual_rms_s"] == pytest.approx(0.0, abs=1e-9)


def test_an_asymmetric_path_biases_by_half_the_difference():
    """The midpoint assumption: up 10 ms, down 2 ms reads the vehicle clock 4 ms ahead (the bound is RTT / 2)."""
    est = TimesyncEstimator()
    for k in range(20):
        round_trip(est, 0.5 * k, -5.0, 1.0, 0.010, 0.002)
    assert est.offset_s(3.0) == pytest.approx(-5.0 + 0.004, abs=1e-9)
    assert abs(est.offset_s(3.0) + 5.0) <= est.quality()["asymmetry_bound_s"]


def test_a_sped_up_clock_is_followed_by_its_rate():
    """A SITL at 10x: vehicle time runs 10 s per GCS second; the estimate extrapolates with the rate."""
    est = TimesyncEstimator()
    for k in range(20):
        round_trip(est, 100.0 + 0.5 * k, 3.0, 10.0, 0.001, 0.001)
    assert est.rate == pytest.approx(10.0, rel=1e-9)
    assert est.vehicle_time_s(120.0) == pytest.approx(3.0 + 10.0 * 120.0, abs=1e-6)


def test_bad_round_trips_are_counted_and_ignored():
    est = TimesyncEstimator()
    assert est.observe(1.0, math.nan, 1.01) == "bad"
    assert est.observe(1.0, 5.0, 0.99) == "bad"  # answered before it was asked
    assert est.observe(math.inf, 5.0, 1.0) == "bad"
    assert est.accepted == 0 and est.bad == 3
    assert math.isnan(est.vehicle_time_s(1.0))


def simulate(seed, *, n=60, offset_s=42.0, rate=1.0, base_s=0.003, jitter_s=0.002, outlier_every=0,
             jump_at=None, jump_s=0.0):
    """A link of base_s + U(0, jitter_s) each way, requests every 0.5 s; every outlier_every-th round trip is
    delayed by 0.2 s more on the way back; from request jump_at on the vehicle clock is jump_s further on."""
    rng = np.random.default_rng(seed)
    est = TimesyncEstimator()
    results = []
    for k in range(n):
        up, down = base_s + rng.uniform(0, jitter_s), base_s + rng.uniform(0, jitter_s)
        if outlier_every and k > 5 and k % outlier_every == 0:
            down += 0.2
        off = offset_s + (jump_s if jump_at is not None and k >= jump_at else 0.0)
        results.append(round_trip(est, 10.0 + 0.5 * k, off, rate, up, down))
    return est, results, 10.0 + 0.5 * n


@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31), offset_s=st.floats(-1e5, 1e5), rate=st.sampled_from([1.0, 1.0001, 2.0, 10.0]),
       jitter_s=st.floats(1e-4, 0.01))
def test_converges_within_half_the_rtt_jitter(seed, offset_s, rate, jitter_s):
    """Each sample's midpoint error is rate x (up - down) / 2, at most rate x jitter / 2: the filtered estimate is
    within that of the true clock (and, with zero-mean asymmetry, well inside it)."""
    est, results, t_end = simulate(seed, offset_s=offset_s, rate=rate, jitter_s=jitter_s)
    assert est.converged
    truth = offset_s + rate * t_end
    assert abs(est.vehicle_time_s(t_end) - truth) <= rate * jitter_s / 2
    assert est.quality()["residual_rms_s"] <= rate * jitter_s


def test_outliers_are_rejected():
    """Round trips 0.2 s slow (a queue, a retransmission) every 7th: rejected by the running RTT, the estimate as
    good as without them."""
    est, results, t_end = simulate(3, outlier_every=7)
    clean, _, _ = simulate(3)
    assert results.count("high_rtt") == len([k for k in range(6, 60) if k % 7 == 0])
    assert est.rejected_rtt == results.count("high_rtt")
    assert abs(est.offset_s(t_end) - 42.0) <= 0.001
    assert abs(est.offset_s(t_end) - clean.offset_s(t_end)) <= 0.001
    assert est.quality()["rtt_s"] < 0.02


def test_a_slower_link_is_relearnt():
    """The RTT steps from 6 ms to 300 ms for good: after MAX_CONSECUTIVE_HIGH_RTT rejections it is the link."""
    est = TimesyncEstimator()
    for k in range(20):
        round_trip(est, 0.5 * k, 1.0, 1.0, 0.003, 0.003)
    out = [round_trip(est, 10.0 + 0.5 * k, 1.0, 1.0, 0.15, 0.15) for k in range(10)]
    n = timesync.MAX_CONSECUTIVE_HIGH_RTT
    assert out[: n - 1] == ["high_rtt"] * (n - 1) and set(out[n - 1:]) == {"accepted"}
    assert est.quality()["rtt_s"] == pytest.approx(0.3)
    assert est.offset_s(20.0) == pytest.approx(1.0, abs=1e-9)


def test_a_clock_jump_is_detected_and_reconverged():
    """The vehicle reboots (its clock 500 s back): MAX_CONSECUTIVE_JUMP - 1 samples held, then a restart, and the
    estimate converges on the new clock within the jitter bound."""
    est, results, t_end = simulate(5, n=80, jump_at=40, jump_s=-500.0)
    n = timesync.MAX_CONSECUTIVE_JUMP
    assert results[40: 40 + n - 1] == ["held"] * (n - 1)
    assert results[40 + n - 1] == "jump"
    assert est.jumps == 1 and est.converged
    assert abs(est.offset_s(t_end) - (42.0 - 500.0)) <= 0.002 / 2


def test_a_single_wild_answer_is_held_not_followed():
    est = TimesyncEstimator()
    for k in range(20):
        round_trip(est, 0.5 * k, 7.0, 1.0, 0.002, 0.002)
    assert round_trip(est, 10.0, 7.0 + 3.0, 1.0, 0.002, 0.002) == "held"
    assert round_trip(est, 10.5, 7.0, 1.0, 0.002, 0.002) == "accepted"
    assert est.offset_s(11.0) == pytest.approx(7.0, abs=1e-9)
    assert est.jumps == 0
