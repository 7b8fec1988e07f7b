"""flight.prediction (latency estimate from attitude-target echoes, command history, the predictor) and
gcs.quality (loss from sequence numbers, the heartbeat period and patience it sets, the round trip and the
resends it paces through gcs.tasks): analytic values."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flight.prediction import CommandHistory, LatencyEstimator, carry_fleet
from gcs import quality
from gcs.tasks import TaskRunner, Wait
from model import quaternion as quat

G = 9.80665


def level(yaw: float = 0.0) -> np.ndarray:
    return quat.from_euler(0.0, 0.0, yaw)


def _carry(commands, t0_s, span_s, lag_s, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), tau_s=0.0):
    """carry_fleet for one vehicle whose history holds `commands` [(sample time, acceleration)]."""
    h = CommandHistory(mass_kg=1.0, gravity_m_s2=G, keep_s=100.0)
    for t, a in commands:
        h.record(t, np.asarray(a, dtype=float))
    ts, acc = h.arrays()
    m = max(1, ts.size)
    cmd_t, cmd_acc = np.full((1, m), np.inf), np.zeros((1, m, 3))
    cmd_t[0, :ts.size], cmd_acc[0, :ts.size] = ts, acc
    p, v = carry_fleet(np.array([pos], dtype=float), np.array([vel], dtype=float), np.array([t0_s]),
                       np.array([span_s]), np.array([tau_s]), lag_s, cmd_t, cmd_acc)
    return p[0], v[0]


def test_the_carry_is_exact_for_piecewise_constant_acceleration():
    a1, a2 = np.array([1.0, 0.0, -0.5]), np.array([-2.0, 1.0, 0.0])
    p, v = _carry([(0.0, a1), (0.1, a2)], 0.0, 0.3, 0.0, vel=(0.5, 0.0, 0.0))
    v1 = np.array([0.5, 0, 0]) + a1 * 0.1
    p1 = np.array([0.5, 0, 0]) * 0.1 + 0.5 * a1 * 0.01
    assert np.allclose(v, v1 + a2 * 0.2) and np.allclose(p, p1 + v1 * 0.2 + 0.5 * a2 * 0.04)
    # nothing to carry: the sample itself; no command yet: the sample's own motion
    assert np.array_equal(_carry([(0.0, a1)], 0.0, 0.0, 0.1, pos=(1, 1, 1), vel=(1, 1, 1)), np.ones((2, 3)))
    assert np.allclose(_carry([(5.0, a1)], 0.0, 0.3, 0.1, pos=(1, 1, 1), vel=(1, 1, 1)), [[1.3] * 3, [1.0] * 3])


def test_the_lagged_carry_matches_a_fine_integration():
    """The acceleration reached follows the commanded one through the lag, from rest at the oldest command kept:
    a command acting since before the sample (its acceleration partly reached), two more after it, and a latency;
    the closed form against an Euler integration of a' = (c - a) / lag, v' = a, p' = v at 10 us."""
    lag, tau = 0.1, 0.03
    cmds = [(-0.25, np.array([0.3, -0.2, 0.1])), (0.02, np.array([1.0, 0.0, 0.0])),
            (0.07, np.array([0.0, -1.0, 0.5]))]
    p, v = _carry(cmds, 0.0, 0.18, lag, vel=(1.0, 0.0, 0.0), tau_s=tau)
    dt = 1e-5
    ae, ve, pe = np.zeros(3), np.array([1.0, 0.0, 0.0]), np.zeros(3)
    for k in range(int(round(0.43 / dt))):
        u = -0.25 + k * dt
        c = next((a for t, a in reversed(cmds) if t + tau <= u + 1e-12), np.zeros(3))
        ae = ae + (c - ae) * dt / lag
        if u >= 0.0:  # the state is the sample's from the sample time on
            ve = ve + ae * dt
            pe = pe + ve * dt
    assert np.allclose(p, pe, atol=1e-6) and np.allclose(v, ve, atol=1e-5)
    # a tiny lag is the unlagged carry
    assert np.allclose(_carry(cmds, 0.0, 0.18, 1e-9, tau_s=tau), _carry(cmds, 0.0, 0.18, 0.0, tau_s=tau), atol=1e-9)


