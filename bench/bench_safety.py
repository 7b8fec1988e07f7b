"""The safety filter's cost (flight.safety) per vehicle-update at N = 3, 50 and 250, against the formation law's
own cost (flight.formation.FormationSmc.update on the same fleet) measured in the same run.

Two fleets at each N: "clear" (a 5 m grid: no neighbour within range, the filter only looks) and "crowded"
(a 1.1 m grid with random velocities and commands: many constraints, a QP for a share of the vehicles).
The filter runs its compiled dual ascent (flight.safety_kernel); "numpy" is the same filter with the numpy
oracle of the dual ascent, timed in the same run (the compiled kernel's speed-up is their ratio).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import flight.safety as safety
from flight.formation import FormationSmc, LeaderState, SlotReference
from flight.safety import SafetyFilter
from bench import write_json

REPEATS = 5


def _fleet(n: int, pitch_m: float, seed: int):
    rng = np.random.default_rng(seed)
    cols = int(np.ceil(np.sqrt(n)))
    idx = np.arange(n)
    pos = np.column_stack(((idx // cols) * pitch_m, (idx % cols) * pitch_m, -np.ones(n)))
    pos[:, :2] += rng.uniform(-0.05, 0.05, (n, 2))
    vel = rng.normal(0.0, 0.3, (n, 3))
    acc = rng.normal(0.0, 1.0, (n, 3))
    return pos, vel, acc


def _time(fn, calls: int) -> float:
    """Median seconds per call."""
    out = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        out.append((time.perf_counter() - t0) / calls)
    return float(np.median(out))


def measure(n: int, pitch_m: float, calls: int) -> dict:
    pos, vel, acc = _fleet(n, pitch_m, seed=n)
    filt = SafetyFilter()
    out = filt.filter(pos, vel, acc)
    t_filter = _time(lambda: filt.filter(pos, vel, acc), calls)
    compiled = safety.solve_halfspace_qp
    try:
        safety.solve_halfspace_qp = lambda *a, **k: compiled(*a, **k, compiled=False)
        t_numpy = _time(lambda: filt.filter(pos, vel, acc), calls)
    finally:
        safety.solve_halfspace_qp = compiled
    law = FormationSmc()
    m = max(n - 1, 1)
    leader = LeaderState(pos[0], vel[0], np.zeros(3), 0.0, 0.0, 0.0)
    slots = SlotReference(pos[1:] - pos[0] if n > 1 else np.zeros((1, 3)), np.zeros((m, 3)), np.zeros((m, 3)))
    fp, fv = (pos[1:], vel[1:]) if n > 1 else (pos, vel)
    t_law = _time(lambda: law.update(leader, fp, fv, slots), calls)
    return {"n": n, "fleet": "clear" if pitch_m > 3 else "crowded", "changed_fraction": float(out.changed.mean()),
            "constraints": out.constraints, "filter_us_per_vehicle": 1e6 * t_filter / n,
            "numpy_filter_us_per_vehicle": 1e6 * t_numpy / n,
            "formation_us_per_vehicle": 1e6 * t_law / m, "ratio": (t_filter / n) / (t_law / m),
            "numpy_ratio": (t_numpy / n) / (t_law / m)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_safety")
    p.add_argument("--out", type=Path, default=Path("bench/results/safety.json"))
    p.add_argument("--calls", type=int, default=200, help="filter calls per timed run")
    args = p.parse_args(argv)
    rows = [measure(n, pitch, max(10, args.calls * 3 // n if n > 50 else args.calls))
            for n in (3, 50, 250) for pitch in (5.0, 1.1)]
    print(f"{'N':>5} {'fleet':>8} {'changed':>8} {'constraints':>12} {'filter us/veh':>14} {'numpy us/veh':>13}"
          f" {'formation us/veh':>17} {'ratio':>7} {'numpy ratio':>12}")
    for r in rows:
        print(f"{r['n']:>5} {r['fleet']:>8} {r['changed_fraction']:>8.2f} {r['constraints']:>12} "
              f"{r['filter_us_per_vehicle']:>14.2f} {r['numpy_filter_us_per_vehicle']:>13.2f} "
              f"{r['formation_us_per_vehicle']:>17.2f} {r['ratio']:>7.1f} {r['numpy_ratio']:>12.1f}")
    write_json(args.out, {"rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
