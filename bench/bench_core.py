"""Core benchmark: the fleet's physics + onboard attitude loop + position and formation control, closed
offline, for N = 3 to 1000 vehicles, in simulated seconds per wall second.

Baselines measured in the same run, so the figures read as ratios on any machine: the same loop on the numpy
path the compiled kernels replaced (tests/physics_oracle.py), the fleet's physics alone, and pymavlink's raw
encode of ATTITUDE_QUATERNION (what a SITL pays per message).  Writes cost_per_vehicle_step.png (log-log)
beside the JSON.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from scenarios.offline import OfflineSwarm
from scenarios.spec import get_builtin
from bench import write_json


REPEATS = 3
"""Each figure is the median of this many timed runs (a shared 2-core machine is noisy)."""
CLOCK = time.process_time
"""CPU time of this process: on a shared, loaded machine wall time measures the neighbours; on a free core the
two agree, so 'x real time' reads as simulated seconds per CPU second."""
CONTROL_HZ = get_builtin("paper-s1").control_hz


def _rate(swarm: OfflineSwarm, steps: int) -> float:
    rates = []
    for _ in range(REPEATS):
        t0 = CLOCK()
        for _ in range(steps):
            swarm.step()
        rates.append(steps * swarm.fleet.dt_s / (CLOCK() - t0))
    return float(np.median(rates))


def _swarm(n: int, physics_hz: float, steps: int, numpy_oracle: bool) -> OfflineSwarm:
    spec = get_builtin("paper-s1").replace(name=f"bench-{n}", n_vehicles=n, shape="circle" if n > 3 else "triangle",
                                           spacing_m=2.0, physics_hz=physics_hz)
    swarm = OfflineSwarm(spec, horizon_steps=REPEATS * steps + 40)
    if numpy_oracle:  # the numpy path the kernels replaced (tests/physics_oracle.py), for the same-run ratio
        from tests.physics_oracle import NumpyAttitudeLqr, NumpyFleet

        swarm.fleet.__class__ = NumpyFleet
        swarm.attitude.__class__ = NumpyAttitudeLqr
    for _ in range(20):  # warm up (and compile), past the take-off's first instants
        swarm.step()
    return swarm


def closed_loop(n: int, physics_hz: float, sim_s: float) -> dict:
    steps = max(1, int(sim_s * CONTROL_HZ))
    swarm = _swarm(n, physics_hz, steps, numpy_oracle=False)
    rt = _rate(swarm, steps)
    numpy_rt = _rate(_swarm(n, physics_hz, steps, numpy_oracle=True), steps)
    fleet = swarm.fleet
    pwm = fleet.pwm_us.copy()
    phys_rates = []
    for _ in range(REPEATS):
        t0 = CLOCK()
        for _ in range(steps):
            fleet.step(pwm)
        phys_rates.append(steps * fleet.dt_s / (CLOCK() - t0))
    phys = float(np.median(phys_rates))
    return {"n": n, "physics_hz": physics_hz, "closed_loop_x_realtime": rt, "numpy_closed_loop_x_realtime": numpy_rt,
            "speedup_vs_numpy": rt / numpy_rt, "physics_only_x_realtime": phys,
            "us_per_vehicle_step": 1e6 / (rt * CONTROL_HZ * n),
            "numpy_us_per_vehicle_step": 1e6 / (numpy_rt * CONTROL_HZ * n)}


def plot_cost(rows: list[dict], path: Path) -> None:
    """Cost per vehicle-step against N, log-log, compiled and numpy (physics at 400 Hz)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = sorted((x for x in rows if x["physics_hz"] == 400.0), key=lambda x: x["n"])
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.loglog([x["n"] for x in r], [x["us_per_vehicle_step"] for x in r], "o-", label="offline loop, compiled kernels")
    ax.loglog([x["n"] for x in r], [x["numpy_us_per_vehicle_step"] for x in r], "s--", label="offline loop, numpy")
    ax.set_xlabel("vehicles N")
    ax.set_ylabel("CPU us per vehicle-step (control period)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    ax.set_title("offline closed loop: cost per vehicle-step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def pymavlink_encode_rate(count: int = 20000) -> float:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    t0 = CLOCK()
    for i in range(count):
        mav.attitude_quaternion_encode(i, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3).pack(mav)
    return count / (CLOCK() - t0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_core")
    p.add_argument("--out", type=Path, default=Path("bench/results/core.json"))
    p.add_argument("--sim-seconds", type=float, default=2.0, help="simulated seconds per timed run")
    args = p.parse_args(argv)
    enc = pymavlink_encode_rate()
    rows = []
    for n in (3, 10, 30, 100, 300, 1000):
        for hz in ((400.0, 200.0) if n in (3, 100, 1000) else (400.0,)):
            rows.append(closed_loop(n, hz, args.sim_seconds if n < 1000 else args.sim_seconds / 2))
    print(f"pymavlink raw encode (same run): {enc:,.0f} msg/s")
    print(f"{'N':>5} {'physics Hz':>10} {'closed loop xRT':>16} {'numpy xRT':>10} {'x numpy':>8}"
          f" {'physics only xRT':>17} {'us/vehicle-step':>16} {'vehicle-steps per encode':>25}")
    for r in rows:
        r["vehicle_steps_per_pymavlink_encode"] = (1e6 / r["us_per_vehicle_step"]) / enc
        print(f"{r['n']:>5} {r['physics_hz']:>10.0f} {r['closed_loop_x_realtime']:>16.1f} "
              f"{r['numpy_closed_loop_x_realtime']:>10.1f} {r['speedup_vs_numpy']:>8.2f} "
              f"{r['physics_only_x_realtime']:>17.1f} {r['us_per_vehicle_step']:>16.2f}"
              f" {r['vehicle_steps_per_pymavlink_encode']:>25.2f}")
    print("targets (issue 13): N = 3 >= 100x real time, N = 1000 >= 20x, both >= 5x the numpy path")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    plot = args.out.with_name("cost_per_vehicle_step.png")
    plot_cost(rows, plot)
    print(f"wrote {plot}")
    write_json(args.out, {"pymavlink_encode_msg_per_s": enc, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
