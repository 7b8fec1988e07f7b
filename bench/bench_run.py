"""Whole-run benchmark: `swarm-sim run` of a circle of 100 and of 1000 vehicles (the paper-s1 mission, spacing
2 m, plots included), wall time and peak RSS, against a plain numpy reproduction of the paper's loop run in the
same bench for the same vehicles and simulated time (`plain_numpy_run`, below: what a user would write without
this project: the fleet vectorised in numpy, the same model, RK4 at 400 Hz, attitude LQR, position LQR towards
each vehicle's slot, every position recorded, the closest pair per sample with scipy's cKDTree at the end).

    python -m bench.bench_run --out bench/results/run.json [--sizes 100,1000]

Targets (issue 13): 1000 vehicles complete with metrics in under 3 GB, 100 in under 1 GB; the whole run at least
3x faster than the plain numpy reproduction.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench import write_json


def circle_toml(n: int) -> str:
    return f'base = "paper-s1"\nname = "circle-{n}"\nn_vehicles = {n}\nshape = "circle"\nspacing_m = 2.0\n'


def plain_numpy_run(n: int, sim_s: float) -> dict:
    """The baseline: a straightforward numpy reproduction of the paper's closed loop for n vehicles."""
    from scipy.linalg import solve_continuous_are
    from scipy.spatial import cKDTree

    from model.airframe import Airframe

    af = Airframe()
    m, g, j = af.mass_kg, af.gravity_m_s2, af.inertia_diag
    kt, tau_m, w_max, t_max = af.k_thrust_n_per_rad2_s2, af.motor_time_constant_s, af.max_rotor_speed_rad_s, \
        af.max_rotor_thrust_n
    mix, mix_inv = af.mixer_matrix, af.mixer_inverse

    def lqr(a, b, q, r):
        p = solve_continuous_are(a, b, q, r)
        return np.linalg.solve(r, b.T @ p)

    a_att = np.zeros((6, 6))
    a_att[0:3, 3:6] = 0.5 * np.eye(3)
    b_att = np.zeros((6, 3))
    b_att[3:6] = np.diag(1.0 / j)
    k_att = lqr(a_att, b_att, np.diag([250.0, 250.0, 62.5, 0.05, 0.05, 0.05]), 1e3 * np.eye(3))
    a_pos = np.zeros((6, 6))
    a_pos[0:3, 3:6] = np.eye(3)
    b_pos = np.zeros((6, 3))
    b_pos[3:6] = np.eye(3)
    k_pos = lqr(a_pos, b_pos, np.diag([81.0, 81.0, 81.0, 10.0, 10.0, 10.0]), np.eye(3))
    ang = 2.0 * np.pi * np.arange(n) / n
    radius = 2.0 / (2.0 * np.sin(np.pi / n)) if n > 1 else 0.0
    slots = np.column_stack((radius * np.cos(ang), radius * np.sin(ang), np.zeros(n)))
    pos = slots * (0.8 / 2.0)
    vel, omega = np.zeros((n, 3)), np.zeros((n, 3))
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    rotor = np.zeros((n, 4))
    dt, sub = 1.0 / 200.0, 2
    k_steps = int(round(sim_s / dt))
    log = np.zeros((k_steps, n, 3))

    def qmul(p, r):
        pw, px, py, pz = p.T
        rw, rx, ry, rz = r.T
        return np.column_stack((pw * rw - px * rx - py * ry - pz * rz, pw * rx + px * rw + py * rz - pz * ry,
                                pw * ry - px * rz + py * rw + pz * rx, pw * rz + px * ry - py * rx + pz * rw))

    def deriv(pos, vel, q, omega, rotor, w_cmd):
        thrust = kt * rotor ** 2
        wrench = thrust @ mix.T
        zb = np.column_stack((2 * (q[:, 1] * q[:, 3] + q[:, 0] * q[:, 2]), 2 * (q[:, 2] * q[:, 3] - q[:, 0] * q[:, 1]),
                              q[:, 0] ** 2 - q[:, 1] ** 2 - q[:, 2] ** 2 + q[:, 3] ** 2))
        acc = -zb * wrench[:, :1] / m + np.array([0.0, 0.0, g])
        dq = 0.5 * qmul(q, np.column_stack((np.zeros(n), omega)))
        dw = (wrench[:, 1:] - np.cross(omega, omega * j)) / j
        return vel, acc, dq, dw, (w_cmd - rotor) / tau_m

    for k in range(k_steps):
        t = k * dt
        ref = np.array([min(0.5 * max(t - 10.0, 0.0), 10.0), 0.0, -min(t, 1.0)])
        target = ref + slots * min(1.0, 0.4 + 0.1 * t)
        a_cmd = -(np.hstack((pos - target, vel)) @ k_pos.T)
        f = m * (a_cmd - np.array([0.0, 0.0, g]))
        thrust_cmd = np.linalg.norm(f, axis=1)
        zd = -f / np.maximum(thrust_cmd, 1e-9)[:, None]
        axis = np.cross(np.array([0.0, 0.0, 1.0]), zd)
        s = np.linalg.norm(axis, axis=1)
        angle = np.arctan2(s, zd[:, 2])
        axis = axis / np.maximum(s, 1e-12)[:, None]
        qd = np.column_stack((np.cos(angle / 2), axis * np.sin(angle / 2)[:, None]))
        qe = qmul(qd * np.array([1.0, -1.0, -1.0, -1.0]), q)
        qe[qe[:, 0] < 0] *= -1.0
        tau = -(np.hstack((qe[:, 1:], omega)) @ k_att.T) + np.cross(omega, omega * j)
        rotor_t = np.clip(np.column_stack((thrust_cmd, tau)) @ mix_inv.T, 0.0, t_max)
        w_cmd = w_max * np.sqrt(rotor_t / t_max)
        for _ in range(sub):
            h = dt / sub
            x0 = (pos, vel, q, omega, rotor)
            k1 = deriv(*x0, w_cmd)
            k2 = deriv(*(a + 0.5 * h * b for a, b in zip(x0, k1)), w_cmd)
            k3 = deriv(*(a + 0.5 * h * b for a, b in zip(x0, k2)), w_cmd)
            k4 = deriv(*(a + h * b for a, b in zip(x0, k3)), w_cmd)
            pos, vel, q, omega, rotor = (a + h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4)
                                         for a, b1, b2, b3, b4 in zip(x0, k1, k2, k3, k4))
            q = q / np.linalg.norm(q, axis=1, keepdims=True)
            below = pos[:, 2] > 0.0
            pos[below, 2] = 0.0
            vel[below] = 0.0
        log[k] = pos
    d_min = min(float(cKDTree(p).query(p, k=2)[0][:, 1].min()) for p in log) if n > 1 else math.inf
    return {"min_pair_distance_m": d_min, "final_error_m": float(np.max(np.linalg.norm(pos - target, axis=1)))}


