"""A flown mission's outputs: time series resampled from telemetry, metrics.json (scenarios.metrics, the same
figures as the offline runner, but from what the vehicles reported), the paper-style plots (scenarios.plots)
and a summary table.

Telemetry arrives per vehicle at its own instants; every series is resampled by zero-order hold (the latest
sample at or before each instant) onto one grid at the control rate, in mission time.  Rotor thrusts for the
energy ratio come from SERVO_OUTPUT_RAW through the airframe's ESC map (the steady-state thrust of a pulse).
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from gcs.events import EventKind
from gcs.mission import Mission
from flight.safety import nearest_on_obstacles
from scenarios.metrics import RunOutcome, compute_metrics, formation_targets, safety_figures
from scenarios.outputs import summary_rows, write_log_npz, write_metrics_json


@dataclasses.dataclass
class GcsLog:
    t_s: np.ndarray  # (K,) mission time
    sysids: list[int]  # leader first, then followers in slot order
    pos_ned_m: np.ndarray  # (K, N, 3)
    q_wxyz: np.ndarray  # (K, N, 4)
    pwm_us: np.ndarray  # (K, N, 4)
    armed: np.ndarray  # (K, N)
    leader_ref_ned_m: np.ndarray  # (K, 3)
    leader_yaw_rad: np.ndarray  # (K,)
    pos_age_s: np.ndarray | None = None  # (K, N): how old the held position sample is at each instant (inf: none)


def _zoh(samples: list, grid: np.ndarray, width: int, t0: float, fill=np.nan, *, with_age: bool = False):
    """(K, width) the samples [(t, values...)] held at each grid instant (before the first: the first, the vehicle
    on its pad; none: `fill`); with_age, also (K,) how old the held sample is there (inf before the first, or
    with none)."""
    out = np.full((grid.size, width), fill, dtype=float)
    if not samples:
        return (out, np.full(grid.size, np.inf)) if with_age else out
    a = np.asarray(samples, dtype=float)
    a = a[np.argsort(a[:, 0], kind="stable")]
    ts = a[:, 0] - t0
    idx = np.searchsorted(ts, grid, side="right") - 1
    held = np.clip(idx, 0, len(ts) - 1)
    if not with_age:
        return a[held, 1:1 + width]
    return a[held, 1:1 + width], np.where(idx >= 0, grid - ts[held], np.inf)


FRESH_PERIODS = 1.5
"""A position sample at most this many grid periods old is fresh (the telemetry rate is the grid's); an older one
is held over a lost or late sample (`fresh_formation_figures`)."""


def fresh_formation_figures(log: GcsLog, m: Mission, settle_s: float | None) -> dict:
    """formation_rms_fresh_m / formation_max_fresh_m: formation_rms_m and _max_m (scenarios.metrics: the worst
    follower's RMS and the max, from settle + 2 s to the landing start), over only the instants at which the
    leader's and that follower's positions are both fresh samples.  Over a lossy link the held samples' error (a
    vehicle's motion since its lost sample) is the telemetry's, not the formation's: the harness shows both
    (tests/test_link_impair_flight.py)."""
    out = {"formation_rms_fresh_m": None, "formation_max_fresh_m": None}
    if settle_s is None or log.pos_age_s is None or len(log.sysids) < 2:
        return out
    period = float(log.t_s[1] - log.t_s[0]) if log.t_s.size > 1 else 0.0
    fresh = log.pos_age_s <= FRESH_PERIODS * period
    figures = _formation_where(log, 0, list(range(1, len(log.sysids))), m.plan.slot_end_frd_m, settle_s + 2.0,
                               m.plan.t_land_start_s, fresh)  # (scenarios.metrics' window)
    if figures[0] is not None:
        out["formation_rms_fresh_m"], out["formation_max_fresh_m"] = figures[:2]
    return out


def _formation_where(log: GcsLog, leader: int, followers: list[int], slots_frd_m: np.ndarray, t_from_s: float,
                     t_to_s: float, ok: np.ndarray) -> tuple[float | None, float | None, int]:
    """The formation errors of log columns `followers` against `slots_frd_m` (one row each) about column `leader`,
    over the instants from t_from_s to t_to_s at which `ok` (K, N) holds for both vehicles: (the worst follower's
    RMS, the max, the followers with such an instant); (None, None, 0) without one."""
    w = (log.t_s >= t_from_s - 1e-9) & (log.t_s <= t_to_s + 1e-9)
    if not w.any() or not followers:
        return None, None, 0
    target = formation_targets(log.pos_ned_m[w, leader], log.leader_yaw_rad[w], slots_frd_m)
    err = np.linalg.norm(log.pos_ned_m[w][:, followers] - target, axis=2)  # (K', M)
    both = ok[w][:, followers] & ok[w][:, leader:leader + 1]
    rms = [float(np.sqrt(np.mean(err[both[:, j], j] ** 2))) for j in range(err.shape[1]) if both[:, j].any()]
    return (max(rms), float(err[both].max()), len(rms)) if rms else (None, None, 0)


def present_mask(log: GcsLog, losses: list[tuple[float, int]]) -> np.ndarray:
    """(K, N) bool on the log's grid: False where a vehicle's held position is from before the GCS declared it
    lost, `losses` [(mission time, sysid)]: from its loss until it is heard again (a rejoin) it is not
    where its last sample says (a killed process's vehicle is nowhere; a silent one flies on by its own
    failsafe), so the pair distances leave it out and `lost_clearance` measures it apart."""
    present = np.ones((log.t_s.size, len(log.sysids)), dtype=bool)
    if log.pos_age_s is None:
        return present
    col = {sid: i for i, sid in enumerate(log.sysids)}
    for sid in {s for _, s in losses if s in col}:
        i = col[sid]
        tl = np.sort([t for t, s in losses if s == sid])
        k = np.searchsorted(tl, log.t_s, side="right") - 1  # the latest loss at or before each instant
        held_at = log.t_s - log.pos_age_s[:, i]  # when the held sample was taken (-inf: none yet)
        present[:, i] = (k < 0) | (held_at >= tl[np.clip(k, 0, None)])
    return present


def lost_clearance(pos_ned_m: np.ndarray, present: np.ndarray) -> float | None:
    """The smallest distance from a present vehicle to a lost one's last reported position (pos (K, N, 3) held,
    `present_mask`), over every instant at which one is lost; None if none was (or nobody else was there)."""
    best = math.inf
    for j in np.flatnonzero(~present.all(axis=0)):
        w = ~present[:, j]
        others = present[w].copy()
        others[:, j] = False
        d = np.linalg.norm(pos_ned_m[w] - pos_ned_m[w, j][:, None, :], axis=2)
        if others.any():
            best = min(best, float(d[others].min()))
    return best if math.isfinite(best) else None


def reformed_figures(log: GcsLog, m: Mission, present: np.ndarray) -> dict | None:
    """The formation re-formed after the last promotion (gcs.roles.Formation.reformed): every follower's error
    against its slot about the new leader, from 2 s after the re-forming move ends to the landing's start, at
    the instants both are present (`present_mask`); the worst follower's RMS and the max, as formation_rms_m and
    _max_m are for the planned formation.  None without a promotion, or with no such instant."""
    fm = m.formation
    if not fm.reformed or fm.plan is None:
        return None
    t_end, leader, slots = fm.reformed[-1]
    col = {sid: i for i, sid in enumerate(log.sysids)}
    if leader not in col:
        return None
    fol = [sid for sid in slots if sid in col]
    goal = np.array([slots[sid] for sid in fol]).reshape(-1, 3)
    rms, worst, present_n = _formation_where(log, col[leader], [col[sid] for sid in fol], goal, t_end + 2.0,
                                             fm.plan.t_land_start_s, present)
    # followers: those present in the window (the promotion's list still held the lost)
    return {"t_s": fm.promotions[-1][0], "leader": leader, "followers": present_n, "from_s": t_end + 2.0,
            "formation_rms_m": rms, "formation_max_m": worst}


def leader_positions(log: GcsLog, m: Mission, pos_ned_m: np.ndarray) -> np.ndarray | None:
    """(K, 3) the position of the leader of each instant on the log's grid (the one the recorded reference was
    flown by: a promoted follower after a promotion); None without a promotion (the leader is column 0 then)."""
    if not m.promotions or not m.rec.leader_ref:
        return None
    t0 = m.t0_s
    who = _zoh([(r[0] + t0, r[5]) for r in m.rec.leader_ref], log.t_s, 1, t0)[:, 0]
    col = {sid: i for i, sid in enumerate(log.sysids)}
    idx = np.array([col.get(int(sid), 0) for sid in who])
    return pos_ned_m[np.arange(log.t_s.size), idx]


def build_log(m: Mission, rate_hz: float | None = None) -> GcsLog | None:
    if m.plan is None or not m.initial_order:
        return None
    rate = rate_hz or m.cfg.control_hz
    t_end = max(0.0, min(m.mission_time(), m.t_end_s))  # the flight: up to the disarm phase
    grid = np.arange(0.0, t_end + 1e-9, 1.0 / rate)
    t0 = m.t0_s
    ids = m.initial_order
    held = [_zoh(m.rec.pos.get(s, []), grid, 3, t0, with_age=True) for s in ids]
    pos = np.stack([p for p, _ in held], axis=1)
    age = np.stack([a for _, a in held], axis=1)
    q = np.stack([_zoh(m.rec.att.get(s, []), grid, 4, t0) for s in ids], axis=1)
    pwm = np.stack([_zoh(m.rec.pwm.get(s, []), grid, 4, t0) for s in ids], axis=1)
    armed = np.stack([_zoh(m.rec.armed.get(s, []), grid, 1, t0, 0.0)[:, 0] > 0.5 for s in ids], axis=1)
    if m.rec.leader_ref:
        ref = _zoh([(r[0] + t0,) + tuple(r[1:5]) for r in m.rec.leader_ref], grid, 4, t0)
        before = grid < m.rec.leader_ref[0][0]
        first = m.plan.leader_trajectory.sample(0.0)
        ref[before, :3] = first.pos_ned_m
        ref[before, 3] = first.yaw_rad
    else:
        s = m.plan.leader_trajectory.sample_many(grid)
        ref = np.column_stack((s["pos_ned_m"], s["yaw_rad"]))
    return GcsLog(grid, list(ids), pos, q, pwm, armed, ref[:, :3], ref[:, 3], age)


def compute(m: Mission, log: GcsLog) -> dict:
    plan = m.plan
    af = m.cfg.airframe
    u = np.clip((np.nan_to_num(log.pwm_us, nan=1000.0) - 1000.0) / 1000.0, 0.0, 1.0)
    rotor = af.max_rotor_thrust_n * u
    if m.succeeded:
        outcome = None  # judged from the data (collision, fly-away, NaN)
    elif m.interference:
        outcome = RunOutcome.INTERFERENCE
    elif m.lost_for_good:
        outcome = RunOutcome.LINK_LOST
    else:
        outcome = RunOutcome.ABORTED
    spec = m.spec
    burst = None
    if spec.burst and spec.noise:
        # swarm-sitl applies disturbances in its own simulated time since start; the leader's clock maps it
        lead = m.st.fleet.vehicles.get(log.sysids[0])
        offset = lead.clock_offset_s if lead is not None and lead.clock_offset_s is not None else 0.0
        burst = min(nz.t_start_s for nz in spec.noise) - (m.t0_s + offset)
    hover_window = (plan.t_path_end_s + 0.5, plan.t_land_start_s)
    pos = log.pos_ned_m
    if not np.all(np.isfinite(pos)):
        pos = np.nan_to_num(pos, nan=0.0)
    present = present_mask(log, [(e.t_s, e.sysid) for e in m.events if e.kind == EventKind.LOST])
    out = compute_metrics(t=log.t_s, pos_ned_m=pos, leader_ref_ned_m=log.leader_ref_ned_m,
                          leader_yaw_rad=log.leader_yaw_rad, slots_frd_m=plan.slot_end_frd_m,
                          pwm_us=log.pwm_us, armed=log.armed, rotor_thrust_n=rotor,
                          hover_rotor_thrust_n=af.hover_rotor_thrust_n, t_takeoff_end_s=plan.t_takeoff_end_s,
                          t_land_start_s=plan.t_land_start_s, t_land_end_s=plan.t_land_end_s,
                          t_hover_window_s=hover_window, burst_onset_s=burst, outcome=outcome,
                          t_motion_end_s=plan.t_motion_end_s, present=present,
                          leader_pos_ned_m=leader_positions(log, m, pos))
    cylinders, boxes = m.obstacles
    obstacle_m = (float(nearest_on_obstacles(pos.reshape(-1, 3), cylinders, boxes)[1].min())
                  if cylinders or boxes else None)
    st = m.ctrl.stats
    out.update(fresh_formation_figures(log, m, out.get("formation_settle_s")))
    if not present.all():  # (only then: the golden record's flights lose nobody)
        out["min_distance_to_lost_m"] = lost_clearance(pos, present)
    reformed = reformed_figures(log, m, present)
    if reformed is not None:
        out["reformed"] = reformed
    out.update(safety_figures(enabled=m.ctrl.safety is not None, r_safe_m=spec.r_safe_for(af), updates=st.updates,
                              changed=st.changed, max_change_m_s2=st.max_change_m_s2,
                              min_obstacle_distance_m=obstacle_m))
    return out


def safety_marks(m: Mission, log: GcsLog) -> np.ndarray:
    """(K, N) bool on the log's grid: where the safety filter changed a vehicle's command."""
    marks = np.zeros((log.t_s.size, len(log.sysids)), dtype=bool)
    col = {sid: i for i, sid in enumerate(log.sysids)}
    for t, sid in m.ctrl.stats.changed_at:
        if sid in col:
            k = int(np.clip(np.searchsorted(log.t_s, t - m.t0_s), 0, log.t_s.size - 1))
            marks[k, col[sid]] = True
    return marks


def write_outputs(m: Mission, out_dir: Path, *, plots: bool = True, extra: dict | None = None) -> tuple[dict, list[Path]]:
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    log = build_log(m)
    if log is None or log.t_s.size < 2:
        metrics = {"outcome": RunOutcome.LINK_LOST if m.error is not None and m.lost_ever else RunOutcome.ABORTED}
    else:
        metrics = compute(m, log)
    metrics = dict(metrics)
    metrics["scenario"] = m.spec.name
    metrics["hover_pwm_predicted_us"] = m.cfg.airframe.hover_pwm_us
    metrics["vehicles"] = m.initial_order or [v.sysid for v in m.participants]
    metrics["lost"] = list(m.lost_ever)
    if m.rejoined:  # (only then: the golden record's flights have no rejoin)
        metrics["rejoined"] = list(m.rejoined)
    metrics["promotions"] = [{"t_s": t, "lost": a, "promoted": b} for t, a, b in m.promotions]
    metrics["error"] = m.error
    metrics["end_state"] = {str(sid): state for sid, state in m.end_state.items()}
    metrics["interference"] = [{"t_s": t, "sysid": sid, "what": what} for t, sid, what in m.interference]
    metrics["dropped"] = m.st.dropped()
    metrics["trust_warnings"] = list(m.st.fleet.warnings)
    clocks = m.st.fleet.clock_report()
    if clocks:  # (only once TIMESYNC was sent: two clocks or more)
        metrics["clock_domains"] = clocks
    kept = [w for sid, w in m.watch.items() if sid not in m.taken_out]
    att = [w.worst_rad for w in kept]
    tgt = [w.worst_target_rad for w in kept if w.has_target]
    metrics["attitude_departure_max_deg"] = math.degrees(max(att)) if att else None
    metrics["attitude_target_departure_max_deg"] = math.degrees(max(tgt)) if tgt else None
    if m.rec.latency_s:
        lag = np.asarray(m.rec.latency_s)
        metrics["gcs_command_lag_p50_s"] = float(np.percentile(lag, 50))
        metrics["gcs_command_lag_p99_s"] = float(np.percentile(lag, 99))
    metrics["gcs_commands_sent"] = m.commands_sent
    metrics["events"] = [e.line() for e in m.events]
    if extra:
        metrics.update(extra)
    written.append(write_metrics_json(out_dir, metrics))
    if log is not None and log.t_s.size >= 2:
        written.append(write_log_npz(out_dir, log, compressed=True))
        if plots:
            from scenarios import plots as plotting

            tgt = formation_targets(log.leader_ref_ned_m, log.leader_yaw_rad, m.plan.slot_end_frd_m) \
                if m.plan.n_followers else None
            written += plotting.paper_figures(
                out_dir, t_s=log.t_s, pos_ned_m=log.pos_ned_m, q_wxyz=np.nan_to_num(log.q_wxyz, nan=0.0),
                pwm_us=np.nan_to_num(log.pwm_us, nan=1000.0), leader_ref_ned_m=log.leader_ref_ned_m,
                follower_target_ned_m=tgt, title=f"{m.spec.name} (swarm-gcs, from telemetry)",
                names=[f"UAV {s}" + (" (leader)" if k == 0 else "") for k, s in enumerate(log.sysids)],
                safety_changed=safety_marks(m, log), obstacles=sum(m.obstacles, ()))
    return metrics, written


def clock_lines(report: list[dict]) -> list[str]:
    """One line per clock domain of `Fleet.clock_report()` (empty with one clock): how it is aligned, its rate,
    and how good its TIMESYNC estimate is (docs/gcs.md, Clock alignment by TIMESYNC)."""
    lines = []
    for row in report:
        who = ", ".join(map(str, row["vehicles"]))
        text = f"clock of {who}: {row['aligned_by']}, rate {row['rate']:.2f}"
        if row["aligned_by"] != "reference":
            text += f", offset {row['offset_s']:+.4f} s"
        if "timesync_offset_s" in row:
            text += (f" (TIMESYNC: {row['timesync_offset_s']:+.4f} s, differs by "
                     f"{1e3 * (row['offset_s'] - row['timesync_offset_s']):+.1f} ms; tolerance "
                     f"{1e3 * row['timesync_tolerance_s']:.1f} ms)")
        q = row.get("timesync")
        if q is None or not q["samples"]:
            text += "; TIMESYNC: no answer yet"
        else:
            text += (f"; TIMESYNC {q['samples']} samples, {'converged' if q['converged'] else 'converging'}, RTT "
                     f"{1e3 * q['rtt_s']:.1f} ms, error bound {1e3 * q['asymmetry_bound_s']:.1f} ms, residual RMS "
                     f"{1e3 * q['residual_rms_s']:.2f} ms")
        if row["timesync_deaf"]:
            text += f"; never answered: {', '.join(map(str, row['timesync_deaf']))}"
        lines.append(text)
    return lines


def summary_table(metrics: dict) -> str:
    """The run's figures (scenarios.outputs.summary_rows), then what the link dropped and the interference."""
    rows = summary_rows(metrics)
    dropped = {k: n for k, n in (metrics.get("dropped") or {}).items() if n}
    if "dropped" in metrics:
        rows.append(f"  {'frames dropped (untrusted)':<34} {sum(dropped.values()):>12}"
                    + ("  " + ", ".join(f"{k} {n}" for k, n in sorted(dropped.items())) if dropped else ""))
    for item in metrics.get("interference") or []:
        rows.append(f"  interference: vehicle {item['sysid']} at t={item['t_s']:.1f} s: {item['what']}")
    rows += ["  " + line for line in clock_lines(metrics.get("clock_domains") or [])]
    return "\n".join(rows)
