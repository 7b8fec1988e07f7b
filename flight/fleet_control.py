"""The fleet's control math, vectorised across vehicles; pure (no I/O, no clocks, no pymavlink).  The ground
station (gcs/mission.py) and the offline runner (scenarios/offline.py) both fly with it.

    leader:    trajectory sample -> flight.position.PositionLqr -> attitude + thrust (N)
    followers: leader state + slots -> flight.formation.FormationSmc (eq. 23) -> commanded acceleration
               -> flight.position.acceleration_to_attitude_thrust -> attitude + thrust (N)
    hold:      PositionLqr towards a fixed point (a follower whose leader is stale or lost)

The ground station commands the leader and each batch of followers when their telemetry arrives (`track`,
`follow`); the offline runner, which sees the whole fleet at every control period, commands it in one batch
(`command_fleet`: one safety-filter pass over every vehicle, one inversion).

The leader's state seen by a follower is the leader's latest telemetry carried to the follower's own sample
time by the leader's velocity and its reference acceleration (`leader_at`), never further than the
staleness bound (checked by the caller).

Safety (flight.safety, docs/safety.md): with a filter, every commanded acceleration (the leader's LQR and the
followers' formation law alike) passes the collision-avoidance filter before the inversion, against a
`SafetyScene`: the vehicles the station commands (their latest states, carried to the commands' time) and
those it does not (lost, silent, not in the mission: obstacles with a growing uncertainty).

Slot transitions (shape or spacing changed in flight, a follower promoted to leader): the followers are
reassigned to the new slots by the assignment that minimises the sum of squared displacements
(scipy.optimize.linear_sum_assignment, as in Turpin, Michael and Kumar's CAPT, 2014), and every slot moves
with one common minimum-jerk timing, in polar form about the leader (`SlotTransition`): a follower never
comes closer to the leader than its start or goal radius, and the optimal assignment keeps the followers'
paths from crossing in the cases we fly (tests check every pair stays > 0.5 m apart).

After a leader's loss (`reform_after_promotion`) the followers re-form in the mission's shape about the new
leader when that move ends `REFORM_STEADY_S` before the landing begins; when it would not (a large lattice
that lost a whole side: half a hex of 50 needs 15-18 s to become a hex about one of them), they keep their
places, the old formation's slots taken about the new leader's, a move of no more than their tracking errors.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import linear_sum_assignment

from flight.attitude import AttitudeThrustSetpoint
from flight.formation import FormationGains, FormationOutput, FormationSmc, LeaderState, SlotReference
from flight.planner import min_jerk_profile, timed_for_limits
from flight.position import PositionLqr, ThrustLimits, acceleration_to_attitude_thrust
from flight.safety import SafetyFilter, UncontrolledVehicles
from model.airframe import Airframe


@dataclasses.dataclass
class SafetyScene:
    """What the safety filter sees for one batch of commands: every commanded vehicle's state (N, 3), and the
    vehicles not commanded; `rows` (K,) are the batch's vehicles among the N."""

    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    rows: np.ndarray
    others: UncontrolledVehicles
    delay_s: float = 0.0
    """How much later than the states' time the commands act (the link's delay, added to the barrier's)."""
    grounded: np.ndarray | None = None
    """(N,) bool: on the ground (the ground station's: not in the air by its one predicate, gcs.fleet's
    `Fleet.airborne`): never tilted by the filter (`SafetyFilter.filter(grounded=...)`)."""


@dataclasses.dataclass
class SafetyStats:
    """The filter's activity over a mission: vehicle-updates filtered, changed, and the largest change."""

    updates: int = 0
    changed: int = 0
    max_change_m_s2: float = 0.0
    changed_at: list = dataclasses.field(default_factory=list)
    """(t_s, sysid) of every changed command, for the top view."""