def test_command_history_acts_each_command_from_its_time_plus_tau():
    h = CommandHistory(mass_kg=1.0, gravity_m_s2=G)
    hover = G  # thrust of a 1 kg vehicle, level: zero acceleration
    h.sent(0.00, level(), hover)
    h.sent(0.02, quat.from_euler(0.0, -0.1, 0.0), hover / math.cos(0.1))  # pitch forward: north, height held
    # over [0.02, 0.10]: nothing acts before 0.05 (none sent yet), command 0 until 0.07, command 1 after
    segs = h.segments(0.02, 0.05, 0.08)
    assert [round(d, 9) for d, _ in segs] == [0.03, 0.02, 0.03]
    assert np.allclose(segs[0][1], 0.0) and np.allclose(segs[1][1], 0.0, atol=1e-12)
    assert segs[2][1][0] == pytest.approx(G * math.tan(0.1)) and abs(segs[2][1][2]) < 1e-12


def test_latency_from_echoes_is_the_delay_and_ambiguous_echoes_are_skipped():
    est = LatencyEstimator(command_period_s=0.02)
    tau = 0.105
    t = np.arange(0, 4, 0.02)
    qs = [quat.from_euler(0.0, 0.01 * math.sin(k), 0.0) for k in range(t.size)]
    for k, tk in enumerate(t):
        est.commanded(tk, qs[k])
        # echoes at 10 Hz of the command in force: the latest whose time + tau has passed
        te = tk + 0.013
        if k % 5 == 0:
            j = int(np.searchsorted(t, te - tau, side="right")) - 1
            if j >= 0:
                est.echo(te, qs[j])
    assert est.samples > 10
    # the echo lags a command by tau + its age (here 0.008 or 0.028 s): half a command period is taken off
    assert abs(est.tau_s - tau) < 0.011 and est.horizon_s(0.02) == est.tau_s and est.horizon_s(0.2) == 0.0
    # a steady hover (every command the same) tells nothing: no sample
    flat = LatencyEstimator()
    for tk in t:
        flat.commanded(tk, level())
    flat.echo(2.0, level())
    assert flat.samples == 0 and flat.tau_s == 0.0


def test_sequence_loss_estimate_is_binomial_and_late_frames_are_taken_back():
    rng = np.random.default_rng(5)
    for p in (0.0, 0.2, 0.4):
        q = quality.SeqLoss()
        for seq in range(20_000):
            if rng.random() >= p:
                q.observe(seq % 256)
        assert abs(q.loss - p) < 0.06, (p, q.loss)
    late = quality.SeqLoss()
    for seq in (1, 2, 4, 3, 5):  # 3 arrives after 4: nothing lost
        late.observe(seq)
    assert late.loss == 0.0


def test_heartbeat_period_and_patience_follow_the_loss():
    assert quality.heartbeat_period_s(1.0, 0.0) == 1.0 and quality.patience(0.0) == 1.0  # a clean link
    for loss in (0.1, 0.2, 0.4, 0.6):
        hb = quality.heartbeat_period_s(1.0, loss)
        assert loss ** math.floor(5.0 / hb) <= 1e-6 and hb >= 0.1  # a 5 s failsafe window misses every one
        pat = quality.patience(loss)
        attempts = 3.0 * pat / 0.5 + 1  # one at once, then one per 0.5 s over the stretched 3 s
        assert (1 - (1 - loss) ** 2) ** attempts <= 1e-6  # a 3 s command wait fails that seldom


def _exchanges(rtt_s: float, n: int, dt_s: float = 0.01):
    """`n` exchanges in turn on a TaskRunner, each request answered rtt_s after it was sent (every copy, each
    answer telling its exchange); (round trip, send times per exchange, the runner)."""
    rt = quality.RoundTrip()
    sends: list[list[float]] = []
    answers: list[float] = []
    box = {"t": 0.0, "answered": set()}

    def proc():
        for k in range(n):
            sends.append([])

            def send(k=k):
                sends[k].append(box["t"])
                answers.append((box["t"] + rtt_s, k))
            yield Wait(lambda k=k: k in box["answered"], 3.0, "an answer", send, 0.5, rt)

    runner = TaskRunner()
    runner.start(1, proc(), 0.0, 0.0)
    while runner.running() and box["t"] < 120.0:
        box["t"] = round(box["t"] + dt_s, 6)
        while answers and answers[0][0] <= box["t"] + 1e-9:
            box["answered"].add(answers.pop(0)[1])
        runner.step(box["t"], box["t"])
    return rt, sends, runner


