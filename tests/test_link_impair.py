"""link.impair: each impairment's statistics over seeded runs (rates within binomial bounds), delays exact in a
stepped clock, the bandwidth cap's timing, determinism, the spec parser's one-line errors, and the ground
station's impairment counted in the vehicles' time."""
from __future__ import annotations

import math

import numpy as np
import pytest

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.link import GcsLink
from gcs.station import Station
from link.impair import Impairment, ImpairError, ImpairedPath, ImpairedTransport, RateClock, impaired, parse_spec
from link.transport import MemoryNetwork

N = 20_000


def within_binomial(k: int, n: int, p: float, sigmas: float = 5.0) -> bool:
    return abs(k - n * p) <= sigmas * math.sqrt(n * p * (1.0 - p)) + 1.0


def run_path(imp: Impairment, n: int = N, dt_s: float = 0.001, seed: int = 0, size: int = 40):
    """n datagrams offered one per dt_s (datagram i carries i), the clock stepped by dt_s; -> [(i, t_release)]."""
    path = ImpairedPath(imp, seed=seed)
    out = []
    t = 0.0
    for i in range(n):
        t = i * dt_s
        path.offer(bytes(size), i, t)
        out += [(m, t) for _, m in path.due(t)]
    k = n
    while path.held:
        t = k * dt_s
        out += [(m, t) for _, m in path.due(t)]
        k += 1
    return out, path


@pytest.mark.parametrize("p", [0.05, 0.2, 0.5])
def test_independent_loss_rate_is_binomial(p):
    out, path = run_path(Impairment(loss=p))
    lost = N - len(out)
    assert within_binomial(lost, N, p) and path.counters.lost["random"] == lost
    assert [m for m, _ in out] == sorted(m for m, _ in out)  # no delay: in order, each at once
    assert all(t == m * 0.001 for m, t in out)


def test_burst_loss_has_the_gilbert_mean_and_burst_length():
    imp = Impairment(burst_p=0.05, burst_r=0.25)
    out, path = run_path(imp, n=50_000)
    got = {m for m, _ in out}
    lost = np.array([i not in got for i in range(50_000)])
    # mean loss p / (p + r) = 1/6; the chain's samples are correlated: bound by the burst count's spread
    edges = np.flatnonzero(np.diff(lost.astype(int)) == 1)
    bursts = len(edges)
    assert abs(lost.mean() - imp.mean_loss) < 0.02
    # burst lengths geometric with mean 1/r = 4 datagrams (sd sqrt(1-r)/r)
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate(([0], lost.astype(int), [0]))) != 0))[::2]
    sd = math.sqrt(1 - imp.burst_r) / imp.burst_r
    assert abs(runs.mean() - 1 / imp.burst_r) < 5 * sd / math.sqrt(len(runs))
    assert bursts > 1000 and path.counters.lost["burst"] == lost.sum()
    # independent loss would give bursts of mean 1/(1 - 1/6) = 1.2: these are bursts
    assert runs.mean() > 3.0


def test_fixed_delay_is_exact_to_the_step():
    out, _ = run_path(Impairment(delay_s=0.050), n=1000)
    assert len(out) == 1000
    for m, t in out:
        assert t == pytest.approx(m * 0.001 + 0.050, abs=1e-9)


def test_jitter_is_uniform_about_the_delay_and_reorders():
    imp = Impairment(delay_s=0.050, jitter_s=0.010)
    out, _ = run_path(imp, n=N, dt_s=0.0001)
    d = np.array([t - m * 0.0001 for m, t in out])
    assert len(out) == N
    assert d.min() >= 0.040 - 1e-9 and d.max() <= 0.060 + 0.0001 + 1e-9  # + one clock step of rounding up
    assert abs(d.mean() - 0.050 - 0.00005) < 5 * 0.010 / math.sqrt(3 * N) + 1e-4
    assert abs(d.std() - 0.010 / math.sqrt(3)) < 0.0005
    order = [m for m, _ in out]
    assert order != sorted(order)  # jitter of 20 ms over datagrams 0.1 ms apart reorders them


