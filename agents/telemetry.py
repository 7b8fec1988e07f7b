"""The fleet's telemetry at one tick, typed and in SI units (`TelemetrySnapshot`): what `agents.encode` turns
into MAVLink messages."""
from __future__ import annotations

import dataclasses
import math

import numpy as np

EARTH_RADIUS_M = 6378137.0

# SERVO_OUTPUT_RAW order: the real autopilots' quad-X outputs (ArduPilot MOTOR_FRAME_TYPE_X and PX4's
# quad_x geometry): servo1 front-right, servo2 rear-left, servo3 front-left, servo4 rear-right.
# Our motors are the paper's eq. 11 order (index 0 front-left, 1 front-right, 2 rear-right, 3 rear-left).
SERVO_FROM_MOTOR = (1, 3, 0, 2)
"""servo k (k = 0..3 for servo1..servo4) shows motor index SERVO_FROM_MOTOR[k] of the paper's order."""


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
