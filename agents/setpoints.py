"""The setpoints room of the firmware: what the vehicle flies, and the demand row it writes for the onboard loops.

`Setpoints` owns the vehicle's `SetpointKind` (what the present behaviour flies: its own position hold, the
ground station's attitude or position targets, the sticks, or level), the ground station's setpoint stream (when
the last arrived, the ones PX4 keeps for OFFBOARD) and the vehicle's row of the swarm's `ControlDemand` (which
onboard loop runs, with what attitude, thrust, climb rate and yaw).  Every other room changes them through its
methods.  The position goal itself lives in `flight.onboard.ReferenceShaper`.

A SET_ATTITUDE_TARGET from the wire to the PWM: `agents.mavlink_endpoint` (bytes -> message) ->
`agents.decode` (-> `AttitudeTarget`) -> `Setpoints.on_attitude_target` (personality checks, thrust semantics,
lean limit -> the demand row) -> `agents.swarm` (`flight.onboard` climb-rate loop when the thrust is a climb rate)
-> `flight.attitude.AttitudeLqr` (-> ESC pulses) -> `sim.fleet`.
"""
from __future__ import annotations

import enum
import math

import numpy as np

from agents.decode import AttitudeTarget, PositionTarget, TargetOrigin
from agents.personality import SETPOINT_BEHAVIOURS, Behaviour
from model.geometry import rotate_cs
from model.quaternion import from_euler, from_rotation_vector, multiply, normalize, to_euler, yaw_of

STREAM_GAP_S = 0.5
"""A gap longer than this starts a new setpoint stream (PX4 needs more than 2 Hz)."""


class DemandKind(enum.IntEnum):
    """Which onboard loop flies a vehicle (one per row of `ControlDemand.kind`)."""

    OFF = 0  # motors stopped (disarmed)
    IDLE = 1  # armed on the ground, motors at spin-arm
    POSITION = 2  # the shaped position reference -> PositionLqr
    ATTITUDE = 3  # attitude + thrust setpoint straight to the attitude loop
    ATTITUDE_CLIMB = 4  # attitude setpoint + climb-rate demand (ArduPilot's default thrust semantics)


class SetpointKind(enum.Enum):
    """What the present behaviour flies."""

    NONE = "none"  # the behaviour's own (hold, takeoff, land, RTL, mission)
    POSITION = "position"  # the ground station's position target (or NAV_TAKEOFF, DO_REPOSITION in GUIDED)
    ATTITUDE = "attitude"  # the ground station's attitude target
    STICKS = "sticks"  # RC_CHANNELS_OVERRIDE
    LEVEL = "level"  # level, zero climb rate (STABILIZE without sticks)


class ControlDemand:
    """Per-vehicle rows telling the vectorised loops what to do (row i written by vehicle i's `Setpoints`)."""

    def __init__(self, n: int) -> None:
        self.kind = np.zeros(n, dtype=np.int8)
        """`DemandKind` per row."""
        self.yaw_rad = np.zeros(n)
        self.att_q_wxyz = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        self.att_thrust_n = np.zeros(n)
        self.att_rates_frd_rad_s = np.zeros((n, 3))
        self.att_climb_m_s = np.zeros(n)
        """ATTITUDE_CLIMB: climb rate demand, m/s, positive up."""


def limit_tilt(q, max_tilt_rad: float):
    """q_wxyz with its tilt (angle of the body z axis from the vertical) scaled down to at most max_tilt_rad."""
    w, x, y, z = q
    cz = 1.0 - 2.0 * (x * x + y * y)
    tilt = math.acos(max(-1.0, min(1.0, cz)))
    if tilt <= max_tilt_rad:
        return q
    roll, pitch, yaw = to_euler(np.asarray(q, dtype=float))
    k = max_tilt_rad / tilt
    return tuple(from_euler(float(roll) * k, float(pitch) * k, float(yaw)))


