"""Issue 11, section 2, at the ground station: 100,000 hostile datagrams during a flight (the real firmware and
the real GCS in the deterministic harness), the decoders under hypothesis, and a flood of 100,000 source
addresses.  Every datagram and every frame is accounted for (`Station.accounting`), no hostile value reaches
the controller's arrays, no phantom vehicle is commanded, the command period stays within 2x of nominal in
simulated time, and the per-source tables stay bounded (exact sizes, and RSS)."""
from __future__ import annotations

import random

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings, strategies as st_
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs import report
from gcs.fleet import MAX_ACKS, MAX_OTHER_SOURCES, MAX_PARAMS
from gcs.link import DATAGRAM_FAULTS, MAX_LEARNED_PEERS, GcsLink, decode_datagram
from gcs.station import Station
from link.transport import MemoryNetwork
from scenarios.spec import load
from tests import harness
from tests.fuzz_attacks import GCS_ATTACKER, VEHICLE_MESSAGES, GcsAttack, Pace
from tests.fuzz_frames import FrameSource, rss_bytes
from tests.clock import SimClock

GCS = harness.GCS_ADDRESS
ATTACKER = GCS_ATTACKER
N_HOSTILE = 100_000


@pytest.mark.timeout(240)
def test_100000_hostile_datagrams_at_the_gcs_in_flight_are_all_counted_and_change_nothing(tmp_path):
    spec = load("paper-s1-d1")
    h = harness.build(spec)
    st, m = h.station, h.mission
    genuine = {1 + i: ("veh", 18570 + i) for i in range(spec.n_vehicles)}
    attack = GcsAttack(h.network, genuine, seed=11)

    delivered = {"n": 0}  # every datagram delivered to the GCS (genuine, its own broadcasts, hostile)
    deliver = h.network._deliver

    def counting_deliver(data, src, dst):
        delivered["n"] += dst == GCS
        return deliver(data, src, dst)
    h.network._deliver = counting_deliver

    wrongly_accepted = []
    phantom_frames = {"n": 0}
    handle = st.fleet.handle

    def watched_handle(msg, source=None):
        v = handle(msg, source)
        if v is not None and (bytes(msg.get_msgbuf()) in attack.forged
                              or (source[1] == ATTACKER and v.sysid in genuine)):
            wrongly_accepted.append(msg)
        phantom_frames["n"] += v is not None and v.sysid not in genuine
        return v
    st.fleet.handle = watched_handle

    sent_to: list[tuple[float, int, int, int]] = []  # (sim time, route target, frame's target_system, msg id)
    send = st.link.send

    def watched_send(msg, target_sysid=0):
        sent_to.append((h.swarm.t_s, target_sysid, getattr(msg, "target_system", 0), msg.get_msgId()))
        return send(msg, target_sysid)
    st.link.send = watched_send

    before, own0 = st.accounting(), st.fleet.own_frames
    pace = Pace(N_HOSTILE)
    bad_state, fly = [], []
    for k in range(int(60.0 * h.swarm.config.control_hz)):
        h.swarm.step()
        h.clock.t = h.swarm.t_s
        if m.phase.name == "FLY":
            fly.append(h.swarm.t_s)
            attack.send(pace.due(m, h.swarm.config.control_hz))
        m.step(st.poll())
        slots = [v.slot for v in m.participants]
        if slots:
            f = st.fleet
            heard = np.isfinite(f.pos_t_s[slots])
            q = f.q_wxyz[slots][np.isfinite(f.att_t_s[slots])]
            if not (np.all(np.isfinite(f.pos_ned_m[slots][heard])) and np.all(np.isfinite(f.vel_ned_m_s[slots][heard]))
                    and np.all(np.abs(np.linalg.norm(q, axis=1) - 1.0) < 1e-3)):
                bad_state.append(h.swarm.t_s)
        if m.finished:
            break
    st.poll()  # the last datagrams
    assert attack.sent == N_HOSTILE and all(n > 300 for n in attack.by_kind.values()), attack.by_kind
    assert m.finished and m.succeeded, (m.error, m.events[-5:])
    metrics, _ = report.write_outputs(m, tmp_path, plots=False)
    h.close()

    # no crash, the flight as a clean one (paper-s1-d1's thresholds of tests/test_harness_inmemory.py)
    assert metrics["outcome"] == "COMPLETE" and not metrics["lost"]
    assert metrics["leader_tracking_rms_m"] < 0.02 and metrics["formation_rms_m"] < 0.02
    assert metrics["formation_max_m"] < 0.10
    # nothing hostile reached the controller's arrays; nothing forged from a vehicle's address, and nothing for a
    # genuine sysid from the attacker's, was believed
    assert not bad_state and not wrongly_accepted
    # every datagram and every frame accounted for, exactly
    a = {k: v - before[k] for k, v in st.accounting().items()}
    assert a["datagrams"] == delivered["n"]
    assert a["datagrams"] == a["clean_datagrams"] + a["datagram_faults"]
    assert a["frames"] == a["accepted"] + a["frame_drops"]
    # genuine traffic has no fault and no drop but the GCS's own looped-back broadcasts (the golden flights drop
    # nothing), so the faults are hostile datagrams, and each hostile frame decoded is dropped by a reason or
    # accepted for a phantom
    hostile_frames = a["frame_drops"] - (st.fleet.own_frames - own0) + phantom_frames["n"]
    hostile_clean = N_HOSTILE - a["datagram_faults"]
    assert 0 < hostile_clean <= hostile_frames <= 2 * hostile_clean
    d = st.dropped()
    assert set(d) - {"duplicate", "wrong_key"} <= set(DATAGRAM_FAULTS) | {
        "foreign_source", "stamp_far", "stamp_backwards", "stamp_ahead", "nonfinite", "bad_quaternion",
        "out_of_range", "not_a_vehicle", "unknown_sysid"}
    for reason in ("empty", "oversize", "garbage", "truncated", "crc", "unknown_id", "foreign_source", "nonfinite",
                   "bad_quaternion", "not_a_vehicle", "unknown_sysid"):
        assert d.get(reason, 0) > 100, (reason, d)
    # no phantom vehicle flown: phantoms were discovered, but every targeted frame went to a genuine vehicle
    phantoms = [v.sysid for v in st.fleet.by_slot if v.sysid not in genuine]
    assert phantoms and phantom_frames["n"] > 0
    assert {t for _, t, _, _ in sent_to if t} <= set(genuine)
    assert {ts for _, _, ts, _ in sent_to} <= set(genuine) | {0}
    # no stall: each vehicle's SET_ATTITUDE_TARGET period in simulated time within 2x the nominal 20 ms
    for sysid in genuine:
        t = np.array([ts for ts, tgt, _, mid in sent_to if tgt == sysid
                      and mid == mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET])
        gaps = np.diff(t[(t > fly[0] + 1.0) & (t < fly[-1] - 1.0)])
        assert gaps.size > 500 and gaps.max() <= 2 * 0.02 + 1e-9, (sysid, gaps.max())


