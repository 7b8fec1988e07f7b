"""Which vehicles fly, and the plan fitted to where they stand: the leader and followers chosen among the live
vehicles, the followers assigned to the plan's pads, and the spread re-timed when they stand elsewhere."""
from __future__ import annotations

import dataclasses

import numpy as np

from flight.fleet_control import assign_slots
from flight.planner import timed_for_limits
from gcs.fleet import Vehicle
from scenarios.mission import MissionPlan, build_plan
from scenarios.spec import ScenarioSpec

OFF_PADS_M = 0.3
"""A follower further than this from the nearest assignment of the plan's pads is not on them."""


class SelectionError(ValueError):
    """The vehicles asked for are not there; one line for users."""


def choose_vehicles(live: list[Vehicle], n: int, leader_sysid: int | None) -> list[Vehicle]:
    """n of the live vehicles (at least n), leader first: the lowest sysids, or `leader_sysid` and the lowest
    others."""
    live = sorted(live, key=lambda v: v.sysid)
    if leader_sysid is None:
        return live[:n]
    lead = [v for v in live if v.sysid == leader_sysid]
    if not lead:
        raise SelectionError(f"leader sysid {leader_sysid} is not among the vehicles "
                             f"({', '.join(str(v.sysid) for v in live)})")
    return lead + [v for v in live if v is not lead[0]][: n - 1]


@dataclasses.dataclass
class FittedPlan:
    plan: MissionPlan
    order: np.ndarray
    """Follower i of the plan's slot order is the order[i]-th of the followers given."""
    off_pads_m: float | None
    """How far the followers stood from the plan's pads when they were not on them (None: on them)."""


def fit_plan(spec: ScenarioSpec, ground_ned_m: np.ndarray, yaw_rad: float, start_frd_m: np.ndarray) -> FittedPlan:
    """The scenario's plan from the leader's ground point and heading, for followers standing at `start_frd_m`
    (M, 3) in the leader's heading frame (height 0): each to a pad by the assignment closest to where it
    stands (sysid order does not matter).  Followers not on the pads (another spawn layout) spread from where
    they stand, each to the final slot of the optimal assignment, on one timing (`SlotTransition`'s argument),
    the hold after the spread lengthened when that takes longer than the plan's spread."""
    plan = build_plan(spec, ground_ned_m=ground_ned_m, yaw_rad=yaw_rad)
    if len(start_frd_m) == 0:
        return FittedPlan(plan, np.zeros(0, dtype=int), None)
    perm = assign_slots(start_frd_m, plan.spawn_offset_frd_m)
    far = float(np.max(np.linalg.norm(start_frd_m - plan.spawn_offset_frd_m[perm], axis=1)))
    if far <= OFF_PADS_M:
        return FittedPlan(plan, np.argsort(perm), None)
    perm = assign_slots(start_frd_m, plan.slot_final_frd_m)
    final = plan.slot_final_frd_m[perm]
    dist = float(np.max(np.linalg.norm(final - start_frd_m, axis=1)))
    spread_s = timed_for_limits(dist, spec.spread_v_max_m_s, spec.spread_a_max_m_s2) if dist > 0 else 0.0
    extra = max(0.0, plan.t_spread_start_s + spread_s - plan.t_spread_end_s)
    if extra > 0:
        plan = build_plan(spec.replace(hold_after_spread_s=spec.hold_after_spread_s + extra),
                          ground_ned_m=ground_ned_m, yaw_rad=yaw_rad)
    order = np.argsort(perm)
    plan = dataclasses.replace(plan, spawn_offset_frd_m=start_frd_m[order],
                               t_spread_end_s=plan.t_spread_start_s + spread_s)
    return FittedPlan(plan, order, far)
