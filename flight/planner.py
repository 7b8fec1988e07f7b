"""Leader trajectory planner: rest-to-rest minimum-jerk segments, holds, and the missions built from them.

Every moving segment follows the quintic minimum-jerk profile (Flash and Hogan), rest to rest::

    s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5,   tau = t / T in [0, 1]
    p(t)   = A + (B - A) s(tau)

so position, velocity and acceleration are continuous across every join (velocity and acceleration are zero
at both ends); jerk is not.  For a segment of length L and duration T the peaks are

    |v|max = 1.875 L / T           (at tau = 1/2)
    |a|max = 10 / sqrt(3) L / T^2  (= 5.7735 L / T^2, at tau = (3 -+ sqrt 3) / 6)

Yaw follows the same profile between its end values, the short way round (``wrap_pi`` of the change).

Conventions: NED world (z down), SI units, yaw clockwise from north in radians.  Reported ``yaw_rad`` is
wrapped to [-pi, pi).  Pure numerics: no I/O, no clocks.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Union

import numpy as np

from model.geometry import wrap_pi

PEAK_SPEED_FACTOR = 1.875
"""|v|max T / L of the quintic rest-to-rest profile (30/16)."""
PEAK_ACCEL_FACTOR = 10.0 / math.sqrt(3.0)
"""|a|max T^2 / L of the quintic rest-to-rest profile (5.7735...)."""

YAW_MODES = ("hold", "along-path")

PAPER_RECTANGLE_NED_M = (
    (0.0, 0.0, -1.0),
    (1.0, 0.0, -1.0),
    (1.0, 1.0, -1.0),
    (0.0, 1.0, -1.0),
    (0.0, 0.0, -1.0),
)
"""Corners of the paper's 1 m x 1 m rectangle at 1 m altitude, NED, in flying order (north, then east)."""

_JOIN_TOL_M = 1e-9
_JOIN_TOL_RAD = 1e-9


def _wrap(angle_rad):
    """`wrap_pi`, but angles already in [-pi, pi) come back bit for bit."""
    a = np.asarray(angle_rad, dtype=float)
    return np.where((a >= -np.pi) & (a < np.pi), a, wrap_pi(a))


# ---------------------------------------------------------------------------------------------------------
# validation helpers