# ---- the decoders under hypothesis (derandomized: the same examples every run) ---------------------------------
def _station():
    net = MemoryNetwork()
    clock = SimClock()
    clock.t = 100.0
    return net, clock, Station(GcsLink.open([f"mem:{GCS[0]}:{GCS[1]}"], network=net), wall_clock=clock)


_VALID = FrameSource(VEHICLE_MESSAGES)


@st_.composite
def _datagrams(draw):
    """Arbitrary bytes, or valid frames (any sysid, either version) cut, flipped, joined and padded."""
    if draw(st_.booleans()):
        return draw(st_.binary(max_size=400))
    rng = random.Random(draw(st_.integers(0, 2**32 - 1)))
    frames = [_VALID.frame(rng, draw(st_.integers(0, 255)), draw(st_.integers(0, 255)), v1=draw(st_.booleans()))
              for _ in range(draw(st_.integers(1, 3)))]
    data = bytearray(draw(st_.binary(max_size=8)).join(frames))
    for _ in range(draw(st_.integers(0, 3))):
        data[draw(st_.integers(0, len(data) - 1))] ^= 1 << draw(st_.integers(0, 7))
    cut = draw(st_.integers(0, 3))
    return bytes(data[:len(data) - cut] if cut < len(data) else data)


@pytest.mark.timeout(120)
@settings(max_examples=400, derandomize=True, deadline=None, suppress_health_check=list(HealthCheck))
@given(st_.lists(_datagrams(), min_size=1, max_size=8))
def test_any_datagrams_decode_without_raising_and_every_one_is_accounted_for(datagrams):
    net, clock, st = _station()
    src = net.endpoint(("any", 1))
    for data in datagrams:
        src.send(data, GCS)
    st.poll()
    a = st.accounting()
    assert a["datagrams"] == len(datagrams) == a["clean_datagrams"] + a["datagram_faults"]
    assert a["frames"] == a["accepted"] + a["frame_drops"]
    for data in datagrams:  # the decoder alone: clean frames or one fault, never both, never a raise
        msgs, fault = decode_datagram(st.link._datagram_parser, data)
        assert (fault is None) or (not msgs and fault in DATAGRAM_FAULTS)
        if fault is None:
            assert b"".join(bytes(m.get_msgbuf()) for m in msgs) == data  # clean: nothing left over, nothing skipped
    f = st.fleet
    for v in f.by_slot:  # nothing non-finite in the arrays the controller reads
        s = v.slot
        assert not np.isfinite(f.pos_t_s[s]) or np.all(np.isfinite(f.pos_ned_m[s]))
        assert not np.isfinite(f.att_t_s[s]) or abs(np.linalg.norm(f.q_wxyz[s]) - 1.0) < 1e-3
    st.close()


