"""Issue 11, section 2, at the vehicles: 100,000 hostile datagrams at the three vehicles of a flight (the real
firmware, ArduPilot and PX4 personalities, and the real GCS in the deterministic harness), and a flood of
100,000 source addresses at one vehicle's MAVLink edge.  Setpoints with NaN, inf, non-unit (zero, huge)
quaternions, absurd body rates, bad type masks and unknown frames, commands and parameters with NaN/inf: each
refused and counted by its reason, exactly; the flight as a clean one; telemetry never stalls (its period in
simulated time within 2x of nominal); the peer and parser tables bounded (exact sizes, and RSS)."""
from __future__ import annotations

import math
import random

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents.decode import MAX_BODY_RATE_RAD_S
from agents.mavlink_endpoint import MAX_PARSERS, MAX_PEERS, MavlinkEndpoint
from gcs import report
from link.transport import MemoryNetwork
from scenarios.spec import load
from tests import harness
from tests.fuzz_frames import KINDS, FrameSource, HostileStream, rss_bytes

ATTACKER = ("attacker", 7777)
N_HOSTILE = 100_000
NAN, INF = math.nan, math.inf

# valid frames a vehicle answers or ignores without changing what it flies (the bases of the mutations)
HARMLESS = [
    lambda r, e: e.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0),
    lambda r, e: e.timesync_encode(0, r.randrange(2**62)),
    lambda r, e: e.timesync_encode(r.randrange(1, 2**62), r.randrange(2**62)),
    lambda r, e: e.param_request_read_encode(0, 0, b"ANGLE_MAX", -1),
    lambda r, e: e.command_long_encode(0, 0, mavlink.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0),
    lambda r, e: e.mission_request_list_encode(0, 0),
    lambda r, e: e.command_ack_encode(r.randrange(65536), r.randrange(256)),
    lambda r, e: e.attitude_encode(0, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0),
]


def _unit_q(r):
    v = np.array([r.gauss(0, 1) for _ in range(4)])
    return list(v / np.linalg.norm(v))


# (reason the vehicle must count, builder): valid frames addressed to the vehicle (target 0: every vehicle)
REFUSALS = [
    ("nonfinite", lambda r, e: e.set_attitude_target_encode(0, 0, 0, 0b111, [r.choice((NAN, INF)), 0, 0, 0], 0, 0, 0,
                                                            0.5)),
    ("nonfinite", lambda r, e: e.set_attitude_target_encode(0, 0, 0, 0, [1, 0, 0, 0], 0, -INF, NAN, 0.5)),
    ("nonfinite", lambda r, e: e.set_attitude_target_encode(0, 0, 0, 0b111, [1, 0, 0, 0], 0, 0, 0,
                                                            r.choice((NAN, INF, -INF)))),
    ("bad_quaternion", lambda r, e: e.set_attitude_target_encode(
        0, 0, 0, r.choice((0, 0b111)), r.choice(([0, 0, 0, 0], [1e20, 0, 0, 0], [3e38, 3e38, 0, 0], [0.5, 0.5, 0, 0],
                                                  [1.01, 0, 0, 0])), 0, 0, 0, 0.5)),
    ("absurd_rate", lambda r, e: e.set_attitude_target_encode(0, 0, 0, 0, _unit_q(r),
                                                              r.choice((1e6, -3e38, 2 * MAX_BODY_RATE_RAD_S)), 0, 0,
                                                              0.5)),
    ("bad_mask", lambda r, e: e.set_attitude_target_encode(0, 0, 0, 0b1000_0111, [1, 0, 0, 0], 0, 0, 0, 0.5)),
    ("nonfinite", lambda r, e: e.set_position_target_local_ned_encode(
        0, 0, 0, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000, r.choice((NAN, INF)), 0, -1, 0, 0, 0, 0, 0, 0, 0, 0)),
    ("bad_mask", lambda r, e: e.set_position_target_local_ned_encode(
        0, 0, 0, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111111, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0)),
    ("bad_frame", lambda r, e: e.set_position_target_local_ned_encode(
        0, 0, 0, r.choice((0, 6, 99)), 0b110111111000, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0)),
    ("refused", lambda r, e: e.command_long_encode(0, 0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                   r.choice((NAN, INF, 2.0, -1.0)), 21196, 0, 0, 0, 0, 0)),
    ("refused", lambda r, e: e.command_long_encode(0, 0, mavlink.MAV_CMD_DO_SET_MODE, 0, NAN, r.choice((NAN, INF)),
                                                   0, 0, 0, 0, 0)),
    ("refused", lambda r, e: e.command_int_encode(0, 0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, NAN, INF, 0,
                                                  0, 0, 0, 0)),
    ("refused", lambda r, e: e.param_set_encode(0, 0, b"ANGLE_MAX", r.choice((NAN, INF, -INF)),
                                                mavlink.MAV_PARAM_TYPE_REAL32)),
    ("refused", lambda r, e: e.param_set_encode(0, 0, r.randbytes(8).hex().upper().encode()[:16], 1.0,
                                                mavlink.MAV_PARAM_TYPE_REAL32)),
    ("not_for_us", lambda r, e: e.command_long_encode(77, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0,
                                                      0, 0, 0)),
    ("not_for_us", lambda r, e: e.set_attitude_target_encode(0, r.randrange(4, 250), 1, 0b111, [0.7, 0.7, 0, 0], 0,
                                                             0, 0, 1.0)),
]


