"""swarm-sitl benchmark: CPU per vehicle-tick with telemetry, batch-encoded against pymavlink in the same run; the
largest real-time swarm; pymavlink's raw encode.

Every vehicle is an ArduPilot personality hovering at 1 m in GUIDED (armed, taken off before measuring), on its
own UDP socket on 127.0.0.1, sending ATTITUDE_QUATERNION, LOCAL_POSITION_NED and SERVO_OUTPUT_RAW at the
telemetry rate (plus its 1 Hz HEARTBEAT) to one ground-station port, where a separate drain process receives
everything (its CPU is not counted; on this 2-core machine it competes for the second core).  Physics 200 Hz and
control 200 Hz by default.  N above 250 (the sysids of one MAVLink network) runs as ceil(N / 250) groups of at
most 250 vehicles in one process, each a `SwarmSitl` with sysids 1.., stepped in turn (as swarm-sitl's step loop,
unpaced, in `link.transport.RealtimeGc`).

Each fleet is built once; after the take-off its telemetry is encoded alternately by the batch path
(`SwarmSitl.batch_telemetry`: `link.batch_codec.FleetEncoder`, one call per message type per tick) and by
pymavlink (one call per message), in REPEATS slices of each, so that both are measured on the same vehicles in
the same minutes.

    python -m bench.bench_sitl --out bench/results/sitl.json [--quick]

Reported per N, telemetry rate and path: CPU us per vehicle-tick (process time / (ticks x N)); the one-core
real-time factor (simulated s per CPU s: >= 1 holds real time on one core whatever the neighbours do) and the
wall-clock one; the ratio pymavlink / batch; the largest N at or above real time (one core) per path.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from bench import write_json

TELEMETRY = ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW")


def drain(port_file: str) -> int:
    """The draining client: receive everything on an ephemeral port until stdin closes; print counts."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    s.bind(("127.0.0.1", 0))
    Path(port_file).write_text(str(s.getsockname()[1]))
    s.settimeout(0.2)
    n = nbytes = 0
    import select
    while True:
        r, _, _ = select.select([s, sys.stdin], [], [], 0.5)
        if sys.stdin in r and not sys.stdin.readline():
            break
        if s in r:
            for _ in range(4096):
                try:
                    d = s.recv(65535)
                except (BlockingIOError, socket.timeout):
                    break
                n += 1
                nbytes += len(d)
                s.setblocking(False)
            s.settimeout(0.2)
    print(json.dumps({"datagrams": n, "bytes": nbytes}), flush=True)
    return 0


