"""Issue 11, section 2, at the vehicles: 100,000 hostile datagrams at the three vehicles of a flight (the real
firmware, ArduPilot and PX4 personalities, and the real GCS in the deterministic harness), and a flood of
100,000 source addresses at one vehicle's MAVLink edge.  Setpoints with NaN, inf, non-unit (zero, huge)
quaternions, absurd body rates, bad type masks and unknown frames, commands and parameters with NaN/inf: each
refused and counted by its reason, exactly, and every valid frame counted once more (acted on or dropped, by
why); the flight as a clean one; telemetry never stalls (its period in
simulated time within 2x of nominal); the peer and parser tables bounded (exact sizes, and RSS)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents.mavlink_endpoint import MAX_PARSERS, MAX_PEERS, MavlinkEndpoint
from gcs import report
from link.transport import MemoryNetwork
from scenarios.spec import load
from tests import harness
from tests.fuzz_attacks import Pace, VehicleAttack
from tests.fuzz_frames import rss_bytes

N_HOSTILE = 100_000


def _counters(h):
    return [v.endpoint.counters for v in h.swarm.vehicles]


def _snapshot(c) -> dict:
    """A vehicle's link counters as they are now (the counts by reason as plain dicts)."""
    return {**{f.name: getattr(c, f.name) for f in dataclasses.fields(c)}, "bad": c.bad.as_dict(),
            "refused": c.refused.as_dict()}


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
    pace = Pace(N_HOSTILE)
    heard: dict[int, list[float]] = {1 + i: [] for i in range(spec.n_vehicles)}  # LOCAL_POSITION_NED stamps, s
    fly = []
    for k in range(int(60.0 * h.swarm.config.control_hz)):
        h.swarm.step()
        h.clock.t = h.swarm.t_s
        if m.phase.name == "FLY":
            fly.append(h.swarm.t_s)
            if base is None:  # the counters as the path starts
                base = [_snapshot(c) for c in _counters(h)]
                delivered = [0] * len(addrs)
            attack.send(pace.due(m, h.swarm.config.control_hz))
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
        now = _snapshot(c)
        d = {k: now[k] - b[k] for k in b if k not in ("bad", "refused")}
        bad = {r: n - b["bad"][r] for r, n in now["bad"].items()}
        # every datagram counted: each arrived, and each left at least one count (a fault or a valid frame)
        assert d["rx_datagrams"] == delivered[i]
        assert sum(bad.values()) + d["rx_messages"] >= d["rx_datagrams"]
        assert bad["empty"] > 50 and bad["oversize"] > 50 and bad["crc"] > 1000 and bad["unknown_id"] > 1000
        # every crafted refusal refused, by its reason, exactly (and nothing genuine refused)
        want = attack.expected[i]
        got = {r: n - b["refused"][r] for r, n in now["refused"].items()}
        not_for_us = want.pop("not_for_us", 0)
        got_nfu = d["not_for_us"]
        assert {r: n for r, n in got.items() if n} == want, (i, got, want)
        assert got_nfu == not_for_us
        assert sum(got.values()) == sum(want.values()) and d["handler_errors"] == 0
        assert d["ignored"] > 100  # valid frames of types the firmware does not act on, counted
        # every valid frame (genuine and hostile) counted once more, exactly
        decode_refused = sum(got.get(r, 0) for r in ("nonfinite", "bad_quaternion", "absurd_rate", "bad_mask",
                                                      "bad_frame"))
        assert d["rx_messages"] == (d["signing_rejected"] + d["heartbeats"] + d["ignored"] + d["not_for_us"]
                                    + decode_refused + d["dispatched"]), (i, d)
    # no stall: each vehicle's LOCAL_POSITION_NED period, in its own simulated time, within 2x the nominal 20 ms
    for sysid, ts in heard.items():
        gaps = np.diff(ts)
        assert gaps.size > 500 and gaps.max() <= 2 * 0.02 + 1e-6, (sysid, gaps.max())


@pytest.mark.timeout(120)
def test_a_flood_of_100000_source_addresses_at_a_vehicle_keeps_its_peers_and_parsers_bounded():
    """Every address sends one valid frame (a TIMESYNC request, answered to every peer, each from another sysid
    and compid) or a truncated one: the vehicle keeps at most MAX_PEERS peers besides its GCS (the least recently
    heard evicted, counted exactly) and MAX_PARSERS parsers, sends each tick's telemetry to at most MAX_PEERS + 1
    addresses, its GCS among them every tick, and its RSS grows by less than 20 MB (it keeps no state per sysid)."""
    net = MemoryNetwork()
    gcs = net.endpoint(("gcs", 14550))
    ep = MavlinkEndpoint(net.endpoint(("veh", 1)), 1, gcs_address=("gcs", 14550))
    enc = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    n = 100_000
    rss0 = rss_bytes()
    t = 0.0
    for i in range(n):
        enc.srcSystem, enc.srcComponent = 1 + i % 255, (i // 255) % 256
        ts = bytes(enc.timesync_encode(0, i).pack(enc))
        net._deliver(ts if i % 2 == 0 else ts[:-3], ("flood", i), ("veh", 1))
        if i % 500 == 499:
            t += 0.005
            for msg, _addr in ep.receive(t, max_datagrams=1000):
                ep.send(mavlink.MAVLink_timesync_message(1, msg.ts1))
            dests = ep.destinations(t)
            assert len(dests) <= MAX_PEERS + 1 and ("gcs", 14550) in dests
            ep.flush(t)
            assert gcs.receive(1 << 20)  # the GCS heard this tick's answers
    c = ep.counters
    assert c.rx_datagrams == n and c.rx_messages == n // 2 and c.bad["truncated"] == n // 2
    assert len(ep.peers) == MAX_PEERS and ep.peers.evicted == n // 2 - MAX_PEERS
    assert len(ep._parsers) == MAX_PARSERS and ep._parsers.evicted == n - MAX_PARSERS
    grown = rss_bytes() - rss0
    ep.close()
    assert grown < 20e6, f"RSS grew by {grown / 1e6:.0f} MB"
