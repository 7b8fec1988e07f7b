"""GCS link, tlog, fleet discovery, loss, profiles and heartbeat, against the real firmware (agents.SwarmSitl) on the
in-memory link of the deterministic harness (tests/harness.py, stepped in simulated time) and over real UDP on
127.0.0.1; one test keeps tests/fake_swarm.py's fake vehicles (it says why)."""
from __future__ import annotations

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.link import GcsLink, LinkError, parse_connection
from gcs.profiles import ArduPilotProfile, Px4Profile, profile_for
from gcs.station import Station
from link.transport import MemoryNetwork, UdpTransport
from scenarios.spec import load
from tests import harness
from tests.clock import SimClock
from tests.fake_swarm import FakeSwarm

GCS_ADDR = harness.GCS_ADDRESS


def real_rig(n=3, personalities=None, tlog_path=None) -> harness.Harness:
    """n vehicles of the real firmware and a bare ground station (no mission) on the in-memory link."""
    return harness.build(load("paper-s1-d1").replace(n_vehicles=n), personalities=personalities,
                         tlog_path=tlog_path, with_mission=False)


def run_until(h: harness.Harness, cond, t_max_s):
    """Step vehicles and GCS in turn until cond() or t_max_s of simulated time; returns cond()."""
    for _ in range(int(t_max_s * h.swarm.config.control_hz) + 1):
        h.swarm.step()
        h.clock.t = h.swarm.t_s
        h.station.poll()
        if cond():
            return True
    return cond()


def run_fake_until(st, swarm, clock, cond, t_max_s, dt_s=0.01):
    """run_until for tests/fake_swarm.py's vehicles."""
    for _ in range(int(t_max_s / dt_s) + 1):
        swarm.step(dt_s)
        clock.t = swarm.t_s
        st.poll()
        if cond():
            return True
    return cond()


@pytest.mark.timeout(10)
def test_connection_strings():
    assert str(parse_connection("udpin:0.0.0.0:14550")) == "udpin:0.0.0.0:14550"
    assert parse_connection("udpout:127.0.0.1:18570").port == 18570
    assert parse_connection("udp:127.0.0.1:14551").kind == "udpin"
    for bad in ("tcp:1.2.3.4:0", "tcpx:1.2.3.4:5760", "udpin:14550", "udpout:host:notaport", "udpin:h:70000", "", "udpout:h:0"):
        with pytest.raises(LinkError):
            parse_connection(bad)


@pytest.mark.timeout(10)
def test_discovery_ignores_gcs_and_heartbeat_reaches_vehicles():
    h = real_rig(3)
    st = h.station
    # another ground station on the same network is not a vehicle
    net = st.link.channels[0].transport._net
    other = net.endpoint(("mavproxy", 1))
    mp = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)
    other.send(mp.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mp), GCS_ADDR)
    assert run_until(h, lambda: len(st.fleet) == 3, 2.0)
    assert sorted(st.fleet.vehicles) == [1, 2, 3]
    assert st.fleet.ignored >= 1
    run_until(h, lambda: False, 2.5)
    # 1 Hz GCS heartbeat seen by every vehicle (2-3 in 2.5 s; the first is sent at once), and nothing else
    rx = [(v.link_counters.rx_messages, v.link_counters.heartbeats) for v in h.swarm.vehicles]
    h.close()
    assert all(2 <= n <= 4 and hb == n for n, hb in rx), rx
    v = st.fleet.vehicles[1]
    assert v.is_ardupilot and not v.armed and v.heartbeats >= 2


