"""Session set-up shared by every test module, and the split of the suite into what may run side by side.

`make test` runs the suite in two parts.  First every test marked `offline` (in process, deterministic, in
simulated time: no socket, no process, no wall-clock pacing) on both of the machine's cores (pytest-xdist);
then every other test (real processes on real sockets, paced by the wall clock, a browser) one at a time, as
before, so that no real-time flight ever shares the machine with another test.  A test is `offline` when its
module is listed in OFFLINE_MODULES and it is not marked `network`; an offline test that opens a socket or starts
a process fails at once, saying so (the guard below), so a misfiled test cannot make the real-time part flaky.
"""
from __future__ import annotations

import socket
import subprocess

import pytest

OFFLINE_MODULES = frozenset({
    "test_batch_codec", "test_fleet_control", "test_formation", "test_gcs_console", "test_geometry", "test_golden",
    "test_kernels", "test_link_impair_flight", "test_metrics", "test_model", "test_modes", "test_onboard",
    "test_planner", "test_prediction", "test_shapes", "test_signing_flight", "test_sim_dynamics",
    "test_world_clock", "test_scenarios", "test_agents_sitl", "test_fuzz_gcs", "test_fuzz_vehicle",
    "test_link_counts", "test_signing", "test_sim_disturbances", "test_link_impair", "test_gcs_mission",
    "test_harness_inmemory", "test_agents_unit", "test_gcs_failure", "test_flight_control", "test_safety",
    "test_gcs_trust", "test_timesync", "test_agents_batch_telemetry", "test_link_framing",
})
"""Modules whose tests (but those marked `network`) run in the parallel, offline part of `make test`."""

SHARED_FIXTURES = ("harness_flights", "conflict_runs")
"""Fixtures whose flights are shared within one process: their tests run on one worker (xdist_group)."""


def pytest_configure(config):
    config.addinivalue_line("markers", "offline: in process and in simulated time: may run beside another test "
                                       "(set by tests/conftest.py from OFFLINE_MODULES)")


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1] if item.module else ""
        if module in OFFLINE_MODULES and item.get_closest_marker("network") is None:
            item.add_marker(pytest.mark.offline)
            for name in SHARED_FIXTURES:
                if name in item.fixturenames:
                    item.add_marker(pytest.mark.xdist_group(name))
                    break


@pytest.fixture(autouse=True)
def offline_guard(request, monkeypatch):
    """An `offline` test may not open a socket or start a process (it may run beside a real-time one)."""
    if request.node.get_closest_marker("offline") is not None:
        def refuse(what):
            def refused(*_a, **_k):
                raise RuntimeError(f"{request.node.nodeid} is an offline test (tests/conftest.py) but {what}: "
                                   "mark it network (or take its module out of OFFLINE_MODULES)")
            return refused
        monkeypatch.setattr(socket.socket, "__init__", refuse("opened a socket"))
        monkeypatch.setattr(subprocess.Popen, "__init__", refuse("started a process"))
    yield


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


@pytest.fixture(scope="session", autouse=True)
def font_cache():
    """Build matplotlib's font cache (python-control imports matplotlib) before any test, outside the offline
    guard: on a machine that has none, matplotlib runs fc-list to make it, which the guard would refuse inside
    whichever offline test imported it first (6 failed so on a fresh machine: the LQR design, a PARAM_SET of LQR
    weights, the plots)."""
    import matplotlib.font_manager  # noqa: F401  (the import builds or loads the cache)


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
