"""The MAVLink edge, inbound: a decoded pymavlink message becomes a typed command or setpoint in SI units.

`decode(msg)` is the only place the firmware reads a wire message's fields: type masks become flags, scaled
integers become degrees (COMMAND_INT x, y; a mission item's, `mission_item`), parameter names lose their NUL padding, PX4's byte-wise integer
parameters become numbers.  What comes out is plain data (frozen dataclasses and typed tuples below); `agents.vehicle` and its
rooms act on it and never see a pymavlink object.  A message whose content no firmware could act on (NaN where a
number is needed, no position and no velocity, a non-unit quaternion, absurd body rates, an unknown frame) decodes
to a `Refused` with its reason (the vehicle counts it in `LinkCounters.refused` by reason); a message type
the firmware does not act on decodes to None.

Which checks live here and which in the firmware: everything that depends only on the message is checked here;
everything that depends on the personality, the mode or a parameter (ArduCopter's strict masks, the thrust
range under GUID_OPTIONS, the modes a setpoint acts in) is the firmware's (`agents.setpoints`).
"""
from __future__ import annotations

import dataclasses
import enum
import math
import struct
from typing import NamedTuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink

ATT_MASK_RATES = 0b0000_0111
ATT_MASK_THROTTLE_IGNORE = 1 << 6
ATT_MASK_ATTITUDE_IGNORE = 1 << 7

POS_MASK_POS = 0b0000_0000_0111
POS_MASK_VEL = 0b0000_0011_1000
POS_MASK_YAW = 1 << 10

INT32_UNSET = 0x7FFFFFFF
"""COMMAND_INT x or y: "unset" (PX4's COMMAND_INT handling), decoded as NaN (here)."""

MAX_BODY_RATE_RAD_S = math.radians(1800.0)
"""Body rates beyond this are refused: PX4's largest MC_*RATE_MAX (1800 deg/s).  Neither firmware's MAVLink
receiver bounds them (ArduCopter passes them to its attitude controller as a feed-forward, limited there by
ATC_RATE_*_MAX when set; PX4 checks only that they are finite): this SITL refuses what no configuration of
either could fly."""


@dataclasses.dataclass(frozen=True)
class Refused:
    """`decode`'s answer for a message no firmware acts on as it stands, with why (the vehicle counts it in
    `LinkCounters.refused` by reason)."""

    reason: str


REFUSED = Refused("refused")
NONFINITE = Refused("nonfinite")
BAD_QUATERNION = Refused("bad_quaternion")
ABSURD_RATE = Refused("absurd_rate")
BAD_MASK = Refused("bad_mask")
BAD_FRAME = Refused("bad_frame")
REFUSALS = tuple(r.reason for r in (NONFINITE, BAD_QUATERNION, ABSURD_RATE, BAD_MASK, BAD_FRAME, REFUSED))
"""Every reason a message is refused (`LinkCounters.refused`): as it decodes, then the firmware's own."""


def _finite(*xs) -> bool:
    return all(math.isfinite(x) for x in xs)


# ---- typed inbound messages --------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Heartbeat:
    """A HEARTBEAT: whether a ground station sent it, and from which system."""

    src_sysid: int
    from_gcs: bool


@dataclasses.dataclass(frozen=True)
class AttitudeTarget:
    """SET_ATTITUDE_TARGET: attitude body -> world (None: ignored, the body rates alone are the target), body
    rates (zero when any rate is ignored) and thrust, normalised 0..1 (or -1..1, or a climb-rate demand: the
    personality decides)."""

    q_wxyz: tuple[float, float, float, float] | None
    rates_frd_rad_s: tuple[float, float, float]
    thrust: float
    thrust_ignored: bool
    rates_partly_ignored: bool
    """Some but not all of the three body rates are marked ignored (ArduCopter refuses it)."""


class TargetOrigin(enum.Enum):
    """Where a SET_POSITION_TARGET_LOCAL_NED is measured from, and whether it turns with the heading."""

    HOME = "home"  # MAV_FRAME_LOCAL_NED: from the EKF origin (the vehicle's home)
    HERE = "here"  # MAV_FRAME_LOCAL_OFFSET_NED: an offset from the present position
    HERE_HEADING = "here-heading"  # MAV_FRAME_BODY_OFFSET_NED, MAV_FRAME_BODY_NED: an offset, turned by the yaw


_ORIGINS = {mavlink.MAV_FRAME_LOCAL_NED: TargetOrigin.HOME, mavlink.MAV_FRAME_LOCAL_OFFSET_NED: TargetOrigin.HERE,
            mavlink.MAV_FRAME_BODY_OFFSET_NED: TargetOrigin.HERE_HEADING,
            mavlink.MAV_FRAME_BODY_NED: TargetOrigin.HERE_HEADING}


