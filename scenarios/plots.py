"""Paper-style figures (the paper's Figs. 7-11): x, y, z of every UAV against time with the references, the
quaternions, the four PWM signals of every UAV, and a top view.  Matplotlib with the Agg backend, no
screen needed.  Positions are plotted in the paper's axes (x north, y left, z up: `model.geometry`)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from model.geometry import ned_to_paper_zup


MAX_PANELS = 8
"""Vehicles shown in the per-vehicle figures (quaternions, PWM)."""
MAX_TRACES = 24
"""Vehicles shown in the x, y, z time series."""
MAX_POINTS = 2000
"""Samples drawn per curve at most (every d-th sample of a longer series)."""


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _per_vehicle_figure(plt, n: int, draw, title: str, path: Path) -> Path:
    """One panel per vehicle, stacked, sharing the time axis; `draw(ax, i)` fills panel i."""
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.3 * n + 0.6), sharex=True, squeeze=False)
    for i in range(n):
        draw(axes[i, 0], i)
        axes[i, 0].grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=7, ncol=4)
    axes[0, 0].set_title(title)
    axes[-1, 0].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def paper_figures(out_dir: Path, *, t_s: np.ndarray, pos_ned_m: np.ndarray, q_wxyz: np.ndarray, pwm_us: np.ndarray,
                  leader_ref_ned_m: np.ndarray | None = None, follower_target_ned_m: np.ndarray | None = None,
                  title: str = "", names: list[str] | None = None, motor_labels=("m1 FL", "m2 FR", "m3 RR", "m4 RL"),
                  pwm_t_s: np.ndarray | None = None, safety_changed: np.ndarray | None = None,
                  obstacles=()) -> list[Path]:
    """Write trajectory_xyz.png, quaternions.png, pwm.png and top_view.png; return their paths.

    The top view marks where the safety filter changed a command (safety_changed (K, N) bool, on t_s) and
    draws the static obstacles (flight.safety Cylinder and Box).

    pos_ned_m (K, N, 3), q_wxyz (K, N, 4), pwm_us (K', N, 4) sampled at pwm_t_s (default t_s).  A large fleet
    shows its first MAX_PANELS vehicles in the per-vehicle figures and its first MAX_TRACES in the time
    series (the top view shows every vehicle).
    """
    plt = _plt()
    out_dir.mkdir(parents=True, exist_ok=True)
    every = max(1, -(-t_s.shape[0] // MAX_POINTS))  # what is only drawn is decimated
    if safety_changed is not None and safety_changed.shape[0]:
        safety_changed = np.logical_or.reduceat(safety_changed, np.arange(0, safety_changed.shape[0], every), axis=0)
    t_s, pos_ned_m, q_wxyz = t_s[::every], pos_ned_m[::every], q_wxyz[::every]
    leader_ref_ned_m = None if leader_ref_ned_m is None else leader_ref_ned_m[::every]
    follower_target_ned_m = None if follower_target_ned_m is None else follower_target_ned_m[::every]
    every_pwm = max(1, -(-pwm_us.shape[0] // MAX_POINTS))
    pwm_us = pwm_us[::every_pwm]
    pwm_t_s = None if pwm_t_s is None else pwm_t_s[::every_pwm]
    n_all = pos_ned_m.shape[1]
    names = names or (["leader"] + [f"follower {i}" for i in range(1, n_all)])
    n = min(n_all, MAX_TRACES)
    n_panels = min(n_all, MAX_PANELS)
    shown = "" if n_all <= MAX_PANELS else f" (the first {n_panels} of {n_all} vehicles)"
    p = ned_to_paper_zup(pos_ned_m)
    ref = ned_to_paper_zup(leader_ref_ned_m) if leader_ref_ned_m is not None else None
    tgt = ned_to_paper_zup(follower_target_ned_m) if follower_target_ned_m is not None else None
    written = []

    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for k, label in enumerate(("x (m)", "y (m)", "z (m)")):
        ax = axes[k]
        for i in range(n):
            ax.plot(t_s, p[:, i, k], label=names[i], lw=1.2)
        if ref is not None:
            ax.plot(t_s, ref[:, k], "k--", lw=0.9, label="leader reference")
        if tgt is not None:
            for j in range(min(tgt.shape[1], n - 1)):
                ax.plot(t_s, tgt[:, j, k], ":", color="gray", lw=0.9, label="slot" if j == 0 else None)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=7, ncol=3)
    traces = "" if n_all <= MAX_TRACES else f", the first {n} of {n_all} vehicles"
    axes[0].set_title(f"{title}: swarm trajectory along x, y and z (paper Figs. 7-9; z up{traces})")
    axes[-1].set_xlabel("t (s)")
    fig.tight_layout()
    written.append(out_dir / "trajectory_xyz.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)

    def quaternions(ax, i):
        for c, lab in enumerate(("q0", "q1", "q2", "q3")):
            ax.plot(t_s, q_wxyz[:, i, c], label=lab, lw=1.0)
        ax.set_ylabel(names[i])

    tp = t_s if pwm_t_s is None else pwm_t_s

    def pwm(ax, i):
        for c in range(4):
            ax.plot(tp, pwm_us[:, i, c], label=motor_labels[c], lw=0.8)
        ax.set_ylabel(f"{names[i]}\nPWM (us)")
        ax.set_ylim(950, 2050)

    written.append(_per_vehicle_figure(plt, n_panels, quaternions, f"{title}: unit quaternions (paper Fig. 10){shown}",
                                       out_dir / "quaternions.png"))
    written.append(_per_vehicle_figure(plt, n_panels, pwm,
                                       f"{title}: ESC inputs, 1000-2000 us (paper Fig. 11){shown}", out_dir / "pwm.png"))

    fig, ax = plt.subplots(figsize=(7, 7))
    for i in range(n_all):
        ax.plot(p[:, i, 1], p[:, i, 0], label=names[i], lw=1.2)
        ax.plot(p[0, i, 1], p[0, i, 0], "o", ms=4, color=ax.lines[-1].get_color())
    if ref is not None:
        ax.plot(ref[:, 1], ref[:, 0], "k--", lw=0.9, label="leader reference")
    if safety_changed is not None and safety_changed.any():
        k_i, v_i = np.nonzero(safety_changed[:p.shape[0]])
        ax.plot(p[k_i, v_i, 1], p[k_i, v_i, 0], ".", color="red", ms=2, alpha=0.5, label="safety filter acted")
    _draw_obstacles(plt, ax, obstacles)
    ax.set_xlabel("y (m, left)")
    ax.set_ylabel("x (m, north)")
    ax.invert_xaxis()
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    if n_all <= MAX_TRACES:
        ax.legend(fontsize=7)
    ax.set_title(f"{title}: top view (start marked o)")
    fig.tight_layout()
    written.append(out_dir / "top_view.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)
    return written


def _draw_obstacles(plt, ax, obstacles) -> None:
    """Cylinders as circles, boxes as rectangles, in the top view's axes (y left = -east, x north)."""
    for i, ob in enumerate(obstacles):
        label = "obstacle" if i == 0 else None
        if hasattr(ob, "radius_m"):
            ax.add_patch(plt.Circle((-ob.center_ne_m[1], ob.center_ne_m[0]), ob.radius_m, color="gray", alpha=0.5,
                                    label=label))
        else:
            lo, hi = ob.min_ned_m, ob.max_ned_m
            ax.add_patch(plt.Rectangle((-hi[1], lo[0]), hi[1] - lo[1], hi[0] - lo[0], color="gray", alpha=0.5,
                                       label=label))
