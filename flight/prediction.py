"""Latency compensation for a ground station that commands over a slow link; pure (no I/O, no clocks).

A ground station computes a vehicle's command from a telemetry sample taken at the vehicle's time t; the
command reaches the vehicle and acts from about t + tau (tau: the uplink's delay, the ground station's own
time, the downlink's delay, and the wait for the firmware's next tick), and it keeps acting until the next
command arrives.  On a perfect link tau is about one control period, which the gains were tuned with; a radio
adds tens to hundreds of milliseconds, and the loop then acts on old news.  The compensation:

* `LatencyEstimator` measures tau in the vehicle's own clock, with no traffic of its own: the vehicle echoes
  the attitude target it flies (ATTITUDE_TARGET, stamped with its time T); the echo of the command made for
  sample time t_k shows that command acting at T, so T - t_k is a sample of tau plus the age of the command the
  vehicle flies at the echo (commands come faster than echoes: uniform over a command period, half of which
  is taken off; a command echoed twice counts once).  A robust running estimate (the median of the last
  `window` samples) follows the link.
* `CommandHistory` keeps the commands sent to a vehicle (sample time, attitude, thrust) and `carry_fleet`
  carries the vehicles' sampled states over the horizon with the accelerations those commands ask for, each
  acting from its own sample time + tau, reached through a first-order lag (a Smith predictor on the double
  integrator: the attitude loop onboard as that lag).  The commander then computes the command for the predicted state at t + horizon, and
  samples the leader's reference and the formation slots at that time too.
* `horizon_s` is the latency when it exceeds the perfect link's (`baseline_s`, one control period), else
  zero: on a perfect link the commands are exactly those without compensation.
"""
from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np

from model import quaternion as quat


@dataclasses.dataclass
class LatencyEstimator:
    """tau from attitude-target echoes (module docstring); times in the vehicle's clock, seconds."""

    command_period_s: float = 0.02
    window: int = 15
    max_s: float = 1.0
    """A sample beyond this (an echo of a command long held: the downlink lost what came after) is not tau."""
    match_tol: float = 1e-6

    def __post_init__(self) -> None:
        self._sent: collections.deque = collections.deque(maxlen=256)  # (t_sample_s, q as float32)
        self._samples: collections.deque = collections.deque(maxlen=self.window)
        self._last_echo_t_s = -math.inf
        self._last_match_t_s = -math.inf
        self.tau_s = 0.0
        self.samples = 0

    def commanded(self, t_sample_s: float, q_wxyz) -> None:
        self._sent.append((float(t_sample_s), np.asarray(q_wxyz, dtype=np.float32)))

    def echo(self, t_s: float, q_wxyz) -> None:
        """An ATTITUDE_TARGET at vehicle time t_s showing q_wxyz."""
        if not t_s > self._last_echo_t_s:
            return
        self._last_echo_t_s = t_s
        q = np.asarray(q_wxyz, dtype=np.float32)
        sent = self._sent
        for k in range(len(sent) - 1, -1, -1):
            t_k, q_k = sent[k]
            if t_k > t_s or not np.all(np.abs(q_k - q) <= self.match_tol):
                continue
            # a command like its neighbour (a steady hover) is ambiguous: the echo may be of either
            same = lambda j: 0 <= j < len(sent) and np.all(np.abs(sent[j][1] - q) <= self.match_tol)  # noqa: E731
            if t_k == self._last_match_t_s or same(k - 1) or (same(k + 1) and sent[k + 1][0] <= t_s):
                return  # the same command echoed again (only its first echo is news), or ambiguous
            self._last_match_t_s = t_k
            d = t_s - t_k
            if d <= self.max_s:
                self._samples.append(max(0.0, d - 0.5 * self.command_period_s))
                self.samples += 1
                self.tau_s = float(np.median(self._samples))
            return

    def horizon_s(self, baseline_s: float) -> float:
        """How far to predict: the latency when it exceeds `baseline_s` (what the loop was tuned with), else 0."""
        return self.tau_s if self.tau_s > baseline_s else 0.0

    def reset(self) -> None:
        self._sent.clear()
        self._samples.clear()
        self._last_match_t_s = -math.inf
        self.tau_s = 0.0


