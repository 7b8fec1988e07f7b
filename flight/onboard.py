"""The firmware's pure onboard position-side control, vectorised over the fleet: reference shaping and the
climb-rate loop.  No I/O, no clocks: the step is passed in.

`ReferenceShaper` owns each vehicle's goal (where its position reference moves to: a point, or a point moving at
a velocity) and the shaped reference the position loop tracks (moved towards the goal within the vehicle's speed
limits, one control period at a time).  The firmware (agents/) sets goals and limits through its methods; the
swarm steps it once per tick; nobody else writes its arrays.

`ClimbRateLoop` is ArduPilot's default thrust semantics for attitude targets (the thrust is a climb-rate
demand): a critically damped vertical loop from the climb-rate demand and the vertical reference to a collective
thrust, tilt-compensated.
"""
from __future__ import annotations

import numpy as np

from model.airframe import Airframe

CLIMB_KP_S2 = 16.0
CLIMB_KD_S = 8.0
"""Vertical loop of the climb-rate thrust semantics (ArduPilot's position controller in z): natural frequency 4
rad/s, critically damped."""
CLIMB_REF_LEASH_M = 1.0
"""The climb-rate demand moves the vertical reference, kept within this distance of the vehicle."""


class ReferenceShaper:
    """Goals and shaped references of N vehicles (world NED)."""

    def __init__(self, pos0_ned_m: np.ndarray) -> None:
        n = len(pos0_ned_m)
        self.goal_pos_ned_m = np.array(pos0_ned_m, dtype=float)
        """Where the shaped position reference moves to."""
        self.goal_vel_ned_m_s = np.zeros((n, 3))
        """Velocity mode: the goal itself moves at this velocity."""
        self.vel_mode = np.zeros(n, dtype=bool)
        self.ref_pos_ned_m = np.array(pos0_ned_m, dtype=float)
        """The shaped reference the position loop tracks."""
        self.ref_vel_ned_m_s = np.zeros((n, 3))
        self.speed_xy_m_s = np.full(n, 5.0)
        self.speed_up_m_s = np.full(n, 2.5)
        self.speed_dn_m_s = np.full(n, 1.5)
        self._snap = np.zeros(n, dtype=bool)

    # ---- one vehicle's goal (the firmware) --------------------------------------------------------------
    def snap(self, i: int) -> None:
        """Start vehicle i's reference afresh from where it is (at the next step)."""
        self._snap[i] = True

    def hold(self, i: int, pos_ned_m) -> None:
        """A fixed goal: pos_ned_m."""
        self.goal_pos_ned_m[i] = pos_ned_m
        self.goal_vel_ned_m_s[i] = 0.0
        self.vel_mode[i] = False

    def go_to(self, i: int, pos_ned_m) -> None:
        """Move the goal to pos_ned_m (a moving goal keeps moving from there)."""
        self.goal_pos_ned_m[i] = pos_ned_m

    def go_to_down(self, i: int, down_m: float) -> None:
        self.goal_pos_ned_m[i, 2] = down_m

    def stop_moving(self, i: int) -> None:
        self.vel_mode[i] = False

    def move_at(self, i: int, vel_ned_m_s, start_ned_m) -> None:
        """A goal moving at vel_ned_m_s, from start_ned_m unless it moves already (then from where it is)."""
        if not self.vel_mode[i]:
            self.goal_pos_ned_m[i] = start_ned_m
        self.vel_mode[i] = True
        self.goal_vel_ned_m_s[i] = vel_ned_m_s

    def set_speeds(self, i: int, xy_m_s: float, up_m_s: float, dn_m_s: float) -> None:
        self.speed_xy_m_s[i] = xy_m_s
        self.speed_up_m_s[i] = up_m_s
        self.speed_dn_m_s[i] = dn_m_s

    def set_speed_xy(self, i: int, xy_m_s: float) -> None:
        self.speed_xy_m_s[i] = xy_m_s

    def set_speed_dn(self, i: int, dn_m_s: float) -> None:
        self.speed_dn_m_s[i] = dn_m_s

    # ---- the fleet, once per control period -------------------------------------------------------------
    def apply_snaps(self, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray) -> None:
        """The references asked to start afresh start at the vehicles' positions and velocities."""
        if self._snap.any():
            r = self._snap
            self.ref_pos_ned_m[r] = pos_ned_m[r]
            self.ref_vel_ned_m_s[r] = vel_ned_m_s[r]
            self._snap[:] = False

    def follow(self, pos_ned_m: np.ndarray) -> None:
        """No vehicle shapes a reference this period: every reference is where its vehicle is, at rest."""
        self.ref_pos_ned_m[:] = pos_ned_m
        self.ref_vel_ned_m_s[:] = 0.0

    def step(self, pos_ned_m: np.ndarray, position: np.ndarray, climb: np.ndarray, climb_m_s: np.ndarray,
             dt_s: float) -> None:
        """One period: moving goals move; each reference moves towards its goal within the speed limits (rows
        `position`), or vertically by the climb-rate demand (rows `climb`, positive up, within
        `CLIMB_REF_LEASH_M` of the vehicle, horizontally at the vehicle); the other rows are at their vehicle."""
        active = position | climb
        vm = self.vel_mode & position
        if vm.any():
            self.goal_pos_ned_m[vm] += self.goal_vel_ned_m_s[vm] * dt_s
        old = self.ref_pos_ned_m.copy()
        delta = self.goal_pos_ned_m - old
        dxy = delta[:, :2]
        nxy = np.hypot(dxy[:, 0], dxy[:, 1])
        lim = self.speed_xy_m_s * dt_s
        scale = np.where(nxy > lim, lim / np.maximum(nxy, 1e-12), 1.0)
        new = old.copy()
        new[:, :2] += dxy * scale[:, None]
        new[:, 2] += np.clip(delta[:, 2], -self.speed_up_m_s * dt_s, self.speed_dn_m_s * dt_s)
        if climb.any():
            zc = old[climb, 2] - climb_m_s[climb] * dt_s
            new[climb, 2] = np.clip(zc, pos_ned_m[climb, 2] - CLIMB_REF_LEASH_M, pos_ned_m[climb, 2] + CLIMB_REF_LEASH_M)
            new[climb, :2] = pos_ned_m[climb, :2]
        ref_vel = (new - old) / dt_s
        self.ref_pos_ned_m[active] = new[active]
        self.ref_vel_ned_m_s[active] = ref_vel[active]
        self.ref_pos_ned_m[~active] = pos_ned_m[~active]
        self.ref_vel_ned_m_s[~active] = 0.0


class ClimbRateLoop:
    """Collective thrust (N) that tracks a vertical reference and a climb-rate demand."""

    def __init__(self, airframe: Airframe) -> None:
        self.airframe = airframe

    def thrust_n(self, pos_down_m, vel_down_m_s, ref_down_m, climb_m_s, q_wxyz) -> np.ndarray:
        """Rows of the vehicles flying the climb-rate semantics (climb_m_s positive up)."""
        m, g = self.airframe.mass_kg, self.airframe.gravity_m_s2
        ez = pos_down_m - ref_down_m
        ev = vel_down_m_s + climb_m_s
        a_z = -CLIMB_KP_S2 * ez - CLIMB_KD_S * ev  # NED, down positive
        r22 = 1.0 - 2.0 * (q_wxyz[:, 1] ** 2 + q_wxyz[:, 2] ** 2)  # cos(tilt)
        tc = m * (g - a_z) / np.maximum(r22, 0.5)
        return np.clip(tc, 0.1 * m * g, 0.9 * self.airframe.max_collective_thrust_n)