class Drain:
    def __init__(self, tmp: Path) -> None:
        pf = tmp / f"drain-{os.getpid()}.port"
        pf.unlink(missing_ok=True)
        self.proc = subprocess.Popen([sys.executable, "-m", "bench.bench_sitl", "--drain", str(pf)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        end = time.monotonic() + 20
        while not pf.exists() or not pf.read_text():
            if time.monotonic() > end:
                raise RuntimeError("drain process did not start")
            time.sleep(0.01)
        self.port = int(pf.read_text())
        pf.unlink()

    def close(self) -> dict:
        out, _ = self.proc.communicate("", timeout=30)
        return json.loads(out.strip().splitlines()[-1])


GROUP = 250
"""Sysids in one MAVLink network: a larger N runs as several groups."""
REPEATS = 2


def build(n: int, telemetry_hz: float, gcs_port: int, physics_hz: float, control_hz: float):
    """ceil(n / GROUP) swarms of at most GROUP vehicles (sysids 1..), n in all."""
    from agents import personality as P
    from agents.swarm import SwarmConfig, SwarmSitl, build_specs
    from link.transport import UdpTransport

    swarms = []
    ids = [getattr(P, "MSG_" + m) for m in TELEMETRY]
    for g in range(0, n, GROUP):
        k = min(GROUP, n - g)
        pos = np.stack((np.full(k, 3.0 * (g // GROUP)), np.arange(k) * 2.0, np.zeros(k)), axis=1)
        swarm = SwarmSitl(build_specs(k, [P.ARDUPILOT], 1, lambda i: UdpTransport(("127.0.0.1", 0))),
                          config=SwarmConfig(control_hz=control_hz, physics_hz=physics_hz,
                                             gcs_address=("127.0.0.1", gcs_port)), pos0_ned_m=pos)
        for v in swarm.vehicles:
            for m in ids:
                v.streams.set_interval_us(m, 1e6 / telemetry_hz)  # what SET_MESSAGE_INTERVAL does
            v.modes.set_mode("GUIDED", announce=False)
            v.modes.arm()
            v.modes.takeoff(1.0)
        swarms.append(swarm)
    return swarms


def _step(swarms, sim_s: float) -> None:
    from link.transport import RealtimeGc

    ticks = round(sim_s / swarms[0].fleet.dt_s)
    with RealtimeGc():
        for _ in range(ticks):
            for s in swarms:
                s.step()


def measure(n: int, telemetry_hz: float, gcs_port: int, sim_s: float, physics_hz: float, control_hz: float) -> list:
    """One fleet, both paths: [batch row, pymavlink row]."""
    swarms = build(n, telemetry_hz, gcs_port, physics_hz, control_hz)
    acc = {True: dict(cpu_s=0.0, wall_s=0.0, sim_s=0.0, ticks=0, tx=0), False: dict(cpu_s=0.0, wall_s=0.0, sim_s=0.0,
                                                                                       ticks=0, tx=0)}
    try:
        _step(swarms, 1.5)  # take off, settle
        for _ in range(REPEATS):
            for batch in (True, False):
                for s in swarms:
                    s.batch_telemetry = batch
                a = acc[batch]
                tx0 = sum(s.link_totals().tx_messages for s in swarms)
                t0, c0, w0 = swarms[0].t_s, time.process_time(), time.perf_counter()
                _step(swarms, sim_s / REPEATS)
                c1, w1 = time.process_time(), time.perf_counter()
                a["cpu_s"] += c1 - c0
                a["wall_s"] += w1 - w0
                a["sim_s"] += swarms[0].t_s - t0
                a["ticks"] += round((swarms[0].t_s - t0) / swarms[0].fleet.dt_s)
                a["tx"] += sum(s.link_totals().tx_messages for s in swarms) - tx0
        z = np.concatenate([s.fleet.state.pos_ned_m[:, 2] for s in swarms])
        hovering = bool(np.all(np.abs(z + 1.0) < 0.2))
    finally:
        for s in swarms:
            s.close()
    rows = []
    for batch in (True, False):
        a = acc[batch]
        rows.append({"n": n, "groups": len(swarms), "telemetry_hz": telemetry_hz,
                     "path": "batch" if batch else "pymavlink", "sim_s": a["sim_s"], "wall_s": a["wall_s"],
                     "cpu_s": a["cpu_s"], "real_time_factor_cpu": a["sim_s"] / a["cpu_s"],
                     "real_time_factor_wall": a["sim_s"] / a["wall_s"],
                     "cpu_us_per_vehicle_tick": a["cpu_s"] / (a["ticks"] * n) * 1e6, "tx_messages": a["tx"],
                     "tx_messages_per_cpu_s": a["tx"] / a["cpu_s"], "hovering": hovering})
    return rows


def pymavlink_raw(seconds: float = 1.0) -> dict:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    class Null:
        def write(self, b):
            pass

    mav = mavlink.MAVLink(Null(), srcSystem=1, srcComponent=1)
    n = 0
    c0 = time.process_time()
    while time.process_time() - c0 < seconds:
        for _ in range(1000):
            mav.send(mavlink.MAVLink_attitude_quaternion_message(n, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3,
                                                                 [0.0, 0.0, 0.0, 0.0]))
        n += 1000
    enc = n / (time.process_time() - c0)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    addr = sink.getsockname()
    m = 0
    c0 = time.process_time()
    while time.process_time() - c0 < seconds:
        for _ in range(1000):
            buf = mavlink.MAVLink_attitude_quaternion_message(m, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3,
                                                              [0.0, 0.0, 0.0, 0.0]).pack(mav)
            try:
                s.sendto(buf, addr)
            except BlockingIOError:
                pass
        m += 1000
        sink.setblocking(False)
        try:
            while True:
                sink.recv(65535)
        except BlockingIOError:
            pass
    send = m / (time.process_time() - c0)
    s.close()
    sink.close()
    return {"encode_msgs_per_s": enc, "encode_sendto_msgs_per_s": send, "crc": mavlink.x25crc.__name__}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_sitl")
    p.add_argument("--out", type=Path, default=Path("bench/results/sitl.json"))
    p.add_argument("--quick", action="store_true", help="shorter runs")
    p.add_argument("--sizes", default="100,250,1000", help="fleet sizes (comma-separated)")
    p.add_argument("--rates", default="50,200", help="telemetry rates, Hz (comma-separated)")
    p.add_argument("--physics-hz", type=float, default=200.0)
    p.add_argument("--control-hz", type=float, default=200.0)
    p.add_argument("--drain", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.drain:
        return drain(args.drain)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    sim_s = 1.0 if args.quick else 2.0
    sizes = [int(x) for x in args.sizes.split(",") if x]
    rates = [float(x) for x in args.rates.split(",") if x]
    load0 = os.getloadavg()[0]
    drain_proc = Drain(args.out.parent)
    rows = []
    try:
        raw = pymavlink_raw(0.5 if args.quick else 1.0)
        for hz in rates:
            for n in sizes:
                pair = measure(n, hz, drain_proc.port, sim_s, args.physics_hz, args.control_hz)
                rows += pair
                b, m = pair
                print(f"  N={n:5d}  telemetry {hz:4.0f} Hz  batch {b['cpu_us_per_vehicle_tick']:6.1f}  pymavlink "
                      f"{m['cpu_us_per_vehicle_tick']:6.1f} us/vehicle-tick  "
                      f"x{m['cpu_us_per_vehicle_tick'] / b['cpu_us_per_vehicle_tick']:.2f}  hover={b['hovering']}",
                      flush=True)
    finally:
        drained = drain_proc.close()
    best = {}
    for hz in rates:
        for path in ("batch", "pymavlink"):
            ok = [r["n"] for r in rows if r["telemetry_hz"] == hz and r["path"] == path
                  and r["real_time_factor_cpu"] >= 1.0]
            best[f"{int(hz)}/{path}"] = max(ok, default=0)
    # the N one core would hold at the CPU per vehicle-tick of the largest fleet measured (an estimate between
    # the sizes measured: 1 / (control rate x CPU per vehicle-tick))
    bound = {}
    for r in rows:
        key = f"{int(r['telemetry_hz'])}/{r['path']}"
        if r["n"] == max(x["n"] for x in rows):
            bound[key] = int(1e6 / (args.control_hz * r["cpu_us_per_vehicle_tick"]))
    result = {
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform(),
                    "load_before": load0, "load_after": os.getloadavg()[0]},
        "physics_hz": args.physics_hz, "control_hz": args.control_hz, "telemetry": TELEMETRY, "group": GROUP,
        "runs": rows, "largest_real_time_n_one_core": best,
        "one_core_cpu_bound_n": bound, "pymavlink_raw": raw, "drained": drained,
    }
    print()
    print(f"{'N':>5} {'groups':>6} {'telem Hz':>8} {'path':>10} {'us/veh-tick':>12} {'x pymavlink':>11} "
          f"{'RT one core':>11} {'RT wall':>8} {'tx msg/s CPU':>13}")
    for r in rows:
        ref = next(x for x in rows if x["n"] == r["n"] and x["telemetry_hz"] == r["telemetry_hz"]
                   and x["path"] == "pymavlink")
        print(f"{r['n']:>5} {r['groups']:>6} {r['telemetry_hz']:>8.0f} {r['path']:>10} "
              f"{r['cpu_us_per_vehicle_tick']:>12.1f} "
              f"{ref['cpu_us_per_vehicle_tick'] / r['cpu_us_per_vehicle_tick']:>11.2f} "
              f"{r['real_time_factor_cpu']:>11.2f} {r['real_time_factor_wall']:>8.2f} "
              f"{r['tx_messages_per_cpu_s']:>13.0f}")
    for k, v in best.items():
        print(f"largest N measured in real time on one core (CPU), telemetry {k}: {v}  "
              f"(one-core CPU bound at the largest N: {bound.get(k, 0)})")
    print(f"pymavlink raw encode ({raw['crc']}): {raw['encode_msgs_per_s']:.0f} msgs/s; "
          f"encode+sendto {raw['encode_sendto_msgs_per_s']:.0f} msgs/s (one core)")
    print(f"drain client received {drained['datagrams']} datagrams, {drained['bytes']} bytes; "
          f"load {load0:.1f} -> {os.getloadavg()[0]:.1f}")
    write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