def test_the_round_trip_paces_resends_and_a_perfect_link_keeps_half_a_second():
    rt, sends, runner = _exchanges(0.02, 5)  # a perfect link: one request each, resends (none) at 0.5 s
    assert runner.finished == {1} and all(len(s) == 1 for s in sends)
    assert rt.samples == 5 and abs(rt.srtt_s - 0.02) < 1e-6 and rt.interval_s(0.5) == 0.5
    rt, sends, runner = _exchanges(0.6, 6)  # 300 ms each way: longer than the 0.5 s resend
    assert runner.finished == {1}, runner.failed
    # the first exchange is resent at 0.5 s (its answer is ambiguous: Karn), the next waits 1 s: measured
    assert len(sends[0]) == 2 and sends[0][1] - sends[0][0] == pytest.approx(0.5, abs=0.011)
    assert all(len(s) == 1 for s in sends[1:]) and rt.samples == 5
    assert abs(rt.srtt_s - 0.6) < 0.011 and rt.interval_s(0.5) > 0.6  # never resent before its answer can come
    lossy = quality.RoundTrip()
    lossy.sample(0.1)  # 40 % loss and 50 ms each way: once measured, a loss does not back off (patience covers it)
    for _ in range(5):
        lossy.resent()
    assert lossy.interval_s(0.5) == 0.5


def _reference_segments(ts, accs, t_s, tau_s, horizon_s):
    """The recursion CommandHistory.segments was first written as (the oracle of its array form)."""
    import bisect
    if horizon_s <= 0.0:
        return []
    out, u, end = [], t_s, t_s + horizon_s
    while u < end - 1e-12:
        k = bisect.bisect_right(ts, u - tau_s + 1e-12) - 1
        nxt = ts[k + 1] + tau_s if k + 1 < len(ts) else math.inf
        stop = min(end, max(nxt, u + 1e-9))
        out.append((stop - u, accs[k] if k >= 0 else np.zeros(3)))
        u = stop
    return out


def _reference_predict(pos_ned_m, vel_ned_m_s, segments, lag_s=0.0, acc0_ned_m_s2=None):
    """The segment-by-segment predictor the ground station used before carry_fleet (its oracle): a state carried
    over (duration, commanded acceleration) pieces, the acceleration reached following the commanded one through
    a first-order lag from acc0 (with lag_s = 0 the commanded one, piecewise constant)."""
    p = np.array(pos_ned_m, dtype=float)
    v = np.array(vel_ned_m_s, dtype=float)
    a = np.zeros(3) if acc0_ned_m_s2 is None else np.array(acc0_ned_m_s2, dtype=float)
    for dt, ac in segments:
        if lag_s <= 0.0:
            p = p + v * dt + 0.5 * ac * dt * dt
            v = v + ac * dt
            continue
        e = math.exp(-dt / lag_s)
        d = a - ac
        p = p + v * dt + 0.5 * ac * dt * dt + d * lag_s * (dt - lag_s * (1.0 - e))
        v = v + ac * dt + d * lag_s * (1.0 - e)
        a = ac + d * e
    return p, v


def _reference_achieved(ts, accs, t_s, tau_s, lag_s):
    """The segment-by-segment lag filter from rest at the oldest command kept (the oracle of the closed form)."""
    if lag_s <= 0.0 or not ts:
        segs = _reference_segments(ts, accs, t_s, tau_s, 1e-9)
        return segs[0][1] if segs else np.zeros(3)
    a = np.zeros(3)
    t0 = ts[0] + tau_s
    if t0 >= t_s:
        return a
    for dt, ac in _reference_segments(ts, accs, t0, tau_s, t_s - t0):
        a = ac + (a - ac) * math.exp(-dt / lag_s)
    return a


@settings(max_examples=300, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 400), tau=st.floats(0.0, 0.3), horizon=st.floats(0.0, 0.5),
       ahead=st.floats(-0.5, 0.5))
def test_the_array_history_is_the_recursion_it_replaced(seed, n, tau, horizon, ahead):
    """CommandHistory's arrays (trimmed to keep_s, compacted when full) against the deque-and-bisect recursion
    over random command streams: irregular periods, repeated sample times, gaps; every query from before the
    first command to past the last."""
    rng = np.random.default_rng(seed)
    h = CommandHistory(mass_kg=1.0, gravity_m_s2=G, keep_s=1.0)
    ts, accs = [], []
    t = float(rng.uniform(-5.0, 5.0))
    for _ in range(n):
        # (-0.015: a command made for an earlier instant than the one sent before it, recorded at that one's time)
        t += float(rng.choice([0.0, 0.02, 0.02, 0.02, 0.013, 0.3, -0.015]))
        acc = rng.normal(0.0, 3.0, 3)
        h.record(t, acc)
        ts.append(max(t, ts[-1]) if ts else t)
        accs.append(acc)
        while ts and ts[0] < t - h.keep_s:
            ts.pop(0)
            accs.pop(0)
    assert len(h) == len(ts)
    q = (ts[0] if ts else 0.0) + ahead * (1.0 + (ts[-1] - ts[0] if ts else 0.0))
    # the same pieces, but for slivers the two cut differently (the recursion's least step is 1e-9 s, and both
    # place a boundary to within 1e-12 s)
    solid = lambda segs: [(d, a) for d, a in segs if d > 2e-9]  # noqa: E731
    got, want = h.segments(q, tau, horizon), _reference_segments(ts, accs, q, tau, horizon)
    assert len(solid(got)) == len(solid(want))
    for (dg, ag), (dw, aw) in zip(solid(got), solid(want)):
        assert abs(dg - dw) <= 2e-9 and np.array_equal(ag, aw)
    assert sum(d for d, _ in got) == pytest.approx(sum(d for d, _ in want), abs=1e-9)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(1, 6), lag=st.sampled_from([0.0, 0.01, 0.1, 0.3]))
