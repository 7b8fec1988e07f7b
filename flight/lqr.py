"""LQR design (paper eqs. 17-18) through python-control, with the models of eqs. 15 and 16.

python-control takes about a second to import, on the start-up path of every vehicle process and ground
station.  The designs every process makes at start (the default airframe and weights, attitude and position)
are therefore cached below, bit for bit as control.lqr computes them (tests/test_flight_control.py
recomputes them); any other design imports python-control on first use.
"""
from __future__ import annotations

import hashlib

import numpy as np


def _design_key(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> str:
    """A digest of the exact float64 values and shapes of a design's four matrices."""
    h = hashlib.sha256()
    for m in (a, b, q, r):
        m = np.ascontiguousarray(m, dtype=np.float64)
        h.update(repr(m.shape).encode())
        h.update(m.tobytes())
    return h.hexdigest()


def _solve(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    import control  # about 1 s: only for designs not in CACHED_GAINS

    k, _, _ = control.lqr(a, b, q, r)
    return np.asarray(k, dtype=float)


def lqr_gain(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """K minimising  integral (x' Q x + u' R u) dt  for x' = A x + B u, so that u = -K x.

    Returns K of shape (m, n), computed by `control.lqr` (the Riccati equation A'P + PA - PBR^-1B'P + Q = 0,
    K = R^-1 B' P), or its cached value for a design in CACHED_GAINS.  The paper's factor 1/2 in eq. 17
    does not change K.
    """
    a, b, q, r = (np.asarray(m, float) for m in (a, b, q, r))
    cached = CACHED_GAINS.get(_design_key(a, b, q, r))
    if cached is not None:
        return np.array([[float.fromhex(v) for v in row] for row in cached])
    return _solve(a, b, q, r)


def cache_entry(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> str:
    """The CACHED_GAINS line of a design, computed by control.lqr (to paste when a default design changes)."""
    a, b, q, r = (np.asarray(m, float) for m in (a, b, q, r))
    rows = "".join("\n        (" + ", ".join(repr(float(v).hex()) for v in row) + "),"
                   for row in _solve(a, b, q, r))
    return f"    {_design_key(a, b, q, r)!r}: ({rows}\n    ),"


def attitude_model(inertia_diag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 15: x_A = [q_vec, omega], x_A' = [[0, I/2], [0, 0]] x_A + [[0], [J^-1]] tau."""
    a = np.zeros((6, 6))
    a[0:3, 3:6] = 0.5 * np.eye(3)
    b = np.zeros((6, 3))
    b[3:6, :] = np.diag(1.0 / np.asarray(inertia_diag, float))
    return a, b


def position_model() -> tuple[np.ndarray, np.ndarray]:
    """Eq. 16 with the commanded acceleration as input: x_P = [p, v], x_P' = [[0, I], [0, 0]] x_P + [[0], [I]] a.

    The paper's inputs (u_xd, u_yd, T_d) enter through B = [[0], diag(g, -g, 1/m)] (its eq. 12 linearisation);
    an acceleration input with an exact inversion into tilt and thrust (flight.position) is the same loop
    with the linearisation removed, and the gains map one to one (divide the x, y rows by +-g).
    """
    a = np.zeros((6, 6))
    a[0:3, 3:6] = np.eye(3)
    b = np.zeros((6, 3))
    b[3:6, :] = np.eye(3)
    return a, b


CACHED_GAINS: dict[str, tuple[tuple[str, ...], ...]] = {
    # attitude (eq. 15): the default airframe (Table I) and AttitudeLqrWeights()
    '26e5414bc1ecc01a1b71be543f54f8a8e60574bb24a77119b0983aff50c14a96': (
        ('0x1.000000000000ap-1', '0x0.0p+0', '0x0.0p+0', '0x1.3d4659032c1dcp-6', '0x0.0p+0', '0x0.0p+0'),
        ('0x0.0p+0', '0x1.000000000000ap-1', '0x0.0p+0', '0x0.0p+0', '0x1.3d4659032c1dcp-6', '0x0.0p+0'),
        ('0x0.0p+0', '0x0.0p+0', '0x1.0000000000012p-2', '0x0.0p+0', '0x0.0p+0', '0x1.47ae147ae148bp-6'),
    ),
    # position (eq. 16): PositionLqrWeights()
    'b6325b9972831414c5160c68d4a8d89ce593bb69ada11702bf7d583da4d73188': (
        ('0x1.2000000000000p+3', '0x0.0p+0', '0x0.0p+0', '0x1.58a68a4a8d9f1p+2', '0x0.0p+0', '0x0.0p+0'),
        ('0x0.0p+0', '0x1.2000000000000p+3', '0x0.0p+0', '0x0.0p+0', '0x1.58a68a4a8d9f1p+2', '0x0.0p+0'),
        ('0x0.0p+0', '0x0.0p+0', '0x1.2000000000000p+3', '0x0.0p+0', '0x0.0p+0', '0x1.58a68a4a8d9f1p+2'),
    ),
}
"""design key (`_design_key`) -> K, rows of float.hex() values, as control.lqr computes it (`cache_entry`)."""
