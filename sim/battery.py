"""The fleet's batteries: a 3S LiPo per vehicle drained by the power its rotors need, vectorised over the fleet.

Power: ideal rotor power ``T^1.5 / sqrt(2 rho A)`` per rotor over a figure of merit, plus the avionics.  Open-
circuit voltage falls linearly with the charge used (4.2 V to 3.3 V per cell); the terminal voltage is that minus
the internal resistance's drop.  Pure: no I/O, no clock (the step is passed in).
"""
from __future__ import annotations

import math

import numpy as np

CELLS = 3
RHO_AIR_KG_M3 = 1.225
ROTOR_DISC_M2 = math.pi * 0.0635 ** 2  # 5-inch props
FIGURE_OF_MERIT = 0.6
AVIONICS_W = 2.0
R_INTERNAL_OHM = 0.05


class FleetBattery:
    """N batteries: capacity (mAh, set from each vehicle's capacity parameter), charge used, voltage, current,
    energy, and the remaining charge in percent (which the firmware's failsafes read)."""

    def __init__(self, n: int, capacity_mah: float = 1000.0) -> None:
        self.capacity_mah = np.full(n, float(capacity_mah))
        self.used_mah = np.zeros(n)
        self.energy_j = np.zeros(n)
        self.voltage_v = np.full(n, 4.2 * CELLS)
        self.current_a = np.zeros(n)
        self.remaining_pct = np.full(n, 100.0)
        """Updated in place (the firmware holds a view of it)."""

    def step(self, rotor_thrust_n: np.ndarray, dt_s: float) -> None:
        """Drain every battery for one step at the power of its rotors' thrusts (N, 4), N."""
        t = np.maximum(rotor_thrust_n, 0.0)
        p_rotor = np.sum(t ** 1.5, axis=1) / math.sqrt(2.0 * RHO_AIR_KG_M3 * ROTOR_DISC_M2) / FIGURE_OF_MERIT
        power = p_rotor + AVIONICS_W
        used = np.clip(self.used_mah / self.capacity_mah, 0.0, 1.0)
        v_open = CELLS * (4.2 - 0.9 * used)
        amps = power / v_open
        self.current_a = amps
        self.voltage_v = v_open - R_INTERNAL_OHM * amps
        self.used_mah = self.used_mah + amps * dt_s / 3.6
        self.energy_j = self.energy_j + power * dt_s
        self.remaining_pct[:] = 100.0 * (1.0 - np.clip(self.used_mah / self.capacity_mah, 0.0, 1.0))
