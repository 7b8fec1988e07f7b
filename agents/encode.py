"""The MAVLink edge, outbound: typed telemetry and replies in SI units become pymavlink messages.

The only place the firmware builds a MAVLink message and so the only place SI values become MAVLink's scaled
integers (degrees * 1e7, mm, cm/s, cdeg, ms, us) and PX4's byte-wise integer parameters are packed.  Streamed
telemetry (`stream_message`) comes from the fleet's `TelemetrySnapshot` (`agents.telemetry`) for the body and the
battery, and from the vehicle's firmware state for HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE, HOME_POSITION,
MISSION_CURRENT, SYSTEM_TIME and AUTOPILOT_VERSION; replies (acks, parameter values, STATUSTEXT, TIMESYNC, the
MAVFTP NAK, mission items) are built from the values the firmware passes.
"""
from __future__ import annotations

import math
import struct

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents import personality as P
from agents.land_detector import LandedState
from agents.telemetry import TelemetrySnapshot
from model.geometry import ned_to_lla

MAV_LANDED_STATE = {LandedState.ON_GROUND: mavlink.MAV_LANDED_STATE_ON_GROUND,
                    LandedState.IN_AIR: mavlink.MAV_LANDED_STATE_IN_AIR,
                    LandedState.TAKEOFF: mavlink.MAV_LANDED_STATE_TAKEOFF,
                    LandedState.LANDING: mavlink.MAV_LANDED_STATE_LANDING}

CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT)
"""What the firmware really does (missions, no fence or rally points, no MAVFTP, no terrain, no signing)."""

SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
           | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)


def _clamp_i(x: float, lo: int, hi: int) -> int:
    if x != x:
        return 0
    return int(max(lo, min(hi, round(x))))


# ---- replies -----------------------------------------------------------------------------------------------
def statustext(severity: int, text: str):
    return mavlink.MAVLink_statustext_message(severity, text[:50].encode(), 0, 0)


def command_ack(command: int, result: int, to_sysid: int, to_compid: int):
    return mavlink.MAVLink_command_ack_message(command, result, 0, 0, to_sysid, to_compid)


def param_value_to_wire(value: float, *, is_int: bool, bytewise: bool) -> float:
    """The float sent in PARAM_VALUE.param_value (PX4 sends INT32 parameters byte-wise in it)."""
    if is_int and bytewise:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def param_value(name: str, value: float, spec, count: int, index: int, bytewise: bool):
    return mavlink.MAVLink_param_value_message(
        name.encode(), param_value_to_wire(value, is_int=spec.is_int, bytewise=bytewise), spec.mav_type, count,
        index)


def timesync(t_s: float, ts1: int):
    return mavlink.MAVLink_timesync_message(int(t_s * 1e9), ts1)


def message_interval(msgid: int, interval_us: int):
    return mavlink.MAVLink_message_interval_message(msgid, interval_us)


def mission_item_reached(seq: int):
    return mavlink.MAVLink_mission_item_reached_message(seq)


def mission_current(seq: int, total: int, state: int, in_mission: bool):
    return mavlink.MAVLink_mission_current_message(min(seq, 65535), min(total, 65535), state,
                                                   1 if in_mission else 2)


def mission_item(target_sysid: int, target_compid: int, seq: int, it, current: bool, as_int: bool,
                 mission_type: int):
    """A stored `agents.decode.MissionItem` (item `seq`) as MISSION_ITEM_INT (degrees * 1e7) or MISSION_ITEM
    (float degrees)."""
    if as_int:
        return mavlink.MAVLink_mission_item_int_message(
            target_sysid, target_compid, seq, it.frame, it.command, int(current), it.autocontinue, it.param1,
            it.param2, it.param3, it.param4, int(round(it.lat_deg * 1e7)), int(round(it.lon_deg * 1e7)), it.z,
            mission_type)
    return mavlink.MAVLink_mission_item_message(
        target_sysid, target_compid, seq, it.frame, it.command, int(current), it.autocontinue, it.param1,
        it.param2, it.param3, it.param4, it.lat_deg, it.lon_deg, it.z, mission_type)


def home_lat_lon_alt(origin_lat_lon_alt, home_ned_m) -> tuple[float, float, float]:
    """The home's latitude, longitude (degrees) and altitude AMSL (m) as HOME_POSITION reports them (at the
    wire's resolution: 1e-7 degree, 1 mm)."""
    lat_e7, lon_e7, alt_mm = home_position_wire(origin_lat_lon_alt, home_ned_m)
    return lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm / 1000.0


