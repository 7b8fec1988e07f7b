"""flight.onboard (reference shaping, the climb-rate loop) and sim.battery: analytic values and properties."""
from __future__ import annotations

import math

import numpy as np
import pytest

from flight.onboard import ClimbRateLoop, ReferenceShaper
from model.airframe import Airframe
from sim.battery import AVIONICS_W, CELLS, R_INTERNAL_OHM, FleetBattery

pytestmark = pytest.mark.timeout(10)
DT = 0.005


def test_the_reference_moves_towards_its_goal_at_the_speed_limits_and_stops_on_it():
    sh = ReferenceShaper(np.zeros((2, 3)))
    sh.hold(0, (3.0, 4.0, -2.0))  # 5 m horizontally (3-4-5), 2 m up
    sh.set_speeds(0, 5.0, 2.0, 1.0)
    pos = np.zeros((2, 3))
    position, climb = np.array([True, False]), np.zeros(2, dtype=bool)
    for k in range(1, 301):
        sh.step(pos, position, climb, np.zeros(2), DT)
        r = sh.ref_pos_ned_m[0]
        assert math.hypot(r[0], r[1]) == pytest.approx(min(5.0 * DT * k, 5.0), abs=1e-9)
        assert r[2] == pytest.approx(-min(2.0 * DT * k, 2.0), abs=1e-9)
        assert r[0] * 4.0 == pytest.approx(r[1] * 3.0, abs=1e-9)  # along the straight line to the goal
    assert np.allclose(sh.ref_pos_ned_m[0], (3.0, 4.0, -2.0)) and np.allclose(sh.ref_vel_ned_m_s[0], 0.0)
    assert np.all(sh.ref_pos_ned_m[1] == 0.0)  # a row not shaped stays at its vehicle


def test_a_moving_goal_moves_at_its_velocity_and_a_snap_starts_the_reference_at_the_vehicle():
    sh = ReferenceShaper(np.zeros((1, 3)))
    sh.move_at(0, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    for _ in range(200):
        sh.step(np.zeros((1, 3)), np.array([True]), np.zeros(1, dtype=bool), np.zeros(1), DT)
    assert sh.goal_pos_ned_m[0, 0] == pytest.approx(1.0, abs=1e-9)
    sh.snap(0)
    sh.apply_snaps(np.array([[7.0, 8.0, -9.0]]), np.array([[1.0, 2.0, 3.0]]))
    assert list(sh.ref_pos_ned_m[0]) == [7.0, 8.0, -9.0] and list(sh.ref_vel_ned_m_s[0]) == [1.0, 2.0, 3.0]


def test_the_climb_rate_loop_hovers_level_at_weight_and_tilted_at_weight_over_cos_tilt():
    af = Airframe()
    loop = ClimbRateLoop(af)
    level = np.array([[1.0, 0.0, 0.0, 0.0]])
    t = loop.thrust_n(np.array([-2.0]), np.array([0.0]), np.array([-2.0]), np.array([0.0]), level)
    assert t[0] == pytest.approx(af.mass_kg * af.gravity_m_s2, rel=1e-12)
    half = math.radians(20.0) / 2.0  # 20 deg of roll
    tilted = np.array([[math.cos(half), math.sin(half), 0.0, 0.0]])
    t = loop.thrust_n(np.array([-2.0]), np.array([0.0]), np.array([-2.0]), np.array([0.0]), tilted)
    assert t[0] == pytest.approx(af.mass_kg * af.gravity_m_s2 / math.cos(math.radians(20.0)), rel=1e-12)
    climbing = loop.thrust_n(np.array([-2.0]), np.array([0.0]), np.array([-2.0]), np.array([1.0]), level)
    assert climbing[0] > t[0] / 2 and climbing[0] > af.mass_kg * af.gravity_m_s2  # a climb demand pushes up


def test_an_idle_battery_drains_at_the_avionics_power():
    b = FleetBattery(2, capacity_mah=1000.0)
    for _ in range(200):
        b.step(np.zeros((2, 4)), DT)
    amps = AVIONICS_W / (CELLS * (4.2 - 0.9 * b.used_mah[0] / 1000.0))
    assert b.energy_j[0] == pytest.approx(AVIONICS_W * 1.0, rel=1e-12)
    assert b.current_a[0] == pytest.approx(amps, rel=1e-6)
    assert b.voltage_v[0] == pytest.approx(CELLS * 4.2 - R_INTERNAL_OHM * amps, rel=1e-4)
    assert b.remaining_pct[0] == pytest.approx(100.0 * (1.0 - b.used_mah[0] / 1000.0), rel=1e-12)
    assert b.used_mah[0] == pytest.approx(amps * 1.0 / 3.6, rel=1e-4)