@pytest.mark.timeout(20)
def test_profiles_setup_engage_arm_ardupilot_and_px4(tmp_path):
    h = real_rig(2, personalities=["ardupilot", "px4"], tlog_path=tmp_path / "run.tlog")
    st, clock, tlog = h.station, h.clock, h.station.link.tlog
    assert run_until(h, lambda: len(st.fleet) == 2, 2.0)
    ap, px = st.fleet.vehicles[1], st.fleet.vehicles[2]
    pa, pp = profile_for(ap, 5.1, 0.26), profile_for(px, 5.1, 0.26)
    assert isinstance(pa, ArduPilotProfile) and isinstance(pp, Px4Profile)

    def procedure(profile, v, stream=None):
        yield from profile.setup(st, v, 50.0, 25.0)
        yield from profile.engage(st, v)
        yield from profile.arm(st, v)

    st.tasks.start(1, procedure(pa, ap), st.fleet.t_s, clock())
    st.tasks.start(2, procedure(pp, px), st.fleet.t_s, clock())

    # PX4 wants a setpoint stream before OFFBOARD: stream level zero-thrust targets to it meanwhile
    def stream_and_check():
        st.link.send(pp.attitude_target(st, px, 0, (1, 0, 0, 0), 0.0), px.sysid)
        return not st.tasks.running()

    assert run_until(h, stream_and_check, 10.0)
    assert st.tasks.failed == {}
    fw = h.swarm.vehicles
    assert fw[0].params["GUID_OPTIONS"] == 8.0
    assert fw[0].mode == "GUIDED_NOGPS" and ap.custom_mode == 20 and pa.mode_name(ap) == "GUIDED_NOGPS"
    assert pp.mode_name(px) == "OFFBOARD" and all(h.armed()) and ap.armed and px.armed
    assert fw[0].streams.rates_hz()[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == pytest.approx(50.0)
    # telemetry flows at the requested rate, stamped in vehicle time
    t0 = st.fleet.t_s
    assert run_until(h, lambda: st.fleet.t_s - t0 >= 1.0, 2.0)
    assert st.fleet.position_age_s([0, 1]).max() <= 0.021
    # the tlog holds every frame sent and received, readable by pymavlink
    h.close()
    log = mavutil.mavlink_connection(str(tmp_path / "run.tlog"), dialect="ardupilotmega")
    count = 0
    while log.recv_match(blocking=False) is not None:
        count += 1
    assert count == st.link.counters.frames_sent + st.link.counters.frames_received
    assert tlog.frames == count


@pytest.mark.timeout(10)
def test_refused_param_and_px4_offboard_without_stream_fail_with_one_line():
    """On tests/fake_swarm.py: the real firmware accepts every GUID_OPTIONS in range, it cannot script a refusal."""
    net, clock = MemoryNetwork(), SimClock()
    st = Station(GcsLink.open([f"mem:{GCS_ADDR[0]}:{GCS_ADDR[1]}"], network=net), wall_clock=clock)
    swarm = FakeSwarm([net.endpoint(("veh", 18570 + i)) for i in range(2)], GCS_ADDR,
                      personalities=["ardupilot", "px4"], refuse_params=("GUID_OPTIONS",))
    assert run_fake_until(st, swarm, clock, lambda: len(st.fleet) == 2, 2.0)
    ap, px = st.fleet.vehicles[1], st.fleet.vehicles[2]
    st.tasks.start(1, ArduPilotProfile(5.1, 0.26).setup(st, ap, 50, 25), 0.0, clock())
    st.tasks.start(2, Px4Profile(5.1, 0.26).set_mode(st, px, "OFFBOARD"), 0.0, clock())
    assert run_fake_until(st, swarm, clock, lambda: not st.tasks.running(), 10.0)
    assert "refused GUID_OPTIONS=8" in st.tasks.failed[1]
    assert "refused mode OFFBOARD: TEMPORARILY_REJECTED" in st.tasks.failed[2]
    assert all("\n" not in m for m in st.tasks.failed.values())


@pytest.mark.timeout(10)
def test_silent_vehicle_is_lost_in_fleet_time_and_found_again():
    h = real_rig(3, personalities=["px4"] * 3)  # PX4 streams by default: fleet time runs
    st = h.station
    assert run_until(h, lambda: len(st.fleet) == 3, 2.0)
    h.cut(2)
    t_silent = h.swarm.t_s
    assert run_until(h, lambda: st.fleet.vehicles[2].lost, 5.0)
    detected = h.swarm.t_s - t_silent
    assert 1.5 <= detected <= 1.6, detected
    assert not st.fleet.vehicles[1].lost and not st.fleet.vehicles[3].lost
    h.cut(2, lost=False)
    assert run_until(h, lambda: not st.fleet.vehicles[2].lost, 2.0)
    h.close()


@pytest.mark.timeout(10)
def test_clock_offsets_for_vehicles_booted_at_different_times():
    h = real_rig(1, personalities=["px4"])
    st, swarm = h.station, h.swarm
    assert run_until(h, lambda: st.fleet.t_s > 0.5, 2.0)
    # a second vehicle whose clock reads 100 s more is mapped onto fleet time
    net = st.link.channels[0].transport._net
    tr = net.endpoint(("late", 1))
    enc = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    tr.send(enc.heartbeat_encode(2, 12, 1, 0, 3).pack(enc), GCS_ADDR)
    tr.send(enc.local_position_ned_encode(int((swarm.t_s + 100.0) * 1000), 1, 2, -3, 0, 0, 0).pack(enc), GCS_ADDR)
    run_until(h, lambda: False, 0.05)
    h.close()
    late = st.fleet.vehicles[7]
    assert late.clock_offset_s == pytest.approx(100.0, abs=0.05)
    assert st.fleet.pos_ned_m[late.slot].tolist() == [1, 2, -3]
    assert st.fleet.t_s < swarm.t_s + 1.0


@pytest.mark.timeout(15)
def test_real_udp_udpin_fan_in_and_udpout():
    """Two vehicles of the real firmware (agents.SwarmSitl) send to a udpin GCS port; a third only listens on its
    own port and is reached by udpout (it answers the address that sent it a frame, as real vehicles do)."""
    from agents.personality import PERSONALITIES
    from agents.swarm import SwarmConfig, SwarmSitl, VehicleSpec

    vehicles = [UdpTransport(("127.0.0.1", 0)) for _ in range(3)]
    link = GcsLink.open(["udpin:127.0.0.1:0", f"udpout:127.0.0.1:{vehicles[2].local_address[1]}"])
    gcs_port = link.channels[0].transport.local_address[1]
    gcs = ("127.0.0.1", gcs_port)
    swarm = SwarmSitl([VehicleSpec(1 + i, PERSONALITIES[p], tr, gcs_address=to) for i, (p, tr, to) in
                       enumerate(zip(["ardupilot", "px4", "ardupilot"], vehicles, [gcs, gcs, None]))],
                      config=SwarmConfig(gcs_address=None), log=lambda line: None)
    st = Station(link)
    try:
        for _ in range(2000):  # bounded; each turn waits at most 2 ms for a datagram
            swarm.step()
            st.poll()
            if len(st.fleet) == 3 and st.fleet.vehicles[3].heartbeats >= 2:
                break
            st.wait(0.002)
        assert sorted(st.fleet.vehicles) == [1, 2, 3]
        # vehicle 3 is routed through the udpout channel, the others through udpin
        assert st.link.routes[3][0].spec.kind == "udpout"
        assert st.link.routes[1][0].spec.kind == "udpin"
        assert st.fleet.vehicles[2].is_px4
    finally:
        st.close()
        swarm.close()


@pytest.mark.timeout(10)
def test_a_turn_reads_at_most_its_limit_and_the_starved_channel_goes_first_next():
    """Station.poll reads at most TURN_MAX_DATAGRAMS datagrams over all channels (a turn bounded in work); the
    rest wait for the next turns, every one counted once; a channel the limit cut short is read first next."""
    from gcs.station import TURN_MAX_DATAGRAMS

    net = MemoryNetwork()
    clock = SimClock()
    st = Station(GcsLink.open(["mem:gcs:1", "mem:gcs:2"], network=net), wall_clock=clock, heartbeat_period_s=None)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = bytes(enc.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3).pack(enc))
    a, b = net.endpoint(("veh", 1)), net.endpoint(("veh", 2))
    n = 2 * TURN_MAX_DATAGRAMS + 10
    for _ in range(n):
        a.send(hb, ("gcs", 1))
    for _ in range(5):
        b.send(hb, ("gcs", 2))
    st.poll()
    assert st.accounting()["datagrams"] == TURN_MAX_DATAGRAMS and st.link.backlog
    assert st.link.channels[1].transport.received == 0  # starved this turn...
    st.poll()
    assert st.link.channels[1].transport.received == 5  # ...first the next
    assert st.accounting()["datagrams"] == 2 * TURN_MAX_DATAGRAMS and st.link.backlog
    st.poll()
    a_ = st.accounting()
    assert a_["datagrams"] == n + 5 == a_["clean_datagrams"] and not st.link.backlog
    st.close()


