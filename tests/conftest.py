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


class HarnessFlights:
    """Whole harness missions flown once per session and shared: tests/test_golden.py and
    tests/test_harness_inmemory.py read the same paper-s1-d1 flight instead of flying it three times (the
    harness is deterministic, and test_golden proves it: a fresh flight matches its record)."""

    def __init__(self, root) -> None:
        self._root = root
        self._flights: dict = {}

    def fly(self, scenario: str, personalities=None, t_max_s: float = 90.0) -> dict:
        """{'spec', 'metrics' (metrics.json's dict), 'positions' (K, N, 3: every control period), 'tlog' (its
        path), 'mission', 'armed' (each vehicle's own firmware at the end), 'out' (the outputs' folder)}."""
        from gcs import report
        from scenarios.spec import load
        from tests import harness

        key = (scenario, tuple(personalities) if personalities else None, t_max_s)
        if key not in self._flights:
            out = self._root / f"{scenario}-{len(self._flights)}"
            out.mkdir(parents=True)
            spec = load(scenario)
            tlog = out / "flight.tlog"
            h = harness.build(spec, personalities=personalities, tlog_path=tlog)
            pos = h.run(t_max_s, record_every=1)
            armed = h.armed()
            metrics, _ = report.write_outputs(h.mission, out, plots=False)
            h.close()
            self._flights[key] = {"spec": spec, "metrics": metrics, "positions": pos, "tlog": tlog,
                                  "mission": h.mission, "armed": armed, "out": out}
        return self._flights[key]


@pytest.fixture(scope="session")
def harness_flights(tmp_path_factory):
    return HarnessFlights(tmp_path_factory.mktemp("harness_flights"))
