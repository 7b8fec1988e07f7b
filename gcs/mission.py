"""A scenario flown over MAVLink: wait, set up, engage and arm, fly (take-off with the followers on their pads,
spread out, form up, the leader's path, landing in formation), disarm.  One object, stepped by the event loop.

The plan is `scenarios.mission.build_plan`, the one the offline runner flies: the leader's trajectory and the
followers' slots over time (pads at take-off, growing to the formation during the spread).  Every command is
computed when a vehicle's fresh position arrives, at that sample's own time (mission time = fleet time - t0,
fleet time coming from the vehicles' own clocks, so speedup does not matter):

* the leader: `plan.leader_trajectory` (shifted, for a promoted leader) through the position LQR;
* each follower: the sliding-mode law on its own fresh sample and the leader's latest sample carried to the
  follower's time (at most `stale_s` apart; otherwise the follower holds where it is until the leader is
  fresh again);
* before take-off and after landing: level, zero thrust (the setpoint stream PX4 wants before OFFBOARD).

Loss: a follower silent for the fleet's lost timeout is dropped (the others keep their slots); a lost leader
is replaced by the first live follower, which keeps flying the leader's trajectory shifted to where it is,
and the remaining followers move to the new formation's slots (`flight.fleet_control.SlotTransition`, optimal
assignment, one minimum-jerk timing).  `request_land()` (Ctrl-C) replaces the rest of the flight by a
vertical landing from where the leader is, in formation.

Interference: from take-off to touchdown, a participant that is no longer flying what the GCS commands is taken
out of the formation as a lost one is (a follower dropped, a leader replaced by promotion) and never commanded
again: disarmed, or in another mode than the profile's control mode, in `HEARTBEAT_PERSIST` consecutive
HEARTBEATs (one frame is not enough); an attitude departing from every recent command (`gcs.trust.AttitudeWatch`:
tolerance and persistence); a duplicate sysid (two live sources, `gcs.fleet`).  A vehicle still in our control
mode (attitude override, duplicate) is switched to its LAND mode; one that another party disarmed or switched
is left to it.  The mission goes on with the others and its outcome is INTERFERENCE, never COMPLETE.
"""
from __future__ import annotations

import dataclasses
import enum
import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from flight.formation import LeaderState, SlotReference
from flight.planner import Trajectory, landing, timed_for_limits
from flight.position import ThrustLimits
from flight.safety import UncontrolledVehicles
from flight.shapes import formation_slots
from flight.fleet_control import FleetController, SafetyScene, SlotTransition, assign_slots, leader_at
from gcs.fleet import Vehicle
from gcs.profiles import Profile, profile_for
from gcs.station import Station
from gcs.tasks import ProcedureFailed, StepTimeout
from gcs.trust import AttitudeWatch
from model import quaternion as quat
from model.airframe import Airframe
from model.geometry import ned_to_heading
from scenarios.mission import MissionPlan, build_plan
from scenarios.spec import ScenarioSpec


IDLE_THRUST_FRACTION = 0.05
HEARTBEAT_PERSIST = 2
"""Consecutive HEARTBEATs showing a foreign armed state or mode that make it interference."""


class Phase(str, enum.Enum):
    WAIT = "wait"
    SETUP = "setup"
    ENGAGE = "arm"
    FLY = "fly"
    DISARM = "disarm"
    LAND = "land"
    """After a failure: every armed vehicle lands by its own LAND mode; the mission ends (FAILED) when each is
    disarmed or lost."""
    DONE = "done"
    FAILED = "failed"


class MissionError(Exception):
    """The mission cannot go on; one line for users."""


@dataclasses.dataclass
class MissionConfig:
    control_hz: float = 50.0
    telemetry_hz: float = 25.0
    """SERVO_OUTPUT_RAW rate (plots and PWM metrics)."""
    stale_s: float = 0.1
    """Telemetry older than this (in its own clock) never commands; a follower's leader sample of the same clock
    must be this close."""
    cross_domain_stale_s: float = 0.5
    """Between independent clocks (other simulator processes, real vehicles), whose alignment jitters with their
    pacing: the bound on a sample's lag behind the fleet time and on a leader sample's distance from its
    follower's (the leader is carried there at constant acceleration)."""
    wait_timeout_s: float = 30.0
    """Wall seconds to wait for the expected vehicles."""
    setup_timeout_s: float = 30.0
    """Fleet/wall seconds for setup, engage and arm of every vehicle."""
    disarm_timeout_s: float = 10.0
    land_timeout_s: float = 120.0
    """After a failure: fleet seconds (twice as many wall seconds at most) for every vehicle to land and disarm."""
    airborne_height_m: float = 0.15
    """Higher than this above its home (LOCAL_POSITION_NED), a vehicle is airborne: it never gets zero or idle
    thrust, only its own LAND mode."""
    max_thrust_n: float | None = None
    """Collective maximum thrust (N) for normalisation; None: the airframe's (or the vehicle's hover param)."""
    airframe: Airframe = dataclasses.field(default_factory=Airframe)
    leader_sysid: int | None = None
    """None: the lowest sysid leads."""
    sysids: tuple[int, ...] | None = None
    """Fly only these vehicles (None: the first n_vehicles discovered, by sysid)."""
    spread_v_max_m_s: float | None = None
    record: bool = True
    set_gcs_loss_failsafe: bool = True
    """During setup, set every vehicle's GCS-loss failsafe to land (False: leave it as it is, --keep-failsafes)."""

    def __post_init__(self) -> None:
        if not 1.0 <= self.control_hz <= 400.0:
            raise MissionError(f"control rate must be within 1..400 Hz, got {self.control_hz:g}")


