"""swarm-gcs benchmark: CPU per vehicle-update, telemetry-to-setpoint latency, the largest real-time fleet and
the highest speedup of paper-s1, each against pymavlink's raw decode throughput measured in the same run.

    python -m bench.bench_gcs --out bench/results/gcs.json [--quick] [--speedups 10,20,40] [--against REV]

1. Fleet load (N = 3, 50, 200, and more up to 250 for the real-time search), at 50 and 200 Hz: N fake
   vehicles (tests.fake_swarm.FakeSwarm, each on its own UDP socket on 127.0.0.1) flying the scenario's formation
   (the leader on its trajectory, N-1 followers on a circle), the GCS's real code path: UDP receive, pymavlink
   decode of LOCAL_POSITION_NED + ATTITUDE_QUATERNION (+ SERVO_OUTPUT_RAW at 25 Hz, HEARTBEAT, ...), fleet
   update, vectorised LQR + SMC, SET_ATTITUDE_TARGET encode and send, recording.  Vehicles and GCS are stepped in
   turn in one process; only the GCS's poll + mission step is timed (process CPU time).
   - CPU per vehicle-update: GCS CPU / (ticks x N); one vehicle-update = one fresh position -> one setpoint.
   - latency: from the end of a tick's telemetry burst to each vehicle's setpoint leaving the GCS (wall), p50/p99;
     the GCS's own processing delay (the kernel's loopback hop is not included).
   - real time: the GCS holds N at a rate when its CPU per tick is below the period (20 ms at 50 Hz, 5 ms at
     200 Hz); reported is the largest N measured that does (sysids limit N to 250).
   - --against REV: the same fleet loads, alternated with these, by the code of git revision REV (a temporary
     worktree, this bench's `--sizes` run there in its own process for each N): the ratio of this code's CPU
     per vehicle-update to REV's, measured in the same run.
2. pymavlink raw decode: parse_buffer of pre-encoded LOCAL_POSITION_NED frames, one per call, msgs/s.
3. The highest speedup of paper-s1 with 3 vehicles over UDP: swarm-sitl (its own process) and swarm-gcs run at
   each speedup of --speedups; a speedup is held when the mission completes within the core issue's thresholds
   with the acceptance's 2x slack; the speedup reported is the one achieved (the leader's telemetry stamps
   against their arrival times in the tlog), which falls below the requested one when the SITL cannot keep up.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from link.transport import free_udp_port
from bench import write_json

ROOT = Path(__file__).resolve().parents[1]


def raw_decode_rate(seconds: float = 1.0) -> float:
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [enc.local_position_ned_encode(i, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3).pack(enc) for i in range(1000)]
    dec = mavlink.MAVLink(None)
    dec.robust_parsing = True
    n = 0
    t0 = time.process_time()
    while time.process_time() - t0 < seconds:
        for f in frames:
            dec.parse_buffer(f)
        n += len(frames)
    return n / (time.process_time() - t0)


def fleet_load(n: int, rate_hz: float, ticks: int, *, attach=None, cpu_clock=time.process_time,
               handover=None, telemetry_hz: float = 25.0, lean: bool = True) -> dict:
    """attach(station, mission) -> (tick, detach), when given, is attached once flying; tick() runs in the timed
    part of every loop turn (bench_web: the web view's hook), detach() at the end.  cpu_clock: what is timed.
    handover(station, mission, swarm, clock), when given, takes over once flying instead of the timed loop (its
    result is returned; clock: [the station's wall time], which it drives); everything is closed after it.
    telemetry_hz: the position and attitude stream rate the mission asks of each vehicle.  lean=False: the
    ground station as it was before its lean loop (every frame decoded and every setpoint encoded by pymavlink,
    a turn draining up to 4,096 datagrams), the baseline measured in the same run."""
    from gcs.link import GcsLink
    from gcs.mission import Mission, MissionConfig, Phase
    from gcs.station import Station
    from tests.fake_swarm import FakeSwarm
    from link.transport import UdpTransport
    from scenarios.mission import build_plan
    from scenarios.spec import load

    spec = load("paper-s1").replace(n_vehicles=n, shape="triangle" if n <= 3 else "circle", spacing_m=2.0,
                                    control_hz=200.0, physics_hz=400.0)
    plan = build_plan(spec)
    clock = [0.0]
    link = GcsLink.open(["udpin:127.0.0.1:0"])
    gcs_addr = ("127.0.0.1", link.channels[0].transport.local_address[1])
    st = Station(link, wall_clock=lambda: clock[0], lost_timeout_s=5.0, wall_timeout_s=60.0)
    vehicles = [UdpTransport(("127.0.0.1", 0)) for _ in range(n)]
    swarm = FakeSwarm(vehicles, gcs_addr, spawn_ned_m=plan.spawn_ned_m)
    m = Mission(st, spec, MissionConfig(control_hz=rate_hz, telemetry_hz=telemetry_hz, wait_timeout_s=60.0,
                                        setup_timeout_s=60.0))
    if not lean:
        from gcs.link import POLL_MAX_DATAGRAMS

        link.batch_min_datagrams = None
        st.turn_max_datagrams = POLL_MAX_DATAGRAMS
        m.commander.batch_min_setpoints = None
    sent_at: dict[int, float] = {}
    orig_send, orig_batch = link.send, link.send_batch

    def send(msg, target=0):
        if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            sent_at[target] = time.perf_counter()
        return orig_send(msg, target)

    def send_batch(name, targets, **fields):
        orig_batch(name, targets, **fields)
        t = time.perf_counter()  # the batch's frames leave together
        for target in targets:
            sent_at[target] = t

    link.send, link.send_batch = send, send_batch
    dt = 1.0 / rate_hz
    detach = None
    try:
        # set up, arm and take off (not timed); bounded
        for _ in range(int(60.0 / dt)):
            swarm.step(dt)
            clock[0] = swarm.t_s
            m.step(st.poll())
            while st.link.backlog:  # the turns that read the rest of the tick's datagrams
                m.step(st.poll())
            if m.phase == Phase.FLY and m.mission_time() > 0.5 or m.finished:
                break
        if m.phase != Phase.FLY:
            return {"n": n, "rate_hz": rate_hz, "error": m.error or f"not flying ({m.phase.value})"}
        if handover is not None:
            return handover(st, m, swarm, clock)
        tick, detach = attach(st, m) if attach is not None else (None, None)
        cpu = 0.0
        lat: list[float] = []
        updates = 0
        for _ in range(ticks):
            swarm.step(dt)
            clock[0] = swarm.t_s
            sent_at.clear()
            t_burst = time.perf_counter()
            c0 = cpu_clock()
            while True:  # one tick's telemetry: as many turns of the loop as it takes to read it
                fresh = st.poll()
                m.step(fresh)
                if tick is not None:
                    tick()
                updates += len(fresh)
                if not st.link.backlog:
                    break
            cpu += cpu_clock() - c0
            lat.extend(t - t_burst for t in sent_at.values())
        lat_a = np.array(lat) if lat else np.array([np.nan])
        per_tick = cpu / ticks
        return {"n": n, "rate_hz": rate_hz, "ticks": ticks, "vehicle_updates": updates,
                "cpu_us_per_vehicle_update": 1e6 * cpu / max(updates, 1),
                "cpu_ms_per_tick": 1e3 * per_tick, "period_ms": 1e3 * dt,
                "real_time": per_tick < dt,
                "latency_p50_ms": 1e3 * float(np.percentile(lat_a, 50)),
                "latency_p99_ms": 1e3 * float(np.percentile(lat_a, 99)),
                "phase": m.phase_label()}
    finally:
        if detach is not None:
            detach()
        st.close()
        for tr in vehicles:
            tr.close()


def speedup_run(speedup: float, work: Path) -> dict:
    from scenarios.mission import build_plan
    from scenarios.spec import load

    spec = load("paper-s1")
    pads = work / "pads.json"
    pads.write_text(json.dumps(build_plan(spec).spawn_ned_m.tolist()))
    port = free_udp_port()
    base = free_udp_port()
    sitl = subprocess.Popen([sys.executable, "-m", "agents.cli", "-n", "3", "--gcs", f"127.0.0.1:{port}",
                             "--bind", "127.0.0.1", "--base-port", str(base), "--layout", str(pads),
                             "--speedup", str(speedup), "--quiet", "--duration", "300"],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    out = work / f"s{speedup:g}"
    t0 = time.perf_counter()
    try:
        gcs = subprocess.run([sys.executable, "-m", "gcs.cli", "run", "paper-s1", "--out", str(out), "--connect",
                              f"udpin:127.0.0.1:{port}", "--quiet", "--no-plots", "--wait-timeout", "30"],
                             cwd=ROOT, capture_output=True, text=True, timeout=300)
    finally:
        sitl.terminate()
        try:
            sitl.wait(timeout=5)
        except subprocess.TimeoutExpired:
            sitl.kill()
    wall = time.perf_counter() - t0
    try:
        mt = json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError):
        return {"speedup": speedup, "held": False, "error": gcs.stderr.strip()[-200:]}
    ok = (gcs.returncode == 0 and mt.get("outcome") == "COMPLETE"
          and (mt.get("leader_tracking_rms_m") or 1) < 0.02 and (mt.get("leader_tracking_max_m") or 1) < 0.06
          and (mt.get("formation_settle_s") or 99) < 30 and (mt.get("formation_rms_m") or 1) < 0.02
          and (mt.get("formation_max_m") or 1) < 0.10)
    achieved = achieved_speedup(out / "flight.tlog")
    keys = ("leader_tracking_rms_m", "leader_tracking_max_m", "formation_settle_s", "formation_rms_m",
            "formation_max_m", "min_pair_distance_m", "gcs_command_lag_p99_s", "outcome")
    return {"speedup": speedup, "achieved_speedup": achieved, "held": bool(ok), "wall_s": wall,
            **{k: mt.get(k) for k in keys}}


def achieved_speedup(tlog: Path) -> float | None:
    """Simulated seconds per wall second actually run: the leader's LOCAL_POSITION_NED stamps against their
    arrival times in the tlog (the SITL runs below the requested speedup when the machine cannot keep up)."""
    from pymavlink import mavutil

    try:
        log = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega")
    except OSError:
        return None
    first = last = None
    while (m := log.recv_match(type="LOCAL_POSITION_NED", blocking=False)) is not None:
        if m.get_srcSystem() != 1:
            continue
        if first is None:
            first = (m.time_boot_ms, m._timestamp)
        last = (m.time_boot_ms, m._timestamp)
    if first is None or last[1] <= first[1]:
        return None
    return (last[0] - first[0]) * 1e-3 / (last[1] - first[1])


def fleet_load_at(rev_tree: Path, n: int, rate_hz: float) -> dict:
    """This bench's fleet load of N at rate_hz by the code checked out in rev_tree (its own process)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "r.json"
        subprocess.run([sys.executable, "-m", "bench.bench_gcs", "--sizes", str(n), "--rates", f"{rate_hz:g}",
                        "--speedups", "", "--out", str(out)], cwd=rev_tree, capture_output=True, text=True,
                       timeout=900, env=dict(os.environ, PYTHONPATH=str(rev_tree)))
        try:
            rows = json.loads(out.read_text())["fleet"]
        except (OSError, ValueError, KeyError):
            return {"n": n, "rate_hz": rate_hz, "error": "the revision's bench did not run"}
    return rows[0]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_gcs")
    p.add_argument("--out", type=Path, default=Path("bench/results/gcs.json"))
    p.add_argument("--quick", action="store_true", help="fewer ticks, N = 3, 50, 200 only, no speedup runs")
    p.add_argument("--speedups", default="10,20,40", help="paper-s1 speedups to try over UDP ('' for none)")
    p.add_argument("--sizes", default=None, help="fleet sizes (default 3,50,100,200,250; --quick 3,50,200)")
    p.add_argument("--rates", default="50,200", help="control rates, Hz")
    p.add_argument("--against", default=None, metavar="REV",
                   help="also run each fleet load by git revision REV (a temporary worktree), alternated")
    args = p.parse_args(argv)
    rev_tree = None
    if args.against:
        rev_tree = Path(tempfile.mkdtemp(prefix="bench_gcs_rev_"))
        subprocess.run(["git", "worktree", "add", "--detach", str(rev_tree), args.against], cwd=ROOT, check=True,
                       capture_output=True)
    ticks = 100 if args.quick else 300
    result: dict = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                                "load_avg": os.getloadavg()}}
    decode = raw_decode_rate(0.5 if args.quick else 1.0)
    result["pymavlink_raw_decode_msgs_per_s"] = decode
    rows = []
    sizes = ([int(x) for x in args.sizes.split(",")] if args.sizes else [3, 50, 200] if args.quick
             else [3, 50, 100, 200, 250])
    rates = [float(x) for x in args.rates.split(",")]
    before = []  # the same fleet before the lean loop (pymavlink every frame, 4,096-datagram turns), same run
    for rate in rates:
        for n in sizes:
            k = ticks if n <= 50 else max(60, ticks // 3)
            rev = fleet_load_at(rev_tree, n, rate) if rev_tree is not None else None
            b = fleet_load(n, rate, k, lean=False)
            r = fleet_load(n, rate, k)
            if rev is not None and "cpu_us_per_vehicle_update" in rev and "cpu_us_per_vehicle_update" in r:
                r["against_cpu_us_per_vehicle_update"] = rev["cpu_us_per_vehicle_update"]
                r["cpu_ratio_to_against"] = r["cpu_us_per_vehicle_update"] / rev["cpu_us_per_vehicle_update"]
            if "cpu_us_per_vehicle_update" in r:
                r["vs_raw_decode"] = (1e6 / r["cpu_us_per_vehicle_update"]) / decode
                if "cpu_us_per_vehicle_update" in b:
                    r["before_cpu_us_per_vehicle_update"] = b["cpu_us_per_vehicle_update"]
                    r["before_latency_p99_ms"] = b["latency_p99_ms"]
                    r["cpu_ratio_to_before"] = r["cpu_us_per_vehicle_update"] / b["cpu_us_per_vehicle_update"]
            rows.append(r)
            before.append(b)
            print(json.dumps(r), flush=True)
    result["fleet"] = rows
    result["fleet_before_lean_loop"] = before
    if rev_tree is not None:
        result["against"] = args.against
        subprocess.run(["git", "worktree", "remove", "--force", str(rev_tree)], cwd=ROOT, capture_output=True)
    for rate in rates:
        held = [r["n"] for r in rows if r["rate_hz"] == rate and r.get("real_time")]
        result[f"largest_real_time_n_at_{rate:g}hz"] = max(held) if held else 0
    speedups = [float(s) for s in args.speedups.split(",") if s.strip()] if not args.quick else []
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for s in speedups:
            r = speedup_run(s, Path(tmp))
            runs.append(r)
            print(json.dumps(r), flush=True)
    result["paper_s1_speedups"] = runs
    held = [r["achieved_speedup"] or 0.0 for r in runs if r["held"]]
    result["highest_speedup_held"] = max(held) if held else None  # achieved, not requested

    print()
    print(f"pymavlink raw decode: {decode / 1e3:.0f} k msgs/s (one core)")
    print(f"{'N':>4} {'Hz':>4} {'us/vehicle-update':>18} {'before':>7} {'ratio':>6} {'updates/s':>10} "
          f"{'x raw decode':>12} {'ms/tick':>8} {'period':>6} {'RT':>3} {'lat p50 ms':>10} {'p99 ms':>7} {'before':>7}")
    nan = float("nan")
    for r in rows:
        if "error" in r:
            print(f"{r['n']:>4} {r['rate_hz']:>4.0f}  error: {r['error']}")
            continue
        ups = 1e6 / r["cpu_us_per_vehicle_update"]
        print(f"{r['n']:>4} {r['rate_hz']:>4.0f} {r['cpu_us_per_vehicle_update']:>18.1f} "
              f"{r.get('before_cpu_us_per_vehicle_update', nan):>7.1f} {r.get('cpu_ratio_to_before', nan):>6.2f} "
              f"{ups:>10.0f} {r['vs_raw_decode']:>12.3f} {r['cpu_ms_per_tick']:>8.2f} {r['period_ms']:>6.1f} "
              f"{'yes' if r['real_time'] else 'no':>3} {r['latency_p50_ms']:>10.2f} {r['latency_p99_ms']:>7.2f} "
              f"{r.get('before_latency_p99_ms', nan):>7.2f}")
    print("(before: the same fleet in the same run before the lean loop: pymavlink for every frame and setpoint, "
          "turns of up to 4,096 datagrams; ratio: lean / before)")
    for r in rows:
        if "cpu_ratio_to_against" in r:
            print(f"N = {r['n']:>3} at {r['rate_hz']:g} Hz: {r['cpu_us_per_vehicle_update']:.1f} us per vehicle-update, "
                  f"{args.against}: {r['against_cpu_us_per_vehicle_update']:.1f} (ratio {r['cpu_ratio_to_against']:.2f})")
    print("largest N in real time: " + ", ".join(f"{result[f'largest_real_time_n_at_{r:g}hz']} at {r:g} Hz"
                                                 for r in rates) + " (of those measured)")
    for r in runs:
        print(f"paper-s1 at {r['speedup']:g}x requested over UDP: {'held' if r['held'] else 'NOT held'}  "
              + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items()
                          if k not in ("speedup", "held")))
    write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