class Setpoints:
    """Vehicle `fw.index`'s setpoints and its demand row."""

    def __init__(self, fw, demand: ControlDemand) -> None:
        self.fw = fw
        self.i = fw.index
        self.demand = demand
        self.kind = SetpointKind.NONE
        self.attitude_t_s = -math.inf
        """When the last attitude target arrived."""
        self.any_t_s = -math.inf
        """When the last setpoint of either kind arrived (PX4 counts both for OFFBOARD)."""
        self.position_t_s = -math.inf
        self.stream_start_s = -math.inf
        """When the present setpoint stream began (no gap over `STREAM_GAP_S`)."""
        self.attitude_active = False
        """An attitude target is being flown (False after ArduCopter's GUID_TIMEOUT or a mode change)."""
        self.rate_only = False
        """The attitude target gave body rates only: the target attitude integrates them each tick."""
        self._attitude_pending: tuple | None = None
        self._position_pending: PositionTarget | None = None

    # ---- the demand row -----------------------------------------------------------------------------------
    @property
    def demand_kind(self) -> DemandKind:
        return DemandKind(int(self.demand.kind[self.i]))

    def off(self) -> None:
        self.demand.kind[self.i] = DemandKind.OFF

    def idle(self) -> None:
        self.demand.kind[self.i] = DemandKind.IDLE

    def fly_position(self) -> None:
        """The onboard position loop flies the shaped reference (the setpoint kind is unchanged)."""
        self.demand.kind[self.i] = DemandKind.POSITION

    def set_yaw(self, yaw_rad: float) -> None:
        self.demand.yaw_rad[self.i] = yaw_rad

    def _level_row(self, yaw_rad: float) -> None:
        d, i = self.demand, self.i
        d.att_q_wxyz[i] = from_euler(0.0, 0.0, yaw_rad)
        d.att_rates_frd_rad_s[i] = 0.0
        d.att_climb_m_s[i] = 0.0

    def _climb_row(self) -> None:
        """The row flies the climb-rate semantics; the vertical reference starts afresh when it did not."""
        if self.demand.kind[self.i] != DemandKind.ATTITUDE_CLIMB:
            self.fw.shaper.snap(self.i)
        self.demand.kind[self.i] = DemandKind.ATTITUDE_CLIMB

    # ---- changes from the other rooms ---------------------------------------------------------------------
    def on_mode_change(self) -> None:
        """A new mode starts from its own behaviour, heading as the vehicle is."""
        self.set_yaw(float(yaw_of(self.fw.plant.q_wxyz[self.i])))
        self.kind = SetpointKind.NONE
        self.attitude_active = False

    def resume_offboard(self) -> None:
        """Entering OFFBOARD: fly the newest setpoint PX4 kept (position or attitude)."""
        if self._position_pending is not None and self.position_t_s >= self.attitude_t_s:
            self.apply_position_target(self._position_pending)
        elif self._attitude_pending is not None:
            self.engage_attitude()

    def takeoff(self, here_ned_m, down_m: float) -> None:
        """A climb at the present position to `down_m` (GUIDED's NAV_TAKEOFF)."""
        shaper, i = self.fw.shaper, self.i
        self.demand.kind[i] = DemandKind.POSITION
        self.kind = SetpointKind.POSITION
        shaper.go_to(i, here_ned_m)
        shaper.go_to_down(i, down_m)
        shaper.stop_moving(i)
        shaper.snap(i)

    def reposition(self, target_ned_m, kind: SetpointKind) -> None:
        """DO_REPOSITION: fly to target_ned_m (on the ground: stay, no take-off)."""
        fw, i = self.fw, self.i
        if self.kind is not SetpointKind.POSITION:
            fw.shaper.snap(i)
        self.kind = kind
        self.demand.kind[i] = DemandKind.POSITION
        fw.shaper.stop_moving(i)
        fw.shaper.go_to(i, target_ned_m if fw.land.flying else fw.plant.pos_ned_m[i])

    def release_sticks(self) -> None:
        """The RC override ended: level, climb rate 0 (the behaviour's next tick)."""
        if self.kind is SetpointKind.STICKS:
            self.kind = SetpointKind.NONE

    def level(self, behaviour: Behaviour) -> None:
        """Level with zero climb rate unless an attitude target or the sticks fly (GUIDED_NOGPS, STABILIZE)."""
        if self.kind in (SetpointKind.ATTITUDE, SetpointKind.STICKS):
            return
        self._level_row(self.demand.yaw_rad[self.i])
        self._climb_row()
        if behaviour is Behaviour.STABILIZE:
            self.kind = SetpointKind.LEVEL

    def attitude_timed_out(self) -> None:
        """ArduCopter's GUID_TIMEOUT: level (yaw kept), climb rate 0."""
        d, i = self.demand, self.i
        self.attitude_active = False
        self._level_row(float(yaw_of(d.att_q_wxyz[i])))
        if d.kind[i] == DemandKind.ATTITUDE:
            self.fw.shaper.snap(i)
        d.kind[i] = DemandKind.ATTITUDE_CLIMB

    def stick_attitude(self, q_wxyz, yaw_rad: float, yaw_rate_rad_s: float, *, thrust_n: float | None = None,
                       climb_m_s: float = 0.0) -> None:
        """The sticks' lean and yaw, with a thrust (STABILIZE) or a climb rate (ALT_HOLD)."""
        d, i = self.demand, self.i
        d.yaw_rad[i] = yaw_rad
        d.att_q_wxyz[i] = q_wxyz
        d.att_rates_frd_rad_s[i] = (0.0, 0.0, yaw_rate_rad_s)
        if thrust_n is not None:
            d.att_thrust_n[i] = thrust_n
            d.kind[i] = DemandKind.ATTITUDE
        else:
            if d.kind[i] != DemandKind.ATTITUDE_CLIMB:
                self.fw.shaper.snap(i)
            d.att_climb_m_s[i] = climb_m_s
            d.kind[i] = DemandKind.ATTITUDE_CLIMB
        self.kind = SetpointKind.STICKS

    def integrate_rates(self) -> None:
        """A rate-only attitude target: q <- q (x) exp(omega dt / 2), body rates, once per tick."""
        if self.rate_only and self.kind is SetpointKind.ATTITUDE and self.attitude_active:
            d, i = self.demand, self.i
            w = d.att_rates_frd_rad_s[i] / self.fw.control_hz
            d.att_q_wxyz[i] = normalize(multiply(d.att_q_wxyz[i], from_rotation_vector(w)))

    # ---- the setpoint stream ------------------------------------------------------------------------------
    def _arrived(self) -> None:
        now = self.fw.t_s
        if now - self.any_t_s > STREAM_GAP_S:  # the stream was interrupted: a new one starts
            self.stream_start_s = now
        self.any_t_s = now

    def offboard_signal_ok(self) -> bool:
        """PX4's commander: OFFBOARD is available while a setpoint newer than COM_OF_LOSS_T has arrived (one is
        enough).  QS_OF_STRICT 1 asks for what PX4's documentation says instead: a stream above 2 Hz (no gap
        over 0.5 s) for more than 1 s."""
        now, params = self.fw.t_s, self.fw.params
        if params.get("QS_OF_STRICT", 0):
            return now - self.any_t_s <= STREAM_GAP_S and now - self.stream_start_s >= 1.0
        return now - self.any_t_s <= params["COM_OF_LOSS_T"]

    def on_attitude_target(self, sp: AttitudeTarget) -> None:
        fw = self.fw
        p, params = fw.personality, fw.params
        if not p.setpoints_stored_outside_their_modes and fw.modes.mode not in p.attitude_modes:
            fw.refuse()
            return  # ignored silently outside GUIDED / GUIDED_NOGPS
        if p.attitude_target_strict_masks and (sp.thrust_ignored or sp.rates_partly_ignored):
            fw.refuse()
            return
        if p.thrust_option is not None:
            name, bit = p.thrust_option
            use_thrust = bool(int(params[name]) & bit)
            lo = -1.0 if use_thrust else 0.0
        else:
            lo = 0.0
            use_thrust = True
        if not (lo <= sp.thrust <= 1.0):
            fw.refuse()
            return
        i = self.i
        self._arrived()
        self.attitude_t_s = fw.t_s
        q = sp.q_wxyz
        self.rate_only = q is None
        if self.rate_only:
            q_now = self.demand.att_q_wxyz[i] if self.kind is SetpointKind.ATTITUDE else fw.plant.q_wxyz[i]
            q = tuple(q_now)
        self._attitude_pending = (q, sp.rates_frd_rad_s, sp.thrust, use_thrust)
        if fw.modes.behaviour in SETPOINT_BEHAVIOURS:
            self.engage_attitude()

    def engage_attitude(self) -> None:
        fw = self.fw
        q, rates, thrust, use_thrust = self._attitude_pending
        d, i, params, p = self.demand, self.i, fw.params, fw.personality
        if p.lean_limit_cdeg is not None:  # ArduCopter limits the lean of attitude targets to ANGLE_MAX
            q = limit_tilt(q, math.radians(params[p.lean_limit_cdeg] / 100.0))
        d.att_q_wxyz[i] = q
        d.att_rates_frd_rad_s[i] = rates
        if use_thrust:
            d.kind[i] = DemandKind.ATTITUDE
            d.att_thrust_n[i] = max(0.0, thrust) * fw.airframe.max_collective_thrust_n
            lift = d.att_thrust_n[i] > fw.airframe.weight_n * 1.02
        else:
            d.kind[i] = DemandKind.ATTITUDE_CLIMB
            up, dn = p.speed_up, p.speed_dn
            if thrust >= 0.5:
                climb = (thrust - 0.5) * 2.0 * params[up.name] / up.per_si
            else:
                climb = -(0.5 - thrust) * 2.0 * params[dn.name] / dn.per_si
            d.att_climb_m_s[i] = climb
            lift = climb > 0.05
        if self.kind is not SetpointKind.ATTITUDE:
            fw.shaper.snap(i)
        self.kind = SetpointKind.ATTITUDE
        self.attitude_active = True
        if fw.modes.armed and not fw.land.flying and lift:
            fw.modes.intend_airborne()

    def on_position_target(self, sp: PositionTarget) -> None:
        fw = self.fw
        p = fw.personality
        if p.setpoints_stored_outside_their_modes:
            self._arrived()  # PX4 takes setpoints in any mode; they act in OFFBOARD
            self.position_t_s = fw.t_s
            if fw.modes.mode not in p.position_target_modes:
                self._position_pending = sp
                return
        elif fw.modes.mode not in p.position_target_modes:
            fw.refuse()
            return
        self.apply_position_target(sp)

    def apply_position_target(self, sp: PositionTarget) -> None:
        fw, i = self.fw, self.i
        shaper = fw.shaper
        here = fw.plant.pos_ned_m[i]
        base = fw.plant.home_ned_m[i] if sp.origin is TargetOrigin.HOME else here
        yaw = self.demand.yaw_rad[i]
        c, s = math.cos(yaw), math.sin(yaw)
        rot = sp.origin is TargetOrigin.HERE_HEADING  # ArduCopter's BODY_NED too: an offset, turned by the yaw
        if self.kind is not SetpointKind.POSITION:
            shaper.snap(i)
        self.kind = SetpointKind.POSITION
        self.demand.kind[i] = DemandKind.POSITION
        if sp.pos_m is not None:
            x, y, z = sp.pos_m
            if rot:
                x, y = rotate_cs(c, s, (x, y))
            shaper.hold(i, (base[0] + x, base[1] + y, base[2] + z))
        else:
            vx, vy, vz = sp.vel_m_s
            if rot:
                vx, vy = rotate_cs(c, s, (vx, vy))
            shaper.move_at(i, (vx, vy, vz), here)
        if sp.yaw_rad is not None:
            self.demand.yaw_rad[i] = sp.yaw_rad
        if fw.modes.armed and not fw.land.flying and (
                shaper.goal_pos_ned_m[i][2] < -0.05 or (shaper.vel_mode[i] and shaper.goal_vel_ned_m_s[i][2] < 0)):
            fw.modes.intend_airborne()
