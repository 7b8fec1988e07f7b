"""The fleet's telemetry at one tick, typed and in SI units (`TelemetrySnapshot`): what `agents.encode` turns
into MAVLink messages."""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from model.geometry import ned_to_lla

# SERVO_OUTPUT_RAW order: the real autopilots' quad-X outputs (ArduPilot MOTOR_FRAME_TYPE_X and PX4's
# quad_x geometry): servo1 front-right, servo2 rear-left, servo3 front-left, servo4 rear-right.
# Our motors are the paper's eq. 11 order (index 0 front-left, 1 front-right, 2 rear-right, 3 rear-left).
SERVO_FROM_MOTOR = (1, 3, 0, 2)
"""servo k (k = 0..3 for servo1..servo4) shows motor index SERVO_FROM_MOTOR[k] of the paper's order."""


class VehicleTelemetry(NamedTuple):
    """One vehicle's state at one tick, SI, as Python numbers (what its telemetry messages say)."""

    pos_local_ned_m: list
    """relative to its home (its spawn point, the EKF origin of a real SITL instance)"""
    vel_ned_m_s: list
    acc_ned_m_s2: list
    q_wxyz: list
    euler_rad: list
    omega_frd_rad_s: list
    servo_pwm_us: list
    """servo1..servo4 (SERVO_FROM_MOTOR), integer microseconds"""
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    att_target_q: list
    att_target_thrust: float
    att_target_rates: list
    battery_v: float
    battery_a: float
    battery_used_mah: float
    battery_remaining_pct: float
    battery_energy_j: float


@dataclasses.dataclass(frozen=True)
class TelemetrySnapshot:
    """The fleet's state at one tick: its time and one `VehicleTelemetry` per vehicle (built from one ``tolist``
    per fleet array, not one per vehicle).  Built lazily once per tick by the swarm when any vehicle has a message
    due."""

    t_s: float
    vehicles: tuple[VehicleTelemetry, ...]

    @classmethod
    def build(cls, t_s, pos_ned_m, home_ned_m, vel, acc, q, omega, pwm_us, origin_lat_lon_alt,
              att_target_q, att_target_thrust, att_target_rates, batt_v, batt_a, batt_used_mah, batt_pct,
              batt_energy_j) -> "TelemetrySnapshot":
        from model import quaternion as Q

        local = pos_ned_m - home_ned_m
        roll, pitch, yaw = Q.to_euler(q)
        lat, lon, alt = ned_to_lla(pos_ned_m, origin_lat_lon_alt)
        servo = np.asarray(pwm_us)[:, SERVO_FROM_MOTOR]
        columns = (local.tolist(), vel.tolist(), acc.tolist(), q.tolist(),
                   np.stack((roll, pitch, yaw), axis=1).tolist(), omega.tolist(),
                   np.rint(servo).astype(int).tolist(), lat.tolist(), lon.tolist(), alt.tolist(),
                   att_target_q.tolist(), att_target_thrust.tolist(), att_target_rates.tolist(), batt_v.tolist(),
                   batt_a.tolist(), batt_used_mah.tolist(), batt_pct.tolist(), batt_energy_j.tolist())
        return cls(t_s, tuple(map(VehicleTelemetry._make, zip(*columns))))