class FleetController:
    def __init__(self, airframe: Airframe | None = None, *, position: PositionLqr | None = None,
                 formation_gains: FormationGains | None = None, limits: ThrustLimits | None = None,
                 safety: SafetyFilter | None = None) -> None:
        self.airframe = airframe or Airframe()
        self.limits = limits or ThrustLimits()
        self.position = position or PositionLqr(self.airframe, limits=self.limits)
        self.formation = FormationSmc(formation_gains)
        self.safety = safety
        self.stats = SafetyStats()
        self.last_changed = np.zeros(0, dtype=bool)
        """Which vehicles of the last track/follow call the filter changed."""

    def _safe(self, acc_ned_m_s2: np.ndarray, scene: SafetyScene | None) -> np.ndarray:
        if self.safety is None or scene is None:
            self.last_changed = np.zeros(len(acc_ned_m_s2), dtype=bool)
            return acc_ned_m_s2
        out = self.safety.filter(scene.pos_ned_m, scene.vel_ned_m_s, acc_ned_m_s2, scene.rows, scene.others,
                                 delay_s=scene.delay_s, grounded=scene.grounded)
        self.stats.updates += len(acc_ned_m_s2)
        self.stats.changed += int(out.changed.sum())
        if out.changed.any():
            self.stats.max_change_m_s2 = max(self.stats.max_change_m_s2, float(out.change_m_s2.max()))
        self.last_changed = out.changed
        return out.acc_ned_m_s2

    def track(self, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray, ref_pos_ned_m: np.ndarray,
              ref_vel_ned_m_s: np.ndarray, ref_acc_ned_m_s2: np.ndarray, yaw_rad: np.ndarray,
              scene: SafetyScene | None = None) -> AttitudeThrustSetpoint:
        """Vehicles (K, 3) on their own references (K, 3): the position LQR with feed-forward (then the safety
        filter against `scene`, when there is one)."""
        acc = self.position.acceleration(pos_ned_m, vel_ned_m_s, ref_pos_ned_m, ref_vel_ned_m_s, ref_acc_ned_m_s2)
        return acceleration_to_attitude_thrust(self._safe(acc, scene), yaw_rad, self.airframe, self.limits)

    def follow(self, leader: LeaderState, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray,
               slots: SlotReference, scene: SafetyScene | None = None) -> tuple[AttitudeThrustSetpoint, FormationOutput]:
        """Followers (M, 3) on their slots: the sliding-mode law, the safety filter (with a `scene`), then the
        exact inversion."""
        out = self.formation.update(leader, pos_ned_m, vel_ned_m_s, slots)
        sp = acceleration_to_attitude_thrust(self._safe(out.acc_ned_m_s2, scene), leader.yaw_rad, self.airframe,
                                             self.limits)
        return sp, out

    def command_fleet(self, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray, ref_pos_ned_m: np.ndarray,
                      ref_vel_ned_m_s: np.ndarray, ref_acc_ned_m_s2: np.ndarray, ref_yaw_rad: float,
                      ref_yaw_rate_rad_s: float, ref_yaw_acc_rad_s2: float, leader_yaw_rad: float,
                      slots: SlotReference | None) -> tuple[AttitudeThrustSetpoint, FormationOutput | None]:
        """The whole fleet (N, 3) in one batch: vehicle 0 leads on its reference (the ``ref_*`` of one sample,
        positions (1, 3)), vehicles 1.. follow it on `slots` (the leader seen at its measured heading
        `leader_yaw_rad`, with its commanded acceleration and its reference's yaw rates); then one safety-filter
        pass over all N (with a filter) and one inversion, every follower at the leader's heading."""
        acc_l = self.position.acceleration(pos_ned_m[:1], vel_ned_m_s[:1], ref_pos_ned_m, ref_vel_ned_m_s,
                                           ref_acc_ned_m_s2)
        n = pos_ned_m.shape[0]
        acc = np.zeros((n, 3))
        yaw = np.full(n, leader_yaw_rad)
        acc[0] = acc_l[0]
        yaw[0] = ref_yaw_rad
        out = None
        if n > 1:
            leader = LeaderState(pos_ned_m[0], vel_ned_m_s[0], acc_l[0], leader_yaw_rad, ref_yaw_rate_rad_s,
                                 ref_yaw_acc_rad_s2)
            out = self.formation.update(leader, pos_ned_m[1:], vel_ned_m_s[1:], slots)
            acc[1:] = out.acc_ned_m_s2
        scene = SafetyScene(pos_ned_m, vel_ned_m_s, np.arange(n), UncontrolledVehicles.none())
        return acceleration_to_attitude_thrust(self._safe(acc, scene), yaw, self.airframe, self.limits), out


def leader_at(pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray, acc_ned_m_s2: np.ndarray, dt_s: np.ndarray):
    """The leader's sample (3,) carried forward by dt_s (M,): constant-acceleration extrapolation."""
    dt = np.asarray(dt_s, dtype=float)[:, None]
    pos = pos_ned_m[None, :] + vel_ned_m_s[None, :] * dt + 0.5 * acc_ned_m_s2[None, :] * dt * dt
    vel = vel_ned_m_s[None, :] + acc_ned_m_s2[None, :] * dt
    return pos, vel


def promoted_shift(new_leader_pos_ned_m: np.ndarray, ref_pos_ned_m: np.ndarray) -> np.ndarray:
    """A promoted leader flies the trajectory shifted to where it stands: the shift from the (unshifted)
    reference to it; a height shift under 0.3 m is ignored (the formation flies level)."""
    shift = np.asarray(new_leader_pos_ned_m, float) - np.asarray(ref_pos_ned_m, float)
    shift[2] = 0.0 if abs(shift[2]) < 0.3 else shift[2]
    return shift


