"""Hostile input's cost (issue 11, section 2), in wall time, against baselines measured in the same run.

1. Decoders under garbage: datagrams per second through the GCS (`Station.poll`: `GcsLink` decode + fleet) and
   through a vehicle's MAVLink edge (`MavlinkEndpoint.receive`), fed the hostile mix of tests/fuzz_attacks.py
   (random, empty, huge, mutated, unknown ids, hostile values...), against pymavlink's own robust parser on the
   same datagrams (the baseline: ratio = ours / raw), with and without the huge (65 KB) datagrams, which raw
   pymavlink parses byte by byte and ours drop unparsed.
2. The control loop under fuzz: the wall time of one harness step (every vehicle's firmware and physics, the
   GCS's poll and mission step) during paper-s1-d1's path, clean and with about 20 hostile datagrams per step
   at the GCS and 20 at the vehicles (100,000 each way over the path, as the tests send), generation excluded.
   The tests check the loop period in simulated time (no stall by construction of the harness); this is the
   wall-time figure: p50, p99 and max per step, and the ratio under fuzz / clean, with the process's CPU time
   per step beside it (on a shared machine a longer step is more often preempted, so the wall ratio grows with
   the load; the CPU ratio does not).
"""
from __future__ import annotations

import argparse
import random
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents.mavlink_endpoint import MavlinkEndpoint
from bench import write_json
from gcs.link import GcsLink
from gcs.station import Station
from link.transport import MemoryNetwork
from scenarios.spec import load
from tests import harness
from tests.fuzz_attacks import HARMLESS, VEHICLE_MESSAGES, GcsAttack, Pace, VehicleAttack
from tests.fuzz_frames import FrameSource, HostileStream
from tests.clock import SimClock


def _datagrams(vocab, n: int, seed: int) -> list[bytes]:
    src = FrameSource(vocab)
    stream = HostileStream(seed, valid=lambda r: src.frame(r, r.randrange(1, 256), r.choice((1, 190)),
                                                           v1=r.random() < 0.3),
                           hostile=lambda r: src.frame(r, r.randrange(1, 256), r.choice((1, 190))))
    return [stream.next()[1] for _ in range(n)]


def _raw_rate(data: list[bytes]) -> float:
    p = mavlink.MAVLink(None)
    p.robust_parsing = True
    t0 = time.perf_counter()
    for d in data:
        p.buf, p.buf_index, p.expected_length = bytearray(), 0, mavlink.HEADER_LEN_V1 + 2
        try:
            p.parse_buffer(d)
        except Exception:  # noqa: BLE001 - pymavlink raises on some garbage
            pass
    return len(data) / (time.perf_counter() - t0)


def _rate(data: list[bytes], dst, net: MemoryNetwork, take) -> float:
    """Datagrams per second `take(k)` decodes, fed 1,000 at a time from an attacker's address to `dst`."""
    src = net.endpoint(("attacker", 1))
    t = 0.0
    for k in range(0, len(data), 1000):
        for d in data[k:k + 1000]:
            src.send(d, dst)
        t0 = time.perf_counter()
        take(k)
        t += time.perf_counter() - t0
    return len(data) / t


def _gcs_rate(data: list[bytes]) -> float:
    net = MemoryNetwork()
    st = Station(GcsLink.open(["mem:gcs:14550"], network=net), wall_clock=SimClock())
    try:
        return _rate(data, ("gcs", 14550), net, lambda k: st.drain())
    finally:
        st.close()


def _vehicle_rate(data: list[bytes]) -> float:
    net = MemoryNetwork()
    ep = MavlinkEndpoint(net.endpoint(("veh", 1)), 1, gcs_address=("gcs", 14550))
    try:
        return _rate(data, ("veh", 1), net, lambda k: ep.receive(k * 0.001, max_datagrams=1000))
    finally:
        ep.close()


def decoders(n: int) -> list[dict]:
    rows = []
    for side, vocab, rate in (("gcs", VEHICLE_MESSAGES, _gcs_rate), ("vehicle", HARMLESS, _vehicle_rate)):
        mix = _datagrams(vocab, n, seed=5)
        for name, data in (("all kinds", mix), ("no huge", [d for d in mix if len(d) <= 600])):
            raw = _raw_rate(data)
            ours = rate(data)
            rows.append({"side": side, "mix": name, "datagrams": len(data), "raw_pymavlink_per_s": raw,
                         "ours_per_s": ours, "ratio": ours / raw})
    return rows