def ftp_nak(req):
    """MAVFTP is not implemented: a NAK for every request (FileNotFound for opens, UnknownCommand otherwise), so
    that MAVProxy and QGroundControl fall back to the PARAM_* protocol at once."""
    err = 10 if req.opcode in (4, 5, 6, 11) else 7
    payload = bytearray(251)
    payload[0:2] = ((req.seq + 1) & 0xFFFF).to_bytes(2, "little")
    payload[2] = req.session
    payload[3] = 129  # NAK
    payload[4] = 1
    payload[5] = req.opcode
    payload[12] = err
    return mavlink.MAVLink_file_transfer_protocol_message(0, req.src_sysid, req.src_compid, list(payload))


# ---- the vehicle's own state ------------------------------------------------------------------------------
def heartbeat(autopilot: int, custom_mode: int, *, guided: bool, auto: bool, armed: bool, system_status: int):
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    if guided:
        base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    if auto:
        base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
    if armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, autopilot, base, custom_mode,
                                             system_status, 3)


def sys_status(snap: TelemetrySnapshot, i: int, counters, prearm_ok: bool):
    """Pre-arm checks present and enabled, healthy while they pass (or armed), as both firmwares report; the
    link's drop rate and error counts from its counters."""
    present = SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK
    health = SENSORS | (mavlink.MAV_SYS_STATUS_PREARM_CHECK if prearm_ok else 0)
    c = counters
    vt = snap.vehicles[i]
    drop = int(min(10000, 10000 * c.rejected / max(1, c.rx_messages + c.rejected)))
    return mavlink.MAVLink_sys_status_message(
        present, present, health, 0, int(min(65535, max(0, vt.battery_v * 1000))),
        int(min(32767, max(-1, vt.battery_a * 100))), int(max(0, min(100, vt.battery_remaining_pct))),
        drop, min(65535, c.rejected), min(65535, c.bad["crc"]), min(65535, c.bad.sum(("truncated", "garbage"))),
        min(65535, c.bad["unknown_id"]), min(65535, c.refused.total), 0, 0, 0)


def home_position_wire(origin_lat_lon_alt, home_ned_m) -> tuple[int, int, int]:
    """The home's latitude, longitude (degrees * 1e7) and altitude AMSL (mm): the origin plus its NED offset."""
    lat, lon, alt = (float(x) for x in ned_to_lla(home_ned_m, origin_lat_lon_alt))
    return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000))


def home_position(origin_lat_lon_alt, home_ned_m, t_s: float):
    lat, lon, alt = home_position_wire(origin_lat_lon_alt, home_ned_m)
    return mavlink.MAVLink_home_position_message(lat, lon, alt, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0,
                                                 0.0, int(t_s * 1e6))


def autopilot_version(flight_sw_version: int, sysid: int, bytewise: bool):
    caps = CAPABILITIES | (mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE if bytewise
                           else mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
    return mavlink.MAVLink_autopilot_version_message(
        caps, flight_sw_version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5153,
        0x5153_0000_0000_0000 | sysid, [0] * 18)


def system_time(unix_epoch_s: float, t_s: float):
    return mavlink.MAVLink_system_time_message(int((unix_epoch_s + t_s) * 1e6), int(t_s * 1000.0) & 0xFFFFFFFF)


def extended_sys_state(landed_state: LandedState):
    return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                      MAV_LANDED_STATE[landed_state])


