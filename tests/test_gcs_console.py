"""swarm-gcs console, driven without a terminal against the real firmware (swarm-sitl's vehicles) on the
in-memory link of the deterministic harness."""
from __future__ import annotations

import pytest

from gcs.console import Console
from gcs.mission import Phase
from scenarios.spec import load
from tests import harness


@pytest.mark.timeout(60)
def test_console_commands_and_a_formation_path():
    h = harness.build(load("paper-s1-d1"), personalities=["ardupilot", "px4", "ardupilot"], with_mission=False)
    st, swarm, clock = h.station, h.swarm, h.clock
    seen = st.fleet.vehicles  # what each vehicle's HEARTBEAT says
    lines: list[str] = []
    con = Console(st, out=lines.append)

    def run(t_s, until=None):
        for _ in range(int(t_s * swarm.config.control_hz)):
            swarm.step()
            clock.t = swarm.t_s
            con.step()
            if until is not None and until():
                return True
        return until() if until else True

    run(1.5)
    con.handle("vehicles")
    assert any(line.split()[0] == "3" for line in lines[1:])
    con.handle("param set GUID_OPTIONS 8 1")
    con.handle("param get GUID_OPTIONS 1")
    con.handle("mode GUIDED_NOGPS 1")
    con.handle("arm 3")
    run(2.0)
    assert "vehicle 1: param set GUID_OPTIONS=8 ok" in lines
    assert "vehicle 1: GUID_OPTIONS = 8" in lines
    assert "vehicle 1: mode GUIDED_NOGPS ok" in lines and seen[1].custom_mode == 20
    assert "vehicle 3: arm ok" in lines and seen[3].armed
    con.handle("disarm 3")
    con.handle("mode BOGUS 1")
    con.handle("warp 9")
    con.handle("arm 42")
    run(1.0)
    assert "vehicle 3: disarm ok" in lines and not seen[3].armed
    assert any("unknown ArduPilot mode 'BOGUS'" in line for line in lines)
    assert any(line.startswith("unknown command 'warp'") for line in lines)
    assert any(line.startswith("error: no vehicle 42") for line in lines)
    # a formation path, reshaped in flight, then quit (lands first)
    con.handle("path paper-s1-d1")
    assert run(15.0, lambda: con.mission.phase == Phase.FLY and con.mission.mission_time() > 8.0)
    con.handle("formation line 1.5")
    assert "formation -> line 1.5 m" in lines
    con.handle("quit")
    assert run(30.0, con.done)
    assert con.mission.phase == Phase.DONE and not any(v.armed for v in seen.values())
