"""The world clock of a sharded swarm-sitl (issue 10, section 4): how far apart the shards' simulated times are.

`swarm-sitl -n K --processes K` (one vehicle per shard, each its own process) at 1x and at higher speedups, one
listener on 127.0.0.1 asking every vehicle for LOCAL_POSITION_NED at 50 Hz.  For every frame the listener notes
`lag = (receipt wall time - epoch) x speedup - time_boot_ms`: how far the vehicle's simulated time is behind the
world's at the instant its frame arrived (delivery and the tick's own compute included).  Per 0.5 s window of
wall time the least lag of each shard is its clock's lag (the least-delayed frame); the *disagreement* of a window
is the largest minus the least of those lags over the shards, in simulated milliseconds.  Reported: the
disagreement's median and max over the windows, and the shards' own count of late ticks (caught up by stepping).

Baseline in the same run: K independent `swarm-sitl -n 1` processes without `--world-epoch` (the clocks before
the world clock: each starts at 0 when its process is ready and is paced on its own), the same measure.

    python -m bench.bench_clock --out bench/results/clock.json [--quick]
    python -m bench.bench_clock --formation 2     # paper-s1 by swarm-gcs: one process, --processes 3, 3 own clocks
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from bench import write_json

ROOT = Path(__file__).resolve().parents[1]
WINDOW_WALL_S = 0.5
TICK_S = 0.005
"""swarm-sitl's default control period (200 Hz): a TIMESYNC answer is quantised to it."""


def listen(sock: socket.socket, wall_s: float, k: int, base_port: int, syncs: list | None = None
           ) -> list[tuple[float, int, float]]:
    """(receipt time.time(), sysid, stamp s) of every LOCAL_POSITION_NED for `wall_s` after all k are heard;
    asks each vehicle for 50 Hz until it sends.  Once all are heard, a TIMESYNC request to each every 0.1 s;
    each answer appended to `syncs` as (sysid, sent wall s, received wall s, the vehicle's tc1 in s)."""
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    ask = mav.command_long_encode(0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 32, 20000, 0, 0, 0, 0, 0)
    out: list[tuple[float, int, float]] = []
    heard: set[int] = set()
    asked = synced = 0.0
    end = time.time() + 60.0
    while time.time() < end:
        now = time.time()
        if syncs is not None and len(heard) == k and now - synced > 0.1:
            for i in range(k):
                sock.sendto(mav.timesync_encode(0, time.time_ns()).pack(mav), ("127.0.0.1", base_port + i))
            synced = now
        if len(heard) < k and now - asked > 0.5:
            for i in range(k):
                ask.target_system = i + 1
                sock.sendto(ask.pack(mav), ("127.0.0.1", base_port + i))
            asked = now
        if select.select([sock], [], [], 0.05)[0]:
            data = sock.recv(65535)
            wall = time.time()
            try:
                msgs = mav.parse_buffer(data) or []
            except mavlink.MAVError:
                continue
            for m in msgs:
                if m.get_type() == "TIMESYNC" and m.tc1 != 0 and syncs is not None:
                    syncs.append((m.get_srcSystem(), m.ts1 * 1e-9, wall, m.tc1 * 1e-9))
                if m.get_type() == "LOCAL_POSITION_NED":
                    s = m.get_srcSystem()
                    if s not in heard:
                        heard.add(s)
                        if len(heard) == k:
                            end = wall + 1.0 + wall_s  # 1 s for every shard to join, then measure
                    out.append((wall, s, m.time_boot_ms * 1e-3))
    if len(heard) < k:
        raise RuntimeError(f"heard {len(heard)} of {k} shards")
    t_all = end - wall_s
    if syncs is not None:
        syncs[:] = [x for x in syncs if x[1] >= t_all]  # not while a shard joins
    return [r for r in out if r[0] >= t_all]