@pytest.mark.parametrize("p", [0.01, 0.2])
def test_duplication_rate_is_binomial(p):
    out, path = run_path(Impairment(dup=p))
    extra = len(out) - N
    assert within_binomial(extra, N, p) and path.counters.duplicated == extra
    assert {m for m, _ in out} == set(range(N))


def test_reordered_datagrams_skip_the_delay_and_overtake():
    imp = Impairment(delay_s=0.020, reorder=0.1)
    out, path = run_path(imp)
    fast = [(m, t) for m, t in out if t == m * 0.001]
    assert within_binomial(len(fast), N, 0.1) and path.counters.reordered == len(fast)
    order = [m for m, _ in out]
    assert order != sorted(order) and sorted(order) == list(range(N))
    assert all(t == pytest.approx(m * 0.001 + 0.020, abs=1e-9) for m, t in out if t != m * 0.001)


def test_bandwidth_cap_serialises_and_its_queue_overflows():
    # 100 datagrams of 125 bytes (1000 bit) at once through 100 kbit/s: one every 10 ms, the last at 1 s
    path = ImpairedPath(Impairment(rate_bit_s=100e3))
    for i in range(100):
        path.offer(bytes(125), i, 0.0)
    times = []
    for k in range(1, 1001):
        times += [k * 0.001] * len(path.due(k * 0.001))
    assert times == pytest.approx([0.01 * (i + 1) for i in range(100)])
    # a queue of 10: the 11th datagram offered while 10 wait is dropped and counted
    small = ImpairedPath(Impairment(rate_bit_s=100e3, limit=10))
    for i in range(15):
        small.offer(bytes(125), i, 0.0)
    assert small.counters.lost["overflow"] == 5 and small.held == 10
    # offered at the line rate, nothing waits
    paced = ImpairedPath(Impairment(rate_bit_s=100e3, limit=1))
    for i in range(50):
        paced.offer(bytes(125), i, 0.01 * i)
    assert paced.counters.lost["overflow"] == 0


def test_seeded_runs_are_identical_and_seeds_differ():
    imp = parse_spec("loss=0.2,delay=50ms,jitter=10ms,dup=0.01,reorder=0.05,burst=0.1:0.5,rate=250kbit")
    a, _ = run_path(imp, n=5000, seed=3)
    b, _ = run_path(imp, n=5000, seed=3)
    c, _ = run_path(imp, n=5000, seed=4)
    assert a == b and a != c


def test_transport_directions_are_independent_and_outage_cuts_both():
    net = MemoryNetwork()
    t = [0.0]
    peer = net.endpoint(("b", 2))
    w = ImpairedTransport(net.endpoint(("a", 1)), send=Impairment(loss=0.3), receive=Impairment(loss=0.3),
                          clock=lambda: t[0], seed=1)
    w2 = ImpairedTransport(net.endpoint(("c", 3)), send=Impairment(loss=0.3), receive=Impairment(loss=0.3),
                           clock=lambda: t[0], seed=1)

    def received(tr, sends_too: bool) -> list[bytes]:
        got = []
        for i in range(500):
            peer.send(b"%d" % i, tr.local_address)
            if sends_too:
                tr.send(b"x", ("b", 2))
            got += [d for d, _ in tr.receive()]
        return got

    # the same seed: what w receives does not depend on whether it also sent (one generator per direction)
    assert received(w, True) == received(w2, False)
    assert peer.receive(10_000) and w.tx.counters.offered == 500
    w.outage(until_s=1.0)
    peer.send(b"lost", w.local_address)
    w.send(b"lost", ("b", 2))
    assert w.receive() == [] and peer.receive() == []
    t[0] = 1.0
    out = []
    for _ in range(50):  # after the outage the link is back (30 % loss: some of 50 get through)
        peer.send(b"back", w.local_address)
        out += w.receive()
    assert out and w.rx.counters.lost["burst"] >= 1 and w.tx.counters.lost["burst"] == 1
    assert w.fileno() is None


