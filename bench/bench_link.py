"""Link benchmark: MAVLink frames per second and telemetry-to-setpoint latency p50/p99 over Zenoh (through a
swarm-router process) vs UDP (the same GcsLink on udpin) vs raw pymavlink (a bare UDP socket, one pymavlink
parser per peer, nothing else), at N = 3, 100 and 250 vehicles; and `bridge`: the vehicles on UDP, a
`swarm-bridge vehicles` process putting them on Zenoh, the ground station on Zenoh through the router (two
processes and two more hops than `zenoh`).

    python -m bench.bench_link --out bench/results/link.json [--seconds 3] [--sizes 3,100,250] [--kinds ...]

Vehicles and ground station live in this process and are stepped in turn, as bench_gcs does.  Each tick every
vehicle sends one sample / datagram of LOCAL_POSITION_NED + ATTITUDE_QUATERNION (its telemetry of a tick); the
ground station receives and decodes everything that arrived and answers each LOCAL_POSITION_NED with a
SET_ATTITUDE_TARGET to that vehicle, whose arrival closes the loop.
- throughput: ticks back to back for --seconds; frames moved (up + down) per wall second.
- latency: ticks paced at 50 Hz; from a vehicle's send to its setpoint's arrival, p50 / p99 over every vehicle
  of every tick (a tick's whole burst is in it: the last vehicle waits for the ground station to decode the
  others first).  A setpoint that has not arrived 1 s after its tick is counted lost.
Ratios against raw pymavlink of the same run are printed and written beside the absolute figures.
"""
from __future__ import annotations

import argparse
import contextlib
import selectors
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from link.transport import UdpTransport, free_tcp_port, free_udp_port
from bench import write_json

ROOT = Path(__file__).resolve().parents[1]
KINDS = ("raw", "udp", "zenoh", "bridge")


@contextlib.contextmanager
def _bridge(ep: str, udp_port: int):
    """`swarm-bridge vehicles` from udpin 127.0.0.1:udp_port onto group 'bench' through the router at `ep`."""
    proc = subprocess.Popen([sys.executable, "-m", "link.bridge", "vehicles", "--udp", f"udpin:127.0.0.1:{udp_port}",
                             "--zenoh", ep, "--group", "bench", "--quiet", "--vehicle-timeout", "30"], cwd=ROOT,
                            stdout=subprocess.PIPE, text=True)
    try:
        if not proc.stdout.readline().startswith("swarm-bridge: vehicles"):
            raise RuntimeError("swarm-bridge did not start")
        yield
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _wait_alive(gcs, n: int, vehicles=()) -> None:
    """Until the ground station's Zenoh transport sees n tokens (bridged vehicles get theirs when first heard)."""
    tr = gcs.link.channels[0].transport
    deadline = time.monotonic() + 30
    while len(tr.alive) < n and time.monotonic() < deadline:
        for v in vehicles:
            v.t.send(v.telemetry(0), v.dest)
        time.sleep(0.01)


@contextlib.contextmanager
def _router():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "link.zenoh_router", "--listen", ep], cwd=ROOT,
                            stdout=subprocess.PIPE, text=True)
    try:
        if not proc.stdout.readline().startswith("swarm-router: listening"):
            raise RuntimeError("swarm-router did not start")
        yield ep
    finally:
        proc.terminate()
        proc.wait(timeout=10)


class _Vehicle:
    def __init__(self, sysid: int, transport, dest) -> None:
        self.sysid, self.t, self.dest = sysid, transport, dest
        self.enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.dec = mavlink.MAVLink(None)
        self.dec.robust_parsing = True

    def telemetry(self, tick: int) -> bytes:
        e = self.enc
        return (e.local_position_ned_encode(tick, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3).pack(e)
                + e.attitude_quaternion_encode(tick, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3).pack(e))

    def setpoints(self) -> list[int]:
        out = []
        for data, _a in self.t.receive():
            for m in self.dec.parse_buffer(data) or ():
                if m.get_msgId() == mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
                    out.append(m.time_boot_ms)
        return out


