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
class FleetTelemetry:
    """The fleet's telemetry at one tick as arrays (row i: vehicle i), SI: what `TelemetrySnapshot` holds as
    Python numbers, and what the batch encoder (`agents.encode.stream_columns`) reads.  Fields as
    `VehicleTelemetry`'s, each of shape (N,) or (N, k)."""

    t_s: float
    pos_local_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    acc_ned_m_s2: np.ndarray
    q_wxyz: np.ndarray
    euler_rad: np.ndarray
    omega_frd_rad_s: np.ndarray
    servo_pwm_us: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_amsl_m: np.ndarray
    att_target_q: np.ndarray
    att_target_thrust: np.ndarray
    att_target_rates: np.ndarray
    battery_v: np.ndarray
    battery_a: np.ndarray
    battery_used_mah: np.ndarray
    battery_remaining_pct: np.ndarray
    battery_energy_j: np.ndarray

    @classmethod
    def build(cls, t_s, pos_ned_m, home_ned_m, vel, acc, q, omega, pwm_us, origin_lat_lon_alt,
              att_target_q, att_target_thrust, att_target_rates, batt_v, batt_a, batt_used_mah, batt_pct,
              batt_energy_j) -> "FleetTelemetry":
        from model import quaternion as Q

        local = pos_ned_m - home_ned_m
        roll, pitch, yaw = Q.to_euler(q)
        lat, lon, alt = ned_to_lla(pos_ned_m, origin_lat_lon_alt)
        servo = np.rint(np.asarray(pwm_us)[:, SERVO_FROM_MOTOR]).astype(int)
        return cls(t_s, local, vel, acc, q, np.stack((roll, pitch, yaw), axis=1), omega, servo, lat, lon, alt,
                   att_target_q, att_target_thrust, att_target_rates, batt_v, batt_a, batt_used_mah, batt_pct,
                   batt_energy_j)

    def snapshot(self) -> "TelemetrySnapshot":
        columns = [getattr(self, f).tolist() for f in VehicleTelemetry._fields]
        return TelemetrySnapshot(self.t_s, tuple(map(VehicleTelemetry._make, zip(*columns))))


@dataclasses.dataclass(frozen=True)
class TelemetrySnapshot:
    """The fleet's state at one tick: its time and one `VehicleTelemetry` per vehicle (built from one ``tolist``
    per fleet array, not one per vehicle).  Built lazily once per tick by the swarm when any vehicle has a message
    due that the batch encoder does not encode."""

    t_s: float
    vehicles: tuple[VehicleTelemetry, ...]

    @classmethod
    def build(cls, *args) -> "TelemetrySnapshot":
        """`FleetTelemetry.build`'s arguments."""
        return FleetTelemetry.build(*args).snapshot()