@dataclasses.dataclass(frozen=True)
class PositionTarget:
    """SET_POSITION_TARGET_LOCAL_NED: a position (m) or, when the position is ignored, a velocity (m/s), NED or
    heading-relative by `origin`; a yaw (rad) or None (keep)."""

    origin: TargetOrigin
    pos_m: tuple[float, float, float] | None
    vel_m_s: tuple[float, float, float]
    yaw_rad: float | None


@dataclasses.dataclass(frozen=True)
class Command:
    """COMMAND_LONG or COMMAND_INT: the command number, its seven parameters (x, y of COMMAND_INT in degrees,
    NaN when unset), the frame of its position (COMMAND_LONG: AMSL) and who to acknowledge."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    frame: int
    src_sysid: int
    src_compid: int


# The small ones, one line each (typed tuples: compared, hashed and dispatched by type like the dataclasses above)
SetModeMessage = NamedTuple("SetModeMessage", [("base_mode", int), ("custom_mode", int)])
"""The deprecated SET_MODE: base mode and custom mode, as sent."""
ParamRequestList = NamedTuple("ParamRequestList", [])
ParamRequestRead = NamedTuple("ParamRequestRead", [("index", int), ("name", str)])
ParamSet = NamedTuple("ParamSet", [("name", str), ("wire_value", float), ("wire_type", int)])
"""PARAM_SET: the name, and the float and type as sent (`param_value_from_wire` reads them)."""
DataStreamRequest = NamedTuple("DataStreamRequest", [("stream_id", int), ("rate_hz", float)])
"""ArduPilot's REQUEST_DATA_STREAM: a stream group (MAV_DATA_STREAM_*), its rate, Hz (0: stop)."""
TimesyncRequest = NamedTuple("TimesyncRequest", [("ts1", int)])
FileTransferRequest = NamedTuple("FileTransferRequest", [("seq", int), ("session", int), ("opcode", int),
                                                         ("src_sysid", int), ("src_compid", int)])
"""A MAVFTP request (the firmware answers every one with a NAK)."""
RcOverride = NamedTuple("RcOverride", [("channels_us", tuple)])
"""RC_CHANNELS_OVERRIDE channels 1..4, us (0 and 65535: released / ignored)."""
MissionProtocol = NamedTuple("MissionProtocol", [("msg", object)])
"""A mission-protocol message, passed whole to `agents.mission.MissionStore` (its own protocol)."""


@dataclasses.dataclass(frozen=True)
class MissionItem:
    """One stored mission item (`mission_item` decodes it, `agents.encode.mission_item` sends it back): latitude
    and longitude in degrees at the wire's resolution (1e-7 degree, as ArduPilot's and PX4's storage), `z` in m
    in `frame`."""

    seq: int
    frame: int
    command: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    lat_deg: float
    lon_deg: float
    z: float

    @property
    def has_position(self) -> bool:
        """ArduPilot and PX4 read latitude and longitude 0, 0 as "here"."""
        return not (self.lat_deg == 0.0 and self.lon_deg == 0.0)


# ---- decoding -------------------------------------------------------------------------------------------
def mission_item(msg) -> MissionItem:
    """MISSION_ITEM_INT (degrees * 1e7), or MISSION_ITEM (float degrees, stored at 1e-7 degree, a non-finite
    one as 0), as a MissionItem."""
    if msg.get_type() == "MISSION_ITEM":
        x = int(round(msg.x * 1e7)) if math.isfinite(msg.x) else 0
        y = int(round(msg.y * 1e7)) if math.isfinite(msg.y) else 0
    else:
        x, y = int(msg.x), int(msg.y)
    return MissionItem(int(msg.seq), int(msg.frame), int(msg.command), int(msg.autocontinue), float(msg.param1),
                       float(msg.param2), float(msg.param3), float(msg.param4), x * 1e-7, y * 1e-7, float(msg.z))


def param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0].strip()


_INT_WIRE_TYPES = (mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_UINT32, mavlink.MAV_PARAM_TYPE_INT16,
                   mavlink.MAV_PARAM_TYPE_UINT16, mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_UINT8)


def param_value_from_wire(wire_value: float, wire_type: int, *, is_int: bool, bytewise: bool) -> float:
    """The value a PARAM_SET carries (byte-wise in the float for PX4's integer parameters)."""
    if is_int and bytewise and wire_type in _INT_WIRE_TYPES:
        return float(struct.unpack("<i", struct.pack("<f", wire_value))[0])
    return float(wire_value)


