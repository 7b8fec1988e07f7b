"""Disturbances acting on the fleet: band-limited white noise, constant wind with drag, Dryden-type gusts.

Each disturbance answers `sample(t_s, state) -> DisturbanceSample` (arrays of shape (N, 3)); the fleet sums
the samples of all its disturbances once per physics step and holds them over the step.  Randomness is
seeded and indexed by sample number, so a run is reproducible whatever the call pattern.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Protocol

import numpy as np

CHANNELS = ("angle", "torque", "force")


@dataclasses.dataclass
class DisturbanceSample:
    force_ned_n: np.ndarray
    """External force on the centre of mass, NED, N."""
    torque_frd_nm: np.ndarray
    """External torque, body FRD, N m."""
    wind_ned_m_s: np.ndarray
    """Air velocity, NED, m/s (acts through the airframe's drag and through WindDrag)."""
    angle_frd_rad: np.ndarray
    """Additive attitude offset, a body rotation vector (rad): the vehicle's attitude is displaced by it."""

    @classmethod
    def zeros(cls, n: int) -> "DisturbanceSample":
        z = np.zeros((n, 3))
        return cls(z, z.copy(), z.copy(), z.copy())

    def add(self, other: "DisturbanceSample") -> None:
        self.force_ned_n = self.force_ned_n + other.force_ned_n
        self.torque_frd_nm = self.torque_frd_nm + other.torque_frd_nm
        self.wind_ned_m_s = self.wind_ned_m_s + other.wind_ned_m_s
        self.angle_frd_rad = self.angle_frd_rad + other.angle_frd_rad


class Disturbance(Protocol):
    def sample(self, t_s: float, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray) -> DisturbanceSample: ...


def _axis_vector(axis) -> np.ndarray:
    names = {"x": 0, "y": 1, "z": 2, "roll": 0, "pitch": 1, "yaw": 2, "north": 0, "east": 1, "down": 2}
    if isinstance(axis, str):
        if axis not in names:
            raise ValueError(f"unknown disturbance axis {axis!r}; use one of {sorted(names)} or a 3-vector")
        v = np.zeros(3)
        v[names[axis]] = 1.0
        return v
    v = np.asarray(axis, dtype=float).reshape(3)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n == 0:
        raise ValueError("disturbance axis must be a finite non-zero 3-vector")
    return v / n


class BandLimitedWhiteNoise:
    """Simulink's band-limited white noise: every `sample_time_s` a Gaussian of variance P / Ts, held.

    `power` is the noise power P in the channel's SI unit squared times seconds (rad^2 s for "angle", N^2 m^2 s
    for "torque", N^2 s for "force"); the held value has standard deviation sqrt(P / Ts).  It acts along `axis`
    (body axis for angle and torque, NED axis for force) between `t_start_s` (inclusive) and `t_end_s`
    (exclusive; None = forever), on the vehicles of `vehicles` (None = all).  `common=True` gives every
    vehicle the same draw, otherwise each vehicle has its own.
    """

    def __init__(self, n: int, *, channel: str, power: float, sample_time_s: float, axis="pitch",
                 t_start_s: float = 0.0, t_end_s: float | None = None, vehicles=None, common: bool = False,
                 seed: int = 0) -> None:
        if channel not in CHANNELS:
            raise ValueError(f"unknown disturbance channel {channel!r}; use one of {CHANNELS}")
        if not (math.isfinite(power) and power >= 0):
            raise ValueError("noise power must be finite and >= 0")
        if not (math.isfinite(sample_time_s) and sample_time_s > 0):
            raise ValueError("noise sample time must be > 0")
        if t_end_s is not None and t_end_s < t_start_s:
            raise ValueError("noise end time precedes its start time")
        self.n = n
        self.channel = channel
        self.sigma = math.sqrt(power / sample_time_s)
        self.sample_time_s = sample_time_s
        self.axis = _axis_vector(axis)
        self.t_start_s = t_start_s
        self.t_end_s = t_end_s
        self.mask = np.zeros(n, dtype=bool)
        if vehicles is None:
            self.mask[:] = True
        else:
            self.mask[list(vehicles)] = True
        self.common = common
        self.seed = seed
        self._k = None
        self._value = np.zeros(n)

    def value(self, t_s: float) -> np.ndarray:
        """The held noise value of every vehicle at time t (zero outside the active window), shape (N,)."""
        if t_s < self.t_start_s or (self.t_end_s is not None and t_s >= self.t_end_s):
            return np.zeros(self.n)
        k = int(math.floor((t_s - self.t_start_s) / self.sample_time_s + 1e-9))
        if k != self._k:
            rng = np.random.default_rng([self.seed, k])
            draw = rng.normal(size=1 if self.common else self.n) * self.sigma
            self._value = np.where(self.mask, np.broadcast_to(draw, (self.n,)), 0.0)
            self._k = k
        return self._value

    def sample(self, t_s, pos_ned_m, vel_ned_m_s) -> DisturbanceSample:
        out = DisturbanceSample.zeros(self.n)
        v = self.value(t_s)[:, None] * self.axis[None, :]
        if self.channel == "angle":
            out.angle_frd_rad = v
        elif self.channel == "torque":
            out.torque_frd_nm = v
        else:
            out.force_ned_n = v
        return out


class WindDrag:
    """Constant wind with linear drag: F = c (v_wind - v), c in N per m/s, plus optional Dryden gusts."""

    def __init__(self, n: int, wind_ned_m_s=(0.0, 0.0, 0.0), *, drag_n_per_m_s: float = 0.05,
                 gusts: "DrydenGusts | None" = None) -> None:
        w = np.asarray(wind_ned_m_s, dtype=float).reshape(3)
        if not np.all(np.isfinite(w)):
            raise ValueError("wind must be finite")
        if not (math.isfinite(drag_n_per_m_s) and drag_n_per_m_s >= 0):
            raise ValueError("drag coefficient must be >= 0")
        self.n = n
        self.wind = w
        self.drag = drag_n_per_m_s
        self.gusts = gusts

    def sample(self, t_s, pos_ned_m, vel_ned_m_s) -> DisturbanceSample:
        out = DisturbanceSample.zeros(self.n)
        wind = np.broadcast_to(self.wind, (self.n, 3))
        if self.gusts is not None:
            wind = wind + self.gusts.velocity(t_s)
        out.wind_ned_m_s = np.array(wind)
        out.force_ned_n = self.drag * (wind - vel_ned_m_s)
        return out


class DrydenGusts:
    """Dryden-type gusts: per axis a first-order Gauss-Markov velocity with intensity sigma (m/s) and
    correlation time L / V (s), discretised exactly at each sample.  Seeded; each vehicle has its own gust
    unless `common`."""

    def __init__(self, n: int, *, sigma_m_s=(1.0, 1.0, 0.5), length_scale_m=(50.0, 50.0, 10.0),
                 airspeed_m_s: float = 5.0, seed: int = 0, common: bool = False) -> None:
        self.n = n
        self.sigma = np.asarray(sigma_m_s, dtype=float).reshape(3)
        self.tau = np.asarray(length_scale_m, dtype=float).reshape(3) / airspeed_m_s
        if np.any(self.sigma < 0) or np.any(self.tau <= 0):
            raise ValueError("gust intensities must be >= 0 and length scales > 0")
        self.rng = np.random.default_rng(seed)
        self.common = common
        self._t = None
        self._v = np.zeros((n, 3))

    def velocity(self, t_s: float) -> np.ndarray:
        if self._t is None:
            self._t = t_s
            rows = 1 if self.common else self.n
            self._v = np.broadcast_to(self.rng.normal(size=(rows, 3)) * self.sigma, (self.n, 3)).copy()
        dt = t_s - self._t
        if dt > 0:
            a = np.exp(-dt / self.tau)
            rows = 1 if self.common else self.n
            noise = self.rng.normal(size=(rows, 3)) * self.sigma * np.sqrt(1.0 - a * a)
            self._v = a * self._v + noise
            self._t = t_s
        return self._v