class VehicleAttack:
    """Hostile datagrams at every vehicle's address: the mutations of `tests.fuzz_frames` built on harmless frames,
    and every refusal of REFUSALS (with spoofed source sysids and compids: a GCS's, a vehicle's, any)."""

    def __init__(self, net: MemoryNetwork, vehicles: list[tuple], seed: int) -> None:
        self.net, self.vehicles = net, vehicles
        self.rng = random.Random(seed + 1)
        self.harmless = FrameSource(HARMLESS)
        self.refusals = [FrameSource([b]) for _, b in REFUSALS]
        srcs = (255, 250, 245, 1, 2, 3, 0)
        self.stream = HostileStream(
            seed, valid=lambda r: self.harmless.frame(r, r.choice(srcs), r.choice((190, 1, 0)), v1=r.random() < 0.3),
            hostile=self._refusal)
        self.attacker = net.endpoint(ATTACKER)
        self.by_kind = dict.fromkeys(KINDS, 0)
        self.expected = [dict() for _ in vehicles]  # per vehicle: reason -> refusals sent
        self._last_reason = None
        self.sent = 0

    def _refusal(self, r) -> bytes:
        k = r.randrange(len(REFUSALS))
        self._last_reason = REFUSALS[k][0]
        return self.refusals[k].frame(r, r.choice((255, 250, 1, 2, 3, 0)), r.choice((190, 1, 0, r.randrange(256))),
                                      v1=r.random() < 0.2)

    def send(self, n: int) -> None:
        for _ in range(n):
            i = self.rng.randrange(len(self.vehicles))
            kind, data = self.stream.next()
            if kind == "hostile_values":
                e = self.expected[i]
                e[self._last_reason] = e.get(self._last_reason, 0) + 1
            self.net._deliver(data, ATTACKER, self.vehicles[i])
            self.by_kind[kind] += 1
            self.sent += 1
        self.attacker.receive(1 << 20)  # the vehicles' answers to the attacker: discarded


def _counters(h):
    return [v.ep.counters for v in h.swarm.vehicles]


