"""The test oracle of scenarios.metrics: the figures computed at once over whole arrays, all pairs included
(the implementation before the streaming one), kept only to check that `MetricsStream` gives the same values
bit for bit."""
from __future__ import annotations

import math

import numpy as np

from scenarios.metrics import (RECOVERY_THRESHOLD_M, SETTLE_THRESHOLD_M, RunOutcome, _rms_max, _window,
                               formation_targets, judge_outcome, settle_time)


def all_pair_distances(pos: np.ndarray) -> np.ndarray:
    """(K, N, 3) -> (K,): every pair of every sample at once."""
    k, n, _ = pos.shape
    if n < 2:
        return np.full(k, np.inf)
    d = pos[:, :, None, :] - pos[:, None, :, :]
    dist = np.sqrt(np.sum(d * d, axis=-1))
    iu = np.triu_indices(n, 1)
    return np.min(dist[:, iu[0], iu[1]], axis=1)


def batch_metrics(*, t, pos_ned_m, leader_ref_ned_m, leader_yaw_rad, slots_frd_m, pwm_us, armed, rotor_thrust_n,
                  hover_rotor_thrust_n, t_takeoff_end_s, t_land_start_s, t_land_end_s, t_hover_window_s,
                  burst_onset_s, leader_index=0, outcome=None) -> dict:
    out: dict = {}
    leader = pos_ned_m[:, leader_index]
    lerr = np.linalg.norm(leader - leader_ref_ned_m, axis=1)
    w_lead = _window(t, t_takeoff_end_s, t_land_end_s)
    out["leader_tracking_rms_m"], out["leader_tracking_max_m"] = _rms_max(lerr[w_lead])
    followers = [i for i in range(pos_ned_m.shape[1]) if i != leader_index]
    if followers:
        target = formation_targets(leader, leader_yaw_rad, slots_frd_m)
        ferr = np.linalg.norm(pos_ned_m[:, followers] - target, axis=2)
        settle = settle_time(t, ferr, SETTLE_THRESHOLD_M, 0.0, t_land_start_s)
        out["formation_settle_s"] = settle
        if settle is not None:
            w = _window(t, settle + 2.0, t_land_start_s)
            worst = np.max(ferr[w], axis=1) if w.any() else np.zeros(0)
            rms = max(float(np.sqrt(np.mean(ferr[w][:, j] ** 2))) for j in range(len(followers))) if w.any() else None
            out["formation_rms_m"], out["formation_max_m"] = rms, (float(worst.max()) if worst.size else None)
        else:
            out["formation_rms_m"] = out["formation_max_m"] = None
    else:
        ferr = np.zeros((t.size, 0))
        out["formation_settle_s"] = out["formation_rms_m"] = out["formation_max_m"] = None
    if burst_onset_s is not None:
        rec = settle_time(t, np.column_stack((lerr, ferr)), RECOVERY_THRESHOLD_M, burst_onset_s, t_land_start_s)
        out["recovery_s"] = None if rec is None else max(0.0, rec - burst_onset_s)
    else:
        out["recovery_s"] = None
    pd = all_pair_distances(pos_ned_m)
    out["min_pair_distance_m"] = float(pd.min()) if np.isfinite(pd).any() else None
    settle = out["formation_settle_s"]
    if settle is not None and np.isfinite(pd).any():
        w = _window(t, settle, t_land_start_s)
        out["min_pair_distance_after_settle_m"] = float(pd[w].min()) if w.any() else None
    else:
        out["min_pair_distance_after_settle_m"] = None
    armed_pwm = pwm_us[armed]
    out["pwm_min_us"] = float(armed_pwm.min()) if armed_pwm.size else None
    out["pwm_max_us"] = float(armed_pwm.max()) if armed_pwm.size else None
    wh = _window(t, *t_hover_window_s)
    out["pwm_hover_us"] = float(np.mean(pwm_us[wh])) if wh.any() else None
    if armed_pwm.size:
        out["pwm_saturated_fraction"] = float(np.mean((armed_pwm <= 1000.5) | (armed_pwm >= 1999.5)))
    else:
        out["pwm_saturated_fraction"] = None
    wf = _window(t, 0.0, t_land_end_s)
    if wf.sum() > 1:
        tt = t[wf]
        integral = np.trapezoid(np.sum(rotor_thrust_n[wf] ** 2, axis=2), tt, axis=0)
        out["energy_ratio"] = float(np.max(integral / (4.0 * hover_rotor_thrust_n ** 2 * (tt[-1] - tt[0]))))
    else:
        out["energy_ratio"] = None
    if outcome is None:
        spacing = float(np.max(np.linalg.norm(slots_frd_m, axis=1), initial=0.0))
        outcome = judge_outcome(bool(np.all(np.isfinite(pos_ned_m))), lerr, ferr, pd, spacing)
    out["outcome"] = RunOutcome(outcome).value
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}
