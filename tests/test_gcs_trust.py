"""Issue 7, input trust: no single frame moves the fleet.  The ground station's link and fleet fed frames by hand
on an in-memory network with a driven clock (sources are forged with the network's delivery, as anyone on a UDP
link can): sequence windows, binding to the discovery source, the clock checks; then flights of the
real firmware (agents.SwarmSitl on the in-memory link of tests/harness.py) under attack (forged, stale, replayed, truncated and mutated frames at high rate)
and with a foreign sender disarming a follower and switching the leader to LAND."""
from __future__ import annotations

import math
import random

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs import report
from gcs.link import GcsLink
from gcs.mission import Phase
from gcs.station import Station
from gcs.trust import SEQ_WINDOW, SeqWindow
from link.transport import MemoryNetwork
from scenarios.metrics import pair_distances
from scenarios.spec import load
from tests import harness
from tests.clock import SimClock

GCS = ("gcs", 14550)


class Sender:
    """A MAVLink system at an address of the network; `forge` sends as if from another address."""

    def __init__(self, net: MemoryNetwork, addr, sysid: int, compid: int = 1) -> None:
        self.net, self.addr = net, addr
        self.tr = net.endpoint(addr)
        self.enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)

    def frame(self, msg) -> bytes:
        buf = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256
        return buf

    def send(self, msg) -> bytes:
        buf = self.frame(msg)
        self.tr.send(buf, GCS)
        return buf

    def forge(self, buf: bytes, addr) -> None:
        self.net._deliver(buf, addr, GCS)

    def heartbeat(self, armed: bool = False) -> bytes:
        return self.send(self.enc.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0), 4,
            mavlink.MAV_STATE_ACTIVE))

    def lpn(self, t_ms: int, x: float = 0.0) -> bytes:
        return self.send(self.enc.local_position_ned_encode(int(t_ms), x, 0.0, -1.0, 0.0, 0.0, 0.0))

    def lpn_frame(self, t_ms: int, x: float = 0.0) -> bytes:
        return self.frame(self.enc.local_position_ned_encode(int(t_ms), x, 0.0, -1.0, 0.0, 0.0, 0.0))


def station_rig():
    net = MemoryNetwork()
    clock = SimClock()
    clock.t = 100.0
    st = Station(GcsLink.open(["mem:gcs:14550"], network=net), wall_clock=clock)
    return net, clock, st


class Vehicle1:
    """A genuine vehicle (sysid 1) streaming LOCAL_POSITION_NED at 50 Hz of its clock, 1x, heartbeat 1 Hz."""

    def __init__(self, net, clock, st, addr=("veh", 1), sysid=1) -> None:
        self.s = Sender(net, addr, sysid)
        self.clock, self.st = clock, st
        self.t_ms = 5000
        self.s.heartbeat(armed=True)
        st.poll()

    def run(self, seconds: float, between=None) -> None:
        for k in range(int(round(seconds * 50))):
            self.clock.t += 0.02
            self.t_ms += 20
            if self.t_ms % 1000 == 0:
                self.s.heartbeat(armed=True)
            self.s.lpn(self.t_ms, x=self.t_ms * 1e-3)
            if between is not None:
                between(k)
            self.st.poll()