# ---- streamed telemetry -----------------------------------------------------------------------------------
def stream_message(msgid: int, snap: TelemetrySnapshot, i: int, vehicle):
    """The MAVLink message `msgid` for vehicle row `i` (None: not one we stream)."""
    ms = int(snap.t_s * 1000.0) & 0xFFFFFFFF
    vt = snap.vehicles[i]
    if msgid == P.MSG_ATTITUDE_QUATERNION:
        w, x, y, z = vt.q_wxyz
        p, q, r = vt.omega_frd_rad_s
        return mavlink.MAVLink_attitude_quaternion_message(ms, w, x, y, z, p, q, r, [0.0, 0.0, 0.0, 0.0])
    if msgid == P.MSG_ATTITUDE:
        ro, pi, ya = vt.euler_rad
        p, q, r = vt.omega_frd_rad_s
        return mavlink.MAVLink_attitude_message(ms, ro, pi, ya, p, q, r)
    if msgid == P.MSG_LOCAL_POSITION_NED:
        x, y, z = vt.pos_local_ned_m
        vx, vy, vz = vt.vel_ned_m_s
        return mavlink.MAVLink_local_position_ned_message(ms, x, y, z, vx, vy, vz)
    if msgid == P.MSG_SERVO_OUTPUT_RAW:
        s = vt.servo_pwm_us
        return mavlink.MAVLink_servo_output_raw_message(int(snap.t_s * 1e6) & 0xFFFFFFFF, 0, s[0], s[1], s[2], s[3],
                                                        0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    if msgid == P.MSG_GLOBAL_POSITION_INT:
        vx, vy, vz = vt.vel_ned_m_s
        yaw_deg = math.degrees(vt.euler_rad[2]) % 360.0
        rel = -vt.pos_local_ned_m[2]
        return mavlink.MAVLink_global_position_int_message(
            ms, _clamp_i(vt.lat_deg * 1e7, -900000000, 900000000),
            _clamp_i(vt.lon_deg * 1e7, -1800000000, 1800000000),
            _clamp_i(vt.alt_amsl_m * 1000.0, -2**31, 2**31 - 1), _clamp_i(rel * 1000.0, -2**31, 2**31 - 1),
            _clamp_i(vx * 100, -32768, 32767), _clamp_i(vy * 100, -32768, 32767), _clamp_i(vz * 100, -32768, 32767),
            _clamp_i(yaw_deg * 100, 0, 35999))
    if msgid == P.MSG_ATTITUDE_TARGET:
        w, x, y, z = vt.att_target_q
        p, q, r = vt.att_target_rates
        return mavlink.MAVLink_attitude_target_message(ms, 0, [w, x, y, z], p, q, r, vt.att_target_thrust)
    if msgid == P.MSG_VFR_HUD:
        vx, vy, vz = vt.vel_ned_m_s
        gs = math.hypot(vx, vy)
        hdg = _clamp_i(math.degrees(vt.euler_rad[2]) % 360.0, 0, 359)
        thr = _clamp_i(100.0 * vt.att_target_thrust, 0, 100)
        return mavlink.MAVLink_vfr_hud_message(gs, gs, hdg, thr, vt.alt_amsl_m, -vz)
    if msgid == P.MSG_GPS_RAW_INT:  # a perfect 3D fix (the telemetry is the true state)
        vx, vy, _vz = vt.vel_ned_m_s
        cog = math.degrees(math.atan2(vy, vx)) % 360.0 if math.hypot(vx, vy) > 0.05 else 0.0
        return mavlink.MAVLink_gps_raw_int_message(
            int(snap.t_s * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX, _clamp_i(vt.lat_deg * 1e7, -900000000, 900000000),
            _clamp_i(vt.lon_deg * 1e7, -1800000000, 1800000000),
            _clamp_i(vt.alt_amsl_m * 1000.0, -2**31, 2**31 - 1), 80, 120,
            _clamp_i(math.hypot(vx, vy) * 100.0, 0, 65534), _clamp_i(cog * 100.0, 0, 35999), 12,
            _clamp_i(vt.alt_amsl_m * 1000.0, -2**31, 2**31 - 1), 300, 500, 100, 0, 0)
    if msgid == P.MSG_EKF_STATUS_REPORT:
        flags = (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_VELOCITY_VERT
                 | mavlink.EKF_POS_HORIZ_REL | mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_POS_VERT_ABS
                 | mavlink.EKF_PRED_POS_HORIZ_REL | mavlink.EKF_PRED_POS_HORIZ_ABS)
        return mavlink.MAVLink_ekf_status_report_message(flags, 0.01, 0.01, 0.01, 0.01, 0.0, 0.0)
    if msgid == P.MSG_SYS_STATUS:
        return sys_status(snap, i, vehicle.link_counters, vehicle.prearm_ok())
    if msgid == P.MSG_BATTERY_STATUS:
        v = vt.battery_v
        cells = [_clamp_i(v / 3.0 * 1000.0, 0, 65534)] * 3 + [65535] * 7
        return mavlink.MAVLink_battery_status_message(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, cells,
            _clamp_i(vt.battery_a * 100, -1, 32767), _clamp_i(vt.battery_used_mah, -1, 2**31 - 1),
            _clamp_i(vt.battery_energy_j / 100.0, -1, 2**31 - 1),
            _clamp_i(vt.battery_remaining_pct, 0, 100), 0, mavlink.MAV_BATTERY_CHARGE_STATE_OK,
            [0, 0, 0, 0], 0, 0)
    if msgid == P.MSG_SYSTEM_TIME:
        return system_time(vehicle.unix_epoch_s, snap.t_s)
    if msgid == P.MSG_EXTENDED_SYS_STATE:
        return extended_sys_state(vehicle.landed_state)
    if msgid == P.MSG_HOME_POSITION:
        return vehicle.home_position_message()
    if msgid == P.MSG_MISSION_CURRENT:
        return vehicle.mission_current_message()
    if msgid == P.MSG_HEARTBEAT:
        return vehicle.heartbeat_message()
    if msgid == P.MSG_AUTOPILOT_VERSION:
        return vehicle.autopilot_version_message()
    return None
