"""One vehicle's firmware: arming, modes, failsafes, parameters and command handling, in simulated time.

A `Vehicle` is cheap Python state; it never touches physics.  Each control tick it writes its row of the
swarm's `ControlDemand` (what the vectorised onboard loops should do for it), and the swarm advances every
vehicle at once.  Messages arrive as typed commands and setpoints (`agents.decode`, the MAVLink edge inbound);
replies and telemetry leave as messages built by `agents.encode` (the edge outbound) and packed by the endpoint.

Behaviours (the personality maps its modes onto them):

    POSHOLD        hold the position held on entry (ArduPilot LOITER/BRAKE, PX4 POSCTL/HOLD)
    GUIDED         position targets (SET_POSITION_TARGET_LOCAL_NED, NAV_TAKEOFF) or attitude targets
    ATTITUDE_ONLY  attitude targets only; level with zero climb rate without them (GUIDED_NOGPS)
    OFFBOARD       PX4 offboard: the latest attitude or position setpoint stream
    TAKEOFF        PX4 AUTO.TAKEOFF: climb to the takeoff altitude, then HOLD
    LAND           descend at the landing speed, then (auto-)disarm
    RTL            climb to the return altitude, fly home, land
    STABILIZE      no RC is simulated: level with zero climb rate (on the ground: idle)
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents import decode as D
from agents import encode as E
from agents import personality as P
from agents.mavlink_endpoint import MavlinkEndpoint
from agents.mission import NAV_COMMANDS, RELATIVE_FRAMES, MissionItem, MissionStore
from agents.personality import ParamSpec, Personality
from agents.streams import StreamScheduler
from model.geometry import lla_to_ned
from model.quaternion import from_euler, from_rotation_vector, multiply, normalize, to_euler, yaw_of

# ---- control demand kinds (one per vehicle row) -----------------------------------------------------------
K_OFF = 0  # motors stopped (disarmed)
K_IDLE = 1  # armed on the ground, motors at spin-arm
K_POS = 2  # position reference -> PositionLqr
K_ATT = 3  # attitude + thrust setpoint straight to the attitude loop
K_ATT_CLIMB = 4  # attitude setpoint + climb-rate demand (ArduPilot's default thrust semantics)

ARM_FORCE_MAGIC = 2989
DISARM_FORCE_MAGIC = 21196
LAND_DETECT_S = 1.0
"""Time on the ground (descending or idle) before a landing counts as complete (ArduPilot's land detector)."""

GUID_OPTIONS_THRUST_BIT = 1 << 3
WAYPOINT_RADIUS_M = 1.0
"""A waypoint counts as reached within this distance when its param2 (acceptance radius) is 0."""


class ControlDemand:
    """Per-vehicle rows telling the vectorised loops what to do (written by `Vehicle.update`)."""

    def __init__(self, n: int) -> None:
        self.kind = np.zeros(n, dtype=np.int8)
        self.goal_pos_ned_m = np.zeros((n, 3))
        """Where the shaped position reference moves to (world NED)."""
        self.goal_vel_ned_m_s = np.zeros((n, 3))
        """Velocity mode: the goal itself moves at this velocity."""
        self.vel_mode = np.zeros(n, dtype=bool)
        self.ref_pos_ned_m = np.zeros((n, 3))
        """The shaped reference the position loop tracks (moved towards the goal at the speed limits)."""
        self.ref_vel_ned_m_s = np.zeros((n, 3))
        self.yaw_rad = np.zeros(n)
        self.speed_xy_m_s = np.full(n, 5.0)
        self.speed_up_m_s = np.full(n, 2.5)
        self.speed_dn_m_s = np.full(n, 1.5)
        self.att_q_wxyz = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        self.att_thrust_n = np.zeros(n)
        self.att_rates_frd_rad_s = np.zeros((n, 3))
        self.att_climb_m_s = np.zeros(n)
        """K_ATT_CLIMB: climb rate demand, m/s, positive up."""
        self.reset_ref = np.zeros(n, dtype=bool)
        """Set by a vehicle to snap its shaped reference to its current position next tick."""


@dataclasses.dataclass
class PlantView:
    """What a vehicle may know of its body (views into the swarm's arrays, row i)."""

    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    q_wxyz: np.ndarray
    on_ground: np.ndarray
    battery_pct: np.ndarray
    home_ned_m: np.ndarray
    battery_capacity_mah: np.ndarray


class Vehicle:
    """The firmware of vehicle row `index`."""

    def __init__(self, index: int, sysid: int, personality: Personality, endpoint: MavlinkEndpoint,
                 demand: ControlDemand, plant: PlantView, *, control_hz: float, airframe, home_lat_lon_alt,
                 param_overrides: dict[str, float] | None = None, weights_changed=None,
                 unix_epoch_s: float = 1_767_225_600.0) -> None:
        self.i = index
        self.sysid = sysid
        self.compid = mavlink.MAV_COMP_ID_AUTOPILOT1
        self.p = personality
        self.ep = endpoint
        self.d = demand
        self.plant = plant
        self.airframe = airframe
        self.control_hz = control_hz
        self.home_lat_lon_alt = home_lat_lon_alt
        self.unix_epoch_s = unix_epoch_s
        self._weights_changed = weights_changed
        self.specs: dict[str, ParamSpec] = dict(personality.param_specs())
        self.param_names: list[str] = []
        self.params: dict[str, float] = {}
        for spec in personality.params:
            self._add_param(spec)
        for name, value in (param_overrides or {}).items():
            if name in self.specs:
                self.params[name] = float(value)
        self.params[personality.sysid_param] = float(sysid)
        self.streams = StreamScheduler(personality.default_streams_hz, control_hz)
        if personality.name == "ardupilot":
            for group, (pname, msgids) in P.ARDUPILOT_STREAM_GROUPS.items():
                self.streams.set_group_hz(msgids, self.params[pname])
        elif "QS_STREAM_HZ" in self.params:
            self._apply_px4_stream_hz(self.params["QS_STREAM_HZ"])
        # firmware state
        self.t_s = 0.0
        self.armed = False
        self.mode = personality.boot_mode
        self.flying = False
        self.airborne_intent = False
        """Armed on the ground: whether the current behaviour asks to lift off (else motors idle)."""
        self.landed_state = "on_ground"
        self.ground_since_s = 0.0
        self.armed_at_s = 0.0
        self.rtl_phase = 0
        self.takeoff_alt_m = 0.0
        self.att_sp_t_s = -math.inf
        self.sp_t_s = -math.inf
        self.att_sp_active = False
        self.taking_off = False
        self._cmd_frame = mavlink.MAV_FRAME_GLOBAL
        self.once: list[int] = []
        """Message ids asked for once (REQUEST_MESSAGE and friends), sent with this tick's telemetry."""
        self._att_pending = None
        self.rate_only = False
        """The attitude setpoint gave body rates only: the target attitude integrates them each tick."""
        self.rc_override: tuple[int, int, int, int] | None = None
        self.rc_override_t_s = -math.inf
        self._pos_pending = None
        self._px4_land_disarm_at: float | None = None
        self.att_stream_start_s = -math.inf
        self.pos_sp_t_s = -math.inf
        self.sp_kind = None  # "att" | "pos" | None (the guided / offboard sub-mode)
        self.gcs_seen_s: float | None = None
        self.gcs_failsafe = False
        self.offboard_lost_s: float | None = None
        self.system_status = mavlink.MAV_STATE_STANDBY
        self.battery_warned = 0  # 0 none, 1 low (< 10 %), 2 critical (<= 2 %)
        self.events: list[str] = []
        """STATUSTEXTs sent (for the status log)."""
        self.mission = MissionStore(home_at_zero=personality.name == "ardupilot")
        self.mis_seq: int | None = None
        """The mission item being flown (None: start the current item afresh)."""
        self.mis_phase = "go"  # "climb" (from the ground), "go", "hold", "land"
        self.mis_goal = (0.0, 0.0, 0.0)
        self.mis_until_s = math.inf
        self.mission_done = False
        self.set_mode(self.mode, announce=False)

    # ---- parameters --------------------------------------------------------------------------------
    def _add_param(self, spec: ParamSpec) -> None:
        self.specs[spec.name] = spec
        if spec.name not in self.params:
            self.param_names.append(spec.name)
        self.params[spec.name] = spec.default

    def add_params(self, specs, values: dict[str, float]) -> None:
        for s in specs:
            self._add_param(s)
            if s.name in values:
                self.params[s.name] = float(values[s.name])

    def param(self, name: str) -> float:
        return self.params[name]

    def _param_value_msg(self, name: str) -> mavlink.MAVLink_message:
        return E.param_value(name, self.params[name], self.specs[name], len(self.param_names),
                             self.param_names.index(name), self.p.param_bytewise)

    def set_param(self, name: str, value: float) -> bool:
        """Apply a PARAM_SET; False (value unchanged) when refused."""
        spec = self.specs.get(name)
        if spec is None or not spec.accepts(value):
            return False
        old = self.params[name]
        self.params[name] = float(value)
        if not self._apply_param(name, old):
            self.params[name] = old
            return False
        if spec.reboot and value != old:
            self.statustext(mavlink.MAV_SEVERITY_INFO, f"{name} takes effect after reboot")
        return True

    def _apply_param(self, name: str, old: float) -> bool:
        if name.startswith("SR0_") and self.p.name == "ardupilot":
            for pname, msgids in P.ARDUPILOT_STREAM_GROUPS.values():
                if pname == name:
                    self.streams.set_group_hz(msgids, self.params[name])
        elif name == "QS_STREAM_HZ":
            self._apply_px4_stream_hz(self.params[name])
        elif name.startswith("QS_LQR_") and self._weights_changed is not None:
            return self._weights_changed(self)
        elif name == self.p.capacity_param:
            self.plant.battery_capacity_mah[self.i] = self.params[name]
        return True

    def _apply_px4_stream_hz(self, hz: float) -> None:
        for m, rate in self.p.default_streams_hz.items():
            if rate == 50.0:
                self.streams.set_default_hz(m, hz)

    # ---- outgoing helpers ----------------------------------------------------------------------------
    def send(self, msg) -> None:
        self.ep.send(msg)

    def statustext(self, severity: int, text: str) -> None:
        self.events.append(f"{self.t_s:9.3f} s  {text}")
        del self.events[:-20]
        self.send(E.statustext(severity, text))

    def heartbeat_message(self):
        b = self.p.behaviour[self.mode]
        guided = b in ("GUIDED", "ATTITUDE_ONLY", "OFFBOARD", "TAKEOFF", "LAND", "RTL", "POSHOLD", "MISSION")
        auto = b in ("TAKEOFF", "LAND", "RTL", "MISSION") or self.mode == "HOLD"
        return E.heartbeat(self.p.autopilot, self.p.custom_mode(self.mode), guided=guided, auto=auto,
                           armed=self.armed, system_status=self.system_status)

    @property
    def link_counters(self):
        return self.ep.counters

    def prearm_ok(self) -> bool:
        """SYS_STATUS's pre-arm health: the checks pass (or the vehicle is armed)."""
        return self.armed or self.prearm_failure() is None

    def home_position_message(self):
        return E.home_position(self.home_lat_lon_alt, self.plant.home_ned_m[self.i], self.t_s)

    def autopilot_version_message(self):
        return E.autopilot_version(self.p.flight_sw_version, self.sysid, self.p.param_bytewise)

    # ---- incoming -------------------------------------------------------------------------------------
    def handle(self, msg, addr) -> None:
        """Act on one decoded message (the swarm wraps this so that nothing raised can stop the loop)."""
        mtype = msg.get_type()
        if mtype == "HEARTBEAT":
            hb = D.decode_heartbeat(msg)
            if hb.from_gcs and hb.src_sysid == int(self.params.get("MAV_GCS_SYSID", 255)):
                self.gcs_seen_s = self.t_s
            return
        if not D.acted_on(mtype):
            return  # a valid message we do not act on (COMMAND_ACK, ...)
        if not D.addressed_to(msg, self.sysid, self.compid):
            self.ep.counters.not_for_us += 1
            return
        typed = D.decode(msg)
        if isinstance(typed, D.Refused):
            self.refuse(typed.reason)
        elif typed is not None:
            _HANDLERS[type(typed)](self, typed)

    def refuse(self, reason: str = "refused") -> None:
        self.ep.counters.refuse(reason)

    # parameters
    def _on_param_request_list(self, req: D.ParamRequestList) -> None:
        for name in self.param_names:
            self.send(self._param_value_msg(name))

    def _on_param_request_read(self, req: D.ParamRequestRead) -> None:
        if req.index >= 0:
            if req.index < len(self.param_names):
                self.send(self._param_value_msg(self.param_names[req.index]))
            return
        if req.name in self.specs:
            self.send(self._param_value_msg(req.name))

    def _on_param_set(self, req: D.ParamSet) -> None:
        name = req.name
        spec = self.specs.get(name)
        if spec is None:
            self.refuse()
            return  # unknown parameter: no reply (as ArduPilot and PX4)
        value = D.param_value_from_wire(req.wire_value, req.wire_type, is_int=spec.is_int,
                                        bytewise=self.p.param_bytewise)
        if not self.set_param(name, value):
            self.refuse()
        self.send(self._param_value_msg(name))  # the new value, or the old one when refused

    # streams
    def _on_request_data_stream(self, req: D.DataStreamRequest) -> None:
        if self.p.name != "ardupilot":
            return  # PX4 ignores the deprecated REQUEST_DATA_STREAM
        groups = (P.ARDUPILOT_STREAM_GROUPS if req.stream_id == mavlink.MAV_DATA_STREAM_ALL
                  else {k: v for k, v in P.ARDUPILOT_STREAM_GROUPS.items() if k == req.stream_id})
        for pname, msgids in groups.values():
            self.params[pname] = min(req.rate_hz, 400.0)
            self.streams.set_group_hz(msgids, self.params[pname])

    def _on_timesync(self, req: D.TimesyncRequest) -> None:
        self.send(E.timesync(self.t_s, req.ts1))

    def _on_file_transfer_protocol(self, req: D.FileTransferRequest) -> None:
        self.send(E.ftp_nak(req))  # MAVFTP is not implemented: the clients fall back to PARAM_*

    def _on_rc_channels_override(self, rc: D.RcOverride) -> None:
        if self.p.name != "ardupilot":
            return  # PX4 takes MANUAL_CONTROL, which is not simulated
        self.rc_override = rc.channels_us
        self.rc_override_t_s = self.t_s

    def _on_set_mode(self, req: D.SetModeMessage) -> None:
        if self.p.name == "px4":
            main, sub = (req.custom_mode >> 16) & 0xFF, (req.custom_mode >> 24) & 0xFF
            name = self.p.decode_do_set_mode(req.base_mode | 1, main, sub)
        else:
            name = self.p.decode_do_set_mode(req.base_mode | 1, req.custom_mode, 0)
        if name is None or not self.request_mode(name):
            self.refuse()

    # commands
    def _command(self, cmd: D.Command) -> None:
        command, params = cmd.command, cmd.params
        self._cmd_frame = cmd.frame
        handler = _COMMANDS.get(command)
        if handler is None:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        elif not all(math.isfinite(params[k]) for k in _NEEDS_FINITE.get(command, ())):
            # NaN means "unused / keep the current value" in MAVLink's command definitions: only a parameter
            # the command reads (as the firmware reads it) must be a number
            result = mavlink.MAV_RESULT_DENIED
            self.refuse()
        else:
            result = handler(self, params)
        self.send(E.command_ack(command, result, cmd.src_sysid, cmd.src_compid))

    def _cmd_arm_disarm(self, params) -> int:
        if params[0] not in (0.0, 1.0):  # NaN too: ArduPilot answers UNSUPPORTED, PX4's commander DENIED
            self.refuse()
            return mavlink.MAV_RESULT_UNSUPPORTED if self.p.name == "ardupilot" else mavlink.MAV_RESULT_DENIED
        arm = params[0] == 1.0
        force = math.isfinite(params[1]) and round(params[1]) == (ARM_FORCE_MAGIC if arm else DISARM_FORCE_MAGIC)
        if arm:
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            reason = None if force else self.prearm_failure()
            if reason is not None:
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"PreArm: {reason}")
                return (mavlink.MAV_RESULT_FAILED if self.p.name == "ardupilot"
                        else mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
            self.arm()
            return mavlink.MAV_RESULT_ACCEPTED
        if not self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if self.flying and not force:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Disarm denied: flying")
            return (mavlink.MAV_RESULT_FAILED if self.p.name == "ardupilot"
                    else mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
        self.disarm("commanded" if not force else "forced")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_set_mode(self, params) -> int:
        sub = params[2] if math.isfinite(params[2]) else 0.0  # PX4: NaN sub mode = none
        name = self.p.decode_do_set_mode(params[0], params[1], sub)
        if name is None:
            return mavlink.MAV_RESULT_DENIED if self.p.name == "px4" else mavlink.MAV_RESULT_FAILED
        if self.request_mode(name):
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_TEMPORARILY_REJECTED if self.p.name == "px4" else mavlink.MAV_RESULT_FAILED

    def _cmd_takeoff(self, params) -> int:
        if self.p.name == "ardupilot":
            alt = params[6]
            if self.mode != "GUIDED" or not self.armed or self.flying or not math.isfinite(alt) or alt <= 0:
                return mavlink.MAV_RESULT_FAILED
            self.takeoff(alt)
            return mavlink.MAV_RESULT_ACCEPTED
        # PX4: param7 is an AMSL altitude; NaN takes MIS_TAKEOFF_ALT.  Switches to AUTO.TAKEOFF (also disarmed).
        amsl = params[6]
        home_amsl = self.home_lat_lon_alt[2] - self.plant.home_ned_m[self.i][2]
        alt = amsl - home_amsl if math.isfinite(amsl) else self.params["MIS_TAKEOFF_ALT"]
        if self.flying or alt <= 0:
            return mavlink.MAV_RESULT_DENIED
        self.takeoff_alt_m = alt
        self.set_mode("TAKEOFF")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_land(self, params) -> int:
        return mavlink.MAV_RESULT_ACCEPTED if self.request_mode(self.p.land_mode) else mavlink.MAV_RESULT_FAILED

    def _cmd_rtl(self, params) -> int:
        return mavlink.MAV_RESULT_ACCEPTED if self.request_mode("RTL") else mavlink.MAV_RESULT_FAILED

    def _cmd_reposition(self, params) -> int:
        """MAV_CMD_DO_REPOSITION (MAVSDK's goto_location): param2 bit 0 switches mode; param4 yaw (rad; NaN keeps
        it); lat, lon (NaN: here), alt (NaN: the present one) in the command's frame.  ArduCopter flies there in
        GUIDED (ignoring yaw); PX4's commander switches to HOLD (AUTO.LOITER) and its navigator flies there."""
        change_mode = math.isfinite(params[1]) and int(params[1]) & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        lat, lon = params[4], params[5]
        if (math.isfinite(lat) and not -90.0 <= lat <= 90.0) or (math.isfinite(lon) and not -180.0 <= lon <= 180.0):
            self.refuse()
            return mavlink.MAV_RESULT_DENIED  # ArduPilot's check_latlng; PX4's navigator refuses it too
        target = self._ned_of((lat, lon, params[6], self._cmd_frame))
        if self.p.name == "ardupilot":
            if self._cmd_frame not in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT,
                                       mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                       mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                return mavlink.MAV_RESULT_DENIED
            if self.p.behaviour[self.mode] != "GUIDED" and not change_mode:
                return mavlink.MAV_RESULT_DENIED
            if not (math.isfinite(params[4]) and math.isfinite(params[5])):
                return mavlink.MAV_RESULT_DENIED
            if self.mode != "GUIDED" and not self.request_mode("GUIDED"):
                return mavlink.MAV_RESULT_FAILED
        else:
            if not change_mode:
                return mavlink.MAV_RESULT_UNSUPPORTED
            if not self.request_mode(self.p.hold_mode):
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            if math.isfinite(params[3]):
                self.d.yaw_rad[self.i] = (params[3] + math.pi) % (2 * math.pi) - math.pi
        i, d = self.i, self.d
        if self.sp_kind != "pos":
            d.reset_ref[i] = True
        self.sp_kind = "pos" if self.p.name == "ardupilot" else None
        d.kind[i] = K_POS
        d.vel_mode[i] = False
        d.goal_pos_ned_m[i] = target if self.flying else self.plant.pos_ned_m[i]  # on the ground: no take-off
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_set_mission_current(self, params) -> int:
        if not self.mission.set_current(int(params[0])):
            return mavlink.MAV_RESULT_DENIED
        self._mission_restart()
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_mission_start(self, params) -> int:
        mode = "AUTO" if self.p.name == "ardupilot" else "MISSION"
        return mavlink.MAV_RESULT_ACCEPTED if self.request_mode(mode) else mavlink.MAV_RESULT_FAILED

    def _cmd_set_message_interval(self, params) -> int:
        msgid = int(params[0])
        if msgid not in P.STREAMABLE:
            return mavlink.MAV_RESULT_FAILED if self.p.name == "ardupilot" else mavlink.MAV_RESULT_DENIED
        self.streams.set_interval_us(msgid, params[1])
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_get_message_interval(self, params) -> int:
        msgid = int(params[0])
        if not 0 <= msgid <= 0xFFFF:
            return mavlink.MAV_RESULT_DENIED
        self.send(E.message_interval(msgid, self.streams.interval_us(msgid)))
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, params) -> int:
        msgid = int(params[0])
        if msgid in (mavlink.MAVLINK_MSG_ID_PARAM_VALUE,):
            return mavlink.MAV_RESULT_UNSUPPORTED
        if msgid not in P.STREAMABLE and msgid not in P.ONCE_ONLY:
            return mavlink.MAV_RESULT_FAILED if self.p.name == "ardupilot" else mavlink.MAV_RESULT_DENIED
        self.once.append(msgid)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_autopilot_capabilities(self, params) -> int:
        self.once.append(P.MSG_AUTOPILOT_VERSION)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_get_home(self, params) -> int:
        self.once.append(P.MSG_HOME_POSITION)
        return mavlink.MAV_RESULT_ACCEPTED

    # setpoints
    def _on_set_attitude_target(self, sp: D.AttitudeTarget) -> None:
        thrust = sp.thrust
        if self.p.name == "ardupilot":
            if self.mode not in self.p.attitude_modes:
                self.refuse()
                return  # ignored silently outside GUIDED / GUIDED_NOGPS
            if sp.thrust_ignored or sp.rates_partly_ignored:
                self.refuse()
                return
            use_thrust = bool(int(self.params["GUID_OPTIONS"]) & GUID_OPTIONS_THRUST_BIT)
            lo = -1.0 if use_thrust else 0.0
        else:
            lo = 0.0
            use_thrust = True
        if not (lo <= thrust <= 1.0):
            self.refuse()
            return
        self._store_attitude_sp(sp.q_wxyz, sp.rates_frd_rad_s, thrust, use_thrust, rate_only=sp.q_wxyz is None)

    def _store_attitude_sp(self, q, rates, thrust, use_thrust, rate_only) -> None:
        i, d = self.i, self.d
        self._setpoint_arrived()
        self.att_sp_t_s = self.t_s
        if rate_only:
            q_now = d.att_q_wxyz[i] if self.sp_kind == "att" else self.plant.q_wxyz[i]
            q = tuple(q_now)
            self.rate_only = True
        else:
            self.rate_only = False
        self._att_pending = (q, rates, thrust, use_thrust)
        if self.p.behaviour[self.mode] in ("GUIDED", "ATTITUDE_ONLY", "OFFBOARD"):
            self._engage_attitude()

    def _setpoint_arrived(self) -> None:
        now = self.t_s
        if now - self.sp_t_s > 0.5:  # the stream was interrupted: a new one starts (PX4 needs > 2 Hz)
            self.att_stream_start_s = now
        self.sp_t_s = now

    def _engage_attitude(self) -> None:
        q, rates, thrust, use_thrust = self._att_pending
        i, d = self.i, self.d
        if self.p.name == "ardupilot":  # ArduCopter limits the lean of attitude targets to ANGLE_MAX
            q = _limit_tilt(q, math.radians(self.params["ANGLE_MAX"] / 100.0))
        d.att_q_wxyz[i] = q
        d.att_rates_frd_rad_s[i] = rates
        if use_thrust:
            d.kind[i] = K_ATT
            d.att_thrust_n[i] = max(0.0, thrust) * self.airframe.max_collective_thrust_n
            lift = d.att_thrust_n[i] > self.airframe.weight_n * 1.02
        else:
            d.kind[i] = K_ATT_CLIMB
            if thrust >= 0.5:
                climb = (thrust - 0.5) * 2.0 * self.params["WPNAV_SPEED_UP"] / 100.0
            else:
                climb = -(0.5 - thrust) * 2.0 * self.params["WPNAV_SPEED_DN"] / 100.0
            d.att_climb_m_s[i] = climb
            lift = climb > 0.05
        if self.sp_kind != "att":
            d.reset_ref[i] = True
        self.sp_kind = "att"
        self.att_sp_active = True
        if self.armed and not self.flying and lift:
            self.airborne_intent = True

    def _on_set_position_target_local_ned(self, sp: D.PositionTarget) -> None:
        if self.p.name == "px4":
            self._setpoint_arrived()  # PX4 takes setpoints in any mode; they act in OFFBOARD
            self.pos_sp_t_s = self.t_s
            if self.mode not in self.p.position_target_modes:
                self._pos_pending = sp
                return
        elif self.mode not in self.p.position_target_modes:
            self.refuse()
            return
        self._apply_position_target(sp)

    def _apply_position_target(self, sp: D.PositionTarget) -> None:
        i = self.i
        here = self.plant.pos_ned_m[i]
        home = self.plant.home_ned_m[i]
        yaw = self.d.yaw_rad[i]
        c, s = math.cos(yaw), math.sin(yaw)
        base = home if sp.origin is D.TargetOrigin.HOME else here
        rot = sp.origin is D.TargetOrigin.HERE_HEADING  # ArduCopter's BODY_NED too: an offset, turned by the yaw
        d = self.d
        if self.sp_kind != "pos":
            d.reset_ref[i] = True
        self.sp_kind = "pos"
        d.kind[i] = K_POS
        if sp.pos_m is not None:
            x, y, z = sp.pos_m
            if rot:
                x, y = c * x - s * y, s * x + c * y
            d.goal_pos_ned_m[i] = (base[0] + x, base[1] + y, base[2] + z)
            d.vel_mode[i] = False
            d.goal_vel_ned_m_s[i] = 0.0
        else:
            vx, vy, vz = sp.vel_m_s
            if rot:
                vx, vy = c * vx - s * vy, s * vx + c * vy
            if not d.vel_mode[i]:
                d.goal_pos_ned_m[i] = here
            d.vel_mode[i] = True
            d.goal_vel_ned_m_s[i] = (vx, vy, vz)
        if sp.yaw_rad is not None:
            d.yaw_rad[i] = sp.yaw_rad
        if self.armed and not self.flying and (d.goal_pos_ned_m[i][2] < -0.05 or (d.vel_mode[i] and
                                                                                    d.goal_vel_ned_m_s[i][2] < 0)):
            self.airborne_intent = True

    # ---- modes ----------------------------------------------------------------------------------------
    def mode_allows_arming(self, name: str) -> bool:
        b = self.p.behaviour[name]
        if b in ("LAND", "RTL"):
            return False
        if b == "MISSION":  # ArduCopter: not in AUTO (AUTO_OPTIONS 0); PX4: with a mission to fly
            return self.p.name == "px4" and self._mission_can_start() is None
        if b == "OFFBOARD":
            return self.offboard_signal_ok()
        return True

    def offboard_signal_ok(self) -> bool:
        """PX4's commander: OFFBOARD is available while a setpoint newer than COM_OF_LOSS_T has arrived (one is
        enough).  QS_OF_STRICT 1 asks for what PX4's documentation says instead: a stream above 2 Hz (no gap
        over 0.5 s) for more than 1 s."""
        now = self.t_s
        if self.params.get("QS_OF_STRICT", 0):
            return now - self.sp_t_s <= 0.5 and now - self.att_stream_start_s >= 1.0
        return now - self.sp_t_s <= self.params["COM_OF_LOSS_T"]

    def request_mode(self, name: str) -> bool:
        if name not in self.p.modes:
            return False
        if name == self.mode:
            return True
        b = self.p.behaviour[name]
        if b == "OFFBOARD" and not self.offboard_signal_ok():
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
            return False
        if b in ("LAND", "RTL", "TAKEOFF") and not self.armed and self.p.name == "ardupilot":
            return False
        if b == "MISSION":
            why = self._mission_can_start()
            if why is not None:
                who = "Auto" if self.p.name == "ardupilot" else "Mission"
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"{who}: {why}")
                return False
        self.set_mode(name)
        return True

    def set_mode(self, name: str, announce: bool = True) -> None:
        """Enter a mode: each starts from holding where the vehicle is."""
        self.mode = name
        b = self.p.behaviour[name]
        i, d = self.i, self.d
        here = self.plant.pos_ned_m[i]
        d.goal_pos_ned_m[i] = here
        d.goal_vel_ned_m_s[i] = 0.0
        d.vel_mode[i] = False
        d.reset_ref[i] = True
        d.yaw_rad[i] = float(yaw_of(self.plant.q_wxyz[i]))
        self.sp_kind = None
        self.att_sp_active = False
        self.offboard_lost_s = None
        self.rtl_phase = 0
        self._apply_speeds()
        if b == "TAKEOFF":
            d.goal_pos_ned_m[i, 2] = self.plant.home_ned_m[i][2] - self.takeoff_alt_m \
                if not self.flying else min(here[2], self.plant.home_ned_m[i][2] - self.takeoff_alt_m)
            if self.armed:
                self.airborne_intent = True
        elif b == "OFFBOARD":
            if self._pos_pending is not None and self.pos_sp_t_s >= self.att_sp_t_s:
                self._apply_position_target(self._pos_pending)
            elif self._att_pending is not None:
                self._engage_attitude()
        self.taking_off = b == "TAKEOFF"
        if b == "MISSION":
            self.mis_seq = None  # resume at the current item (ArduPilot MIS_RESTART 0, PX4 alike)
            if self.armed and not self.flying:
                self.airborne_intent = True
        if announce:
            self.statustext(mavlink.MAV_SEVERITY_INFO, f"Mode {name}")

    def _apply_speeds(self) -> None:
        i, d, pr = self.i, self.d, self.params
        if self.p.name == "ardupilot":
            d.speed_xy_m_s[i] = pr["WPNAV_SPEED"] / 100.0
            d.speed_up_m_s[i] = pr["WPNAV_SPEED_UP"] / 100.0
            d.speed_dn_m_s[i] = pr["WPNAV_SPEED_DN"] / 100.0
        else:
            d.speed_xy_m_s[i] = pr["MPC_XY_CRUISE"]
            d.speed_up_m_s[i] = pr["MPC_Z_VEL_MAX_UP"]
            d.speed_dn_m_s[i] = pr["MPC_Z_VEL_MAX_DN"]

    def takeoff(self, alt_m: float) -> None:
        i, d = self.i, self.d
        self.takeoff_alt_m = alt_m
        d.kind[i] = K_POS
        self.sp_kind = "pos"
        d.goal_pos_ned_m[i] = self.plant.pos_ned_m[i]
        d.goal_pos_ned_m[i, 2] = self.plant.home_ned_m[i][2] - alt_m
        d.vel_mode[i] = False
        d.reset_ref[i] = True
        self.airborne_intent = True
        self.taking_off = True

    # ---- arming ---------------------------------------------------------------------------------------
    def prearm_failure(self) -> str | None:
        i = self.i
        if not self.mode_allows_arming(self.mode):
            return f"mode {self.mode} does not allow arming"
        if self.params.get("ARMING_CHECK", 1) == 0:
            return None
        sticks = self._sticks(self.t_s) if self.p.behaviour[self.mode] == "STABILIZE" else None
        if sticks is not None and self.mode == "STABILIZE" and sticks[3] > 0.05:
            return "throttle too high"
        if not bool(self.plant.on_ground[i]):
            return "vehicle not on the ground"
        v = self.plant.vel_ned_m_s[i]
        if float(np.linalg.norm(v)) > 0.5:
            return "vehicle moving"
        if self.plant.battery_pct[i] < 10.0:
            return "battery low"
        return None

    def arm(self) -> None:
        self.armed = True
        self.armed_at_s = self.t_s
        self.ground_since_s = self.t_s
        self.airborne_intent = self.p.behaviour[self.mode] in ("TAKEOFF", "MISSION")
        self.mis_seq = None
        self.system_status = mavlink.MAV_STATE_ACTIVE
        self.d.reset_ref[self.i] = True
        self.statustext(mavlink.MAV_SEVERITY_INFO, "Arming motors")

    def disarm(self, why: str) -> None:
        self.armed = False
        self.airborne_intent = False
        self.flying = False
        self.system_status = mavlink.MAV_STATE_STANDBY
        self.gcs_failsafe = False
        self.statustext(mavlink.MAV_SEVERITY_INFO, f"Disarming motors ({why})")

    # ---- the tick ---------------------------------------------------------------------------------------
    def update(self, t_s: float) -> None:
        """Firmware logic for one control tick: ground/air state, failsafes, auto-disarm, the demand row."""
        self.t_s = t_s
        i, d = self.i, self.d
        for reply in self.mission.tick(t_s):  # an upload waiting for an item asks again
            self.send(reply)
        on_ground = bool(self.plant.on_ground[i])
        if not self.armed:
            d.kind[i] = K_OFF
            self.flying = False
            self.landed_state = "on_ground" if on_ground else "in_air"
            return
        b = self.p.behaviour[self.mode]
        # air/ground (the land detector: on the ground for LAND_DETECT_S)
        if on_ground:
            if self.flying and t_s - self.ground_since_s >= LAND_DETECT_S:
                self.flying = False
                self.airborne_intent = False
                self.taking_off = False
                self.statustext(mavlink.MAV_SEVERITY_INFO, "Landed")
                self._on_landed()
                if not self.armed:
                    self.landed_state = "on_ground"
                    d.kind[i] = K_OFF
                    return
        else:
            self.ground_since_s = t_s
            self.flying = True
        if self.taking_off and self.flying and self.sp_kind == "pos" and b == "GUIDED":
            if abs(self.plant.pos_ned_m[i][2] - d.goal_pos_ned_m[i][2]) < 0.1:
                self.taking_off = False
        if not self.flying:
            self.landed_state = "on_ground"
        elif (b == "LAND" or (b == "RTL" and self.rtl_phase >= 3)
              or (b == "MISSION" and self.mis_phase == "land")):
            self.landed_state = "landing"
        elif self.taking_off:
            self.landed_state = "takeoff"
        else:
            self.landed_state = "in_air"
        # auto-disarm on the ground without takeoff
        if not self.flying and not self.airborne_intent:
            delay = self.params["DISARM_DELAY"] if self.p.name == "ardupilot" else self.params["COM_DISARM_PRFLT"]
            if delay > 0 and t_s - max(self.armed_at_s, self.ground_since_s) >= delay:
                self.disarm("auto-disarm")
                d.kind[i] = K_OFF
                return
        self._failsafes(t_s, b)
        b = self.p.behaviour[self.mode]
        self._behave(t_s, b, on_ground)

    def _on_landed(self) -> None:
        b = self.p.behaviour[self.mode]
        if b == "MISSION" and self.mis_phase == "land":
            self._mission_next()
        if self.p.name == "ardupilot":
            if b in ("LAND", "RTL") or (b == "MISSION" and self.mis_phase == "land"):
                self.disarm("landed")
            else:
                self.armed_at_s = self.t_s  # DISARM_DELAY counts from touchdown
        else:
            self.armed_at_s = self.t_s
            self._px4_land_disarm_at = self.t_s + max(0.0, self.params["COM_DISARM_LAND"] - LAND_DETECT_S)

    def _battery_check(self) -> None:
        """Battery: CRITICAL below 10 %, EMERGENCY at 2 % (announced; no action, as ArduPilot's FS_*_ACT = 0)."""
        pct = self.plant.battery_pct[self.i]
        level = 2 if pct <= 2.0 else 1 if pct < 10.0 else 0
        if level > self.battery_warned:
            self.battery_warned = level
            self.statustext(mavlink.MAV_SEVERITY_EMERGENCY if level == 2 else mavlink.MAV_SEVERITY_CRITICAL,
                            f"Battery {'critical' if level == 2 else 'low'}: {pct:.0f}%")
        if self.armed and level:
            self.system_status = mavlink.MAV_STATE_EMERGENCY if level == 2 else max(self.system_status,
                                                                                   mavlink.MAV_STATE_CRITICAL)

    def _failsafes(self, t_s: float, b: str) -> None:
        self._battery_check()
        # PX4 landed auto-disarm (COM_DISARM_LAND counts from touchdown)
        at = self._px4_land_disarm_at
        if at is not None:
            if self.flying or self.params["COM_DISARM_LAND"] <= 0:
                self._px4_land_disarm_at = None
            elif t_s >= at:
                self._px4_land_disarm_at = None
                self.disarm("landed")
                self.d.kind[self.i] = K_OFF
                return
        # setpoint timeout
        if self.sp_kind == "att" and self.att_sp_active:
            if self.p.name == "ardupilot":
                if t_s - self.att_sp_t_s > self.params["GUID_TIMEOUT"]:
                    self.att_sp_active = False
                    d, i = self.d, self.i
                    yaw = float(yaw_of(d.att_q_wxyz[i]))
                    d.att_q_wxyz[i] = from_euler(0.0, 0.0, yaw)
                    d.att_rates_frd_rad_s[i] = 0.0
                    d.att_climb_m_s[i] = 0.0
                    if d.kind[i] == K_ATT:
                        d.reset_ref[i] = True
                    d.kind[i] = K_ATT_CLIMB
                    self.statustext(mavlink.MAV_SEVERITY_WARNING, "Guided setpoint timeout: level, hold alt")
        if b == "OFFBOARD" and t_s - self.sp_t_s > self.params["COM_OF_LOSS_T"]:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, hold")
            self.set_mode("HOLD", announce=False)
            self.offboard_lost_s = t_s
        if self.offboard_lost_s is not None and self.mode == "HOLD" and self.flying:
            if t_s - self.offboard_lost_s >= self.params["QS_OFL_LAND_T"]:
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, land")
                self.set_mode("LAND", announce=False)
        # ground station heartbeat loss
        enable = self.params["FS_GCS_ENABLE"] if self.p.name == "ardupilot" else self.params["NAV_DLL_ACT"]
        timeout = self.params["FS_GCS_TIMEOUT"] if self.p.name == "ardupilot" else self.params["COM_DL_LOSS_T"]
        if self.gcs_seen_s is not None:
            lost = t_s - self.gcs_seen_s > timeout
            action = self.p.gcs_loss_actions.get(int(enable))
            if lost and action and self.flying and not self.gcs_failsafe \
                    and self.p.behaviour[self.mode] != "LAND":  # a landing goes on (PX4 ignores it in LAND)
                self.gcs_failsafe = True
                self.system_status = mavlink.MAV_STATE_CRITICAL
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Failsafe: GCS lost, {action.lower()}")
                if action == "DISARM":
                    self.disarm("GCS lost")
                    self.d.kind[self.i] = K_OFF
                    return
                self.set_mode(action, announce=False)
            elif not lost and self.gcs_failsafe:
                self.gcs_failsafe = False
                self.system_status = mavlink.MAV_STATE_ACTIVE
                self._battery_check()
                self.statustext(mavlink.MAV_SEVERITY_INFO, "GCS link regained")

    def _sticks(self, t_s: float):
        """RC_CHANNELS_OVERRIDE sticks (ArduPilot, within RC_OVERRIDE_TIME): roll, pitch, yaw (rad, rad, rad/s)
        and throttle 0..1; None when no override is active."""
        rc = self.rc_override
        if rc is None:  # (never set on PX4, which has no RC_OVERRIDE_TIME)
            return None
        timeout = self.params["RC_OVERRIDE_TIME"]
        if timeout >= 0 and t_s - self.rc_override_t_s > timeout:
            return None
        ch = [1500 if v in (0, 65535) else min(2000, max(1000, v)) for v in rc[:4]]
        ch[2] = 1000 if rc[2] in (0, 65535) else ch[2]
        lean = math.radians(self.params["ANGLE_MAX"] / 100.0)
        return ((ch[0] - 1500) / 500.0 * lean, (ch[1] - 1500) / 500.0 * lean,
                (ch[3] - 1500) / 500.0 * math.radians(self.params["PILOT_Y_RATE"]), (ch[2] - 1000) / 1000.0)

    def _stick_flight(self, t_s: float, sticks) -> None:
        """STABILIZE: sticks are lean angles and throttle (mid-stick = hover); ALT_HOLD: throttle is a climb rate
        (dead band +-10 % around mid-stick, WPNAV_SPEED_UP / WPNAV_SPEED_DN at the ends)."""
        i, d = self.i, self.d
        roll, pitch, yaw_rate, thr = sticks
        d.yaw_rad[i] = (d.yaw_rad[i] + yaw_rate / self.control_hz + math.pi) % (2 * math.pi) - math.pi
        d.att_q_wxyz[i] = from_euler(roll, pitch, d.yaw_rad[i])
        d.att_rates_frd_rad_s[i] = (0.0, 0.0, yaw_rate)
        if self.mode == "STABILIZE":
            hover = self.params["MOT_THST_HOVER"]
            frac = thr / 0.5 * hover if thr <= 0.5 else hover + (thr - 0.5) / 0.5 * (1.0 - hover)
            d.att_thrust_n[i] = frac * self.airframe.max_collective_thrust_n
            d.kind[i] = K_ATT
            lift = frac > hover * 1.02
        else:
            if thr > 0.6:
                climb = (thr - 0.6) / 0.4 * self.params["WPNAV_SPEED_UP"] / 100.0
            elif thr < 0.4:
                climb = -(0.4 - thr) / 0.4 * self.params["WPNAV_SPEED_DN"] / 100.0
            else:
                climb = 0.0
            if d.kind[i] != K_ATT_CLIMB:
                d.reset_ref[i] = True
            d.att_climb_m_s[i] = climb
            d.kind[i] = K_ATT_CLIMB
            lift = climb > 0.05
        self.sp_kind = "sticks"
        if not self.flying:
            self.airborne_intent = lift

    def _behave(self, t_s: float, b: str, on_ground: bool) -> None:
        i, d = self.i, self.d
        if self.rate_only and self.sp_kind == "att" and self.att_sp_active:
            w = d.att_rates_frd_rad_s[i] / self.control_hz  # q <- q (x) exp(omega dt / 2), body rates
            d.att_q_wxyz[i] = normalize(multiply(d.att_q_wxyz[i], from_rotation_vector(w)))
        if b == "STABILIZE" and self.p.name == "ardupilot":
            sticks = self._sticks(t_s)
            if sticks is not None:
                self._stick_flight(t_s, sticks)
            elif self.sp_kind == "sticks":
                self.sp_kind = None  # override released: level, climb rate 0 (below)
        if not self.flying and not self.airborne_intent:
            d.kind[i] = K_IDLE
            return
        if b in ("POSHOLD",):
            d.kind[i] = K_POS
        elif b in ("GUIDED", "OFFBOARD"):
            if self.sp_kind is None:
                d.kind[i] = K_POS
        elif b in ("ATTITUDE_ONLY", "STABILIZE"):
            if self.sp_kind not in ("att", "sticks"):
                d.att_q_wxyz[i] = from_euler(0.0, 0.0, d.yaw_rad[i])
                d.att_rates_frd_rad_s[i] = 0.0
                d.att_climb_m_s[i] = 0.0
                if d.kind[i] != K_ATT_CLIMB:
                    d.reset_ref[i] = True
                d.kind[i] = K_ATT_CLIMB
                if b == "STABILIZE":
                    self.sp_kind = "level"
        elif b == "TAKEOFF":
            d.kind[i] = K_POS
            if self.flying and abs(self.plant.pos_ned_m[i][2] - d.goal_pos_ned_m[i][2]) < 0.15:
                self.statustext(mavlink.MAV_SEVERITY_INFO, "Takeoff complete")
                self.set_mode("HOLD", announce=False)
        elif b == "LAND":
            self._descend()
        elif b == "RTL":
            if self._return_home():  # over home: both firmwares land inside RTL (the mode stays RTL)
                self._descend()
        elif b == "MISSION":
            self._fly_mission(t_s)

    def _descend(self) -> None:
        """Land where the vehicle is: descend at the landing speed (the land detector ends it)."""
        i, d = self.i, self.d
        d.kind[i] = K_POS
        height = self.plant.home_ned_m[i][2] - self.plant.pos_ned_m[i][2]
        if self.p.name == "ardupilot":
            v = self.params["LAND_SPEED"] / 100.0 if height < 10.0 else self.params["WPNAV_SPEED_DN"] / 100.0
        else:
            v = self.params["MPC_LAND_SPEED"]
        if not d.vel_mode[i]:
            d.goal_pos_ned_m[i] = d.ref_pos_ned_m[i]
        d.vel_mode[i] = True
        d.goal_vel_ned_m_s[i] = (0.0, 0.0, v)
        d.speed_dn_m_s[i] = max(v, 0.1)

    def _return_home(self) -> bool:
        """RTL's climb to the return altitude and flight home, one tick; True once above home (then land)."""
        i, d = self.i, self.d
        d.kind[i] = K_POS
        home = self.plant.home_ned_m[i]
        here = self.plant.pos_ned_m[i]
        rtl_alt = (self.params["RTL_ALT"] / 100.0 if self.p.name == "ardupilot"
                   else self.params["RTL_RETURN_ALT"])
        z_ret = min(here[2], home[2] - rtl_alt) if self.rtl_phase == 0 else d.goal_pos_ned_m[i][2]
        if self.rtl_phase == 0:
            d.goal_pos_ned_m[i] = (here[0], here[1], z_ret)
            self.rtl_phase = 1
        elif self.rtl_phase == 1 and abs(here[2] - d.goal_pos_ned_m[i][2]) < 0.3:
            d.goal_pos_ned_m[i] = (home[0], home[1], d.goal_pos_ned_m[i][2])
            self.rtl_phase = 2
        elif self.rtl_phase == 2 and math.hypot(here[0] - home[0], here[1] - home[1]) < 0.5:
            self.rtl_phase = 3
        return self.rtl_phase == 3

    # ---- missions (AUTO / MISSION) --------------------------------------------------------------------
    def _ned_of(self, item) -> tuple[float, float, float]:
        """A mission item's or DO_REPOSITION's target, world NED (latitude/longitude 0, 0 or NaN: here)."""
        i = self.i
        here = self.plant.pos_ned_m[i]
        lat0, lon0, alt0 = self.home_lat_lon_alt
        lat, lon, z, frame = item
        if lat is None or not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0 and lon == 0):
            north, east = float(here[0]), float(here[1])
        else:
            north, east = (float(x) for x in lla_to_ned(lat, lon, alt0, self.home_lat_lon_alt)[:2])
        if not math.isfinite(z):
            down = float(here[2])
        elif frame in RELATIVE_FRAMES:
            down = float(self.plant.home_ned_m[i][2]) - z
        else:
            down = alt0 - z
        return north, east, down

    def _item_target(self, it: MissionItem) -> tuple[float, float, float]:
        return self._ned_of((it.lat_deg if it.has_position else None, it.lon_deg, it.z, it.frame))

    def _home_item(self) -> MissionItem:
        lat_e7, lon_e7, alt_mm = E.home_position_wire(self.home_lat_lon_alt, self.plant.home_ned_m[self.i])
        return MissionItem(0, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT, 1, 0.0, 0.0, 0.0, 0.0,
                           lat_e7, lon_e7, alt_mm / 1000.0)

    def _on_mission(self, req: D.MissionProtocol) -> None:
        msg = req.msg
        changed = self.mission.changed
        for reply in self.mission.handle(msg, self.t_s, self._home_item):
            self.send(reply)
        if self.mission.changed != changed or msg.get_type() == "MISSION_SET_CURRENT":
            self._mission_restart()

    def _mission_restart(self) -> None:
        """A new mission, a clear or a new current item: the item is (re)started, MISSION_CURRENT announced."""
        self.mis_seq = None
        self.mission_done = False
        self.send(self.mission_current_message())

    def mission_current_message(self):
        m = self.mission
        in_mission = self.p.behaviour[self.mode] == "MISSION"
        if not m.flyable():
            state = mavlink.MISSION_STATE_NO_MISSION
        elif self.mission_done:
            state = mavlink.MISSION_STATE_COMPLETE
        elif in_mission:
            state = mavlink.MISSION_STATE_ACTIVE
        else:
            state = mavlink.MISSION_STATE_NOT_STARTED if m.current == m.first_seq else mavlink.MISSION_STATE_PAUSED
        return E.mission_current(m.current, m.total, state, in_mission)

    def _mission_can_start(self) -> str | None:
        """Why AUTO / MISSION cannot be entered now (None: it can)."""
        items = self.mission.flyable()
        if not any(it.command in NAV_COMMANDS for it in items):
            return "no mission"
        if self.p.name == "ardupilot" and self.armed and not self.flying:
            nxt = next((it for it in items[self.mission.current - self.mission.first_seq:]
                        if it.command in NAV_COMMANDS), None)
            if nxt is None or nxt.command != mavlink.MAV_CMD_NAV_TAKEOFF:
                return "Missing Takeoff Cmd"  # ArduCopter's ModeAuto::init
        return None

    def _mission_next(self) -> None:
        it = self.mission.item(self.mission.current)
        if it is not None and it.command in NAV_COMMANDS:
            self.send(E.mission_item_reached(it.seq))
        self.mission.current += 1
        self.mis_seq = None
        if self.mission.item(self.mission.current) is None:
            self.mission.current = self.mission.first_seq + len(self.mission.flyable())
            self.mission_done = True
            self.statustext(mavlink.MAV_SEVERITY_INFO, "Mission complete")
            last_nav = next((x for x in reversed(self.mission.flyable()) if x.command in NAV_COMMANDS), None)
            last_wp = last_nav is not None and last_nav.command == mavlink.MAV_CMD_NAV_WAYPOINT
            # hold at the last waypoint (reached within its radius: the vehicle comes back to it)
            self.d.goal_pos_ned_m[self.i] = self.mis_goal if last_wp else self.plant.pos_ned_m[self.i]
            self.d.vel_mode[self.i] = False
        self.send(self.mission_current_message())

    def _fly_mission(self, t_s: float) -> None:
        """AUTO (ArduPilot) / MISSION (PX4): fly the current item, then the next, then hold."""
        i, d = self.i, self.d
        d.kind[i] = K_POS
        if self.mission_done:
            return
        it = self.mission.item(self.mission.current)
        if it is None:
            self.mission_done = True
            return
        here = self.plant.pos_ned_m[i]
        if self.mis_seq != it.seq:  # start the item
            self.mis_seq, self.mis_phase, self.mis_until_s = it.seq, "go", math.inf
            d.vel_mode[i] = False
            if it.command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
                if math.isfinite(it.param2) and it.param2 > 0:
                    d.speed_xy_m_s[i] = it.param2
                self._mission_next()
                return
            if it.command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                self.rtl_phase = 0
                if self.p.name == "px4":  # PX4's navigator hands over to AUTO.RTL
                    self.set_mode("RTL")
                    return
            north, east, down = self._item_target(it)
            if it.command == mavlink.MAV_CMD_NAV_TAKEOFF:
                north, east = float(here[0]), float(here[1])
                self.taking_off = True
            elif it.command == mavlink.MAV_CMD_NAV_LAND:
                down = float(here[2])  # fly over the landing point at the present height, then descend
            if not self.flying and it.command in (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_TAKEOFF):
                # on the ground: climb first (PX4 takes off to the item's or MIS_TAKEOFF_ALT, whichever higher)
                floor = self.params.get("MIS_TAKEOFF_ALT", 0.0)
                self.mis_phase = "climb"
                self.mis_goal = (north, east, min(down, float(self.plant.home_ned_m[i][2]) - floor))
                d.goal_pos_ned_m[i] = (float(here[0]), float(here[1]), self.mis_goal[2])
                self.airborne_intent = self.armed
                self.taking_off = True
                return
            self.mis_goal = (north, east, down)
            d.goal_pos_ned_m[i] = self.mis_goal
        gx, gy, gz = self.mis_goal
        if self.mis_phase == "climb":
            if self.flying and abs(here[2] - d.goal_pos_ned_m[i][2]) < 0.15:
                self.taking_off = False
                if it.command == mavlink.MAV_CMD_NAV_TAKEOFF:
                    self._mission_next()
                else:
                    self.mis_phase = "go"
                    d.goal_pos_ned_m[i] = self.mis_goal
            return
        if it.command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:  # ArduPilot: RTL inside AUTO, then land
            if self.mis_phase == "go" and self._return_home():
                self.mis_phase = "land"
            if self.mis_phase == "land":
                self._descend()
            return
        if it.command == mavlink.MAV_CMD_NAV_LAND:
            if self.mis_phase == "go" and math.hypot(here[0] - gx, here[1] - gy) < 0.3:
                self.mis_phase = "land"
            if self.mis_phase == "land":
                self._descend()
            return
        dist = math.dist(tuple(here), (gx, gy, gz))
        if it.command == mavlink.MAV_CMD_NAV_TAKEOFF:
            if abs(here[2] - gz) < 0.15 or here[2] < gz:
                self.taking_off = False
                self._mission_next()
            return
        radius = it.param2 if math.isfinite(it.param2) and it.param2 > 0 else WAYPOINT_RADIUS_M
        if self.mis_phase == "go" and dist < radius:
            hold = it.param1 if math.isfinite(it.param1) and it.param1 > 0 else 0.0
            self.mis_phase, self.mis_until_s = "hold", t_s + hold
        if self.mis_phase == "hold" and t_s >= self.mis_until_s:
            self._mission_next()