# ---- the attitude check on the ground -----------------------------------------------------------------
@pytest.mark.timeout(10)
def test_a_vehicle_on_the_ground_is_not_judged_on_its_attitude_but_in_the_air_it_is():
    """A rejoined vehicle that touches down short of its slot (or sits armed on its pad before its thrust lifts
    it) is commanded the tilt limit toward the slot; the ground holds it level and its autopilot echoes a level
    target (tests/test_link_impair_flight: that took it out as interference, "attitude 30 deg off the commanded,
    its attitude target not the GCS's").  On the ground it is not judged; in the air the same samples are
    interference after the persistence, counted from the lift-off, not from the ground."""
    from types import SimpleNamespace

    from gcs.interference import InterferenceCheck
    from gcs.trust import ATTITUDE_PERSIST_S, AttitudeWatch
    from model import quaternion as quat

    level, tilted = np.array([1.0, 0.0, 0.0, 0.0]), quat.from_euler(np.radians(30.0), 0.0, 0.0)
    fleet = SimpleNamespace(t_s=0.0, att_t_s=np.zeros(1), target_t_s=np.zeros(1), q_wxyz=level[None].copy(),
                            target_q_wxyz=level[None].copy())
    v = SimpleNamespace(sysid=1, slot=0, lost=False, duplicate=None, heartbeats=0, armed=True)
    prof = SimpleNamespace(in_mode=lambda v, mode: True, control_mode="GUIDED_NOGPS")

    def fly(seconds: float, airborne: bool, check: InterferenceCheck, w: AttitudeWatch, out: list) -> None:
        taken: dict[int, str] = {}

        def take_out(v, why: str) -> None:
            taken[v.sysid] = why
            out.append((fleet.t_s, why))

        for _ in range(int(round(seconds * 50))):
            fleet.t_s += 0.02
            w.commanded(fleet.t_s, tilted)  # the GCS asks for 30 deg; the vehicle stays level, so does its target
            fleet.att_t_s[0] = fleet.target_t_s[0] = fleet.t_s
            check.check(fleet, [v], {1: prof}, {1: w}, taken, take_out, lambda v: airborne)

    check, w, out = InterferenceCheck(50.0), AttitudeWatch(), []
    fly(3.0, False, check, w, out)
    assert out == [] and w.worst_rad > np.radians(29.0)  # on the ground: seen (for the record), not judged
    t_lift = fleet.t_s
    fly(1.0, True, check, w, out)
    assert len(out) == 1 and "its attitude target not the GCS's" in out[0][1]
    assert out[0][0] - t_lift >= ATTITUDE_PERSIST_S  # the persistence counted in the air only


@pytest.mark.timeout(10)
def test_one_on_the_ground_for_the_safety_filter_the_interference_check_and_the_idle():
    """The station's one predicate (gcs.fleet.Fleet.airborne): at every height, a vehicle the safety filter takes
    for grounded (never tilted, its neighbours give way) is the one the mission takes for not airborne (idle
    thrust, disarmed, not judged on its attitude by the interference check), and the other way round.  Two
    heights disagreed before: 0.3 m for the filter, 0.15 m for the rest, so a vehicle at 0.2 m was grounded for
    one and in the air for the other.  Disarmed, it is on the ground for both, at any height."""
    from gcs.mission import Mission, MissionConfig

    net = MemoryNetwork()
    st = Station(GcsLink.open(["mem:gcs:14550"], network=net), wall_clock=SimClock())
    m = Mission(st, load("paper-s1"), MissionConfig(control_hz=50.0))
    fleet = st.fleet
    lead, fol = (fleet._add(s, 1, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_TYPE_QUADROTOR) for s in (1, 2))
    m.formation.leader, m.formation.followers = lead, [fol]
    fleet.t_s = 10.0
    fleet.local_ned_m[:2] = [[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]]
    fleet.origin_ned_m[:2] = [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]
    fleet.vel_ned_m_s[:2] = 0.0
    fleet.pos_t_s[:2] = 10.0
    lead.armed = True
    judged = []
    for armed in (True, False):
        fol.armed = armed
        for h in (0.0, 0.1, 0.2, 0.25, 0.4, 1.0):
            fleet.local_ned_m[fol.slot, 2] = -h
            fleet.pos_ned_m[:2] = fleet.local_ned_m[:2] + fleet.origin_ned_m[:2]
            scene = m.commander._safety_scene(10.0, [fol.slot])
            grounded_for_filter = bool(scene.grounded[scene.rows[0]])
            assert grounded_for_filter is not m.airborne(fol), (armed, h)
            judged.append(m.airborne(fol))
    assert judged == [False, False, False, False, True, True] + [False] * 6  # 0.3 m above its home, armed


