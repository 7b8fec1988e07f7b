"""Run metrics (metrics.json), computed from time series alone, so the offline runner and the ground station
(from telemetry) report the same figures.  Over followers, each figure is the worst one.

Definitions (times in seconds from the mission start):
- leader_tracking_rms_m / _max_m: |p_L - p_ref| from the end of the take-off to the end of the landing.
- formation error of a follower: |p_F - (p_L + Rz(psi_L) slot)|, 3-D, against its final slot (so the
  spread-out counts as error).  formation_settle_s: the first time after which every follower's error stays
  below 0.1 m until the landing starts.  formation_rms_m / _max_m: from settle + 2 s to the landing start.
- recovery_s: with a burst, from its onset until the leader's tracking error and every formation error are
  below 5 cm for good (to the landing start); null without a burst.
- min_pair_distance_m: the smallest 3-D distance between any two vehicles over the whole run;
  min_pair_distance_after_settle_m: the same from formation_settle_s to the landing start.
- pwm_min_us / pwm_max_us over armed samples; pwm_hover_us: the mean of all motors of all vehicles during
  the hold after the path; pwm_saturated_fraction: armed samples at 1000 or 2000 us (within 0.5 us).
- energy_ratio: per vehicle, the integral of sum_i T_i^2 over the flight (t = 0 to the end of the landing)
  divided by 4 T_hover^2 times its duration; the worst vehicle.
"""
from __future__ import annotations

import enum
import math

import numpy as np


class RunOutcome(str, enum.Enum):
    COMPLETE = "COMPLETE"
    COLLISION = "COLLISION"
    CRASH = "CRASH"
    FLY_AWAY = "FLY_AWAY"
    NAN_VALUE = "NAN_VALUE"
    LINK_LOST = "LINK_LOST"
    ABORTED = "ABORTED"


COLLISION_DISTANCE_M = 0.3
FLY_AWAY_ERROR_M = 10.0
SETTLE_THRESHOLD_M = 0.1
RECOVERY_THRESHOLD_M = 0.05


def _window(t: np.ndarray, t0: float, t1: float) -> np.ndarray:
    return (t >= t0 - 1e-9) & (t <= t1 + 1e-9)


def _rms_max(x: np.ndarray) -> tuple[float | None, float | None]:
    if x.size == 0:
        return None, None
    return float(np.sqrt(np.mean(x * x))), float(np.max(x))


def settle_time(t: np.ndarray, err: np.ndarray, threshold: float, t_from: float, t_to: float) -> float | None:
    """First time in [t_from, t_to] after which err (K,) or (K, M) stays below threshold until t_to."""
    w = _window(t, t_from, t_to)
    tw = t[w]
    e = err[w] if err.ndim == 1 else np.max(err[w], axis=1)
    if tw.size == 0:
        return None
    above = np.nonzero(e >= threshold)[0]
    if above.size == 0:
        return float(tw[0])
    if above[-1] == tw.size - 1:
        return None
    return float(tw[above[-1] + 1])


def pair_distances(pos: np.ndarray) -> np.ndarray:
    """(K, N, 3) -> (K,) smallest pairwise distance at each sample (inf for one vehicle)."""
    k, n, _ = pos.shape
    if n < 2:
        return np.full(k, np.inf)
    d = pos[:, :, None, :] - pos[:, None, :, :]
    dist = np.sqrt(np.sum(d * d, axis=-1))
    iu = np.triu_indices(n, 1)
    return np.min(dist[:, iu[0], iu[1]], axis=1)


def formation_targets(leader_pos_ned_m: np.ndarray, leader_yaw_rad: np.ndarray, slots_frd_m: np.ndarray) -> np.ndarray:
    """(K, 3), (K,), (M, 3) -> (K, M, 3) where each follower should be."""
    c, s = np.cos(leader_yaw_rad)[:, None], np.sin(leader_yaw_rad)[:, None]
    north = c * slots_frd_m[None, :, 0] - s * slots_frd_m[None, :, 1]
    east = s * slots_frd_m[None, :, 0] + c * slots_frd_m[None, :, 1]
    return leader_pos_ned_m[:, None, :] + np.stack((north, east, np.broadcast_to(slots_frd_m[None, :, 2], north.shape)), axis=-1)


