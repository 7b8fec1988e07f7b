"""What differs between an ArduPilot and a PX4 vehicle on the wire: mode tables, default streams, parameters,
setpoint semantics.  Pure data and pure functions (no I/O, no clocks, no mutable module state).

Sources (../shared/REFERENCE.md): ArduCopter mode numbers and stream groups (GCS_Mavlink.cpp), its parameters
(GUID_TIMEOUT, GUID_OPTIONS, FS_GCS_*, WPNAV_*, LAND_SPEED, DISARM_DELAY, SRn_*); PX4's custom_mode packing
(px4_custom_mode.h: main mode in bits 16..23, sub mode in bits 24..31) and parameters (COM_OF_LOSS_T,
COM_DISARM_LAND, NAV_DLL_ACT, MIS_TAKEOFF_ALT, MPC_*).
"""
from __future__ import annotations

import dataclasses

from pymavlink.dialects.v20 import ardupilotmega as mavlink

# ---- message ids used as stream keys ---------------------------------------------------------------------
MSG_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
MSG_SYS_STATUS = mavlink.MAVLINK_MSG_ID_SYS_STATUS
MSG_SYSTEM_TIME = mavlink.MAVLINK_MSG_ID_SYSTEM_TIME
MSG_ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
MSG_ATTITUDE_QUATERNION = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
MSG_LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
MSG_GLOBAL_POSITION_INT = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
MSG_SERVO_OUTPUT_RAW = mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW
MSG_ATTITUDE_TARGET = mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET
MSG_BATTERY_STATUS = mavlink.MAVLINK_MSG_ID_BATTERY_STATUS
MSG_HOME_POSITION = mavlink.MAVLINK_MSG_ID_HOME_POSITION
MSG_EXTENDED_SYS_STATE = mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
MSG_VFR_HUD = mavlink.MAVLINK_MSG_ID_VFR_HUD
MSG_AUTOPILOT_VERSION = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
MSG_GPS_RAW_INT = mavlink.MAVLINK_MSG_ID_GPS_RAW_INT
MSG_EKF_STATUS_REPORT = mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT
MSG_MISSION_CURRENT = mavlink.MAVLINK_MSG_ID_MISSION_CURRENT

STREAMABLE = (
    MSG_HEARTBEAT, MSG_SYS_STATUS, MSG_SYSTEM_TIME, MSG_ATTITUDE, MSG_ATTITUDE_QUATERNION, MSG_LOCAL_POSITION_NED,
    MSG_GLOBAL_POSITION_INT, MSG_SERVO_OUTPUT_RAW, MSG_ATTITUDE_TARGET, MSG_BATTERY_STATUS, MSG_HOME_POSITION,
    MSG_EXTENDED_SYS_STATE, MSG_VFR_HUD, MSG_GPS_RAW_INT, MSG_EKF_STATUS_REPORT, MSG_MISSION_CURRENT,
)
"""Messages the telemetry scheduler can send periodically (any of them via SET_MESSAGE_INTERVAL)."""

ONCE_ONLY = (MSG_AUTOPILOT_VERSION,)
"""Messages REQUEST_MESSAGE can ask for that are never streamed."""

# ArduPilot stream groups (REQUEST_DATA_STREAM stream id -> SRn_ parameter, messages).  ATTITUDE_QUATERNION and
# ATTITUDE_TARGET belong to no group: only SET_MESSAGE_INTERVAL / REQUEST_MESSAGE reach them.
ARDUPILOT_STREAM_GROUPS: dict[int, tuple[str, tuple[int, ...]]] = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("SR0_EXT_STAT", (MSG_SYS_STATUS, MSG_GPS_RAW_INT,
                                                               MSG_MISSION_CURRENT)),
    mavlink.MAV_DATA_STREAM_POSITION: ("SR0_POSITION", (MSG_GLOBAL_POSITION_INT, MSG_LOCAL_POSITION_NED)),
    mavlink.MAV_DATA_STREAM_RC_CHANNELS: ("SR0_RC_CHAN", (MSG_SERVO_OUTPUT_RAW,)),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("SR0_EXTRA1", (MSG_ATTITUDE,)),
    mavlink.MAV_DATA_STREAM_EXTRA2: ("SR0_EXTRA2", (MSG_VFR_HUD,)),
    mavlink.MAV_DATA_STREAM_EXTRA3: ("SR0_EXTRA3", (MSG_SYSTEM_TIME, MSG_BATTERY_STATUS, MSG_EXTENDED_SYS_STATE,
                                                   MSG_EKF_STATUS_REPORT)),
}

