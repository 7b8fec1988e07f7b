"""Latency compensation in the commander (flight.prediction, docs/links.md): per vehicle, the latency from its
attitude-target echoes and the commands sent to it; the state each command is computed for.

`Compensation.observe(fleet, v)` feeds the vehicle's latest ATTITUDE_TARGET echo to its estimator;
`state(fleet, v, t_s)` is (position, velocity, horizon): the vehicle's sample at t_s carried `horizon` seconds
on by the commands already on their way; `sent(v, t_s, q, thrust)` records a command.  With no measured
latency beyond the baseline (a perfect link) the horizon is 0 and the state is the sample itself, bit for bit.
"""
from __future__ import annotations

import math

import numpy as np

from flight.prediction import CommandHistory, LatencyEstimator, carry_fleet, commanded_acc_ned_m_s2
from model.airframe import Airframe


LAG_S = 0.1
"""The onboard attitude loop's response, as a first-order lag of the acceleration reached behind the one
commanded (flight.prediction.carry_fleet), chosen in the harness (paper-s1 through the real firmware, seeds 0 and 1):
with 20 % loss, 50 ms and 10 ms jitter the formation RMS is 0.38-0.44 cm at a lag of 0.05 s, 0.24-0.29 cm at
0.1 s and 0.29-0.32 cm at 0.15 s (leader 0.62-0.69, 0.54-0.63, 0.49-0.58 cm against the reference held
between commands; against the reference at each instant, Harness.true_log, 0.26-0.28 cm at 0.1 s); with 40 %
loss, 100 ms and 20 ms jitter 1.5-1.6, 1.9-2.2 cm, and at 0.15 s the formation never settles (a longer horizon,
0.2 s, over which a slower model over-predicts): 0.1 s holds both."""