def compute_metrics(*, t: np.ndarray, pos_ned_m: np.ndarray, leader_ref_ned_m: np.ndarray, leader_yaw_rad: np.ndarray,
                    slots_frd_m: np.ndarray, pwm_us: np.ndarray, armed: np.ndarray, rotor_thrust_n: np.ndarray,
                    hover_rotor_thrust_n: float, t_takeoff_end_s: float, t_land_start_s: float,
                    t_land_end_s: float, t_hover_window_s: tuple[float, float], burst_onset_s: float | None,
                    leader_index: int = 0, outcome: RunOutcome | None = None) -> dict:
    """Every figure of metrics.json (module docstring); arrays are sampled at times t (K,)."""
    out: dict = {}
    leader = pos_ned_m[:, leader_index]
    lerr = np.linalg.norm(leader - leader_ref_ned_m, axis=1)
    w_lead = _window(t, t_takeoff_end_s, t_land_end_s)
    out["leader_tracking_rms_m"], out["leader_tracking_max_m"] = _rms_max(lerr[w_lead])
    followers = [i for i in range(pos_ned_m.shape[1]) if i != leader_index]
    if followers:
        target = formation_targets(leader, leader_yaw_rad, slots_frd_m)
        ferr = np.linalg.norm(pos_ned_m[:, followers] - target, axis=2)  # (K, M)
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
        both = np.column_stack((lerr, ferr))
        rec = settle_time(t, both, RECOVERY_THRESHOLD_M, burst_onset_s, t_land_start_s)
        out["recovery_s"] = None if rec is None else max(0.0, rec - burst_onset_s)
    else:
        out["recovery_s"] = None
    pd = pair_distances(pos_ned_m)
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
        sat = (armed_pwm <= 1000.5) | (armed_pwm >= 1999.5)
        out["pwm_saturated_fraction"] = float(np.mean(sat))
    else:
        out["pwm_saturated_fraction"] = None
    wf = _window(t, 0.0, t_land_end_s)
    if wf.sum() > 1:
        tt = t[wf]
        p2 = np.sum(rotor_thrust_n[wf] ** 2, axis=2)  # (K, N)
        integral = np.trapezoid(p2, tt, axis=0)
        hover = 4.0 * hover_rotor_thrust_n ** 2 * (tt[-1] - tt[0])
        out["energy_ratio"] = float(np.max(integral / hover))
    else:
        out["energy_ratio"] = None
    if outcome is None:
        outcome = judge_outcome(pos_ned_m, lerr, ferr, pd, float(np.max(np.linalg.norm(slots_frd_m, axis=1), initial=0.0)))
    out["outcome"] = outcome.value
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}


def judge_outcome(pos_ned_m, leader_err, formation_err, pair_dist, spacing_m: float = 0.0) -> RunOutcome:
    """NAN_VALUE, COLLISION (a pair closer than 0.3 m), FLY_AWAY (leader 10 m off its reference, or a
    follower 10 m farther from its slot than the spacing), else COMPLETE."""
    if not np.all(np.isfinite(pos_ned_m)):
        return RunOutcome.NAN_VALUE
    if np.isfinite(pair_dist).any() and np.min(pair_dist) < COLLISION_DISTANCE_M:
        return RunOutcome.COLLISION
    if float(np.max(leader_err, initial=0.0)) > FLY_AWAY_ERROR_M:
        return RunOutcome.FLY_AWAY
    if float(np.max(formation_err, initial=0.0)) > FLY_AWAY_ERROR_M + spacing_m:
        return RunOutcome.FLY_AWAY
    return RunOutcome.COMPLETE
