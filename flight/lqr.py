"""LQR design (paper eqs. 17-18) through python-control, with the models of eqs. 15 and 16."""
from __future__ import annotations

import control
import numpy as np


def lqr_gain(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """K minimising  integral (x' Q x + u' R u) dt  for x' = A x + B u, so that u = -K x.

    Returns K of shape (m, n), computed by `control.lqr` (the Riccati equation A'P + PA - PBR^-1B'P + Q = 0,
    K = R^-1 B' P).  The paper's factor 1/2 in eq. 17 does not change K.
    """
    k, _, _ = control.lqr(np.asarray(a, float), np.asarray(b, float), np.asarray(q, float), np.asarray(r, float))
    return np.asarray(k, dtype=float)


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
