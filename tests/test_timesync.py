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


# ---- end to end: the ground station and two simulator processes with independent clocks ----------------------
# Two agents.SwarmSitl (two swarm-sitl processes: vehicles 1-2 and vehicle 3) on the deterministic in-memory
# network with the real gcs Station, stepped in turn in simulated time (tests/harness.py's way, no sockets).  The
# second starts B_START_S later (its clock reads B_START_S less), behind a link of B_DELAY_S each way (a radio, a
# remote host), so aligning its clock by the arrival of its stamps errs by the whole one-way delay.

CONTROL_HZ = 200.0
B_START_S = 3.7
B_DELAY_S = 0.04
GCS_ADDRESS = ("gcs", 14550)


def fly_two_clocks(t_s: float, *, b_deaf: bool = False, b_runs: bool = True, flown: bool = True):
    from agents.personality import PERSONALITIES
    from agents.swarm import SwarmConfig, SwarmSitl, VehicleSpec
    from gcs.link import GcsLink
    from gcs.station import Station
    from link.impair import Impairment, ImpairedTransport
    from link.transport import MemoryNetwork
    from tests.clock import SimClock

    net, clock = MemoryNetwork(), SimClock()

    def swarm(sysids, delay_s):
        specs = []
        for s in sysids:
            t = net.endpoint(("veh", 18570 + s - 1))
            if delay_s:
                imp = Impairment(delay_s=delay_s)
                t = ImpairedTransport(t, send=imp, receive=imp, clock=lambda: clock.t, stream=s)
            specs.append(VehicleSpec(sysid=s, personality=PERSONALITIES["ardupilot"], transport=t))
        return SwarmSitl(specs, config=SwarmConfig(control_hz=CONTROL_HZ, physics_hz=1000.0, gcs_address=GCS_ADDRESS),
                         pos0_ned_m=np.array([[2.0 * s, 0.0, 0.0] for s in sysids]))

    if b_deaf:  # vehicle 3 never hears a TIMESYNC (a vehicle that does not answer it)
        deliver = net._deliver

        def no_timesync(data, src, dst):
            timesync_frame = data[:1] == b"\xfd" and int.from_bytes(data[7:10], "little") == 111
            return True if dst == ("veh", 18572) and timesync_frame else deliver(data, src, dst)

        net._deliver = no_timesync
    a, b = swarm([1, 2], 0.0), swarm([3], B_DELAY_S)
    station = Station(GcsLink.open([f"mem:{GCS_ADDRESS[0]}:{GCS_ADDRESS[1]}"], network=net), wall_clock=clock)
    if flown:  # (as gcs.mission does for the vehicles it chose)
        station.fleet.timesync_sysids = frozenset({1, 2, 3})
        station.fleet.timesync_align = True  # (off by default: gcs.fleet Fleet.timesync_align)
    sent_at, asked = [], []
    for k in range(int(t_s * CONTROL_HZ)):
        a.step()
        if b_runs and a.t_s > B_START_S:
            b.step()
        clock.t = a.t_s
        n0 = station.fleet.timesync_sent
        station.poll()
        sent_at += [clock.t] * (station.fleet.timesync_sent - n0)
        for v in station.fleet.by_slot[len(asked):]:  # (no mission here: ask for positions on discovery)
            station.send_message_interval(v, 32, 50.0)
            asked.append(v)
    return station.fleet, a, b, sent_at


def test_the_ground_station_measures_two_processes_clock_difference_by_timesync():
    """The TIMESYNC offset between the two processes' clocks, as the fleet maps them, is the true difference
    (-B_START_S: b's clock started that much later) within 0.5 ms (measured: 1e-15 s; the harness delivers on
    ticks, and both processes answer with the same tick convention); the arrival alignment it replaced was off
    by the one-way delay, 40 ms."""
    fleet, a, b, sent_at = fly_two_clocks(12.0)
    assert a.t_s - b.t_s == pytest.approx(B_START_S, abs=1e-9)  # the truth
    va, vb = fleet.vehicles[1], fleet.vehicles[3]
    assert vb.domain is not va.domain and fleet.vehicles[2].domain is va.domain
    measured = vb.clock_offset_s - va.clock_offset_s  # b's clock - a's clock, by the fleet's mapping
    assert abs(measured - (-B_START_S)) <= 0.5e-3
    assert vb.domain.timesync_aligned
    assert any("vehicle 3: clock aligned by TIMESYNC (the arrival alignment was -40.0 ms off)" in e
               for e in fleet.events)
    report = {tuple(r["vehicles"]): r for r in fleet.clock_report()}
    assert report[(1, 2)]["aligned_by"] == "reference" and report[(3,)]["aligned_by"] == "timesync"
    q = report[(3,)]["timesync"]
    assert q["converged"] and q["rtt_s"] == pytest.approx(2 * B_DELAY_S + 1 / CONTROL_HZ, abs=2 / CONTROL_HZ)
    assert q["asymmetry_bound_s"] == pytest.approx(q["rtt_s"] / 2)
    # one request per clock domain every TIMESYNC_PERIOD_S, not one per vehicle
    from gcs.fleet import TIMESYNC_PERIOD_S
    span = sent_at[-1] - sent_at[0]
    assert len(sent_at) <= 2 * (span / TIMESYNC_PERIOD_S + 1)
    assert fleet.timesync_results["accepted"] >= len(sent_at) - 4  # (the last ones may still be on their way)


