"""Who leads, who follows which slot, and where each should be: the formation's roles and references over a
mission, and the promotion of a follower when the leader goes.

Mission time is fleet time - `t0_s`.  The leader flies `trajectory` (the plan's, shifted by `shift_ned_m` for a
promoted leader, replaced by a vertical landing on request); follower `followers[j]` flies row `rows[sysid]` of
the slot reference: the plan's, or a `SlotTransition` once the slots changed in flight.
"""
from __future__ import annotations

import math

import numpy as np

from flight.fleet_control import SlotTransition, assign_slots, promoted_shift, reform_after_promotion
from flight.formation import SlotReference
from flight.planner import Trajectory, landing, min_jerk_segment, timed_for_limits
from flight.shapes import formation_slots
from gcs.fleet import Fleet, Vehicle
from model.geometry import ned_to_heading
from scenarios.mission import MissionPlan
from scenarios.spec import ScenarioSpec


LAND_WHERE_HELD_M = 0.5
"""A follower this far from its slot (horizontally) when the landing begins lands where it is
(`Formation.land_where_held`); a formation flown as planned is within centimetres of its slots."""


class Formation:
    def __init__(self) -> None:
        self.leader: Vehicle | None = None
        self.followers: list[Vehicle] = []  # row j of the slot references
        self.rows: dict[int, int] = {}  # follower sysid -> its row of the slot reference
        self.initial_order: list[int] = []  # leader, then followers in slot order, at take-off
        self.dropped: list[int] = []
        self.promotions: list[tuple[float, int, int]] = []  # (mission time, old leader, new leader)
        self.plan: MissionPlan | None = None
        self.t0_s = math.nan
        self.trajectory: Trajectory | None = None
        self.shift_ned_m = np.zeros(3)
        self.transition: SlotTransition | None = None
        self.kept_frd_m: dict[int, np.ndarray] = {}  # at a promotion: each follower's slot less the new leader's
        self.reformed: list[tuple[float, int, dict[int, np.ndarray]]] = []
        """After each promotion: (mission time its move ends, the new leader, each follower's slot then)."""
        self._sample_cache = None

    def start(self, plan: MissionPlan, leader: Vehicle, followers: list[Vehicle], t0_s: float) -> None:
        self.plan = plan
        self.trajectory = plan.leader_trajectory
        self.leader = leader
        self.followers = list(followers)
        self.rows = {f.sysid: j for j, f in enumerate(self.followers)}
        self.initial_order = [leader.sysid] + [f.sysid for f in self.followers]
        self.t0_s = t0_s

    def leader_sample(self, tm: float):
        """The leader's reference at mission time tm: (pos, vel, acc, yaw, yaw rate, yaw acceleration) (the last
        one is kept: leader and followers of one simulator ask for the same instant)."""
        key = (tm, id(self.trajectory), self.shift_ned_m.tobytes())
        if self._sample_cache is not None and self._sample_cache[0] == key:
            return self._sample_cache[1]
        s = self.trajectory.sample(tm)
        out = (s.pos_ned_m + self.shift_ned_m, s.vel_ned_m_s, s.acc_ned_m_s2, s.yaw_rad, s.yaw_rate_rad_s,
               s.yaw_acc_rad_s2)
        self._sample_cache = (key, out)
        return out

    def slot_ref(self, tm: float) -> SlotReference:
        """Every follower row's slot (offset, rate, acceleration in the leader's heading frame) at mission time tm."""
        if self.transition is not None:
            return self.transition.reference(tm)
        return self.plan.slot_reference(tm)

    def offsets_now(self, fleet: Fleet, tm: float) -> np.ndarray:
        """(M, 3) where each follower is from the leader now, in the leader's heading frame at mission time tm."""
        lp = fleet.pos_ned_m[self.leader.slot]
        return ned_to_heading(self.leader_sample(tm)[3],
                              np.array([fleet.pos_ned_m[f.slot] - lp for f in self.followers]))

    def reform(self, fleet: Fleet, tm: float, shape: str, spacing_m: float, spec: ScenarioSpec) -> bool:
        """Move the followers to `shape`/`spacing_m` from where they stand, by the optimal assignment on one
        minimum-jerk timing; False when there is nobody to move."""
        m = len(self.followers)
        if self.leader is None or m == 0:
            return False
        goal = formation_slots(shape, m, spacing_m).offset_frd_m
        cur = self.offsets_now(fleet, tm)
        perm = assign_slots(cur, goal)
        self.transition = SlotTransition.plan(cur, goal[perm], tm, spec.spread_v_max_m_s, spec.spread_a_max_m_s2)
        self.rows = {f.sysid: j for j, f in enumerate(self.followers)}
        return True

    def reform_after_promotion(self, fleet: Fleet, tm: float, spec: ScenarioSpec) -> SlotTransition | None:
        """After `promote`: the followers re-form about the new leader in the mission's shape if that move ends
        in time before the landing, else keep their places (flight.fleet_control.reform_after_promotion);
        returns the move to the shape (`transition` is it, or the move to the places), None when there is
        nobody to move."""
        m = len(self.followers)
        if self.leader is None or m == 0:
            return None
        shape = formation_slots(spec.shape, m, spec.spacing_m).offset_frd_m
        cur = self.offsets_now(fleet, tm)
        kept = np.array([self.kept_frd_m[f.sysid] for f in self.followers])
        self.transition, to_shape = reform_after_promotion(cur, kept, shape, tm, spec.spread_v_max_m_s,
                                                           spec.spread_a_max_m_s2, self.plan.t_land_start_s)
        self.rows = {f.sysid: j for j, f in enumerate(self.followers)}
        tr = self.transition
        self.reformed.append((tr.t0_s + tr.duration_s, self.leader.sysid,
                              {f.sysid: tr.goal_frd_m[j].copy() for j, f in enumerate(self.followers)}))
        return to_shape

    def hold_slots_at(self, tm: float) -> bool:
        """The landing begins with a slot move unfinished (a rejoin's new assignment can take longer than the
        flight has left): the followers stop where their slots are at `tm` and come down there, as after Ctrl-C
        (`land_from`), instead of being flown on towards slots they would reach only on the ground (a vehicle
        touched down short of its slot, still commanded the tilt limit towards it, is being tipped over).
        True when a move was stopped."""
        tr = self.transition
        if tr is None or not self.followers or tr.t0_s + tr.duration_s <= tm:
            return False
        now = tr.reference(tm).offset_frd_m.copy()
        self.transition = SlotTransition(now, now, tm, 1e-3)
        return True

    def land_where_held(self, fleet: Fleet, tm: float, far_m: float = LAND_WHERE_HELD_M) -> list[int]:
        """At the landing's start: a follower farther than `far_m` from its slot (held back by the safety filter
        behind a lost vehicle's failsafe flight) comes down where it is: its slot becomes its horizontal offset
        from the leader now, at the slot's height; every other slot stays.  Otherwise it would be flown towards
        its slot as it comes down, and across the ground at the end, where the filter leaves a grounded vehicle's
        horizontal command alone (flight.safety): into whatever has landed in its way.  Returns their sysids."""
        if self.leader is None or not self.followers:
            return []
        ref = self.slot_ref(tm).offset_frd_m
        rows = np.array([self.rows[f.sysid] for f in self.followers])
        cur = self.offsets_now(fleet, tm)
        far = np.hypot(*(cur[:, :2] - ref[rows, :2]).T) > far_m
        if not far.any():
            return []
        now = ref.copy()
        now[rows[far], :2] = cur[far, :2]
        self.transition = SlotTransition(now, now, tm, 1e-3)
        return [f.sysid for f, k in zip(self.followers, far) if k]

    def drop(self, v: Vehicle) -> bool:
        """A follower leaves (the others keep their slots); False if `v` is not a follower."""
        if v not in self.followers:
            return False
        self.followers.remove(v)
        self.dropped.append(v.sysid)
        return True

    def rejoin(self, v: Vehicle) -> None:
        """A vehicle back in the formation as a follower (its slot comes with the next `reform`)."""
        if v not in self.followers and v is not self.leader:
            self.followers.append(v)

    def promote(self, fleet: Fleet, tm: float) -> Vehicle | None:
        """The leader is gone: the first live follower leads, flying the leader's trajectory shifted to where it
        is (a height shift under 0.3 m is ignored); None (and no leader) when no follower is left."""
        old = self.leader
        live = [f for f in self.followers if not f.lost]
        if not live:
            self.leader = None
            return None
        new = live[0]
        ref = self.leader_sample(tm)
        slot = self.slot_ref(tm).offset_frd_m
        self.kept_frd_m = {f.sysid: slot[self.rows[f.sysid]] - slot[self.rows[new.sysid]] for f in self.followers
                           if f is not new}
        self.shift_ned_m = promoted_shift(fleet.pos_ned_m[new.slot], ref[0] - self.shift_ned_m)
        self.followers.remove(new)
        self.leader = new
        fleet.set_reference(new)
        self.promotions.append((tm, old.sysid, new.sysid))
        return new

    def land_from(self, here_ned_m: np.ndarray, tm: float, spec: ScenarioSpec, ground_z_ned_m: float,
                  shift_ne_m: np.ndarray | None = None) -> float:
        """Replace the rest of the flight by a vertical landing from `here_ned_m`, the followers stopping where
        their slots are now, after a level move by `shift_ne_m` (north, east) at the path's limits if one is
        given (a landing clear of where lost vehicles may be: gcs.mission); returns the landing's end (mission
        time)."""
        yaw = self.leader_sample(tm)[3]
        segs = []
        start = np.asarray(here_ned_m, float)
        if shift_ne_m is not None and np.any(shift_ne_m):
            end = start + np.array([shift_ne_m[0], shift_ne_m[1], 0.0])
            dur = timed_for_limits(float(np.hypot(*shift_ne_m)), spec.path_v_max_m_s, spec.path_a_max_m_s2)
            segs.append(min_jerk_segment(start, end, dur, yaw_start_rad=yaw, name="clear"))
            start = end
        segs.append(landing(start, spec.climb_v_max_m_s, spec.climb_a_max_m_s2, ground_z_ned_m=ground_z_ned_m,
                            yaw_rad=yaw))
        self.trajectory = Trajectory(tuple(segs), tm)
        self.shift_ned_m = np.zeros(3)
        # the followers stop where their slots are now (a spread or a reshaping stops too)
        if self.followers:
            now = self.slot_ref(tm).offset_frd_m.copy()
            self.transition = SlotTransition(now, now, tm, 1e-3)
        return self.trajectory.t_end_s