@pytest.mark.timeout(10)
def test_the_scalar_airborne_is_the_fleet_predicate():
    """Fleet.is_airborne (scalars, asked once per vehicle per turn) equals Fleet.airborne (the arrays) over every
    combination: armed or not, every height around the threshold, no position (NaN: EXTENDED_SYS_STATE's
    landed state decides), each landed state."""
    from gcs.fleet import Fleet

    fleet = Fleet()
    v = fleet._add(1, 1, mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_TYPE_QUADROTOR)
    seen = set()
    for armed in (True, False):
        for z in (0.0, -0.1, -fleet.airborne_height_m, -0.3000001, -2.0, 1.0, math.nan):
            for landed in (mavlink.MAV_LANDED_STATE_UNDEFINED, mavlink.MAV_LANDED_STATE_ON_GROUND,
                           mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_LANDING):
                v.armed, v.landed_state = armed, landed
                fleet.local_ned_m[v.slot, 2] = z
                want = bool(fleet.airborne([v.slot])[0])
                assert fleet.is_airborne(v) is want, (armed, z, landed)
                seen.add(want)
    assert seen == {True, False}


# ---- sequence numbers ------------------------------------------------------------------------------
@pytest.mark.timeout(10)
def test_seq_window_duplicates_wrap_and_late_frames():
    w = SeqWindow()
    seqs = [k % 256 for k in range(1000)]  # in order, wrapping three times: all new
    assert all(w.accept(s) for s in seqs)
    assert not w.accept(seqs[-1]) and not w.accept(seqs[-5]) and not w.accept((seqs[-1] - SEQ_WINDOW + 1) % 256)
    w = SeqWindow()
    w.accept(10)
    assert w.accept(14) and w.accept(12) and w.accept(11) and w.accept(13)  # reordered: late, not duplicates
    assert not any(w.accept(s) for s in (10, 11, 12, 13, 14))
    rng = random.Random(7)  # a duplicating link: every frame once or twice, in order; only the copies go
    w, dropped, copies = SeqWindow(), 0, 0
    for k in range(2000):
        n = rng.choice((1, 2))
        copies += n - 1
        dropped += sum(not w.accept(k % 256) for _ in range(n))
    assert dropped == copies


@pytest.mark.timeout(10)
def test_link_drops_duplicates_per_stream_and_components_count_apart():
    net, clock, st = station_rig()
    v = Vehicle1(net, clock, st)
    v.run(0.2)
    frame = v.s.lpn_frame(v.t_ms + 20, x=1.0)
    for _ in range(3):
        v.s.tr.send(frame, GCS)  # a duplicating link
    st.poll()
    # the same sysid's other component, from the same address, numbers its frames with its own counter
    other = mavlink.MAVLink(None, srcSystem=1, srcComponent=154)
    other.seq = (v.s.enc.seq - 1) % 256
    v.s.forge(other.statustext_encode(6, b"camera ready").pack(other), ("veh", 1))
    st.poll()
    assert st.link.counters.refused["duplicate"] == 2
    assert st.fleet.vehicles[1].frames == 1 + 10 + 1 + 1
    assert st.dropped()["duplicate"] == 2


# ---- binding ---------------------------------------------------------------------------------------
@pytest.mark.timeout(10)
def test_spoofing_source_is_dropped_warned_once_and_never_routed():
    net, clock, st = station_rig()
    v = Vehicle1(net, clock, st)
    v.run(0.5)
    spoof = Sender(net, ("spoofer", 9), 1)
    fleet = st.fleet
    t_before, x_before = fleet.t_s, fleet.pos_ned_m[0, 0]
    for k in range(20):
        spoof.lpn(v.t_ms + 20 * k, x=50.0)
        spoof.send(spoof.enc.command_ack_encode(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0))
    spoof.heartbeat(armed=False)  # one heartbeat: a warning, not yet a duplicate
    st.poll()
    veh = fleet.vehicles[1]
    assert fleet.dropped["foreign_source"] == 41
    assert fleet.t_s == t_before and fleet.pos_ned_m[0, 0] == x_before and veh.armed
    assert mavlink.MAV_CMD_COMPONENT_ARM_DISARM not in veh.acks
    assert st.link.routes[1][1] == ("veh", 1)
    assert len(fleet.warnings) == 1 and "second source link 0 spoofer:9" in fleet.warnings[0]
    assert veh.duplicate is None
    v.run(1.0, between=lambda k: spoof.heartbeat() if k == 10 else None)  # a second heartbeat: a duplicate
    assert veh.duplicate is not None and "spoofer:9" in veh.duplicate and not veh.lost
    assert any("DUPLICATE SYSID" in w for w in fleet.warnings)


