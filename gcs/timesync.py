"""TIMESYNC clock alignment: one vehicle clock against the ground station's, from request/answer round trips.

Pure: no I/O and no clock reads; every time is passed in.  The ground station sends TIMESYNC with tc1 = 0 and
ts1 = its own time (ns); a vehicle answers with tc1 = its own time (ns) and ts1 echoed (MAVLink's Time
Synchronization protocol; PX4, ArduPilot and swarm-sitl answer; PX4 and MAVSDK also ask).  A round trip gives
one sample: the vehicle's clock read `vehicle_s` at some instant between the request's departure `sent_s` and the
answer's arrival `received_s` (ground-station seconds), taken, as PX4 and MAVSDK take it, to be the midpoint; the
error of that is at most half the round-trip time (RTT) times the clock's rate, and zero on a symmetric path.

The filter is PX4's (src/modules/mavlink/mavlink_timesync / lib/timesync): a round trip far above the running RTT
is rejected (`RTT_REJECT_FACTOR`, `RTT_REJECT_FLOOR_S`; `MAX_CONSECUTIVE_HIGH_RTT` in a row mean the link is
slower now, and the running RTT is re-learnt), the offset is an exponential filter with a skew term whose gains
fall from `ALPHA_INITIAL` to `ALPHA_FINAL` over `CONVERGENCE_SAMPLES` samples (PX4's curve) after a convergence
phase of as many, and a sample further than `JUMP_S` from the estimate once converged is held back; `MAX_CONSECUTIVE_JUMP`
of them in a row are a clock jump (a reboot, a restarted simulator): the filter restarts from them.  Two
differences, both for a simulator: the skew is a *rate* (vehicle seconds per ground-station second, the SITL's
speedup; PX4's per-sample skew assumes a fixed request period and a rate near 1), and the gains are scaled to
1-2 Hz requests (PX4 asks at 10 Hz with a 500-sample window).  And the convergence phase is a robust line
(Theil-Sen) through its samples, not the filter with high gains: swarm-sitl over UDP answered its first request
107 ms off while its process caught up, which set PX4's first-difference skew so wrong that the estimate took a
clock jump for the truth.  The skew gain follows the offset gain as an
alpha-beta filter's does (Benedict-Bordner: beta = alpha^2 / (2 - alpha)).

Quality (`quality()`), the figures the ground station shows: the running RTT (ground-station s), the bound
rate x RTT / 2 (vehicle s) that a path's asymmetry can bias one sample by, and the RMS of the last
`SPREAD_SAMPLES` accepted samples' residuals against the estimate (vehicle s): the estimate's own jitter.
"""
from __future__ import annotations

import math
from collections import deque

RTT_REJECT_FACTOR = 3.0
"""A round trip longer than this times the running RTT, plus `RTT_REJECT_FLOOR_S`, is rejected."""
RTT_REJECT_FLOOR_S = 0.002
"""Ground-station seconds added to the rejection bound (a loopback's RTT is tens of microseconds: scheduling noise
would reject most of it)."""
MAX_CONSECUTIVE_HIGH_RTT = 5
"""Rejected round trips in a row after which the running RTT is re-learnt from the latest (PX4: 5)."""
RTT_GAIN = 0.1
"""The running RTT's exponential gain (accepted round trips only)."""
JUMP_S = 0.1
"""Vehicle seconds (plus rate x RTT) a converged estimate's residual may reach (PX4's MAX_DEVIATION_SAMPLE)."""
MAX_CONSECUTIVE_JUMP = 5
"""Residuals above `JUMP_S` in a row that are a clock jump: the filter restarts (PX4: 5)."""
CONVERGENCE_SAMPLES = 10
"""Accepted samples of the convergence phase (5 s at 2 Hz); the estimate is `converged` after them."""
ALPHA_INITIAL = 0.2
ALPHA_FINAL = 0.1
SPREAD_SAMPLES = 10
"""Accepted samples whose residuals make `residual_rms_s`."""


def _median(xs: list[float]) -> float:
    xs = sorted(xs)
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


