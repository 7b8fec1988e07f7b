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

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents import personality as P
from agents.land_detector import LandedState
from agents.telemetry import FleetTelemetry, TelemetrySnapshot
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
    """A scaled value as its integer field: NaN -> 0, round half to even, clamped (`_clamp_rows` over arrays)."""
    if x != x:
        return 0
    r = round(x)  # an int (OverflowError on an infinity: pymavlink's path refuses it)
    return lo if r < lo else hi if r > hi else r


# ---- the scaled integers of the streamed telemetry, written once for both paths -----------------------------
RAD_TO_DEG = 180.0 / math.pi
"""math.degrees' and numpy.degrees' own factor: x * RAD_TO_DEG is bit for bit either of them."""


def time_boot_ms(t_s: float) -> int:
    """The vehicle's clock as time_boot_ms (uint32 ms, wrapping)."""
    return int(t_s * 1000.0) & 0xFFFFFFFF


def time_usec_u32(t_s: float) -> int:
    """SERVO_OUTPUT_RAW's time_usec (a uint32 of us, wrapping)."""
    return int(t_s * 1e6) & 0xFFFFFFFF


LAT_E7 = (1e7, -900000000, 900000000)
LON_E7 = (1e7, -1800000000, 1800000000)
ALT_MM = (1000.0, -2**31, 2**31 - 1)
SPEED_CM_S = (100.0, -32768, 32767)
HDG_CDEG = (100.0, 0, 35999)
GLOBAL_POSITION_INT_SCALED = (("lat", LAT_E7), ("lon", LON_E7), ("alt", ALT_MM), ("relative_alt", ALT_MM),
                              ("vx", SPEED_CM_S), ("vy", SPEED_CM_S), ("vz", SPEED_CM_S), ("hdg", HDG_CDEG))
"""GLOBAL_POSITION_INT's integer fields after time_boot_ms, in pymavlink's argument order: (name, (the factor
from `global_position_int_values`' unit, the field's bounds))."""
_GPI_SCALES = tuple(scaling for _, scaling in GLOBAL_POSITION_INT_SCALED)


def global_position_int_values(lat_deg, lon_deg, alt_amsl_m, pos_down_m, vel_n_m_s, vel_e_m_s, vel_d_m_s,
                               yaw_rad) -> tuple:
    """GLOBAL_POSITION_INT's values before scaling (deg, deg, m AMSL, m above home, m/s NED, heading deg in
    [0, 360)), in the order of `GLOBAL_POSITION_INT_SCALED`: for one vehicle (floats) or many (arrays) alike."""
    return (lat_deg, lon_deg, alt_amsl_m, -pos_down_m, vel_n_m_s, vel_e_m_s, vel_d_m_s,
            (yaw_rad * RAD_TO_DEG) % 360.0)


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
def heartbeat_fields(autopilot: int, custom_mode: int, *, guided: bool, auto: bool, armed: bool,
                     system_status: int) -> tuple:
    """HEARTBEAT's fields in pymavlink's argument order."""
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    if guided:
        base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    if auto:
        base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
    if armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    return (mavlink.MAV_TYPE_QUADROTOR, autopilot, base, custom_mode, system_status, 3)


def sys_status(snap: TelemetrySnapshot, i: int, counters, prearm_ok: bool):
    """Pre-arm checks present and enabled, healthy while they pass (or armed), as both firmwares report; the
    link's drop rate and error counts from its counters."""
    vt = snap.vehicles[i]
    return mavlink.MAVLink_sys_status_message(*sys_status_fields(vt.battery_v, vt.battery_a,
                                                                 vt.battery_remaining_pct, counters, prearm_ok))


def sys_status_fields(battery_v: float, battery_a: float, remaining_pct: float, counters, prearm_ok: bool) -> tuple:
    """SYS_STATUS's fields in pymavlink's argument order (mV, cA, %, the link's counts)."""
    present = SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK
    health = SENSORS | (mavlink.MAV_SYS_STATUS_PREARM_CHECK if prearm_ok else 0)
    c = counters
    drop = int(min(10000, 10000 * c.rejected / max(1, c.rx_messages + c.rejected)))
    return (present, present, health, 0, int(min(65535, max(0, battery_v * 1000))),
            int(min(32767, max(-1, battery_a * 100))), int(max(0, min(100, remaining_pct))),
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
    return mavlink.MAVLink_system_time_message(int((unix_epoch_s + t_s) * 1e6), time_boot_ms(t_s))


def extended_sys_state(landed_state: LandedState):
    return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                      MAV_LANDED_STATE[landed_state])


