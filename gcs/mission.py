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
tolerance and persistence), in the air only (on the ground the attitude is the ground's); a duplicate sysid (two live sources, `gcs.fleet`).  A vehicle still in our control
mode (attitude override, duplicate) is switched to its LAND mode; one that another party disarmed or switched
is left to it.  The mission goes on with the others and its outcome is INTERFERENCE, never COMPLETE.

This module is the phase machine (wait, setup, arm, fly, disarm; land after a failure) and loss handling.
Its rooms: `gcs.selection` (which vehicles fly, the plan fitted to where they stand), `gcs.roles` (leader,
followers, their references, promotion), `gcs.commander` (staleness-gated commanding), `gcs.interference`,
`gcs.recording`, `gcs.display` (status line), `gcs.events` (the typed events it emits).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from flight.safety import clear_landing_shift
from gcs import display
from gcs.commander import Commander
from gcs.events import EventKind, MissionEvent
from gcs.fleet import Vehicle
from gcs.interference import InterferenceCheck
from gcs.phase import Phase
from gcs.profiles import Profile, profile_for
from gcs.recording import Recorder, Recording
from gcs.roles import LAND_WHERE_HELD_M, Formation
from gcs.selection import SelectionError, choose_vehicles, fit_plan
from gcs.station import Station
from gcs.tasks import ProcedureFailed, StepTimeout
from model import quaternion as quat
from model.airframe import Airframe
from model.geometry import ned_to_heading
from scenarios.spec import ScenarioSpec

__all__ = ["Mission", "MissionConfig", "MissionError", "Phase"]

REJOIN_MARGIN_S = 8.0
"""A vehicle back on the ground, restarted, rejoins only with this much flight left before the landing starts."""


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
    safety_link_delay_s: float | None = 0.0
    """The safety filter's allowance (vehicle time) for the link, sample to command to vehicle (docs/safety.md:
    0.1 for conflict flights over a network); None: the latency the station measures, per vehicle, from its
    ATTITUDE_TARGET echoes (gcs.compensation), 0 until measured.  How far the fleet clock has run past a sample
    when its command is computed is added."""

    def __post_init__(self) -> None:
        if not 1.0 <= self.control_hz <= 400.0:
            raise MissionError(f"control rate must be within 1..400 Hz, got {self.control_hz:g}")
        if self.safety_link_delay_s is not None and not 0.0 <= self.safety_link_delay_s <= 2.0:  # refuses nan
            raise MissionError(f"safety link delay must be within 0..2 s, got {self.safety_link_delay_s:g}")


def _view(room: str, name: str) -> property:
    """A read-only view of a field one of the mission's rooms owns."""
    return property(lambda self: getattr(getattr(self, room), name), doc=f"{room}.{name}")


class Mission:
    """One scenario flown over MAVLink, stepped by the event loop (`step(fresh)`); the module docstring says how."""

    def __init__(self, station: Station, spec: ScenarioSpec, config: MissionConfig | None = None) -> None:
        self.st = station
        self.spec = spec
        self.cfg = cfg = config or MissionConfig()
        self.phase = Phase.WAIT
        self.error: str | None = None
        self.events: list[MissionEvent] = []
        self.profiles: dict[int, Profile] = {}
        self.participants: list[Vehicle] = []
        self.lost_ever: list[int] = []
        self.rejoining: set[int] = set()
        self.rejoined: list[int] = []
        self._landing_begun = False  # the plan's landing has begun (slot moves stopped: Formation.hold_slots_at)
        self.rejoin_failed: set[int] = set()
        self._unrecovered: set[int] = set()  # lost, and not rejoined since (lost_for_good)
        self.formation = Formation()
        self.rec = Recording()
        self.commander = Commander(station, spec, cfg.airframe, self.formation, self.profiles, stale_s=cfg.stale_s,
                                   cross_domain_stale_s=cfg.cross_domain_stale_s,
                                   recording=self.rec if cfg.record else None,
                                   safety_link_delay_s=cfg.safety_link_delay_s, control_hz=cfg.control_hz)
        self.t_end_s = math.nan
        self.landing_requested = False
        self.aborted = False
        self.leave_when_acknowledged = False  # a second Ctrl-C: leave once every LAND is acknowledged
        self.end_state: dict[int, str] = {}  # sysid -> how the GCS left it (disarmed, lost, LAND mode, armed)
        self._heartbeats_at_fail: dict[int, int] = {}  # sysid -> its HEARTBEATs counted when the mission failed
        self.idle_from: dict[int, float] = {}
        self._phase_wall0 = station.wall()
        self._phase_t0 = station.fleet.t_s
        self.ground_ned_m = np.zeros(3)
        self.obstacles = spec.static_obstacles()
        """The scenario's static obstacles in the fleet's frame (about the leader's pad from the take-off on)."""
        self.interference: list[tuple[float, int, str]] = []  # (mission time, sysid, what)
        self.taken_out: dict[int, str] = {}  # sysid -> why: never commanded again
        self._interference = InterferenceCheck(cfg.control_hz)
        self._n_warnings = len(station.fleet.warnings)
        self._recorder = Recorder(station.fleet, self.rec)
        if cfg.record:
            station.on_message.append(self._recorder.on_message)

    def close(self) -> None:
        """Stop recording (the station outlives missions in the console)."""
        if self._recorder.on_message in self.st.on_message:
            self.st.on_message.remove(self._recorder.on_message)

    # ---- what the rooms own, read here (read-only) -------------------------------------------------
    leader = _view("formation", "leader")
    followers = _view("formation", "followers")
    plan = _view("formation", "plan")
    t0_s = _view("formation", "t0_s")
    trajectory = _view("formation", "trajectory")
    shift_ned_m = _view("formation", "shift_ned_m")
    transition = _view("formation", "transition")
    initial_order = _view("formation", "initial_order")
    dropped = _view("formation", "dropped")
    promotions = _view("formation", "promotions")
    ctrl = _view("commander", "ctrl")
    watch = _view("commander", "watch")
    commands_sent = _view("commander", "commands_sent")
    form_err_m = _view("commander", "form_err_m")
    lead_err_m = _view("commander", "lead_err_m")

    # ---- helpers ---------------------------------------------------------------------------------
    @property
    def finished(self) -> bool:
        return self.phase in (Phase.DONE, Phase.FAILED)

    @property
    def lost_for_good(self) -> list[int]:
        """The vehicles lost and not back: a vehicle that rejoined after its last loss (restarted, set up, armed
        and given a slot again, `_rejoin_step`) is recovered; lost again after that, it is lost."""
        return sorted(self._unrecovered)

    @property
    def succeeded(self) -> bool:
        """Done, not aborted, no error, no interference, and every vehicle lost came back (docs/links.md)."""
        return (self.phase == Phase.DONE and not self.aborted and not self.lost_for_good and self.error is None
                and not self.interference)

    def _event(self, kind: EventKind, text: str, sysid: int | None = None) -> None:
        t0 = self.formation.t0_s
        self.events.append(MissionEvent(kind, self.st.fleet.t_s - (t0 if math.isfinite(t0) else 0.0), text, sysid))

    def fail(self, text: str) -> None:
        """The mission cannot go on: every vehicle still armed lands by its own LAND mode (phase LAND), re-sent
        until its HEARTBEAT shows it, and the mission ends (FAILED) only when each is disarmed or lost."""
        if self.error is None:
            self.error = text
        self._event(EventKind.FAILED, "FAILED: " + text)
        if self.phase == Phase.LAND:
            return
        for v in self.participants:
            self.st.tasks.cancel(v.sysid)
            self._heartbeats_at_fail[v.sysid] = v.heartbeats
        self._enter(Phase.LAND)
        self._step_land()

    def land_now(self, why: str) -> None:
        """A second Ctrl-C: every armed vehicle to its LAND mode; leave once each HEARTBEAT shows it."""
        self.leave_when_acknowledged = True
        self.aborted = True
        if self.phase != Phase.LAND:
            self.fail(why)
            return
        self._event(EventKind.FAILED, "FAILED: " + why)
        for v in self.participants:  # the landings go on with the weaker end condition
            self.st.tasks.cancel(v.sysid)
        self._step_land()

    def airborne(self, v: Vehicle) -> bool:
        """In the air (gcs.fleet.Fleet.airborne, the station's one predicate): never idle thrust, never disarmed."""
        return self.st.fleet.is_airborne(v)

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

        self._event(EventKind.LAND_MODE, f"vehicle {v.sysid}: {prof.land_mode} mode", v.sysid)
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
            if v.lost or v.sysid not in self.profiles:
                continue
            if not v.armed:
                # a HEARTBEAT older than the failure may predate an arm just accepted (arming before take-off):
                # disarmed is believed only from one heard since
                if v.heartbeats == self._heartbeats_at_fail.get(v.sysid, -1):
                    pending.append(v)
                continue
            prof = self.profiles[v.sysid]
            if v.sysid in self.taken_out and not prof.in_mode(v, prof.control_mode):
                continue  # disarmed or switched by another sender: left to whoever did it (interference)
            if self.leave_when_acknowledged and prof.in_mode(v, prof.land_mode):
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
        self._event(EventKind.HANDED_OVER, text)
        for v in self.participants:
            self.st.tasks.cancel(v.sysid)
        self.phase = Phase.FAILED

    def _enter(self, phase: Phase) -> None:
        self.phase = phase
        self._phase_wall0 = self.st.wall()
        self._phase_t0 = self.st.fleet.t_s
        self._event(EventKind.PHASE, f"phase {phase.value}")

    def _phase_timed_out(self, timeout_s: float, wall_only: bool = False) -> bool:
        wall = self.st.wall() - self._phase_wall0
        if wall_only:
            return wall > timeout_s
        return self.st.fleet.t_s - self._phase_t0 > timeout_s or wall > 2.0 * timeout_s + 5.0

    def mission_time(self) -> float:
        t0 = self.formation.t0_s
        return self.st.fleet.t_s - t0 if math.isfinite(t0) else 0.0

    def request_land(self) -> None:
        """Ctrl-C: land now, vertically from where the leader is, the followers holding their current slots;
        before take-off: stop (disarming whoever is armed)."""
        if self.landing_requested:
            return
        self.landing_requested = True
        self.aborted = True
        self._event(EventKind.LANDING, "landing requested")
        fm = self.formation
        if self.phase == Phase.FLY:
            tm = self.mission_time()
            if fm.plan is not None and tm < fm.plan.t_land_start_s and fm.leader is not None:
                here = self.st.fleet.pos_ned_m[fm.leader.slot].copy()
                if here[2] < self.ground_ned_m[2] - 0.05:
                    self.t_end_s = fm.land_from(here, tm, self.spec, self.ground_ned_m[2],
                                                self._clear_landing_shift()) + self.spec.ground_hold_s
                    self._land_where_held(tm)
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
            self._event(EventKind.WARNING, text if "warning" in text else "warning: " + text)
        for v in st.newly_lost:
            self._on_lost(v)
        if self.phase == Phase.FLY:
            self._check_interference()
            plan, tm = self.formation.plan, self.mission_time()
            if not self._landing_begun and plan is not None and tm >= plan.t_land_start_s:
                self._landing_begun = True
                tr = self.formation.transition
                if self.formation.hold_slots_at(tm):
                    self._event(EventKind.FORMATION, f"the landing begins {tr.t0_s + tr.duration_s - tm:.1f} s before "
                                "the slot move ends: the followers stop where their slots are and land there")
                shift = self._clear_landing_shift()
                lead = self.formation.leader
                if shift is not None and np.any(shift) and lead is not None:
                    here = st.fleet.pos_ned_m[lead.slot].copy()
                    if here[2] < self.ground_ned_m[2] - 0.05:
                        self.t_end_s = (self.formation.land_from(here, tm, self.spec, self.ground_ned_m[2], shift)
                                        + self.spec.ground_hold_s)
                self._land_where_held(tm)
            for v in self.participants:
                if not v.lost and v is not self.formation.leader and v not in self.formation.followers:
                    self._rejoin_step(v)
        elif self.phase in (Phase.WAIT, Phase.SETUP, Phase.ENGAGE):
            # a duplicate sysid before take-off is a set-up error (two simulators with the same sysids): stop
            who = self.participants or [v for v in st.fleet.live()
                                        if self.cfg.sysids is None or v.sysid in self.cfg.sysids]
            dup = next((v for v in who if v.duplicate is not None), None)
            if dup is not None:
                self.fail(f"{dup.duplicate} before take-off (a duplicate sysid: give every vehicle its own)")
                return
        if self.phase == Phase.WAIT:
            self._step_wait()
        elif self.phase == Phase.SETUP:
            self._step_procedures(Phase.ENGAGE)
        elif self.phase == Phase.ENGAGE:
            self._step_procedures(Phase.FLY)
        elif self.phase == Phase.FLY:
            if all(v.lost for v in self.participants):
                self.fail("every vehicle went silent")
            elif self.mission_time() >= self.t_end_s:
                self._start_disarm()
        elif self.phase == Phase.DISARM:
            self._step_disarm()
        elif self.phase == Phase.LAND:
            self._step_land()
        if (fresh or self.phase == Phase.FLY) and self.phase in (Phase.SETUP, Phase.ENGAGE, Phase.FLY, Phase.DISARM,
                                                                 Phase.LAND):  # in flight, gaps are bridged
            self.commander.command(fresh, self.participants, self.taken_out, flying=self.phase == Phase.FLY,
                                   on_back=self._land_back)

    def _land_where_held(self, tm: float) -> None:
        held = self.formation.land_where_held(self.st.fleet, tm)
        if held:
            self._event(EventKind.FORMATION, f"followers {', '.join(map(str, held))} are over "
                        f"{LAND_WHERE_HELD_M:g} m from their slots as the landing begins: they land where they are")

    def _clear_landing_shift(self) -> np.ndarray | None:
        """The level move (north, east) that puts every landing spot of the formation (where its vehicles are now)
        clear of where the mission's vehicles out of it (lost, dropped, taken out) may come to rest on their own
        failsafes (`Commander.resting_places`, flight.safety.clear_landing_shift): zero if clear already; None
        without a filter, with nobody out, or with no clear place within reach (then the landing is vertical, where
        the formation is, and the filter holds back whoever it would bring down onto one)."""
        fm = self.formation
        if fm.leader is None:
            return None
        out = [v.slot for v in self.participants if v is not fm.leader and v not in fm.followers]
        rest = self.commander.resting_places(out, self.st.fleet.t_s) if out else None
        if rest is None or not len(rest[0]):
            return None
        live = [fm.leader.slot] + [f.slot for f in fm.followers if not f.lost]
        spots = self.st.fleet.pos_ned_m[live, :2]
        shift = clear_landing_shift(spots, *rest)
        if shift is None:
            self._event(EventKind.LANDING, f"no landing spot clear of the {len(rest[0])} vehicles out of the formation "
                        "within reach: landing where the formation is")
        elif np.any(shift):
            self._event(EventKind.LANDING, f"landing {shift[0]:+.2f} m north, {shift[1]:+.2f} m east of here: clear of "
                        f"where the {len(rest[0])} vehicles out of the formation may be at rest")
        return shift

    def _land_back(self, v: Vehicle) -> None:
        """A participant heard again in the air, out of the formation: its own LAND mode (once)."""
        if not self.st.tasks.running(v.sysid):
            self._event(EventKind.BACK, f"vehicle {v.sysid} is back, out of the formation: landing it", v.sysid)
            self.st.tasks.start(v.sysid, self._land_by_firmware(v), self.st.fleet.t_s, self.st.wall())

    def _step_wait(self) -> None:
        fleet = self.st.fleet
        n = self.spec.n_vehicles
        live = [v for v in fleet.live() if (self.cfg.sysids is None or v.sysid in self.cfg.sysids)
                and v.system_status not in (mavlink.MAV_STATE_UNINIT, mavlink.MAV_STATE_BOOT)]
        if len(live) >= n:
            try:
                chosen = choose_vehicles(live, n, self.cfg.leader_sysid)
            except SelectionError as e:
                self.fail(str(e))
                return
            self.participants = chosen
            fleet.timesync_sysids = frozenset(v.sysid for v in chosen)  # their clocks: aligned by TIMESYNC
            max_t = self.cfg.max_thrust_n or self.cfg.airframe.max_collective_thrust_n
            for v in chosen:
                self.profiles[v.sysid] = profile_for(v, max_t, self.cfg.airframe.mass_kg)
                self.st.tasks.start(v.sysid, self._setup(v), self.st.fleet.t_s, self.st.wall())
            self._event(EventKind.VEHICLES,
                        "vehicles " + ", ".join(f"{v.sysid} ({self.profiles[v.sysid].name})" for v in chosen))
            for text in self.st.link.setpoint_budget_warnings([v.sysid for v in chosen], self.cfg.control_hz):
                self._event(EventKind.WARNING, f"warning: {text}")
            self._enter(Phase.SETUP)
            return
        if self._phase_timed_out(self.cfg.wait_timeout_s, wall_only=True):
            if not live:
                where = ", ".join(str(ch.spec) for ch in self.st.link.channels)
                self.fail(f"no vehicle heard on {where} within {self.cfg.wait_timeout_s:g} s")
            else:
                self.fail(f"scenario {self.spec.name} needs {n} vehicles, found {len(live)} "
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
                self.fail(tasks.failed[v.sysid])
                return
        if any(tasks.running(v.sysid) for v in self.participants):
            if self._phase_timed_out(self.cfg.setup_timeout_s):
                self.fail(f"{self.phase.value} did not finish within {self.cfg.setup_timeout_s:g} s")
            return
        if next_phase == Phase.ENGAGE:
            if self.cfg.set_gcs_loss_failsafe:
                self._event(EventKind.FAILSAFE, "GCS-loss failsafe set to land: " + ", ".join(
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
            self.fail(f"vehicle {lead.sysid} sends no LOCAL_POSITION_NED")
            return
        self.ground_ned_m = ground
        yaw = float(quat.yaw_of(fleet.q_wxyz[lead.slot])) if np.all(np.isfinite(fleet.q_wxyz[lead.slot])) else 0.0
        spec = self.spec
        if self.cfg.spread_v_max_m_s:
            spec = spec.replace(spread_v_max_m_s=self.cfg.spread_v_max_m_s)
        others = self.participants[1:]
        # where the followers really stand, in the leader's heading frame
        start = ned_to_heading(yaw, np.array([fleet.pos_ned_m[v.slot] - ground for v in others]).reshape(-1, 3))
        start[:, 2] = 0.0
        if not np.all(np.isfinite(start)):
            self.fail("a follower sends no LOCAL_POSITION_NED")
            return
        fitted = fit_plan(spec, ground, yaw, start)
        if fitted.off_pads_m is not None:
            self._event(EventKind.OFF_PADS, f"followers are not on the scenario's pads (up to {fitted.off_pads_m:.1f} "
                        f"m off): spreading from where they stand")
        plan = fitted.plan
        self.obstacles = spec.static_obstacles(ground_ned_m=ground)  # where the path is: about the leader's pad
        self.commander.place_obstacles(spec, self.cfg.airframe, self.obstacles)
        fm = self.formation
        fm.start(plan, lead, [others[i] for i in fitted.order], fleet.t_s + 0.2)
        fleet.set_reference(lead)
        self.t_end_s = plan.t_end_s
        self.phase = Phase.FLY
        self._phase_wall0 = self.st.wall()
        self._phase_t0 = fleet.t_s
        self._event(EventKind.TAKEOFF,
                    f"take-off; leader {lead.sysid}, followers {', '.join(str(v.sysid) for v in fm.followers)}")

    def _start_disarm(self) -> None:
        self._enter(Phase.DISARM)
        up = [v.sysid for v in self.participants if not v.lost and v.sysid not in self.taken_out and self.airborne(v)]
        if up:  # the flight ended early (never a clean completion): they land by their own LAND mode
            self.aborted = True
            self._event(EventKind.WARNING,
                        f"warning: vehicles {', '.join(map(str, up))} still in the air at the end of the flight: "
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
                self.fail(tasks.failed[v.sysid])
                return
        if not any(tasks.running(v.sysid) for v in self.participants):
            self._finish(Phase.DONE)

    # ---- loss and interference -------------------------------------------------------------------
    def _on_lost(self, v: Vehicle) -> None:
        if v not in self.participants:
            return
        self.lost_ever.append(v.sysid)
        self._unrecovered.add(v.sysid)
        self._event(EventKind.LOST, f"vehicle {v.sysid} lost", v.sysid)
        self.st.tasks.cancel(v.sysid)
        if self.phase in (Phase.WAIT, Phase.SETUP, Phase.ENGAGE):
            self.fail(f"vehicle {v.sysid} went silent during {self.phase.value}")
            return
        if self.phase != Phase.FLY:
            return
        self._leave_formation(v, "lost")

    def _leave_formation(self, v: Vehicle, why: str) -> None:
        """A follower is dropped (the others keep their slots); the leader is replaced by the first live
        follower, and the others re-form about it."""
        fm = self.formation
        if fm.drop(v):
            self._event(EventKind.DROPPED, f"follower {v.sysid} dropped from the formation (the others keep their slots)",
                        v.sysid)
            return
        if v is fm.leader:
            new = fm.promote(self.st.fleet, self.mission_time())
            if new is None:
                self._event(EventKind.NO_LEADER, f"leader {why} and no follower left", v.sysid)
                return
            self._event(EventKind.PROMOTED, f"leader {v.sysid} {why}: follower {new.sysid} promoted to leader",
                        new.sysid)
            to_shape = fm.reform_after_promotion(self.st.fleet, self.mission_time(), self.spec)
            if to_shape is not None and to_shape is fm.transition:
                self._event(EventKind.FORMATION, f"formation {self.spec.shape} {self.spec.spacing_m:g} m over "
                            f"{to_shape.duration_s:.1f} s")
            elif to_shape is not None:
                self._event(EventKind.FORMATION, f"the followers keep their places about the new leader: the "
                            f"{self.spec.shape} would take {to_shape.duration_s:.1f} s, ending "
                            f"{to_shape.t0_s + to_shape.duration_s - fm.plan.t_land_start_s:+.1f} s from the landing")

    def _check_interference(self) -> None:
        """Every flying participant against what the GCS commanded (module docstring, gcs.interference)."""
        tm = self.mission_time()
        if self.formation.plan is None or tm > self.t_end_s - self.spec.ground_hold_s:
            return  # on the ground again: disarming (or the firmware's own auto-disarm) is expected
        fm = self.formation  # (a participant out of the formation, dropped or rejoining, is not checked)
        followers = set(fm.followers)
        flying = [v for v in self.participants if v is fm.leader or v in followers]
        self._interference.check(self.st.fleet, flying, self.profiles, self.commander.watch, self.taken_out,
                                 self._take_out, self.airborne)

    def _take_out(self, v: Vehicle, why: str) -> None:
        self.interference.append((self.mission_time(), v.sysid, why))
        self.taken_out[v.sysid] = why
        self._event(EventKind.INTERFERENCE, f"warning: vehicle {v.sysid} interference: {why}: taken out of the formation",
                    v.sysid)
        self._leave_formation(v, "taken out")
        prof = self.profiles[v.sysid]
        if v.armed and prof.in_mode(v, prof.control_mode):  # LAND, re-sent until its HEARTBEAT shows it
            self.st.tasks.start(v.sysid, self._land_by_firmware(v, until_disarmed=False), self.st.fleet.t_s,
                                self.st.wall())
        if self.formation.leader is None and self.phase == Phase.FLY:
            self._event(EventKind.NO_LEADER, "no vehicle left in the formation: the flight ends")
            self._start_disarm()

    # ---- rejoin ----------------------------------------------------------------------------------
    def _rejoin_step(self, v: Vehicle) -> None:
        """A participant dropped from the formation and heard again, disarmed (its process restarted with the
        same sysid, on the ground; it streams nothing until set up): set up, engaged and armed again, then given
        a slot of a new assignment of every follower (`set_formation`), while the mission flies on.  Only with
        REJOIN_MARGIN_S of flight left before the landing, and once (a failed attempt is an event, and the vehicle
        stays idle on the ground).  With signing, only a vehicle with the right key is heard at all (link.signing)."""
        sid = v.sysid
        tasks = self.st.tasks
        if sid in self.rejoining:
            if sid in tasks.failed:
                self.rejoining.discard(sid)
                self.rejoin_failed.add(sid)
                self._event(EventKind.WARNING, f"vehicle {sid} could not rejoin: {tasks.failed[sid]}", sid)
            elif not tasks.running(sid):
                self.rejoining.discard(sid)
                self.rejoined.append(sid)
                self._unrecovered.discard(sid)
                self.formation.rejoin(v)
                self._event(EventKind.REJOIN, f"vehicle {sid} rejoined the formation", sid)
                self.set_formation(self.spec.shape, self.spec.spacing_m)
            return
        plan = self.formation.plan
        if (v.armed or v.system_status in (mavlink.MAV_STATE_UNINIT, mavlink.MAV_STATE_BOOT)  # still booting
                or sid in self.taken_out or sid in self.rejoin_failed or self.formation.leader is None
                or plan is None or tasks.running(sid) or self.mission_time() > plan.t_land_start_s - REJOIN_MARGIN_S):
            return
        max_t = self.cfg.max_thrust_n or self.cfg.airframe.max_collective_thrust_n
        self.profiles[sid] = profile_for(v, max_t, self.cfg.airframe.mass_kg)  # it may have rebooted as another
        self._forget_process(v)
        self.rejoining.add(sid)
        self._event(EventKind.REJOIN, f"vehicle {sid} is back on the ground, disarmed: setting it up to rejoin", sid)

        fleet, t_back = self.st.fleet, self.st.fleet.t_s

        def rejoin():
            yield from self._setup(v)
            yield from self._engage(v)
            # a slot is assigned from where it stands: from a position of the new process, not the dead one's
            yield from self.st.wait_for(lambda: fleet.pos_t_s[v.slot] > t_back, self.cfg.setup_timeout_s,
                                        f"a position of vehicle {sid} since it came back")

        tasks.start(sid, rejoin(), self.st.fleet.t_s, self.st.wall())

    def _forget_process(self, v: Vehicle) -> None:
        """A vehicle restarted: what the ground station kept of the dead process is history, so that nothing
        of it is held against (or credited to) the new one: the commands sent and the attitude and target
        samples judged against them, the consecutive HEARTBEAT departures, the hold point, the latency estimate
        (`Commander.forget`, `InterferenceCheck.forget`), the formation error shown, and the link's sequence
        windows of its streams (the new process counts from 0 again), and its clock mapping (`Fleet.forget_clock`:
        learnt afresh from the next stamp; the fleet would re-learn it only after RESYNC_FRAMES consistent
        stamps, and over Zenoh the rejoin was seen to complete before that, its slot assigned from the dead
        process's last position).  The signing timestamps are not reset (the spec: a restarted sender continues
        its own, and a replay of the dead process's frames stays refused)."""
        sid = v.sysid
        self.commander.forget(sid)
        self.commander.form_err_m.pop(sid, None)
        self._interference.forget(sid)
        self.st.link.forget_streams(sid)
        self.st.fleet.forget_clock(v)

    def set_formation(self, shape: str, spacing_m: float) -> None:
        """Move the followers to a new shape/spacing from where they are (console `formation`)."""
        if self.formation.reform(self.st.fleet, self.mission_time(), shape, spacing_m, self.spec):
            self._event(EventKind.FORMATION,
                        f"formation {shape} {spacing_m:g} m over {self.formation.transition.duration_s:.1f} s")

    # ---- display ---------------------------------------------------------------------------------
    def phase_label(self) -> str:
        return display.phase_label(self)

    def status_line(self) -> str:
        return display.status_line(self)
