"""What differs between an ArduPilot and a PX4 vehicle on the wire: mode tables, default streams, parameters,
setpoint semantics.  Pure data and pure functions (no I/O, no clocks, no mutable module state).

Sources (../shared/REFERENCE.md): ArduCopter mode numbers and stream groups (GCS_Mavlink.cpp), its parameters
(GUID_TIMEOUT, GUID_OPTIONS, FS_GCS_*, WPNAV_*, LAND_SPEED, DISARM_DELAY, SRn_*); PX4's custom_mode packing
(px4_custom_mode.h: main mode in bits 16..23, sub mode in bits 24..31) and parameters (COM_OF_LOSS_T,
COM_DISARM_LAND, NAV_DLL_ACT, MIS_TAKEOFF_ALT, MPC_*).
"""
from __future__ import annotations

import dataclasses
import enum

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from model.modes import (ARDUPILOT_COPTER_MODES, PX4_MAIN_AUTO, PX4_MODES, PX4_SUB_AUTO_LOITER, px4_custom_mode,
                         px4_mode_parts)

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
class Behaviour(enum.Enum):
    """What the firmware flies in a mode (the personality maps each of its modes onto one)."""

    POSHOLD = "POSHOLD"  # hold the position held on entry (ArduPilot LOITER/BRAKE, PX4 POSCTL/HOLD)
    GUIDED = "GUIDED"  # position targets (SET_POSITION_TARGET_LOCAL_NED, NAV_TAKEOFF) or attitude targets
    ATTITUDE_ONLY = "ATTITUDE_ONLY"  # attitude targets only; level, zero climb rate without them (GUIDED_NOGPS)
    OFFBOARD = "OFFBOARD"  # PX4 offboard: the latest attitude or position setpoint stream
    TAKEOFF = "TAKEOFF"  # PX4 AUTO.TAKEOFF: climb to the takeoff altitude, then HOLD
    MISSION = "MISSION"  # fly the stored mission (ArduPilot AUTO, PX4 AUTO.MISSION)
    LAND = "LAND"  # descend at the landing speed, then (auto-)disarm
    RTL = "RTL"  # climb to the return altitude, fly home, land
    STABILIZE = "STABILIZE"  # sticks (ArduPilot's RC override) or level with zero climb rate; on the ground idle


B = Behaviour
GUIDED_FLAG_BEHAVIOURS = frozenset(B) - {B.STABILIZE}
"""Behaviours whose HEARTBEAT has MAV_MODE_FLAG_GUIDED_ENABLED."""
AUTO_FLAG_BEHAVIOURS = frozenset((B.TAKEOFF, B.LAND, B.RTL, B.MISSION))
"""Behaviours whose HEARTBEAT has MAV_MODE_FLAG_AUTO_ENABLED (and a personality's `auto_flag_modes`)."""
SETPOINT_BEHAVIOURS = frozenset((B.GUIDED, B.ATTITUDE_ONLY, B.OFFBOARD))
"""Behaviours that fly the ground station's attitude setpoints."""


class ModePacking(enum.Enum):
    """How DO_SET_MODE / SET_MODE name a mode: ArduCopter's mode number, or PX4's main and sub mode."""

    NUMBER = "number"
    PX4_MAIN_SUB = "px4-main-sub"


class Reposition(enum.Enum):
    """How MAV_CMD_DO_REPOSITION is flown."""

    GUIDED_TARGET = "guided-target"  # ArduCopter: a position target in GUIDED (global frames only, yaw ignored)
    NAVIGATOR_HOLD = "navigator-hold"  # PX4: the commander switches to HOLD and its navigator flies there


@dataclasses.dataclass(frozen=True)
class ParamRef:
    """A parameter read in SI units: ``value / per_si`` (WPNAV_SPEED in cm/s: per_si 100)."""

    name: str
    per_si: float = 1.0


@dataclasses.dataclass(frozen=True)
class Results:
    """The MAV_RESULT a personality answers in each refusal (ArduPilot FAILED; PX4's commander
    TEMPORARILY_REJECTED or DENIED)."""

    refused: int
    """A command refused in the present state (pre-arm check, disarm in flight, mode change refused)."""
    bad_arm_param: int
    """ARM_DISARM with param1 neither 0 nor 1."""
    unknown_mode: int
    unknown_message: int
    """SET_MESSAGE_INTERVAL / REQUEST_MESSAGE for a message id we do not send."""