# ---- PX4 mode packing -------------------------------------------------------------------------------------
PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO = 1, 2, 3, 4
PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED = 5, 6, 7
PX4_SUB_AUTO_READY, PX4_SUB_AUTO_TAKEOFF, PX4_SUB_AUTO_LOITER, PX4_SUB_AUTO_MISSION = 1, 2, 3, 4
PX4_SUB_AUTO_RTL, PX4_SUB_AUTO_LAND = 5, 6


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode: main mode in bits 16..23, sub mode in bits 24..31."""
    return (int(main_mode) & 0xFF) << 16 | (int(sub_mode) & 0xFF) << 24


# ---- parameters -------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """One onboard parameter: name (<= 16 chars), default, type, accepted range (inclusive), meaning."""

    name: str
    default: float
    is_int: bool = False
    min: float = float("-inf")
    max: float = float("inf")
    doc: str = ""
    reboot: bool = False
    """The value is stored at once but acts only after a reboot (as SYSID_THISMAV / MAV_SYS_ID)."""
    int_type: int = mavlink.MAV_PARAM_TYPE_INT32
    """An integer parameter's MAV_PARAM_TYPE, the firmware's own (ArduPilot's AP_Int8 / AP_Int16 / AP_Int32;
    PX4 has INT32 only)."""

    def __post_init__(self) -> None:
        if not 0 < len(self.name) <= 16:
            raise ValueError(f"parameter name {self.name!r} must have 1..16 characters")

    @property
    def mav_type(self) -> int:
        return self.int_type if self.is_int else mavlink.MAV_PARAM_TYPE_REAL32

    def accepts(self, value: float) -> bool:
        if value != value or value in (float("inf"), float("-inf")):
            return False
        if self.is_int and value != int(value):
            return False
        return self.min <= value <= self.max


_INT8, _INT16 = mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_INT16


def _p(name, default, is_int=False, lo=float("-inf"), hi=float("inf"), doc="", reboot=False,
       int_type=mavlink.MAV_PARAM_TYPE_INT32) -> ParamSpec:
    return ParamSpec(name, float(default), is_int, float(lo), float(hi), doc, reboot, int_type)


# ---- the personality --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Personality:
    """Everything that differs between the two autopilots, as data.

    ``modes`` maps our mode names to the personality's custom_mode numbers; ``behaviour`` maps each mode name
    to the flight behaviour the firmware runs (see `agents.vehicle`): POSHOLD, GUIDED, ATTITUDE_ONLY, LAND,
    RTL, TAKEOFF, OFFBOARD, STABILIZE.
    """

    name: str
    autopilot: int
    modes: dict[str, int]
    behaviour: dict[str, str]
    boot_mode: str
    hold_mode: str
    """The mode a failsafe falls back to when it holds (ArduPilot: GUIDED keeps the mode; PX4: HOLD)."""
    land_mode: str
    default_streams_hz: dict[int, float]
    params: tuple[ParamSpec, ...]
    sysid_param: str
    capacity_param: str
    """The battery capacity parameter, mAh (ArduPilot BATT_CAPACITY, an integer; PX4 BAT1_CAPACITY, a float)."""
    param_bytewise: bool
    """PX4 sends INT32 parameters byte-wise in the float field; ArduPilot casts them (MAVLink param protocol)."""
    flight_sw_version: int
    attitude_modes: tuple[str, ...]
    """Modes in which SET_ATTITUDE_TARGET is acted on."""
    position_target_modes: tuple[str, ...]
    """Modes in which SET_POSITION_TARGET_LOCAL_NED is acted on."""
    gcs_loss_actions: dict[int, str] = dataclasses.field(default_factory=dict)
    """GCS-loss failsafe parameter value -> a mode name, or DISARM (motors stop); values not listed: no action."""

    def custom_mode(self, mode_name: str) -> int:
        return self.modes[mode_name]

    def mode_name(self, custom_mode: int) -> str | None:
        for name, num in self.modes.items():
            if num == custom_mode:
                return name
        return None

    def decode_do_set_mode(self, param1: float, param2: float, param3: float) -> str | None:
        """MAV_CMD_DO_SET_MODE (or SET_MODE) -> our mode name, None when unknown.

        ArduPilot: param1 has MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 is the Copter mode number.
        PX4: param1 base mode (custom flag set), param2 main mode, param3 sub mode.
        """
        if not int(param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        if self.name == "px4":
            main, sub = int(param2), int(param3)
            if main == PX4_MAIN_AUTO and sub == 0:
                sub = PX4_SUB_AUTO_LOITER
            return self.mode_name(px4_custom_mode(main, sub))
        return self.mode_name(int(param2))

    def param_specs(self) -> dict[str, ParamSpec]:
        return {p.name: p for p in self.params}


def _version(major: int, minor: int, patch: int) -> int:
    return (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL


_COMMON_PARAMS = (
    _p("QS_HOME_LAT", 47.397742, False, -90, 90, "home latitude, deg (GLOBAL_POSITION_INT origin)", reboot=True),
    _p("QS_HOME_LON", 8.545594, False, -180, 180, "home longitude, deg", reboot=True),
    _p("QS_HOME_ALT", 488.0, False, -500, 9000, "home altitude AMSL, m", reboot=True),
)

ARDUPILOT = Personality(
    name="ardupilot",
    autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
    modes={"STABILIZE": 0, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17,
           "GUIDED_NOGPS": 20},
    behaviour={"STABILIZE": "STABILIZE", "ALT_HOLD": "STABILIZE", "AUTO": "MISSION", "GUIDED": "GUIDED",
               "LOITER": "POSHOLD", "BRAKE": "POSHOLD", "RTL": "RTL", "LAND": "LAND",
               "GUIDED_NOGPS": "ATTITUDE_ONLY"},
    boot_mode="STABILIZE",
    hold_mode="GUIDED",
    land_mode="LAND",
    default_streams_hz={MSG_HEARTBEAT: 1.0},
    params=(
        _p("MOT_THST_HOVER", 0.5, False, 0.125, 0.6875, "hover thrust, normalised (from the airframe)"),
        _p("SYSID_THISMAV", 1, True, 1, 255, "this vehicle's MAVLink system id", reboot=True, int_type=_INT16),
        _p("MAV_GCS_SYSID", 255, True, 1, 255, "ground station sysid whose HEARTBEATs refresh the GCS failsafe",
           int_type=_INT16),
        _p("ARMING_CHECK", 1, True, 0, 0x7FFFFFFF, "pre-arm checks: 0 none, otherwise all of ours"),
        _p("GUID_TIMEOUT", 3.0, False, 0.1, 5.0, "s without SET_ATTITUDE_TARGET before GUIDED levels and holds"),
        _p("GUID_OPTIONS", 0, True, 0, 2047, "bit 3 (8): SET_ATTITUDE_TARGET thrust is normalised thrust"),
        _p("WPNAV_SPEED", 500, False, 20, 2000, "horizontal speed of guided/RTL moves, cm/s"),
        _p("WPNAV_SPEED_UP", 250, False, 10, 1000, "climb rate at thrust 1 (climb-rate semantics), cm/s"),
        _p("WPNAV_SPEED_DN", 150, False, 10, 500, "descent rate at thrust 0 (climb-rate semantics), cm/s"),
        _p("LAND_SPEED", 50, True, 30, 200, "final descent rate of LAND, cm/s", int_type=_INT16),
        _p("RTL_ALT", 1500, True, 30, 300000, "RTL return altitude, cm"),
        _p("ANGLE_MAX", 3000, True, 1000, 8000, "largest lean angle, cdeg", int_type=_INT16),
        _p("RC_OVERRIDE_TIME", 3.0, False, -1.0, 120.0, "s an RC_CHANNELS_OVERRIDE lasts"),
        _p("PILOT_Y_RATE", 202.5, False, 1.0, 500.0, "yaw rate at full yaw stick, deg/s"),
        _p("DISARM_DELAY", 10, True, 0, 127, "s on the ground armed and idle before auto-disarm (0 = never)",
           int_type=_INT8),
        _p("FS_GCS_ENABLE", 0, True, 0, 7, "GCS failsafe: 0 off, 1/2/3/6 RTL, 4/5 LAND, 7 BRAKE", int_type=_INT8),
        _p("FS_GCS_TIMEOUT", 5.0, False, 2.0, 120.0, "s without GCS HEARTBEAT before the GCS failsafe"),
    ) + tuple(_p(name, 0, True, 0, 400, f"stream rate {doc}, Hz", int_type=_INT16) for name, doc in (
        ("SR0_EXT_STAT", "EXTENDED_STATUS (SYS_STATUS)"),
        ("SR0_POSITION", "POSITION (GLOBAL_POSITION_INT, LOCAL_POSITION_NED)"),
        ("SR0_RC_CHAN", "RC_CHANNELS (SERVO_OUTPUT_RAW)"),
        ("SR0_EXTRA1", "EXTRA1 (ATTITUDE)"),
        ("SR0_EXTRA2", "EXTRA2 (VFR_HUD)"),
        ("SR0_EXTRA3", "EXTRA3 (SYSTEM_TIME, BATTERY_STATUS, EXTENDED_SYS_STATE)"),
    )) + (
        _p("BATT_CAPACITY", 1000, True, 1, 100000, "battery capacity, mAh"),
    ) + _COMMON_PARAMS,
    sysid_param="SYSID_THISMAV",
    capacity_param="BATT_CAPACITY",
    param_bytewise=False,
    flight_sw_version=_version(4, 5, 7),
    attitude_modes=("GUIDED", "GUIDED_NOGPS"),
    position_target_modes=("GUIDED",),
    # ArduCopter's failsafe_gcs_on_event: 1 RTL, 2 RTL (outside AUTO), 3 SmartRTL or RTL, 4 SmartRTL or LAND,
    # 5 LAND, 6 DO_LAND_START or RTL, 7 BRAKE or LAND (no SmartRTL path or DO_LAND_START here: the fallbacks)
    gcs_loss_actions={1: "RTL", 2: "RTL", 3: "RTL", 4: "LAND", 5: "LAND", 6: "RTL", 7: "BRAKE"},
)

_PX4_FAST = 50.0
PX4 = Personality(
    name="px4",
    autopilot=mavlink.MAV_AUTOPILOT_PX4,
    modes={
        "STABILIZED": px4_custom_mode(PX4_MAIN_STABILIZED),
        "ALTCTL": px4_custom_mode(PX4_MAIN_ALTCTL),
        "POSCTL": px4_custom_mode(PX4_MAIN_POSCTL),
        "OFFBOARD": px4_custom_mode(PX4_MAIN_OFFBOARD),
        "TAKEOFF": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF),
        "MISSION": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION),
        "HOLD": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
        "RTL": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL),
        "LAND": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND),
    },
    behaviour={"STABILIZED": "STABILIZE", "ALTCTL": "STABILIZE", "POSCTL": "POSHOLD", "OFFBOARD": "OFFBOARD",
               "TAKEOFF": "TAKEOFF", "MISSION": "MISSION", "HOLD": "POSHOLD", "RTL": "RTL", "LAND": "LAND"},
    boot_mode="HOLD",
    hold_mode="HOLD",
    land_mode="LAND",
    default_streams_hz={
        MSG_HEARTBEAT: 1.0, MSG_ATTITUDE: _PX4_FAST, MSG_ATTITUDE_QUATERNION: _PX4_FAST,
        MSG_ATTITUDE_TARGET: _PX4_FAST, MSG_LOCAL_POSITION_NED: _PX4_FAST, MSG_GLOBAL_POSITION_INT: _PX4_FAST,
        MSG_SERVO_OUTPUT_RAW: _PX4_FAST, MSG_SYS_STATUS: 1.0, MSG_EXTENDED_SYS_STATE: 1.0,
        MSG_BATTERY_STATUS: 1.0, MSG_SYSTEM_TIME: 1.0, MSG_HOME_POSITION: 0.5, MSG_VFR_HUD: 4.0,
        MSG_GPS_RAW_INT: 1.0, MSG_MISSION_CURRENT: 1.0,
    },
    params=(
        _p("MPC_THR_HOVER", 0.5, False, 0.1, 0.8, "hover thrust, normalised (from the airframe)"),
        _p("MAV_SYS_ID", 1, True, 1, 250, "this vehicle's MAVLink system id", reboot=True),
        _p("COM_OF_LOSS_T", 1.0, False, 0.0, 60.0, "s without offboard setpoints before the offboard failsafe"),
        _p("QS_OF_STRICT", 0, True, 0, 1, "QuadSwarm: 1 = OFFBOARD only after > 1 s of setpoints at > 2 Hz (PX4's "
           "documented rule); 0 = one setpoint newer than COM_OF_LOSS_T (PX4's code)"),
        _p("COM_OBL_RC_ACT", 0, True, 0, 7, "offboard-loss action (all values: hold, then land)"),
        _p("QS_OFL_LAND_T", 5.0, False, 0.0, 600.0, "QuadSwarm: s of hold after offboard loss before landing"),
        _p("COM_DISARM_LAND", 2.0, False, -1.0, 20.0, "s after landing before auto-disarm (<= 0 never)"),
        _p("COM_DISARM_PRFLT", 10.0, False, -1.0, 20.0, "s armed on the ground without takeoff before disarm"),
        _p("NAV_DLL_ACT", 0, True, 0, 6, "data-link loss action: 0 off, 1 hold, 2 return, 3 land, 5 terminate, 6 disarm"),
        _p("COM_DL_LOSS_T", 10, True, 5, 300, "s without GCS HEARTBEAT before data-link loss"),
        _p("MAV_GCS_SYSID", 255, True, 1, 255, "QuadSwarm: GCS sysid whose HEARTBEATs refresh the link"),
        _p("MIS_TAKEOFF_ALT", 2.5, False, 0.0, 80.0, "takeoff altitude when NAV_TAKEOFF gives none, m"),
        _p("MPC_XY_CRUISE", 5.0, False, 0.5, 20.0, "horizontal speed of auto moves, m/s"),
        _p("MPC_Z_VEL_MAX_UP", 3.0, False, 0.5, 8.0, "largest climb rate, m/s"),
        _p("MPC_Z_VEL_MAX_DN", 1.5, False, 0.5, 4.0, "largest descent rate, m/s"),
        _p("MPC_LAND_SPEED", 0.7, False, 0.6, 4.0, "landing descent rate, m/s"),
        _p("MPC_TILTMAX_AIR", 45.0, False, 20.0, 89.0, "largest lean angle, deg"),
        _p("RTL_RETURN_ALT", 60.0, False, 0.0, 150.0, "RTL return altitude, m"),
        _p("QS_STREAM_HZ", _PX4_FAST, False, 0.0, 400.0, "QuadSwarm: rate of the default fast GCS-link streams"),
        _p("BAT1_CAPACITY", 1000, False, 1, 100000, "battery capacity, mAh"),
    ) + _COMMON_PARAMS,
    sysid_param="MAV_SYS_ID",
    capacity_param="BAT1_CAPACITY",
    param_bytewise=True,
    flight_sw_version=_version(1, 15, 0),
    attitude_modes=("OFFBOARD",),
    position_target_modes=("OFFBOARD",),
    # PX4 commander's failsafe (fromNavDllOrRclActParam): 0 disabled, 1 Hold, 2 Return, 3 Land, 5 Terminate,
    # 6 Disarm (lockdown); any other value: no action.  Termination stops the motors as a disarm does here.
    gcs_loss_actions={1: "HOLD", 2: "RTL", 3: "LAND", 5: "DISARM", 6: "DISARM"},
)

PERSONALITIES = {"ardupilot": ARDUPILOT, "px4": PX4}