class _RawGcs:
    """The least a Python MAVLink ground station does: one socket, one pymavlink parser per peer, one reply."""

    def __init__(self, port: int) -> None:
        self.t = UdpTransport(("127.0.0.1", port))
        self.parsers: dict = {}
        self.enc = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.frames = 0

    def step(self) -> None:
        enc = self.enc
        for data, addr in self.t.receive(4096):
            p = self.parsers.get(addr)
            if p is None:
                p = self.parsers[addr] = mavlink.MAVLink(None)
                p.robust_parsing = True
            for m in p.parse_buffer(data) or ():
                self.frames += 1
                if m.get_msgId() == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                    sp = enc.set_attitude_target_encode(m.time_boot_ms, m.get_srcSystem(), 1, 0x07,
                                                        [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.5)
                    self.t.send(sp.pack(enc), addr)
                    self.frames += 1

    def fileno(self):
        return self.t.fileno()

    def close(self) -> None:
        self.t.close()


class _LinkGcs:
    """swarm-gcs's link (gcs.link.GcsLink) on one connection: routing by sysid, tlog off."""

    def __init__(self, connection: str) -> None:
        from gcs.link import GcsLink

        self.link = GcsLink.open([connection])
        self.frames = 0

    def step(self) -> None:
        link = self.link
        for m, _ch, _addr in link.receive():
            self.frames += 1
            if m.get_msgId() == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                s = m.get_srcSystem()
                link.send(link.mav.set_attitude_target_encode(m.time_boot_ms, s, 1, 0x07, [1.0, 0.0, 0.0, 0.0],
                                                              0.0, 0.0, 0.0, 0.5), s)
                self.frames += 1

    def fileno(self):
        fds = self.link.filenos()
        return fds[0] if fds else None  # a Zenoh channel has none: the loop polls

    def close(self) -> None:
        self.link.close()


@contextlib.contextmanager
def _setup(kind: str, n: int):
    zlink = None
    gcs = None
    vehicles: list[_Vehicle] = []
    stack = contextlib.ExitStack()
    try:
        if kind == "zenoh":
            from link.zenoh_transport import ZenohOptions, ZenohVehicleLink

            ep = stack.enter_context(_router())
            zlink = ZenohVehicleLink(ZenohOptions(connect=(ep,)), "bench")
            vehicles = [_Vehicle(i + 1, zlink.transport(i + 1), zlink.gcs_address) for i in range(n)]
            gcs = _LinkGcs(f"zenoh:bench@{ep}")
            _wait_alive(gcs, n)
        elif kind == "bridge":
            ep = stack.enter_context(_router())
            port = free_udp_port()
            stack.enter_context(_bridge(ep, port))
            gcs = _LinkGcs(f"zenoh:bench@{ep}")
            vehicles = [_Vehicle(i + 1, UdpTransport(("127.0.0.1", 0)), ("127.0.0.1", port)) for i in range(n)]
            _wait_alive(gcs, n, vehicles)
        else:
            port = free_udp_port()
            gcs = _RawGcs(port) if kind == "raw" else _LinkGcs(f"udpin:127.0.0.1:{port}")
            vehicles = [_Vehicle(i + 1, UdpTransport(("127.0.0.1", 0)), ("127.0.0.1", port)) for i in range(n)]
        yield gcs, vehicles
    finally:
        for v in vehicles:
            v.t.close()
        if zlink is not None:
            zlink.close()
        if gcs is not None:
            gcs.close()
        stack.close()


def _tick(gcs, vehicles, tick: int, sel, timeout_s: float = 1.0) -> tuple[list[float], int]:
    """One closed-loop tick: latencies (s) of the setpoints that arrived, and how many did not."""
    t_send = {}
    for v in vehicles:
        v.t.send(v.telemetry(tick), v.dest)
        t_send[v.sysid] = time.perf_counter()
    pending = {v.sysid: v for v in vehicles}
    lat = []
    deadline = time.perf_counter() + timeout_s
    while pending and time.perf_counter() < deadline:
        sel.select(0.0005)
        gcs.step()
        for s, v in list(pending.items()):
            if tick in v.setpoints():
                lat.append(time.perf_counter() - t_send[s])
                del pending[s]
    return lat, len(pending)


def measure(kind: str, n: int, seconds: float, rate_hz: float = 50.0) -> dict:
    with _setup(kind, n) as (gcs, vehicles):
        sel = selectors.DefaultSelector()
        if gcs.fileno() is not None:
            sel.register(gcs.fileno(), selectors.EVENT_READ)
        for k in range(5):  # warm up: routes learned, publishers declared
            _tick(gcs, vehicles, k, sel)
        gcs.frames = 0
        ticks, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            _tick(gcs, vehicles, 100 + ticks, sel)
            ticks += 1
        fps = gcs.frames / (time.perf_counter() - t0)
        lats, lost = [], 0
        period = 1.0 / rate_hz
        start = time.perf_counter()
        for k in range(max(10, int(seconds * rate_hz))):
            wait = start + k * period - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            lat, miss = _tick(gcs, vehicles, 1_000_000 + k, sel)
            lats += lat
            lost += miss
        sel.close()
    a = np.array(lats) if lats else np.array([np.nan])
    return {"kind": kind, "n": n, "frames_per_s": fps, "ticks_per_s": ticks / seconds,
            "latency_p50_ms": float(np.percentile(a, 50) * 1e3), "latency_p99_ms": float(np.percentile(a, 99) * 1e3),
            "setpoints_lost": lost}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_link")
    p.add_argument("--out", type=Path, default=Path("bench/results/link.json"))
    p.add_argument("--seconds", type=float, default=3.0, help="wall seconds per throughput and latency run")
    p.add_argument("--sizes", default="3,100,250", help="fleet sizes")
    p.add_argument("--kinds", default=",".join(KINDS), help=f"links to measure, raw always (default {','.join(KINDS)})")
    args = p.parse_args(argv)
    kinds = ["raw"] + [k for k in args.kinds.split(",") if k in KINDS and k != "raw"]
    rows = []
    for n in (int(x) for x in args.sizes.split(",")):
        by_kind = {k: measure(k, n, args.seconds) for k in kinds}
        for k in kinds:
            r = by_kind[k]
            r["fps_vs_raw"] = r["frames_per_s"] / by_kind["raw"]["frames_per_s"]
            r["p50_vs_raw"] = r["latency_p50_ms"] / by_kind["raw"]["latency_p50_ms"]
            rows.append(r)
    print(f"{'N':>4} {'link':>6} {'frames/s':>10} {'x raw':>6} {'p50 ms':>8} {'p99 ms':>8} {'p50 x raw':>10} {'lost':>5}")
    for r in rows:
        print(f"{r['n']:>4} {r['kind']:>6} {r['frames_per_s']:>10,.0f} {r['fps_vs_raw']:>6.2f} "
              f"{r['latency_p50_ms']:>8.2f} {r['latency_p99_ms']:>8.2f} {r['p50_vs_raw']:>10.2f} {r['setpoints_lost']:>5}")
    write_json(args.out, {"rows": rows, "seconds": args.seconds})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