@dataclasses.dataclass(frozen=True)
class Personality:
    """Everything that differs between the two autopilots, as data: no firmware code branches on `name`.

    ``modes`` maps our mode names to the personality's custom_mode numbers (from `model.modes`); ``behaviour``
    maps each mode name to the `Behaviour` the firmware runs.  The fields after ``gcs_loss_actions`` are the
    policy: which parameter holds what, and how the autopilot answers.
    """

    name: str
    autopilot: int
    modes: dict[str, int]
    behaviour: dict[str, Behaviour]
    boot_mode: str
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
    gcs_loss_actions: dict[int, str]
    """GCS-loss failsafe parameter value -> a mode name, or DISARM (motors stop); values not listed: no action."""
    results: Results
    mode_packing: ModePacking
    auto_flag_modes: tuple[str, ...]
    """Modes with MAV_MODE_FLAG_AUTO_ENABLED besides the `AUTO_FLAG_BEHAVIOURS` (PX4's HOLD is AUTO.LOITER)."""
    stream_groups: dict[int, tuple[str, tuple[int, ...]]]
    """REQUEST_DATA_STREAM stream id -> (its SR0_* parameter, its messages); empty: the request is ignored."""
    fast_stream_param: str | None
    """The parameter that sets the rate of every 50 Hz default stream (PX4's QS_STREAM_HZ), or None."""
    takes_rc_override: bool
    """RC_CHANNELS_OVERRIDE moves the sticks (ArduPilot; PX4 takes MANUAL_CONTROL, which is not simulated)."""
    setpoints_stored_outside_their_modes: bool
    """PX4 takes attitude and position setpoints in any mode and flies them once in OFFBOARD; ArduCopter refuses
    them outside `attitude_modes` / `position_target_modes`."""
    attitude_target_strict_masks: bool
    """ArduCopter refuses SET_ATTITUDE_TARGET with the throttle ignored or only some body rates ignored."""
    thrust_option: tuple[str, int] | None
    """(parameter, bit) that makes SET_ATTITUDE_TARGET's thrust a normalised thrust (-1..1) instead of a climb
    rate (ArduPilot GUID_OPTIONS bit 3); None: always normalised thrust 0..1 (PX4)."""
    lean_limit_cdeg: str | None
    """The parameter limiting the lean of attitude targets, cdeg (ArduCopter ANGLE_MAX), or None."""
    attitude_timeout_param: str | None
    """Seconds without SET_ATTITUDE_TARGET before the vehicle levels and holds its height (GUID_TIMEOUT)."""
    auto_modes_need_arming: bool
    """LAND, RTL and TAKEOFF are refused while disarmed (ArduCopter)."""
    takeoff_mode: str | None
    """NAV_TAKEOFF switches to this mode, param7 an AMSL altitude (PX4 AUTO.TAKEOFF); None: a climb in GUIDED,
    param7 the height above home, armed and on the ground only (ArduCopter)."""
    takeoff_alt_param: str | None
    """The takeoff altitude when NAV_TAKEOFF gives none (PX4's MIS_TAKEOFF_ALT)."""
    reposition: Reposition
    reposition_mode: str
    """The mode DO_REPOSITION flies in (ArduCopter GUIDED; PX4 HOLD, its navigator's AUTO.LOITER)."""
    navigator_hold_mode: str | None
    """Where PX4's navigator holds after AUTO.TAKEOFF and on offboard loss (HOLD); None: no such mode."""
    manual_throttle_modes: tuple[str, ...]
    """Modes whose throttle stick is a thrust (STABILIZE) rather than a climb rate (ALT_HOLD)."""
    hover_thrust_param: str
    """The hover thrust, normalised (ArduPilot MOT_THST_HOVER, PX4 MPC_THR_HOVER; set from the airframe)."""
    mission_mode: str
    mission_label: str
    """The prefix of the STATUSTEXT that refuses the mission mode ("Auto: no mission")."""
    mission_home_at_zero: bool
    """Item 0 is home and never flown (ArduPilot)."""
    mission_needs_takeoff_on_ground: bool
    """Armed on the ground, the next navigation item must be a NAV_TAKEOFF (ArduCopter's ModeAuto::init)."""
    arms_in_mission_mode: bool
    """Arming is allowed in the mission mode with a mission to fly (PX4; ArduCopter's AUTO_OPTIONS 0 refuses)."""
    mission_rtl_mode: str | None
    """A mission's NAV_RETURN_TO_LAUNCH hands over to this mode (PX4's navigator: RTL); None: RTL inside AUTO."""
    speed_xy: ParamRef
    speed_up: ParamRef
    speed_dn: ParamRef
    land_speed: ParamRef
    land_speed_high: ParamRef | None
    """The descent rate above `LAND_HIGH_M` (ArduCopter descends at WPNAV_SPEED_DN there), or None."""
    rtl_alt: ParamRef
    disarm_delay: ParamRef
    """Armed on the ground without a takeoff, disarm after this long (<= 0: never)."""
    land_disarm_param: str | None
    """After landing in any mode, disarm this long after touchdown (PX4's COM_DISARM_LAND); None: disarm at once
    when landing in LAND, RTL or a mission's landing, otherwise after `disarm_delay` (ArduCopter)."""
    gcs_loss_enable_param: str
    gcs_loss_timeout_param: str
    offboard_loss_param: str | None
    """The offboard-loss action parameter (PX4's COM_OBL_RC_ACT; its values in `offboard_loss_actions`)."""
    offboard_loss_actions: dict[int, str]
    """Offboard-loss parameter value -> a mode name or DISARM; values not listed: `navigator_hold_mode`, then
    `land_mode` after QS_OFL_LAND_T (PX4's position, altitude and manual modes need RC, which is not simulated)."""

    def custom_mode(self, mode_name: str) -> int:
        return self.modes[mode_name]

    def mode_name(self, custom_mode: int) -> str | None:
        for name, num in self.modes.items():
            if num == custom_mode:
                return name
        return None

    def decode_do_set_mode(self, param1: float, param2: float, param3: float) -> str | None:
        """MAV_CMD_DO_SET_MODE -> our mode name, None when unknown.

        ArduPilot: param1 has MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 is the Copter mode number.
        PX4: param1 base mode (custom flag set), param2 main mode, param3 sub mode (AUTO alone: AUTO.LOITER).
        """
        if not int(param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        if self.mode_packing is ModePacking.PX4_MAIN_SUB:
            main, sub = int(param2), int(param3)
            if main == PX4_MAIN_AUTO and sub == 0:
                sub = PX4_SUB_AUTO_LOITER
            return self.mode_name(px4_custom_mode(main, sub))
        return self.mode_name(int(param2))

    def decode_set_mode(self, base_mode: int, custom_mode: int) -> str | None:
        """The deprecated SET_MODE message -> our mode name (its custom_mode as the HEARTBEAT carries it)."""
        if self.mode_packing is ModePacking.PX4_MAIN_SUB:
            return self.decode_do_set_mode(base_mode | 1, *px4_mode_parts(custom_mode))
        return self.decode_do_set_mode(base_mode | 1, custom_mode, 0)

    def param_specs(self) -> dict[str, ParamSpec]:
        return {p.name: p for p in self.params}


LAND_HIGH_M = 10.0
"""Above this height over home ArduCopter's LAND descends at `land_speed_high`."""


def _version(major: int, minor: int, patch: int) -> int:
    return (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL


_COMMON_PARAMS = (
    _p("QS_HOME_LAT", 47.397742, False, -90, 90, "home latitude, deg (GLOBAL_POSITION_INT origin)", reboot=True),
    _p("QS_HOME_LON", 8.545594, False, -180, 180, "home longitude, deg", reboot=True),
    _p("QS_HOME_ALT", 488.0, False, -500, 9000, "home altitude AMSL, m", reboot=True),
)

_POLICY = {  # Personality field: (ArduPilot, PX4), side by side
    "results": (Results(refused=mavlink.MAV_RESULT_FAILED, bad_arm_param=mavlink.MAV_RESULT_UNSUPPORTED,
                        unknown_mode=mavlink.MAV_RESULT_FAILED, unknown_message=mavlink.MAV_RESULT_FAILED),
                Results(refused=mavlink.MAV_RESULT_TEMPORARILY_REJECTED, bad_arm_param=mavlink.MAV_RESULT_DENIED,
                        unknown_mode=mavlink.MAV_RESULT_DENIED, unknown_message=mavlink.MAV_RESULT_DENIED)),
    "mode_packing": (ModePacking.NUMBER, ModePacking.PX4_MAIN_SUB),
    "auto_flag_modes": ((), ("HOLD",)),
    "stream_groups": (ARDUPILOT_STREAM_GROUPS, {}),
    "fast_stream_param": (None, "QS_STREAM_HZ"),
    "takes_rc_override": (True, False),
    "setpoints_stored_outside_their_modes": (False, True),
    "attitude_target_strict_masks": (True, False),
    "thrust_option": (("GUID_OPTIONS", 1 << 3), None),
    "lean_limit_cdeg": ("ANGLE_MAX", None),
    "attitude_timeout_param": ("GUID_TIMEOUT", None),
    "auto_modes_need_arming": (True, False),
    "takeoff_mode": (None, "TAKEOFF"),
    "takeoff_alt_param": (None, "MIS_TAKEOFF_ALT"),
    "reposition": (Reposition.GUIDED_TARGET, Reposition.NAVIGATOR_HOLD),
    "reposition_mode": ("GUIDED", "HOLD"),
    "navigator_hold_mode": (None, "HOLD"),
    "manual_throttle_modes": (("STABILIZE",), ()),
    "hover_thrust_param": ("MOT_THST_HOVER", "MPC_THR_HOVER"),
    "mission_mode": ("AUTO", "MISSION"),
    "mission_label": ("Auto", "Mission"),
    "mission_home_at_zero": (True, False),
    "mission_needs_takeoff_on_ground": (True, False),
    "arms_in_mission_mode": (False, True),
    "mission_rtl_mode": (None, "RTL"),
    "speed_xy": (ParamRef("WPNAV_SPEED", 100.0), ParamRef("MPC_XY_CRUISE")),
    "speed_up": (ParamRef("WPNAV_SPEED_UP", 100.0), ParamRef("MPC_Z_VEL_MAX_UP")),
    "speed_dn": (ParamRef("WPNAV_SPEED_DN", 100.0), ParamRef("MPC_Z_VEL_MAX_DN")),
    "land_speed": (ParamRef("LAND_SPEED", 100.0), ParamRef("MPC_LAND_SPEED")),
    "land_speed_high": (ParamRef("WPNAV_SPEED_DN", 100.0), None),
    "rtl_alt": (ParamRef("RTL_ALT", 100.0), ParamRef("RTL_RETURN_ALT")),
    "disarm_delay": (ParamRef("DISARM_DELAY"), ParamRef("COM_DISARM_PRFLT")),
    "land_disarm_param": (None, "COM_DISARM_LAND"),
    "gcs_loss_enable_param": ("FS_GCS_ENABLE", "NAV_DLL_ACT"),
    "gcs_loss_timeout_param": ("FS_GCS_TIMEOUT", "COM_DL_LOSS_T"),
    # PX4 commander's offboard-loss actions (COM_OBL_RC_ACT): 3 Return, 4 Land, 6 Terminate, 7 Disarm; 0..2
    # (position, altitude, manual: they need RC) and 5 Hold: hold, then land
    "offboard_loss_param": (None, "COM_OBL_RC_ACT"),
    "offboard_loss_actions": ({}, {3: "RTL", 4: "LAND", 6: "DISARM", 7: "DISARM"}),
}
"""The policy fields of the two personalities (what each room reads instead of asking which autopilot it is)."""


def _policy(column: int) -> dict:
    return {field: values[column] for field, values in _POLICY.items()}


ARDUPILOT = Personality(
    name="ardupilot",
    autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
    modes={name: ARDUPILOT_COPTER_MODES[name] for name in ("STABILIZE", "ALT_HOLD", "AUTO", "GUIDED", "LOITER",
                                                           "RTL", "LAND", "BRAKE", "GUIDED_NOGPS")},
    behaviour={"STABILIZE": B.STABILIZE, "ALT_HOLD": B.STABILIZE, "AUTO": B.MISSION, "GUIDED": B.GUIDED,
               "LOITER": B.POSHOLD, "BRAKE": B.POSHOLD, "RTL": B.RTL, "LAND": B.LAND,
               "GUIDED_NOGPS": B.ATTITUDE_ONLY},
    boot_mode="STABILIZE",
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
    **_policy(0),
)

_PX4_FAST = 50.0
PX4 = Personality(
    name="px4",
    autopilot=mavlink.MAV_AUTOPILOT_PX4,
    modes={name: px4_custom_mode(*PX4_MODES[name]) for name in ("STABILIZED", "ALTCTL", "POSCTL", "OFFBOARD",
                                                                "TAKEOFF", "MISSION", "HOLD", "RTL", "LAND")},
    behaviour={"STABILIZED": B.STABILIZE, "ALTCTL": B.STABILIZE, "POSCTL": B.POSHOLD, "OFFBOARD": B.OFFBOARD,
               "TAKEOFF": B.TAKEOFF, "MISSION": B.MISSION, "HOLD": B.POSHOLD, "RTL": B.RTL, "LAND": B.LAND},
    boot_mode="HOLD",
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
        _p("COM_OBL_RC_ACT", 0, True, 0, 7, "offboard-loss action: 3 return, 4 land, 6/7 disarm; else hold, land"),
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
    **_policy(1),
)

PERSONALITIES = {"ardupilot": ARDUPILOT, "px4": PX4}
