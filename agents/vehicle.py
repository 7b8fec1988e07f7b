"""One vehicle's firmware, in simulated time: its rooms, the dispatch of what arrives, and the control tick.

A `Vehicle` is cheap Python state; it never touches physics.  Each control tick it writes its row of the
swarm's `ControlDemand` and its goal in the swarm's `flight.onboard.ReferenceShaper`, and the swarm advances every
vehicle at once.  Messages arrive as typed commands and setpoints (`agents.decode`, the MAVLink edge inbound);
replies and telemetry leave as messages built by `agents.encode` (the edge outbound) and packed by the endpoint.

The rooms, one owner per field (each changes another's state only through the owner's methods):

    agents/parameters.py     ParameterTable: the parameters (specs, order, values)
    agents/modes.py          ModesAndArming: mode, armed, pre-arm checks, takeoff flags, system status
    agents/setpoints.py      Setpoints: the SetpointKind, the ground station's setpoint stream, the demand row
    agents/land_detector.py  LandDetector: flying or not, the landed state, the automatic disarms
    agents/failsafes.py      Failsafes: battery, attitude-target timeout, offboard loss, ground station loss
    agents/sticks.py         Sticks: ArduPilot's RC override
    agents/rtl.py            ReturnToLaunch: RTL's phases and the landing descent
    agents/mission_flight.py MissionFlight: what AUTO / MISSION flies from the stored mission
    agents/commands.py       COMMAND_LONG / COMMAND_INT -> actions and MAV_RESULTs

What differs between ArduPilot and PX4 is data on the `Personality` (agents/personality.py); no room branches on
the personality's name.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents import commands
from agents import decode as D
from agents import encode as E
from agents.failsafes import Failsafes
from agents.land_detector import LandDetector
from agents.mavlink_endpoint import MavlinkEndpoint
from agents.mission import MissionItem, MissionStore
from agents.mission_flight import MissionFlight
from agents.modes import ModesAndArming
from agents.parameters import ParameterTable
from agents.personality import AUTO_FLAG_BEHAVIOURS, GUIDED_FLAG_BEHAVIOURS, Behaviour, Personality
from agents.rtl import ReturnToLaunch
from agents.setpoints import ControlDemand, SetpointKind, Setpoints
from agents.sticks import Sticks
from agents.streams import StreamScheduler
from flight.onboard import ReferenceShaper

B = Behaviour
TAKEOFF_DONE_M = 0.1
"""GUIDED's NAV_TAKEOFF is complete within this height of its goal."""
AUTO_TAKEOFF_DONE_M = 0.15
"""PX4's AUTO.TAKEOFF is complete within this height of its goal (then HOLD)."""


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
                 demand: ControlDemand, shaper: ReferenceShaper, plant: PlantView, *, control_hz: float, airframe,
                 home_lat_lon_alt, param_overrides: dict[str, float] | None = None, weights_changed=None,
                 unix_epoch_s: float = 1_767_225_600.0) -> None:
        self.index = index
        self.sysid = sysid
        self.compid = mavlink.MAV_COMP_ID_AUTOPILOT1
        self.personality = personality
        self.endpoint = endpoint
        self.shaper = shaper
        self.plant = plant
        self.airframe = airframe
        self.control_hz = control_hz
        self.home_lat_lon_alt = home_lat_lon_alt
        self.unix_epoch_s = unix_epoch_s
        self._weights_changed = weights_changed
        self.t_s = 0.0
        self.events: list[str] = []
        """STATUSTEXTs sent (for the status log)."""
        self.once: list[int] = []
        """Message ids asked for once (REQUEST_MESSAGE and friends), sent with this tick's telemetry."""
        self.params = ParameterTable(personality, sysid, param_overrides)
        plant.battery_capacity_mah[index] = self.params[personality.capacity_param]
        self.streams = StreamScheduler(personality.default_streams_hz, control_hz)
        for pname, msgids in personality.stream_groups.values():
            self.streams.set_group_hz(msgids, self.params[pname])
        if personality.fast_stream_param is not None:
            self._apply_fast_stream_hz(self.params[personality.fast_stream_param])
        self.mission = MissionStore(home_at_zero=personality.mission_home_at_zero)
        self.modes = ModesAndArming(self)
        self.setpoints = Setpoints(self, demand)
        self.land = LandDetector(self)
        self.failsafes = Failsafes(self)
        self.sticks = Sticks(self)
        self.rtl = ReturnToLaunch(self)
        self.mission_flight = MissionFlight(self, self.mission)
        self.modes.set_mode(self.modes.mode, announce=False)

    # ---- what others read (each field's owner is the room named) --------------------------------------------
    armed = property(lambda self: self.modes.armed)
    mode = property(lambda self: self.modes.mode)
    system_status = property(lambda self: self.modes.system_status)
    flying = property(lambda self: self.land.flying)
    landed_state = property(lambda self: self.land.landed_state)
    link_counters = property(lambda self: self.endpoint.counters)

    # ---- parameters ------------------------------------------------------------------------------------
    def add_params(self, specs, values: dict[str, float]) -> None:
        self.params.add(specs, values)

    def _param_value_msg(self, name: str) -> mavlink.MAVLink_message:
        return E.param_value(name, self.params[name], self.params.specs[name], len(self.params.names),
                             self.params.index(name), self.personality.param_bytewise)

    def set_param(self, name: str, value: float) -> bool:
        """Apply a PARAM_SET; False (value unchanged) when refused."""
        old = self.params.get(name)
        if not self.params.set(name, value, self._apply_param):
            return False
        if self.params.specs[name].reboot and value != old:
            self.statustext(mavlink.MAV_SEVERITY_INFO, f"{name} takes effect after reboot")
        return True

    def _apply_param(self, name: str, old: float) -> bool:
        p = self.personality
        for pname, msgids in p.stream_groups.values():
            if pname == name:
                self.streams.set_group_hz(msgids, self.params[name])
        if name == p.fast_stream_param:
            self._apply_fast_stream_hz(self.params[name])
        elif name.startswith("QS_LQR_") and self._weights_changed is not None:
            return self._weights_changed(self)
        elif name == p.capacity_param:
            self.plant.battery_capacity_mah[self.index] = self.params[name]
        return True

    def _apply_fast_stream_hz(self, hz: float) -> None:
        for m, rate in self.personality.default_streams_hz.items():
            if rate == 50.0:
                self.streams.set_default_hz(m, hz)

    # ---- outgoing --------------------------------------------------------------------------------------
    def send(self, msg) -> None:
        self.endpoint.send(msg)

    def statustext(self, severity: int, text: str) -> None:
        self.events.append(f"{self.t_s:9.3f} s  {text}")
        del self.events[:-20]
        self.send(E.statustext(severity, text))

    def heartbeat_message(self):
        return mavlink.MAVLink_heartbeat_message(*self.heartbeat_fields())

    def heartbeat_fields(self) -> tuple:
        """HEARTBEAT's fields (pymavlink's argument order): what `heartbeat_message` holds."""
        p, mode = self.personality, self.modes.mode
        b = p.behaviour[mode]
        return E.heartbeat_fields(p.autopilot, p.custom_mode(mode), guided=b in GUIDED_FLAG_BEHAVIOURS,
                                  auto=b in AUTO_FLAG_BEHAVIOURS or mode in p.auto_flag_modes,
                                  armed=self.modes.armed, system_status=self.modes.system_status)

    def prearm_ok(self) -> bool:
        """SYS_STATUS's pre-arm health: the checks pass (or the vehicle is armed)."""
        return self.modes.armed or self.modes.prearm_failure() is None

    def home_position_message(self):
        return E.home_position(self.home_lat_lon_alt, self.plant.home_ned_m[self.index], self.t_s)

    def autopilot_version_message(self):
        return E.autopilot_version(self.personality.flight_sw_version, self.sysid, self.personality.param_bytewise)

    def mission_current_message(self):
        return self.mission_flight.current_message()

    # ---- incoming -------------------------------------------------------------------------------------
    def handle(self, msg, addr) -> None:
        """Act on one decoded message (the swarm wraps this so that nothing raised can stop the loop)."""
        mtype = msg.get_type()
        counters = self.endpoint.counters
        if mtype == "HEARTBEAT":
            counters.heartbeats += 1
            hb = D.decode_heartbeat(msg)
            if hb.from_gcs and hb.src_sysid == int(self.params.get("MAV_GCS_SYSID", 255)):
                self.failsafes.gcs_heard(self.t_s)
            return
        if not D.acted_on(mtype):
            return  # a valid message we do not act on (COMMAND_ACK, ...)
        if not D.addressed_to(msg, self.sysid, self.compid):
            counters.not_for_us += 1
            return
        typed = D.decode(msg)
        if isinstance(typed, D.Refused):
            self.refuse(typed.reason)
        elif typed is None:
            counters.ignored += 1  # nothing to do (a TIMESYNC answer, ...)
        else:
            counters.dispatched += 1  # to its handler, which acts or refuses (counted)
            _HANDLERS[type(typed)](self, typed)

    def refuse(self, reason: str = "refused") -> None:
        self.endpoint.counters.refused.add(reason)

    def _on_param_request_list(self, req: D.ParamRequestList) -> None:
        for name in self.params.names:
            self.send(self._param_value_msg(name))

    def _on_param_request_read(self, req: D.ParamRequestRead) -> None:
        if req.index >= 0:
            if req.index < len(self.params.names):
                self.send(self._param_value_msg(self.params.names[req.index]))
            return
        if req.name in self.params.specs:
            self.send(self._param_value_msg(req.name))

    def _on_param_set(self, req: D.ParamSet) -> None:
        spec = self.params.specs.get(req.name)
        if spec is None:
            self.refuse()
            return  # unknown parameter: no reply (as ArduPilot and PX4)
        value = D.param_value_from_wire(req.wire_value, req.wire_type, is_int=spec.is_int,
                                        bytewise=self.personality.param_bytewise)
        if not self.set_param(req.name, value):
            self.refuse()
        self.send(self._param_value_msg(req.name))  # the new value, or the old one when refused

    def _on_request_data_stream(self, req: D.DataStreamRequest) -> None:
        groups = self.personality.stream_groups  # empty on PX4, which ignores the deprecated request
        if req.stream_id != mavlink.MAV_DATA_STREAM_ALL:
            groups = {k: v for k, v in groups.items() if k == req.stream_id}
        for pname, msgids in groups.values():
            self.params.store(pname, min(req.rate_hz, 400.0))
            self.streams.set_group_hz(msgids, self.params[pname])

    def _on_timesync(self, req: D.TimesyncRequest) -> None:
        # tc1 is the vehicle's time when the answer leaves (as an autopilot's clock at the reply): messages are
        # handled at the start of a step, before update() (self.t_s is still the previous step's time), and the
        # answer goes out in this step's flush with the telemetry stamped at the step's end, two periods on.
        # Answering self.t_s biased a ground station's TIMESYNC estimate by -1.7 control periods (-8.4 ms at
        # 200 Hz, python -m bench.bench_clock).
        self.send(E.timesync(self.t_s + 2.0 / self.control_hz, req.ts1))

    def _on_file_transfer_protocol(self, req: D.FileTransferRequest) -> None:
        self.send(E.ftp_nak(req))  # MAVFTP is not implemented: the clients fall back to PARAM_*

    def _on_set_mode(self, req: D.SetModeMessage) -> None:
        name = self.personality.decode_set_mode(req.base_mode, req.custom_mode)
        if name is None or not self.modes.request_mode(name):
            self.refuse()

    def _home_item(self) -> MissionItem:
        lat, lon, alt = E.home_lat_lon_alt(self.home_lat_lon_alt, self.plant.home_ned_m[self.index])
        return MissionItem(0, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT, 1, 0.0, 0.0, 0.0, 0.0, lat, lon,
                           alt)

    def _on_mission(self, req: D.MissionProtocol) -> None:
        msg = req.msg
        changed = self.mission.changed
        for reply in self.mission.handle(msg, self.t_s, self._home_item):
            self.send(reply)
        if self.mission.changed != changed or msg.get_type() == "MISSION_SET_CURRENT":
            self.mission_flight.restart()

    # ---- the tick ---------------------------------------------------------------------------------------
    def update(self, t_s: float) -> None:
        """Firmware logic for one control tick: ground/air state, failsafes, auto-disarm, the demand row."""
        self.t_s = t_s
        i = self.index
        modes, land, sp = self.modes, self.land, self.setpoints
        for reply in self.mission.tick(t_s):  # an upload waiting for an item asks again
            self.send(reply)
        on_ground = bool(self.plant.on_ground[i])
        if not modes.armed:
            sp.off()
            land.disarmed(on_ground)
            return
        b = modes.behaviour
        if land.touch(t_s, on_ground):  # the land detector: on the ground for LAND_DETECT_S
            modes.landed()
            self.statustext(mavlink.MAV_SEVERITY_INFO, "Landed")
            self._on_landed()
            if not modes.armed:
                land.settle_on_ground()
                sp.off()
                return
        if modes.taking_off and land.flying and sp.kind is SetpointKind.POSITION and b is B.GUIDED:
            if abs(self.plant.pos_ned_m[i][2] - self.shaper.goal_pos_ned_m[i][2]) < TAKEOFF_DONE_M:
                modes.set_taking_off(False)
        land.classify(landing=b is B.LAND or (b is B.RTL and self.rtl.landing)
                      or (b is B.MISSION and self.mission_flight.landing), taking_off=modes.taking_off)
        if not land.flying and not modes.airborne_intent and land.preflight_disarm_due(t_s, modes.armed_at_s):
            modes.disarm("auto-disarm")
            sp.off()
            return
        self.failsafes.check(t_s, b)
        self._behave(t_s, modes.behaviour)

    def _on_landed(self) -> None:
        b = self.modes.behaviour
        mission_landing = b is B.MISSION and self.mission_flight.landing
        if mission_landing:
            self.mission_flight.next_item()
        if self.personality.land_disarm_param is None:  # ArduCopter: disarm at once after a landing
            if b in (B.LAND, B.RTL) or mission_landing:
                self.modes.disarm("landed")
            else:
                self.modes.restart_disarm_timer()  # DISARM_DELAY counts from touchdown
        else:
            self.modes.restart_disarm_timer()
            self.land.disarm_after_landing(self.t_s)

    def _behave(self, t_s: float, b: Behaviour) -> None:
        modes, sp = self.modes, self.setpoints
        sp.integrate_rates()
        if b is B.STABILIZE and self.personality.takes_rc_override:
            sticks = self.sticks.read(t_s)
            if sticks is not None:
                self.sticks.fly(sticks)
            else:
                sp.release_sticks()  # override released: level, climb rate 0 (below)
        if not self.land.flying and not modes.airborne_intent:
            sp.idle()
            return
        if b is B.POSHOLD:
            sp.fly_position()
        elif b in (B.GUIDED, B.OFFBOARD):
            if sp.kind is SetpointKind.NONE:
                sp.fly_position()
        elif b in (B.ATTITUDE_ONLY, B.STABILIZE):
            sp.level(b)
        elif b is B.TAKEOFF:
            sp.fly_position()
            i = self.index
            if self.land.flying and abs(self.plant.pos_ned_m[i][2] - self.shaper.goal_pos_ned_m[i][2]) \
                    < AUTO_TAKEOFF_DONE_M:
                self.statustext(mavlink.MAV_SEVERITY_INFO, "Takeoff complete")
                modes.set_mode(self.personality.navigator_hold_mode, announce=False)
        elif b is B.LAND:
            self.rtl.descend()
        elif b is B.RTL:
            if self.rtl.fly_home():  # over home: both firmwares land inside RTL (the mode stays RTL)
                self.rtl.descend()
        elif b is B.MISSION:
            self.mission_flight.fly(t_s)


_HANDLERS = {
    D.ParamRequestList: Vehicle._on_param_request_list,
    D.ParamRequestRead: Vehicle._on_param_request_read,
    D.ParamSet: Vehicle._on_param_set,
    D.DataStreamRequest: Vehicle._on_request_data_stream,
    D.TimesyncRequest: Vehicle._on_timesync,
    D.FileTransferRequest: Vehicle._on_file_transfer_protocol,
    D.MissionProtocol: Vehicle._on_mission,
    D.RcOverride: lambda v, rc: v.sticks.on_override(rc),
    D.SetModeMessage: Vehicle._on_set_mode,
    D.Command: commands.execute,
    D.AttitudeTarget: lambda v, sp: v.setpoints.on_attitude_target(sp),
    D.PositionTarget: lambda v, sp: v.setpoints.on_position_target(sp),
}
"""Typed inbound message (`agents.decode`) -> what the firmware does with it."""
