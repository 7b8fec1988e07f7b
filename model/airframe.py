"""Airframe parameters: the paper's Table I, with the choices the paper leaves open (docs/model.md).

One frozen, validated dataclass; derived hover quantities are computed once.  The world (``sim``) uses it as
the truth, the flight code (``flight``) as its nominal model; a test may give them different instances.

Motor numbering follows the paper's eq. 11 (X frame, FRD body):

    motor 1 front-left  (+x, -y)  spins clockwise seen from above      reaction torque -z (yaw left)
    motor 2 front-right (+x, +y)  spins counter-clockwise               reaction torque +z (yaw right)
    motor 3 rear-right  (-x, +y)  spins clockwise
    motor 4 rear-left   (-x, -y)  spins counter-clockwise

so that, with per-rotor thrusts T_i = kT w_i^2 and moment arm a = l / sqrt(2),

    U1 = T1 + T2 + T3 + T4                 collective thrust, N, along -z_body
    U2 = a (T1 - T2 - T3 + T4)             roll torque, N m, about +x_body (right wing down)
    U3 = a (T1 + T2 - T3 - T4)             pitch torque, N m, about +y_body (nose up)
    U4 = (kD/kT) (-T1 + T2 - T3 + T4)      yaw torque, N m, about +z_body (nose right)

ESC model: the ESC maps its pulse to a throttle u = (pwm - 1000 us) / 1000 us in [0, 1] and drives the rotor
to w_cmd = w_max sqrt(u), so that static thrust is linear in throttle, T = T_max u (a linearised thrust
curve, as ArduPilot's MOT_THST_EXPO = 0).  T_max comes from the thrust-to-weight ratio (2 by default),
which puts hover at 1000 + 1000 / TWR = 1500 us.  The rotor speed follows w_cmd with a first-order lag.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from model.geometry import GRAVITY_M_S2

PWM_MIN_US = 1000.0
PWM_MAX_US = 2000.0


class AirframeError(ValueError):
    """An airframe parameter is out of its physical range."""


@dataclasses.dataclass(frozen=True)
class Airframe:
    mass_kg: float = 0.26
    inertia_kg_m2: tuple[float, float, float] = (0.00065, 0.00065, 0.0014)
    arm_length_m: float = 0.125
    """Centre of mass to motor axis (the paper's l).  The roll/pitch moment arm of the X frame is l/sqrt 2."""
    k_thrust_n_per_rad2_s2: float = 0.001
    """Table I's kT: T_i = kT w_i^2 (N per (rad/s)^2)."""
    k_drag_nm_per_rad2_s2: float = 0.00002
    """Table I's kD: Q_i = kD w_i^2 (N m per (rad/s)^2)."""
    thrust_to_weight: float = 2.0
    motor_time_constant_s: float = 0.02
    gravity_m_s2: float = GRAVITY_M_S2

    def __post_init__(self) -> None:
        def positive(name: str, value: float) -> None:
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise AirframeError(f"airframe {name} must be a positive finite number, got {value!r}")

        positive("mass_kg", self.mass_kg)
        positive("arm_length_m", self.arm_length_m)
        positive("k_thrust_n_per_rad2_s2", self.k_thrust_n_per_rad2_s2)
        positive("k_drag_nm_per_rad2_s2", self.k_drag_nm_per_rad2_s2)
        positive("motor_time_constant_s", self.motor_time_constant_s)
        positive("gravity_m_s2", self.gravity_m_s2)
        if len(self.inertia_kg_m2) != 3:
            raise AirframeError("airframe inertia_kg_m2 must be three principal moments (Ixx, Iyy, Izz)")
        for i, v in enumerate(self.inertia_kg_m2):
            positive(f"inertia_kg_m2[{i}]", v)
        # Table I's moments break the triangle inequality (Ixx + Iyy = 0.0013 < Izz = 0.0014), which no rigid
        # body can: we keep the paper's values (docs/model.md) and so do not enforce it.
        if not (math.isfinite(self.thrust_to_weight) and self.thrust_to_weight > 1.0):
            raise AirframeError(f"airframe thrust_to_weight must exceed 1 to hover, got {self.thrust_to_weight!r}")
        object.__setattr__(self, "inertia_kg_m2", tuple(float(v) for v in self.inertia_kg_m2))

    # ---- derived quantities -------------------------------------------------------------------------
    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.gravity_m_s2

    @property
    def inertia_diag(self) -> np.ndarray:
        return np.array(self.inertia_kg_m2)

    @property
    def moment_arm_m(self) -> float:
        """Roll and pitch moment arm of each motor in the X frame: l / sqrt(2)."""
        return self.arm_length_m / math.sqrt(2.0)

    @property
    def yaw_coeff_m(self) -> float:
        """Yaw reaction torque per newton of rotor thrust, kD / kT."""
        return self.k_drag_nm_per_rad2_s2 / self.k_thrust_n_per_rad2_s2

    @property
    def max_rotor_thrust_n(self) -> float:
        return self.thrust_to_weight * self.weight_n / 4.0

    @property
    def max_collective_thrust_n(self) -> float:
        return 4.0 * self.max_rotor_thrust_n

    @property
    def max_rotor_speed_rad_s(self) -> float:
        return math.sqrt(self.max_rotor_thrust_n / self.k_thrust_n_per_rad2_s2)

    @property
    def hover_rotor_thrust_n(self) -> float:
        return self.weight_n / 4.0

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        return math.sqrt(self.hover_rotor_thrust_n / self.k_thrust_n_per_rad2_s2)

    @property
    def hover_pwm_us(self) -> float:
        return float(self.thrust_to_pwm_us(self.hover_rotor_thrust_n))

    @property
    def mixer_matrix(self) -> np.ndarray:
        """M with [U1, U2, U3, U4] = M @ [T1, T2, T3, T4] (eq. 11 in rotor thrusts)."""
        a, c = self.moment_arm_m, self.yaw_coeff_m
        return np.array(
            [
                [1.0, 1.0, 1.0, 1.0],
                [a, -a, -a, a],
                [a, a, -a, -a],
                [-c, c, -c, c],
            ]
        )

    @property
    def mixer_inverse(self) -> np.ndarray:
        a, c = self.moment_arm_m, self.yaw_coeff_m
        return 0.25 * np.array(
            [
                [1.0, 1.0 / a, 1.0 / a, -1.0 / c],
                [1.0, -1.0 / a, 1.0 / a, 1.0 / c],
                [1.0, -1.0 / a, -1.0 / a, -1.0 / c],
                [1.0, 1.0 / a, -1.0 / a, 1.0 / c],
            ]
        )

    # ---- ESC map ----------------------------------------------------------------------------------
    def pwm_to_throttle(self, pwm_us):
        return np.clip((np.asarray(pwm_us, dtype=float) - PWM_MIN_US) / (PWM_MAX_US - PWM_MIN_US), 0.0, 1.0)

    def pwm_to_rotor_speed_cmd(self, pwm_us):
        """Rotor speed the ESC drives towards (rad/s) for a pulse (us); pulses are clipped to 1000-2000."""
        return self.max_rotor_speed_rad_s * np.sqrt(self.pwm_to_throttle(pwm_us))

    def thrust_to_pwm_us(self, rotor_thrust_n):
        """Steady-state inverse of the ESC map: rotor thrust (N) -> pulse (us), clipped to 1000-2000."""
        u = np.clip(np.asarray(rotor_thrust_n, dtype=float) / self.max_rotor_thrust_n, 0.0, 1.0)
        return PWM_MIN_US + (PWM_MAX_US - PWM_MIN_US) * u

    def replace(self, **changes) -> "Airframe":
        return dataclasses.replace(self, **changes)


PAPER_TABLE_I = Airframe()