@pytest.mark.timeout(10)
def test_rebinding_only_after_the_bound_source_fell_silent_for_the_loss_timeout():
    net, clock, st = station_rig()
    v = Vehicle1(net, clock, st)
    v.run(0.5)
    moved = Vehicle1.__new__(Vehicle1)
    moved.s, moved.clock, moved.st, moved.t_ms = Sender(net, ("veh", 77), 1), clock, st, 90000
    moved.run(1.0)  # the vehicle on another link while its bound source still speaks... (no heartbeat: dropped)
    assert st.fleet.dropped["foreign_source"] > 0 and st.fleet.vehicles[1].source == (0, ("veh", 1))
    # the bound source falls silent: lost after the loss timeout (of wall time: nobody moves fleet time)
    clock.t += 6.0
    st.poll()
    veh = st.fleet.vehicles[1]
    assert veh.lost
    moved.s.heartbeat(armed=True)
    moved.run(1.0)
    assert veh.source == (0, ("veh", 77)) and not veh.lost and st.link.routes[1][1] == ("veh", 77)
    assert any("re-bound" in w for w in st.fleet.warnings)
    assert st.fleet.pos_ned_m[veh.slot, 0] == pytest.approx(moved.t_ms * 1e-3)  # its own clock, learnt afresh


# ---- clocks ----------------------------------------------------------------------------------------
@pytest.mark.timeout(10)
def test_forged_and_stale_stamps_from_the_bound_source_are_dropped_and_move_nothing():
    net, clock, st = station_rig()
    v = Vehicle1(net, clock, st)
    v.run(1.0)  # the clock's rate is measured (1x)
    fleet = st.fleet
    v.run(6.0)
    cases = {
        "stamp_ahead": [4_000_000_000, v.t_ms + 1000],  # the 4e9 ms; a second ahead at once
        "stamp_far": [0, v.t_ms - 3000],  # zero; a stamp of three seconds ago
        "stamp_backwards": [v.t_ms - 40],  # behind the latest LOCAL_POSITION_NED
    }
    for reason, stamps in cases.items():
        for t_ms in stamps:
            t_before, x_before, pos_t = fleet.t_s, fleet.pos_ned_m[0, 0], fleet.pos_t_s[0]
            v.s.forge(v.s.lpn_frame(t_ms, x=-99.0), ("veh", 1))  # from the bound address, with a fresh seq
            assert st.poll() == []
            assert fleet.t_s == t_before and fleet.pos_ned_m[0, 0] == x_before and fleet.pos_t_s[0] == pos_t
        assert fleet.dropped[reason] == len(stamps), reason
    # a replay of an earlier genuine frame: its stamp is old (the seq window has long wrapped)
    old = v.s.lpn_frame(v.t_ms - 5000)
    v.run(0.1)
    v.s.forge(old, ("veh", 1))
    st.poll()
    assert fleet.dropped["stamp_far"] == 3
    # the genuine stream goes on, undisturbed: nothing lost, fleet time follows the vehicle
    v.run(3.0)
    veh = fleet.vehicles[1]
    assert not veh.lost and fleet.t_s == pytest.approx(v.t_ms * 1e-3 - veh.clock_offset_s)
    assert fleet.pos_ned_m[0, 0] == pytest.approx(v.t_ms * 1e-3)
    assert not fleet.warnings


