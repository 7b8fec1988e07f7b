"""The fleet as the ground station sees it: discovery by HEARTBEAT and the live state of every vehicle.

State lives in fleet arrays of shape (capacity, ...) indexed by a vehicle's slot, so that the controller reads
every vehicle's position, velocity and attitude with one fancy index; `Vehicle` carries the rest (identity,
mode, acks, parameters) and a view of its slot.  Every field has its sample time.

Time.  Every time-stamped message (LOCAL_POSITION_NED, ATTITUDE_QUATERNION, ... time_boot_ms; SERVO_OUTPUT_RAW
time_usec) is in the vehicle's own clock, which runs at the SITL's speedup.  The fleet maps each vehicle's clock
onto one *fleet time* ``t_s`` (0 when the first timestamp arrives, then running with the first vehicle's clock)
by an offset fixed when the vehicle is first heard with a timestamp (vehicles whose
clocks agree within `SAME_CLOCK_TOL_S`, such as those of one swarm-sitl process, share the offset exactly), and
the fleet time is the latest mapped stamp of any live vehicle.  With two clock domains or more, each domain is
asked TIMESYNC at 2 Hz (`timesync_requests`, gcs.timesync), and an independent domain's offset becomes TIMESYNC's
once its estimate and the reference's have converged and disagree with the arrival alignment (docs/gcs.md, Clock
alignment by TIMESYNC).

Space.  Every vehicle reports LOCAL_POSITION_NED about its own origin (its EKF origin, its home: a real
ArduPilot or PX4 instance does, and so does swarm-sitl), so the fleet puts every vehicle into one common NED
frame: the origin is the first HOME_POSITION heard, and each vehicle's local origin sits at its home's
flat-earth offset from it, minus the home's own local coordinates.  `pos_ned_m` is in that common frame;
`local_ned_m` is what the vehicle said.  HOME_POSITION carries lat/lon in 1e-7 degrees, so the offsets are
quantised to about 1.1 cm (MAVLink's own resolution).  Ages, staleness and loss are measured in fleet
time, so the GCS behaves the same at any speedup; a wall-clock backstop (`wall_timeout_s`) catches a fleet in
which nobody sends timestamps any more.

Trust.  No single frame is believed for more than it can prove (every drop is counted in `dropped`, by reason):

* Binding: a vehicle is bound to the source (channel, address) of the HEARTBEAT that discovered it; a frame for
  its sysid from any other source is dropped (`foreign_source`) and reported once per source.  A second source
  that sends vehicle HEARTBEATs of its own (`DUPLICATE_HEARTBEATS` of them, none a copy of a recent one of the
  bound source, `ECHO_HEARTBEATS`) while the bound one is alive is a duplicate sysid: `Vehicle.duplicate` says where, and the mission takes the vehicle out.  The vehicle is re-bound only
  to a vehicle HEARTBEAT from a new source after its bound source has been silent for the loss timeout (it is
  lost); its clock is then learnt afresh.
* Clock: a stamp of a frame from the bound source is dropped if it is behind the vehicle's latest stamp by more
  than `STAMP_BEHIND_S` (`stamp_far`), behind the latest stamp of its own message type (`stamp_backwards`: a
  replayed or reordered frame), or ahead of the latest by more than the wall time since then times the clock's
  rate bound plus `STAMP_AHEAD_SLACK_S` (`stamp_ahead`).  A dropped stamp never moves fleet time, mission time,
  staleness or loss (a dropped frame does not count as hearing the vehicle).  A clock that really jumped (a
  reboot) is re-learnt when only its new stamps arrive, consistently, for `RESYNC_FRAMES` frames and
  `RESYNC_WALL_S` of wall time with none of the old clock in between.
* Content: telemetry with a NaN or infinite number the GCS would use (position, velocity, attitude, rates, a
  home's local position, a parameter's value) is dropped (`nonfinite`), as is an attitude quaternion further
  than `QUAT_NORM_TOL` from unit length (`bad_quaternion`), and a position, speed or body rate no quadrotor has
  or a home outside the globe (`out_of_range`: `MAX_POSITION_M`, `MAX_SPEED_M_S`): none
  reaches the arrays the controller reads, none counts as hearing the vehicle.  Frames the fleet has no use for
  are counted too: the GCS's own sysid (`own_frames`: its broadcasts looped back, or a spoofer), non-vehicle HEARTBEATs
  (`not_a_vehicle`) and frames of an undiscovered sysid (`unknown_sysid`).
* Bounded tables: each vehicle's parameters (`MAX_PARAMS`), acknowledgements (`MAX_ACKS`) and second sources
  (`MAX_OTHER_SOURCES`) are `link.tables.BoundedTable`s; their evictions are in `table_report()`.  Vehicles
  are at most 255 (one per sysid).
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections import Counter, deque
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.timesync import TimesyncEstimator
from link.tables import BoundedTable
from model import geometry
from model import quaternion as quat

NON_VEHICLE_TYPES = frozenset(
    {
        mavlink.MAV_TYPE_GCS,
        mavlink.MAV_TYPE_GIMBAL,
        mavlink.MAV_TYPE_ADSB,
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
        mavlink.MAV_TYPE_ANTENNA_TRACKER,
        mavlink.MAV_TYPE_CAMERA,
        mavlink.MAV_TYPE_SERVO,
    }
)
SAME_CLOCK_TOL_S = 0.0015
CLOCK_TRACK_GAIN = 0.02
RATE_DIFFERENCE_TOL = 0.2
"""Two clocks whose long-window rates (`ClockDomain.rate_long`) differ by less than this fraction of the
reference's are taken for one rate: the offset filter alone follows them, for a rate error the size of the jitter,
integrated, would only add noise; beyond it the drift is predicted (Fleet._stamp).  A domain split off by a late
frame (reordered over a bad link) read 11.5 % in its first 2 s window, which is therefore not used.  The slower
process of a loaded machine ran at 0.6 of the other's (tests/test_zenoh_e2e.py's rejoin)."""
LONG_RATE_WINDOW_S = 2.0
"""Wall seconds of a long rate window: over 40 % loss and 100 +- 20 ms each way a 0.5 s window read one process's
clocks up to 24 % apart, and a drift predicted from it (a freshly split domain's) moved an offset by 77 ms at once:
tests/test_link_impair_flight.py's 40 % flight then no longer finished its set-up in 30 s."""
REFERENCE_SILENT_WALL_S = 0.25
CONTEMPORARY_WALL_S = 0.003
SAME_CLOCK_WINDOW_S = 0.025
DOMAIN_SPLIT_S = 0.1
TIMESYNC_PERIOD_S = 0.5
"""Wall seconds between two TIMESYNC requests to one clock domain (2 Hz per domain, whatever its size)."""
TIMESYNC_GIVE_UP = 5
"""Requests in a row a vehicle leaves unanswered before it is taken for one that does not answer TIMESYNC."""
TIMESYNC_PENDING_WALL_S = 2.0
"""Wall seconds a request waits for its answer (a later one is counted unasked)."""
AIRBORNE_HEIGHT_M = 0.3
"""Higher than this above its home (LOCAL_POSITION_NED), an armed vehicle is in the air (`Fleet.airborne`): the
station's one "on the ground" for everything that asks it (docs/gcs.md, On the ground, says why this height:
the safety filter lets go of a landing vehicle here, and needs the height to do it gently)."""


class ClockDomain:
    """Vehicles whose clocks tick together (one simulator process, or one real vehicle): the offset of
    their clock from fleet time, and the rate at which it runs against the wall clock (the speedup)."""

    def __init__(self, offset_s: float) -> None:
        self.offset_s = offset_s
        self.latest_stamp_s = -math.inf
        self.latest_wall_s = -math.inf
        self.rate = 1.0
        self._anchor: tuple[float, float] | None = None
        self._rated = False
        self.sync: TimesyncEstimator | None = None
        """Its TIMESYNC estimate (gcs.timesync), once the fleet has independent clocks to align."""
        self.sync_next_wall_s = -math.inf
        self.sync_sysid = 0  # the member last asked
        self.timesync_aligned = False
        """Its offset is TIMESYNC's (Fleet._align_by_timesync), no longer the arrival alignment's."""
        self.tracked_wall_s = -math.inf
        """The wall instant of the last correction of its offset against the reference's (Fleet._stamp)."""
        self.rate_long: float | None = None
        """Its rate over the last whole LONG_RATE_WINDOW_S of wall time (None before one): the drift's."""
        self._long_anchor: tuple[float, float] | None = None
        self._long_windows = 0

    def fleet_now_s(self, wall_s: float, max_carry_s: float = math.inf) -> float:
        """Its latest stamp in fleet time, carried on at its rate to the wall instant `wall_s` (over at most
        `max_carry_s` of wall time): where this clock is now, as far as its samples tell."""
        return self.latest_stamp_s - self.offset_s + self.rate * min(wall_s - self.latest_wall_s, max_carry_s)

    def observe(self, stamp_s: float, wall_s: float) -> None:
        self.latest_stamp_s, self.latest_wall_s = stamp_s, wall_s
        if self._long_anchor is None:
            self._long_anchor = (stamp_s, wall_s)
        elif wall_s - self._long_anchor[1] >= LONG_RATE_WINDOW_S:
            if self._long_windows:  # not the first: it starts at the domain's first stamp, a split's outlier
                self.rate_long = (stamp_s - self._long_anchor[0]) / (wall_s - self._long_anchor[1])
            self._long_windows += 1
            self._long_anchor = (stamp_s, wall_s)
        if self._anchor is None:
            self._anchor = (stamp_s, wall_s)
            return
        s0, w0 = self._anchor
        if wall_s - w0 >= 0.5:
            r = (stamp_s - s0) / (wall_s - w0)
            self.rate = r if not self._rated else 0.7 * self.rate + 0.3 * r
            self._rated = True
            self._anchor = (stamp_s, wall_s)
STAMP_BEHIND_S = 0.25
"""A stamp this far (vehicle seconds) behind the vehicle's latest is far from its recent stamps."""
STAMP_AHEAD_SLACK_S = 0.1
"""Vehicle seconds a stamp may run ahead of what the wall clock allows since the latest (frames of one sender
that were queued together arrive together: one telemetry step each, a few after losses)."""
MAX_CLOCK_RATE = 50.0
"""The rate bound (vehicle seconds per wall second) before a clock's rate is measured (0.5 s after its first
stamp); then 1.5 x the measured rate + 0.5."""
RESYNC_FRAMES = 10
RESYNC_WALL_S = 0.5
DUPLICATE_HEARTBEATS = 2
"""Vehicle HEARTBEATs from a second source that make it a duplicate sysid (one frame is only a warning)."""
MAX_OTHER_SOURCES = 16
"""Second sources remembered per vehicle (the least recently heard evicted)."""
MAX_PARAMS = 4096
"""Parameters remembered per vehicle (ArduCopter has about 1,300)."""
MAX_ACKS = 256
"""Commands whose last acknowledgement is remembered per vehicle."""
QUAT_NORM_TOL = 1e-3
"""A reported attitude quaternion is unit to this (ArduPilot's is_unit_length for attitude targets)."""
MAX_POSITION_M = 1e6
"""A local position further than this from its origin is no quadrotor's (a flat-earth frame means nothing there)."""
MAX_SPEED_M_S = 1e3
"""A velocity or a body rate (rad/s) above this is no quadrotor's."""
ECHO_HEARTBEATS = 32
"""A HEARTBEAT from another source that repeats, byte for byte, one of the bound source's last this many is an
echo or a replay (a looped link, a forwarder), not a second vehicle: dropped, but no duplicate."""


@dataclasses.dataclass
class Ack:
    result: int
    t_s: float  # fleet time of receipt
    seq: int  # receipt counter, to tell a fresh ack from an old one


@dataclasses.dataclass
class ParamEcho:
    value: float
    param_type: int
    seq: int


@dataclasses.dataclass(eq=False)  # identity: vehicles are compared and hashed by object
class Vehicle:
    sysid: int
    compid: int
    slot: int
    autopilot: int
    mav_type: int
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    armed: bool = False
    heartbeats: int = 0
    last_seen_t_s: float = -math.inf  # fleet time of the last frame of any kind
    last_seen_wall_s: float = -math.inf
    domain: "ClockDomain | None" = None
    last_vehicle_stamp_s: float = -math.inf
    last_stamp_wall_s: float = -math.inf  # wall time when last_vehicle_stamp_s arrived
    last_accept_wall_s: float = -math.inf  # wall time of the latest stamp accepted
    type_stamps: dict[int, float] = dataclasses.field(default_factory=dict)  # msg id -> latest stamp, s
    clock_candidate: list | None = None  # [first wall, latest stamp, latest wall, frames] of rejected stamps
    source: tuple | None = None  # (channel index, address) it is bound to
    other_sources: BoundedTable = dataclasses.field(  # source -> vehicle HEARTBEATs from it
        default_factory=lambda: BoundedTable(MAX_OTHER_SOURCES))
    second_sources: int = 0  # second sources heard (each reported while at most MAX_OTHER_SOURCES)
    duplicate: str | None = None  # a second live source of this sysid, described
    recent_heartbeats: deque = dataclasses.field(default_factory=lambda: deque(maxlen=ECHO_HEARTBEATS))
    lost: bool = False
    landed_state: int = mavlink.MAV_LANDED_STATE_UNDEFINED
    battery_v: float = math.nan
    battery_remaining_pct: float = math.nan
    acks: BoundedTable = dataclasses.field(default_factory=lambda: BoundedTable(MAX_ACKS))  # command -> Ack
    params: BoundedTable = dataclasses.field(default_factory=lambda: BoundedTable(MAX_PARAMS))  # name -> echo
    statustext: deque = dataclasses.field(default_factory=lambda: deque(maxlen=20))
    frames: int = 0
    home_lla: tuple[float, float, float] | None = None  # deg, deg, m AMSL (HOME_POSITION)
    timesync_unanswered: int = 0  # TIMESYNC requests sent to it since its last answer
    timesync_deaf: bool = False  # it left TIMESYNC_GIVE_UP requests in a row unanswered: not asked again

    @property
    def clock_offset_s(self) -> float | None:
        """Vehicle clock - fleet time (s), None before its first timestamp."""
        return None if self.domain is None else self.domain.offset_s

    @property
    def is_px4(self) -> bool:
        return self.autopilot == mavlink.MAV_AUTOPILOT_PX4

    @property
    def is_ardupilot(self) -> bool:
        return self.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA


class Fleet:
    """Discovery and state of every vehicle; `handle(msg)` for each decoded message, then `take_fresh()`."""

    def __init__(
        self,
        *,
        gcs_sysid: int = 255,
        lost_timeout_s: float = 1.5,
        wall_timeout_s: float = 5.0,
        wall_clock: Callable[[], float] = time.monotonic,
        capacity: int = 8,
    ) -> None:
        self.gcs_sysid = gcs_sysid
        self.lost_timeout_s = lost_timeout_s
        self.wall_timeout_s = wall_timeout_s
        self._wall = wall_clock
        self.vehicles: dict[int, Vehicle] = {}
        self.by_slot: list[Vehicle] = []
        self.t_s = 0.0  # fleet time
        self._has_time = False
        self._ack_seq = 0
        self._fresh: list[int] = []
        self._reference: ClockDomain | None = None
        self.reference_lla: tuple[float, float, float] | None = None  # common frame origin, deg, deg, m
        self.dropped: Counter[str] = Counter()
        self.own_frames = 0
        """Frames with the GCS's own sysid (its own broadcasts looped back, or a spoofer): never used."""
        self.events: deque[str] = deque(maxlen=200)
        self._link_lost: list[Vehicle] = []
        self.warnings: list[str] = []  # trust events (second sources, clock re-synchronisations), all kept
        self._ts_pending: dict[tuple[int, int], tuple[float, ClockDomain]] = {}  # (sysid, ts1) -> sent, domain
        self.timesync_sent = 0
        self.timesync_sysids: frozenset[int] = frozenset()
        self.timesync_align = False
        """Whether a domain's offset may become TIMESYNC's (`_align_by_timesync`).  Off: TIMESYNC is asked,
        estimated and reported (`clock_report`, metrics.json's clock_domains), and the arrival alignment stays in
        force.  With it on, one vehicle on a 115200-baud serial radio beside two on UDP missed its formation
        figures in 2 of 4 flights (never settled), 0 of 3 without TIMESYNC (75b8fcc^), and a Zenoh rejoin flight
        failed to land one vehicle in 1 of 2: not understood yet (a radio's queued downlink makes the round trip
        asymmetric, which TIMESYNC's offset assumes it is not), so it stays off outside the tests of it."""
        """The vehicles whose clocks are aligned by TIMESYNC: the ones the GCS flies (gcs.mission sets them)."""
        self.timesync_results: Counter[str] = Counter()
        """TIMESYNC answers by what became of them (gcs.timesync's results, and `unasked`: no request of ours)."""
        self.airborne_height_m = AIRBORNE_HEIGHT_M
        self._alloc(capacity)

    # ---- storage ---------------------------------------------------------------------------------
    def _alloc(self, cap: int) -> None:
        def grow(name: str, shape: tuple, fill: float) -> None:
            new = np.full((cap,) + shape, fill)
            old = getattr(self, name, None)
            if old is not None:
                new[: len(old)] = old
            setattr(self, name, new)

        grow("pos_ned_m", (3,), math.nan)
        grow("local_ned_m", (3,), math.nan)
        grow("origin_ned_m", (3,), 0.0)
        grow("home_known", (), 0.0)
        grow("vel_ned_m_s", (3,), math.nan)
        grow("pos_t_s", (), -math.inf)
        grow("q_wxyz", (4,), math.nan)
        grow("omega_frd_rad_s", (3,), math.nan)
        grow("att_t_s", (), -math.inf)
        grow("target_q_wxyz", (4,), math.nan)  # ATTITUDE_TARGET: the attitude the vehicle is asked to fly
        grow("target_t_s", (), -math.inf)
        grow("pwm_us", (8,), math.nan)
        grow("pwm_t_s", (), -math.inf)
        self.capacity = cap

    def __len__(self) -> int:
        return len(self.vehicles)

    @property
    def ignored(self) -> int:
        """Frames the fleet has no use for: non-vehicle HEARTBEATs and frames of an undiscovered sysid."""
        return self.dropped["not_a_vehicle"] + self.dropped["unknown_sysid"]

    def table_report(self) -> dict[str, dict[str, int]]:
        """The per-vehicle tables summed over the fleet: entries, limit per vehicle, evictions."""
        out = {}
        for name, limit in (("params", MAX_PARAMS), ("acks", MAX_ACKS), ("other_sources", MAX_OTHER_SOURCES)):
            tables = [getattr(v, name) for v in self.by_slot]
            out[name] = {"size": sum(map(len, tables)), "limit": limit, "evicted": sum(t.evicted for t in tables)}
        out["vehicles"] = {"size": len(self.vehicles), "limit": 255, "evicted": 0}
        return out

    def live(self) -> list[Vehicle]:
        return [v for v in self.by_slot if not v.lost]

    # ---- time ------------------------------------------------------------------------------------
    def _warn(self, text: str) -> None:
        self.events.append(text)
        self.warnings.append(text)

    def _rate_bound(self, v: Vehicle) -> float:
        d = v.domain
        return 1.5 * d.rate + 0.5 if d is not None and d._rated else MAX_CLOCK_RATE

    def _admit(self, v: Vehicle, mid: int, vehicle_t_s: float) -> bool:
        """The clock check (module docstring): False, counted, for a stamp the vehicle's clock cannot have
        given; a consistent run of rejected stamps with no accepted one among them re-learns the clock."""
        last = v.last_vehicle_stamp_s
        if last == -math.inf:
            return True
        wall = self._wall()
        rate = self._rate_bound(v)
        if vehicle_t_s < last - STAMP_BEHIND_S:
            reason = "stamp_far"
        elif vehicle_t_s < v.type_stamps.get(mid, -math.inf):
            reason = "stamp_backwards"
        elif vehicle_t_s > last + rate * max(0.0, wall - v.last_stamp_wall_s) + STAMP_AHEAD_SLACK_S:
            reason = "stamp_ahead"
        else:
            return True
        self.dropped[reason] += 1
        c = v.clock_candidate
        if (c is None or v.last_accept_wall_s > c[0] or vehicle_t_s < c[1]
                or vehicle_t_s > c[1] + rate * max(0.0, wall - c[2]) + STAMP_AHEAD_SLACK_S):
            v.clock_candidate = [wall, vehicle_t_s, wall, 1]
            return False
        c[1], c[2], c[3] = vehicle_t_s, wall, c[3] + 1
        if c[3] < RESYNC_FRAMES or wall - c[0] < RESYNC_WALL_S:
            return False
        self._warn(f"vehicle {v.sysid}: clock jumped {vehicle_t_s - last:+.3f} s and kept to it (reboot?): "
                   f"re-synchronised")
        self._forget_clock(v)
        return True

    def forget_clock(self, v: Vehicle) -> None:
        """A vehicle restarted (rejoin, gcs.mission): its clock is learnt afresh from its next stamp."""
        self._forget_clock(v)

    def _forget_clock(self, v: Vehicle) -> None:
        v.domain = None
        v.last_vehicle_stamp_s = v.last_stamp_wall_s = -math.inf
        v.type_stamps.clear()
        v.clock_candidate = None
        v.timesync_unanswered, v.timesync_deaf = 0, False

    def _stamp(self, v: Vehicle, vehicle_t_s: float, mid: int) -> float | None:
        """Map a vehicle-clock stamp to fleet time (and advance the fleet time); None for a stamp dropped by
        the clock check."""
        if not self._admit(v, mid, vehicle_t_s):
            return None
        d = v.domain
        if d is None:
            d = v.domain = self._domain_for(v, vehicle_t_s)
        wall = self._wall()
        v.last_accept_wall_s = wall
        if vehicle_t_s > v.type_stamps.get(mid, -math.inf):
            v.type_stamps[mid] = vehicle_t_s
        if vehicle_t_s > v.last_vehicle_stamp_s:
            v.last_stamp_wall_s = wall
        if (vehicle_t_s > v.last_vehicle_stamp_s and d.latest_stamp_s > -math.inf
                and abs(vehicle_t_s - d.latest_stamp_s) > DOMAIN_SPLIT_S
                and wall - d.latest_wall_s <= CONTEMPORARY_WALL_S
                and sum(1 for o in self.by_slot if o.domain is d) > 1):
            # not the same clock after all (two simulator processes whose clocks once agreed): split it off
            self.events.append(f"vehicle {v.sysid}: clock left its domain by {vehicle_t_s - d.latest_stamp_s:+.3f} s")
            r = self._reference
            now_ref = r.fleet_now_s(wall)
            d = v.domain = ClockDomain(vehicle_t_s - now_ref)
        v.last_vehicle_stamp_s = max(v.last_vehicle_stamp_s, vehicle_t_s)
        if self._reference is not None and wall - self._reference.latest_wall_s > REFERENCE_SILENT_WALL_S:
            self._reference = d  # the reference clock went silent (its process died): this one leads now
        if vehicle_t_s > d.latest_stamp_s:
            r = self._reference
            if (self.timesync_align and d is not r and r is not None and self._synced(d, r)
                    and self._align_by_timesync(v, d, r, wall)):
                pass
            elif (d is not r and r is not None and d.latest_stamp_s > -math.inf
                    and wall - r.latest_wall_s <= CONTEMPORARY_WALL_S):
                # track an independent clock's drift against the reference (speedups of two SITL processes
                # differ under load), from samples that arrived together with the reference's latest
                now_ref = r.fleet_now_s(wall)
                drift = (d.rate_long - r.rate_long) if d.rate_long and r.rate_long else 0.0
                if d.tracked_wall_s > -math.inf and drift and abs(drift) > RATE_DIFFERENCE_TOL * r.rate_long:
                    # the drift since the last correction, at the two clocks' long-window rates: a clock that
                    # runs at another rate for good (a slower process on a loaded machine) is followed without
                    # the lag of the filter alone (its drift over the filter's time constant, about a second)
                    d.offset_s += drift * (wall - d.tracked_wall_s)
                d.offset_s += CLOCK_TRACK_GAIN * ((vehicle_t_s - now_ref) - d.offset_s)
                d.tracked_wall_s = wall
            d.observe(vehicle_t_s, wall)
        t = vehicle_t_s - d.offset_s
        if not self._has_time:
            # the fleet clock starts: what was heard before it (heartbeats only) was heard "now"
            self._has_time = True
            self.t_s = t
            for other in self.by_slot:
                other.last_seen_t_s = t
        elif t > self.t_s and (d is self._reference or self._reference is None):
            # the fleet time is the reference clock's (the leader's: `set_reference`): a faster process's
            # samples, mapped into it, may lie ahead of it, but never drag it on, or every vehicle of a slower
            # process (a loaded machine; the leader's own) would read as stale against the commander's
            # cross-domain bound and be sent nothing (a PX4 leader then holds: tests/test_zenoh_e2e.py's rejoin)
            self.t_s = t
        return t

    @staticmethod
    def _synced(d: ClockDomain, r: ClockDomain) -> bool:
        return d.sync is not None and r.sync is not None and d.sync.converged and r.sync.converged

    def _align_by_timesync(self, v: Vehicle, d: ClockDomain, r: ClockDomain, wall: float) -> bool:
        """d's offset from the two TIMESYNC estimates at this instant, once they show the arrival alignment wrong
        by more than their own uncertainty (`timesync_tolerance_s`); from then on for good.  False (the arrival
        alignment stays) while they agree with it: the vehicles of one process whose streams started a tick
        apart, which the arrival heuristic maps exactly."""
        ts_offset_s = r.offset_s + d.sync.vehicle_time_s(wall) - r.sync.vehicle_time_s(wall)
        if not d.timesync_aligned:
            if abs(ts_offset_s - d.offset_s) <= timesync_tolerance_s(d, r):
                return False
            d.timesync_aligned = True
            self.events.append(f"vehicle {v.sysid}: clock aligned by TIMESYNC (the arrival alignment was "
                               f"{(d.offset_s - ts_offset_s) * 1e3:+.1f} ms off)")
        d.offset_s = ts_offset_s
        return True

    # ---- TIMESYNC --------------------------------------------------------------------------------
    def timesync_requests(self) -> list[tuple[int, int]]:
        """The TIMESYNC requests due now, as (sysid, ts1 in ns of the wall clock): one per clock domain every
        TIMESYNC_PERIOD_S, to a member that answers, and only while the live vehicles have two clocks or more
        (one clock needs no alignment: the vehicles of one process are mapped exactly, and send nothing more).
        Only the vehicles of `timesync_sysids` (the mission's) are counted and asked, not every sysid a frame names:
        a spoofer's phantoms make no TIMESYNC traffic."""
        wall = self._wall()
        domains: dict[int, ClockDomain] = {}
        for v in self.by_slot:
            if not v.lost and v.domain is not None and v.sysid in self.timesync_sysids:
                domains.setdefault(id(v.domain), v.domain)
        if len(domains) < 2:
            return []
        if self._ts_pending:
            self._ts_pending = {k: p for k, p in self._ts_pending.items() if wall - p[0] <= TIMESYNC_PENDING_WALL_S}
        out = []
        for d in domains.values():
            if wall < d.sync_next_wall_s:
                continue
            v = self._timesync_member(d)
            if v is None:
                continue
            d.sync_next_wall_s = wall + TIMESYNC_PERIOD_S
            if d.sync is None:
                d.sync = TimesyncEstimator()
            ts1 = int(wall * 1e9)
            self._ts_pending[(v.sysid, ts1)] = (wall, d)
            v.timesync_unanswered += 1
            d.sync_sysid = v.sysid
            self.timesync_sent += 1
            out.append((v.sysid, ts1))
        return out

    def _timesync_member(self, d: ClockDomain) -> Vehicle | None:
        """The member of d to ask: the one asked last while it answers, else the first live one not deaf."""
        last = self.vehicles.get(d.sync_sysid)
        for v in ([last] if last is not None else []) + self.by_slot:
            if v.domain is not d or v.lost or v.timesync_deaf or v.sysid not in self.timesync_sysids:
                continue
            if v.timesync_unanswered < TIMESYNC_GIVE_UP:
                return v
            v.timesync_deaf = True
            self.events.append(f"vehicle {v.sysid}: no TIMESYNC answer to {TIMESYNC_GIVE_UP} requests: its clock "
                               "stays aligned by arrival")
        return None

    def _timesync_answer(self, v: Vehicle, m: mavlink.MAVLink_message) -> None:
        p = self._ts_pending.pop((v.sysid, m.ts1), None)
        if p is None or p[1] is not v.domain:
            self.timesync_results["unasked"] += 1  # another's request, a late or a forged answer: not used
            return
        v.timesync_unanswered = 0
        d = p[1]
        result = d.sync.observe(p[0], m.tc1 * 1e-9, self._wall())
        self.timesync_results[result] += 1
        if result == "jump":
            self.events.append(f"vehicle {v.sysid}: TIMESYNC: its clock jumped, the estimate restarts")

    def clock_report(self) -> list[dict]:
        """Every clock domain of the live and lost vehicles: members, how it is aligned (the reference, by
        TIMESYNC or by arrival), its offset and its TIMESYNC figures (gcs.timesync.quality); empty while no
        TIMESYNC was sent (one clock)."""
        if not self.timesync_sent:
            return []
        domains: dict[int, tuple[ClockDomain, list[int]]] = {}
        for v in self.by_slot:
            if v.domain is not None:
                domains.setdefault(id(v.domain), (v.domain, []))[1].append(v.sysid)
        r = self._reference
        out = []
        for d, sysids in domains.values():
            how = "reference" if d is r else ("timesync" if d.timesync_aligned else "arrival")
            row = {"vehicles": sysids, "aligned_by": how, "offset_s": d.offset_s, "rate": d.rate,
                   "timesync": d.sync.quality() if d.sync is not None else None,
                   "timesync_deaf": [s for s in sysids if self.vehicles[s].timesync_deaf]}
            if d is not r and r is not None and self._synced(d, r):
                w = self._wall()
                row["timesync_offset_s"] = r.offset_s + d.sync.vehicle_time_s(w) - r.sync.vehicle_time_s(w)
                row["timesync_tolerance_s"] = timesync_tolerance_s(d, r)
            out.append(row)
        return out

    def now_s(self) -> float:
        """The fleet time now: `t_s`, or, where the reference clock's samples stopped coming (lost on the way; the
        fleet time advances with its samples only: `_stamp`), its latest carried on at its rate to this wall
        instant."""
        r = self._reference
        if r is None or r.latest_stamp_s == -math.inf:
            return self.t_s
        return max(self.t_s, r.fleet_now_s(self._wall()))

    def speedup(self) -> float:
        """The vehicles' seconds per wall second: the reference clock's measured rate (1 before it is)."""
        r = self._reference
        return r.rate if r is not None else 1.0

    def _domain_for(self, v: Vehicle, vehicle_t_s: float) -> "ClockDomain":
        for other in self.by_slot:
            if other is v or other.domain is None or other.lost:
                continue
            # the same simulator: the other's latest stamp reads the same (to the ms), or, arrived together with
            # this one, within a telemetry period (streams of one process started at different ticks).  Two
            # independent clocks that happen to agree that closely are joined at no worse an error than
            # arrival alignment would give.
            dt = abs(vehicle_t_s - other.last_vehicle_stamp_s)
            if dt < SAME_CLOCK_TOL_S or (dt <= SAME_CLOCK_WINDOW_S
                                         and self._wall() - other.domain.latest_wall_s <= CONTEMPORARY_WALL_S):
                return other.domain
        if self._reference is None or all(o.lost or o.domain is not self._reference for o in self.by_slot
                                          if o is not v):
            # the first clock heard (or the only one left) is the fleet clock, continuing from now
            d = ClockDomain(vehicle_t_s - self.t_s)
            self._reference = d
            return d
        # an independent clock: aligned on arrival, then tracked (`_stamp`)
        r = self._reference
        now_ref = r.fleet_now_s(self._wall(), 0.1)
        return ClockDomain(vehicle_t_s - now_ref)

    # ---- message handling ------------------------------------------------------------------------
    def handle(self, m: mavlink.MAVLink_message, source: tuple | None = None) -> Vehicle | None:
        """Update the fleet from one decoded frame that came from `source` (channel index, address; None: a
        trusted caller); the vehicle it was accepted for, or None (ignored or dropped)."""
        src = m.get_srcSystem()
        if src == self.gcs_sysid:
            self.own_frames += 1
            return None
        mid = m.get_msgId()
        v = self.vehicles.get(src)
        vehicle_hb = (mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT and m.type not in NON_VEHICLE_TYPES
                      and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID
                      and m.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1)
        if v is not None and source is not None and v.source is not None and source != v.source:
            if not (v.lost and vehicle_hb):
                self._foreign(v, source, vehicle_hb and bytes(m.get_msgbuf()) not in v.recent_heartbeats)
                return None
            self._warn(f"vehicle {v.sysid}: re-bound to {source_name(source)} (its bound source "
                       f"{source_name(v.source)} fell silent)")
            v.source = source
            v.other_sources.pop(source, None)
            v.duplicate = None
            self._forget_clock(v)
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            if m.type in NON_VEHICLE_TYPES or m.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                self.dropped["not_a_vehicle"] += 1
                return None
            if m.get_srcComponent() != mavlink.MAV_COMP_ID_AUTOPILOT1 and v is not None:
                return v
            if v is None:
                v = self._add(src, m.get_srcComponent(), m.autopilot, m.type)
                v.source = source
            v.recent_heartbeats.append(bytes(m.get_msgbuf()))
            v.base_mode = m.base_mode
            v.custom_mode = m.custom_mode
            v.system_status = m.system_status
            v.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            v.autopilot = m.autopilot
            v.heartbeats += 1
            self._seen(v)
            return v
        if v is None:
            self.dropped["unknown_sysid"] += 1
            return None
        bad = _content_fault(m, mid)
        if bad is not None:
            self.dropped[bad] += 1
            return None
        s = v.slot
        if mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            t = self._stamp(v, m.time_boot_ms * 1e-3, mid)
            if t is None:
                return None
            if t > self.pos_t_s[s]:
                self.local_ned_m[s] = (m.x, m.y, m.z)
                self.pos_ned_m[s] = self.local_ned_m[s] + self.origin_ned_m[s]
                self.vel_ned_m_s[s] = (m.vx, m.vy, m.vz)
                self.pos_t_s[s] = t
                self._fresh.append(s)
        elif mid == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            t = self._stamp(v, m.time_boot_ms * 1e-3, mid)
            if t is None:
                return None
            if t >= self.att_t_s[s]:
                self.q_wxyz[s] = (m.q1, m.q2, m.q3, m.q4)
                self.omega_frd_rad_s[s] = (m.rollspeed, m.pitchspeed, m.yawspeed)
                self.att_t_s[s] = t
        elif mid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            t = self._stamp(v, m.time_boot_ms * 1e-3, mid)
            if t is None:
                return None
            if t > self.att_t_s[s] + 1e-9:  # only when no ATTITUDE_QUATERNION of this instant
                self.q_wxyz[s] = quat.from_euler(m.roll, m.pitch, m.yaw)
                self.omega_frd_rad_s[s] = (m.rollspeed, m.pitchspeed, m.yawspeed)
                self.att_t_s[s] = t
        elif mid == mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            if m.port == 0:
                t = self._stamp(v, m.time_usec * 1e-6, mid)
                if t is None:
                    return None
                self.pwm_us[s] = (m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw,
                                  m.servo5_raw, m.servo6_raw, m.servo7_raw, m.servo8_raw)
                self.pwm_t_s[s] = t
        elif mid == mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET:
            t = self._stamp(v, m.time_boot_ms * 1e-3, mid)
            if t is None:
                return None
            if t >= self.target_t_s[s]:
                self.target_q_wxyz[s] = m.q
                self.target_t_s[s] = t
        elif mid == mavlink.MAVLINK_MSG_ID_TIMESYNC:
            if m.tc1 != 0:  # an answer (a request, tc1 = 0, is not answered: the GCS aligns, it is not aligned)
                self._timesync_answer(v, m)
        elif mid in (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME):
            if self._stamp(v, m.time_boot_ms * 1e-3, mid) is None:
                return None
        elif mid == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            lat, lon, alt = m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3
            v.home_lla = (lat, lon, alt)
            if self.reference_lla is None:
                self.reference_lla = (lat, lon, alt)
            home = self.lla_to_ned(lat, lon, alt)
            self.origin_ned_m[s] = home - np.array([m.x, m.y, m.z])
            self.home_known[s] = 1.0
            if np.all(np.isfinite(self.local_ned_m[s])):
                self.pos_ned_m[s] = self.local_ned_m[s] + self.origin_ned_m[s]
        elif mid == mavlink.MAVLINK_MSG_ID_COMMAND_ACK:
            self._ack_seq += 1
            v.acks[m.command] = Ack(m.result, self.t_s, self._ack_seq)
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_VALUE:
            self._ack_seq += 1
            name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else m.param_id
            v.params[name] = ParamEcho(float(m.param_value), m.param_type, self._ack_seq)
        elif mid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            if m.voltage_battery != 65535:
                v.battery_v = m.voltage_battery * 1e-3
            if m.battery_remaining >= 0:
                v.battery_remaining_pct = float(m.battery_remaining)
        elif mid == mavlink.MAVLINK_MSG_ID_BATTERY_STATUS:
            if m.battery_remaining >= 0:
                v.battery_remaining_pct = float(m.battery_remaining)
        elif mid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            v.landed_state = m.landed_state
        elif mid == mavlink.MAVLINK_MSG_ID_STATUSTEXT:
            text = m.text.rstrip("\x00") if isinstance(m.text, str) else str(m.text)
            v.statustext.append(text)
            self.events.append(f"vehicle {v.sysid}: {text}")
        self._seen(v)
        return v

    def _foreign(self, v: Vehicle, source: tuple, vehicle_hb: bool) -> None:
        """A frame for v's sysid from a source it is not bound to: dropped; the first from a source is a
        warning, DUPLICATE_HEARTBEATS vehicle HEARTBEATs from it while v is alive make v a duplicate."""
        self.dropped["foreign_source"] += 1
        n = v.other_sources.get(source)
        if n is None:
            n = 0
            v.second_sources += 1
            if v.second_sources <= MAX_OTHER_SOURCES:
                self._warn(f"vehicle {v.sysid}: warning: frames for it from a second source {source_name(source)} "
                           f"(bound to {source_name(v.source)}) are dropped")
            elif v.second_sources == MAX_OTHER_SOURCES + 1:
                self._warn(f"vehicle {v.sysid}: warning: more than {MAX_OTHER_SOURCES} second sources (a flood?): "
                           "their frames are dropped and counted, no longer reported one by one")
        n += vehicle_hb
        v.other_sources[source] = n
        if n >= DUPLICATE_HEARTBEATS and v.duplicate is None and not v.lost:
            v.duplicate = f"two sources for sysid {v.sysid}: {source_name(v.source)} and {source_name(source)}"
            self._warn(f"vehicle {v.sysid}: DUPLICATE SYSID: {v.duplicate}")

    def _seen(self, v: Vehicle) -> None:
        v.frames += 1
        v.last_seen_t_s = self.t_s
        v.last_seen_wall_s = self._wall()
        if v.lost:
            v.lost = False
            self.events.append(f"vehicle {v.sysid}: heard again")

    def _add(self, sysid: int, compid: int, autopilot: int, mav_type: int) -> Vehicle:
        slot = len(self.by_slot)
        if slot >= self.capacity:
            self._alloc(2 * self.capacity)
        v = Vehicle(sysid, compid, slot, autopilot, mav_type)
        self.vehicles[sysid] = v
        self.by_slot.append(v)
        self.events.append(f"vehicle {sysid}: discovered ({autopilot_name(autopilot)}, type {mav_type})")
        return v

    def lla_to_ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        """Flat-earth NED (m) of a geodetic point from the fleet's reference (the first home heard)."""
        return geometry.lla_to_ned(lat_deg, lon_deg, alt_m, self.reference_lla)

    def take_fresh(self) -> list[int]:
        """Slots whose position arrived since the last call (each once, oldest first)."""
        if not self._fresh:
            return []
        out = list(dict.fromkeys(self._fresh))
        self._fresh.clear()
        return out

    # ---- ages and loss ---------------------------------------------------------------------------
    def check_lost(self) -> list[Vehicle]:
        """Declare lost every vehicle silent for lost_timeout_s of fleet time (or wall_timeout_s of wall
        time); returns the newly lost."""
        now_wall = self._wall()
        newly, self._link_lost = self._link_lost, []
        for v in self.by_slot:
            if v.lost:
                continue
            if (self.t_s - v.last_seen_t_s > self.lost_timeout_s
                    or now_wall - v.last_seen_wall_s > self.wall_timeout_s):
                v.lost = True
                newly.append(v)
                self.events.append(f"vehicle {v.sysid}: LOST (silent {self.t_s - v.last_seen_t_s:.1f} s)")
        return newly

    def mark_lost(self, sysid: int, why: str) -> None:
        """Declare a vehicle lost now on its link's word (its Zenoh liveliness token went); `check_lost`
        returns it with the silent ones.  A frame heard later brings it back, as for a silent vehicle."""
        v = self.vehicles.get(sysid)
        if v is not None and not v.lost:
            v.lost = True
            self._link_lost.append(v)
            self.events.append(f"vehicle {v.sysid}: LOST ({why})")

    def set_reference(self, v: Vehicle) -> None:
        """Make v's clock the reference (its offset stops being adjusted): the mission runs on the leader's
        clock, so the leader's reference trajectory is sampled at its own, unjittered times."""
        if v.domain is not None:
            self._reference = v.domain

    def own_age_s(self, v: Vehicle) -> float:
        """How far the vehicle's latest position lags the latest stamp of its own clock domain (the GCS's
        backlog on it), s; independent of how other domains are aligned."""
        d = v.domain
        if d is None:
            return math.inf
        return (d.latest_stamp_s - d.offset_s) - float(self.pos_t_s[v.slot])

    def position_age_s(self, slots) -> np.ndarray:
        return self.t_s - self.pos_t_s[slots]

    def airborne(self, slots) -> np.ndarray:
        """(K,) bool, the vehicles in `slots` in the air: armed and higher than `airborne_height_m` above their home
        (or, with no position, armed and not reported on the ground by EXTENDED_SYS_STATE).  The one predicate of
        the station: the commander never gives a vehicle in the air zero or idle thrust, nor disarms it; the
        safety filter never tilts one that is not (`SafetyScene.grounded`); the interference check judges the
        attitude only of one that is."""
        slots = np.asarray(slots, dtype=int).reshape(-1)
        vs = [self.by_slot[s] for s in slots]
        armed = np.fromiter((v.armed for v in vs), bool, len(vs))
        reported = np.fromiter((v.landed_state != mavlink.MAV_LANDED_STATE_ON_GROUND for v in vs), bool, len(vs))
        h = -self.local_ned_m[slots, 2]
        return armed & np.where(np.isfinite(h), h > self.airborne_height_m, reported)

    def is_airborne(self, v: Vehicle) -> bool:
        """`airborne` of one vehicle (the same predicate in scalars: it is asked once per vehicle per turn)."""
        if not v.armed:
            return False
        h = -float(self.local_ned_m[v.slot, 2])
        return h > self.airborne_height_m if math.isfinite(h) else v.landed_state != mavlink.MAV_LANDED_STATE_ON_GROUND


_FINITE_FIELDS = {
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: ("x", "y", "z", "vx", "vy", "vz"),
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: ("rollspeed", "pitchspeed", "yawspeed"),
    mavlink.MAVLINK_MSG_ID_ATTITUDE: ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"),
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: ("x", "y", "z"),
    mavlink.MAVLINK_MSG_ID_PARAM_VALUE: ("param_value",),
}


_RATES = tuple((n, MAX_SPEED_M_S) for n in ("rollspeed", "pitchspeed", "yawspeed"))
_BOUNDS = {
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: tuple((n, MAX_POSITION_M) for n in ("x", "y", "z"))
    + tuple((n, MAX_SPEED_M_S) for n in ("vx", "vy", "vz")),
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: _RATES,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: _RATES,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: tuple((n, MAX_POSITION_M) for n in ("x", "y", "z")),
}


def _content_fault(m: mavlink.MAVLink_message, mid: int) -> str | None:
    """Why a decoded frame's content cannot be believed (module docstring, Content), or None."""
    names = _FINITE_FIELDS.get(mid)
    if names is not None and not all(math.isfinite(getattr(m, n)) for n in names):
        return "nonfinite"
    bounds = _BOUNDS.get(mid)
    if bounds is not None and not all(abs(getattr(m, n)) <= b for n, b in bounds):
        return "out_of_range"
    if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
        return _quaternion_fault((m.q1, m.q2, m.q3, m.q4))
    if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET:
        return _quaternion_fault(m.q)
    if mid == mavlink.MAVLINK_MSG_ID_HOME_POSITION and not (abs(m.latitude) <= 900_000_000
                                                            and abs(m.longitude) <= 1_800_000_000):
        return "out_of_range"
    return None


def _quaternion_fault(q) -> str | None:
    if not all(math.isfinite(c) for c in q):
        return "nonfinite"
    if abs(math.sqrt(sum(c * c for c in q)) - 1.0) > QUAT_NORM_TOL:
        return "bad_quaternion"
    return None


def timesync_tolerance_s(d: ClockDomain, r: ClockDomain) -> float:
    """How far (vehicle s) the arrival alignment of d on r may be from their TIMESYNC estimates and stay: three
    times the two estimates' residual RMS (their jitter), and at least SAME_CLOCK_TOL_S, the tolerance below
    which the fleet takes two stamps for one clock.  Not their path-asymmetry bound (rate x RTT / 2): that is a
    worst case, and arrival alignment errs by the whole one-way delay (TIMESYNC by half its asymmetry)."""
    rms = d.sync.quality()["residual_rms_s"] + r.sync.quality()["residual_rms_s"]
    return max(SAME_CLOCK_TOL_S, 3.0 * rms)


def source_name(source: tuple | None) -> str:
    if source is None:
        return "?"
    ch, addr = source
    return f"link {ch} {addr[0]}:{addr[1]}"


def autopilot_name(autopilot: int) -> str:
    return {
        mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "ArduPilot",
        mavlink.MAV_AUTOPILOT_PX4: "PX4",
        mavlink.MAV_AUTOPILOT_GENERIC: "generic",
    }.get(autopilot, f"autopilot {autopilot}")
