"""The mission plan of a scenario: the leader's trajectory, where everyone starts, and the followers' slots
over time.  Shared by the offline runner and the ground station, so both fly the same thing.

Timeline: everyone takes off together (the followers hold their pads' offsets from the leader); when
`spread_start_fraction` of the climb has elapsed the formation grows from its pads to its slots; the leader
holds until the spread is over (plus `hold_after_spread_s`), flies the path, holds, and lands; the
followers land with it, in formation.

Co-located start (paper scenario 1: "all the 3 UAVs start from the same point"): two vehicles cannot share a
point, so the followers start on pads around the leader's take-off point, at the formation's own shape
scaled down to `spawn_radius_m` (0.8 m) between nearest neighbours.  The spread-out is then a uniform
scaling of the formation about the leader from spawn_radius/d to 1 along a minimum-jerk profile: every
follower moves radially, and every pairwise distance grows monotonically, so no pair ever comes closer than
the pads' spacing.  See docs/model.md.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from flight.formation import SlotReference
from flight.planner import Trajectory, build_mission, min_jerk_profile, timed_for_limits
from flight.shapes import FormationSlots, formation_slots
from model.geometry import heading_to_ned
from scenarios.spec import ScenarioSpec


@dataclasses.dataclass(frozen=True)
class SlotMove:
    """Slots moving in a straight line from `start` to `goal` (M, 3) on one minimum-jerk timing (a reshape)."""

    t0_s: float
    duration_s: float
    start_frd_m: np.ndarray
    goal_frd_m: np.ndarray


@dataclasses.dataclass
class MissionPlan:
    spec: ScenarioSpec
    leader_trajectory: Trajectory
    slots: FormationSlots
    slot_final_frd_m: np.ndarray
    """(M, 3) final slot offsets, leader heading frame (forward, right, down)."""
    spawn_offset_frd_m: np.ndarray
    """(M, 3) pad offsets of the followers from the leader at take-off."""
    spawn_ned_m: np.ndarray
    """(N, 3) where every vehicle starts; row 0 is the leader."""
    t_takeoff_end_s: float
    t_spread_start_s: float
    t_spread_end_s: float
    t_path_start_s: float
    t_path_end_s: float
    t_land_start_s: float
    t_land_end_s: float
    t_end_s: float
    reshapes: tuple[SlotMove, ...] = ()
    """In-flight formation changes after the spread, in time order (spec.reshape)."""

    @property
    def n_followers(self) -> int:
        return self.slot_final_frd_m.shape[0]

    @property
    def slot_end_frd_m(self) -> np.ndarray:
        """The slots the mission ends in (the last reshape's, else the spread's)."""
        return self.reshapes[-1].goal_frd_m if self.reshapes else self.slot_final_frd_m

    @property
    def t_motion_end_s(self) -> float:
        """When the plan's last planned motion (the path, or a later reshape) ends."""
        return max([self.t_path_end_s] + [r.t0_s + r.duration_s for r in self.reshapes])

    def reshape_reference(self, t_s: float) -> SlotReference | None:
        """The slots at time t once a reshape has started (the latest one started), else None."""
        started = [r for r in self.reshapes if t_s >= r.t0_s]
        if not started:
            return None
        r = started[-1]
        s, ds, dds, _ = min_jerk_profile(t_s - r.t0_s, r.duration_s)
        delta = r.goal_frd_m - r.start_frd_m
        return SlotReference(r.start_frd_m + float(s) * delta, float(ds) * delta, float(dds) * delta)

    def slot_reference(self, t_s: float) -> SlotReference:
        """The followers' slots at time t, with rates, for the formation law."""
        moving = self.reshape_reference(t_s)
        if moving is not None:
            return moving
        span = self.t_spread_end_s - self.t_spread_start_s
        if span <= 0.0:
            s, ds, dds = (1.0 if t_s >= self.t_spread_start_s else 0.0), 0.0, 0.0
        else:
            s, ds, dds, _ = min_jerk_profile(t_s - self.t_spread_start_s, span)
            s, ds, dds = float(s), float(ds), float(dds)
        return self.slot_reference_at(s, ds, dds)

    def slot_profile_many(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The spread's progress s(t) in [0, 1] and its first two derivatives at many times, each (K,):
        the slots are spawn + s delta, their rate s' delta and acceleration s'' delta (`slot_reference_at`)."""
        t = np.asarray(t_s, dtype=float)
        span = self.t_spread_end_s - self.t_spread_start_s
        if span <= 0.0:
            s = (t >= self.t_spread_start_s).astype(float)
            return s, np.zeros_like(t), np.zeros_like(t)
        s, ds, dds, _ = min_jerk_profile(t - self.t_spread_start_s, span)
        return s, ds, dds

    def slot_reference_at(self, s: float, ds: float, dds: float) -> SlotReference:
        """The slots for one point (s, s', s'') of the spread's profile (`slot_profile_many`)."""
        delta = self.slot_final_frd_m - self.spawn_offset_frd_m
        return SlotReference(self.spawn_offset_frd_m + s * delta, ds * delta, dds * delta)

    def phases(self) -> list[tuple[str, float, float]]:
        return [("takeoff", 0.0, self.t_takeoff_end_s),
                ("spread", self.t_spread_start_s, self.t_spread_end_s),
                ("path", self.t_path_start_s, self.t_path_end_s),
                ("land", self.t_land_start_s, self.t_land_end_s)]


def spawn_offsets(spec: ScenarioSpec, slots_frd: np.ndarray) -> np.ndarray:
    """Followers' pad offsets from the leader (leader heading frame) for the spec's spawn layout."""
    m = slots_frd.shape[0]
    if spec.spawn == "co-located":
        scale = min(1.0, spec.spawn_radius_m / spec.spacing_m)
        out = slots_frd * scale
        out[:, 2] = 0.0
        return out
    r = spec.spawn_radius_m
    if spec.spawn == "line":  # a row to the right of the leader
        return np.column_stack((np.zeros(m), r * np.arange(1, m + 1), np.zeros(m)))
    # grid: rows of ceil(sqrt(N)) behind and to the right of the leader, pitch r
    cols = int(np.ceil(np.sqrt(m + 1)))
    idx = np.arange(1, m + 1)
    return np.column_stack((-r * (idx // cols), r * (idx % cols), np.zeros(m)))


def build_plan(spec: ScenarioSpec, *, ground_ned_m=(0.0, 0.0, 0.0), yaw_rad: float = 0.0) -> MissionPlan:
    slots = formation_slots(spec.shape, spec.n_followers, spec.spacing_m)
    slot_final = slots.offset_frd_m
    if spec.slots_frd_m is not None:
        slot_final = np.array(spec.slots_frd_m, float).reshape(-1, 3)
    spawn_off = spawn_offsets(spec, slot_final)
    ground = np.asarray(ground_ned_m, dtype=float)
    climb_s = timed_for_limits(spec.altitude_m - (-ground[2]), spec.climb_v_max_m_s, spec.climb_a_max_m_s2)
    t_spread_start = spec.spread_start_fraction * climb_s
    dist = float(np.max(np.linalg.norm(slot_final - spawn_off, axis=1))) if len(slot_final) else 0.0
    spread_s = timed_for_limits(dist, spec.spread_v_max_m_s, spec.spread_a_max_m_s2) if dist > 0 else 0.0
    t_spread_end = t_spread_start + spread_s
    hold_before = max(0.0, t_spread_end + spec.hold_after_spread_s - climb_s) if dist > 0 else 0.0
    top = np.array([ground[0], ground[1], -spec.altitude_m])
    # the path is the scenario's, whose frame has the leader's pad at the origin: moved to where it stands
    wps = [np.asarray(w, float) + (ground[0], ground[1], 0.0) for w in spec.path_ned_m]
    while wps and np.linalg.norm(wps[0] - top) < 1e-9:
        wps.pop(0)
    if not wps:
        wps = [top]
    traj = build_mission(ground, spec.altitude_m, np.array(wps), v_max_m_s=spec.path_v_max_m_s,
                         a_max_m_s2=spec.path_a_max_m_s2, v_max_up_m_s=spec.climb_v_max_m_s,
                         v_max_down_m_s=spec.climb_v_max_m_s, hold_before_s=hold_before,
                         hold_after_s=spec.hold_after_path_s, yaw_rad=yaw_rad)
    phases = traj.phase_times()
    t_takeoff_end = next(t1 for name, t0, t1 in phases if name == "takeoff")
    path = [(t0, t1) for name, t0, t1 in phases if name == "path"]
    t_path_start, t_path_end = (path[0][0], path[-1][1]) if path else (t_takeoff_end + hold_before,) * 2
    t_land_start, t_land_end = next((t0, t1) for name, t0, t1 in phases if name == "land")
    legs = [(t0, t1) for name, t0, t1 in traj.segment_times() if name == "path"]
    reshapes = _reshapes(spec, slot_final, legs, t_path_start)
    spawn = np.vstack((ground, ground + heading_to_ned(yaw_rad, spawn_off)))
    spawn[:, 2] = ground[2]
    return MissionPlan(spec=spec, leader_trajectory=traj, slots=slots, slot_final_frd_m=slot_final,
                       spawn_offset_frd_m=spawn_off, spawn_ned_m=spawn, t_takeoff_end_s=t_takeoff_end,
                       t_spread_start_s=t_spread_start, t_spread_end_s=t_spread_end,
                       t_path_start_s=t_path_start, t_path_end_s=t_path_end, t_land_start_s=t_land_start,
                       t_land_end_s=t_land_end, t_end_s=t_land_end + spec.ground_hold_s, reshapes=reshapes)


def _reshapes(spec: ScenarioSpec, slot_final: np.ndarray, legs: list[tuple[float, float]],
              t_path_start_s: float) -> tuple[SlotMove, ...]:
    """The spec's in-flight formation changes, each from where the previous one ends."""
    out: list[SlotMove] = []
    start = slot_final
    for rs in spec.reshape:
        if rs.slots_frd_m is not None:
            goal = np.array(rs.slots_frd_m, float).reshape(-1, 3)
        else:
            sl = formation_slots(rs.shape, spec.n_followers, rs.spacing_m or spec.spacing_m)
            goal = sl.offset_frd_m
        if rs.leg is not None and rs.leg < len(legs):
            t0, t1 = legs[rs.leg]
            duration = t1 - t0
        else:
            t0 = t_path_start_s + rs.t_after_path_start_s
            dist = float(np.max(np.linalg.norm(goal - start, axis=1), initial=0.0))
            duration = timed_for_limits(dist, spec.spread_v_max_m_s, spec.spread_a_max_m_s2) if dist > 0 else 0.0
        out.append(SlotMove(t0, max(duration, 1e-3), start, goal))
        start = goal
    return tuple(out)