@pytest.mark.timeout(10)
def test_a_reboot_is_relearnt_but_interleaved_forged_stamps_never_are():
    net, clock, st = station_rig()
    v = Vehicle1(net, clock, st)
    v.run(2.0)
    fleet = st.fleet
    # forged zero-epoch frames interleaved with the genuine stream, for 2 s: all dropped, no re-sync
    forged = iter(range(1000))
    v.run(2.0, between=lambda k: v.s.forge(v.s.lpn_frame(20 * next(forged), x=-5.0), ("veh", 1)))
    assert fleet.dropped["stamp_far"] == 100 and not fleet.warnings and fleet.pos_ned_m[0, 0] > 0
    t_before = fleet.t_s
    # the vehicle reboots: its clock restarts near zero, and only the new clock is heard
    v.t_ms = 0
    v.run(1.0)
    assert len(fleet.warnings) == 1 and "re-synchronised" in fleet.warnings[0]
    assert fleet.pos_ned_m[0, 0] == pytest.approx(1.0)  # positions of the new clock are taken again
    assert fleet.t_s >= t_before and not fleet.vehicles[1].lost  # fleet time never went back


# ---- flights -----------------------------------------------------------------------------------------
def fly(h: harness.Harness, t_max_s: float, hook) -> np.ndarray:
    """Step the real firmware and the GCS in turn (`hook(h)` between) until the mission ends or t_max_s."""
    positions = []
    for k in range(int(t_max_s * h.swarm.config.control_hz)):
        h.swarm.step()
        h.clock.t = h.swarm.t_s
        hook(h)
        h.mission.step(h.station.poll())
        if k % 4 == 0:
            positions.append(h.swarm.fleet.state.pos_ned_m.copy())
        if h.mission.finished:
            break
    return np.array(positions)


@pytest.mark.timeout(60)
def test_flight_under_forged_stale_replayed_and_mutated_frames_completes_within_thresholds(tmp_path):
    """The issue's attacks during the path, from the vehicles' own addresses and from a spoofer: forged stamps
    (4e9 ms, 0, backwards), replays of earlier genuine frames, and truncated and mutated copies of genuine
    frames, about 2000 frames/s for 6 s: the mission completes as a clean one does."""
    spec = load("paper-s1-d1")
    h = harness.build(spec)
    net, st, m = h.network, h.station, h.mission
    transports = [v.endpoint.transport for v in h.swarm.vehicles]
    rng = random.Random(1)
    genuine: list[tuple[bytes, tuple]] = []
    sent = {"n": 0}
    orig_send = [tr.send for tr in transports]

    def tap(i):
        def send(data, addr):
            genuine.append((bytes(data), transports[i].local_address))
            del genuine[:-2000]
            return orig_send[i](data, addr)
        return send

    for i, tr in enumerate(transports):
        tr.send = tap(i)
    forger = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def hook(h):
        tm = m.mission_time()
        if m.phase != Phase.FLY or not 6.0 < tm < 12.0 or len(genuine) < 1500:
            return
        for _ in range(10):
            data, src = genuine[rng.randrange(len(genuine) - 1000)]  # a copy from 1.5-5 s ago
            kind = rng.randrange(6)
            if kind == 0:
                data = data[:rng.randrange(1, len(data))]  # truncated
            elif kind == 1:
                b = bytearray(data)
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)  # one bit flipped
                data = bytes(b)
            elif kind == 2:  # a forged stamp from the leader's address, with a fresh seq
                forger.seq = rng.randrange(256)
                forger.srcSystem = rng.choice((1, 2, 3))
                t_ms = rng.choice((4_000_000_000, 0, int((h.swarm.t_s - 1.0) * 1000)))
                data = forger.local_position_ned_encode(t_ms, 9.0, 9.0, -9.0, 0, 0, 0).pack(forger)
                src = transports[forger.srcSystem - 1].local_address
            elif kind == 3:
                src = ("spoofer", 6)  # a genuine frame re-sent from elsewhere
            net._deliver(data, src, GCS)
            sent["n"] += 1

    pos = fly(h, 60.0, hook)
    h.close()
    assert sent["n"] > 10000
    assert m.phase == Phase.DONE and m.succeeded, (m.error, m.events[-5:])
    metrics, _ = report.write_outputs(m, tmp_path, plots=False)
    assert metrics["outcome"] == "COMPLETE" and not metrics["lost"]
    assert metrics["leader_tracking_rms_m"] < 0.01 and metrics["leader_tracking_max_m"] < 0.03
    assert metrics["formation_rms_m"] < 0.01 and metrics["formation_max_m"] < 0.05
    assert pair_distances(pos).min() > 0.5
    d = metrics["dropped"]
    assert d["duplicate"] > 0 and d["foreign_source"] > 0
    assert d["stamp_ahead"] > 0 and d["stamp_far"] > 0
    assert st.link.counters.dropped.total > 0
    assert not any("re-synchronised" in w for w in metrics["trust_warnings"])
    assert not any(h.armed())


