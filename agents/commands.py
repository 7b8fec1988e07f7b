"""The commands room of the firmware: COMMAND_LONG / COMMAND_INT (decoded to `agents.decode.Command`) -> what the
vehicle does and the MAV_RESULT it acknowledges (the personality's result codes)."""
from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents import encode as E
from agents import personality as P
from agents.decode import Command
from agents.mission_flight import global_target_ned
from agents.personality import Behaviour, Reposition
from agents.setpoints import SetpointKind
from model.geometry import wrap_pi

ARM_FORCE_MAGIC = 2989
DISARM_FORCE_MAGIC = 21196
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
GLOBAL_FRAMES = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                 mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)


def arm_disarm(fw, params, frame) -> int:
    modes, results = fw.modes, fw.personality.results
    if params[0] not in (0.0, 1.0):  # NaN too: ArduPilot answers UNSUPPORTED, PX4's commander DENIED
        fw.refuse()
        return results.bad_arm_param
    arm = params[0] == 1.0
    force = math.isfinite(params[1]) and round(params[1]) == (ARM_FORCE_MAGIC if arm else DISARM_FORCE_MAGIC)
    if arm:
        if modes.armed:
            return ACCEPTED
        reason = None if force else modes.prearm_failure()
        if reason is not None:
            fw.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"PreArm: {reason}")
            return results.refused
        modes.arm()
        return ACCEPTED
    if not modes.armed:
        return ACCEPTED
    if fw.land.flying and not force:
        fw.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Disarm denied: flying")
        return results.refused
    modes.disarm("commanded" if not force else "forced")
    return ACCEPTED


def set_mode(fw, params, frame) -> int:
    p = fw.personality
    sub = params[2] if math.isfinite(params[2]) else 0.0  # PX4: NaN sub mode = none
    name = p.decode_do_set_mode(params[0], params[1], sub)
    if name is None:
        return p.results.unknown_mode
    return ACCEPTED if fw.modes.request_mode(name) else p.results.refused


def takeoff(fw, params, frame) -> int:
    p, modes = fw.personality, fw.modes
    if p.takeoff_mode is None:  # ArduCopter: in GUIDED, armed, on the ground; param7 the height above home
        alt = params[6]
        if modes.behaviour is not Behaviour.GUIDED or not modes.armed or fw.land.flying or not math.isfinite(alt) \
                or alt <= 0:
            return mavlink.MAV_RESULT_FAILED
        modes.takeoff(alt)
        return ACCEPTED
    # PX4: param7 is an AMSL altitude; NaN takes MIS_TAKEOFF_ALT.  Switches to AUTO.TAKEOFF (also disarmed).
    amsl = params[6]
    home_amsl = fw.home_lat_lon_alt[2] - fw.plant.home_ned_m[fw.index][2]
    alt = amsl - home_amsl if math.isfinite(amsl) else fw.params[p.takeoff_alt_param]
    if fw.land.flying or alt <= 0:
        return mavlink.MAV_RESULT_DENIED
    modes.set_takeoff_alt(alt)
    modes.set_mode(p.takeoff_mode)
    return ACCEPTED


def land(fw, params, frame) -> int:
    return ACCEPTED if fw.modes.request_mode(fw.personality.land_mode) else mavlink.MAV_RESULT_FAILED


def return_to_launch(fw, params, frame) -> int:
    return ACCEPTED if fw.modes.request_mode("RTL") else mavlink.MAV_RESULT_FAILED


