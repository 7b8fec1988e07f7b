"""The compiled kernels (sim.kernels, flight.attitude_kernel) against their numpy oracle (tests/physics_oracle.py):
every state of every vehicle to 1e-12 over whole closed-loop scenarios, with noise, wind and ground contact, and
the attitude loop's pulses over random states, saturated demands included."""
from __future__ import annotations

import numpy as np
import pytest

from flight.attitude import AttitudeLqr, AttitudeThrustSetpoint
from model import quaternion as quat
from model.airframe import Airframe
from scenarios.offline import OfflineSwarm
from scenarios.spec import NoiseSpec, WindSpec, load
from tests.physics_oracle import NumpyAttitudeLqr, NumpyFleet

AF = Airframe()


def _fly_side_by_side(spec, steps: int) -> float:
    """The largest state difference (scaled per component) between the kernels and the oracle, every step."""
    fast, slow = OfflineSwarm(spec), OfflineSwarm(spec)
    slow.fleet.__class__ = NumpyFleet
    slow.attitude.__class__ = NumpyAttitudeLqr
    scale = np.array([1.0] * 13 + [AF.max_rotor_speed_rad_s] * 4)[:, None]
    worst = 0.0
    for _ in range(steps):
        fast.step()
        slow.step()
        worst = max(worst, float(np.max(np.abs(fast.fleet.x - slow.fleet.x) / scale)))
        np.testing.assert_array_equal(fast.fleet.on_ground, slow.fleet.on_ground)
        assert np.max(np.abs(fast.fleet.pwm_us - slow.fleet.pwm_us)) < 1e-9
    np.testing.assert_allclose(fast.fleet.touchdown_speed_m_s, slow.fleet.touchdown_speed_m_s, rtol=0, atol=1e-12)
    return worst


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_kernels_match_numpy_over_a_whole_scenario():
    """paper-s1-d1 from the pads to disarmed on the ground: take-off, spread, path, landing, touchdown."""
    spec = load("paper-s1-d1")
    steps = int(np.ceil(OfflineSwarm(spec).plan.t_end_s * spec.control_hz))
    assert _fly_side_by_side(spec, steps) < 1e-12


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_kernels_match_numpy_through_paper_s2_burst():
    """paper-s2-burst to 2 s past its 20-degree RMS pitch burst (the attitude offsets applied between substeps)."""
    spec = load("paper-s2-burst")
    burst_end = max(nz.t_end_s for nz in spec.noise if nz.t_end_s is not None)
    assert _fly_side_by_side(spec, int((burst_end + 2.0) * spec.control_hz)) < 1e-12


@pytest.mark.timeout(120)
def test_kernels_match_numpy_with_wind_gusts_and_force_noise():
    spec = load("paper-s1-d1").replace(n_vehicles=5, shape="v", spacing_m=1.5,
                                       wind=WindSpec(wind_ned_m_s=(1.0, -0.5, 0.0), gust_sigma_m_s=(0.5, 0.5, 0.2)),
                                       noise=(NoiseSpec(channel="force", axis="east", power=0.02, power_unit="n2s",
                                                        sample_time_s=0.05),))
    assert _fly_side_by_side(spec, 1200) < 1e-12


@pytest.mark.timeout(60)
def test_attitude_kernel_matches_numpy_on_random_and_saturated_demands():
    rng = np.random.default_rng(11)
    n = 4000
    q = quat.random_unit(rng, n)
    omega = rng.normal(scale=3.0, size=(n, 3))
    sp = AttitudeThrustSetpoint(quat.random_unit(rng, n), rng.uniform(-5.0, 5.0 * AF.max_rotor_thrust_n, n),
                                rng.normal(scale=1.0, size=(n, 3)))
    fast, slow = AttitudeLqr(AF), NumpyAttitudeLqr(AF)
    a, b = fast.update(q, omega, sp), slow.update(q, omega, sp)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    saturated = (b <= 1000.0) | (b >= 2000.0)
    assert saturated.any(axis=1).mean() > 0.3  # the infeasible branch is exercised
    no_ff = AttitudeThrustSetpoint(sp.q_wxyz[:7], sp.thrust_n[:7])
    np.testing.assert_allclose(fast.update(q[:7], omega[:7], no_ff), slow.update(q[:7], omega[:7], no_ff),
                               rtol=0, atol=1e-9)
