"""The commander: every fresh, recent enough sample of a participant becomes one SET_ATTITUDE_TARGET, computed at
that sample's own time by flight.fleet_control.FleetController.

* Staleness gate: telemetry older than `stale_s` in its own clock, or more than `cross_domain_stale_s` behind
  the fleet time, never commands.
* In flight: the leader on its reference (`Formation.leader_sample`, position LQR); the followers by the
  sliding-mode law, grouped by act time (one vectorised call per ACT_GROUP_SPAN_S of them), against the leader's
  latest sample carried to their time (`leader_at`), which must be as recent as theirs (`stale_s` in one clock,
  `cross_domain_stale_s` across clocks), else they hold where they are; the others (a vehicle lost and heard
  again) idle on the ground, or hold in the air until their LAND mode shows (`on_back` starts that landing).
* Outside the flight: level idle on the ground, a hold in the air until the LAND mode shows.
* Safety (flight.safety): each batch against a `SafetyScene` of the formation carried to its time, every
  other vehicle heard an obstacle.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from flight.fleet_control import FleetController, SafetyScene, leader_at
from flight.formation import LeaderState, SlotReference
from flight.position import ThrustLimits
from flight.safety import UncontrolledVehicles, held_acceleration_ned_m_s2
from gcs.compensation import Compensation
from gcs.fleet import Vehicle
from gcs.profiles import Profile
from gcs.recording import Recording
from gcs.roles import Formation
from gcs.station import Station
from gcs.trust import AttitudeWatch
from model import quaternion as quat
from model.airframe import Airframe
from scenarios.spec import ScenarioSpec

REST_AFTER_S = 60.0
"""`resting_places` carries an uncontrolled vehicle's failsafe flight this much past its last report: every
failsafe we model has braked it to a stop long before (it keeps its speed for its GCS-loss timeout, a few s)."""

BATCH_MIN_SETPOINTS = 16
"""A turn that commands at least this many vehicles encodes their SET_ATTITUDE_TARGETs in one batch
(GcsLink.send_batch: link.batch_codec, byte-identical to pymavlink's); fewer, or a signed link, pymavlink each
(numpy's call overhead: bench/bench_codec.py, 0.3x at 3 vehicles, 4x at 100)."""
_SAT_FIELDS = ("time_boot_ms", "target_system", "target_component", "type_mask", "q", "body_roll_rate",
               "body_pitch_rate", "body_yaw_rate", "thrust")
"""SET_ATTITUDE_TARGET's fields in pymavlink's argument order (Profile.attitude_target_fields)."""
IDLE_THRUST_FRACTION = 0.05
GCS_TILT_MAX_RAD = math.radians(30.0)
"""The inversion's tilt limit: within ArduPilot's default ANGLE_MAX (30 deg; PX4 allows 45): a steeper target is
clipped by the firmware, and the clipped echo would read as another sender's (trust.AttitudeWatch)."""


ACT_GROUP_SPAN_S = 0.05
"""Followers whose commands act within this span of each other (sample time + latency horizon) are commanded in
one vectorised call, for the span's latest act time (their states carried to it).  Once the station is behind,
each vehicle's latency estimate differs by a few tens of ms: one call per distinct act time was five or ten calls
a turn (colocated-20 over UDP), the cost that kept it behind."""


def _spans(idx: np.ndarray, t: np.ndarray, span_s: float) -> list[np.ndarray]:
    """`idx` split into groups whose times t[idx] lie within `span_s` of the group's earliest (sorted by time)."""
    order = idx[np.argsort(t[idx], kind="stable")]
    groups, start = [], 0
    for k in range(1, order.size + 1):
        if k == order.size or t[order[k]] - t[order[start]] > span_s:
            groups.append(np.sort(order[start:k]))
            start = k
    return groups


SETPOINT_TIMEOUT = {"ArduPilot": ("GUID_TIMEOUT", 3.0), "PX4": ("COM_OF_LOSS_T", 1.0), "generic": ("", 0.0)}
"""Per firmware: the parameter after which a vehicle stops flying its last attitude target, and its default (s)."""


def _param_or(prof: Profile, v: Vehicle, name: str, default: float) -> float:
    """A parameter's echoed value if the station has read it, else the firmware's default."""
    if name and name in v.params:
        value = prof.param_value(v, name)
        if math.isfinite(value) and value >= 0.0:
            return value
    return default


class Commander:
    def __init__(self, station: Station, spec: ScenarioSpec, airframe: Airframe, formation: Formation,
                 profiles: dict[int, Profile], *, stale_s: float, cross_domain_stale_s: float,
                 recording: Recording | None, safety_link_delay_s: float | None = None,
                 control_hz: float = 50.0) -> None:
        self.st = station
        self.formation = formation
        self.profiles = profiles  # the mission's: sysid -> profile, read here
        self.stale_s = stale_s
        self.cross_domain_stale_s = cross_domain_stale_s
        self.rec = recording
        self.ctrl = FleetController(airframe, safety=spec.safety_filter(airframe),
                                    limits=ThrustLimits(tilt_max_rad=GCS_TILT_MAX_RAD))
        self.safety_link_delay_s = safety_link_delay_s
        self.comp = Compensation(airframe, control_hz)  # latency compensation and gap bridging
        self.watch: dict[int, AttitudeWatch] = {}  # sysid -> what it was commanded and how it followed
        self.hold_ned_m: dict[int, np.ndarray] = {}
        self.commands_sent = 0
        self.form_err_m: dict[int, float] = {}
        self.lead_err_m = math.nan
        self._flying = False
        self.batch_min_setpoints: int | None = BATCH_MIN_SETPOINTS
        """The batch encode's threshold (None: pymavlink for every setpoint)."""
        self._pending: list[tuple] | None = None  # this turn's setpoints' fields, while batching
        self._uncontrolled_rows: dict[int, tuple] = {}
        """slot -> what `_uncontrolled` found of that vehicle this turn (cleared each turn and when it is
        commanded: it reads the fleet, which a turn does not change, and the vehicle's own commands)."""

    def _in_land_mode(self, v: Vehicle) -> bool:
        prof = self.profiles[v.sysid]
        return prof.in_mode(v, prof.land_mode)

    def command(self, fresh: list[int], participants: list[Vehicle], taken_out, *, flying: bool,
                on_back: Callable[[Vehicle], None]) -> None:
        """Command the participants among the fresh slots (not taken out, recent enough); `flying`: the
        formation flight (else idle or hold); `on_back(v)` for an airborne participant out of the formation.
        With many fresh slots on an unsigned link, the setpoints leave together at the end, in the order they
        were computed, encoded in one batch (`BATCH_MIN_SETPOINTS`)."""
        self._uncontrolled_rows.clear()
        n = self.batch_min_setpoints
        if n is not None and len(fresh) >= n and self.st.link.batch_send_ok:
            self._pending = []
        try:
            self._command(fresh, participants, taken_out, flying=flying, on_back=on_back)
        finally:
            self._flush()

    def _flush(self, keep_batching: bool = False) -> None:
        """Send the setpoints kept for the batch, in order (each vehicle's route, the GCS's next sequence numbers)."""
        rows = self._pending
        self._pending = [] if keep_batching and rows is not None else None
        if not rows:
            return
        if len(rows) < self.batch_min_setpoints:  # fewer than planned (stale, taken out): one by one
            for r in rows:
                self.st.link.send(self.st.mav.set_attitude_target_encode(*r), r[1])
            return
        cols = dict(zip(_SAT_FIELDS, zip(*rows)))
        self.st.link.send_batch("SET_ATTITUDE_TARGET", list(cols["target_system"]),
                                **{f: np.array(c, dtype=float if f == "q" else None) for f, c in cols.items()})

    def _command(self, fresh: list[int], participants: list[Vehicle], taken_out, *, flying: bool,
                 on_back: Callable[[Vehicle], None]) -> None:
        fleet = self.st.fleet
        if flying:  # a flying vehicle whose sample the uplink lost: commanded from its last, carried to now
            fm = self.formation
            fresh = fresh + self.comp.bridge(fleet, ([fm.leader] if fm.leader is not None else []) + fm.followers,
                                             fresh, self.stale_s)
        by_slot = fleet.by_slot
        part = {v.sysid for v in participants}
        fresh_v = [v for v in (by_slot[s] for s in fresh) if v.sysid in part and not v.lost
                   and v.sysid not in taken_out and fleet.own_age_s(v) <= self.stale_s
                   and fleet.t_s - fleet.pos_t_s[v.slot] <= self.cross_domain_stale_s]
        if not fresh_v:
            return
        self._flying = flying
        if not flying:
            for v in fresh_v:
                if not fleet.is_airborne(v):
                    self._idle(v, fleet.pos_t_s[v.slot])
                elif not self._in_land_mode(v):
                    self._hold(v, fleet.pos_t_s[v.slot])  # until its LAND mode shows: hold where it is
            return
        fm = self.formation
        lead = fm.leader
        if lead is not None and lead in fresh_v:
            self._command_leader(lead)
        followers = set(fm.followers)
        fol = [v for v in fresh_v if v is not lead and v in followers]
        if fol:
            self._command_followers(fol)
        for v in fresh_v:  # participants out of the formation (one lost and found again): idle on the ground,
            if v is not lead and v not in followers:  # landed by their LAND mode in the air (never idle thrust)
                if not fleet.is_airborne(v):
                    self._idle(v, fleet.pos_t_s[v.slot])
                    continue
                self._flush(keep_batching=True)  # what on_back sends goes after the setpoints so far
                on_back(v)
                if not self._in_land_mode(v):
                    self._hold(v, fleet.pos_t_s[v.slot])

    # ---- the commands ----------------------------------------------------------------------------
    def _send(self, v: Vehicle, t_fleet_s: float, q_wxyz, thrust_n: float) -> None:
        self._send_many([v], [t_fleet_s], [q_wxyz], [thrust_n])

    def _send_many(self, vehicles: list[Vehicle], t_fleet_s, q_wxyz, thrust_n) -> None:
        """One SET_ATTITUDE_TARGET to each vehicle (its sample time, attitude target, collective thrust), in order;
        the latency compensation's bookkeeping of the batch in one call."""
        sent_q, sent_t, sent_thrust = [], [], []
        pending = self._pending
        rec = self.rec if self._flying else None
        t_now = self.st.fleet.t_s
        for v, t, q, thrust in zip(vehicles, t_fleet_s, q_wxyz, thrust_n):
            prof = self.profiles[v.sysid]
            tb = int(round((t + (v.clock_offset_s or 0.0)) * 1000.0))
            fields = prof.attitude_target_fields(v, tb, q, float(prof.thrust_normalised(thrust)))
            if pending is not None:
                pending.append(fields)
            else:
                self.st.link.send(self.st.mav.set_attitude_target_encode(*fields), v.sysid)
            q = fields[4]
            self._uncontrolled_rows.pop(v.slot, None)
            self.commands_sent += 1
            sent_q.append(q)
            sent_t.append(t)
            sent_thrust.append(thrust)
            w = self.watch.get(v.sysid)
            if w is None:
                w = self.watch[v.sysid] = AttitudeWatch()
            w.commanded(t, q)
            if rec is not None:
                # how far the fleet's clock had run past the sample when its command left: the GCS's lag in
                # the vehicles' time (grows when the SITL runs faster than the GCS can follow)
                rec.latency_s.append(t_now - t)
        self.comp.sent_many([v.sysid for v in vehicles], sent_t, sent_q, sent_thrust)

    def _idle(self, v: Vehicle, t_fleet_s: float) -> None:
        """Level at the current heading; zero thrust, or a spin-up idle (IDLE_THRUST_FRACTION) when armed,
        as ArduPilot's MOT_SPIN_ARM: the motors turn, the vehicle stays on the ground."""
        q = self.st.fleet.q_wxyz[v.slot]
        yaw = float(quat.yaw_of(q)) if np.all(np.isfinite(q)) else 0.0
        thrust = IDLE_THRUST_FRACTION * self.profiles[v.sysid].max_thrust_n if v.armed else 0.0
        self._send(v, t_fleet_s, quat.from_euler(0.0, 0.0, yaw), thrust)

    def _hold(self, v: Vehicle, t_fleet_s: float) -> None:
        """Hold where the vehicle was when it began holding (position LQR, level, its heading)."""
        fleet = self.st.fleet
        s = v.slot
        hold = self.hold_ned_m.setdefault(v.sysid, fleet.pos_ned_m[s].copy())
        yaw = quat.yaw_of(fleet.q_wxyz[s]) if np.all(np.isfinite(fleet.q_wxyz[s])) else 0.0
        sp = self.ctrl.track(fleet.pos_ned_m[s:s + 1], fleet.vel_ned_m_s[s:s + 1], hold[None], np.zeros((1, 3)),
                             np.zeros((1, 3)), np.array([yaw]), scene=self._safety_scene(t_fleet_s, [s]))
        self._send(v, t_fleet_s, sp.q_wxyz[0], sp.thrust_n[0])
        self._note_safety(t_fleet_s, [v])

    def _command_leader(self, lead: Vehicle) -> None:
        fleet = self.st.fleet
        s = lead.slot
        tb = self.comp.base_t(fleet, lead)  # the sample's time, or now for a bridged gap
        pos, vel, h = self.comp.state(fleet, lead, tb)  # carried to tb + h, h the latency (0 on a perfect link)
        tm = tb - self.formation.t0_s + h
        p, vv, a, yaw, _, _ = self.formation.leader_sample(tm)
        sp = self.ctrl.track(pos[None], vel[None], p[None], vv[None], a[None],
                             np.array([yaw]), scene=self._safety_scene(tb + h, [s]))
        self._send(lead, tb, sp.q_wxyz[0], sp.thrust_n[0])
        self._note_safety(tb, [lead])
        self.lead_err_m = float(np.linalg.norm(pos - p))
        if self.rec is not None:
            self.rec.leader_ref.append((tm, p[0], p[1], p[2], yaw, lead.sysid))

    def _command_followers(self, fol: list[Vehicle]) -> None:
        fleet = self.st.fleet
        fm = self.formation
        lead = fm.leader
        slots = np.array([v.slot for v in fol])
        t_f = fleet.pos_t_s[slots]
        ok = np.zeros(len(fol), dtype=bool)
        if lead is not None and not lead.lost:
            bound = np.array([self.stale_s if v.domain is lead.domain else self.cross_domain_stale_s for v in fol])
            ok = np.abs(t_f - fleet.pos_t_s[lead.slot]) <= bound
        # followers whose leader is stale hold where they are
        for j in np.flatnonzero(~ok):
            self._hold(fol[j], t_f[j])
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            return
        for v in (fol[j] for j in idx):
            self.hold_ned_m.pop(v.sysid, None)
        rows_map = fm.rows
        ls = lead.slot
        t_b = np.array([self.comp.base_t(fleet, v) for v in fol])  # the samples' times, or now for a bridged gap
        horizon = np.array([self.comp.horizon_s(v.sysid) for v in fol])
        t_act = t_b + horizon  # the time each command acts for
        # one vectorised call per span of ACT_GROUP_SPAN_S of act times, at the span's latest: every follower's state
        # carried to it (its own sample and the commands on their way), the law and the filter on one snapshot
        # (docs/safety.md, "One snapshot a turn"); followers of one SITL on a perfect link share one act time
        for g in _spans(idx, t_act, ACT_GROUP_SPAN_S):
            t = float(t_act[g].max())
            tm = t - fm.t0_s
            lp, lv, la, yaw, yaw_rate, yaw_acc = fm.leader_sample(tm)
            dt = np.full(g.size, t - fleet.pos_t_s[ls])
            pos_l, vel_l = leader_at(fleet.pos_ned_m[ls], fleet.vel_ned_m_s[ls], la, dt)
            k = g.size
            leader = LeaderState(pos_l, vel_l, np.broadcast_to(la, (k, 3)), np.full(k, yaw), np.full(k, yaw_rate),
                                 np.full(k, yaw_acc))
            ref = fm.slot_ref(tm)
            rows = np.array([rows_map[fol[j].sysid] for j in g])
            sref = SlotReference(ref.offset_frd_m[rows],
                                 None if ref.rate_frd_m_s is None else np.broadcast_to(ref.rate_frd_m_s, ref.offset_frd_m.shape)[rows],
                                 None if ref.acc_frd_m_s2 is None else np.broadcast_to(ref.acc_frd_m_s2, ref.offset_frd_m.shape)[rows])
            fs = slots[g]
            t_base = np.where(t_act[g] == t, t_b[g], t - horizon[g])
            pos_f, vel_f, _ = self.comp.states(fleet, [fol[j] for j in g], t_base)
            sp, out = self.ctrl.follow(leader, pos_f, vel_f, sref, scene=self._safety_scene(t, fs))
            self._note_safety(t, [fol[j] for j in g])
            err = np.linalg.norm(out.error_frd_m, axis=1)
            vs = [fol[j] for j in g]
            self._send_many(vs, t_b[g], sp.q_wxyz, sp.thrust_n)
            for n_, v in enumerate(vs):
                self.form_err_m[v.sysid] = float(err[n_])

    def forget(self, sysid: int) -> None:
        """A vehicle restarted (rejoin): what it was commanded, its hold and its latency are history."""
        self.watch.pop(sysid, None)
        self.hold_ned_m.pop(sysid, None)
        self.comp.forget(sysid)

    # ---- safety (flight.safety through FleetController) ------------------------------------------
    def place_obstacles(self, spec: ScenarioSpec, airframe: Airframe, obstacles) -> None:
        """The filter's static obstacles where the flight puts them (`ScenarioSpec.static_obstacles`)."""
        if self.ctrl.safety is not None:
            self.ctrl.safety = spec.safety_filter(airframe, obstacles=obstacles)

    def _safety_scene(self, t_s: float, slots) -> SafetyScene | None:
        """The filter's view for commands at fleet time t_s to the vehicles in `slots`: the vehicles flying in
        the formation (carried to t_s), and every other vehicle heard (lost, silent, not in the mission) as an
        obstacle with its last state and that state's age."""
        if self.ctrl.safety is None:
            return None
        fleet = self.st.fleet
        fm = self.formation
        # a member whose latest sample is older than cross_domain_stale_s (the bound on a sample's lag behind the
        # fleet time) has fallen silent (not yet lost): an obstacle flown by its failsafe like a lost one, not a
        # vehicle carried on at its last velocity; a sample only late by the link's jitter keeps it a member
        members = np.array([v.slot for v in ([fm.leader] if fm.leader is not None else []) + fm.followers
                            if not v.lost], dtype=int)
        flying = members[t_s - fleet.pos_t_s[members] <= self.cross_domain_stale_s].tolist()
        row_of = {s: k for k, s in enumerate(flying)}
        for s in slots:
            if s not in row_of:
                row_of[s] = len(flying)
                flying.append(s)
        idx = np.array(flying, dtype=int)
        dt = (t_s - fleet.pos_t_s[idx])[:, None]
        pos = fleet.pos_ned_m[idx] + fleet.vel_ned_m_s[idx] * np.where(np.isfinite(dt), dt, 0.0)
        other = np.array(sorted(v.slot for v in fleet.vehicles.values() if v.slot not in row_of), dtype=int)
        others = self._uncontrolled(other, t_s)
        rows = np.array([row_of[s] for s in slots], dtype=int)
        delay = self._link_delay_s(slots) + max(fleet.t_s - t_s, 0.0)
        return SafetyScene(pos, fleet.vel_ned_m_s[idx], rows, others, delay, ~fleet.airborne(idx))

    def resting_places(self, slots: list[int], t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Where the vehicles in `slots` (the station does not command them: lost, dropped, taken out) come to
        rest by their own failsafes, as the safety filter predicts them (`_uncontrolled`, carried on until they
        must have stopped): (north, east) (U, 2), and the clearance a landing vehicle keeps from each (the
        filter's D_s plus the prediction's uncertainty radius); None without a filter."""
        if self.ctrl.safety is None:
            return None
        idx = np.array(sorted(slots), dtype=int)
        now = self._uncontrolled(idx, t_s)
        others = dataclasses.replace(now, age_s=now.age_s + REST_AFTER_S)  # (braked to a stop long before)
        pos, _vel, radius, _growing = self.ctrl.safety.predict(others)
        ok = np.isfinite(pos).all(axis=1) & np.isfinite(radius)
        return pos[ok, :2], (self.ctrl.safety.config.d_s_m + radius)[ok]

    def _link_delay_s(self, slots) -> float:
        """The filter's allowance for the link: the one given, or the largest latency measured (sample to the
        vehicle flying its command, from the attitude-target echoes) among the vehicles commanded."""
        if self.safety_link_delay_s is not None:
            return self.safety_link_delay_s
        by_slot = self.st.fleet.by_slot
        taus = [est.tau_s for est in (self.comp.latency.get(by_slot[s].sysid) for s in slots) if est is not None]
        return max(taus, default=0.0)

    def _uncontrolled(self, slots: np.ndarray, t_s: float) -> UncontrolledVehicles:
        """The vehicles in `slots` as obstacles: their last state, its age, and what their own failsafe does with
        them (flight.safety.UncontrolledVehicles), as this station set it up: one of the mission's vehicles keeps
        its last attitude target (the echo heard) until its setpoint timeout (ArduPilot GUID_TIMEOUT, PX4
        COM_OF_LOSS_T); then ArduPilot levels and keeps its speed until its GCS failsafe (FS_GCS_TIMEOUT) lands it,
        PX4 holds (brakes) at once.  A vehicle not ours: no acceleration, its speed kept `lost_carry_s`."""
        fleet = self.st.fleet
        age = t_s - fleet.pos_t_s[slots]
        if not len(slots):  # nothing uncontrolled: the arrays as the loop below would leave them, empty
            z = np.zeros(0)
            return UncontrolledVehicles(fleet.pos_ned_m[slots], fleet.vel_ned_m_s[slots], age, np.zeros((0, 3)),
                                        z, z.copy(), z.copy(), z.copy(), fleet.origin_ned_m[slots, 2])
        by_slot = fleet.by_slot
        carry = self.ctrl.safety.config.lost_carry_s
        acc = held_acceleration_ned_m_s2(fleet.target_q_wxyz[slots], self.ctrl.safety.config.gravity_m_s2)
        hold, coast, spread = np.zeros(len(slots)), np.full(len(slots), carry), np.zeros(len(slots))
        land = np.zeros(len(slots))  # a vehicle not ours may land at any time
        for k, s in enumerate(slots):
            v = by_slot[s]
            known = self._uncontrolled_rows.get(s)  # this turn's (the fleet and its commands unchanged since)
            if known is not None:
                acc[k], hold[k], coast[k], spread[k], land[k] = known
                continue
            prof = self.profiles.get(v.sysid)
            if prof is None or not math.isfinite(fleet.pos_t_s[s]):
                acc[k] = 0.0
            else:
                hist = self.comp.history.get(v.sysid)
                last = hist.segments(float(fleet.pos_t_s[s]), 0.0, 1e-9) if hist is not None else []
                if last:  # the command made for its last sample: the latest it can have flown (not its echo, older)
                    acc[k] = last[0][1]
                elif not math.isfinite(fleet.target_t_s[s]):
                    acc[k] = 0.0
                acc[k, 2] = 0.0  # the failsafes hold its height
                t_a = _param_or(prof, v, *SETPOINT_TIMEOUT[prof.name])
                hold[k] = t_a
                gcs_loss = prof.gcs_loss_timeout_s if math.isfinite(prof.gcs_loss_timeout_s) else math.inf
                hb = self.st.heartbeat_period_s or 0.0
                if prof.name == "ArduPilot":  # its GCS failsafe counts from the last of our HEARTBEATs it heard
                    coast[k] = max(t_a, gcs_loss)
                    spread[k] = hb
                    land[k] = max(gcs_loss - hb, 0.0)
                else:  # PX4: HOLD, then LAND QS_OFL_LAND_T later, or its GCS failsafe's LAND if that comes first
                    coast[k] = t_a
                    land[k] = max(min(t_a + _param_or(prof, v, "QS_OFL_LAND_T", 5.0), gcs_loss - hb), 0.0)
            self._uncontrolled_rows[s] = (acc[k].copy(), hold[k], coast[k], spread[k], land[k])
        return UncontrolledVehicles(fleet.pos_ned_m[slots], fleet.vel_ned_m_s[slots], age,
                                    acc, hold, coast, spread, land, fleet.origin_ned_m[slots, 2])

    def _note_safety(self, t_s: float, vehicles: list[Vehicle]) -> None:
        if self.rec is not None and self.ctrl.last_changed.any():
            for v, changed in zip(vehicles, self.ctrl.last_changed):
                if changed:
                    self.ctrl.stats.changed_at.append((t_s, v.sysid))