def commanded_acc_ned_m_s2(q_wxyz: np.ndarray, thrust_n: np.ndarray, mass_kg: float,
                           gravity_m_s2: float) -> np.ndarray:
    """(..., 3) the acceleration (NED, m/s^2) attitude targets q_wxyz (..., 4) with collective thrusts
    thrust_n (...) ask for: the thrust along body -z, rotated into NED, plus gravity (the same numbers for one
    command or a fleet's: each row on its own)."""
    f = -thrust_n / mass_kg
    body = np.stack((np.zeros_like(f), np.zeros_like(f), f), axis=-1)
    return quat.rotate(q_wxyz, body) + np.array([0.0, 0.0, gravity_m_s2])


@dataclasses.dataclass
class CommandHistory:
    """The commands sent to one vehicle: (sample time, commanded acceleration NED), oldest first, kept for
    `keep_s` seconds of sample time in two arrays (appended in place, compacted when full: no per-command
    allocation; a fleet's GCS records one per vehicle per control period)."""

    mass_kg: float
    gravity_m_s2: float
    keep_s: float = 2.0

    def __post_init__(self) -> None:
        self._t_s = np.empty(128)
        self._acc = np.empty((128, 3))
        self._lo = self._hi = 0  # the commands kept: rows [_lo, _hi)

    def __len__(self) -> int:
        return self._hi - self._lo

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(sample times (M,), commanded accelerations NED (M, 3)) of the commands kept, oldest first (views)."""
        return self._t_s[self._lo:self._hi], self._acc[self._lo:self._hi]

    def sent(self, t_sample_s: float, q_wxyz, thrust_n: float) -> None:
        self.record(t_sample_s, commanded_acc_ned_m_s2(np.asarray(q_wxyz, float), np.asarray(float(thrust_n)),
                                                       self.mass_kg, self.gravity_m_s2))

    def record(self, t_sample_s: float, acc: np.ndarray) -> None:
        """A command sent, as the acceleration it asks for (`commanded_acc_ned_m_s2`).  Kept in the order sent, at
        no earlier a time than the one before it: a vehicle flies the last command it received, so one sent
        after another made for a later instant (a gap bridged from the fleet's "now", then the late sample's own
        command) replaces it at once (equal times: the later acts)."""
        t = float(t_sample_s)
        if self._hi > self._lo and t < self._t_s[self._hi - 1]:
            t = float(self._t_s[self._hi - 1])
        if self._hi == self._t_s.size:  # full: move the kept rows to the front (twice the room if they fill half)
            n = self._hi - self._lo
            size = self._t_s.size * (2 if 2 * n > self._t_s.size else 1)
            ts, acc_old = np.empty(size), np.empty((size, 3))
            ts[:n], acc_old[:n] = self._t_s[self._lo:self._hi], self._acc[self._lo:self._hi]
            self._t_s, self._acc, self._lo, self._hi = ts, acc_old, 0, n
        self._t_s[self._hi] = t
        self._acc[self._hi] = acc
        self._hi += 1
        if self._t_s[self._lo] < t - self.keep_s:  # drop those older than keep_s
            self._lo += int(np.searchsorted(self._t_s[self._lo:self._hi], t - self.keep_s, side="left"))

    def segments(self, t_s: float, tau_s: float, horizon_s: float) -> list[tuple[float, np.ndarray]]:
        """(duration, acceleration) pieces over [t_s, t_s + horizon_s]: at time u the command of the latest
        sample time <= u - tau_s acts (before any: none, zero acceleration beyond gravity's balance)."""
        if not horizon_s > 1e-12:
            return []
        ts = self._t_s[self._lo:self._hi]
        end = t_s + horizon_s
        k = int(np.searchsorted(ts, t_s - tau_s + 1e-12, side="right")) - 1  # the command acting at t_s
        # where the later ones take over (sample times never decrease; one of an equal time replaces it at once)
        j = int(np.searchsorted(ts, end - tau_s - 1e-12, side="left"))
        out = []
        u = t_s
        for m in range(k + 1, j):
            stop = float(ts[m]) + tau_s
            if stop > u:
                out.append((stop - u, self._acc[self._lo + k] if k >= 0 else np.zeros(3)))
                u = stop
            k = m
        out.append((end - u, self._acc[self._lo + k] if k >= 0 else np.zeros(3)))
        return out


def _lag_p(tau: np.ndarray, lag_s: float) -> np.ndarray:
    """Position gained over tau by a unit step of commanded acceleration through the lag (tau^2/2 unlagged)."""
    if lag_s <= 0.0:
        return 0.5 * tau * tau
    return 0.5 * tau * tau - lag_s * (tau - lag_s * -np.expm1(-tau / lag_s))


def _lag_v(tau: np.ndarray, lag_s: float) -> np.ndarray:
    """Velocity gained over tau by a unit step of commanded acceleration through the lag (tau unlagged)."""
    if lag_s <= 0.0:
        return tau
    return tau - lag_s * -np.expm1(-tau / lag_s)


def carry_fleet(pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray, t_sample_s: np.ndarray, span_s: np.ndarray,
                tau_s: np.ndarray, lag_s: float, cmd_t_s: np.ndarray, cmd_acc_ned_m_s2: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """K vehicles' sampled states (K, 3) carried span_s (K,) on from their sample times by the commands sent to
    them, in one array expression (the segment-by-segment recursion it replaced is tests/test_prediction.py's
    oracle: equal within the slivers the recursion cuts; analytic values and a fine integration there too).

    cmd_t_s (K, M) and cmd_acc_ned_m_s2 (K, M, 3): each vehicle's commands kept (`CommandHistory.arrays`), padded
    with +inf times (and any accelerations).  Command k of a vehicle acts over [t_k + tau, t_{k+1} + tau).  The
    acceleration reached follows the commanded one through a first-order lag (linear, time-invariant), so a
    command is a box of two unit steps and the state at the end of the span is the sample's, plus the lag's
    response to the acceleration reached at the sample (from rest at the oldest command kept), plus each box's
    share: a step at s adds P(T - s) of position and V(T - s) of velocity at T (`_lag_p`, `_lag_v`)."""
    t0 = np.asarray(t_sample_s, dtype=float)[:, None]
    span = np.maximum(np.asarray(span_s, dtype=float), 0.0)
    start = cmd_t_s + np.asarray(tau_s, dtype=float)[:, None]
    stop = np.empty_like(start)
    stop[:, :-1] = start[:, 1:]
    stop[:, -1] = np.inf
    acc = np.where(np.isfinite(start)[..., None], cmd_acc_ned_m_s2, 0.0)
    pos = np.array(pos_ned_m, dtype=float)
    vel = np.array(vel_ned_m_s, dtype=float)
    if lag_s > 0.0:  # the acceleration reached at the sample: the commands acting before it, from rest
        acting = start < t0 - 1e-12
        w = np.exp((np.minimum(stop, t0) - t0) / lag_s) - np.exp((np.minimum(start, t0) - t0) / lag_s)
        a0 = np.einsum("km,kmi->ki", np.where(acting, w, 0.0), acc)
        decay = -np.expm1(-span / lag_s)
        pos += a0 * (lag_s * (span - lag_s * decay))[:, None]
        vel += a0 * (lag_s * decay)[:, None]
    end = t0 + span[:, None]
    s0 = np.clip(start, t0, end)  # each command's piece of [t0, t0 + span] (none: a point)
    s1 = np.clip(stop, t0, end)
    pos += vel_ned_m_s * span[:, None] + np.einsum("km,kmi->ki", _lag_p(end - s0, lag_s) - _lag_p(end - s1, lag_s), acc)
    vel += np.einsum("km,kmi->ki", _lag_v(end - s0, lag_s) - _lag_v(end - s1, lag_s), acc)
    return pos, vel