def _finite_vec3(name: str, value) -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.shape != (3,):
        raise ValueError(f"{name} must be a 3-vector (north, east, down) in metres, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def _finite(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return v


def _positive(name: str, value) -> float:
    v = _finite(name, value)
    if v <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return v


def _non_negative(name: str, value) -> float:
    v = _finite(name, value)
    if v < 0.0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return v


def _validate_fields(obj, *, vec3=(), non_negative=(), finite=()) -> None:
    """A frozen dataclass's fields checked and normalised in place (``__post_init__``)."""
    for checks, names in ((_finite_vec3, vec3), (_non_negative, non_negative), (_finite, finite)):
        for name in names:
            object.__setattr__(obj, name, checks(name, getattr(obj, name)))


# ---------------------------------------------------------------------------------------------------------
# the quintic


def min_jerk_profile(t_s, duration_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Normalised rest-to-rest minimum-jerk profile and its time derivatives.

    Parameters
    ----------
    t_s : array_like
        Time since the segment start, s; clipped to [0, duration_s].
    duration_s : float
        Segment duration T > 0, s.

    Returns
    -------
    s, ds_dt, d2s_dt2, d3s_dt3 : ndarray
        s in [0, 1] (1/1), its rate (1/s), acceleration (1/s^2) and jerk (1/s^3), shaped like ``t_s``.
    """
    T = float(duration_s)
    tau = np.clip(np.asarray(t_s, dtype=float) / T, 0.0, 1.0)
    t2 = tau * tau
    t3 = t2 * tau
    s = t3 * (10.0 - 15.0 * tau + 6.0 * t2)
    ds = 30.0 * t2 * (1.0 - 2.0 * tau + t2) / T
    dds = 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * t2) / (T * T)
    ddds = 60.0 * (1.0 - 6.0 * tau + 6.0 * t2) / (T * T * T)
    return s, ds, dds, ddds


def timed_for_limits(length_m: float, v_max_m_s: float, a_max_m_s2: float) -> float:
    """Shortest duration of a rest-to-rest quintic of length L within a speed and an acceleration limit.

    ``T = max(1.875 L / v_max, sqrt(5.7735 L / a_max))``; 0 for L = 0.  Works for angles too (rad, rad/s,
    rad/s^2).

    Raises
    ------
    ValueError
        If L < 0, or a limit is not a positive finite number, or any input is NaN.
    """
    length = _non_negative("length_m", length_m)
    v_max = _positive("v_max_m_s", v_max_m_s)
    a_max = _positive("a_max_m_s2", a_max_m_s2)
    if length == 0.0:
        return 0.0
    return max(PEAK_SPEED_FACTOR * length / v_max, math.sqrt(PEAK_ACCEL_FACTOR * length / a_max))


# ---------------------------------------------------------------------------------------------------------
# samples


@dataclasses.dataclass(frozen=True, eq=False)
class TrajectorySample:
    """The reference at one instant: NED position and its first three derivatives, yaw and two of its."""

    t_s: float
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    acc_ned_m_s2: np.ndarray
    jerk_ned_m_s3: np.ndarray
    yaw_rad: float
    yaw_rate_rad_s: float
    yaw_acc_rad_s2: float


@dataclasses.dataclass(frozen=True)
class _Eval:
    pos: np.ndarray  # (m, 3)
    vel: np.ndarray
    acc: np.ndarray
    jerk: np.ndarray
    yaw: np.ndarray  # (m,), unwrapped
    yaw_rate: np.ndarray
    yaw_acc: np.ndarray


# ---------------------------------------------------------------------------------------------------------
# segments


def _yaw_eval(yaw_start_rad: float, yaw_delta_rad: float, t_s: np.ndarray, duration_s: float):
    if yaw_delta_rad == 0.0 or duration_s == 0.0:
        z = np.zeros_like(t_s)
        return np.full_like(t_s, yaw_start_rad + yaw_delta_rad), z, z.copy()
    s, ds, dds, _ = min_jerk_profile(t_s, duration_s)
    return yaw_start_rad + yaw_delta_rad * s, yaw_delta_rad * ds, yaw_delta_rad * dds


class _Turning:
    """What both segment kinds share: a yaw turned by ``yaw_delta_rad`` from ``yaw_start_rad``."""

    yaw_start_rad: float
    yaw_delta_rad: float

    @property
    def yaw_end_rad(self) -> float:
        return self.yaw_start_rad + self.yaw_delta_rad


@dataclasses.dataclass(frozen=True, eq=False)
class MinJerkSegment(_Turning):
    """Straight line from ``start_ned_m`` to ``end_ned_m`` in ``duration_s``, rest to rest (quintic).

    Yaw goes from ``yaw_start_rad`` by ``yaw_delta_rad`` (already the short way; see `min_jerk_segment`)
    with the same profile.  ``name`` is the mission phase the segment belongs to.
    """

    start_ned_m: np.ndarray
    end_ned_m: np.ndarray
    duration_s: float
    yaw_start_rad: float = 0.0
    yaw_delta_rad: float = 0.0
    name: str = "move"

    kind = "min-jerk"

    def __post_init__(self) -> None:
        _validate_fields(self, vec3=("start_ned_m", "end_ned_m"), non_negative=("duration_s",),
                         finite=("yaw_start_rad", "yaw_delta_rad"))
        if self.duration_s == 0.0 and (self.length_m > 0.0 or self.yaw_delta_rad != 0.0):
            raise ValueError(
                f"segment {self.name!r}: a zero duration cannot move {self.length_m:.3g} m "
                f"or turn {self.yaw_delta_rad:.3g} rad"
            )

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.end_ned_m - self.start_ned_m))

    def _evaluate(self, t_s: np.ndarray) -> _Eval:
        """Reference at times ``t_s`` (m,) since the segment start (clipped to [0, T])."""
        d = self.end_ned_m - self.start_ned_m
        if self.duration_s == 0.0:
            s = np.ones_like(t_s)
            ds = dds = ddds = np.zeros_like(t_s)
        else:
            s, ds, dds, ddds = min_jerk_profile(t_s, self.duration_s)
        yaw, yaw_rate, yaw_acc = _yaw_eval(self.yaw_start_rad, self.yaw_delta_rad, t_s, self.duration_s)
        return _Eval(
            pos=self.start_ned_m + s[:, None] * d,
            vel=ds[:, None] * d,
            acc=dds[:, None] * d,
            jerk=ddds[:, None] * d,
            yaw=yaw,
            yaw_rate=yaw_rate,
            yaw_acc=yaw_acc,
        )


@dataclasses.dataclass(frozen=True, eq=False)
class HoldSegment(_Turning):
    """Stay at ``pos_ned_m`` for ``duration_s``; yaw held, or turned by ``yaw_delta_rad`` (quintic)."""

    pos_ned_m: np.ndarray
    duration_s: float
    yaw_start_rad: float = 0.0
    yaw_delta_rad: float = 0.0
    name: str = "hold"

    kind = "hold"

    def __post_init__(self) -> None:
        _validate_fields(self, vec3=("pos_ned_m",), non_negative=("duration_s",),
                         finite=("yaw_start_rad", "yaw_delta_rad"))
        if self.duration_s == 0.0 and self.yaw_delta_rad != 0.0:
            raise ValueError(f"segment {self.name!r}: a zero duration cannot turn {self.yaw_delta_rad:.3g} rad")

    @property
    def start_ned_m(self) -> np.ndarray:
        return self.pos_ned_m

    @property
    def end_ned_m(self) -> np.ndarray:
        return self.pos_ned_m

    @property
    def length_m(self) -> float:
        return 0.0

    def _evaluate(self, t_s: np.ndarray) -> _Eval:
        m = t_s.shape[0]
        z = np.zeros((m, 3))
        yaw, yaw_rate, yaw_acc = _yaw_eval(self.yaw_start_rad, self.yaw_delta_rad, t_s, self.duration_s)
        return _Eval(np.broadcast_to(self.pos_ned_m, (m, 3)).copy(), z, z.copy(), z.copy(), yaw, yaw_rate, yaw_acc)


Segment = Union[MinJerkSegment, HoldSegment]


def _yaw_change(yaw_start_rad: float, yaw_end_rad: float | None) -> float:
    if yaw_end_rad is None:
        return 0.0
    return float(wrap_pi(_finite("yaw_end_rad", yaw_end_rad) - _finite("yaw_start_rad", yaw_start_rad)))


def min_jerk_segment(
    start_ned_m,
    end_ned_m,
    duration_s: float,
    *,
    yaw_start_rad: float = 0.0,
    yaw_end_rad: float | None = None,
    name: str = "move",
) -> MinJerkSegment:
    """A rest-to-rest straight-line quintic; yaw held (``yaw_end_rad=None``) or turned the short way."""
    return MinJerkSegment(start_ned_m, end_ned_m, duration_s, yaw_start_rad,
                          _yaw_change(yaw_start_rad, yaw_end_rad), name)


def hold_segment(
    pos_ned_m,
    duration_s: float,
    *,
    yaw_start_rad: float = 0.0,
    yaw_end_rad: float | None = None,
    name: str = "hold",
) -> HoldSegment:
    """Stay at a point for ``duration_s``; yaw held (``yaw_end_rad=None``) or turned the short way."""
    return HoldSegment(pos_ned_m, duration_s, yaw_start_rad, _yaw_change(yaw_start_rad, yaw_end_rad), name)


# ---------------------------------------------------------------------------------------------------------
# trajectory


@dataclasses.dataclass(frozen=True, eq=False)
class Trajectory:
    """Segments flown one after the other from ``t0_s``.

    Each segment must start where (and at the yaw, modulo 2 pi) the previous one ended.  `sample` is valid
    for every t: before ``t0_s`` the vehicle rests at the first point, from ``t_end_s`` on at the last.

    Raises
    ------
    ValueError
        If there are no segments, ``t0_s`` is not finite, or two consecutive segments do not join.
    """

    segments: tuple[Segment, ...]
    t0_s: float = 0.0

    def __post_init__(self) -> None:
        segs = tuple(self.segments)
        if not segs:
            raise ValueError("a trajectory needs at least one segment")
        for i, seg in enumerate(segs):
            if not isinstance(seg, (MinJerkSegment, HoldSegment)):
                raise ValueError(f"segment {i} is a {type(seg).__name__}, not a MinJerkSegment or HoldSegment")
        for i in range(1, len(segs)):
            prev, seg = segs[i - 1], segs[i]
            gap_m = float(np.linalg.norm(seg.start_ned_m - prev.end_ned_m))
            gap_rad = abs(float(wrap_pi(seg.yaw_start_rad - prev.yaw_end_rad)))
            if gap_m > _JOIN_TOL_M or gap_rad > _JOIN_TOL_RAD:
                raise ValueError(
                    f"segment {i} ({seg.name!r}) starts {gap_m:.3g} m / {gap_rad:.3g} rad away from "
                    f"where segment {i - 1} ({prev.name!r}) ends"
                )
        t0 = _finite("t0_s", self.t0_s)
        durations = np.array([seg.duration_s for seg in segs])
        starts = t0 + np.concatenate(([0.0], np.cumsum(durations)[:-1]))
        object.__setattr__(self, "segments", segs)
        object.__setattr__(self, "t0_s", t0)
        object.__setattr__(self, "_starts_s", starts)
        object.__setattr__(self, "_duration_s", float(durations.sum()))
        # Only segments that take time are looked up; zero-duration ones change nothing.
        active = np.flatnonzero(durations > 0.0)
        if active.size == 0:
            active = np.array([len(segs) - 1])
        object.__setattr__(self, "_active", active)

    @property
    def duration_s(self) -> float:
        """Total duration, s."""
        return self._duration_s

    @property
    def t_end_s(self) -> float:
        """End time, s (``t0_s + duration_s``)."""
        return self.t0_s + self._duration_s

    def segment_times(self) -> list[tuple[str, float, float]]:
        """``(name, t_start_s, t_end_s)`` of every segment, in order."""
        ends = self._starts_s + np.array([seg.duration_s for seg in self.segments])
        return [(seg.name, float(a), float(b)) for seg, a, b in zip(self.segments, self._starts_s, ends)]

    def phase_times(self) -> list[tuple[str, float, float]]:
        """``(name, t_start_s, t_end_s)`` of each run of consecutive segments with the same name."""
        phases: list[tuple[str, float, float]] = []
        for name, a, b in self.segment_times():
            if phases and phases[-1][0] == name:
                phases[-1] = (name, phases[-1][1], b)
            else:
                phases.append((name, a, b))
        return phases

    def _evaluate(self, t_s: np.ndarray) -> _Eval:
        t = np.asarray(t_s, dtype=float).reshape(-1)
        if not np.all(np.isfinite(t)):
            raise ValueError("sample times must be finite")
        m = t.shape[0]
        out = _Eval(np.empty((m, 3)), np.zeros((m, 3)), np.zeros((m, 3)), np.zeros((m, 3)),
                    np.empty(m), np.zeros(m), np.zeros(m))
        active = self._active
        starts = self._starts_s[active]
        k = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, active.size - 1)
        before = t < self.t0_s
        after = t >= self.t_end_s
        inside = ~(before | after)
        for j in np.unique(k[inside]):
            sel = inside & (k == j)
            seg = self.segments[active[j]]
            e = seg._evaluate(t[sel] - starts[j])
            for f in dataclasses.fields(_Eval):
                getattr(out, f.name)[sel] = getattr(e, f.name)
        first, last = self.segments[0], self.segments[-1]
        out.pos[before] = first.start_ned_m
        out.yaw[before] = first.yaw_start_rad
        out.pos[after] = last.end_ned_m
        out.yaw[after] = last.yaw_end_rad
        return out

    def sample(self, t_s: float) -> TrajectorySample:
        """The reference at time ``t_s`` (any finite time)."""
        e = self._evaluate(np.array([t_s], dtype=float))
        return TrajectorySample(
            t_s=float(t_s),
            pos_ned_m=e.pos[0],
            vel_ned_m_s=e.vel[0],
            acc_ned_m_s2=e.acc[0],
            jerk_ned_m_s3=e.jerk[0],
            yaw_rad=float(_wrap(e.yaw[0])),
            yaw_rate_rad_s=float(e.yaw_rate[0]),
            yaw_acc_rad_s2=float(e.yaw_acc[0]),
        )

    def sample_many(self, t_s) -> dict[str, np.ndarray]:
        """The reference at many times (for plots and logs).

        Returns
        -------
        dict
            ``t_s`` (m,), ``pos_ned_m``, ``vel_ned_m_s``, ``acc_ned_m_s2``, ``jerk_ned_m_s3`` (m, 3),
            ``yaw_rad`` (m,, wrapped to [-pi, pi)), ``yaw_rate_rad_s``, ``yaw_acc_rad_s2`` (m,).
        """
        t = np.asarray(t_s, dtype=float).reshape(-1)
        e = self._evaluate(t)
        return {
            "t_s": t.copy(),
            "pos_ned_m": e.pos,
            "vel_ned_m_s": e.vel,
            "acc_ned_m_s2": e.acc,
            "jerk_ned_m_s3": e.jerk,
            "yaw_rad": _wrap(e.yaw),
            "yaw_rate_rad_s": e.yaw_rate,
            "yaw_acc_rad_s2": e.yaw_acc,
        }


# ---------------------------------------------------------------------------------------------------------
# builders


def waypoint_path(
    start_ned_m,
    waypoints_ned_m,
    v_max_m_s: float,
    a_max_m_s2: float,
    *,
    yaw_mode: str = "hold",
    yaw_rad: float = 0.0,
    dwell_s: float = 0.0,
    yaw_rate_max_rad_s: float = 1.0,
    yaw_acc_max_rad_s2: float = 2.0,
    name: str = "path",
) -> list[Segment]:
    """Straight rest-to-rest legs from ``start_ned_m`` through each waypoint, each timed by `timed_for_limits`.

    Parameters
    ----------
    start_ned_m : array_like (3,)
        Where the path starts, m NED.
    waypoints_ned_m : array_like (k, 3)
        Points to fly to in order, m NED.  A waypoint equal to the previous one gives no leg (only its dwell).
    v_max_m_s, a_max_m_s2 : float
        Peak speed and acceleration of every leg (> 0).
    yaw_mode : {"hold", "along-path"}
        "hold": yaw stays at ``yaw_rad``.  "along-path": before each leg with a horizontal component the
        vehicle turns in place (a hold segment, the short way, within ``yaw_rate_max_rad_s`` and
        ``yaw_acc_max_rad_s2``) to the leg's course ``atan2(east, north)``, then flies it at that yaw.
        Vertical legs keep the current yaw.
    yaw_rad : float
        Yaw at the start, rad.
    dwell_s : float
        Hold at each waypoint, s (>= 0).
    name : str
        Phase name given to every segment.

    Returns
    -------
    list of Segment
        Possibly empty (no waypoints, or all equal to the start with no dwell).
    """
    p = _finite_vec3("start_ned_m", start_ned_m)
    wps = np.array(waypoints_ned_m, dtype=float)
    if wps.size == 0:
        wps = wps.reshape(0, 3)
    if wps.ndim != 2 or wps.shape[1] != 3:
        raise ValueError(f"waypoints_ned_m must have shape (k, 3), got {wps.shape}")
    if not np.all(np.isfinite(wps)):
        bad = np.flatnonzero(~np.all(np.isfinite(wps), axis=1)).tolist()
        raise ValueError(f"waypoints_ned_m must be finite; waypoint(s) {bad} are not")
    _positive("v_max_m_s", v_max_m_s)
    _positive("a_max_m_s2", a_max_m_s2)
    if yaw_mode not in YAW_MODES:
        raise ValueError(f"yaw_mode must be one of {YAW_MODES}, got {yaw_mode!r}")
    yaw = _finite("yaw_rad", yaw_rad)
    dwell = _non_negative("dwell_s", dwell_s)
    _positive("yaw_rate_max_rad_s", yaw_rate_max_rad_s)
    _positive("yaw_acc_max_rad_s2", yaw_acc_max_rad_s2)

    segments: list[Segment] = []
    for wp in wps:
        d = wp - p
        length = float(np.linalg.norm(d))
        if length > 0.0:
            if yaw_mode == "along-path" and math.hypot(d[0], d[1]) > _JOIN_TOL_M:
                turn = float(wrap_pi(math.atan2(d[1], d[0]) - yaw))
                if abs(turn) > 0.0:
                    t_turn = timed_for_limits(abs(turn), yaw_rate_max_rad_s, yaw_acc_max_rad_s2)
                    segments.append(HoldSegment(p, t_turn, yaw, turn, name))
                    yaw += turn
            segments.append(MinJerkSegment(p, wp, timed_for_limits(length, v_max_m_s, a_max_m_s2), yaw, 0.0, name))
        if dwell > 0.0:
            segments.append(HoldSegment(wp, dwell, yaw, 0.0, name))
        p = wp
    return segments


def takeoff(
    from_ned_m,
    altitude_m: float,
    v_max_up_m_s: float,
    a_max_m_s2: float,
    *,
    yaw_rad: float = 0.0,
    name: str = "takeoff",
) -> MinJerkSegment:
    """Vertical climb from ``from_ned_m`` to z = -``altitude_m`` (altitude above the z = 0 datum), rest to rest.

    Raises
    ------
    ValueError
        If ``altitude_m`` <= 0 or the target is not above the start point, or a limit is not positive.
    """
    p = _finite_vec3("from_ned_m", from_ned_m)
    alt = _positive("altitude_m", altitude_m)
    if -alt >= p[2]:
        raise ValueError(f"takeoff to altitude {alt} m (z = {-alt} m) must climb above the start z = {p[2]} m")
    end = np.array([p[0], p[1], -alt])
    return MinJerkSegment(p, end, timed_for_limits(p[2] + alt, v_max_up_m_s, a_max_m_s2), yaw_rad, 0.0, name)


def landing(
    from_ned_m,
    v_max_down_m_s: float,
    a_max_m_s2: float,
    *,
    ground_z_ned_m: float = 0.0,
    yaw_rad: float = 0.0,
    name: str = "land",
) -> MinJerkSegment:
    """Vertical descent from ``from_ned_m`` to z = ``ground_z_ned_m`` (0 by default), rest to rest.

    Raises
    ------
    ValueError
        If the start is not above the ground (z >= ground z), or a limit is not positive.
    """
    p = _finite_vec3("from_ned_m", from_ned_m)
    z_ground = _finite("ground_z_ned_m", ground_z_ned_m)
    if p[2] >= z_ground:
        raise ValueError(f"landing must start above the ground: z = {p[2]} m is not above z = {z_ground} m")
    end = np.array([p[0], p[1], z_ground])
    return MinJerkSegment(p, end, timed_for_limits(z_ground - p[2], v_max_down_m_s, a_max_m_s2), yaw_rad, 0.0, name)


def paper_rectangle(
    v_max_m_s: float = 0.5,
    a_max_m_s2: float = 0.5,
    *,
    dwell_s: float = 0.0,
    yaw_rad: float = 0.0,
    name: str = "path",
) -> list[Segment]:
    """The paper's 1 m x 1 m rectangle at 1 m altitude, as rest-to-rest legs from its first corner.

    The paper writes z up (x forward, y left) and does not say which way round the square is flown.  We fly
    it north first, then east, in NED (`PAPER_RECTANGLE_NED_M`)::

        (0, 0, -1) -> (1, 0, -1) -> (1, 1, -1) -> (0, 1, -1) -> (0, 0, -1)

    i.e. clockwise seen from above (in the paper's own axes: y = 0 then y = -1).  Every leg peaks at
    ``v_max_m_s`` (0.5 m/s by default) or below; the vehicle stops at each corner; yaw is held at ``yaw_rad``.
    """
    corners = np.array(PAPER_RECTANGLE_NED_M)
    return waypoint_path(corners[0], corners[1:], v_max_m_s, a_max_m_s2,
                         yaw_mode="hold", yaw_rad=yaw_rad, dwell_s=dwell_s, name=name)


def build_mission(
    ground_ned_m,
    altitude_m: float,
    waypoints_ned_m,
    *,
    v_max_m_s: float = 0.5,
    a_max_m_s2: float = 0.5,
    v_max_up_m_s: float | None = None,
    v_max_down_m_s: float | None = None,
    hold_before_s: float = 0.0,
    hold_after_s: float = 0.0,
    yaw_mode: str = "hold",
    yaw_rad: float = 0.0,
    dwell_s: float = 0.0,
    yaw_rate_max_rad_s: float = 1.0,
    yaw_acc_max_rad_s2: float = 2.0,
    t0_s: float = 0.0,
) -> Trajectory:
    """Take off, optionally hold, fly the waypoints, optionally hold, land.

    Phases (see `Trajectory.phase_times`), in order, those of zero length omitted:
    "takeoff" (vertical climb from ``ground_ned_m`` to z = -``altitude_m``), "hold" (``hold_before_s``,
    e.g. while the formation spreads), "path" (`waypoint_path` from the take-off point), "hold"
    (``hold_after_s``), "land" (vertical descent from the last waypoint to the ground's z).

    Parameters
    ----------
    ground_ned_m : array_like (3,)
        Take-off point, m NED (z = 0 on flat ground).
    altitude_m : float
        Take-off altitude above z = 0, m (> 0, above the ground point).
    waypoints_ned_m : array_like (k, 3)
        Path waypoints, m NED.
    v_max_m_s, a_max_m_s2 : float
        Peak speed / acceleration of the path legs (and of the climb and descent, unless
        ``v_max_up_m_s`` / ``v_max_down_m_s`` are given).
    hold_before_s, hold_after_s : float
        Holds after the take-off and before the landing, s (>= 0).
    yaw_mode, yaw_rad, dwell_s, yaw_rate_max_rad_s, yaw_acc_max_rad_s2
        As in `waypoint_path`; ``yaw_rad`` is also the take-off yaw.  The landing keeps the last yaw.
    t0_s : float
        Mission start time, s.
    """
    ground = _finite_vec3("ground_ned_m", ground_ned_m)
    v_up = v_max_m_s if v_max_up_m_s is None else v_max_up_m_s
    v_down = v_max_m_s if v_max_down_m_s is None else v_max_down_m_s
    hold_before = _non_negative("hold_before_s", hold_before_s)
    hold_after = _non_negative("hold_after_s", hold_after_s)
    yaw = _finite("yaw_rad", yaw_rad)

    segments: list[Segment] = [takeoff(ground, altitude_m, v_up, a_max_m_s2, yaw_rad=yaw)]
    if hold_before > 0.0:
        segments.append(HoldSegment(segments[-1].end_ned_m, hold_before, yaw, 0.0, "hold"))
    segments += waypoint_path(segments[-1].end_ned_m, waypoints_ned_m, v_max_m_s, a_max_m_s2,
                              yaw_mode=yaw_mode, yaw_rad=yaw, dwell_s=dwell_s,
                              yaw_rate_max_rad_s=yaw_rate_max_rad_s, yaw_acc_max_rad_s2=yaw_acc_max_rad_s2,
                              name="path")
    last = segments[-1]
    if hold_after > 0.0:
        segments.append(HoldSegment(last.end_ned_m, hold_after, last.yaw_end_rad, 0.0, "hold"))
    segments.append(landing(last.end_ned_m, v_down, a_max_m_s2, ground_z_ned_m=ground[2],
                            yaw_rad=last.yaw_end_rad))
    return Trajectory(tuple(segments), t0_s)


def paper_mission(
    v_max_m_s: float = 0.5,
    a_max_m_s2: float = 0.5,
    *,
    hold_before_s: float = 0.0,
    hold_after_s: float = 0.0,
    t0_s: float = 0.0,
) -> Trajectory:
    """Scenario 1 of the paper: take off from (0, 0, 0) to 1 m, fly `paper_rectangle`, land at the origin."""
    corners = np.array(PAPER_RECTANGLE_NED_M)
    return build_mission((0.0, 0.0, 0.0), 1.0, corners[1:], v_max_m_s=v_max_m_s, a_max_m_s2=a_max_m_s2,
                         hold_before_s=hold_before_s, hold_after_s=hold_after_s, t0_s=t0_s)


__all__ = [
    "PAPER_RECTANGLE_NED_M", "PEAK_ACCEL_FACTOR", "PEAK_SPEED_FACTOR", "YAW_MODES",
    "HoldSegment", "MinJerkSegment", "Segment", "Trajectory", "TrajectorySample",
    "build_mission", "hold_segment", "landing", "min_jerk_segment", "min_jerk_profile",
    "paper_mission", "paper_rectangle", "takeoff", "timed_for_limits", "waypoint_path",
]
