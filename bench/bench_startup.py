"""Start-up benchmark: wall time from launching `swarm-sitl -n 3` to its first HEARTBEAT and to its first
STANDBY HEARTBEAT (the firmware initialised: kernels loaded, gains set), with a fresh numba cache (an empty
NUMBA_CACHE_DIR: what a fresh install pays once) and then with that cache warm.

    python -m bench.bench_startup --out bench/results/startup.json

Targets (issue 13): first HEARTBEAT within 2 s warm, within 20 s fresh.
"""
from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from link.transport import free_udp_port_block
from bench import write_json


def time_to_heartbeats(cache_dir: str, timeout_s: float = 120.0) -> dict:
    """Launch swarm-sitl with NUMBA_CACHE_DIR=cache_dir; seconds to the first HEARTBEAT and the first STANDBY one."""
    from pymavlink.dialects.v20 import common as mavlink

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.5)
    base = free_udp_port_block(3)
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    cmd = [sys.executable, "-m", "agents.cli", "-n", "3", "--gcs", f"127.0.0.1:{rx.getsockname()[1]}",
           "--bind", "127.0.0.1", "--base-port", str(base), "--quiet"]
    mav = mavlink.MAVLink(None)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = standby = None
    try:
        while standby is None and time.perf_counter() - t0 < timeout_s:
            try:
                data = rx.recv(65535)
            except socket.timeout:
                continue
            for msg in mav.parse_buffer(data) or []:
                if msg.get_type() != "HEARTBEAT":
                    continue
                now = time.perf_counter() - t0
                first = now if first is None else first
                if msg.system_status == mavlink.MAV_STATE_STANDBY:
                    standby = now
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        rx.close()
    return {"first_heartbeat_s": first, "first_standby_heartbeat_s": standby}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_startup")
    p.add_argument("--out", type=Path, default=Path("bench/results/startup.json"))
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="numba-cache-") as cache:
        fresh = time_to_heartbeats(cache)
        warm = time_to_heartbeats(cache)
    print(f"{'swarm-sitl -n 3':<18} {'first HEARTBEAT s':>18} {'first STANDBY s':>16}   target")
    for name, r, target in (("fresh cache", fresh, 20.0), ("warm cache", warm, 2.0)):
        print(f"{name:<18} {r['first_heartbeat_s'] or float('nan'):>18.2f} "
              f"{r['first_standby_heartbeat_s'] or float('nan'):>16.2f}   < {target:.0f} s")
    write_json(args.out, {"fresh": fresh, "warm": warm})
    return 0


if __name__ == "__main__":
    sys.exit(main())