def test_the_ground_stations_impairment_delays_in_the_vehicles_time_at_their_speedup():
    """swarm-gcs --link-impair delay=150ms with vehicles at speedup 3: 150 ms of the vehicles' time is 50 ms of
    wall time (the fleet measures the speedup from their stamps; RateClock counts in it), not 150 ms."""
    net = MemoryNetwork()
    wall = [0.0]
    link = GcsLink.open(["mem:gcs:14550"], network=net, impair=(parse_spec("delay=150ms"), None))
    st = Station(link, wall_clock=lambda: wall[0])
    assert isinstance(link.channels[0].transport.clock, RateClock)
    veh = net.endpoint(("veh", 18570))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def frame(t_vehicle_s: float) -> bytes:
        return mav.local_position_ned_encode(int(t_vehicle_s * 1000), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(mav)

    arrivals = {}
    for k in range(300):  # 3 s of wall, 9 s of the vehicle's clock, a frame each 10 ms of wall
        wall[0] = 0.01 * k
        veh.send(mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                      mavlink.MAV_STATE_STANDBY).pack(mav) + frame(3.0 * wall[0]), ("gcs", 14550))
        st.poll()
        arrivals.setdefault(round(st.fleet.t_s, 3), wall[0])  # vehicle time (the fleet's) -> wall time heard
    assert abs(st.fleet.speedup() - 3.0) < 0.1
    late = [wall_s - t_vehicle / 3.0 for t_vehicle, wall_s in arrivals.items() if t_vehicle > 3.0]
    assert late and all(abs(d - 0.05) <= 0.011 for d in late), sorted(set(round(d, 3) for d in late))
    st.close()


def test_a_perfect_link_is_not_wrapped():
    inner = MemoryNetwork().endpoint(("a", 1))
    assert impaired(inner, None, parse_spec("none"), vehicle_side=True, clock=lambda: 0.0) is inner
    w = impaired(inner, parse_spec("loss=0.1"), None, vehicle_side=False, clock=lambda: 0.0)
    assert w.rx.imp.loss == 0.1 and w.tx.imp.perfect  # the GCS's side: up is what it receives


def test_spec_parses_and_round_trips():
    imp = parse_spec("loss=20%,delay=50ms,jitter=10ms,dup=0.01,reorder=0.05,burst=0.1:0.5,rate=250kbit,seed=7")
    assert imp == Impairment(loss=0.2, delay_s=0.05, jitter_s=0.01, dup=0.01, reorder=0.05, burst_p=0.1,
                             burst_r=0.5, rate_bit_s=250e3, seed=7)
    assert parse_spec(imp.describe()) == imp
    assert parse_spec("rate=5760B").rate_bit_s == 46080.0 and parse_spec("delay=0.1").delay_s == 0.1
    assert parse_spec("").perfect and parse_spec("none").describe() == "none"
    assert Impairment(loss=0.2, burst_p=0.1, burst_r=0.4).mean_loss == pytest.approx(0.2 + 0.8 * 0.2)


@pytest.mark.parametrize("spec, words", [
    ("loss=1.5", "at most 1"), ("loss=abc", "probability"), ("delay=5 parsecs", "time like"),
    ("delay=-5ms", "time like"), ("delay=100s", "0..60 s"), ("rate=fast", "rate like"), ("rate=10kb", "bits as"),
    ("burst=0.1", "P:R"), ("burst=0.1:0", "never comes back"), ("colour=red", "unknown key"),
    ("loss", "key=value"), ("loss=0.1,loss=0.2", "twice"), ("limit=0", "at least 1"), ("seed=x", "integer"),
    ("rate=1bit", "at least 8")])
def test_bad_specs_are_one_line_errors(spec, words):
    with pytest.raises(ImpairError) as e:
        parse_spec(spec)
    assert words in str(e.value) and "\n" not in str(e.value)