class Compensation:
    def __init__(self, airframe: Airframe, control_hz: float, *, enabled: bool = True) -> None:
        self.airframe = airframe
        self.period_s = 1.0 / control_hz
        self.baseline_s = self.period_s
        """Latency up to this is not compensated: a perfect link's (5 ms on ArduPilot, 10 ms on PX4 in the
        harness: one or two ticks of the firmware), which the gains were tuned with; a latency beyond it is
        predicted whole."""
        self.enabled = enabled
        self.lag_s = LAG_S
        self.latency: dict[int, LatencyEstimator] = {}
        self.history: dict[int, CommandHistory] = {}
        self._echo_t: dict[int, float] = {}
        self._sent_at: dict[int, float] = {}
        self._bridged: dict[int, float] = {}

    def sent(self, sysid: int, t_s: float, q_wxyz, thrust_n: float) -> None:
        self.sent_many([sysid], [t_s], [q_wxyz], [thrust_n])

    def sent_many(self, sysids: list[int], t_s: list[float], q_wxyz: list, thrust_n: list[float]) -> None:
        """`sent` for a batch of commands (one to each of `sysids`), their accelerations computed together."""
        if not self.enabled or not sysids:
            return
        af = self.airframe
        acc = commanded_acc_ned_m_s2(np.array(q_wxyz, dtype=float), np.array(thrust_n, dtype=float), af.mass_kg,
                                     af.gravity_m_s2)
        latency, history, sent_at = self.latency, self.history, self._sent_at
        for k, sysid in enumerate(sysids):
            est = latency.get(sysid)
            if est is None:
                est = latency[sysid] = LatencyEstimator(command_period_s=self.period_s)
                history[sysid] = CommandHistory(af.mass_kg, af.gravity_m_s2)
            est.commanded(t_s[k], q_wxyz[k])
            history[sysid].record(t_s[k], acc[k])
            sent_at[sysid] = t_s[k]

    def _observe(self, fleet, v) -> None:
        est = self.latency.get(v.sysid)
        t = float(fleet.target_t_s[v.slot])
        if est is None or not t > self._echo_t.get(v.sysid, -math.inf):
            return
        self._echo_t[v.sysid] = t
        est.echo(t, fleet.target_q_wxyz[v.slot])

    def horizon_s(self, sysid: int) -> float:
        est = self.latency.get(sysid)
        return est.horizon_s(self.baseline_s) if est is not None else 0.0

    def bridge(self, fleet, flying: list, fresh: list[int], stale_s: float) -> list[int]:
        """The slots of flying vehicles whose sample did not come (lost on the way): no command for 1.5 control
        periods of fleet time, a sample still within `stale_s`.  They are commanded from that sample carried to
        now (`base_t`).  On a perfect link every sample comes and nothing is bridged."""
        self._bridged.clear()
        if not self.enabled:
            return []
        now = fleet.now_s()
        out = []
        for v in flying:
            if v.lost or v.slot in fresh:
                continue
            last = self._sent_at.get(v.sysid)
            if last is None or now - last < 1.5 * self.period_s or fleet.own_age_s(v) > stale_s:
                continue
            self._bridged[v.sysid] = now
            out.append(v.slot)
        return out

    def base_t(self, fleet, v) -> float:
        """The time a command to v is made at: its sample's, or now for a bridged gap; takes its latest echo."""
        self._observe(fleet, v)
        return self._bridged.get(v.sysid, float(fleet.pos_t_s[v.slot]))

    def state(self, fleet, v, t_base_s: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(position, velocity, h): v's sample carried to t_base_s + h by the commands on their way."""
        pos, vel, h = self.states(fleet, [v], [t_base_s])
        return pos[0], vel[0], float(h[0])

    def states(self, fleet, vehicles: list, t_base_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions (K, 3), velocities (K, 3), h (K,)): each vehicle's sample carried to its t_base_s + h by the
        commands on their way (flight.prediction.carry_fleet, one array expression for them all); never below
        its home (LOCAL_POSITION_NED's origin).  A vehicle with nothing to carry (h = 0, its own sample's time:
        a perfect link) keeps its sample, bit for bit."""
        slots = np.fromiter((v.slot for v in vehicles), int, len(vehicles))
        h = np.fromiter((self.horizon_s(v.sysid) for v in vehicles), float, len(vehicles))
        t0 = fleet.pos_t_s[slots]
        span = np.asarray(t_base_s, dtype=float) - t0 + h
        pos, vel = fleet.pos_ned_m[slots], fleet.vel_ned_m_s[slots]  # (copies: fancy indexing)
        go = np.flatnonzero(span > 0.0)
        if go.size == 0:
            return pos, vel, h
        hists = [self.history[vehicles[j].sysid].arrays() for j in go]
        m = max(1, max(len(t) for t, _ in hists))
        cmd_t = np.full((go.size, m), np.inf)
        cmd_acc = np.zeros((go.size, m, 3))
        for r, (t, acc) in enumerate(hists):
            cmd_t[r, :t.size] = t
            cmd_acc[r, :t.size] = acc
        tau = np.fromiter((est.tau_s if (est := self.latency.get(vehicles[j].sysid)) is not None else 0.0
                           for j in go), float, go.size)
        p, vel_c = carry_fleet(pos[go], vel[go], t0[go], span[go], tau, self.lag_s, cmd_t, cmd_acc)
        ground_z = fleet.origin_ned_m[slots[go], 2]  # its home: never below it
        below = p[:, 2] > ground_z
        p[below, 2] = ground_z[below]
        vel_c[below, 2] = np.minimum(vel_c[below, 2], 0.0)
        pos[go], vel[go] = p, vel_c
        return pos, vel, h

    def forget(self, sysid: int) -> None:
        """A vehicle that comes back (restarted): its latency and commands are learnt afresh."""
        self.latency.pop(sysid, None)
        self.history.pop(sysid, None)
        self._echo_t.pop(sysid, None)
        self._sent_at.pop(sysid, None)
