"""paper-s1-d1 and paper-s2 over Zenoh on one host (issue 10 section 6: "paper-s1, paper-s1-d1 and paper-s2 over
Zenoh on one host meet the same figures as over UDP"; paper-s1 is tests/test_zenoh_e2e.py's TLS flight and its
Zenoh + UDP flight): swarm-sitl in its own process listens on tcp/127.0.0.1 (peer mode, multicast scouting off,
tests/zenoh_support.py's conventions), `swarm-gcs run` connects to it, a mixed ArduPilot/PX4 swarm at the
thresholds of tests/test_gcs_e2e.py's UDP flights of the same scenarios."""
from __future__ import annotations

import pytest

from tests.test_gcs_e2e import check_thresholds, paper_s1_d1_checks, paper_s2_checks
from tests.test_zenoh_e2e import fly_run, sitl
from tests.zenoh_support import free_tcp_port

pytestmark = pytest.mark.network

CASES = {"paper-s1-d1": (5.0, paper_s1_d1_checks), "paper-s2": (2.0, paper_s2_checks)}
"""Scenario: (speedup, thresholds), as over UDP: paper-s2, the noisiest, at 2x; paper-s1-d1 at 5x.  (It flew at 3x
from stop 16 to stop 20: at load 5 on a shared machine its leader max came to 6.5 cm at 5x, over the 2x slack's
6 cm.  At 2e2e749, on a quiet machine, three runs at 5x: leader max 0.67-1.39 cm, formation max 0.94-1.00 cm.)"""


@pytest.mark.timeout(150)
@pytest.mark.parametrize("scenario", sorted(CASES))
def test_paper_scenario_over_zenoh_meets_the_udp_figures(tmp_path, capsys, scenario):
    speedup, checks = CASES[scenario]
    port = free_tcp_port()
    group = scenario.replace("-", "")
    a = sitl(tmp_path, "a", scenario, 0, 3, ["--zenoh-listen", f"tcp/127.0.0.1:{port}", "--group", group],
             speedup=speedup, personality="px4,ardupilot")
    m, out = fly_run(tmp_path, capsys, scenario, [f"zenoh:{group}@tcp/127.0.0.1:{port}"], [a])
    assert m["outcome"] == "COMPLETE" and m["vehicles"] == [1, 2, 3] and not m["lost"], m
    assert m["min_pair_distance_m"] > 0.5 and m["links"][0]["connection"].startswith("zenoh:"), m
    check_thresholds(m, out / "flight.tlog", checks(m))
