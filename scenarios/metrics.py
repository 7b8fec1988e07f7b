"""Run metrics (metrics.json), computed from time series alone, so the offline runner and the ground station
(from telemetry) report the same figures.  Over followers, each figure is the worst one.

Definitions (times in seconds from the mission start):
- leader_tracking_rms_m / _max_m: |p_L - p_ref| from the end of the take-off to the end of the landing, p_L the
  leader of the moment (a runner gives its positions where a follower was promoted).
- formation error of a follower: |p_F - (p_L + Rz(psi_L) slot)|, 3-D, against its final slot (so the
  spread-out counts as error).  formation_settle_s: the first time after which every follower's error stays
  below 0.1 m until the landing starts.  formation_rms_m / _max_m: from settle + 2 s to the landing start.
- recovery_s: with a burst, from its onset until the leader's tracking error and every formation error are
  below 5 cm for good (to the landing start); null without a burst.
- min_pair_distance_m: the smallest 3-D distance between any two vehicles over the whole run;
  min_pair_distance_after_settle_m: the same from formation_settle_s to the landing start.  Where a runner
  says which vehicles are present at each sample (`present`: the ground station leaves out a vehicle it has
  declared lost until it hears it again), only pairs of present vehicles count.
- pwm_min_us / pwm_max_us over armed samples; pwm_hover_us: the mean of all motors of all vehicles during
  the hold after the path; pwm_saturated_fraction: armed samples at 1000 or 2000 us (within 0.5 us).
- t_complete_s: the first time after the plan's last motion (path or reshape) ends from which the leader's
  tracking error and every formation error stay below 0.1 m until the landing (null if never).
- energy_ratio: per vehicle, the integral of sum_i T_i^2 over the flight (t = 0 to the end of the landing)
  divided by 4 T_hover^2 times its duration; the worst vehicle.
"""
from __future__ import annotations

import enum
import math

import numpy as np

from model.geometry import heading_to_ned


class RunOutcome(enum.StrEnum):
    """How a run ended.  It travels as itself (metrics["outcome"] too); its string is its JSON form."""

    COMPLETE = "COMPLETE"
    COLLISION = "COLLISION"
    CRASH = "CRASH"
    FLY_AWAY = "FLY_AWAY"
    NAN_VALUE = "NAN_VALUE"
    LINK_LOST = "LINK_LOST"
    ABORTED = "ABORTED"
    INTERFERENCE = "INTERFERENCE"  # a vehicle was taken over by another sender, or its sysid had two sources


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


def pair_distances(pos: np.ndarray, present: np.ndarray | None = None) -> np.ndarray:
    """(K, N, 3) -> (K,) smallest pairwise distance at each sample (inf for one vehicle), O(N) memory per
    sample (`PairMinimum`); with `present` (K, N), over the present vehicles' pairs only."""
    pos = np.asarray(pos, dtype=float)
    return PairMinimum(pos.shape[1]).add(pos, present)