@pytest.mark.timeout(240)
def test_100000_hostile_datagrams_at_flying_vehicles_are_refused_by_reason_and_change_nothing(tmp_path):
    spec = load("paper-s1-d1")
    h = harness.build(spec, personalities=["ardupilot", "px4", "ardupilot"])
    m, st = h.mission, h.station
    addrs = [("veh", 18570 + i) for i in range(spec.n_vehicles)]
    attack = VehicleAttack(h.network, addrs, seed=21)
    delivered = [0] * len(addrs)
    deliver = h.network._deliver

    def counting_deliver(data, src, dst):
        if dst in addrs:
            delivered[addrs.index(dst)] += 1
        return deliver(data, src, dst)
    h.network._deliver = counting_deliver

    base = None
    per_step = None
    owed = 0.0
    heard: dict[int, list[float]] = {1 + i: [] for i in range(spec.n_vehicles)}  # LOCAL_POSITION_NED stamps, s
    fly = []
    for k in range(int(60.0 * h.swarm.config.control_hz)):
        h.swarm.step()
        h.clock.t = h.swarm.t_s
        if m.phase.name == "FLY":
            fly.append(h.swarm.t_s)
            if base is None:  # the counters as the path starts
                base = [dict(vars(c), refused_by=dict(c.refused_by)) for c in _counters(h)]
                delivered = [0] * len(addrs)
                per_step = 1.1 * N_HOSTILE / (m.t_end_s * h.swarm.config.control_hz)
            if attack.sent < N_HOSTILE:
                owed += per_step
                n = min(int(owed), N_HOSTILE - attack.sent)
                owed -= n
                attack.send(n)
        m.step(st.poll())
        for v in m.participants:
            t = st.fleet.pos_t_s[v.slot] + (v.clock_offset_s or 0.0)
            if (fly and m.phase.name == "FLY" and h.swarm.t_s > fly[0] + 1.0
                    and (not heard[v.sysid] or heard[v.sysid][-1] != t)):
                heard[v.sysid].append(t)
        if m.finished:
            break
    assert attack.sent == N_HOSTILE and all(n > 300 for n in attack.by_kind.values()), attack.by_kind
    assert m.finished and m.succeeded, (m.error, m.events[-5:])
    metrics, _ = report.write_outputs(m, tmp_path, plots=False)
    counters = _counters(h)
    h.close()

    # no crash, the flight as a clean one (paper-s1-d1's thresholds of tests/test_harness_inmemory.py)
    assert metrics["outcome"] == "COMPLETE" and not metrics["lost"]
    assert metrics["leader_tracking_rms_m"] < 0.02 and metrics["formation_rms_m"] < 0.02
    assert metrics["formation_max_m"] < 0.10
    for i, c in enumerate(counters):
        b = base[i]
        d = {k: getattr(c, k) - b[k] for k in b if k != "refused_by"}
        # every datagram counted: each arrived, and each left at least one count (a fault or a valid frame)
        assert d["rx_datagrams"] == delivered[i]
        faults = sum(d[k] for k in ("bad_crc", "bad_prefix", "bad_truncated", "bad_unknown_id", "bad_other",
                                    "bad_empty", "bad_oversize"))
        assert faults + d["rx_messages"] >= d["rx_datagrams"]
        assert d["bad_empty"] > 50 and d["bad_oversize"] > 50 and d["bad_crc"] > 1000 and d["bad_unknown_id"] > 1000
        # every crafted refusal refused, by its reason, exactly (and nothing genuine refused)
        want = attack.expected[i]
        got = {r: c.refused_by[r] - b["refused_by"].get(r, 0) for r in set(c.refused_by) | set(want)}
        not_for_us = want.pop("not_for_us", 0)
        got_nfu = d["not_for_us"]
        assert {r: n for r, n in got.items() if n} == want, (i, got, want)
        assert got_nfu == not_for_us
        assert d["refused"] == sum(want.values()) and d["handler_errors"] == 0
        assert d["ignored"] > 100  # valid frames of types the firmware does not act on, counted
    # no stall: each vehicle's LOCAL_POSITION_NED period, in its own simulated time, within 2x the nominal 20 ms
    for sysid, ts in heard.items():
        gaps = np.diff(ts)
        assert gaps.size > 500 and gaps.max() <= 2 * 0.02 + 1e-6, (sysid, gaps.max())


@pytest.mark.timeout(120)
def test_a_flood_of_100000_source_addresses_at_a_vehicle_keeps_its_peers_and_parsers_bounded():
    """Every address sends one valid frame (a TIMESYNC request: answered to every peer) or a truncated one: the
    vehicle keeps at most MAX_PEERS peers besides its GCS (the least recently heard evicted, counted exactly),
    MAX_PARSERS parsers, sends each tick's telemetry to at most MAX_PEERS + 1 addresses, and its RSS grows by
    less than 20 MB."""
    net = MemoryNetwork()
    gcs = net.endpoint(("gcs", 14550))
    ep = MavlinkEndpoint(net.endpoint(("veh", 1)), 1, gcs_address=("gcs", 14550))
    enc = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    ts = bytes(enc.timesync_encode(0, 1).pack(enc))
    n = 100_000
    rss0 = rss_bytes()
    t = 0.0
    sent_to = set()
    for i in range(n):
        net._deliver(ts if i % 2 == 0 else ts[:-3], ("flood", i), ("veh", 1))
        if i % 500 == 499:
            t += 0.005
            for msg, _addr in ep.receive(t, max_datagrams=1000):
                ep.send(mavlink.MAVLink_timesync_message(1, msg.ts1))
            dests = ep.destinations(t)
            assert len(dests) <= MAX_PEERS + 1
            sent_to.update(dests)
            ep.flush(t)
            gcs.receive(1 << 20)
    c = ep.counters
    assert c.rx_datagrams == n and c.rx_messages == n // 2 and c.bad_truncated == n // 2
    assert len(ep.peers) == MAX_PEERS and ep.peers.evicted == n // 2 - MAX_PEERS
    assert len(ep._parsers) == MAX_PARSERS and ep._parsers.evicted == n - MAX_PARSERS
    grown = rss_bytes() - rss0
    ep.close()
    assert grown < 20e6, f"RSS grew by {grown / 1e6:.0f} MB"
