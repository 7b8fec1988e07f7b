"""swarm-sitl benchmark: CPU per vehicle-step with telemetry, the largest real-time swarm, pymavlink's raw encode.

Every vehicle is an ArduPilot personality hovering at 1 m in GUIDED (armed, taken off before measuring), on its
own UDP socket on 127.0.0.1, sending ATTITUDE_QUATERNION, LOCAL_POSITION_NED and SERVO_OUTPUT_RAW at the
telemetry rate (plus its 1 Hz HEARTBEAT) to one ground-station port, where a separate drain process receives
everything (its CPU is not counted; on this 2-core machine it competes for the second core).  The swarm runs the
same loop as the swarm-sitl CLI (`agents.cli.run`), unpaced.  Physics 200 Hz and control 200 Hz by default.

    python -m bench.bench_sitl --out bench/results/sitl.json [--quick]

Reported: CPU us per vehicle-step (process time / (ticks x N)) at 50 and 200 Hz telemetry; real-time factor
per N and the largest N measured at or above real time; pymavlink's raw encode throughput (pack of one
ATTITUDE_QUATERNION per call, msgs/s) and encode+sendto, in the same run, against the swarm's own telemetry rate.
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


def build(n: int, telemetry_hz: float, gcs_port: int, physics_hz: float, control_hz: float):
    from agents import personality as P
    from agents.swarm import SwarmConfig, SwarmSitl, build_specs
    from link.transport import UdpTransport

    pos = np.stack((np.zeros(n), np.arange(n) * 2.0, np.zeros(n)), axis=1)
    swarm = SwarmSitl(build_specs(n, [P.ARDUPILOT], 1, lambda i: UdpTransport(("127.0.0.1", 0))),
                      config=SwarmConfig(control_hz=control_hz, physics_hz=physics_hz,
                                         gcs_address=("127.0.0.1", gcs_port)), pos0_ned_m=pos)
    ids = [getattr(P, "MSG_" + m) for m in TELEMETRY]
    for v in swarm.vehicles:
        for m in ids:
            v.streams.set_interval_us(m, 1e6 / telemetry_hz)  # what SET_MESSAGE_INTERVAL does
        v.modes.set_mode("GUIDED", announce=False)
        v.modes.arm()
        v.modes.takeoff(1.0)
    return swarm


def measure(n: int, telemetry_hz: float, gcs_port: int, sim_s: float, physics_hz: float, control_hz: float) -> dict:
    from agents.cli import run

    swarm = build(n, telemetry_hz, gcs_port, physics_hz, control_hz)
    try:
        run(swarm, speedup=0.0, duration_s=1.5)  # take off, settle
        tx0 = swarm.link_totals().tx_messages
        t0, c0, w0 = swarm.t_s, time.process_time(), time.perf_counter()
        rtf = run(swarm, speedup=0.0, duration_s=1.5 + sim_s)
        c1, w1 = time.process_time(), time.perf_counter()
        ticks = round((swarm.t_s - t0) / swarm.fleet.dt_s)
        tx = swarm.link_totals().tx_messages - tx0
        z = swarm.fleet.state.pos_ned_m[:, 2]
        return {"n": n, "telemetry_hz": telemetry_hz, "sim_s": swarm.t_s - t0, "wall_s": w1 - w0,
                "cpu_s": c1 - c0, "real_time_factor": (swarm.t_s - t0) / (w1 - w0), "rtf_run": rtf,
                "cpu_us_per_vehicle_step": (c1 - c0) / (ticks * n) * 1e6, "tx_messages": tx,
                "tx_messages_per_cpu_s": tx / (c1 - c0), "hovering": bool(np.all(np.abs(z + 1.0) < 0.2))}
    finally:
        swarm.close()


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
    p.add_argument("--quick", action="store_true", help="fewer sizes, shorter runs")
    p.add_argument("--physics-hz", type=float, default=200.0)
    p.add_argument("--control-hz", type=float, default=200.0)
    p.add_argument("--drain", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.drain:
        return drain(args.drain)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    sim_s = 1.0 if args.quick else 2.0
    sizes = [50, 200, 250] if args.quick else [25, 50, 100, 200, 250]  # 250: MAVLink's vehicle sysid space
    drain_proc = Drain(args.out.parent)
    rows = []
    best: dict[float, int] = {}
    try:
        raw = pymavlink_raw(0.5 if args.quick else 1.0)
        for hz in (50.0, 200.0):
            for n in sizes:
                r = measure(n, hz, drain_proc.port, sim_s, args.physics_hz, args.control_hz)
                rows.append(r)
                print(f"  N={n:4d}  telemetry {hz:5.0f} Hz  {r['cpu_us_per_vehicle_step']:7.1f} us/vehicle-step  "
                      f"x{r['real_time_factor']:5.2f} real time  hover={r['hovering']}", flush=True)
                if r["real_time_factor"] >= 1.0:
                    best[hz] = max(best.get(hz, 0), n)
                elif n > 100:
                    break  # larger swarms are slower still
    finally:
        drained = drain_proc.close()
    # beyond 250 vehicles there are no distinct sysids left: the CPU bound of one core, 1 / (control rate x CPU
    # per vehicle-step of the largest run), estimates how far the loop itself would go
    extrapolated = {}
    for hz in (50.0, 200.0):
        rs = [r for r in rows if r["telemetry_hz"] == hz]
        if rs:
            big = max(rs, key=lambda r: r["n"])
            extrapolated[str(int(hz))] = int(1e6 / (args.control_hz * big["cpu_us_per_vehicle_step"]))
    result = {
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
        "physics_hz": args.physics_hz, "control_hz": args.control_hz, "telemetry": TELEMETRY,
        "runs": rows, "largest_real_time_n": {str(int(k)): v for k, v in best.items()},
        "one_core_cpu_bound_n": extrapolated,
        "pymavlink_raw": raw, "drained": drained,
    }
    print()
    print(f"{'N':>5} {'telem Hz':>8} {'us/veh-step':>12} {'x real time':>12} {'tx msg/s CPU':>13}")
    for r in rows:
        print(f"{r['n']:>5} {r['telemetry_hz']:>8.0f} {r['cpu_us_per_vehicle_step']:>12.1f} "
              f"{r['real_time_factor']:>12.2f} {r['tx_messages_per_cpu_s']:>13.0f}")
    for hz in (50.0, 200.0):
        print(f"largest N measured in real time, telemetry {hz:.0f} Hz: {best.get(hz, 0)}  "
              f"(one-core CPU bound: {extrapolated.get(str(int(hz)), 0)})")
    print(f"pymavlink raw encode ({raw['crc']}): {raw['encode_msgs_per_s']:.0f} msgs/s; "
          f"encode+sendto {raw['encode_sendto_msgs_per_s']:.0f} msgs/s (one core)")
    print(f"drain client received {drained['datagrams']} datagrams, {drained['bytes']} bytes")
    write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