_HOT_VALID = FrameSource(VEHICLE_MESSAGES[:5] + [VEHICLE_MESSAGES[11]] + [
    lambda r, e: e.servo_output_raw_encode(r.randrange(2**32), r.randrange(256), *[r.randrange(65536) for _ in range(8)]),
    lambda r, e: e.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4),
    VEHICLE_MESSAGES[6], VEHICLE_MESSAGES[12], VEHICLE_MESSAGES[13]])
"""gcs.link.HOT_MESSAGES (HEARTBEAT, LOCAL_POSITION_NED, ATTITUDE_QUATERNION, ATTITUDE, ATTITUDE_TARGET,
GLOBAL_POSITION_INT, SERVO_OUTPUT_RAW) and three others (COMMAND_ACK, EXTENDED_SYS_STATE, SYSTEM_TIME) that share
a datagram with them (pymavlink's part of the batch)."""


@st_.composite
def _hot_datagram(draw):
    """A datagram of the batch decoder's hot frames and others beside them (_HOT_VALID; vehicles 1-3 mostly,
    hostile values), whole, or flipped, cut, or joined to other bytes."""
    rng = random.Random(draw(st_.integers(0, 2**32 - 1)))
    frames = [_HOT_VALID.frame(rng, draw(st_.sampled_from((1, 2, 3, 3, 255, 7))), draw(st_.sampled_from((1, 1, 0))))
              for _ in range(draw(st_.integers(1, 4)))]
    data = bytearray(b"".join(frames))
    if draw(st_.integers(0, 5)) == 0:
        data[draw(st_.integers(0, len(data) - 1))] ^= 1 << draw(st_.integers(0, 7))
    if draw(st_.integers(0, 7)) == 0:
        data = data[:-draw(st_.integers(1, 3))]
    if draw(st_.integers(0, 7)) == 0:
        data += draw(_datagrams())
    return bytes(data)


_OVERSIZE_HOT = b"".join(bytes(_HOT_VALID.enc.local_position_ned_encode(k, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0)
                                .pack(_HOT_VALID.enc)) for k in range(1, 700))  # whole hot frames, over 16 KiB


