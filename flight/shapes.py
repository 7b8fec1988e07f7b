"""Formation shapes: slots for N followers around a leader, in the leader's heading frame.

A slot is an offset from the leader in its heading frame (forward, right), m, plus a height offset dz_m
(down, m).  The same slot in polar form is (d, alpha): d its horizontal distance from the leader, alpha its
bearing from the leader's heading, clockwise (towards the right) in radians, in (-pi, pi]::

    forward = d cos(alpha),   right = d sin(alpha)

(the paper measures its alpha counter-clockwise, towards the left; see `model.geometry`).  In NED, with the
leader at yaw psi, ``offset_ned[:2] = heading_to_ned(psi, offset_fr)`` (`FormationSlots.offsets_ned_m`).

Every shape keeps every pair of slots, the leader at the origin included, at least ``spacing_m`` apart
(horizontally).  Pure numerics.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from model.geometry import heading_to_ned

SHAPES = ("triangle", "line", "v", "diamond", "circle", "hex", "rings")
"""Names accepted by `formation_slots`."""

_SQRT3_2 = math.sqrt(3.0) / 2.0
_V_ARM_RAD = math.radians(135.0)


@dataclasses.dataclass(frozen=True, eq=False)
class FormationSlots:
    """Slots of ``n`` followers, in follower order.

    Attributes
    ----------
    shape : str
        One of `SHAPES`.
    spacing_m : float
        The minimum separation d, m.
    offset_fr_m : ndarray (n, 2)
        (forward, right) offset of each slot from the leader, m, leader heading frame.
    dz_m : ndarray (n,)
        Height offset of each slot, m, positive down (NED).
    distance_m : ndarray (n,)
        ``hypot(forward, right)``, m.
    bearing_rad : ndarray (n,)
        ``atan2(right, forward)``, rad, clockwise from the leader's heading, in (-pi, pi].
    """

    shape: str
    spacing_m: float
    offset_fr_m: np.ndarray
    dz_m: np.ndarray
    distance_m: np.ndarray
    bearing_rad: np.ndarray

    @property
    def n(self) -> int:
        return int(self.offset_fr_m.shape[0])

    @property
    def offset_frd_m(self) -> np.ndarray:
        """(forward, right, down) offset of each slot from the leader, m, leader heading frame, shape (n, 3)
        (a new array)."""
        return np.column_stack((self.offset_fr_m, self.dz_m)).reshape(-1, 3)

    def offsets_ned_m(self, leader_yaw_rad: float) -> np.ndarray:
        """Offsets from the leader in NED, m, shape (n, 3), for a leader at yaw ``leader_yaw_rad``."""
        return np.column_stack((heading_to_ned(float(leader_yaw_rad), self.offset_fr_m), self.dz_m))


def _read_only(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=float)
    a.setflags(write=False)
    return a


def _triangle(n: int, d: float) -> np.ndarray:
    out = []
    row = 1
    while len(out) < n:
        # Row r holds r + 1 slots at lateral positions (j - r/2) d; nearest the centre line first, left first.
        js = sorted(range(row + 1), key=lambda j: (abs(2 * j - row), 2 * j - row))
        for j in js:
            out.append((-row * d * _SQRT3_2, (j - row / 2.0) * d))
        row += 1
    return np.array(out[:n], dtype=float).reshape(n, 2)


def _line(n: int, d: float) -> np.ndarray:
    k = np.arange(n) // 2 + 1
    side = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    return np.column_stack((np.zeros(n), side * k * d))


def _v(n: int, d: float) -> np.ndarray:
    k = np.arange(n) // 2 + 1
    bearing = np.where(np.arange(n) % 2 == 0, _V_ARM_RAD, -_V_ARM_RAD)
    return np.column_stack((k * d * np.cos(bearing), k * d * np.sin(bearing)))


def _diamond(n: int, d: float) -> np.ndarray:
    # Lattice a u + b v, a, b >= 0, with u = d (-1, 1)/sqrt2 (rear right) and v = d (-1, -1)/sqrt2 (rear left).
    # |a u + b v|^2 = d^2 (a^2 + b^2) >= d^2 max(a, b)^2, so a, b <= K lists every point within K d.
    k = 1
    while True:
        pts = [(a, b) for a in range(k + 1) for b in range(k + 1) if (a, b) != (0, 0) and a * a + b * b <= k * k]
        if len(pts) >= n:
            break
        k += 1
    pts.sort(key=lambda ab: (ab[0] ** 2 + ab[1] ** 2, abs(ab[0] - ab[1]), ab[0] - ab[1]))
    ab = np.array(pts[:n], dtype=float).reshape(n, 2)
    h = d / math.sqrt(2.0)
    return np.column_stack((-(ab[:, 0] + ab[:, 1]) * h, (ab[:, 0] - ab[:, 1]) * h))


def _circle(n: int, d: float) -> np.ndarray:
    if n == 0:
        return np.zeros((0, 2))
    radius = d if n <= 2 else max(d, d / (2.0 * math.sin(math.pi / n)))
    # Evenly spaced, the first slot straight behind the leader, then clockwise.
    bearing = math.pi + 2.0 * math.pi * np.arange(n) / n
    return np.column_stack((radius * np.cos(bearing), radius * np.sin(bearing)))


def _nearest_first(pts: np.ndarray, n: int) -> np.ndarray:
    """The n points nearest the leader, nearest first; ties (equal distance to 1e-9 d) from straight behind
    the leader, clockwise (the circle's order)."""
    dist = np.round(np.hypot(pts[:, 0], pts[:, 1]), 9)
    behind = np.round((np.arctan2(pts[:, 1], pts[:, 0]) - math.pi) % (2.0 * math.pi), 9) % round(2.0 * math.pi, 9)
    return pts[np.lexsort((behind, dist))[:n]]


def _hex(n: int, d: float) -> np.ndarray:
    # The triangular lattice a u + b v, u = d (1, 0), v = d (1/2, sqrt3/2), leader at the origin: every point's six
    # neighbours at d, the densest packing of the plane (2 / (sqrt3 d^2) slots per m^2).  |a|, |b| <= K covers the
    # disc of radius K d sqrt3/2, so the n nearest are all inside once the n-th is within it.
    k = max(2, math.ceil(math.sqrt((n + 1) / 2.7)) + 1)
    while True:
        a, b = np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1), indexing="ij")
        a, b = a.ravel(), b.ravel()
        keep = (a != 0) | (b != 0)
        pts = np.column_stack((a[keep] + 0.5 * b[keep], b[keep] * _SQRT3_2)) * d
        out = _nearest_first(pts, n)
        if not n or np.hypot(out[-1, 0], out[-1, 1]) <= k * d * _SQRT3_2 * (1 - 1e-12):
            return out
        k += 2