class PairMinimum:
    """The smallest distance between any two of N vehicles at each sample, exact, never all pairs at once
    for a large fleet.

    Up to `DIRECT_MAX_N` vehicles every pair is measured.  Above, only candidate pairs are: those closer than
    d0 + 2 m at the last rebuild (scipy's cKDTree), d0 being the closest pair's distance then and m
    `margin_m`.  While no vehicle has moved more than m / 2 since the rebuild, every other pair is farther
    than d0 + m and the closest candidate nearer than that, so the minimum over the candidates is the
    minimum over all pairs; past that the candidates are rebuilt.  A sample with a non-finite position gives
    NaN, as the all-pairs minimum would.  Both ways measure a pair the same way (bit for bit).

    With `present` (B, N) bool, a vehicle absent at a sample takes no part in it: it is moved to a place of
    its own, `ABSENT_FAR_M` away and `ABSENT_STEP_M` from every other absent one, so that no pair with it can
    be the closest while two vehicles are present (a sample with fewer gives inf); a present pair is measured
    from the same coordinates as without the mask, so its distance is the same bit for bit.
    """

    DIRECT_MAX_N = 32
    ABSENT_FAR_M = 1e9
    ABSENT_STEP_M = 1e7

    def __init__(self, n: int, margin_m: float = 1.0, direct: bool | None = None) -> None:
        self.n = n
        self.margin_m = margin_m
        self.direct = n <= self.DIRECT_MAX_N if direct is None else direct
        self._iu = np.triu_indices(n, 1) if self.direct else None
        self._ref: np.ndarray | None = None  # positions at the last rebuild
        self._i = self._j = None

    def add(self, pos: np.ndarray, present: np.ndarray | None = None) -> np.ndarray:
        """(B, N, 3) [, (B, N) bool] -> (B,)."""
        b = pos.shape[0]
        if self.n < 2:
            return np.full(b, np.inf)
        few = None
        if present is not None and not np.all(present):
            present = np.asarray(present, dtype=bool)
            away = np.zeros((self.n, 3))
            away[:, 0] = self.ABSENT_FAR_M + self.ABSENT_STEP_M * np.arange(self.n)
            pos = np.where(present[:, :, None], pos, away[None])
            few = np.count_nonzero(present, axis=1) < 2
        if self.direct:
            rows = max(1, 1_000_000 // (self.n * self.n))
            out = np.concatenate([self._direct(pos[k:k + rows]) for k in range(0, b, rows)]) if b else np.zeros(0)
        else:
            out = self._indexed(pos)
        if few is not None:
            out[few] = np.inf
        return out

    def _direct(self, pos: np.ndarray) -> np.ndarray:
        d = pos[:, :, None, :] - pos[:, None, :, :]
        dist = np.sqrt(np.sum(d * d, axis=-1))
        return np.min(dist[:, self._iu[0], self._iu[1]], axis=1)

    def _indexed(self, pos: np.ndarray) -> np.ndarray:
        out = np.empty(pos.shape[0])
        limit = (0.5 * self.margin_m) ** 2
        i = 0
        while i < pos.shape[0]:
            if self._ref is None:
                if not np.isfinite(pos[i]).all():
                    out[i] = math.nan
                    i += 1
                    continue
                self._rebuild(pos[i])
            seg = pos[i:i + 64]  # a bounded look-ahead: a rebuild re-examines at most this many samples
            x, y, z = np.ascontiguousarray(seg.transpose(2, 0, 1))  # coordinate-major: contiguous gathers
            ref = self._ref
            mx, my, mz = x - ref[:, 0], y - ref[:, 1], z - ref[:, 2]
            ok = np.max(mx * mx + my * my + mz * mz, axis=1) <= limit  # False for NaN too
            end = int(np.argmin(ok)) if not ok.all() else ok.size
            if end == 0:
                self._ref = None
                continue
            a, b = self._i, self._j
            dx, dy, dz = x[:end, a] - x[:end, b], y[:end, a] - y[:end, b], z[:end, a] - z[:end, b]
            # (dx^2 + dy^2) + dz^2 is numpy's sum over the last axis of three; sqrt is monotonic, so the root
            # of the smallest square is the smallest root, bit for bit
            out[i:i + end] = np.sqrt(np.min(dx * dx + dy * dy + dz * dz, axis=1))
            i += end
        return out

    def _rebuild(self, p: np.ndarray) -> None:
        from scipy.spatial import cKDTree

        tree = cKDTree(p)
        d0 = float(tree.query(p, k=2)[0][:, 1].min())
        pairs = tree.query_pairs(d0 + 2.0 * self.margin_m, output_type="ndarray")
        self._i, self._j = pairs[:, 0], pairs[:, 1]
        self._ref = p.copy()


def formation_targets(leader_pos_ned_m: np.ndarray, leader_yaw_rad: np.ndarray, slots_frd_m: np.ndarray) -> np.ndarray:
    """(K, 3), (K,), (M, 3) -> (K, M, 3) where each follower should be."""
    return leader_pos_ned_m[:, None, :] + heading_to_ned(np.asarray(leader_yaw_rad)[:, None], slots_frd_m)


class MetricsStream:
    """Every figure of metrics.json from samples fed in time order, a chunk at a time (`add`), then `result()`.

    Memory per sample: its time, the leader's tracking error, the closest pair's distance and every
    follower's formation error, K (M + 3) floats for K samples and M followers; the PWM is kept only over
    the hover window; every other figure is a running reduction.  The figures are the same, bit for bit,
    as the same reductions over the whole arrays at once (tests/test_metrics.py).
    """

    def __init__(self, *, capacity: int, n_vehicles: int, slots_frd_m: np.ndarray, hover_rotor_thrust_n: float,
                 t_takeoff_end_s: float, t_land_start_s: float, t_land_end_s: float,
                 t_hover_window_s: tuple[float, float], burst_onset_s: float | None, leader_index: int = 0,
                 t_motion_end_s: float | None = None) -> None:
        self.n = n_vehicles
        self.t_motion_end_s = t_motion_end_s
        self.slots_frd_m = np.asarray(slots_frd_m, dtype=float)
        self.leader_index = leader_index
        self.followers = [i for i in range(n_vehicles) if i != leader_index]
        self.hover_rotor_thrust_n = hover_rotor_thrust_n
        self.t_takeoff_end_s, self.t_land_start_s, self.t_land_end_s = t_takeoff_end_s, t_land_start_s, t_land_end_s
        self.t_hover_window_s = t_hover_window_s
        self.burst_onset_s = burst_onset_s
        self.k = 0
        self.t = np.zeros(capacity)
        self.leader_err = np.zeros(capacity)
        self.formation_err = np.zeros((capacity, len(self.followers)))
        self.pair_dist = np.zeros(capacity)
        self.pairs = PairMinimum(n_vehicles)
        self.finite = True
        self._pwm_min = self._pwm_max = None
        self._armed_pwm_count = self._saturated_count = 0
        self._hover_pwm: list[np.ndarray] = []
        self._energy_prev: tuple[float, np.ndarray] | None = None  # last in-window (t, sum T^2) sample
        self._energy_t0: float | None = None
        self._energy_samples = 0
        self._energy_integral: np.ndarray | None = None

    def add(self, *, t: np.ndarray, pos_ned_m: np.ndarray, leader_ref_ned_m: np.ndarray, leader_yaw_rad: np.ndarray,
            pwm_us: np.ndarray, armed: np.ndarray, rotor_thrust_n: np.ndarray,
            present: np.ndarray | None = None, leader_pos_ned_m: np.ndarray | None = None) -> None:
        """A chunk of B samples: t (B,), pos (B, N, 3), leader reference (B, 3), leader yaw (B,), pwm (B, N, 4),
        armed (B, N), rotor thrusts (B, N, 4); present (B, N), the vehicles the pair distances count (all);
        leader_pos (B, 3), the leader's position where it is not column `leader_index` throughout (a promotion)."""
        k0, k1 = self.k, self.k + t.shape[0]
        if k1 > self.t.shape[0]:
            raise ValueError(f"more samples than the stream's capacity ({self.t.shape[0]})")
        # everything computed first and committed at the end, so an interrupted call leaves no half-added chunk
        leader = pos_ned_m[:, self.leader_index] if leader_pos_ned_m is None else leader_pos_ned_m
        lerr = np.linalg.norm(leader - leader_ref_ned_m, axis=1)
        ferr = None
        if self.followers:
            target = formation_targets(leader, leader_yaw_rad, self.slots_frd_m)
            ferr = np.linalg.norm(pos_ned_m[:, self.followers] - target, axis=2)
        pd = self.pairs.add(pos_ned_m, present)
        armed_pwm = pwm_us[armed]
        lo = hi = None
        saturated = 0
        if armed_pwm.size:
            lo, hi = np.min(armed_pwm), np.max(armed_pwm)
            if self._pwm_min is not None:
                lo, hi = np.minimum(self._pwm_min, lo), np.maximum(self._pwm_max, hi)
            saturated = int(np.count_nonzero((armed_pwm <= 1000.5) | (armed_pwm >= 1999.5)))
        wh = _window(t, *self.t_hover_window_s)
        energy = self._energy_step(t, rotor_thrust_n, _window(t, 0.0, self.t_land_end_s))
        finite = bool(np.all(np.isfinite(pos_ned_m)))
        self.t[k0:k1] = t
        self.leader_err[k0:k1] = lerr
        if ferr is not None:
            self.formation_err[k0:k1] = ferr
        self.pair_dist[k0:k1] = pd
        if lo is not None:
            self._pwm_min, self._pwm_max = lo, hi
            self._saturated_count += saturated
            self._armed_pwm_count += armed_pwm.size
        if wh.any():
            self._hover_pwm.append(pwm_us[wh])
        if energy is not None:
            self._energy_t0, self._energy_prev, self._energy_samples, self._energy_integral = energy
        self.finite = self.finite and finite
        self.k = k1

    def _energy_step(self, t: np.ndarray, rotor_thrust_n: np.ndarray, wf: np.ndarray):
        """The trapezoid rule of numpy.trapezoid, accumulated sample after sample in the same order; returns
        the new (t0, last sample, sample count, integral), or None when no sample is in the window."""
        if not wf.any():
            return None
        tt = t[wf]
        p2 = np.sum(rotor_thrust_n[wf] ** 2, axis=2)  # (B', N)
        t0 = self._energy_t0
        if self._energy_prev is not None:
            tt = np.concatenate(([self._energy_prev[0]], tt))
            p2 = np.concatenate((self._energy_prev[1][None], p2))
        else:
            t0 = float(tt[0])
        integral = None if self._energy_integral is None else self._energy_integral.copy()
        for row in np.diff(tt)[:, None] * (p2[1:] + p2[:-1]) / 2.0:
            if integral is None:
                integral = row.copy()
            else:
                integral += row
        return t0, (float(tt[-1]), p2[-1].copy()), self._energy_samples + int(np.count_nonzero(wf)), integral

    def result(self, outcome: RunOutcome | None = None) -> dict:
        """Every figure (module docstring); None where a figure is undefined or not finite."""
        k = self.k
        t, lerr, ferr, pd = self.t[:k], self.leader_err[:k], self.formation_err[:k], self.pair_dist[:k]
        out: dict = {}
        w_lead = _window(t, self.t_takeoff_end_s, self.t_land_end_s)
        out["leader_tracking_rms_m"], out["leader_tracking_max_m"] = _rms_max(lerr[w_lead])
        if self.followers:
            settle = settle_time(t, ferr, SETTLE_THRESHOLD_M, 0.0, self.t_land_start_s)
            out["formation_settle_s"] = settle
            if settle is not None:
                fw = ferr[_window(t, settle + 2.0, self.t_land_start_s)]  # one copy, not one per follower
                worst = np.max(fw, axis=1) if fw.size else np.zeros(0)
                rms = (max(float(np.sqrt(np.mean(fw[:, j] ** 2))) for j in range(len(self.followers)))
                       if fw.shape[0] else None)
                out["formation_rms_m"], out["formation_max_m"] = rms, (float(worst.max()) if worst.size else None)
            else:
                out["formation_rms_m"] = out["formation_max_m"] = None
        else:
            out["formation_settle_s"] = out["formation_rms_m"] = out["formation_max_m"] = None
        if self.t_motion_end_s is not None:  # (given by both runners; the key is absent without it)
            out["t_complete_s"] = settle_time(t, np.column_stack((lerr, ferr)), SETTLE_THRESHOLD_M,
                                              self.t_motion_end_s, self.t_land_start_s)
        if self.burst_onset_s is not None:
            both = np.column_stack((lerr, ferr))
            rec = settle_time(t, both, RECOVERY_THRESHOLD_M, self.burst_onset_s, self.t_land_start_s)
            out["recovery_s"] = None if rec is None else max(0.0, rec - self.burst_onset_s)
        else:
            out["recovery_s"] = None
        out["min_pair_distance_m"] = float(pd.min()) if np.isfinite(pd).any() else None
        settle = out["formation_settle_s"]
        if settle is not None and np.isfinite(pd).any():
            w = _window(t, settle, self.t_land_start_s)
            out["min_pair_distance_after_settle_m"] = float(pd[w].min()) if w.any() else None
        else:
            out["min_pair_distance_after_settle_m"] = None
        out["pwm_min_us"] = None if self._pwm_min is None else float(self._pwm_min)
        out["pwm_max_us"] = None if self._pwm_max is None else float(self._pwm_max)
        out["pwm_hover_us"] = float(np.mean(np.concatenate(self._hover_pwm))) if self._hover_pwm else None
        out["pwm_saturated_fraction"] = (self._saturated_count / self._armed_pwm_count
                                         if self._armed_pwm_count else None)
        if self._energy_samples > 1:
            hover = 4.0 * self.hover_rotor_thrust_n ** 2 * (self._energy_prev[0] - self._energy_t0)
            out["energy_ratio"] = float(np.max(self._energy_integral / hover))
        else:
            out["energy_ratio"] = None
        if outcome is None:
            spacing = float(np.max(np.linalg.norm(self.slots_frd_m, axis=1), initial=0.0))
            outcome = judge_outcome(self.finite, lerr, ferr, pd, spacing)
        out["outcome"] = outcome
        return {key: (None if isinstance(v, float) and not math.isfinite(v) else v) for key, v in out.items()}


def compute_metrics(*, t: np.ndarray, pos_ned_m: np.ndarray, leader_ref_ned_m: np.ndarray, leader_yaw_rad: np.ndarray,
                    slots_frd_m: np.ndarray, pwm_us: np.ndarray, armed: np.ndarray, rotor_thrust_n: np.ndarray,
                    hover_rotor_thrust_n: float, t_takeoff_end_s: float, t_land_start_s: float,
                    t_land_end_s: float, t_hover_window_s: tuple[float, float], burst_onset_s: float | None,
                    leader_index: int = 0, outcome: RunOutcome | None = None,
                    t_motion_end_s: float | None = None, present: np.ndarray | None = None,
                    leader_pos_ned_m: np.ndarray | None = None) -> dict:
    """Every figure of metrics.json (module docstring) from whole arrays sampled at times t (K,); `present`
    (K, N): the vehicles the pair distances count at each sample (all when None); `leader_pos_ned_m` (K, 3):
    the leader's position at each sample, where the leader changed (else column `leader_index`)."""
    stream = MetricsStream(capacity=t.shape[0], n_vehicles=pos_ned_m.shape[1], slots_frd_m=slots_frd_m,
                           hover_rotor_thrust_n=hover_rotor_thrust_n, t_takeoff_end_s=t_takeoff_end_s,
                           t_land_start_s=t_land_start_s, t_land_end_s=t_land_end_s,
                           t_hover_window_s=t_hover_window_s, burst_onset_s=burst_onset_s, leader_index=leader_index,
                           t_motion_end_s=t_motion_end_s)
    for k in range(0, t.shape[0], CHUNK_SAMPLES):
        s = slice(k, k + CHUNK_SAMPLES)
        stream.add(t=t[s], pos_ned_m=pos_ned_m[s], leader_ref_ned_m=leader_ref_ned_m[s],
                   leader_yaw_rad=leader_yaw_rad[s], pwm_us=pwm_us[s], armed=armed[s], rotor_thrust_n=rotor_thrust_n[s],
                   present=None if present is None else present[s],
                   leader_pos_ned_m=None if leader_pos_ned_m is None else leader_pos_ned_m[s])
    return stream.result(outcome)


CHUNK_SAMPLES = 256
"""Samples per `MetricsStream.add` call from a whole array (bounds the temporaries)."""


def safety_figures(*, enabled: bool, r_safe_m: float, updates: int, changed: int, max_change_m_s2: float,
                   min_obstacle_distance_m: float | None) -> dict:
    """The safety filter's activity: the fraction of vehicle-updates it changed, its largest change of a
    commanded acceleration (m/s^2), and the smallest centre-to-surface distance to a static obstacle."""
    return {"safety_filter": bool(enabled), "r_safe_m": float(r_safe_m),
            "safety_active_fraction": changed / updates if updates else 0.0,
            "safety_max_change_m_s2": float(max_change_m_s2),
            "min_obstacle_distance_m": min_obstacle_distance_m}


def judge_outcome(finite: bool, leader_err, formation_err, pair_dist, spacing_m: float = 0.0) -> RunOutcome:
    """NAN_VALUE (a non-finite position), COLLISION (a pair closer than 0.3 m), FLY_AWAY (leader 10 m off its
    reference, or a follower 10 m farther from its slot than the spacing), else COMPLETE."""
    if not finite:
        return RunOutcome.NAN_VALUE
    if np.isfinite(pair_dist).any() and np.min(pair_dist) < COLLISION_DISTANCE_M:
        return RunOutcome.COLLISION
    if float(np.max(leader_err, initial=0.0)) > FLY_AWAY_ERROR_M:
        return RunOutcome.FLY_AWAY
    if float(np.max(formation_err, initial=0.0)) > FLY_AWAY_ERROR_M + spacing_m:
        return RunOutcome.FLY_AWAY
    return RunOutcome.COMPLETE