@pytest.mark.timeout(60)
def test_foreign_disarm_and_mode_change_take_vehicles_out_and_the_rest_fly_on(tmp_path):
    """Another GCS disarms a follower in flight, then switches the leader to LAND: each is an interference
    event within two heartbeats, the vehicle leaves the formation (the leader by promotion), the remaining
    vehicle lands and disarms, and the outcome is INTERFERENCE, not COMPLETE."""
    spec = load("paper-s1-d1")
    h = harness.build(spec, personalities=["ardupilot", "ardupilot", "px4"])
    m = h.mission
    intruder = Sender(h.network, ("other-gcs", 1), 250, compid=190)
    state = {}

    def hook(h):
        tm = m.mission_time()
        if m.phase != Phase.FLY:
            return
        if tm > 8.0 and "disarm" not in state:
            victim = m.followers[0]
            state["disarm"] = (tm, victim.sysid)
            intruder.tr.send(intruder.frame(intruder.enc.command_long_encode(
                victim.sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)),
                ("veh", 18570 + victim.sysid - 1))
        if tm > 12.0 and "land" not in state:
            lead = m.leader
            state["land"] = (tm, lead.sysid)
            intruder.tr.send(intruder.frame(intruder.enc.command_long_encode(
                lead.sysid, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 9, 0, 0, 0, 0, 0)),
                ("veh", 18570 + lead.sysid - 1))

    fly(h, 60.0, hook)
    h.close()
    (t_dis, dis), (t_land, land) = state["disarm"], state["land"]
    found = {sid: (t, what) for t, sid, what in m.interference}
    assert set(found) == {dis, land}
    assert "disarmed" in found[dis][1] and found[dis][0] - t_dis <= 2.05
    # the leader in LAND is found by whichever comes first: its mode in a heartbeat (1.8 s after the command), or
    # its attitude departing from the commands (LAND levels it while the commands keep the path's tilt): 14-16
    # degrees held 0.5 s, found 1.4 s after the command with the filter off, and with it on since c65e054 (before,
    # the filter's commands kept the departure under the threshold): a race of two true findings
    assert ("mode LAND" in found[land][1] or "its attitude target not the GCS's" in found[land][1]), found
    assert found[land][0] - t_land <= 2.05
    assert m.promotions and m.promotions[0][1] == land
    assert m.phase == Phase.DONE and not m.succeeded
    metrics, _ = report.write_outputs(m, tmp_path, plots=False)
    assert metrics["outcome"] == "INTERFERENCE" and len(metrics["interference"]) == 2
    survivor = next(sid for sid in (1, 2, 3) if sid not in (dis, land))
    assert not h.armed()[survivor - 1] and h.swarm.fleet.state.pos_ned_m[survivor - 1, 2] > -0.05  # landed, disarmed


