"""Telemetry in simulated time: which message is due when (`StreamScheduler`), and the encode edge
(`TelemetrySnapshot`, `encode`) where SI state becomes MAVLink's scaled integers.

Rates come from three sources, highest priority first (as ArduPilot's GCS_MAVLINK does):
SET_MESSAGE_INTERVAL overrides per message (-1 stops a message, 0 returns it to its default), then the
ArduPilot stream-group rates set by REQUEST_DATA_STREAM / the SR0_* parameters, then the personality's
default streams.  Intervals are kept in phase (``next_due += interval``), so the rate over a window is exact to
one control tick; a rate above the control rate is capped at the control rate.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents import personality as P

EARTH_RADIUS_M = 6378137.0
MAV_LANDED_STATE = {"on_ground": mavlink.MAV_LANDED_STATE_ON_GROUND, "in_air": mavlink.MAV_LANDED_STATE_IN_AIR,
                    "takeoff": mavlink.MAV_LANDED_STATE_TAKEOFF, "landing": mavlink.MAV_LANDED_STATE_LANDING}

# SERVO_OUTPUT_RAW order: the real autopilots' quad-X outputs (ArduPilot MOTOR_FRAME_TYPE_X and PX4's
# quad_x geometry): servo1 front-right, servo2 rear-left, servo3 front-left, servo4 rear-right.
# Our motors are the paper's eq. 11 order (index 0 front-left, 1 front-right, 2 rear-right, 3 rear-left).
SERVO_FROM_MOTOR = (1, 3, 0, 2)
"""servo k (k = 0..3 for servo1..servo4) shows motor index SERVO_FROM_MOTOR[k] of the paper's order."""


