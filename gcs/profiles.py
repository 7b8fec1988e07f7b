"""Vehicle profiles: how to set up, engage, arm and command an ArduPilot or a PX4 vehicle (REFERENCE.md).

Chosen from the HEARTBEAT's autopilot field.  Both are commanded with SET_ATTITUDE_TARGET (quaternion body ->
NED, normalised collective thrust); they differ in the rest:

ArduPilot (Copter)
    GUIDED_NOGPS (20) takes attitude targets without a position estimate.  Thrust is a climb-rate demand unless
    GUID_OPTIONS bit 3 is set, so the setup reads GUID_OPTIONS, sets bit 3 through PARAM_SET and checks the
    echo (a refused set echoes the old value).  Modes by DO_SET_MODE(CUSTOM_MODE_ENABLED, number).
PX4
    OFFBOARD needs setpoints above 2 Hz for more than 1 s before the switch: the mission streams level, zero-
    thrust setpoints to a PX4 vehicle while it waits (the commander commands every vehicle from setup on), then switches.  Modes by
    DO_SET_MODE(base, main mode, sub mode); custom_mode packs main mode in bits 16..23, sub mode in 24..31.

Newtons -> normalised thrust: thrust_n / max_thrust_n, clipped to [0, 1].  The maximum collective thrust is
read from the vehicle where it says (hover throttle MOT_THST_HOVER on ArduPilot, MPC_THR_HOVER on PX4, with
max = m g / hover for the configured mass), else configured (by default the model airframe's).
"""
from __future__ import annotations

import math
import struct

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.fleet import Vehicle
from gcs.station import Station
from gcs.tasks import ProcedureFailed, StepTimeout
from model.modes import ARDUPILOT_COPTER_MODES, PX4_MAIN_AUTO, PX4_MODES, px4_mode_parts

# attitude target type_mask bits
IGNORE_BODY_RATES = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                     | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                     | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)

GUID_OPTIONS_THRUST_BIT = 1 << 3
INT_PARAM_TYPES = frozenset({mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_UINT8, mavlink.MAV_PARAM_TYPE_INT16,
                             mavlink.MAV_PARAM_TYPE_UINT16, mavlink.MAV_PARAM_TYPE_INT32,
                             mavlink.MAV_PARAM_TYPE_UINT32})


