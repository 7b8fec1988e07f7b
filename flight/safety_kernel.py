"""Hildreth's dual coordinate ascent for the safety filter's QPs, compiled (numba, cached on disk in
__pycache__).  flight.safety's numpy sweep (`hildreth_numpy`) is the same loop written over arrays and stays the
test oracle (tests/test_safety.py, to 1e-12); `solve_halfspace_qp` runs this kernel."""
from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def hildreth(gp, bp, valid, u, iterations):
    """min |u - u0|^2 s.t. gp[a, r] . u[a] <= bp[a, r] (where valid[a, r]) for every vehicle a, u (A, 3) holding
    u0 on entry and the answer on return.  Sweeps column by column over every vehicle, as the numpy oracle does,
    and stops after the sweep in which no multiplier moved by 1e-9 (or after `iterations` sweeps)."""
    a_n, r_n = bp.shape
    lam = np.zeros((a_n, r_n))
    for _ in range(max(1, iterations)):
        moved = 0.0
        for r in range(r_n):
            for a in range(a_n):
                if not valid[a, r]:
                    continue
                g0, g1, g2 = gp[a, r, 0], gp[a, r, 1], gp[a, r, 2]
                step = g0 * u[a, 0] + g1 * u[a, 1] + g2 * u[a, 2] - bp[a, r]
                new = lam[a, r] + step
                if new < 0.0:
                    new = 0.0
                dl = new - lam[a, r]
                u[a, 0] -= dl * g0
                u[a, 1] -= dl * g1
                u[a, 2] -= dl * g2
                lam[a, r] = new
                if abs(dl) > moved:
                    moved = abs(dl)
        if moved < 1e-9:
            break
    return u