def test_a_vehicle_that_never_answers_keeps_the_arrival_alignment():
    fleet, a, b, sent_at = fly_two_clocks(8.0, b_deaf=True)
    from gcs.fleet import TIMESYNC_GIVE_UP
    v3 = fleet.vehicles[3]
    assert v3.timesync_deaf and not v3.domain.timesync_aligned
    assert any(f"vehicle 3: no TIMESYNC answer to {TIMESYNC_GIVE_UP} requests" in e for e in fleet.events)
    report = {tuple(r["vehicles"]): r for r in fleet.clock_report()}
    assert report[(3,)]["aligned_by"] == "arrival" and report[(3,)]["timesync_deaf"] == [3]
    # the arrival alignment: off by the one-way delay (and a tick of delivery), as before TIMESYNC
    assert abs((v3.clock_offset_s - fleet.vehicles[1].clock_offset_s) + B_START_S + B_DELAY_S) <= 2 / CONTROL_HZ


def test_one_clock_sends_no_timesync():
    """The vehicles of one process share one clock, mapped exactly: nothing to align, nothing sent (so the
    golden record's one-process flights keep every frame)."""
    fleet, a, b, sent_at = fly_two_clocks(3.0, b_runs=False)
    assert len(fleet.vehicles) == 2 and fleet.timesync_sent == 0 and fleet.clock_report() == []


def test_vehicles_not_set_up_are_not_asked():
    """Two clocks, but neither flown (`Fleet.timesync_sysids` empty: phantoms a spoofer's heartbeats made, vehicles
    the mission did not choose): no TIMESYNC traffic."""
    fleet, a, b, sent_at = fly_two_clocks(6.0, flown=False)
    assert len(fleet.vehicles) == 3 and fleet.vehicles[3].domain is not fleet.vehicles[1].domain
    assert fleet.timesync_sent == 0


def test_a_wild_first_answer_does_not_set_the_rate():
    """A simulator still catching up its clock answers 107 ms off once, first (measured on swarm-sitl over UDP):
    the convergence phase's robust line ignores it."""
    est = TimesyncEstimator()
    round_trip(est, 0.0, 5.0 - 0.107, 1.0, 0.002, 0.002)
    for k in range(1, 12):
        round_trip(est, 0.5 * k, 5.0, 1.0, 0.002, 0.002)
    assert est.converged and est.jumps == 0 and est.held == 0
    assert est.rate == pytest.approx(1.0, abs=1e-9)
    assert est.offset_s(6.0) == pytest.approx(5.0, abs=1e-9)


@pytest.mark.timeout(30)
@pytest.mark.parametrize("rate_b", [0.6, 1.6])
def test_a_clock_at_another_rate_is_followed_and_the_fleet_time_stays_the_references(rate_b):
    """Process B's clock runs at `rate_b` times the reference's (a slower or a faster SITL process on a loaded
    machine; 0.6 and 1.6 were measured in the Zenoh rejoin flight, tests/test_zenoh_e2e.py).  Its samples, each
    arriving as it is made, map to within 10 ms of the reference's own (the offset filter alone trailed a 0.4 s/s
    drift by about 0.4 s, near the commander's 0.5 s cross-domain bound: a PX4 follower was then sent nothing
    and held); and the fleet time is the reference's, never dragged on by the faster clock."""
    from tests.test_gcs_trust import Sender, station_rig

    net, clock, st = station_rig()
    a, b = Sender(net, ("a", 1), 1), Sender(net, ("b", 1), 2)
    ta_ms, tb_ms = 5000.0, 80000.0
    worst_s, ahead_s = 0.0, 0.0
    for k in range(1000):  # 20 s of wall time, 50 Hz from each clock
        if k % 50 == 0:
            a.heartbeat(armed=True)
            b.heartbeat(armed=True)
        clock.t += 0.02
        ta_ms += 20.0
        tb_ms += 20.0 * rate_b
        a.lpn(ta_ms)
        b.lpn(tb_ms)
        st.poll()
        f = st.fleet
        ta_s, tb_s = f.pos_t_s[f.vehicles[1].slot], f.pos_t_s[f.vehicles[2].slot]
        ahead_s = max(ahead_s, f.t_s - ta_s)
        if k >= 750:  # the drift is predicted from the second 2 s rate window on (4 s), then the filter settles
            worst_s = max(worst_s, abs(tb_s - ta_s))
    assert f.vehicles[1].domain is not f.vehicles[2].domain
    assert ahead_s == 0.0, f"the fleet time ran {ahead_s:.3f} s ahead of the reference clock"
    assert worst_s < 0.010, f"clock B mapped {worst_s * 1e3:.1f} ms off the reference's"


@pytest.mark.timeout(60)
def test_the_run_summary_says_how_good_each_clocks_estimate_is():
    """issue 10, section 4: the GCS "says how good the estimate is" where an operator looks, not only in
    metrics.json: one line per clock domain in the run's summary (`swarm-gcs run`; the console flies no mission
    and sends no TIMESYNC)."""
    from gcs.report import clock_lines, summary_table

    fleet, _, _, _ = fly_two_clocks(12.0)
    lines = clock_lines(fleet.clock_report())
    assert len(lines) == 2 and lines[0].startswith("clock of 1, 2: reference, rate 1.00"), lines
    ref, other = lines
    assert "TIMESYNC" in ref and "converged" in ref and "RTT" in ref
    # (-3.69 s: the true -3.7 s plus the reference's own offset onto the fleet time, a tick)
    assert other.startswith("clock of 3: timesync, rate 1.00, offset -3.6900 s (TIMESYNC: -3.6900 s, differs by "
                            "+0.0 ms"), other
    assert "error bound" in other and "residual RMS" in other
    assert [ln.strip() for ln in summary_table({"clock_domains": fleet.clock_report()}).splitlines()
            if ln.strip().startswith("clock of")] == lines
    deaf, _, _, _ = fly_two_clocks(12.0, b_deaf=True)
    assert clock_lines(deaf.clock_report())[1].endswith("never answered: 3"), clock_lines(deaf.clock_report())