def disagreement(rows, epoch: float, speedup: float) -> dict:
    """Per window the spread of the shards' least lags (simulated s); median, max and the lags' range."""
    a = np.array(rows)
    lag = (a[:, 0] - epoch) * speedup - a[:, 2]
    win = np.floor((a[:, 0] - a[0, 0]) / WINDOW_WALL_S).astype(int)
    sysids = np.unique(a[:, 1])
    spreads, least = [], []
    for w in np.unique(win):
        per = [lag[(win == w) & (a[:, 1] == s)] for s in sysids]
        if all(len(p) for p in per):
            m = [p.min() for p in per]
            spreads.append(max(m) - min(m))
            least.extend(m)
    return {"windows": len(spreads), "median_ms": float(np.median(spreads) * 1e3),
            "max_ms": float(np.max(spreads) * 1e3), "lag_min_ms": float(np.min(least) * 1e3),
            "lag_max_ms": float(np.max(least) * 1e3), "frames": int(len(a))}


def timesync(syncs, epoch: float, speedup: float) -> dict:
    """How good a TIMESYNC estimate of a vehicle's clock is, against the world clock's truth: the estimate of
    the vehicle's time at the round trip's wall midpoint is its tc1, with the bound speedup x RTT / 2 (plus the
    tick its answer is quantised to); its error = tc1 - speedup x (midpoint - epoch), simulated ms."""
    if not syncs:
        return {"timesync_answers": 0}
    a = np.array(syncs)
    rtt = a[:, 2] - a[:, 1]
    err = a[:, 3] - speedup * ((a[:, 1] + a[:, 2]) / 2 - epoch)
    return {"timesync_answers": int(len(a)), "timesync_rtt_p50_ms": float(np.median(rtt) * 1e3),
            "timesync_err_p50_ms": float(np.median(np.abs(err)) * 1e3),
            "timesync_err_max_ms": float(np.max(np.abs(err)) * 1e3),
            "timesync_bound_p50_ms": float(np.median(speedup * rtt / 2) * 1e3),
            "timesync_within_bound": float(np.mean(np.abs(err) <= speedup * rtt / 2 + TICK_S))}


def measure(k: int, speedup: float, world: bool, wall_s: float) -> dict:
    from link.transport import free_udp_port_block

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    base = free_udp_port_block(k)
    common = ["--gcs", f"127.0.0.1:{port}", "--bind", "127.0.0.1", "--speedup", str(speedup),
              "--status-interval", "1000"]
    epoch = time.time()
    if world:
        cmds = [[sys.executable, "-m", "agents.cli", "-n", str(k), "--processes", str(k), "--base-port", str(base),
                 "--world-epoch", repr(epoch), *common]]
    else:
        cmds = [[sys.executable, "-m", "agents.cli", "-n", "1", "--sysid-base", str(i + 1),
                 "--base-port", str(base + i), "--index-offset", str(i), *common] for i in range(k)]
    procs = [subprocess.Popen(c, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              env=dict(os.environ)) for c in cmds]
    syncs: list = []
    try:
        rows = listen(sock, wall_s, k, base, syncs if world else None)
    finally:
        sock.close()
        outs = []
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                outs.append(p.communicate(timeout=20)[0])
            except subprocess.TimeoutExpired:
                p.kill()
                outs.append(p.communicate()[0])
    # each shard's one status line, printed as it exits (--status-interval 1000)
    finals = [line.split("world clock: ")[1] for o in outs for line in o.splitlines() if "world clock:" in line]
    late = [line.split("late ticks ")[1].split(",")[0] for line in finals]
    if not world:
        # independent clocks have no common epoch: their lags are measured from the first frame's instant
        epoch = rows[0][0] - rows[0][2] / speedup
    r = {"k": k, "speedup": speedup, "clock": "world" if world else "independent", **disagreement(rows, epoch, speedup)}
    if world:
        r.update(timesync(syncs, epoch, speedup))
        r["late_ticks"] = [int(x) for x in late]
        r["held"] = len(finals) == k and not any("still behind" in line for line in finals)
        r["shards"] = finals
    return r


FORMATION_KEYS = ("outcome", "leader_tracking_rms_m", "leader_tracking_max_m", "formation_rms_m",
                  "formation_max_m", "formation_settle_s", "pwm_saturated_fraction")


