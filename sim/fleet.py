"""The fleet: N quadrotors advanced together, one control period per `step(pwm_us)`.

Pipeline of one control period (ArduPilot SITL's order): ESC map (PWM -> rotor speed command), then
`physics_hz / control_hz` RK4 substeps, each with disturbances sampled and held, then ground contact; the
ESC map, the substeps and the contact run compiled over the whole fleet (sim.kernels), the disturbances in numpy.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from model import quaternion as quat
from model.airframe import Airframe
from sim.disturbances import Disturbance, DisturbanceSample
from sim.dynamics import STATE_SIZE, Dynamics
from sim.kernels import fleet_substeps, physics_params


@dataclasses.dataclass
class FleetState:
    """Views into the fleet's state array (shape (N, ...)); writing to them writes the fleet, and they stay
    valid across steps (the fleet updates its state array in place)."""

    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    q_wxyz: np.ndarray
    """Attitude, body FRD -> world NED, scalar first."""
    omega_frd_rad_s: np.ndarray
    rotor_speed_rad_s: np.ndarray
    """Paper eq. 11 order: front-left, front-right, rear-right, rear-left."""


class Fleet:
    """N quadrotors of one airframe.

    Parameters
    ----------
    n : number of vehicles.
    airframe : the true airframe of every vehicle.
    physics_hz, control_hz : physics_hz must be an integer multiple of control_hz.
    pos0_ned_m : (N, 3) initial positions (default: all at the origin, on the ground).
    yaw0_rad : (N,) initial headings.
    disturbances : disturbances summed at every physics step.
    ground : whether the ground plane z = 0 (NED) is solid.
    """

    def __init__(self, n: int, airframe: Airframe | None = None, *, physics_hz: float = 400.0,
                 control_hz: float = 200.0, pos0_ned_m=None, yaw0_rad=None,
                 disturbances: Sequence[Disturbance] = (), ground: bool = True) -> None:
        if int(n) != n or n < 1:
            raise ValueError(f"a fleet needs at least one vehicle, got n={n!r}")
        if not (control_hz > 0 and physics_hz > 0):
            raise ValueError("rates must be positive")
        ratio = physics_hz / control_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"physics_hz ({physics_hz}) must be an integer multiple of control_hz ({control_hz})")
        self.n = int(n)
        self.airframe = airframe or Airframe()
        self.control_hz = float(control_hz)
        self.physics_hz = float(physics_hz)
        self.substeps = int(round(ratio))
        self.dt_s = 1.0 / self.control_hz
        self.dt_physics_s = self.dt_s / self.substeps
        self.dynamics = Dynamics(self.airframe)
        self.disturbances = list(disturbances)
        self.ground = ground
        self.steps = 0
        self.x = np.zeros((STATE_SIZE, self.n))  # one row per component: see sim.dynamics
        self.x[6] = 1.0
        if pos0_ned_m is not None:
            p0 = np.asarray(pos0_ned_m, dtype=float)
            if p0.shape != (self.n, 3) or not np.all(np.isfinite(p0)):
                raise ValueError(f"pos0_ned_m must be a finite array of shape ({self.n}, 3)")
            if ground and np.any(p0[:, 2] > 0):
                raise ValueError("a vehicle cannot start below the ground (z_ned > 0)")
            self.x[0:3] = p0.T
        if yaw0_rad is not None:
            yaw = np.broadcast_to(np.asarray(yaw0_rad, dtype=float), (self.n,))
            self.x[6:10] = quat.from_euler(np.zeros(self.n), np.zeros(self.n), yaw).T
        self.acc_ned_m_s2 = np.zeros((self.n, 3))
        self.touchdown_speed_m_s = np.zeros(self.n)
        self._pwm_us = np.full((self.n, 4), 1000.0)
        self._applied_angle = np.zeros((self.n, 3))
        self.on_ground = self._contact_mask() if ground else np.zeros(self.n, dtype=bool)
        self._kernel_params = physics_params(self.airframe)
        self._no_wrench = np.zeros((3, self.n))

    # ---- views ----------------------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        """Simulated time, s (an exact multiple of the control period)."""
        return self.steps * self.dt_s

    @property
    def state(self) -> FleetState:
        x = self.x
        return FleetState(x[0:3].T, x[3:6].T, x[6:10].T, x[10:13].T, x[13:17].T)

    @property
    def rotor_thrust_n(self) -> np.ndarray:
        return self.dynamics.rotor_thrusts_n(self.x[13:17]).T

    @property
    def pwm_us(self) -> np.ndarray:
        """The last pulses applied, (N, 4), paper motor order."""
        return self._pwm_us

    # ---- stepping ---------------------------------------------------------------------------------------
    def step(self, pwm_us: np.ndarray) -> None:
        """Hold `pwm_us` (N, 4; clipped to 1000-2000, NaN treated as 1000) for one control period."""
        pwm = np.asarray(pwm_us, dtype=float)
        if pwm.shape != (self.n, 4):
            raise ValueError(f"pwm_us must have shape ({self.n}, 4), got {pwm.shape}")
        pwm = np.where(np.isfinite(pwm), pwm, 1000.0)
        self._pwm_us = np.clip(pwm, 1000.0, 2000.0)
        dt = self.dt_physics_s
        acc = np.empty((3, self.n))
        args = (self.ground, self.on_ground, self.touchdown_speed_m_s, acc, *self._kernel_params)
        if not self.disturbances:
            fleet_substeps(self.x, self._pwm_us, self._no_wrench, self._no_wrench, dt, self.substeps, *args)
        else:
            t0 = self.t_s
            for k in range(self.substeps):  # disturbances sampled at every physics step, held over it
                dist = self._disturbance(t0 + k * dt)
                self._apply_angle_offset(dist.angle_frd_rad)
                fleet_substeps(self.x, self._pwm_us, np.ascontiguousarray(dist.force_ned_n.T),
                               np.ascontiguousarray(dist.torque_frd_nm.T), dt, 1, *args)
        self.acc_ned_m_s2 = acc.T
        self.steps += 1

    def _disturbance(self, t: float) -> DisturbanceSample:
        total = DisturbanceSample.zeros(self.n)
        for d in self.disturbances:
            total.add(d.sample(t, self.x[0:3].T, self.x[3:6].T))
        return total

    def _apply_angle_offset(self, angle_frd_rad: np.ndarray) -> None:
        """Displace each attitude by the change of its additive angle offset since the last physics step."""
        delta = angle_frd_rad - self._applied_angle
        if not np.any(delta):
            return
        self._applied_angle = np.array(angle_frd_rad, dtype=float)
        dq = quat.from_rotation_vector(delta)
        self.x[6:10] = quat.normalize(quat.multiply(self.x[6:10].T, dq)).T

    def _contact_mask(self) -> np.ndarray:
        """Ground contact (sim.kernels): a vehicle at or below z = 0 rests on the ground: it stops, and its
        attitude is levelled (yaw kept).  It lifts off as soon as its thrust exceeds its weight, since the next
        step then carries it above z = 0."""
        return self.x[2] >= 0.0

    # ---- per-vehicle helpers -------------------------------------------------------------------------
    def place(self, i: int, pos_ned_m, yaw_rad: float = 0.0) -> None:
        """Put vehicle i at rest at a position and heading (rotors stopped)."""
        p = np.asarray(pos_ned_m, dtype=float).reshape(3)
        if not np.all(np.isfinite(p)):
            raise ValueError("position must be finite")
        self.x[:, i] = 0.0
        self.x[0:3, i] = p
        self.x[6:10, i] = quat.from_euler(0.0, 0.0, yaw_rad)
        self.on_ground[i] = self.ground and p[2] >= 0.0

    def hover_state(self, i: int | None = None) -> None:
        """Spin the rotors of vehicle i (all when None) at hover speed (for tests starting in the air)."""
        idx = slice(None) if i is None else i
        self.x[13:17, idx] = self.airframe.hover_rotor_speed_rad_s
        self._pwm_us[idx] = self.airframe.hover_pwm_us


def hover_pwm(fleet: Fleet) -> np.ndarray:
    return np.full((fleet.n, 4), fleet.airframe.hover_pwm_us)


__all__ = ["Fleet", "FleetState", "hover_pwm"]