# ---- streamed telemetry -----------------------------------------------------------------------------------
def stream_message(msgid: int, snap: TelemetrySnapshot, i: int, vehicle):
    """The MAVLink message `msgid` for vehicle row `i` (None: not one we stream)."""
    ms = time_boot_ms(snap.t_s)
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
        return mavlink.MAVLink_servo_output_raw_message(time_usec_u32(snap.t_s), 0, s[0], s[1], s[2], s[3],
                                                        0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    if msgid == P.MSG_GLOBAL_POSITION_INT:
        values = global_position_int_values(vt.lat_deg, vt.lon_deg, vt.alt_amsl_m, vt.pos_local_ned_m[2],
                                            *vt.vel_ned_m_s, vt.euler_rad[2])
        return mavlink.MAVLink_global_position_int_message(
            ms, *[_clamp_i(x * k, lo, hi) for x, (k, lo, hi) in zip(values, _GPI_SCALES)])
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
            int(snap.t_s * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX, _clamp_i(vt.lat_deg * LAT_E7[0], *LAT_E7[1:]),
            _clamp_i(vt.lon_deg * LON_E7[0], *LON_E7[1:]), _clamp_i(vt.alt_amsl_m * ALT_MM[0], *ALT_MM[1:]), 80, 120,
            _clamp_i(math.hypot(vx, vy) * 100.0, 0, 65534), _clamp_i(cog * HDG_CDEG[0], *HDG_CDEG[1:]), 12,
            _clamp_i(vt.alt_amsl_m * ALT_MM[0], *ALT_MM[1:]), 300, 500, 100, 0, 0)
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


# ---- streamed telemetry, the whole fleet at once (link.batch_codec) ---------------------------------------------
BATCHED = {P.MSG_ATTITUDE_QUATERNION: "ATTITUDE_QUATERNION", P.MSG_ATTITUDE: "ATTITUDE",
           P.MSG_LOCAL_POSITION_NED: "LOCAL_POSITION_NED", P.MSG_SERVO_OUTPUT_RAW: "SERVO_OUTPUT_RAW",
           P.MSG_GLOBAL_POSITION_INT: "GLOBAL_POSITION_INT", P.MSG_ATTITUDE_TARGET: "ATTITUDE_TARGET",
           P.MSG_HEARTBEAT: "HEARTBEAT", P.MSG_SYS_STATUS: "SYS_STATUS"}
"""The streamed messages `stream_columns` builds for many vehicles at once (msgid -> name), each the same fields
as `stream_message` gives pymavlink."""

_FLOAT32_MAX = float(np.finfo(np.float32).max)


def _clamp_rows(x: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """`_clamp_i` over an array (NaN -> 0, round half to even, then clamped); an infinity, on which `_clamp_i`
    raises, is the caller's to refuse."""
    return np.where(np.isnan(x), 0.0, np.clip(np.rint(x), lo, hi)).astype(np.int64)


def _fits_float32(*arrays) -> np.ndarray:
    """Rows whose every value packs as a float32 as struct.pack packs it (pymavlink raises on a finite value
    beyond float32's range; numpy would write an infinity)."""
    ok = None
    for a in arrays:
        a = np.asarray(a, dtype=np.float64)
        bad = np.isfinite(a) & (np.abs(a) > _FLOAT32_MAX)
        row = ~(bad.reshape(len(a), -1).any(axis=1))
        ok = row if ok is None else ok & row
    return ok


def stream_columns(msgid: int, tel: FleetTelemetry, rows: np.ndarray, vehicles) -> tuple[dict, np.ndarray]:
    """Message `msgid` (one of `BATCHED`) for the vehicles of `rows` (indices into the fleet's arrays;
    `vehicles`: their `agents.vehicle.Vehicle`s, in the same order), as `link.batch_codec.FleetEncoder` fields
    (pymavlink names, MAVLink units: the scaled integers are made here), and which rows may be encoded so: a
    row that is not (a value pymavlink would refuse) goes to `stream_message`, to be packed (or refused) by
    pymavlink as before."""
    k = len(rows)
    ms = np.full(k, time_boot_ms(tel.t_s), dtype=np.int64)
    if msgid == P.MSG_ATTITUDE_QUATERNION:
        q, w = tel.q_wxyz[rows], tel.omega_frd_rad_s[rows]
        return ({"time_boot_ms": ms, "q1": q[:, 0], "q2": q[:, 1], "q3": q[:, 2], "q4": q[:, 3],
                 "rollspeed": w[:, 0], "pitchspeed": w[:, 1], "yawspeed": w[:, 2],
                 "repr_offset_q": np.zeros((k, 4))}, _fits_float32(q, w))
    if msgid == P.MSG_ATTITUDE:
        e, w = tel.euler_rad[rows], tel.omega_frd_rad_s[rows]
        return ({"time_boot_ms": ms, "roll": e[:, 0], "pitch": e[:, 1], "yaw": e[:, 2], "rollspeed": w[:, 0],
                 "pitchspeed": w[:, 1], "yawspeed": w[:, 2]}, _fits_float32(e, w))
    if msgid == P.MSG_LOCAL_POSITION_NED:
        x, v = tel.pos_local_ned_m[rows], tel.vel_ned_m_s[rows]
        return ({"time_boot_ms": ms, "x": x[:, 0], "y": x[:, 1], "z": x[:, 2], "vx": v[:, 0], "vy": v[:, 1],
                 "vz": v[:, 2]}, _fits_float32(x, v))
    if msgid == P.MSG_SERVO_OUTPUT_RAW:
        s = tel.servo_pwm_us[rows]
        zero = np.zeros(k, dtype=np.int64)
        fields = {"time_usec": np.full(k, time_usec_u32(tel.t_s), dtype=np.int64), "port": zero}
        for j in range(16):
            fields[f"servo{j + 1}_raw"] = s[:, j] if j < 4 else zero
        return fields, ((s >= 0) & (s <= 65535)).all(axis=1)
    if msgid == P.MSG_GLOBAL_POSITION_INT:
        values = global_position_int_values(tel.lat_deg[rows], tel.lon_deg[rows], tel.alt_amsl_m[rows],
                                            tel.pos_local_ned_m[rows, 2], *tel.vel_ned_m_s[rows].T,
                                            tel.euler_rad[rows, 2])
        ok = np.ones(k, dtype=bool)
        fields = {"time_boot_ms": ms}
        for x, (name, (scale, lo, hi)) in zip(values, GLOBAL_POSITION_INT_SCALED):
            x = x * scale
            inf = np.isinf(x)
            ok &= ~inf
            fields[name] = _clamp_rows(np.where(inf, 0.0, x), lo, hi)
        return fields, ok
    if msgid == P.MSG_ATTITUDE_TARGET:
        q, r, thr = tel.att_target_q[rows], tel.att_target_rates[rows], tel.att_target_thrust[rows]
        return ({"time_boot_ms": ms, "type_mask": np.zeros(k, dtype=np.int64), "q": q, "body_roll_rate": r[:, 0],
                 "body_pitch_rate": r[:, 1], "body_yaw_rate": r[:, 2], "thrust": thr}, _fits_float32(q, r, thr))
    if msgid == P.MSG_HEARTBEAT:
        return _per_vehicle("HEARTBEAT", [v.heartbeat_fields() for v in vehicles])
    if msgid == P.MSG_SYS_STATUS:
        bv, ba, bp = (getattr(tel, f)[rows].tolist() for f in ("battery_v", "battery_a", "battery_remaining_pct"))
        return _per_vehicle("SYS_STATUS", [sys_status_fields(bv[j], ba[j], bp[j], v.link_counters, v.prearm_ok())
                                           for j, v in enumerate(vehicles)])
    raise ValueError(f"stream_columns: message {msgid} is not batched")


def _per_vehicle(name: str, records: list[tuple]) -> tuple[dict, np.ndarray]:
    """Fields made one vehicle at a time (its own state), in pymavlink's argument order, as columns; a row with a
    value outside its field's integer range goes to pymavlink."""
    klass = mavlink.mavlink_map[getattr(mavlink, f"MAVLINK_MSG_ID_{name}")]
    cols = np.array(records, dtype=np.int64).reshape(len(records), len(klass.fieldnames))
    ok = np.ones(len(records), dtype=bool)
    fields = {}
    for j, (f, code) in enumerate(zip(klass.fieldnames, _codes(klass))):
        info = np.iinfo(_INT_CODES[code])
        ok &= (cols[:, j] >= info.min) & (cols[:, j] <= info.max)
        fields[f] = cols[:, j]
    return fields, ok


_INT_CODES = {"B": np.uint8, "b": np.int8, "H": np.uint16, "h": np.int16, "I": np.uint32, "i": np.int32,
              "Q": np.uint64, "q": np.int64}


def _codes(klass) -> list[str]:
    """Each field's struct code, in pymavlink's argument (not wire) order."""
    wire = dict(zip(klass.ordered_fieldnames, (c for c in klass.native_format.decode() if c != "<")))
    return [wire[f] for f in klass.fieldnames]