def _attitude_target(msg):
    q = (msg.q[0], msg.q[1], msg.q[2], msg.q[3])
    rates = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
    mask = msg.type_mask
    thrust = msg.thrust
    if not _finite(*q, thrust) or not _finite(*rates):
        return NONFINITE
    rates_ignored = mask & ATT_MASK_RATES
    att_ignored = bool(mask & ATT_MASK_ATTITUDE_IGNORE)
    if not att_ignored and abs(math.sqrt(sum(c * c for c in q)) - 1.0) > 1e-3:
        return BAD_QUATERNION
    if att_ignored and rates_ignored == ATT_MASK_RATES:
        return BAD_MASK  # nothing left to fly
    if rates_ignored != ATT_MASK_RATES and max(map(abs, rates)) > MAX_BODY_RATE_RAD_S:
        return ABSURD_RATE
    return AttitudeTarget(None if att_ignored else q, rates if not rates_ignored else (0.0, 0.0, 0.0), thrust,
                          bool(mask & ATT_MASK_THROTTLE_IGNORE), rates_ignored not in (0, ATT_MASK_RATES))


def _position_target(msg):
    mask = msg.type_mask
    use_pos = not mask & POS_MASK_POS
    use_vel = not mask & POS_MASK_VEL
    vals = (msg.x, msg.y, msg.z) if use_pos else ()
    vals += (msg.vx, msg.vy, msg.vz) if use_vel else ()
    use_yaw = not mask & POS_MASK_YAW
    if not use_pos and not use_vel:
        return BAD_MASK
    if not _finite(*vals) or (use_yaw and not _finite(msg.yaw)):
        return NONFINITE
    origin = _ORIGINS.get(msg.coordinate_frame)
    if origin is None:
        return BAD_FRAME
    return PositionTarget(origin, (msg.x, msg.y, msg.z) if use_pos else None, (msg.vx, msg.vy, msg.vz),
                          msg.yaw if use_yaw else None)


def _command_long(msg):
    return Command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                                 msg.param7), mavlink.MAV_FRAME_GLOBAL, msg.get_srcSystem(), msg.get_srcComponent())


def _command_int(msg):
    x = math.nan if msg.x == INT32_UNSET else msg.x * 1e-7
    y = math.nan if msg.y == INT32_UNSET else msg.y * 1e-7
    return Command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z), msg.frame,
                   msg.get_srcSystem(), msg.get_srcComponent())


def _file_transfer(msg):
    req = bytes(msg.payload)
    return FileTransferRequest(int.from_bytes(req[0:2], "little"), req[2] if len(req) > 2 else 0,
                               req[3] if len(req) > 3 else 0, msg.get_srcSystem(), msg.get_srcComponent())


_DECODERS = {
    "PARAM_REQUEST_LIST": lambda m: ParamRequestList(),
    "PARAM_REQUEST_READ": lambda m: ParamRequestRead(m.param_index, param_name(m.param_id)),
    "PARAM_SET": lambda m: ParamSet(param_name(m.param_id), m.param_value, m.param_type),
    "REQUEST_DATA_STREAM": lambda m: DataStreamRequest(m.req_stream_id,
                                                       float(m.req_message_rate) if m.start_stop else 0.0),
    "TIMESYNC": lambda m: TimesyncRequest(m.ts1) if m.tc1 == 0 else None,
    "FILE_TRANSFER_PROTOCOL": _file_transfer,
    **{name: MissionProtocol for name in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM",
                                          "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST",
                                          "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "MISSION_ACK")},
    "RC_CHANNELS_OVERRIDE": lambda m: RcOverride((m.chan1_raw, m.chan2_raw, m.chan3_raw, m.chan4_raw)),
    "SET_MODE": lambda m: SetModeMessage(m.base_mode, m.custom_mode),
    "COMMAND_LONG": _command_long,
    "COMMAND_INT": _command_int,
    "SET_ATTITUDE_TARGET": _attitude_target,
    "SET_POSITION_TARGET_LOCAL_NED": _position_target,
}
"""Message type -> its decoder (every type the firmware acts on, HEARTBEAT apart)."""


def acted_on(mtype: str) -> bool:
    """Whether the firmware acts on messages of this type (the others are valid and ignored)."""
    return mtype in _DECODERS


def decode_heartbeat(msg) -> Heartbeat:
    return Heartbeat(msg.get_srcSystem(), msg.type == mavlink.MAV_TYPE_GCS)


def decode(msg):
    """A message of a type the firmware acts on -> its typed form, `REFUSED`, or None (nothing to do)."""
    return _DECODERS[msg.get_type()](msg)


def addressed_to(msg, sysid: int, compid: int) -> bool:
    ts = getattr(msg, "target_system", 0)
    tc = getattr(msg, "target_component", 0)
    return ts in (0, sysid) and tc in (0, compid)