def ring_capacity(k: int) -> int:
    """Slots on ring k (radius k d) with neighbours at least d apart: the largest m with 2 k d sin(pi/m) >= d
    (6 on the first ring, about 2 pi k further out)."""
    return int(math.floor(math.pi / math.asin(1.0 / (2.0 * k)) + 1e-9))


def _rings(n: int, d: float) -> np.ndarray:
    # Ring k at radius k d, filled inside out; the outermost (partial) ring spreads its slots evenly.  Rings d
    # apart radially and neighbours on a ring at least d apart: every pair, the leader included, at least d.
    rings, left, k = [np.zeros((0, 2))], n, 1
    while left > 0:
        m = min(ring_capacity(k), left)
        bearing = math.pi + 2.0 * math.pi * np.arange(m) / m  # from straight behind, clockwise
        rings.append(k * d * np.column_stack((np.cos(bearing), np.sin(bearing))))
        left -= m
        k += 1
    return np.concatenate(rings)


_BUILDERS = {"triangle": _triangle, "line": _line, "v": _v, "diamond": _diamond, "circle": _circle, "hex": _hex,
             "rings": _rings}


def formation_slots(shape: str, n_followers: int, spacing_m: float, dz_m=0.0) -> FormationSlots:
    """Slots for ``n_followers`` followers of a leader, no two (the leader included) closer than ``spacing_m``.

    Parameters
    ----------
    shape : str
        "triangle": rows behind the leader, row r (r = 1, 2, ...) holding r + 1 slots d apart laterally,
        rows d sqrt(3)/2 apart (an equilateral lattice with the leader at its apex); within a row the slots
        nearest the centre line come first, left before right.  2 followers: (-d sqrt3/2, -d/2) and
        (-d sqrt3/2, +d/2).
        "line": line abreast, alternately right and left at k d (k = 1, 1, 2, 2, ...).
        "v": two arms trailing at bearings +135 deg (right) and -135 deg (left), alternately, the k-th vehicle
        of an arm at k d.
        "diamond": the square lattice of edge d rotated 45 deg, behind the leader, nearest points first
        (ties: nearest the centre line, left first); 3 followers = left, right and rear of a diamond.
        "circle": evenly around the leader from straight behind, clockwise, at radius
        max(d, d / (2 sin(pi / n))).
        "hex": the triangular (hexagonal) lattice of edge d about the leader, nearest points first (ties from
        straight behind, clockwise): the densest shape, 999 followers within 16.5 d of the leader.
        "rings": concentric rings at radii d, 2 d, ..., ring k holding `ring_capacity(k)` slots (6, 12, 18, 25,
        ...) from straight behind, clockwise, filled inside out, the outermost spread evenly: 999 followers
        within 18 d.
    n_followers : int
        Number of followers, >= 0.
    spacing_m : float
        d, m (> 0).
    dz_m : float or array_like (n,)
        Height offset of the slots, m, positive down.

    Raises
    ------
    ValueError
        On an unknown shape (the message lists `SHAPES`), a negative or non-integer ``n_followers``, a
        ``spacing_m`` that is not a positive finite number, or a ``dz_m`` of the wrong shape or not finite.
    """
    if shape not in _BUILDERS:
        raise ValueError(f"unknown formation shape {shape!r}; valid shapes: {', '.join(SHAPES)}")
    if isinstance(n_followers, bool) or not isinstance(n_followers, (int, np.integer)):
        raise ValueError(f"n_followers must be an integer >= 0, got {n_followers!r}")
    n = int(n_followers)
    if n < 0:
        raise ValueError(f"n_followers must be >= 0, got {n}")
    try:
        d = float(spacing_m)
    except (TypeError, ValueError):
        raise ValueError(f"spacing_m must be a positive finite number, got {spacing_m!r}") from None
    if not (math.isfinite(d) and d > 0.0):
        raise ValueError(f"spacing_m must be a positive finite number, got {spacing_m!r}")
    dz = np.array(dz_m, dtype=float)
    if dz.ndim == 0:
        dz = np.full(n, float(dz))
    if dz.shape != (n,) or not np.all(np.isfinite(dz)):
        raise ValueError(f"dz_m must be a finite scalar or an array of shape ({n},), got {dz_m!r}")

    offset = _BUILDERS[shape](n, d).reshape(n, 2) + 0.0  # + 0.0: no negative zeros in the bearings
    return FormationSlots(
        shape=shape,
        spacing_m=d,
        offset_fr_m=_read_only(offset),
        dz_m=_read_only(dz),
        distance_m=_read_only(np.hypot(offset[:, 0], offset[:, 1])),
        bearing_rad=_read_only(np.arctan2(offset[:, 1], offset[:, 0])),
    )


__all__ = ["SHAPES", "FormationSlots", "formation_slots", "ring_capacity"]