@pytest.mark.timeout(120)
def test_foreign_attitude_override_of_the_leader_is_noticed_and_a_follower_promoted(tmp_path):
    """Another sender streams SET_ATTITUDE_TARGET (25 deg of roll) to the leader for 2 s during the path: the
    leader's attitude departs from the commands and the target it reports is not the GCS's: it is taken out and switched to LAND (it lands
    and disarms), a follower is promoted and the formation flies on; outcome INTERFERENCE."""
    spec = load("paper-s1")
    h = harness.build(spec)
    intruder = Sender(h.network, ("intruder", 1), 250, compid=190)
    q_roll = [float(np.cos(np.radians(12.5))), float(np.sin(np.radians(12.5))), 0.0, 0.0]
    state = {}

    def hook(h):
        m = h.mission
        tm = m.mission_time()
        if m.phase == Phase.FLY and 14.0 <= tm < 16.0:
            state.setdefault("start", (tm, m.leader.sysid))
            sid = state["start"][1]
            intruder.tr.send(intruder.frame(intruder.enc.set_attitude_target_encode(
                int(h.swarm.t_s * 1000), sid, 1, 0b111, q_roll, 0, 0, 0, 0.5)), ("veh", 18570 + sid - 1))

    pos = fly(h, 90.0, hook)
    m = h.mission
    t0, victim = state["start"]
    assert [(sid, "attitude" in what) for _t, sid, what in m.interference] == [(victim, True)]
    assert m.interference[0][0] - t0 < 1.0  # measured 0.66 s: the attitude's 0.5 s persistence, its target foreign
    assert m.promotions and m.promotions[0][1] == victim
    assert m.phase == Phase.DONE and not m.succeeded and m.error is None
    metrics, _ = report.write_outputs(m, tmp_path, plots=False)
    assert metrics["outcome"] == "INTERFERENCE"
    assert all(not v.armed for v in h.swarm.vehicles)  # the victim landed by LAND, the others by the mission
    assert h.swarm.vehicles[victim - 1].mode == "LAND"
    others = [i for i in range(3) if i != victim - 1]
    assert pair_distances(pos[:, others]).min() > 0.5 and pair_distances(pos).min() > 0.5
    h.close()


@pytest.mark.timeout(120)
def test_a_second_sitl_with_the_same_sysid_is_reported_within_1_s_and_that_vehicle_landed(tmp_path):
    """A second swarm-sitl whose vehicle has sysid 3 starts sending to the GCS's port during the path: a warning
    on its first frame, a duplicate sysid on its second heartbeat; the GCS takes vehicle 3 out (LAND by its bound
    source: the vehicle it flew lands and disarms) and flies on with the others; outcome INTERFERENCE, and the
    disarm phase ends on the flown vehicles' own heartbeats (every one of them disarmed)."""
    from agents.personality import PERSONALITIES
    from agents.swarm import SwarmConfig, SwarmSitl, VehicleSpec
    spec = load("paper-s1-d1")
    h = harness.build(spec)
    state = {}

    def hook(h):
        m = h.mission
        if m.phase == Phase.FLY and m.mission_time() >= 8.0 and "dup" not in state:
            state["dup"] = SwarmSitl([VehicleSpec(3, PERSONALITIES["ardupilot"], h.network.endpoint(("dup", 1)))],
                                     config=SwarmConfig(control_hz=spec.control_hz, physics_hz=spec.physics_hz,
                                                        gcs_address=harness.GCS_ADDRESS),
                                     pos0_ned_m=np.array([[30.0, 30.0, 0.0]]))
            state["t0"] = m.mission_time()
        if "dup" in state:
            state["dup"].step()

    fly(h, 90.0, hook)
    m = h.mission
    warn = [e.t_s for e in m.events if "second source" in e.text and "dup:1" in e.text]
    assert warn and warn[0] - state["t0"] < 1.0
    assert [(sid, "two sources" in what) for _t, sid, what in m.interference] == [(3, True)]
    assert m.phase == Phase.DONE and not m.succeeded
    metrics, _ = report.write_outputs(m, tmp_path, plots=False)
    assert metrics["outcome"] == "INTERFERENCE" and "DUPLICATE SYSID" in " ".join(metrics["trust_warnings"])
    assert metrics["dropped"]["foreign_source"] > 0
    assert all(not v.armed for v in h.swarm.vehicles) and h.swarm.vehicles[2].mode == "LAND"
    assert "interference: vehicle 3" in report.summary_table(metrics)
    state["dup"].close()
    h.close()