def assign_slots(current_frd_m: np.ndarray, targets_frd_m: np.ndarray) -> np.ndarray:
    """perm with follower j -> targets[perm[j]], minimising the sum of squared displacements (M <= K)."""
    if current_frd_m.shape[0] == 0:
        return np.zeros(0, dtype=int)
    d = current_frd_m[:, None, :] - targets_frd_m[None, :, :]
    cost = np.sum(d * d, axis=-1)
    rows, cols = linear_sum_assignment(cost)
    perm = np.empty(current_frd_m.shape[0], dtype=int)
    perm[rows] = cols
    return perm


@dataclasses.dataclass
class SlotTransition:
    """Slots moving from `start` to `goal` (M, 3), leader heading frame, on one minimum-jerk timing.

    The horizontal offset is interpolated in polar form about the leader (radius and bearing, the short way
    round), so that a follower never comes closer to the leader than the smaller of its start and goal radii
    (a straight chord between two slots on a circle around the leader passes within r cos(delta/2) of it);
    the height offset is interpolated linearly.
    """

    start_frd_m: np.ndarray
    goal_frd_m: np.ndarray
    t0_s: float
    duration_s: float

    @classmethod
    def plan(cls, start_frd_m: np.ndarray, goal_frd_m: np.ndarray, t0_s: float, v_max_m_s: float,
             a_max_m_s2: float, min_duration_s: float = 1.0) -> "SlotTransition":
        tr = cls(np.array(start_frd_m, float), np.array(goal_frd_m, float), t0_s, 1.0)
        if len(goal_frd_m):
            r0, b0, r1, db = tr._polar()
            dist = float(np.max(np.abs(r1 - r0) + np.maximum(r0, r1) * np.abs(db)))  # path length bound
        else:
            dist = 0.0
        tr.duration_s = max(min_duration_s, timed_for_limits(dist, v_max_m_s, a_max_m_s2)) if dist > 0 \
            else min_duration_s
        return tr

    def _polar(self):
        a, b = self.start_frd_m, self.goal_frd_m
        r0 = np.hypot(a[:, 0], a[:, 1])
        r1 = np.hypot(b[:, 0], b[:, 1])
        b0 = np.arctan2(a[:, 1], a[:, 0])
        b1 = np.arctan2(b[:, 1], b[:, 0])
        db = (b1 - b0 + np.pi) % (2.0 * np.pi) - np.pi
        return r0, b0, r1, db

    def reference(self, t_s: float) -> SlotReference:
        s, ds, dds, _ = min_jerk_profile(t_s - self.t0_s, self.duration_s)
        s, ds, dds = float(s), float(ds), float(dds)
        r0, b0, r1, db = self._polar()
        dr = r1 - r0
        r, rd, rdd = r0 + s * dr, ds * dr, dds * dr
        b, bd, bdd = b0 + s * db, ds * db, dds * db
        u = np.stack((np.cos(b), np.sin(b)), axis=1)
        n = np.stack((-np.sin(b), np.cos(b)), axis=1)
        dz = self.goal_frd_m[:, 2] - self.start_frd_m[:, 2]
        pos = np.column_stack((r[:, None] * u, self.start_frd_m[:, 2] + s * dz))
        vel = np.column_stack((rd[:, None] * u + (r * bd)[:, None] * n, ds * dz))
        acc = np.column_stack(((rdd - r * bd * bd)[:, None] * u + (2.0 * rd * bd + r * bdd)[:, None] * n, dds * dz))
        return SlotReference(pos, vel, acc)

    def done(self, t_s: float) -> bool:
        return t_s >= self.t0_s + self.duration_s


REFORM_STEADY_S = 3.0
"""A re-formation after a leader's loss takes the mission's shape only if it ends at least this long before the
landing begins: the formation law settles within about 2 s of a move's end, and a second of steady formation is
the least worth moving for.  (A move still running when the landing begins is stopped where it is:
gcs.roles.Formation.hold_slots_at.)"""


def reform_after_promotion(current_frd_m: np.ndarray, kept_frd_m: np.ndarray, shape_frd_m: np.ndarray, t_s: float,
                           v_max_m_s: float, a_max_m_s2: float, t_land_start_s: float
                           ) -> tuple[SlotTransition, SlotTransition]:
    """The followers' slots after a promotion, all (M, 3) in the new leader's heading frame: `current` where they
    are from it, `kept` their slots before the loss less the new leader's (the old formation with its holes),
    `shape` the mission's shape for M followers (K >= M slots).  Returns (the move chosen, the move to the
    shape): the move to the shape (optimal assignment, one minimum-jerk timing) if it ends `REFORM_STEADY_S`
    before `t_land_start_s`, otherwise the move to the kept places."""
    perm = assign_slots(current_frd_m, shape_frd_m)
    to_shape = SlotTransition.plan(current_frd_m, shape_frd_m[perm], t_s, v_max_m_s, a_max_m_s2)
    if to_shape.t0_s + to_shape.duration_s <= t_land_start_s - REFORM_STEADY_S:
        return to_shape, to_shape
    return SlotTransition.plan(current_frd_m, kept_frd_m, t_s, v_max_m_s, a_max_m_s2), to_shape