def _measure(cmd: list[str]) -> dict:
    """Wall time, CPU time and peak RSS of one child process (on a loaded shared machine compare CPU times)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return {"wall_s": time.perf_counter() - t0, "cpu_s": usage.ru_utime + usage.ru_stime,
            "peak_rss_mb": usage.ru_maxrss / 1024.0,
            "exit_code": proc.returncode, "stdout": out[-400:]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_run")
    p.add_argument("--out", type=Path, default=Path("bench/results/run.json"))
    p.add_argument("--sizes", default="100,1000")
    p.add_argument("--baseline", nargs=2, type=float, metavar=("N", "SIM_S"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.baseline:  # the child that runs the plain numpy reproduction
        print(json.dumps(plain_numpy_run(int(args.baseline[0]), args.baseline[1])))
        return 0
    from scenarios.mission import build_plan
    from scenarios.spec import load

    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-run-") as tmp:
        for n in (int(x) for x in args.sizes.split(",")):
            toml = Path(tmp) / f"circle-{n}.toml"
            toml.write_text(circle_toml(n))
            sim_s = build_plan(load(str(toml))).t_end_s
            ours = _measure([sys.executable, "-m", "scenarios.cli", "run", str(toml), "--out", f"{tmp}/out-{n}",
                             "--quiet"])
            metrics = json.loads((Path(tmp) / f"out-{n}" / "metrics.json").read_text())
            base = _measure([sys.executable, "-m", "bench.bench_run", "--baseline", str(n), str(sim_s)])
            rows.append({"n": n, "sim_s": sim_s, "swarm_sim_wall_s": ours["wall_s"],
                         "swarm_sim_cpu_s": ours["cpu_s"],
                         "swarm_sim_peak_rss_mb": ours["peak_rss_mb"], "swarm_sim_exit_code": ours["exit_code"],
                         "outcome": metrics["outcome"], "metrics_wall_s": metrics.get("wall_s"),
                         "baseline_wall_s": base["wall_s"], "baseline_cpu_s": base["cpu_s"],
                         "baseline_peak_rss_mb": base["peak_rss_mb"], "speedup_vs_baseline": base["cpu_s"] / ours["cpu_s"]})
    print(f"{'N':>5} {'sim s':>7} {'swarm-sim wall/CPU s':>21} {'peak RSS MB':>12} {'outcome':>9} "
          f"{'plain numpy wall/CPU s':>23} {'its RSS MB':>11} {'x faster (CPU)':>15}")
    for r in rows:
        print(f"{r['n']:>5} {r['sim_s']:>7.1f} {r['swarm_sim_wall_s']:>12.1f}/{r['swarm_sim_cpu_s']:<8.1f} "
              f"{r['swarm_sim_peak_rss_mb']:>12.0f} {r['outcome']:>9} {r['baseline_wall_s']:>14.1f}/"
              f"{r['baseline_cpu_s']:<8.1f} {r['baseline_peak_rss_mb']:>11.0f} {r['speedup_vs_baseline']:>15.2f}")
    print("targets (issue 13): 1000 vehicles < 3 GB, 100 < 1 GB; >= 3x faster than the plain numpy reproduction")
    write_json(args.out, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