@pytest.mark.timeout(120)
@settings(max_examples=150, derandomize=True, deadline=None, suppress_health_check=list(HealthCheck))
@given(st_.lists(st_.one_of(_hot_datagram(), _hot_datagram(), _datagrams()), min_size=1, max_size=60))
@example([_OVERSIZE_HOT[:len(_OVERSIZE_HOT) // 2], _OVERSIZE_HOT])
def test_the_batch_decode_and_pymavlink_make_the_same_frames_counts_drops_fleet_and_tlog(datagrams):
    """A poll's datagrams decoded in one batch (gcs.link.decode_batch, forced on at any count) and by pymavlink
    one by one: the same frames to the fleet (class, every attribute, header, bytes), the same accounting and
    drops by reason, the same fleet arrays and the same tlog records."""
    from gcs.link import TlogWriter

    seen, state = [], []
    for batch_min in (1, None):
        net, clock, st = _station()
        st.link.batch_min_datagrams = batch_min
        st.link.tlog = tlog = TlogWriter("unused", wall_clock=clock, deferred=True)
        got = []
        st.on_message.append(lambda m: got.append((type(m), {k: v for k, v in vars(m).items() if k != "_header"},
                                                    vars(m.get_header()))))
        src = net.endpoint(("veh", 1))
        for data in datagrams:
            src.send(data, GCS)
        st.poll()
        f = st.fleet
        seen.append(got)
        state.append((st.accounting(), st.dropped(), bytes(tlog._buf), f.t_s,
                      [np.nan_to_num(a, nan=7e77).tobytes() for a in (f.pos_ned_m, f.vel_ned_m_s, f.q_wxyz,
                                                                       f.omega_frd_rad_s, f.pwm_us, f.pos_t_s)]))
        st.close()
    assert seen[0] == seen[1]
    assert state[0] == state[1]


# ---- floods: memory stays bounded -----------------------------------------------------------------------------
@pytest.mark.timeout(120)
def test_a_flood_of_100000_source_addresses_and_every_sysid_keeps_the_gcs_tables_bounded():
    """100,000 distinct source addresses, each sending a vehicle HEARTBEAT of one of 250 sysids (so every sysid
    gets 400 second sources); then one vehicle floods 20,000 parameter names and 65,536 command
    acknowledgements.  Every table stops at its limit (evictions counted exactly), and so do the trust warnings;
    RSS grows by less than 20 MB (measured here: 7 MB; with the tables' limits lifted, the address flood alone
    grew it by 35 MB)."""
    net, clock, st = _station()
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    n = 100_000
    rss0 = rss_bytes()
    hb = [None] * 256
    for sysid in range(1, 251):
        enc.srcSystem = sysid
        hb[sysid] = bytes(enc.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                               0, 0, mavlink.MAV_STATE_ACTIVE).pack(enc))
    for i in range(n):
        net._deliver(hb[1 + i % 250], ("flood", i), GCS)
        if i % 1000 == 999:
            clock.t += 0.01
            st.drain()
    st.drain()
    f, link = st.fleet, st.link
    assert len(f.vehicles) == 250  # one per sysid: the first source of each is its binding
    peers = link.channels[0].learned_peers
    assert len(peers) == MAX_LEARNED_PEERS and peers.evicted == n - MAX_LEARNED_PEERS
    # one window per (address, sysid, compid) of an accepted frame: the 250 bound sources only, the others'
    # frames dropped as foreign before any window is made
    assert len(link._seqs) == 250 and len(link._parsers) == 0
    assert all(len(v.other_sources) == MAX_OTHER_SOURCES for v in f.by_slot)
    assert sum(v.other_sources.evicted for v in f.by_slot) == n - 250 - 250 * MAX_OTHER_SOURCES
    assert f.dropped["foreign_source"] == n - 250
    # one bound vehicle floods parameter names and acknowledgements of every command id
    v1 = f.vehicles[1]
    src = v1.source[1]
    enc.srcSystem = 1
    n_params = 20_000
    for i in range(65536):
        enc.seq = i % 256
        frames = enc.command_ack_encode(i, 0).pack(enc)
        if i < n_params:
            frames += enc.param_value_encode(f"P{i:014d}".encode(), 1.0, 9, 65535, i).pack(enc)
        net._deliver(frames, src, GCS)
        if i % 1000 == 999:
            st.drain()
    st.drain()
    t = f.table_report()
    assert len(v1.params) == MAX_PARAMS and v1.params.evicted == n_params - MAX_PARAMS
    assert len(v1.acks) == MAX_ACKS and v1.acks.evicted == 65536 - MAX_ACKS
    assert t["params"]["evicted"] == n_params - MAX_PARAMS and t["vehicles"]["size"] == 250
    # vehicle 1's address, long evicted as the least recently heard, came back: one eviction more
    assert link.table_report()["peers_0"] == {"size": MAX_LEARNED_PEERS, "limit": MAX_LEARNED_PEERS,
                                              "evicted": n - MAX_LEARNED_PEERS + 1}
    grown = rss_bytes() - rss0
    st.close()
    assert len(f.warnings) == 250 * (MAX_OTHER_SOURCES + 1)  # each vehicle: 16 second sources, then one line
    assert grown < 20e6, f"RSS grew by {grown / 1e6:.0f} MB"
