"""sim.disturbances: band-limited white noise (Simulink's definition), wind drag, Dryden gusts, and how the
fleet applies them (held over a physics step; angle offsets displace the attitude)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from model import quaternion as quat
from model.airframe import Airframe
from sim.disturbances import BandLimitedWhiteNoise, DrydenGusts, WindDrag
from sim.fleet import Fleet

AF = Airframe()


def _mid(k: np.ndarray, ts: float, t0: float = 0.0, frac: float = 0.5) -> np.ndarray:
    return t0 + (np.asarray(k) + frac) * ts


# ---- band-limited white noise -------------------------------------------------------------------------
@pytest.mark.timeout(30)
@pytest.mark.parametrize("power, ts", [(0.1, 0.1), (2.0, 0.01), (3e-5, 0.5)])
def test_blwn_sample_variance_is_power_over_sample_time(power, ts):
    n, k = 40, 500  # 20000 independent draws
    noise = BandLimitedWhiteNoise(n, channel="torque", power=power, sample_time_s=ts, seed=3)
    draws = np.array([noise.value(t) for t in _mid(np.arange(k), ts)])
    var = power / ts
    m = draws.size
    # the sample variance has relative standard deviation sqrt(2 / m) = 1 %: allow 5 sigma
    assert np.var(draws) == pytest.approx(var, rel=5.0 * math.sqrt(2.0 / m))
    assert abs(np.mean(draws)) < 5.0 * math.sqrt(var / m)
    # Gaussian: about 68.3 % within one sigma
    assert np.mean(np.abs(draws) < math.sqrt(var)) == pytest.approx(0.6827, abs=0.02)
    # white: consecutive samples uncorrelated
    c = np.corrcoef(draws[:-1].ravel(), draws[1:].ravel())[0, 1]
    assert abs(c) < 5.0 / math.sqrt(m)


@pytest.mark.timeout(10)
def test_blwn_is_held_within_each_sample_time_and_changes_between():
    ts, t0 = 0.1, 12.0
    noise = BandLimitedWhiteNoise(3, channel="angle", power=0.1, sample_time_s=ts, t_start_s=t0, seed=5)
    prev = None
    for k in range(50):
        vals = [noise.value(t) for t in _mid(k, ts, t0, np.array([0.001, 0.25, 0.5, 0.75, 0.999]))]
        for v in vals[1:]:
            np.testing.assert_array_equal(v, vals[0])
        if prev is not None:
            assert np.all(vals[0] != prev)
        prev = vals[0]


@pytest.mark.timeout(10)
def test_blwn_is_zero_outside_its_window():
    noise = BandLimitedWhiteNoise(4, channel="force", power=1.0, sample_time_s=0.1, t_start_s=2.0, t_end_s=3.0,
                                  seed=1)
    for t in (0.0, 1.0, 1.999999, 3.0, 3.05, 10.0):
        np.testing.assert_array_equal(noise.value(t), 0.0)
    for t in (2.0, 2.5, 2.999):
        assert np.all(noise.value(t) != 0.0)
    forever = BandLimitedWhiteNoise(2, channel="force", power=1.0, sample_time_s=0.1, t_start_s=1.0, seed=1)
    assert np.all(forever.value(1e4) != 0.0)
    np.testing.assert_array_equal(forever.value(0.5), 0.0)


@pytest.mark.timeout(10)
def test_blwn_is_reproducible_from_its_seed_whatever_the_call_pattern():
    ts = 0.05
    times = _mid(np.arange(200), ts)
    a = BandLimitedWhiteNoise(5, channel="torque", power=0.3, sample_time_s=ts, seed=42)
    b = BandLimitedWhiteNoise(5, channel="torque", power=0.3, sample_time_s=ts, seed=42)
    c = BandLimitedWhiteNoise(5, channel="torque", power=0.3, sample_time_s=ts, seed=43)
    fwd = np.array([a.value(t) for t in times])
    rng = np.random.default_rng(0)
    order = rng.permutation(times.size)
    shuffled = np.empty_like(fwd)
    for i in order:  # random access, and each sample several times
        shuffled[i] = b.value(times[i])
        b.value(times[(i + 7) % times.size])
    np.testing.assert_array_equal(shuffled, fwd)
    other = np.array([c.value(t) for t in times])
    assert np.all(other != fwd)


@pytest.mark.timeout(10)
def test_blwn_common_versus_per_vehicle_and_vehicle_mask():
    ts = 0.1
    times = _mid(np.arange(400), ts)
    common = BandLimitedWhiteNoise(6, channel="angle", power=0.1, sample_time_s=ts, common=True, seed=2)
    vals = np.array([common.value(t) for t in times])
    np.testing.assert_array_equal(vals, np.broadcast_to(vals[:, :1], vals.shape))
    assert np.std(vals[:, 0]) > 0.5
    per = BandLimitedWhiteNoise(6, channel="angle", power=0.1, sample_time_s=ts, common=False, seed=2)
    vals = np.array([per.value(t) for t in times])
    corr = np.corrcoef(vals.T)
    off = corr[~np.eye(6, dtype=bool)]
    assert np.max(np.abs(off)) < 5.0 / math.sqrt(times.size)  # independent vehicles
    masked = BandLimitedWhiteNoise(6, channel="angle", power=0.1, sample_time_s=ts, vehicles=[1, 4], seed=2)
    vals = np.array([masked.value(t) for t in times])
    np.testing.assert_array_equal(vals[:, [0, 2, 3, 5]], 0.0)
    assert np.all(vals[:, [1, 4]] != 0.0)


@pytest.mark.timeout(10)
@pytest.mark.parametrize("channel, field", [("angle", "angle_frd_rad"), ("torque", "torque_frd_nm"),
                                            ("force", "force_ned_n")])
def test_blwn_acts_on_its_channel_along_its_axis(channel, field):
    axis = np.array([1.0, -2.0, 2.0])
    noise = BandLimitedWhiteNoise(3, channel=channel, power=0.2, sample_time_s=0.1, axis=axis, seed=9)
    s = noise.sample(0.05, np.zeros((3, 3)), np.zeros((3, 3)))
    v = noise.value(0.05)
    np.testing.assert_allclose(getattr(s, field), v[:, None] * axis[None, :] / 3.0, rtol=1e-15)
    for other in {"angle_frd_rad", "torque_frd_nm", "force_ned_n", "wind_ned_m_s"} - {field}:
        np.testing.assert_array_equal(getattr(s, other), 0.0)
    pitch = BandLimitedWhiteNoise(3, channel=channel, power=0.2, sample_time_s=0.1, axis="pitch", seed=9)
    np.testing.assert_array_equal(getattr(pitch.sample(0.05, None, None), field)[:, [0, 2]], 0.0)


@pytest.mark.timeout(10)
def test_blwn_rejects_bad_parameters():
    for kw in (dict(channel="voltage"), dict(power=-1.0), dict(power=float("nan")), dict(sample_time_s=0.0),
               dict(t_start_s=5.0, t_end_s=4.0), dict(axis="sideways"), dict(axis=(0.0, 0.0, 0.0))):
        args = dict(channel="angle", power=0.1, sample_time_s=0.1) | kw
        with pytest.raises(ValueError):
            BandLimitedWhiteNoise(2, **args)


# ---- wind and gusts ----------------------------------------------------------------------------------------
@pytest.mark.timeout(10)
def test_wind_drag_force_is_c_times_relative_air_velocity():
    rng = np.random.default_rng(4)
    wind = np.array([3.0, -1.0, 0.5])
    drag = WindDrag(50, wind, drag_n_per_m_s=0.07)
    v = rng.normal(scale=3.0, size=(50, 3))
    s = drag.sample(1.0, np.zeros((50, 3)), v)
    np.testing.assert_allclose(s.force_ned_n, 0.07 * (wind[None, :] - v), rtol=1e-15, atol=1e-15)
    np.testing.assert_array_equal(s.wind_ned_m_s, np.broadcast_to(wind, (50, 3)))
    np.testing.assert_array_equal(s.torque_frd_nm, 0.0)
    np.testing.assert_array_equal(s.angle_frd_rad, 0.0)
    for bad in (dict(wind_ned_m_s=(np.nan, 0, 0)), dict(drag_n_per_m_s=-0.1)):
        with pytest.raises(ValueError):
            WindDrag(2, **bad)


@pytest.mark.timeout(30)
def test_dryden_gusts_have_intensity_sigma_and_correlation_time():
    n = 4000
    sigma = np.array([1.0, 2.0, 0.5])
    length = np.array([50.0, 20.0, 10.0])
    airspeed = 5.0
    tau = length / airspeed
    gusts = DrydenGusts(n, sigma_m_s=sigma, length_scale_m=length, airspeed_m_s=airspeed, seed=11)
    dt = 0.05
    v0 = gusts.velocity(0.0).copy()
    samples = {0.0: v0}
    for k in range(1, int(20.0 / dt) + 1):
        v = gusts.velocity(k * dt)
        if k % 40 == 0:
            samples[round(k * dt, 6)] = v.copy()
    tol = 5.0 * math.sqrt(1.0 / (2 * n))  # relative standard deviation of a sample std, 5 sigma
    for t, v in samples.items():
        np.testing.assert_allclose(np.std(v, axis=0), sigma, rtol=tol)
        assert np.all(np.abs(np.mean(v, axis=0)) < 5.0 * sigma / math.sqrt(n))
    # first-order Gauss-Markov: corr(v(t), v(t + lag)) = exp(-lag / tau)
    v2 = samples[2.0]
    corr = np.array([np.corrcoef(v0[:, a], v2[:, a])[0, 1] for a in range(3)])
    np.testing.assert_allclose(corr, np.exp(-2.0 / tau), atol=5.0 / math.sqrt(n))


@pytest.mark.timeout(10)
def test_dryden_gusts_seeded_and_common():
    a = DrydenGusts(3, seed=5)
    b = DrydenGusts(3, seed=5)
    for t in np.arange(0.0, 2.0, 0.1):
        np.testing.assert_array_equal(a.velocity(t), b.velocity(t))
    c = DrydenGusts(4, seed=5, common=True)
    for t in np.arange(0.0, 2.0, 0.1):
        v = c.velocity(t)
        np.testing.assert_array_equal(v, np.broadcast_to(v[:1], v.shape))
    w = WindDrag(3, (1.0, 0.0, 0.0), drag_n_per_m_s=0.1, gusts=DrydenGusts(3, seed=8))
    ref = DrydenGusts(3, seed=8)
    s = w.sample(0.0, np.zeros((3, 3)), np.zeros((3, 3)))
    expect = np.array([1.0, 0.0, 0.0]) + ref.velocity(0.0)
    np.testing.assert_allclose(s.wind_ned_m_s, expect, rtol=1e-15)
    np.testing.assert_allclose(s.force_ned_n, 0.1 * expect, rtol=1e-15)


# ---- the fleet applies them ---------------------------------------------------------------------------------
@pytest.mark.timeout(20)
def test_fleet_holds_wind_drag_over_each_physics_step():
    """Drag sampled at the start of each physics step and held: v_k = w (1 - (1 - c dt / m)^k), exactly."""
    wind, c = 4.0, 0.05
    fleet = Fleet(2, AF, ground=False, pos0_ned_m=[[0.0, 0.0, -1e4], [5.0, 0.0, -1e4]],
                  disturbances=[WindDrag(2, (wind, 0.0, 0.0), drag_n_per_m_s=c)])
    dt = fleet.dt_physics_s
    a = 1.0 - c * dt / AF.mass_kg
    for k in range(1, 401):
        fleet.step(np.full((2, 4), 1000.0))
        kk = k * fleet.substeps
        np.testing.assert_allclose(fleet.state.vel_ned_m_s[:, 0], wind * (1.0 - a ** kk), rtol=1e-12)
    # vertical: gravity against drag, from rest, v_k = (g m / c)(1 - a^k)
    np.testing.assert_allclose(fleet.state.vel_ned_m_s[:, 2], AF.gravity_m_s2 * AF.mass_kg / c * (1.0 - a ** kk),
                               rtol=1e-12)


@pytest.mark.timeout(20)
def test_fleet_angle_noise_displaces_the_attitude_and_is_removed_after_the_window():
    ts, t_start, t_end = 0.1, 0.2, 0.7
    noise = BandLimitedWhiteNoise(3, channel="angle", power=0.01, sample_time_s=ts, axis="pitch",
                                  t_start_s=t_start, t_end_s=t_end, seed=4)
    ref = BandLimitedWhiteNoise(3, channel="angle", power=0.01, sample_time_s=ts, axis="pitch",
                                t_start_s=t_start, t_end_s=t_end, seed=4)
    fleet = Fleet(3, AF, ground=False, pos0_ned_m=np.tile([0.0, 0.0, -50.0], (3, 1)), disturbances=[noise])
    fleet.hover_state()
    pwm = np.full((3, 4), AF.hover_pwm_us)
    while fleet.t_s < 1.0 - 1e-9:
        t_last = fleet.t_s + (fleet.substeps - 1) * fleet.dt_physics_s  # the last physics step's time
        fleet.step(pwm)
        _, pitch, _ = quat.to_euler(fleet.state.q_wxyz)
        # no torque and no rate: the attitude is exactly the offset in force at the last physics step
        np.testing.assert_allclose(pitch, ref.value(t_last), rtol=0, atol=1e-12)
        np.testing.assert_allclose(fleet.state.omega_frd_rad_s, 0.0, atol=1e-12)
    _, pitch, _ = quat.to_euler(fleet.state.q_wxyz)
    np.testing.assert_allclose(pitch, 0.0, atol=1e-12)
