"""`make demo`: a 3-vehicle swarm-sitl and swarm-gcs flying the paper's scenario 1 over UDP on 127.0.0.1.

Starts `swarm-sitl` (its own process) with the vehicles on the scenario's pads, runs `swarm-gcs run` against
it at a speedup that ends the flight within a minute, stops the SITL, and prints where everything is.
Both programs are started as separate processes: this module imports neither.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from link.transport import free_udp_port, free_udp_port_block
from scenarios.mission import build_plan
from scenarios.spec import ScenarioError, load


def stop(proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m scenarios.demo", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.add_argument("--scenario", default="paper-s1")
    p.add_argument("--speedup", type=float, default=2.0, help="SITL speedup (default 2: about 20 s of wall time)")
    p.add_argument("--personality", default="ardupilot", help="ardupilot | px4 | a comma list (mixed swarm)")
    args = p.parse_args(argv)
    try:
        spec = load(args.scenario)
    except ScenarioError as exc:
        print(f"demo: error: {exc}", file=sys.stderr)
        return 2
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    plan = build_plan(spec)
    layout = out / "layout.json"
    layout.write_text(json.dumps(plan.spawn_ned_m.tolist()))
    gcs_port = free_udp_port()
    base_port = free_udp_port_block(spec.n_vehicles)
    py = sys.executable
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    sitl_cmd = [py, "-m", "agents.cli", "-n", str(spec.n_vehicles), "--gcs", f"127.0.0.1:{gcs_port}",
                "--bind", "127.0.0.1", "--base-port", str(base_port), "--layout", str(layout),
                "--speedup", str(args.speedup), "--personality", args.personality,
                "--control-hz", str(spec.control_hz), "--physics-hz", str(spec.physics_hz)]
    for nz in spec.noise:
        sitl_cmd += ["--noise", nz.sitl_arg(), "--seed", str(nz.seed)]
    gcs_cmd = [py, "-m", "gcs.cli", "run", args.scenario, "--out", str(out),
               "--connect", f"udpin:127.0.0.1:{gcs_port}"]
    print(f"demo: swarm-sitl: {spec.n_vehicles} vehicles on 127.0.0.1:{base_port}..{base_port + spec.n_vehicles - 1}"
          f", sending to the GCS at 127.0.0.1:{gcs_port}, speedup {args.speedup:g}")
    sitl_log = open(out / "sitl.log", "w")
    t0 = time.monotonic()
    sitl = subprocess.Popen(sitl_cmd, stdout=sitl_log, stderr=subprocess.STDOUT, env=env)
    rc = 1
    try:
        print(f"demo: swarm-gcs run {args.scenario} --out {out}", flush=True)
        rc = subprocess.call(gcs_cmd, env=env)
    except KeyboardInterrupt:
        print("\ndemo: interrupted; the ground station lands the swarm before it exits", file=sys.stderr)
        rc = 130
    finally:
        src = stop(sitl)
        sitl_log.close()
    wall = time.monotonic() - t0
    print(f"demo: finished in {wall:.0f} s wall (ground station exit code {rc}, SITL exit code {src})")
    for name in ("metrics.json", "flight.tlog", "trajectory_xyz.png", "quaternions.png", "pwm.png", "top_view.png"):
        f = out / name
        print(f"  {'ok' if f.exists() else 'missing':7s} {f}")
    print(f"  log     {out / 'sitl.log'}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