class Profile:
    name = "generic"
    control_mode = ""
    land_mode = ""
    hold_mode = ""
    hover_param = ""
    gcs_loss_param = ""
    """The GCS-loss failsafe's action parameter (only GCS HEARTBEATs refresh it) and its value for 'land'."""
    gcs_loss_land = 0
    gcs_loss_timeout_param = ""
    int_params_bytewise = False
    """PX4 sends an integer parameter's bytes in PARAM_VALUE's float (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)."""

    def __init__(self, max_thrust_n: float, mass_kg: float, gravity_m_s2: float = 9.80665) -> None:
        if not (math.isfinite(max_thrust_n) and max_thrust_n > 0):
            raise ValueError(f"max thrust must be positive, got {max_thrust_n!r}")
        self.max_thrust_n = float(max_thrust_n)
        self.mass_kg = mass_kg
        self.gravity_m_s2 = gravity_m_s2
        self.gcs_loss_was: int | None = None  # the GCS-loss failsafe value found at setup
        self.gcs_loss_timeout_s = math.nan

    # ---- modes -----------------------------------------------------------------------------------
    def mode_params(self, mode: str) -> tuple[float, ...]:
        raise NotImplementedError

    def mode_name(self, v: Vehicle) -> str:
        raise NotImplementedError

    def in_mode(self, v: Vehicle, mode: str) -> bool:
        return self.mode_name(v) == mode.upper()

    def modes(self) -> list[str]:
        raise NotImplementedError

    def set_mode(self, st: Station, v: Vehicle, mode: str, timeout_s: float = 4.0):
        mode = mode.upper()
        if mode not in self.modes():
            raise ProcedureFailed(f"vehicle {v.sysid}: unknown {self.name} mode {mode!r}")
        yield from st.command(v, mavlink.MAV_CMD_DO_SET_MODE, self.mode_params(mode), f"mode {mode}",
                              timeout_s=timeout_s)
        yield from st.wait_for(lambda: self.in_mode(v, mode), timeout_s,
                               f"vehicle {v.sysid} to report mode {mode} in its HEARTBEAT")

    # ---- procedures ------------------------------------------------------------------------------
    def setup(self, st: Station, v: Vehicle, control_hz: float, telemetry_hz: float):
        """Stream requests (and the profile's parameters)."""
        streams = [
            (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, control_hz, True),
            # attitude is not fed back by the GCS (the loop onboard closes it): telemetry rate, for logs/plots
            (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, min(control_hz, telemetry_hz), True),
            (mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, telemetry_hz, False),
            # the vehicle's own attitude target: tells another sender's setpoints from ours (gcs.trust)
            (mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET, min(10.0, telemetry_hz), False),
            (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 2.0, False),
            (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0, False),
        ]
        for msg_id, hz, required in streams:
            name = mavlink.mavlink_map[msg_id].msgname
            accept = (mavlink.MAV_RESULT_ACCEPTED,) if required else tuple(RESULTS_ANY)
            try:
                yield from st.command(v, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, 1e6 / hz),
                                      f"SET_MESSAGE_INTERVAL {name} {hz:g} Hz", accept=accept)
            except StepTimeout:
                if required:
                    raise
        yield from self.read_home(st, v)
        yield from self.read_max_thrust(st, v)

    def read_home(self, st: Station, v: Vehicle):
        """HOME_POSITION (REQUEST_MESSAGE 242), which places the vehicle's local frame in the fleet's."""
        fleet = st.fleet
        yield from st.command(v, mavlink.MAV_CMD_REQUEST_MESSAGE, (mavlink.MAVLINK_MSG_ID_HOME_POSITION,),
                              "REQUEST_MESSAGE HOME_POSITION", accept=tuple(RESULTS_ANY))
        if v.acks[mavlink.MAV_CMD_REQUEST_MESSAGE].result != mavlink.MAV_RESULT_ACCEPTED:
            yield from st.command(v, mavlink.MAV_CMD_GET_HOME_POSITION, (), "GET_HOME_POSITION")
        yield from st.wait_for(lambda: fleet.home_known[v.slot] > 0, 3.0, f"vehicle {v.sysid} HOME_POSITION",
                               lambda: st.send_command_long(v, mavlink.MAV_CMD_REQUEST_MESSAGE,
                                                            (mavlink.MAVLINK_MSG_ID_HOME_POSITION,)), 1.0)

    def read_max_thrust(self, st: Station, v: Vehicle):
        if not self.hover_param:
            return
        try:
            yield from st.param_read(v, self.hover_param, timeout_s=1.0)
        except StepTimeout:
            return
        hover = v.params[self.hover_param].value
        if 0.05 < hover < 0.95:
            self.max_thrust_n = self.mass_kg * self.gravity_m_s2 / hover

    def engage(self, st: Station, v: Vehicle):
        yield from self.set_mode(st, v, self.control_mode)

    # ---- parameters ------------------------------------------------------------------------------
    def param_value(self, v: Vehicle, name: str) -> float:
        """A parameter's echoed value, decoded by its type (PX4's integers travel byte-wise)."""
        e = v.params[name]
        if self.int_params_bytewise and e.param_type in INT_PARAM_TYPES:
            return float(struct.unpack("<i", struct.pack("<f", e.value))[0])
        return float(e.value)

    def int_param(self, v: Vehicle, name: str) -> int:
        return int(round(self.param_value(v, name)))

    def int_wire(self, value: int, param_type: int) -> float:
        if self.int_params_bytewise and param_type in INT_PARAM_TYPES:
            return struct.unpack("<f", struct.pack("<i", int(value)))[0]
        return float(value)

    def set_gcs_loss_failsafe(self, st: Station, v: Vehicle):
        """Set the vehicle's GCS-loss failsafe to land (ArduPilot FS_GCS_ENABLE = 5, PX4 NAV_DLL_ACT = 3), of
        the type the vehicle reports, checked in the PARAM_VALUE echo; read its timeout (kept as it is)."""
        name = self.gcs_loss_param
        try:
            yield from st.param_read(v, name, timeout_s=3.0)
        except StepTimeout:
            raise ProcedureFailed(f"vehicle {v.sysid} has no {name} (--keep-failsafes does without it)") from None
        self.gcs_loss_was = self.int_param(v, name)
        if self.gcs_loss_was != self.gcs_loss_land:
            ptype = v.params[name].param_type
            yield from st.param_set(v, name, self.int_wire(self.gcs_loss_land, ptype), ptype)
            got = self.int_param(v, name)
            if got != self.gcs_loss_land:
                raise ProcedureFailed(f"vehicle {v.sysid} refused {name}={self.gcs_loss_land} (echoed {got})")
        try:
            yield from st.param_read(v, self.gcs_loss_timeout_param, timeout_s=2.0)
            self.gcs_loss_timeout_s = self.param_value(v, self.gcs_loss_timeout_param)
        except StepTimeout:
            pass

    def gcs_loss_text(self) -> str:
        t = self.gcs_loss_timeout_s
        return (f"{self.gcs_loss_param}={self.gcs_loss_land}" + (f" after {t:g} s" if math.isfinite(t) else "")
                + (f" (was {self.gcs_loss_was})" if self.gcs_loss_was not in (None, self.gcs_loss_land) else ""))

    def arm(self, st: Station, v: Vehicle, arm: bool = True, force: bool = False, timeout_s: float = 4.0):
        magic = (2989.0 if arm else 21196.0) if force else 0.0
        yield from st.command(v, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if arm else 0.0, magic),
                              "arm" if arm else "disarm", timeout_s=timeout_s)
        yield from st.wait_for(lambda: v.armed == arm, timeout_s,
                               f"vehicle {v.sysid} to report {'armed' if arm else 'disarmed'}")

    # ---- setpoints -------------------------------------------------------------------------------
    def thrust_normalised(self, thrust_n: float) -> float:
        u = float(thrust_n) / self.max_thrust_n
        return 0.0 if not u > 0.0 else (1.0 if u > 1.0 else u)  # NaN -> 0

    def attitude_target(self, st: Station, v: Vehicle, time_boot_ms: int, q_wxyz, thrust_norm: float,
                        omega_frd_rad_s=None) -> mavlink.MAVLink_set_attitude_target_message:
        return st.mav.set_attitude_target_encode(*self.attitude_target_fields(v, time_boot_ms, q_wxyz, thrust_norm,
                                                                              omega_frd_rad_s))

    def attitude_target_fields(self, v: Vehicle, time_boot_ms: int, q_wxyz, thrust_norm: float,
                               omega_frd_rad_s=None) -> tuple:
        """SET_ATTITUDE_TARGET's fields in pymavlink's argument order (time_boot_ms, target_system,
        target_component, type_mask, q, the three body rates, thrust): the quaternion made unit, the body rates
        ignored unless given."""
        q = [float(c) for c in q_wxyz]
        n = math.sqrt(sum(c * c for c in q))
        q = [c / n for c in q]
        if omega_frd_rad_s is None:
            mask, rates = IGNORE_BODY_RATES, (0.0, 0.0, 0.0)
        else:
            mask, rates = 0, tuple(float(w) for w in omega_frd_rad_s)
        return (int(time_boot_ms) & 0xFFFFFFFF, v.sysid, v.compid, mask, q, rates[0], rates[1], rates[2],
                float(thrust_norm))