def _limit_tilt(q, max_tilt_rad: float):
    """q_wxyz with its tilt (angle of the body z axis from the vertical) scaled down to at most max_tilt_rad."""
    w, x, y, z = q
    cz = 1.0 - 2.0 * (x * x + y * y)
    tilt = math.acos(max(-1.0, min(1.0, cz)))
    if tilt <= max_tilt_rad:
        return q
    roll, pitch, yaw = to_euler(np.asarray(q, dtype=float))
    k = max_tilt_rad / tilt
    return tuple(from_euler(float(roll) * k, float(pitch) * k, float(yaw)))


_HANDLERS = {
    D.ParamRequestList: Vehicle._on_param_request_list,
    D.ParamRequestRead: Vehicle._on_param_request_read,
    D.ParamSet: Vehicle._on_param_set,
    D.DataStreamRequest: Vehicle._on_request_data_stream,
    D.TimesyncRequest: Vehicle._on_timesync,
    D.FileTransferRequest: Vehicle._on_file_transfer_protocol,
    D.MissionProtocol: Vehicle._on_mission,
    D.RcOverride: Vehicle._on_rc_channels_override,
    D.SetModeMessage: Vehicle._on_set_mode,
    D.Command: Vehicle._command,
    D.AttitudeTarget: Vehicle._on_set_attitude_target,
    D.PositionTarget: Vehicle._on_set_position_target_local_ned,
}
"""Typed inbound message (`agents.decode`) -> what the firmware does with it."""