def formation(mode: str, speedup: float, out: Path) -> dict:
    """paper-s1 flown by swarm-gcs (this process) over UDP against swarm-sitl: `one` process, `world` =
    --processes 3 (one vehicle per shard, one world clock), `independent` = 3 swarm-sitl -n 1 (own clocks)."""
    from gcs.cli import main as gcs_main
    from link.transport import free_udp_port, free_udp_port_block
    from scenarios.mission import build_plan
    from scenarios.spec import load

    out.mkdir(parents=True, exist_ok=True)
    n = load("paper-s1").n_vehicles
    pads = out / "pads.json"
    pads.write_text(json.dumps(build_plan(load("paper-s1")).spawn_ned_m.tolist()))
    base, port = free_udp_port_block(n), free_udp_port()
    common = ["--gcs", f"127.0.0.1:{port}", "--bind", "127.0.0.1", "--layout", str(pads), "--speedup",
              str(speedup), "--personality", "ardupilot,px4", "--quiet", "--duration", "400"]
    shards = {"one": [["-n", str(n), "--base-port", str(base)]],
              "world": [["-n", str(n), "--processes", str(n), "--base-port", str(base)]],
              "independent": [["-n", "1", "--sysid-base", str(i + 1), "--base-port", str(base + i),
                               "--index-offset", str(i)] for i in range(n)]}[mode]
    with open(out / "sitl.log", "w") as log:
        procs = [subprocess.Popen([sys.executable, "-m", "agents.cli", *common, *c], cwd=ROOT, stdout=log,
                                  stderr=subprocess.STDOUT) for c in shards]
        try:
            code = gcs_main(["run", "paper-s1", "--out", str(out / "run"), "--connect", f"udpin:127.0.0.1:{port}",
                             "--quiet", "--no-plots", "--wait-timeout", "30"])
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    m = json.loads((out / "run" / "metrics.json").read_text())
    return {"mode": mode, "speedup": speedup, "exit": code, **{k: m.get(k) for k in FORMATION_KEYS},
            "load": os.getloadavg()[0]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_clock")
    p.add_argument("--out", type=Path, default=Path("bench/results/clock.json"))
    p.add_argument("--quick", action="store_true", help="K = 2 and 3 only, 3 s per run")
    p.add_argument("--speedups", default="1,2,3,5")
    p.add_argument("--formation", type=float, default=0.0, metavar="SPEEDUP",
                   help="instead: fly paper-s1 at SPEEDUP with swarm-gcs against one process, --processes 3 and "
                        "3 independent processes (minutes; not part of make bench)")
    args = p.parse_args(argv)
    if args.formation:
        import tempfile
        with tempfile.TemporaryDirectory() as tmp:
            runs = []
            for mode in ("world", "independent", "one"):
                r = formation(mode, args.formation, Path(tmp) / mode)
                runs.append(r)
                print(json.dumps(r), flush=True)
        write_json(args.out.with_name(args.out.stem + "-formation.json"), {"bench": "clock-formation", "runs": runs})
        return 0
    ks = (2, 3) if args.quick else (2, 3, 4)
    wall_s = 3.0 if args.quick else 6.0
    rows = []
    print(f"{'K':>2} {'speedup':>7} {'clock':<11} {'median ms':>9} {'max ms':>8} {'lags ms':>15} {'held':<5} {'late ticks':<12}")
    for speedup in (float(s) for s in args.speedups.split(",")):
        for k in ks:
            for world in (True, False):
                r = measure(k, speedup, world, wall_s)
                rows.append(r)
                print(f"{k:>2} {speedup:>7g} {r['clock']:<11} {r['median_ms']:>9.2f} {r['max_ms']:>8.2f} "
                      f"{r['lag_min_ms']:>7.1f}..{r['lag_max_ms']:<7.1f} {str(r.get('held', '')):<5} {r.get('late_ticks', '')}", flush=True)
                if world:
                    print(f"      TIMESYNC: {r['timesync_answers']} answers, RTT p50 "
                          f"{r.get('timesync_rtt_p50_ms', math.nan):.2f} ms wall, estimate error p50 / max "
                          f"{r.get('timesync_err_p50_ms', math.nan):.2f} / {r.get('timesync_err_max_ms', math.nan):.2f}"
                          f" ms simulated (bound speedup x RTT/2 p50 {r.get('timesync_bound_p50_ms', math.nan):.2f}; within it + "
                          f"1 tick: {r.get('timesync_within_bound', math.nan):.0%})",
                          flush=True)
    write_json(args.out, {"bench": "clock", "host": platform.node(), "load": os.getloadavg(),
                          "window_wall_s": WINDOW_WALL_S, "runs": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