@pytest.mark.timeout(20)
def test_console_status_shows_a_second_source_and_the_drop_counters():
    from gcs.console import Console

    net, clock, st = station_rig()
    v = Vehicle1(net, clock, st)
    v.run(0.5)
    lines: list[str] = []
    con = Console(st, out=lines.append)
    dup = Sender(net, ("dup", 3), 1)
    dup.heartbeat(armed=False)
    dup.lpn(v.t_ms, x=5.0)
    con.step()
    con.handle("status")
    text = "\n".join(lines)
    assert "dropped (untrusted): foreign_source 2" in text
    assert "second source link 0 dup:3" in text


@pytest.mark.network
@pytest.mark.timeout(120)
def test_a_second_swarm_sitl_on_the_gcs_port_over_udp(tmp_path, capsys, monkeypatch):
    """The issue's case: a second swarm-sitl process whose vehicle has sysid 3 sends to the same GCS port while
    paper-s1-d1 is flown at 5x over UDP: the run prints the warning and the duplicate, takes vehicle 3 out, ends
    INTERFERENCE with exit 1, and every vehicle it flew ends disarmed by its own heartbeat."""
    import json
    import subprocess
    import sys
    import threading

    from gcs.cli import main
    from link.transport import free_udp_port, free_udp_port_block
    from tests.test_gcs_e2e import ROOT, start_sitl
    from tests.processes import stop

    port = free_udp_port()
    sitl = start_sitl(tmp_path, "paper-s1-d1", port, 5.0, "ardupilot")
    second: list = []
    go = threading.Event()

    def start_second(m):
        if m.phase == Phase.FLY and m.mission_time() > 6.0 and not go.is_set():
            go.set()
            second.append(subprocess.Popen(
                [sys.executable, "-m", "agents.cli", "-n", "1", "--sysid-base", "3", "--gcs", f"127.0.0.1:{port}",
                 "--bind", "127.0.0.1", "--base-port", str(free_udp_port_block(1)), "--speedup", "5", "--quiet",
                 "--duration", "120"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))

    import gcs.cli as cli

    orig_fly = cli.fly
    def fly(station, mission, on_step=None, **kw):
        def both(m):
            start_second(m)
            if on_step is not None:
                on_step(m)
        return orig_fly(station, mission, on_step=both, **kw)

    monkeypatch.setattr(cli, "fly", fly)
    try:
        code = main(["run", "paper-s1-d1", "--out", str(tmp_path / "run"), "--connect", f"udpin:127.0.0.1:{port}",
                     "--no-plots"])
    finally:
        stop(sitl)
        for p in second:
            stop(p)
    out = capsys.readouterr().out
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert code == 1 and m["outcome"] == "INTERFERENCE", out[-3000:]
    assert "warning: frames for it from a second source" in out and "DUPLICATE SYSID" in out
    assert [i["sysid"] for i in m["interference"]] == [3] and "two sources" in m["interference"][0]["what"]
    assert "INTERFERENCE" in out and "interference: vehicle 3" in out
    assert m["end_state"] == {"1": "disarmed", "2": "disarmed", "3": "disarmed"}


@pytest.mark.timeout(30)
def test_a_duplicate_sysid_before_take_off_stops_the_mission_with_one_line():
    h = harness.build(load("paper-s1-d1"))
    m = h.mission
    twin = Sender(h.network, ("twin", 2), 2)
    state = {"next": 0.5}

    def hook(h):
        if h.swarm.t_s >= state["next"]:  # a second simulator's vehicle 2, heartbeating at 1 Hz
            state["next"] += 1.0
            twin.heartbeat()

    fly(h, 30.0, hook)
    h.close()
    assert m.finished and not m.succeeded
    assert m.error.startswith("two sources for sysid 2") and "before take-off" in m.error and "\n" not in m.error
    assert not any(h.armed())