RESULTS_ANY = (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_DENIED,
               mavlink.MAV_RESULT_UNSUPPORTED, mavlink.MAV_RESULT_FAILED)


class ArduPilotProfile(Profile):
    name = "ArduPilot"
    control_mode = "GUIDED_NOGPS"
    land_mode = "LAND"
    hold_mode = "LOITER"
    hover_param = "MOT_THST_HOVER"
    gcs_loss_param = "FS_GCS_ENABLE"
    gcs_loss_land = 5  # "Always Land" (ArduCopter's FS_GCS_ENABLE_ALWAYS_LAND)
    gcs_loss_timeout_param = "FS_GCS_TIMEOUT"

    def modes(self) -> list[str]:
        return list(ARDUPILOT_COPTER_MODES)

    def mode_params(self, mode: str) -> tuple[float, ...]:
        return (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(ARDUPILOT_COPTER_MODES[mode]))

    def mode_name(self, v: Vehicle) -> str:
        for name, number in ARDUPILOT_COPTER_MODES.items():
            if number == v.custom_mode:
                return name
        return f"MODE({v.custom_mode})"

    def setup(self, st: Station, v: Vehicle, control_hz: float, telemetry_hz: float):
        yield from super().setup(st, v, control_hz, telemetry_hz)
        # GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is thrust, not a climb-rate demand
        yield from st.param_read(v, "GUID_OPTIONS", timeout_s=3.0)
        current = int(v.params["GUID_OPTIONS"].value)
        if not current & GUID_OPTIONS_THRUST_BIT:
            yield from st.param_set(v, "GUID_OPTIONS", float(current | GUID_OPTIONS_THRUST_BIT),
                                    mavlink.MAV_PARAM_TYPE_INT32)
        if not int(v.params["GUID_OPTIONS"].value) & GUID_OPTIONS_THRUST_BIT:
            raise ProcedureFailed(f"vehicle {v.sysid} did not take GUID_OPTIONS bit 3 (thrust as thrust)")