def loop_period(fuzz: bool, n_each: int) -> dict:
    spec = load("paper-s1-d1")
    h = harness.build(spec, personalities=["ardupilot", "px4", "ardupilot"])
    m, st = h.mission, h.station
    genuine = {1 + i: ("veh", 18570 + i) for i in range(spec.n_vehicles)}
    at_gcs = GcsAttack(h.network, genuine, seed=11) if fuzz else None
    at_veh = VehicleAttack(h.network, list(genuine.values()), seed=21) if fuzz else None
    steps_s: list[float] = []
    cpu_s: list[float] = []
    pace = Pace(n_each)
    for _ in range(int(60.0 * h.swarm.config.control_hz)):
        flying = m.phase.name == "FLY"
        if flying and fuzz:
            k = pace.due(m, h.swarm.config.control_hz)
            at_gcs.send(k)
            at_veh.send(k)
        t0, c0 = time.perf_counter(), time.process_time()
        h.swarm.step()
        h.clock.t = h.swarm.t_s
        m.step(st.poll())
        if flying:
            steps_s.append(time.perf_counter() - t0)
            cpu_s.append(time.process_time() - c0)
        if m.finished:
            break
    ok = m.succeeded
    h.close()
    a, c = np.array(steps_s) * 1e3, np.array(cpu_s) * 1e3
    return {"fuzz": fuzz, "hostile_each_way": at_gcs.sent if fuzz else 0, "steps": len(a), "completed": ok,
            "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max()),
            "cpu_mean_ms": float(c.mean()), "wall_total_s": float(a.sum() / 1e3), "cpu_total_s": float(c.sum() / 1e3)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_fuzz")
    p.add_argument("--out", type=Path, default=Path("bench/results/fuzz.json"))
    p.add_argument("--datagrams", type=int, default=20_000, help="hostile datagrams per decoder measurement")
    p.add_argument("--hostile", type=int, default=100_000, help="hostile datagrams each way during the path")
    args = p.parse_args(argv)
    random.seed(0)
    dec = decoders(args.datagrams)
    print(f"{'decoder':>8} {'mix':>10} {'datagrams':>10} {'raw pymavlink/s':>16} {'ours/s':>10} {'ratio':>6}")
    for r in dec:
        print(f"{r['side']:>8} {r['mix']:>10} {r['datagrams']:>10} {r['raw_pymavlink_per_s']:>16,.0f} "
              f"{r['ours_per_s']:>10,.0f} {r['ratio']:>6.2f}")
    clean = loop_period(False, 0)
    fuzz = loop_period(True, args.hostile)
    print(f"{'loop':>8} {'hostile/way':>12} {'steps':>6} {'wall p50 ms':>12} {'p99 ms':>8} {'max ms':>8} "
          f"{'CPU mean ms':>12} {'COMPLETE':>9}")
    for r in (clean, fuzz):
        print(f"{'fuzz' if r['fuzz'] else 'clean':>8} {r['hostile_each_way']:>12,} {r['steps']:>6} {r['p50_ms']:>12.3f} "
              f"{r['p99_ms']:>8.3f} {r['max_ms']:>8.2f} {r['cpu_mean_ms']:>12.3f} {str(r['completed']):>9}")
    ratio = {"p50": fuzz["p50_ms"] / clean["p50_ms"], "p99": fuzz["p99_ms"] / clean["p99_ms"],
             "cpu_mean": fuzz["cpu_mean_ms"] / clean["cpu_mean_ms"]}
    print(f"loop period under fuzz / clean: wall p50 x{ratio['p50']:.2f}, p99 x{ratio['p99']:.2f}; "
          f"CPU per step x{ratio['cpu_mean']:.2f} (wall includes other processes' share of a loaded machine)")
    write_json(args.out, {"decoders": dec, "loop": [clean, fuzz], "loop_ratio": ratio})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