@pytest.mark.timeout(10)
def test_a_drain_reads_the_backlog_and_gives_each_fresh_vehicle_once_and_every_loss_of_its_turns():
    """Station.drain(max_turns, between) (what `swarm-gcs run` reads before it commands): turns of the loop until
    the socket is read, or max_turns of them, `between` run between two of them; the fresh slots of them all, each
    once, and the vehicles lost in any of its turns (one turn's poll keeps only its own)."""
    from gcs.station import TURN_MAX_DATAGRAMS

    net = MemoryNetwork()
    clock = SimClock()
    clock.t = 10.0
    st = Station(GcsLink.open(["mem:gcs:1"], network=net), wall_clock=clock, heartbeat_period_s=None,
                 wall_timeout_s=5.0)
    enc = {s: mavlink.MAVLink(None, srcSystem=s, srcComponent=1) for s in (1, 2, 3)}
    src = {s: net.endpoint(("veh", s)) for s in (1, 2, 3)}

    def send(s, msg):
        src[s].send(bytes(msg.pack(enc[s])), ("gcs", 1))

    for s in (1, 2, 3):
        send(s, enc[s].heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3))
        send(s, enc[s].local_position_ned_encode(0, 0.0, float(s), -1.0, 0.0, 0.0, 0.0))
    assert sorted(st.drain()) == [0, 1, 2] and st.newly_lost == []
    clock.t += 6.0  # vehicle 3 stays silent past the wall timeout: lost in the next turn
    n = 3 * TURN_MAX_DATAGRAMS
    for k in range(n):
        s = 1 + k % 2
        send(s, enc[s].local_position_ned_encode(10 * (k // 2 + 1), 0.0, float(s), -1.0, 0.0, 0.0, 0.0))
    between = []  # what had been read when the turn between ran (the web view's, in swarm-gcs run)
    fresh = st.drain(2, lambda: between.append(st.accounting()["datagrams"]))
    assert between == [6 + TURN_MAX_DATAGRAMS]
    assert st.accounting()["datagrams"] == 6 + 2 * TURN_MAX_DATAGRAMS and st.link.backlog
    assert sorted(fresh) == [st.fleet.vehicles[1].slot, st.fleet.vehicles[2].slot]
    assert [v.sysid for v in st.newly_lost] == [3]  # lost in its first turn, kept through its second
    assert sorted(st.drain()) == sorted(fresh) and st.newly_lost == []
    assert st.accounting()["datagrams"] == 6 + n and not st.link.backlog
    st.close()


@pytest.mark.timeout(20)
def test_setpoints_sent_in_one_batch_are_pymavlinks_frames_counts_and_tlog(tmp_path):
    """GcsLink.send_batch (link.batch_codec.FleetEncoder) against `send` of each pymavlink message in turn: the
    same bytes to the same vehicles, the same tlog, counters and sequence numbers (across their wrap at 256);
    an unroutable target is counted and takes no sequence number in both."""
    import random

    import numpy as np

    from gcs.commander import _SAT_FIELDS
    from gcs.link import TlogWriter

    rng = random.Random(3)
    targets = [rng.choice((1, 2, 3, 9)) for _ in range(300)]  # 9: no route
    rows = [(rng.randrange(2**32), t, 1, rng.randrange(256),
             [rng.uniform(-1, 1) for _ in range(4)], rng.uniform(-9, 9), 0.0, rng.choice((0.0, -0.0, 1e-40)),
             rng.random()) for t in targets]
    got = []
    for batch in (False, True):
        net = MemoryNetwork()
        link = GcsLink.open(["mem:gcs:1"], network=net)
        link.tlog = TlogWriter(tmp_path / f"{batch}.tlog", wall_clock=lambda: 1.0)
        link.mav.seq = 200
        vehicles = {s: net.endpoint(("veh", s)) for s in (1, 2, 3)}
        for s in vehicles:
            link.bind(s, 0, ("veh", s))
        if batch:
            cols = dict(zip(_SAT_FIELDS, zip(*rows)))
            link.send_batch("SET_ATTITUDE_TARGET", targets,
                            **{f: np.array(c, dtype=float if f == "q" else None) for f, c in cols.items()})
        else:
            for r in rows:
                link.send(link.mav.set_attitude_target_encode(*r), r[1])
        link.close()
        got.append(({s: [d for d, _ in v.receive(1000)] for s, v in vehicles.items()}, link.mav.seq,
                    link.counters, (tmp_path / f"{batch}.tlog").read_bytes()))
    assert got[0] == got[1]
    assert sum(map(len, got[0][0].values())) == 300 - targets.count(9) and got[0][2].not_sent["unroutable"] > 0