def reposition(fw, params, frame) -> int:
    """MAV_CMD_DO_REPOSITION (MAVSDK's goto_location): param2 bit 0 switches mode; param4 yaw (rad; NaN keeps
    it); lat, lon (NaN: here), alt (NaN: the present one) in the command's frame.  ArduCopter flies there in
    GUIDED (ignoring yaw); PX4's commander switches to HOLD (AUTO.LOITER) and its navigator flies there."""
    p, modes, i = fw.personality, fw.modes, fw.index
    change_mode = math.isfinite(params[1]) and int(params[1]) & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
    lat, lon = params[4], params[5]
    if (math.isfinite(lat) and not -90.0 <= lat <= 90.0) or (math.isfinite(lon) and not -180.0 <= lon <= 180.0):
        fw.refuse()
        return mavlink.MAV_RESULT_DENIED  # ArduPilot's check_latlng; PX4's navigator refuses it too
    target = global_target_ned(lat, lon, params[6], frame, fw.plant.pos_ned_m[i], fw.plant.home_ned_m[i],
                               fw.home_lat_lon_alt)
    if p.reposition is Reposition.GUIDED_TARGET:
        if frame not in GLOBAL_FRAMES:
            return mavlink.MAV_RESULT_DENIED
        if modes.mode != p.reposition_mode and not change_mode:
            return mavlink.MAV_RESULT_DENIED
        if not (math.isfinite(params[4]) and math.isfinite(params[5])):
            return mavlink.MAV_RESULT_DENIED
        if modes.mode != p.reposition_mode and not modes.request_mode(p.reposition_mode):
            return mavlink.MAV_RESULT_FAILED
        kind = SetpointKind.POSITION
    else:
        if not change_mode:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if not modes.request_mode(p.reposition_mode):
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if math.isfinite(params[3]):
            fw.setpoints.set_yaw(float(wrap_pi(params[3])))
        kind = SetpointKind.NONE
    fw.setpoints.reposition(target, kind)
    return ACCEPTED


def set_mission_current(fw, params, frame) -> int:
    if not fw.mission.set_current(int(params[0])):
        return mavlink.MAV_RESULT_DENIED
    fw.mission_flight.restart()
    return ACCEPTED


def mission_start(fw, params, frame) -> int:
    return ACCEPTED if fw.modes.request_mode(fw.personality.mission_mode) else mavlink.MAV_RESULT_FAILED


def set_message_interval(fw, params, frame) -> int:
    msgid = int(params[0])
    if msgid not in P.STREAMABLE:
        return fw.personality.results.unknown_message
    fw.streams.set_interval_us(msgid, params[1])
    return ACCEPTED


def get_message_interval(fw, params, frame) -> int:
    msgid = int(params[0])
    if not 0 <= msgid <= 0xFFFF:
        return mavlink.MAV_RESULT_DENIED
    fw.send(E.message_interval(msgid, fw.streams.interval_us(msgid)))
    return ACCEPTED


def request_message(fw, params, frame) -> int:
    msgid = int(params[0])
    if msgid in (mavlink.MAVLINK_MSG_ID_PARAM_VALUE,):
        return mavlink.MAV_RESULT_UNSUPPORTED
    if msgid not in P.STREAMABLE and msgid not in P.ONCE_ONLY:
        return fw.personality.results.unknown_message
    fw.once.append(msgid)
    return ACCEPTED


def autopilot_capabilities(fw, params, frame) -> int:
    fw.once.append(P.MSG_AUTOPILOT_VERSION)
    return ACCEPTED


def get_home_position(fw, params, frame) -> int:
    fw.once.append(P.MSG_HOME_POSITION)
    return ACCEPTED


COMMANDS = {
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: arm_disarm,
    mavlink.MAV_CMD_DO_SET_MODE: set_mode,
    mavlink.MAV_CMD_NAV_TAKEOFF: takeoff,
    mavlink.MAV_CMD_NAV_LAND: land,
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: return_to_launch,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: set_message_interval,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: get_message_interval,
    mavlink.MAV_CMD_REQUEST_MESSAGE: request_message,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: autopilot_capabilities,
    mavlink.MAV_CMD_GET_HOME_POSITION: get_home_position,
    mavlink.MAV_CMD_DO_REPOSITION: reposition,
    mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: set_mission_current,
    mavlink.MAV_CMD_MISSION_START: mission_start,
}

NEEDS_FINITE = {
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


def execute(fw, cmd: Command) -> None:
    """Run a command and acknowledge it (UNSUPPORTED when unknown; DENIED, and refused, for NaN it reads)."""
    handler = COMMANDS.get(cmd.command)
    if handler is None:
        result = mavlink.MAV_RESULT_UNSUPPORTED
    elif not all(math.isfinite(cmd.params[k]) for k in NEEDS_FINITE.get(cmd.command, ())):
        # NaN means "unused / keep the current value" in MAVLink's command definitions: only a parameter the
        # command reads (as the firmware reads it) must be a number
        result = mavlink.MAV_RESULT_DENIED
        fw.refuse()
    else:
        result = handler(fw, cmd.params, cmd.frame)
    fw.send(E.command_ack(cmd.command, result, cmd.src_sysid, cmd.src_compid))
