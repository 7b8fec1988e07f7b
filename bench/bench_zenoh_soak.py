"""Zenoh soak: no false loss.  100 vehicles (one swarm-sitl process, real time, 1 s lease) through a swarm-router
process, and the ground station's link + fleet (gcs.station.Station) in this process asking each vehicle for
LOCAL_POSITION_NED at 50 Hz, for --minutes (10 by default) on whatever load the machine has.  Counted: vehicles
declared lost by liveliness (their token went) and by the MAVLink silence timeout (1.5 s), frames received, the
machine's load average at the start and the end.  Every loss is a false one: nothing is killed.

    python -m bench.bench_zenoh_soak --out bench/results/zenoh_soak.json [--minutes 10] [-n 100]
"""
from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink
from bench import write_json

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_zenoh_soak")
    p.add_argument("--out", type=Path, default=Path("bench/results/zenoh_soak.json"))
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("-n", type=int, default=100)
    args = p.parse_args(argv)
    from gcs.link import GcsLink
    from gcs.station import Station

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    procs = []
    load0 = os.getloadavg()
    try:
        router = subprocess.Popen([sys.executable, "-m", "link.zenoh_router", "--listen", ep], cwd=ROOT,
                                  stdout=subprocess.PIPE, text=True)
        procs.append(router)
        router.stdout.readline()
        procs.append(subprocess.Popen([sys.executable, "-m", "agents.cli", "-n", str(args.n), "--zenoh", ep,
                                       "--group", "soak", "--zenoh-lease", "1", "--layout", "grid", "--quiet"],
                                      cwd=ROOT))
        st = Station(GcsLink.open([f"zenoh:soak@{ep}"]))
        try:
            t_start = time.monotonic()
            asked: set[int] = set()
            ask_at: dict[int, float] = {}
            lost_live = lost_timeout = 0
            while len(asked) < args.n and time.monotonic() - t_start < 60:
                st.poll()
                for v in st.fleet.by_slot:  # once booted; again while refused
                    ack = v.acks.get(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL)
                    if ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED:
                        asked.add(v.sysid)
                    elif v.system_status != mavlink.MAV_STATE_BOOT and ask_at.get(v.sysid, 0) < time.monotonic():
                        st.send_message_interval(v, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50.0)
                        ask_at[v.sysid] = time.monotonic() + 0.5
                st.wait(0.02)
            frames0 = st.link.counters.frames_received
            t0 = time.monotonic()
            while time.monotonic() - t0 < args.minutes * 60:
                st.poll()
                for v in st.newly_lost:
                    reason = next((e for e in reversed(st.fleet.events) if e.startswith(f"vehicle {v.sysid}: LOST")),
                                  "")
                    if "liveliness" in reason:
                        lost_live += 1
                    else:
                        lost_timeout += 1
                    print(f"false loss at {time.monotonic() - t0:.1f} s: vehicle {v.sysid} ({reason})", flush=True)
                st.wait(0.02)
            wall = time.monotonic() - t0
            frames = st.link.counters.frames_received - frames0
            live = len(st.fleet.live())
        finally:
            st.close()
    finally:
        for proc in reversed(procs):
            proc.terminate()
            proc.wait(timeout=15)
    result = {"n": args.n, "vehicles_found": len(asked), "minutes": wall / 60, "false_losses_liveliness": lost_live,
              "false_losses_timeout": lost_timeout, "live_at_end": live, "frames_per_s": frames / wall,
              "loadavg_start": load0[0], "loadavg_end": os.getloadavg()[0]}
    print(f"{args.n} vehicles over Zenoh for {wall / 60:.1f} min (load {load0[0]:.1f} -> {result['loadavg_end']:.1f}): "
          f"false losses {lost_live} by liveliness, {lost_timeout} by timeout; {frames / wall:,.0f} frames/s; "
          f"{live}/{len(asked)} live at the end")
    write_json(args.out, result)
    return 0 if lost_live == lost_timeout == 0 and len(asked) == args.n else 1


if __name__ == "__main__":
    raise SystemExit(main())