@dataclasses.dataclass
class Recording:
    """Telemetry (fleet time) and leader references (mission time), per sysid."""

    pos: dict[int, list] = dataclasses.field(default_factory=dict)  # (t, x, y, z, vx, vy, vz)
    att: dict[int, list] = dataclasses.field(default_factory=dict)  # (t, w, x, y, z)
    pwm: dict[int, list] = dataclasses.field(default_factory=dict)  # (t, p1..p4)
    armed: dict[int, list] = dataclasses.field(default_factory=dict)  # (t, armed)
    leader_ref: list = dataclasses.field(default_factory=list)  # (t, x, y, z, yaw, leader sysid)
    latency_s: list = dataclasses.field(default_factory=list)


class Mission:
    def __init__(self, station: Station, spec: ScenarioSpec, config: MissionConfig | None = None) -> None:
        self.st = station
        self.spec = spec
        self.cfg = config or MissionConfig()
        # tilt within ArduPilot's default ANGLE_MAX (30 deg; PX4 allows 45): a steeper target is clipped by the
        # firmware, and the clipped echo would read as another sender's (trust.AttitudeWatch)
        self.ctrl = FleetController(self.cfg.airframe, safety=spec.safety_filter(self.cfg.airframe),
                                    limits=ThrustLimits(tilt_max_rad=math.radians(30.0)))
        self.phase = Phase.WAIT
        self.error: str | None = None
        self.events: list[tuple[float, str]] = []
        self.profiles: dict[int, Profile] = {}
        self.participants: list[Vehicle] = []
        self.initial_order: list[int] = []  # leader, then followers in slot order, at take-off
        self.leader: Vehicle | None = None
        self.followers: list[Vehicle] = []  # row j of the slot references
        self.dropped: list[int] = []
        self.lost_ever: list[int] = []
        self.promotions: list[tuple[float, int, int]] = []
        self.plan: MissionPlan | None = None
        self.t0_s = math.nan
        self.t_end_s = math.nan
        self.trajectory: Trajectory | None = None
        self.shift_ned_m = np.zeros(3)
        self.transition: SlotTransition | None = None
        self._rows: dict[int, int] = {}
        self._sample_cache = None
        self.hold_ned_m: dict[int, np.ndarray] = {}
        self.landing_requested = False
        self.aborted = False
        self.leave_when_acknowledged = False  # a second Ctrl-C: leave once every LAND is acknowledged
        self.end_state: dict[int, str] = {}  # sysid -> how the GCS left it (disarmed, lost, LAND mode, armed)
        self.idle_from: dict[int, float] = {}
        self.form_err_m: dict[int, float] = {}
        self.lead_err_m = math.nan
        self.rec = Recording()
        self._wall0 = station.wall()
        self._phase_wall0 = self._wall0
        self._phase_t0 = station.fleet.t_s
        self.ground_ned_m = np.zeros(3)
        self.commands_sent = 0
        self.interference: list[tuple[float, int, str]] = []  # (mission time, sysid, what)
        self.taken_out: dict[int, str] = {}  # sysid -> why: never commanded again
        self.watch: dict[int, AttitudeWatch] = {}
        self._hb_departures: dict[int, tuple[int, int]] = {}  # sysid -> (heartbeats seen, consecutive departures)
        self._att_checked: dict[int, float] = {}
        self._tgt_checked: dict[int, float] = {}
        self._next_check_s = -math.inf
        self._n_warnings = len(station.fleet.warnings)
        if self.cfg.record:
            station.on_message.append(self._record)

    def close(self) -> None:
        """Stop recording (the station outlives missions in the console)."""
        if self._record in self.st.on_message:
            self.st.on_message.remove(self._record)

    # ---- helpers ---------------------------------------------------------------------------------
    @property
    def finished(self) -> bool:
        return self.phase in (Phase.DONE, Phase.FAILED)

    @property
    def succeeded(self) -> bool:
        return (self.phase == Phase.DONE and not self.aborted and not self.lost_ever and self.error is None
                and not self.interference)

    def _event(self, text: str) -> None:
        self.events.append((self.st.fleet.t_s - (self.t0_s if math.isfinite(self.t0_s) else 0.0), text))

    def _fail(self, text: str) -> None:
        """The mission cannot go on: every vehicle still armed lands by its own LAND mode (phase LAND), re-sent
        until its HEARTBEAT shows it, and the mission ends (FAILED) only when each is disarmed or lost."""
        if self.error is None:
            self.error = text
        self._event("FAILED: " + text)
        if self.phase == Phase.LAND:
            return
        for v in self.participants:
            self.st.tasks.cancel(v.sysid)
        self._enter(Phase.LAND)
        self._step_land()

    def land_now(self, why: str) -> None:
        """A second Ctrl-C: every armed vehicle to its LAND mode; leave once each HEARTBEAT shows it."""
        self.leave_when_acknowledged = True
        self.aborted = True
        if self.phase != Phase.LAND:
            self._fail(why)
            return
        self._event("FAILED: " + why)
        for v in self.participants:  # the landings go on with the weaker end condition
            self.st.tasks.cancel(v.sysid)
        self._step_land()

    def airborne(self, v: Vehicle) -> bool:
        """Armed and above its home (or, with no position, not reported on the ground): never idle thrust."""
        if not v.armed:
            return False
        h = -float(self.st.fleet.local_ned_m[v.slot, 2])
        if math.isfinite(h):
            return h > self.cfg.airborne_height_m
        return v.landed_state != mavlink.MAV_LANDED_STATE_ON_GROUND

    def _land_by_firmware(self, v: Vehicle, until_disarmed: bool = True):
        """LAND mode, re-sent until the vehicle's HEARTBEAT shows it; then (until_disarmed) wait for it to touch
        down and disarm (ArduPilot's LAND disarms at touchdown, PX4 after COM_DISARM_LAND), asking again if its
        mode changes while it is still in the air, and disarming it once it is on the ground."""
        st = self.st
        prof = self.profiles[v.sysid]

        def in_land() -> bool:
            return prof.in_mode(v, prof.land_mode)

        def ask_land() -> None:
            st.send_command_long(v, mavlink.MAV_CMD_DO_SET_MODE, prof.mode_params(prof.land_mode))

        self._event(f"vehicle {v.sysid}: {prof.land_mode} mode")
        timeout = self.cfg.land_timeout_s
        yield from st.wait_for(lambda: not v.armed or in_land(), timeout,
                               f"vehicle {v.sysid} to report {prof.land_mode} in its HEARTBEAT", ask_land, 0.5)
        if not until_disarmed:
            return

        def nudge() -> None:
            if self.airborne(v):
                if not in_land():
                    ask_land()
            elif v.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND or not in_land():
                st.send_command_long(v, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 0.0))

        yield from st.wait_for(lambda: not v.armed, timeout, f"vehicle {v.sysid} to land and disarm", nudge, 1.0)

    def _step_land(self) -> None:
        """Start (or restart, for a vehicle found again) the landing of every armed participant; end when none
        is left armed and reachable (or, after a second Ctrl-C, when every LAND is acknowledged)."""
        tasks = self.st.tasks
        pending = []
        for v in self.participants:
            if v.lost or not v.armed or v.sysid not in self.profiles:
                continue
            prof = self.profiles[v.sysid]
            if v.sysid in self.taken_out and not prof.in_mode(v, prof.control_mode):
                continue  # disarmed or switched by another sender: left to whoever did it (interference)
            if self.leave_when_acknowledged and self.profiles[v.sysid].in_mode(v, self.profiles[v.sysid].land_mode):
                continue
            pending.append(v)
            if not tasks.running(v.sysid):
                tasks.start(v.sysid, self._land_by_firmware(v, not self.leave_when_acknowledged),
                            self.st.fleet.t_s, self.st.wall())
        if not pending:
            for v in self.participants:
                tasks.cancel(v.sysid)
            self._finish(Phase.FAILED)
        elif self._phase_timed_out(self.cfg.land_timeout_s):
            self.error = (self.error or "") + (f"; vehicles {', '.join(str(v.sysid) for v in pending)} "
                                               f"still armed after {self.cfg.land_timeout_s:g} s")
            for v in self.participants:
                tasks.cancel(v.sysid)
            self._finish(Phase.FAILED)

    def _finish(self, phase: Phase) -> None:
        """The end: how each vehicle was left (`end_state`, in metrics.json)."""
        for v in self.participants:
            prof = self.profiles.get(v.sysid)
            self.end_state[v.sysid] = ("lost" if v.lost else "disarmed" if not v.armed
                                       else f"armed in {prof.land_mode}" if prof and prof.in_mode(v, prof.land_mode)
                                       else "armed")
        self._enter(phase)

    def hand_over(self, text: str) -> None:
        """Stop commanding at once, without landing: the operator gave the vehicles to a firmware mode (the
        web view's hold or RTL)."""
        self.aborted = True
        self.error = text
        self._event(text)
        for v in self.participants:
            self.st.tasks.cancel(v.sysid)
        self.phase = Phase.FAILED

    def _enter(self, phase: Phase) -> None:
        self.phase = phase
        self._phase_wall0 = self.st.wall()
        self._phase_t0 = self.st.fleet.t_s
        self._event(f"phase {phase.value}")

    def _phase_timed_out(self, timeout_s: float, wall_only: bool = False) -> bool:
        wall = self.st.wall() - self._phase_wall0
        if wall_only:
            return wall > timeout_s
        return self.st.fleet.t_s - self._phase_t0 > timeout_s or wall > 2.0 * timeout_s + 5.0

    def mission_time(self) -> float:
        return self.st.fleet.t_s - self.t0_s if math.isfinite(self.t0_s) else 0.0

    def request_land(self) -> None:
        """Ctrl-C: land now, vertically from where the leader is, the followers holding their current slots;
        before take-off: stop (disarming whoever is armed)."""
        if self.landing_requested:
            return
        self.landing_requested = True
        self.aborted = True
        self._event("landing requested")
        if self.phase == Phase.FLY:
            tm = self.mission_time()
            if self.plan is not None and tm < self.plan.t_land_start_s and self.leader is not None:
                s = self.leader.slot
                here = self.st.fleet.pos_ned_m[s].copy()
                if here[2] < self.ground_ned_m[2] - 0.05:
                    seg = landing(here, self.spec.climb_v_max_m_s, self.spec.climb_a_max_m_s2,
                                  ground_z_ned_m=self.ground_ned_m[2], yaw_rad=self._leader_sample(tm)[3])
                    self.trajectory = Trajectory((seg,), tm)
                    self.shift_ned_m = np.zeros(3)
                    # the followers stop where their slots are now (a spread or a reshaping stops too)
                    if self.followers:
                        now = self._slot_ref(tm).offset_frd_m.copy()
                        self.transition = SlotTransition(now, now, tm, 1e-3)
                    self.t_end_s = self.trajectory.t_end_s + self.spec.ground_hold_s
                else:
                    self.t_end_s = tm
        elif self.phase in (Phase.WAIT, Phase.SETUP, Phase.ENGAGE):
            for v in self.participants:
                self.st.tasks.cancel(v.sysid)
            if any(v.armed for v in self.participants):
                self._start_disarm()
            else:
                self._finish(Phase.DONE)

    # ---- the step --------------------------------------------------------------------------------
    def step(self, fresh: list[int]) -> None:
        st = self.st
        warnings = st.fleet.warnings
        while self._n_warnings < len(warnings):
            text = warnings[self._n_warnings]
            self._n_warnings += 1
            self._event(text if "warning" in text else "warning: " + text)
        for v in st.newly_lost:
            self._on_lost(v)
        if self.phase == Phase.FLY:
            self._check_interference()
        elif self.phase in (Phase.WAIT, Phase.SETUP, Phase.ENGAGE):
            # a duplicate sysid before take-off is a set-up error (two simulators with the same sysids): stop
            who = self.participants or [v for v in st.fleet.live()
                                        if self.cfg.sysids is None or v.sysid in self.cfg.sysids]
            dup = next((v for v in who if v.duplicate is not None), None)
            if dup is not None:
                self._fail(f"{dup.duplicate} before take-off (a duplicate sysid: give every vehicle its own)")
                return
        if self.phase == Phase.WAIT:
            self._step_wait()
        elif self.phase == Phase.SETUP:
            self._step_procedures(Phase.ENGAGE)
        elif self.phase == Phase.ENGAGE:
            self._step_procedures(Phase.FLY)
        elif self.phase == Phase.FLY:
            if all(v.lost for v in self.participants):
                self._fail("every vehicle went silent")
            elif self.mission_time() >= self.t_end_s:
                self._start_disarm()
        elif self.phase == Phase.DISARM:
            self._step_disarm()
        elif self.phase == Phase.LAND:
            self._step_land()
        if fresh and self.phase in (Phase.SETUP, Phase.ENGAGE, Phase.FLY, Phase.DISARM, Phase.LAND):
            self._command(fresh)

    def _step_wait(self) -> None:
        fleet = self.st.fleet
        n = self.spec.n_vehicles
        live = [v for v in fleet.live() if (self.cfg.sysids is None or v.sysid in self.cfg.sysids)
                and v.system_status not in (mavlink.MAV_STATE_UNINIT, mavlink.MAV_STATE_BOOT)]
        if len(live) >= n:
            live.sort(key=lambda v: v.sysid)
            chosen = live[:n]
            if self.cfg.leader_sysid is not None:
                lead = [v for v in live if v.sysid == self.cfg.leader_sysid]
                if not lead:
                    self._fail(f"leader sysid {self.cfg.leader_sysid} is not among the vehicles "
                               f"({', '.join(str(v.sysid) for v in live)})")
                    return
                chosen = lead + [v for v in live if v is not lead[0]][: n - 1]
            self.participants = chosen
            max_t = self.cfg.max_thrust_n or self.cfg.airframe.max_collective_thrust_n
            for v in chosen:
                self.profiles[v.sysid] = profile_for(v, max_t, self.cfg.airframe.mass_kg)
                self.st.tasks.start(v.sysid, self._setup(v), self.st.fleet.t_s, self.st.wall())
            self._event("vehicles " + ", ".join(f"{v.sysid} ({self.profiles[v.sysid].name})" for v in chosen))
            for text in self.st.link.setpoint_budget_warnings([v.sysid for v in chosen], self.cfg.control_hz):
                self._event(f"warning: {text}")
            self._enter(Phase.SETUP)
            return
        if self._phase_timed_out(self.cfg.wait_timeout_s, wall_only=True):
            if not live:
                where = ", ".join(str(ch.spec) for ch in self.st.link.channels)
                self._fail(f"no vehicle heard on {where} within {self.cfg.wait_timeout_s:g} s")
            else:
                self._fail(f"scenario {self.spec.name} needs {n} vehicles, found {len(live)} "
                           f"(sysids {', '.join(str(v.sysid) for v in live)}) within {self.cfg.wait_timeout_s:g} s")

    def _setup(self, v: Vehicle):
        prof = self.profiles[v.sysid]
        yield from prof.setup(self.st, v, self.cfg.control_hz, self.cfg.telemetry_hz)
        if self.cfg.set_gcs_loss_failsafe:
            yield from prof.set_gcs_loss_failsafe(self.st, v)

    def _engage(self, v: Vehicle):
        prof = self.profiles[v.sysid]
        yield from prof.engage(self.st, v)
        yield from prof.arm(self.st, v)

    def _step_procedures(self, next_phase: Phase) -> None:
        tasks = self.st.tasks
        for v in self.participants:
            if v.sysid in tasks.failed:
                self._fail(tasks.failed[v.sysid])
                return
        if any(tasks.running(v.sysid) for v in self.participants):
            if self._phase_timed_out(self.cfg.setup_timeout_s):
                self._fail(f"{self.phase.value} did not finish within {self.cfg.setup_timeout_s:g} s")
            return
        if next_phase == Phase.ENGAGE:
            if self.cfg.set_gcs_loss_failsafe:
                self._event("GCS-loss failsafe set to land: " + ", ".join(
                    f"vehicle {v.sysid} {self.profiles[v.sysid].gcs_loss_text()}" for v in self.participants)
                    + " (--keep-failsafes leaves them)")
            self._enter(Phase.ENGAGE)
            for v in self.participants:
                tasks.start(v.sysid, self._engage(v), self.st.fleet.t_s, self.st.wall())
        else:
            self._start_flight()

    def _start_flight(self) -> None:
        fleet = self.st.fleet
        lead = self.participants[0]
        ground = fleet.pos_ned_m[lead.slot].copy()
        if not np.all(np.isfinite(ground)):
            self._fail(f"vehicle {lead.sysid} sends no LOCAL_POSITION_NED")
            return
        self.ground_ned_m = ground
        yaw = float(quat.yaw_of(fleet.q_wxyz[lead.slot])) if np.all(np.isfinite(fleet.q_wxyz[lead.slot])) else 0.0
        spec = self.spec
        if self.cfg.spread_v_max_m_s:
            spec = spec.replace(spread_v_max_m_s=self.cfg.spread_v_max_m_s)
        plan = build_plan(spec, ground_ned_m=ground, yaw_rad=yaw)
        self.leader = lead
        others = self.participants[1:]
        self.initial_order = [lead.sysid]
        self.followers = []
        if others:
            # where the followers really stand, in the leader's heading frame
            d = np.array([fleet.pos_ned_m[v.slot] - ground for v in others])
            start = ned_to_heading(yaw, d)
            start[:, 2] = 0.0
            if not np.all(np.isfinite(start)):
                self._fail("a follower sends no LOCAL_POSITION_NED")
                return
            # followers -> pads by the assignment closest to where they stand (sysid order does not matter)
            perm = assign_slots(start, plan.spawn_offset_frd_m)
            far = float(np.max(np.linalg.norm(start - plan.spawn_offset_frd_m[perm], axis=1)))
            if far > 0.3:
                # not on the plan's pads (another spawn layout): spread from where they are, each to the final
                # slot of the optimal assignment, on one timing (fleet_control.SlotTransition's argument)
                perm = assign_slots(start, plan.slot_final_frd_m)
                final = plan.slot_final_frd_m[perm]
                dist = float(np.max(np.linalg.norm(final - start, axis=1)))
                spread_s = timed_for_limits(dist, spec.spread_v_max_m_s, spec.spread_a_max_m_s2) if dist > 0 else 0.0
                extra = max(0.0, plan.t_spread_start_s + spread_s - plan.t_spread_end_s)
                if extra > 0:
                    plan = build_plan(spec.replace(hold_after_spread_s=spec.hold_after_spread_s + extra),
                                      ground_ned_m=ground, yaw_rad=yaw)
                order = np.argsort(perm)
                plan = dataclasses.replace(plan, spawn_offset_frd_m=start[order],
                                           t_spread_end_s=plan.t_spread_start_s + spread_s)
                self._event(f"followers are not on the scenario's pads (up to {far:.1f} m off): "
                            f"spreading from where they stand")
            else:
                order = np.argsort(perm)
            self.followers = [others[i] for i in order]
        self.plan = plan
        self.trajectory = plan.leader_trajectory
        fleet.set_reference(lead)
        self._rows = {f.sysid: j for j, f in enumerate(self.followers)}
        self.initial_order += [f.sysid for f in self.followers]
        self.t0_s = fleet.t_s + 0.2
        self.t_end_s = plan.t_end_s
        self.phase = Phase.FLY
        self._phase_wall0 = self.st.wall()
        self._phase_t0 = fleet.t_s
        self._event(f"take-off; leader {lead.sysid}, followers {', '.join(str(v.sysid) for v in self.followers)}")

    def _start_disarm(self) -> None:
        self._enter(Phase.DISARM)
        up = [v.sysid for v in self.participants if not v.lost and v.sysid not in self.taken_out and self.airborne(v)]
        if up:  # the flight ended early (never a clean completion): they land by their own LAND mode
            self.aborted = True
            self._event(f"warning: vehicles {', '.join(map(str, up))} still in the air at the end of the flight: "
                        f"landing by their LAND mode")
        for v in self.participants:
            if not v.lost and v.sysid not in self.taken_out:  # a taken-out vehicle is not ours to disarm
                self.idle_from[v.sysid] = self.mission_time()
                self.st.tasks.start(v.sysid, self._disarm(v), self.st.fleet.t_s, self.st.wall())

    def _disarm(self, v: Vehicle):
        """Zero thrust on the ground, then disarm; a vehicle that says it is still flying (its landing
        detector needs a moment) is asked again every second; one that disarms itself is done.  A vehicle still
        in the air (the flight ended early) lands by its own LAND mode instead: never idle thrust in the air."""
        st = self.st
        if self.airborne(v):
            yield from self._land_by_firmware(v)
            return
        t0 = st.fleet.t_s
        yield from st.wait_for(lambda: st.fleet.t_s - t0 >= 0.5, 2.0, "idle on the ground")
        prof = self.profiles[v.sysid]
        while v.armed:
            if st.fleet.t_s - t0 > self.cfg.disarm_timeout_s:
                raise ProcedureFailed(f"vehicle {v.sysid} did not disarm within {self.cfg.disarm_timeout_s:g} s")
            try:
                yield from prof.arm(st, v, arm=False, timeout_s=2.0)
            except (ProcedureFailed, StepTimeout):
                t1 = st.fleet.t_s
                yield from st.wait_for(lambda: not v.armed or st.fleet.t_s - t1 >= 1.0, 3.0,
                                       f"vehicle {v.sysid} to allow disarming")

    def _step_disarm(self) -> None:
        tasks = self.st.tasks
        for v in self.participants:
            if v.sysid in tasks.failed and not v.lost:
                self._fail(tasks.failed[v.sysid])
                return
        if not any(tasks.running(v.sysid) for v in self.participants):
            self._finish(Phase.DONE)

    # ---- loss ------------------------------------------------------------------------------------
    def _on_lost(self, v: Vehicle) -> None:
        if v not in self.participants:
            return
        self.lost_ever.append(v.sysid)
        self._event(f"vehicle {v.sysid} lost")
        self.st.tasks.cancel(v.sysid)
        if self.phase in (Phase.WAIT, Phase.SETUP, Phase.ENGAGE):
            self._fail(f"vehicle {v.sysid} went silent during {self.phase.value}")
            return
        if self.phase != Phase.FLY:
            return
        self._leave_formation(v, "lost")

    def _leave_formation(self, v: Vehicle, why: str) -> None:
        """A follower is dropped (the others keep their slots); the leader is replaced by the first live
        follower, and the others re-form about it."""
        if v in self.followers:
            self.followers.remove(v)
            self.dropped.append(v.sysid)
            self._event(f"follower {v.sysid} dropped from the formation (the others keep their slots)")
            return
        if v is self.leader:
            live = [f for f in self.followers if not f.lost]
            if not live:
                self._event(f"leader {why} and no follower left")
                self.leader = None
                return
            new = live[0]
            tm = self.mission_time()
            fleet = self.st.fleet
            ref = self._leader_sample(tm)
            self.shift_ned_m = fleet.pos_ned_m[new.slot] - (ref[0] - self.shift_ned_m)
            self.shift_ned_m[2] = 0.0 if abs(self.shift_ned_m[2]) < 0.3 else self.shift_ned_m[2]
            self.followers.remove(new)
            self.leader = new
            fleet.set_reference(new)
            self.promotions.append((tm, v.sysid, new.sysid))
            self._event(f"leader {v.sysid} {why}: follower {new.sysid} promoted to leader")
            self._reform()

    # ---- interference ----------------------------------------------------------------------------
    def _check_interference(self) -> None:
        """Every flying participant against what the GCS commanded (module docstring)."""
        tm = self.mission_time()
        if self.plan is None or tm > self.t_end_s - self.spec.ground_hold_s:
            return  # on the ground again: disarming (or the firmware's own auto-disarm) is expected
        fleet = self.st.fleet
        if fleet.t_s < self._next_check_s:
            return  # once per control period (the samples come at the control rate at most)
        self._next_check_s = fleet.t_s + 1.0 / self.cfg.control_hz
        for v in self.participants:
            if v.lost or v.sysid in self.taken_out:
                continue
            prof = self.profiles[v.sysid]
            why = None
            if v.duplicate is not None:
                why = v.duplicate
            seen, n = self._hb_departures.get(v.sysid, (v.heartbeats, 0))
            if why is None and v.heartbeats != seen:
                foreign = not v.armed or not prof.in_mode(v, prof.control_mode)
                n = n + 1 if foreign else 0
                if n >= HEARTBEAT_PERSIST:
                    why = ("disarmed by another sender" if not v.armed
                           else f"mode {prof.mode_name(v)} set by another sender")
            self._hb_departures[v.sysid] = (v.heartbeats, n)
            w = self.watch.get(v.sysid)
            t_tgt = float(fleet.target_t_s[v.slot])
            if w is not None and t_tgt > self._tgt_checked.get(v.sysid, -math.inf):
                self._tgt_checked[v.sysid] = t_tgt
                w.observe_target(t_tgt, fleet.target_q_wxyz[v.slot])
            t_att = float(fleet.att_t_s[v.slot])
            if why is None and w is not None and t_att > self._att_checked.get(v.sysid, -math.inf):
                self._att_checked[v.sysid] = t_att
                err = w.observe(t_att, fleet.q_wxyz[v.slot])
                # with a target echo, only when the vehicle's target is not ours either (not a disturbance)
                if err is not None and (not w.has_target or w.targets_foreign(t_att)):
                    why = (f"attitude {math.degrees(err):.0f} deg off the commanded for {w.persist_s:g} s"
                           + (", its attitude target not the GCS's" if w.has_target else ""))
            if why is not None:
                self._take_out(v, why)

    def _take_out(self, v: Vehicle, why: str) -> None:
        self.interference.append((self.mission_time(), v.sysid, why))
        self.taken_out[v.sysid] = why
        self._event(f"warning: vehicle {v.sysid} interference: {why}: taken out of the formation")
        self._leave_formation(v, "taken out")
        prof = self.profiles[v.sysid]
        if v.armed and prof.in_mode(v, prof.control_mode):  # LAND, re-sent until its HEARTBEAT shows it
            self.st.tasks.start(v.sysid, self._land_by_firmware(v, until_disarmed=False), self.st.fleet.t_s,
                                self.st.wall())
        if self.leader is None and self.phase == Phase.FLY:
            self._event("no vehicle left in the formation: the flight ends")
            self._start_disarm()

    def _reform(self) -> None:
        """The remaining followers move to the new formation's slots around the (new) leader."""
        self.set_formation(self.spec.shape, self.spec.spacing_m)

    def set_formation(self, shape: str, spacing_m: float) -> None:
        """Move the followers to a new shape/spacing from where they are (console `formation`)."""
        tm = self.mission_time()
        fleet = self.st.fleet
        m = len(self.followers)
        if self.leader is None or m == 0:
            return
        slots = formation_slots(shape, m, spacing_m)
        goal = np.column_stack((slots.offset_fr_m, slots.dz_m))
        lp = fleet.pos_ned_m[self.leader.slot]
        yaw = self._leader_sample(tm)[3]
        cur = ned_to_heading(yaw, np.array([fleet.pos_ned_m[f.slot] - lp for f in self.followers]))
        perm = assign_slots(cur, goal)
        self.transition = SlotTransition.plan(cur, goal[perm], tm, self.spec.spread_v_max_m_s,
                                              self.spec.spread_a_max_m_s2)
        self._rows = {f.sysid: j for j, f in enumerate(self.followers)}
        self._event(f"formation {shape} {spacing_m:g} m over {self.transition.duration_s:.1f} s")

    def _slot_ref(self, tm: float) -> SlotReference:
        if self.transition is not None:
            return self.transition.reference(tm)
        return self.plan.slot_reference(tm)

    def _leader_sample(self, tm: float):
        """The leader's reference at mission time tm (the last one is kept: leader and followers of one
        simulator ask for the same instant)."""
        key = (tm, id(self.trajectory), self.shift_ned_m.tobytes())
        if self._sample_cache is not None and self._sample_cache[0] == key:
            return self._sample_cache[1]
        s = self.trajectory.sample(tm)
        out = (s.pos_ned_m + self.shift_ned_m, s.vel_ned_m_s, s.acc_ned_m_s2, s.yaw_rad, s.yaw_rate_rad_s,
               s.yaw_acc_rad_s2)
        self._sample_cache = (key, out)
        return out

    # ---- commands --------------------------------------------------------------------------------
    def _send(self, v: Vehicle, t_fleet_s: float, q_wxyz, thrust_n: float) -> None:
        prof = self.profiles[v.sysid]
        tb = int(round((t_fleet_s + (v.clock_offset_s or 0.0)) * 1000.0))
        msg = prof.attitude_target(self.st, v, tb, q_wxyz, float(prof.thrust_normalised(thrust_n)))
        self.st.link.send(msg, v.sysid)
        self.commands_sent += 1
        w = self.watch.get(v.sysid)
        if w is None:
            w = self.watch[v.sysid] = AttitudeWatch()
        w.commanded(t_fleet_s, msg.q)
        if self.cfg.record and self.phase == Phase.FLY:
            # how far the fleet's clock had run past the sample when its command left: the GCS's lag in
            # the vehicles' time (grows when the SITL runs faster than the GCS can follow)
            self.rec.latency_s.append(self.st.fleet.t_s - t_fleet_s)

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

    def _command(self, fresh: list[int]) -> None:
        fleet = self.st.fleet
        by_slot = fleet.by_slot
        fresh_v = [by_slot[s] for s in fresh]
        part = {v.sysid for v in self.participants}
        fresh_v = [v for v in fresh_v if v.sysid in part and not v.lost and v.sysid not in self.taken_out
                   and fleet.own_age_s(v) <= self.cfg.stale_s
                   and fleet.t_s - fleet.pos_t_s[v.slot] <= self.cfg.cross_domain_stale_s]
        if not fresh_v:
            return
        if self.phase != Phase.FLY:
            for v in fresh_v:
                if not self.airborne(v):
                    self._idle(v, fleet.pos_t_s[v.slot])
                elif not self.profiles[v.sysid].in_mode(v, self.profiles[v.sysid].land_mode):
                    self._hold(v, fleet.pos_t_s[v.slot])  # until its LAND mode shows: hold where it is
            return
        lead = self.leader
        if lead is not None and lead in fresh_v:
            s = lead.slot
            tm = fleet.pos_t_s[s] - self.t0_s
            p, vv, a, yaw, _, _ = self._leader_sample(tm)
            sp = self.ctrl.track(fleet.pos_ned_m[s:s + 1], fleet.vel_ned_m_s[s:s + 1], p[None], vv[None], a[None],
                                 np.array([yaw]), scene=self._safety_scene(fleet.pos_t_s[s], [s]))
            self._send(lead, fleet.pos_t_s[s], sp.q_wxyz[0], sp.thrust_n[0])
            self._note_safety(fleet.pos_t_s[s], [lead])
            self.lead_err_m = float(np.linalg.norm(fleet.pos_ned_m[s] - p))
            if self.cfg.record:
                self.rec.leader_ref.append((tm, p[0], p[1], p[2], yaw, lead.sysid))
        followers = set(self.followers)
        fol = [v for v in fresh_v if v is not lead and v in followers]
        if fol:
            self._command_followers(fol)
        for v in fresh_v:  # participants out of the formation (one lost and found again): idle on the ground,
            if v is not lead and v not in followers:  # landed by their LAND mode in the air (never idle thrust)
                if not self.airborne(v):
                    self._idle(v, fleet.pos_t_s[v.slot])
                    continue
                if not self.st.tasks.running(v.sysid):
                    self._event(f"vehicle {v.sysid} is back, out of the formation: landing it")
                    self.st.tasks.start(v.sysid, self._land_by_firmware(v), fleet.t_s, self.st.wall())
                prof = self.profiles[v.sysid]
                if not prof.in_mode(v, prof.land_mode):
                    self._hold(v, fleet.pos_t_s[v.slot])

    def _command_followers(self, fol: list[Vehicle]) -> None:
        fleet = self.st.fleet
        lead = self.leader
        slots = np.array([v.slot for v in fol])
        t_f = fleet.pos_t_s[slots]
        ok = np.zeros(len(fol), dtype=bool)
        if lead is not None and not lead.lost:
            bound = np.array([self.cfg.stale_s if v.domain is lead.domain else self.cfg.cross_domain_stale_s
                              for v in fol])
            ok = np.abs(t_f - fleet.pos_t_s[lead.slot]) <= bound
        # followers whose leader is stale hold where they are
        for j in np.flatnonzero(~ok):
            self._hold(fol[j], t_f[j])
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            return
        for v in (fol[j] for j in idx):
            self.hold_ned_m.pop(v.sysid, None)
        rows_map = self._rows
        ls = lead.slot
        # group by sample time (followers of one SITL share it): one vectorised call per group
        for t in np.unique(t_f[idx]):
            g = idx[t_f[idx] == t]
            tm = t - self.t0_s
            lp, lv, la, yaw, yaw_rate, yaw_acc = self._leader_sample(tm)
            dt = np.full(g.size, t - fleet.pos_t_s[ls])
            pos_l, vel_l = leader_at(fleet.pos_ned_m[ls], fleet.vel_ned_m_s[ls], la, dt)
            k = g.size
            leader = LeaderState(pos_l, vel_l, np.broadcast_to(la, (k, 3)), np.full(k, yaw), np.full(k, yaw_rate),
                                 np.full(k, yaw_acc))
            ref = self._slot_ref(tm)
            rows = np.array([rows_map[fol[j].sysid] for j in g])
            sref = SlotReference(ref.offset_frd_m[rows],
                                 None if ref.rate_frd_m_s is None else np.broadcast_to(ref.rate_frd_m_s, ref.offset_frd_m.shape)[rows],
                                 None if ref.acc_frd_m_s2 is None else np.broadcast_to(ref.acc_frd_m_s2, ref.offset_frd_m.shape)[rows])
            fs = slots[g]
            sp, out = self.ctrl.follow(leader, fleet.pos_ned_m[fs], fleet.vel_ned_m_s[fs], sref,
                                       scene=self._safety_scene(t, fs))
            self._note_safety(t, [fol[j] for j in g])
            err = np.linalg.norm(out.error_frd_m, axis=1)
            for n_, j in enumerate(g):
                v = fol[j]
                self._send(v, t, sp.q_wxyz[n_], sp.thrust_n[n_])
                self.form_err_m[v.sysid] = float(err[n_])

    # ---- safety (flight.safety through controller.FleetController) -----------------------------------
    def _safety_scene(self, t_s: float, slots) -> SafetyScene | None:
        """The filter's view for commands at fleet time t_s to the vehicles in `slots`: the vehicles flying in
        the formation (carried to t_s), and every other vehicle heard (lost, silent, not in the mission) as an
        obstacle with its last state and that state's age."""
        if self.ctrl.safety is None:
            return None
        fleet = self.st.fleet
        flying = [v.slot for v in ([self.leader] if self.leader is not None else []) + self.followers if not v.lost]
        flying += [s for s in slots if s not in flying]
        idx = np.array(flying, dtype=int)
        dt = (t_s - fleet.pos_t_s[idx])[:, None]
        pos = fleet.pos_ned_m[idx] + fleet.vel_ned_m_s[idx] * np.where(np.isfinite(dt), dt, 0.0)
        other = np.array(sorted(v.slot for v in fleet.vehicles.values() if v.slot not in set(flying)), dtype=int)
        others = UncontrolledVehicles(fleet.pos_ned_m[other], fleet.vel_ned_m_s[other], t_s - fleet.pos_t_s[other])
        rows = np.array([flying.index(s) for s in slots], dtype=int)
        return SafetyScene(pos, fleet.vel_ned_m_s[idx], rows, others)

    def _note_safety(self, t_s: float, vehicles: list[Vehicle]) -> None:
        if self.cfg.record and self.ctrl.last_changed.any():
            for v, changed in zip(vehicles, self.ctrl.last_changed):
                if changed:
                    self.ctrl.stats.changed_at.append((t_s, v.sysid))

    # ---- recording -------------------------------------------------------------------------------
    def _record(self, m) -> None:
        """Telemetry in fleet time (mission time = fleet time - t0, applied by gcs.report)."""
        sid = m.get_srcSystem()
        v = self.st.fleet.vehicles.get(sid)
        if v is None:
            return
        mid = m.get_msgId()
        s = v.slot
        fleet = self.st.fleet
        off = v.clock_offset_s or 0.0
        if mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            o = fleet.origin_ned_m[s]
            self.rec.pos.setdefault(sid, []).append((m.time_boot_ms * 1e-3 - off, m.x + o[0], m.y + o[1],
                                                     m.z + o[2], m.vx, m.vy, m.vz))
        elif mid == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            self.rec.att.setdefault(sid, []).append((m.time_boot_ms * 1e-3 - off, m.q1, m.q2, m.q3, m.q4))
        elif mid == mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW and m.port == 0:
            self.rec.pwm.setdefault(sid, []).append((m.time_usec * 1e-6 - off, m.servo1_raw, m.servo2_raw,
                                                     m.servo3_raw, m.servo4_raw))
        elif mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT and v.compid == m.get_srcComponent():
            lst = self.rec.armed.setdefault(sid, [])
            if not lst or lst[-1][1] != v.armed:
                lst.append((fleet.t_s, v.armed))

    # ---- display ---------------------------------------------------------------------------------
    def phase_label(self) -> str:
        if self.phase != Phase.FLY or self.plan is None:
            return self.phase.value
        tm = self.mission_time()
        if self.landing_requested:
            return "land (requested)"
        p = self.plan
        if tm < 0:
            return "take-off"
        if tm < p.t_spread_start_s:
            return "take-off"
        if tm < p.t_spread_end_s:
            return "spread"
        if tm < p.t_path_start_s:
            return "form-up"
        if tm < p.t_path_end_s:
            return "path"
        if tm < p.t_land_start_s:
            return "hold"
        return "land"

    def status_line(self) -> str:
        parts = [f"{self.phase_label():<9}", f"t={self.mission_time():6.1f}s"]
        if self.phase == Phase.FLY:
            if self.leader is not None:
                parts.append(f"leader {self.leader.sysid} err {self.lead_err_m * 100:5.1f}cm")
            live = {f.sysid for f in self.followers}
            errs = sorted((sid, e) for sid, e in self.form_err_m.items() if sid in live)
            if len(errs) > 8:
                worst = max(errs, key=lambda x: x[1])
                parts.append(f"formation cm worst {worst[0]}:{worst[1] * 100:.1f} of {len(errs)}")
            elif errs:
                parts.append("formation cm " + " ".join(f"{sid}:{e * 100:.1f}" for sid, e in errs))
        elif self.phase in (Phase.SETUP, Phase.ENGAGE, Phase.DISARM):
            waiting = [self.st.tasks.waiting_on(v.sysid) for v in self.participants]
            w = next((x for x in waiting if x), None)
            if w:
                parts.append(w)
        elif self.phase == Phase.WAIT:
            parts.append(f"{len(self.st.fleet.live())}/{self.spec.n_vehicles} vehicles")
        if self.lost_ever:
            parts.append("lost " + ",".join(map(str, self.lost_ever)))
        if self.taken_out:
            parts.append("interference " + ",".join(map(str, self.taken_out)))
        dup = [v.sysid for v in self.st.fleet.by_slot if v.duplicate]
        if dup:
            parts.append("DUPLICATE sysid " + ",".join(map(str, dup)))
        return "  ".join(parts)