class Px4Profile(Profile):
    name = "PX4"
    control_mode = "OFFBOARD"
    land_mode = "LAND"
    hold_mode = "HOLD"
    hover_param = "MPC_THR_HOVER"
    gcs_loss_param = "NAV_DLL_ACT"
    gcs_loss_land = 3  # Land mode (PX4's gcs_connection_loss_failsafe_mode::Land_mode)
    gcs_loss_timeout_param = "COM_DL_LOSS_T"
    int_params_bytewise = True
    stream_before_engage_s = 1.5

    def modes(self) -> list[str]:
        return list(PX4_MODES)

    def mode_params(self, mode: str) -> tuple[float, ...]:
        main, sub = PX4_MODES[mode]
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        return (float(base), float(main), float(sub))

    def mode_name(self, v: Vehicle) -> str:
        main, sub = px4_mode_parts(v.custom_mode)
        for name, (m, s) in PX4_MODES.items():
            if m == main and (m != PX4_MAIN_AUTO or s == sub):
                return name
        return f"MODE({main}.{sub})"

    engage_attempts = 3

    def engage(self, st: Station, v: Vehicle):
        """Stream setpoints, then switch to OFFBOARD.  PX4 answers TEMPORARILY_REJECTED while it has not seen
        a > 2 Hz stream for 1 s (a gap on a loaded machine restarts its count): keep streaming and ask again,
        up to `engage_attempts` times; any other refusal ends the procedure at once."""
        # the commander streams setpoints from setup on (gcs/commander.py: idle on the ground), before this starts
        for attempt in range(self.engage_attempts):
            t0 = st.fleet.t_s
            yield from st.wait_for(lambda: st.fleet.t_s - t0 >= self.stream_before_engage_s,
                                   self.stream_before_engage_s + 2.0,
                                   f"vehicle {v.sysid}: {self.stream_before_engage_s:g} s of setpoints before OFFBOARD")
            try:
                yield from super().engage(st, v)
                return
            except ProcedureFailed:
                ack = v.acks.get(mavlink.MAV_CMD_DO_SET_MODE)
                if ack is None or ack.result != mavlink.MAV_RESULT_TEMPORARILY_REJECTED \
                        or attempt == self.engage_attempts - 1:
                    raise


def profile_for(v: Vehicle, max_thrust_n: float, mass_kg: float) -> Profile:
    if v.autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return Px4Profile(max_thrust_n, mass_kg)
    return ArduPilotProfile(max_thrust_n, mass_kg)
