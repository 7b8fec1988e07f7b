"""Core benchmark: the fleet's physics + onboard attitude loop + position and formation control, closed
offline, for N = 3, 100 and 1000 vehicles, in simulated seconds per wall second.

Baselines measured in the same run, so the figures read as ratios on any machine: one bare RK4 physics
step of the fleet alone, and pymavlink's raw encode of ATTITUDE_QUATERNION (what a SITL pays per message).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from scenarios.offline import OfflineSwarm
from scenarios.spec import get_builtin


REPEATS = 3
"""Each figure is the median of this many timed runs (a shared 2-core machine is noisy)."""


def _rate(swarm: OfflineSwarm, steps: int) -> float:
    rates = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        for _ in range(steps):
            swarm.step()
        rates.append(steps * swarm.fleet.dt_s / (time.perf_counter() - t0))
    return float(np.median(rates))


def closed_loop(n: int, physics_hz: float, sim_s: float) -> dict:
    spec = get_builtin("paper-s1").replace(name=f"bench-{n}", n_vehicles=n, shape="circle" if n > 3 else "triangle",
                                           spacing_m=2.0, physics_hz=physics_hz)
    steps = int(sim_s * spec.control_hz)
    swarm = OfflineSwarm(spec, horizon_steps=REPEATS * steps + 40)
    for _ in range(20):  # warm up, past the take-off's first instants
        swarm.step()
    rt = _rate(swarm, steps)
    fleet = swarm.fleet
    pwm = fleet.pwm_us.copy()
    phys_rates = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        for _ in range(steps):
            fleet.step(pwm)
        phys_rates.append(steps * fleet.dt_s / (time.perf_counter() - t0))
    phys = float(np.median(phys_rates))
    return {"n": n, "physics_hz": physics_hz, "closed_loop_x_realtime": rt, "physics_only_x_realtime": phys,
            "us_per_vehicle_step": 1e6 / (rt * spec.control_hz * n)}


def pymavlink_encode_rate(count: int = 20000) -> float:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    t0 = time.perf_counter()
    for i in range(count):
        mav.attitude_quaternion_encode(i, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3).pack(mav)
    return count / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_core")
    p.add_argument("--out", type=Path, default=Path("bench/results/core.json"))
    p.add_argument("--sim-seconds", type=float, default=2.0, help="simulated seconds per timed run")
    args = p.parse_args(argv)
    enc = pymavlink_encode_rate()
    rows = []
    for n in (3, 100, 1000):
        for hz in (400.0, 200.0):
            rows.append(closed_loop(n, hz, args.sim_seconds if n < 1000 else args.sim_seconds / 2))
    print(f"pymavlink raw encode (same run): {enc:,.0f} msg/s")
    print(f"{'N':>5} {'physics Hz':>10} {'closed loop xRT':>16} {'physics only xRT':>17} {'us/vehicle-step':>16}"
          f" {'vehicle-steps per encode':>25}")
    for r in rows:
        r["vehicle_steps_per_pymavlink_encode"] = (1e6 / r["us_per_vehicle_step"]) / enc
        print(f"{r['n']:>5} {r['physics_hz']:>10.0f} {r['closed_loop_x_realtime']:>16.1f} "
              f"{r['physics_only_x_realtime']:>17.1f} {r['us_per_vehicle_step']:>16.2f}"
              f" {r['vehicle_steps_per_pymavlink_encode']:>25.2f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"pymavlink_encode_msg_per_s": enc, "rows": rows}, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
