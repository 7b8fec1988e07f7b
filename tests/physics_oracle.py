"""The test oracle of the compiled kernels: the fleet's control period and the onboard attitude loop as numpy
array operations (sim.dynamics.Dynamics, flight.attitude's torque and allocation), as they ran before the
kernels (sim.kernels, flight.attitude_kernel) replaced them on the production path."""
from __future__ import annotations

import numpy as np

from flight.attitude import AttitudeLqr, AttitudeThrustSetpoint
from model import quaternion as quat
from sim.dynamics import Inputs
from sim.fleet import Fleet


class NumpyFleet(Fleet):
    """Fleet.step in numpy: ESC map, RK4 substeps with disturbances sampled and held, ground contact."""

    def step(self, pwm_us: np.ndarray) -> None:
        pwm = np.asarray(pwm_us, dtype=float)
        pwm = np.where(np.isfinite(pwm), pwm, 1000.0)
        self._pwm_us = np.clip(pwm, 1000.0, 2000.0)
        w_cmd = self.airframe.pwm_to_rotor_speed_cmd(self._pwm_us).T
        dt = self.dt_physics_s
        t0 = self.t_s
        for k in range(self.substeps):
            if self.disturbances:
                dist = self._disturbance(t0 + k * dt)
                self._apply_angle_offset(dist.angle_frd_rad)
                u = Inputs(w_cmd, dist.force_ned_n.T, dist.torque_frd_nm.T)
            else:
                u = Inputs(w_cmd)
            v_before = self.x[3:6].copy()
            self.x[...] = self.dynamics.rk4_step(self.x, u, dt)
            if self.ground:
                self._ground_contact()
        self.acc_ned_m_s2 = ((self.x[3:6] - v_before) / dt).T
        self.steps += 1

    def _ground_contact(self) -> None:
        hit = self.x[2] >= 0.0
        if hit.any():
            x = self.x
            newly = hit & ~self.on_ground
            if newly.any():
                self.touchdown_speed_m_s[newly] = np.linalg.norm(x[3:6, newly], axis=0)
            x[2, hit] = 0.0
            x[3:6, hit] = 0.0
            x[10:13, hit] = 0.0
            yaw = quat.yaw_of(x[6:10, hit].T)
            x[6:10, hit] = quat.from_euler(np.zeros_like(yaw), np.zeros_like(yaw), yaw).T
        self.on_ground = hit


class NumpyAttitudeLqr(AttitudeLqr):
    """AttitudeLqr.update in numpy: torque, allocation, the ESC's inverse map."""

    def update(self, q_wxyz: np.ndarray, omega_frd_rad_s: np.ndarray, sp: AttitudeThrustSetpoint) -> np.ndarray:
        return self.airframe.thrust_to_pwm_us(self.rotor_thrusts(q_wxyz, omega_frd_rad_s, sp))