def test_carrying_a_fleet_at_once_is_predicting_each_vehicle_by_its_segments(seed, k, lag):
    """carry_fleet (one array expression for K vehicles, histories padded to one width) against the recursion per
    vehicle (the reference predictor over the reference segments from the reference acceleration reached), for
    random command streams, latencies,
    sample times (before, inside and after the commands) and spans (0 to 0.5 s)."""
    rng = np.random.default_rng(seed)
    hists, p0, v0, t0, span, tau = [], [], [], [], [], []
    for _ in range(k):
        h = CommandHistory(mass_kg=1.0, gravity_m_s2=G, keep_s=1.0)
        t = float(rng.uniform(-3.0, 3.0))
        for _ in range(int(rng.integers(0, 120))):
            t += float(rng.choice([0.0, 0.02, 0.02, 0.013, 0.2, -0.015]))
            h.record(t, rng.normal(0.0, 3.0, 3))
        ts, _ = h.arrays()
        lo, hi = (ts[0], ts[-1]) if ts.size else (0.0, 0.0)
        hists.append(h)
        t0.append(float(rng.uniform(lo - 0.3, hi + 0.3)))
        span.append(float(rng.choice([0.0, rng.uniform(0.0, 0.5)])))
        tau.append(float(rng.uniform(0.0, 0.25)))
        p0.append(rng.normal(0.0, 5.0, 3))
        v0.append(rng.normal(0.0, 2.0, 3))
    m = max(1, max(len(h) for h in hists))
    cmd_t, cmd_acc = np.full((k, m), np.inf), np.full((k, m, 3), 7.0)  # (the padding's accelerations never count)
    for r, h in enumerate(hists):
        ts, acc = h.arrays()
        cmd_t[r, :ts.size], cmd_acc[r, :ts.size] = ts, acc
    pos, vel = carry_fleet(np.array(p0), np.array(v0), np.array(t0), np.array(span), np.array(tau), lag, cmd_t,
                           cmd_acc)
    for r, h in enumerate(hists):
        ts, acc = h.arrays()
        ts, acc = ts.tolist(), list(acc)
        want_p, want_v = _reference_predict(p0[r], v0[r], _reference_segments(ts, acc, t0[r], tau[r], span[r]), lag,
                                            _reference_achieved(ts, acc, t0[r], tau[r], lag))
        # the recursion's slivers (at most 1e-9 s of an acceleration of about 10 m/s^2) over a span of 0.5 s
        assert np.allclose(pos[r], want_p, rtol=0, atol=1e-7) and np.allclose(vel[r], want_v, rtol=0, atol=1e-7)


def test_a_command_sent_after_one_made_for_a_later_instant_replaces_it_at_once():
    """The vehicle flies the last command it received: one sent after a command made for a later instant (a gap
    bridged from the fleet's now, then the late sample's own command) is kept at that command's time, so it acts
    from there on, and the history's times never decrease."""
    h = CommandHistory(mass_kg=1.0, gravity_m_s2=G)
    a, b, c = (np.array([x, 0.0, 0.0]) for x in (1.0, 2.0, 3.0))
    h.record(1.00, a)
    h.record(1.05, b)  # bridged: made for now
    h.record(1.02, c)  # the late sample's command, sent after it
    ts, _ = h.arrays()
    assert ts.tolist() == [1.00, 1.05, 1.05]
    segs = h.segments(1.00, 0.0, 0.1)
    assert [round(d, 9) for d, _ in segs] == [0.05, 0.05]
    assert np.array_equal(segs[0][1], a) and np.array_equal(segs[1][1], c)  # b never acts