class StreamScheduler:
    """Per-vehicle periodic messages: ``due(t_s)`` returns the message ids to send this tick."""

    def __init__(self, defaults_hz: dict[int, float], control_hz: float) -> None:
        self.control_hz = float(control_hz)
        self._defaults_hz = dict(defaults_hz)
        self._group_hz: dict[int, float] = {}
        self._override_s: dict[int, float] = {}  # msgid -> interval (s); math.inf = stopped
        self._interval_s: dict[int, float] = {}
        self._next_s: dict[int, float] = {}
        self._next_any = math.inf
        self._now = 0.0
        self._recompute()

    # ---- configuration ------------------------------------------------------------------------------
    def set_default_hz(self, msgid: int, hz: float) -> None:
        self._defaults_hz[msgid] = hz
        self._recompute()

    def set_group_hz(self, msgids: tuple[int, ...], hz: float) -> None:
        for m in msgids:
            self._group_hz[m] = float(hz)
        self._recompute()

    def set_interval_us(self, msgid: int, interval_us: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: -1 stop, 0 default, > 0 interval in microseconds."""
        if interval_us < 0:
            self._override_s[msgid] = math.inf
        elif interval_us == 0:
            self._override_s.pop(msgid, None)
        else:
            self._override_s[msgid] = interval_us * 1e-6
        self._recompute()

    def interval_us(self, msgid: int) -> int:
        """For MESSAGE_INTERVAL: the interval in us, -1 when the message is not streamed."""
        s = self._interval_s.get(msgid)
        return -1 if s is None else int(round(s * 1e6))

    def rates_hz(self) -> dict[int, float]:
        return {m: 1.0 / s for m, s in self._interval_s.items()}

    def _recompute(self) -> None:
        min_s = 1.0 / self.control_hz
        new: dict[int, float] = {}
        for m in set(self._defaults_hz) | set(self._group_hz) | set(self._override_s):
            if m in self._override_s:
                s = self._override_s[m]
            elif self._group_hz.get(m, 0.0) > 0:
                s = 1.0 / self._group_hz[m]
            elif m in self._group_hz and m not in self._defaults_hz:
                continue
            elif self._defaults_hz.get(m, 0.0) > 0:
                s = 1.0 / self._defaults_hz[m]
            else:
                continue
            if math.isfinite(s):
                new[m] = max(s, min_s)
        for m, s in new.items():
            if m not in self._next_s:
                self._next_s[m] = self._now  # a new stream starts at once
            elif self._interval_s.get(m) != s:
                self._next_s[m] = min(self._next_s[m], self._now + s)
        for m in list(self._next_s):
            if m not in new:
                del self._next_s[m]
        self._interval_s = new
        self._next_any = min(self._next_s.values(), default=math.inf)

    # ---- per tick -------------------------------------------------------------------------------------
    def due(self, t_s: float) -> list[int]:
        self._now = t_s
        if t_s + 1e-9 < self._next_any:
            return []
        out = []
        eps = 1e-9
        for m, nxt in self._next_s.items():
            if t_s + eps >= nxt:
                out.append(m)
                s = self._interval_s[m]
                nxt += s
                if nxt <= t_s + eps:  # fell behind by more than one interval: restart the phase
                    nxt = t_s + s
                self._next_s[m] = nxt
        self._next_any = min(self._next_s.values(), default=math.inf)
        return out


@dataclasses.dataclass
class TelemetrySnapshot:
    """The fleet's state at one tick as Python lists (one ``tolist`` per array, not per vehicle).

    Built lazily once per tick by the swarm when any vehicle has a message due.  Local positions are relative
    to each vehicle's home (its spawn point, the EKF origin of a real SITL instance).
    """

    t_s: float
    pos_local_ned_m: list
    vel_ned_m_s: list
    acc_ned_m_s2: list
    q_wxyz: list
    euler_rad: list
    omega_frd_rad_s: list
    servo_pwm_us: list
    lat_deg: list
    lon_deg: list
    alt_amsl_m: list
    att_target_q: list
    att_target_thrust: list
    att_target_rates: list
    battery_v: list
    battery_a: list
    battery_used_mah: list
    battery_remaining_pct: list
    battery_energy_j: list

    @classmethod
    def build(cls, t_s, pos_ned_m, home_ned_m, vel, acc, q, omega, pwm_us, origin_lat_lon_alt,
              att_target_q, att_target_thrust, att_target_rates, batt_v, batt_a, batt_used_mah, batt_pct,
              batt_energy_j) -> "TelemetrySnapshot":
        from model import quaternion as Q

        local = pos_ned_m - home_ned_m
        roll, pitch, yaw = Q.to_euler(q)
        lat0, lon0, alt0 = origin_lat_lon_alt
        lat = lat0 + np.degrees(pos_ned_m[:, 0] / EARTH_RADIUS_M)
        lon = lon0 + np.degrees(pos_ned_m[:, 1] / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
        servo = np.asarray(pwm_us)[:, SERVO_FROM_MOTOR]
        return cls(t_s, local.tolist(), vel.tolist(), acc.tolist(), q.tolist(),
                   np.stack((roll, pitch, yaw), axis=1).tolist(), omega.tolist(),
                   np.rint(servo).astype(int).tolist(), lat.tolist(), lon.tolist(),
                   (alt0 - pos_ned_m[:, 2]).tolist(), att_target_q.tolist(), att_target_thrust.tolist(),
                   att_target_rates.tolist(), batt_v.tolist(), batt_a.tolist(), batt_used_mah.tolist(),
                   batt_pct.tolist(), batt_energy_j.tolist())


def _clamp_i(x: float, lo: int, hi: int) -> int:
    if x != x:
        return 0
    return int(max(lo, min(hi, round(x))))


def encode(msgid: int, snap: TelemetrySnapshot, i: int, vehicle) -> mavlink.MAVLink_message | None:
    """The MAVLink message `msgid` for vehicle row `i` (the only place SI values become scaled integers)."""
    ms = int(snap.t_s * 1000.0) & 0xFFFFFFFF
    if msgid == P.MSG_ATTITUDE_QUATERNION:
        w, x, y, z = snap.q_wxyz[i]
        p, q, r = snap.omega_frd_rad_s[i]
        return mavlink.MAVLink_attitude_quaternion_message(ms, w, x, y, z, p, q, r, [0.0, 0.0, 0.0, 0.0])
    if msgid == P.MSG_ATTITUDE:
        ro, pi, ya = snap.euler_rad[i]
        p, q, r = snap.omega_frd_rad_s[i]
        return mavlink.MAVLink_attitude_message(ms, ro, pi, ya, p, q, r)
    if msgid == P.MSG_LOCAL_POSITION_NED:
        x, y, z = snap.pos_local_ned_m[i]
        vx, vy, vz = snap.vel_ned_m_s[i]
        return mavlink.MAVLink_local_position_ned_message(ms, x, y, z, vx, vy, vz)
    if msgid == P.MSG_SERVO_OUTPUT_RAW:
        s = snap.servo_pwm_us[i]
        return mavlink.MAVLink_servo_output_raw_message(int(snap.t_s * 1e6) & 0xFFFFFFFF, 0, s[0], s[1], s[2], s[3],
                                                        0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    if msgid == P.MSG_GLOBAL_POSITION_INT:
        vx, vy, vz = snap.vel_ned_m_s[i]
        yaw_deg = math.degrees(snap.euler_rad[i][2]) % 360.0
        rel = -snap.pos_local_ned_m[i][2]
        return mavlink.MAVLink_global_position_int_message(
            ms, _clamp_i(snap.lat_deg[i] * 1e7, -900000000, 900000000),
            _clamp_i(snap.lon_deg[i] * 1e7, -1800000000, 1800000000),
            _clamp_i(snap.alt_amsl_m[i] * 1000.0, -2**31, 2**31 - 1), _clamp_i(rel * 1000.0, -2**31, 2**31 - 1),
            _clamp_i(vx * 100, -32768, 32767), _clamp_i(vy * 100, -32768, 32767), _clamp_i(vz * 100, -32768, 32767),
            _clamp_i(yaw_deg * 100, 0, 35999))
    if msgid == P.MSG_ATTITUDE_TARGET:
        w, x, y, z = snap.att_target_q[i]
        p, q, r = snap.att_target_rates[i]
        return mavlink.MAVLink_attitude_target_message(ms, 0, [w, x, y, z], p, q, r, snap.att_target_thrust[i])
    if msgid == P.MSG_VFR_HUD:
        vx, vy, vz = snap.vel_ned_m_s[i]
        gs = math.hypot(vx, vy)
        hdg = _clamp_i(math.degrees(snap.euler_rad[i][2]) % 360.0, 0, 359)
        thr = _clamp_i(100.0 * snap.att_target_thrust[i], 0, 100)
        return mavlink.MAVLink_vfr_hud_message(gs, gs, hdg, thr, snap.alt_amsl_m[i], -vz)
    if msgid == P.MSG_GPS_RAW_INT:  # a perfect 3D fix (the telemetry is the true state)
        vx, vy, _vz = snap.vel_ned_m_s[i]
        cog = math.degrees(math.atan2(vy, vx)) % 360.0 if math.hypot(vx, vy) > 0.05 else 0.0
        return mavlink.MAVLink_gps_raw_int_message(
            int(snap.t_s * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX, _clamp_i(snap.lat_deg[i] * 1e7, -900000000, 900000000),
            _clamp_i(snap.lon_deg[i] * 1e7, -1800000000, 1800000000),
            _clamp_i(snap.alt_amsl_m[i] * 1000.0, -2**31, 2**31 - 1), 80, 120,
            _clamp_i(math.hypot(vx, vy) * 100.0, 0, 65534), _clamp_i(cog * 100.0, 0, 35999), 12,
            _clamp_i(snap.alt_amsl_m[i] * 1000.0, -2**31, 2**31 - 1), 300, 500, 100, 0, 0)
    if msgid == P.MSG_EKF_STATUS_REPORT:
        flags = (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_VELOCITY_VERT
                 | mavlink.EKF_POS_HORIZ_REL | mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_POS_VERT_ABS
                 | mavlink.EKF_PRED_POS_HORIZ_REL | mavlink.EKF_PRED_POS_HORIZ_ABS)
        return mavlink.MAVLink_ekf_status_report_message(flags, 0.01, 0.01, 0.01, 0.01, 0.0, 0.0)
    if msgid == P.MSG_SYS_STATUS:
        return vehicle.sys_status_message(snap, i)
    if msgid == P.MSG_BATTERY_STATUS:
        v = snap.battery_v[i]
        cells = [_clamp_i(v / 3.0 * 1000.0, 0, 65534)] * 3 + [65535] * 7
        return mavlink.MAVLink_battery_status_message(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, cells,
            _clamp_i(snap.battery_a[i] * 100, -1, 32767), _clamp_i(snap.battery_used_mah[i], -1, 2**31 - 1),
            _clamp_i(snap.battery_energy_j[i] / 100.0, -1, 2**31 - 1),
            _clamp_i(snap.battery_remaining_pct[i], 0, 100), 0, mavlink.MAV_BATTERY_CHARGE_STATE_OK,
            [0, 0, 0, 0], 0, 0)
    if msgid == P.MSG_SYSTEM_TIME:
        return mavlink.MAVLink_system_time_message(vehicle.unix_time_us(snap.t_s), ms)
    if msgid == P.MSG_EXTENDED_SYS_STATE:
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                          MAV_LANDED_STATE[vehicle.landed_state])
    if msgid == P.MSG_HOME_POSITION:
        return vehicle.home_position_message()
    if msgid == P.MSG_MISSION_CURRENT:
        return vehicle.mission_current_message()
    if msgid == P.MSG_HEARTBEAT:
        return vehicle.heartbeat_message()
    if msgid == P.MSG_AUTOPILOT_VERSION:
        return vehicle.autopilot_version_message()
    return None