class TimesyncEstimator:
    """The vehicle's clock as a function of the ground station's: `vehicle_time_s(gcs_s)`, from `observe` of
    each round trip.  Vehicle time is modelled as tau(t) = tau0 + rate (t - t0) about the latest sample."""

    def __init__(self) -> None:
        self.accepted = 0
        self.rejected_rtt = 0
        self.held = 0
        """Samples held back as too far from a converged estimate (not applied)."""
        self.jumps = 0
        self.bad = 0
        self._reset()

    def _reset(self) -> None:
        self._n = 0  # samples in the current filter run
        self._t0_s = math.nan
        self._tau0_s = math.nan
        self.rate = 1.0
        self.rtt_s = math.nan
        self._high_rtt = 0
        self._high_dev = 0
        self._residuals: deque[float] = deque(maxlen=SPREAD_SAMPLES)
        self._phase: list[tuple[float, float]] = []  # the convergence phase's samples (GCS s, vehicle s)

    @property
    def converged(self) -> bool:
        return self._n >= CONVERGENCE_SAMPLES

    def vehicle_time_s(self, gcs_s: float) -> float:
        """The vehicle's clock (s) when the ground station's reads gcs_s; NaN before the first sample."""
        return self._tau0_s + self.rate * (gcs_s - self._t0_s)

    def offset_s(self, gcs_s: float) -> float:
        """Vehicle clock - ground-station clock (s) at gcs_s (it changes with time when the rate is not 1)."""
        return self.vehicle_time_s(gcs_s) - gcs_s

    def observe(self, sent_s: float, vehicle_s: float, received_s: float) -> str:
        """One round trip: the request left at sent_s and its answer, the vehicle's clock vehicle_s, arrived at
        received_s (ground-station s).  Returns what became of it: "accepted", "high_rtt" (rejected), "held" (far
        from the estimate), "jump" (the filter restarted from it) or "bad" (not a round trip: non-finite,
        negative RTT)."""
        rtt = received_s - sent_s
        if not (math.isfinite(sent_s) and math.isfinite(vehicle_s) and math.isfinite(rtt)) or rtt < 0:
            self.bad += 1
            return "bad"
        if math.isfinite(self.rtt_s) and rtt > RTT_REJECT_FACTOR * self.rtt_s + RTT_REJECT_FLOOR_S:
            self._high_rtt += 1
            if self._high_rtt < MAX_CONSECUTIVE_HIGH_RTT:
                self.rejected_rtt += 1
                return "high_rtt"
            self.rtt_s = rtt  # the link is slower now: re-learn its RTT from this one
        t = sent_s + 0.5 * rtt
        self._high_rtt = 0
        if self._n == 0:
            self._start(t, vehicle_s, rtt)
            return "accepted"
        predicted = self.vehicle_time_s(t)
        residual = vehicle_s - predicted
        if self.converged and abs(residual) > JUMP_S + self.rate * rtt:
            self._high_dev += 1
            if self._high_dev < MAX_CONSECUTIVE_JUMP:
                self.held += 1
                return "held"
            self.jumps += 1
            self._reset()
            self._start(t, vehicle_s, rtt)
            return "jump"
        self._high_dev = 0
        dt = t - self._t0_s
        if self._n < CONVERGENCE_SAMPLES:
            self._phase.append((t, vehicle_s))
            self._fit(t)
        else:
            progress = min(1.0, (self._n - CONVERGENCE_SAMPLES) / CONVERGENCE_SAMPLES)
            p = 1.0 if progress >= 1.0 else 1.0 - math.exp(0.5 * (1.0 - 1.0 / (1.0 - progress)))
            alpha = p * ALPHA_FINAL + (1.0 - p) * ALPHA_INITIAL
            beta = alpha * alpha / (2.0 - alpha)
            self._tau0_s = predicted + alpha * residual
            if dt > 0:
                self.rate += beta * residual / dt
            self._t0_s = t
            self._residuals.append(residual)
        self.rtt_s += RTT_GAIN * (rtt - self.rtt_s)
        self._n += 1
        self.accepted += 1
        return "accepted"

    def _fit(self, t: float) -> None:
        """The convergence phase's line through its samples, robustly (Theil-Sen: the median of the pairwise
        slopes, the median intercept), so that one wild early answer (a simulator still catching up its clock)
        cannot set the rate; at its end the residuals against it seed `residual_rms_s` (those within 5 median
        absolute residuals)."""
        ph = self._phase
        slopes = sorted((v2 - v1) / (t2 - t1) for i, (t1, v1) in enumerate(ph) for t2, v2 in ph[i + 1:] if t2 > t1)
        if slopes:
            self.rate = _median(slopes)
        self._t0_s = t
        self._tau0_s = _median([v + self.rate * (t - ti) for ti, v in ph])
        if len(ph) >= CONVERGENCE_SAMPLES:
            res = [v - self.vehicle_time_s(ti) for ti, v in ph]
            mad = _median([abs(r) for r in res])
            self._residuals.extend(r for r in res if abs(r) <= 5.0 * mad)

    def _start(self, t: float, vehicle_s: float, rtt: float) -> None:
        self._phase = [(t, vehicle_s)]
        self._t0_s, self._tau0_s = t, vehicle_s
        self.rtt_s = rtt
        self._n = 1
        self.accepted += 1

    def quality(self) -> dict:
        """The estimate's figures (SI: RTT in ground-station s, the rest in vehicle s)."""
        res = list(self._residuals)
        rms = math.sqrt(sum(r * r for r in res) / len(res)) if res else math.nan
        return {"samples": self.accepted, "converged": self.converged, "rtt_s": self.rtt_s, "rate": self.rate,
                "asymmetry_bound_s": self.rate * self.rtt_s / 2.0, "residual_rms_s": rms,
                "rejected_rtt": self.rejected_rtt, "held": self.held, "jumps": self.jumps, "bad": self.bad}