_NEEDS_FINITE = {
    mavlink.MAV_CMD_DO_SET_MODE: (0, 1),
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: (0, 1),
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: (0,),
    mavlink.MAV_CMD_REQUEST_MESSAGE: (0,),
    mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: (0,),
}
"""Command -> the parameters (0-based) it reads as numbers, where NaN is DENIED.  Every other parameter may be
NaN ("unused / keep current"): arming checks its param1 itself (0 or 1), NAV_TAKEOFF's NaN altitude is
MIS_TAKEOFF_ALT on PX4 (refused by ArduCopter), NAV_LAND and NAV_RETURN_TO_LAUNCH read nothing, DO_REPOSITION's
NaN position or yaw keeps the current one (PX4's navigator, ArduCopter's handle_command_int_do_reposition)."""

_COMMANDS = {
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: Vehicle._cmd_arm_disarm,
    mavlink.MAV_CMD_DO_SET_MODE: Vehicle._cmd_set_mode,
    mavlink.MAV_CMD_NAV_TAKEOFF: Vehicle._cmd_takeoff,
    mavlink.MAV_CMD_NAV_LAND: Vehicle._cmd_land,
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: Vehicle._cmd_rtl,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: Vehicle._cmd_set_message_interval,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: Vehicle._cmd_get_message_interval,
    mavlink.MAV_CMD_REQUEST_MESSAGE: Vehicle._cmd_request_message,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: Vehicle._cmd_autopilot_capabilities,
    mavlink.MAV_CMD_GET_HOME_POSITION: Vehicle._cmd_get_home,
    mavlink.MAV_CMD_DO_REPOSITION: Vehicle._cmd_reposition,
    mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: Vehicle._cmd_set_mission_current,
    mavlink.MAV_CMD_MISSION_START: Vehicle._cmd_mission_start,
}
