"""Session set-up shared by every test module."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """Compile (or load from the on-disk cache) the numba kernels once, before any test starts swarm-sitl
    processes: on a fresh clone they then load the cache instead of compiling side by side."""
    import numpy as np

    from flight.attitude import AttitudeLqr, AttitudeThrustSetpoint
    from sim.fleet import Fleet

    fleet = Fleet(1)
    fleet.step(np.full((1, 4), 1500.0))
    AttitudeLqr().update(fleet.state.q_wxyz, fleet.state.omega_frd_rad_s,
                         AttitudeThrustSetpoint(np.array([[1.0, 0.0, 0.0, 0.0]]), np.array([5.0])))
