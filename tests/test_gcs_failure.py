"""Every failure lands every vehicle (issue 7): the real firmware (agents) and the real ground station on the
in-memory link (tests/harness.py), stepped in turn in simulated time, with failures injected mid-path.

Whatever ends the flight early, each airborne vehicle gets its own LAND mode, re-sent until its HEARTBEAT shows
it; zero or idle thrust never reaches a vehicle in the air; the GCS leaves only when every vehicle it flew is
disarmed (by its own HEARTBEAT) or lost.  Touchdowns slower than 1 m/s, pairs farther apart than 0.5 m."""
from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.cli import fly
from gcs.mission import Phase
from scenarios.spec import load
from tests import harness

FAIL_AT_S = 8.0  # mission time, on paper-s1-d1's path (3.9 .. 18.9 s)


class Observer:
    """The true state of every simulated vehicle at every control tick, from the first injected failure on."""

    def __init__(self, h: harness.Harness) -> None:
        self.h = h
        self.pos: list[np.ndarray] = []
        self.vel: list[np.ndarray] = []

    def __call__(self) -> None:
        st = self.h.swarm.fleet.state
        self.pos.append(st.pos_ned_m.copy())
        self.vel.append(st.vel_ned_m_s.copy())

    def check_landed_softly(self, pairs: bool = True) -> None:
        pos, vel = np.array(self.pos), np.array(self.vel)
        assert len(pos) > 100
        ground = pos[0, :, 2] * 0.0  # every pad is at z = 0 (NED, down positive)
        height = ground - pos[:, :, 2]
        # touchdown: the descent rate over the last 0.3 m above the ground
        near = height < 0.3
        descent = np.where(near, vel[:, :, 2], 0.0)
        assert descent.max() < 1.0, f"touchdown at {descent.max():.2f} m/s"
        assert np.all(height[-1] < 0.05), height[-1]
        if not pairs:
            return
        # no pair closer than 0.5 m
        d = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)
        iu = np.triu_indices(pos.shape[1], 1)
        assert d[:, iu[0], iu[1]].min() > 0.5


def drop_first_lands(h: harness.Harness, vehicle_port: int, count: int) -> dict:
    """The network drops the first `count` DO_SET_MODE(LAND) commands to one vehicle: LAND must be re-sent."""
    net = h.network
    deliver = net._deliver
    parser = mavlink.MAVLink(None)
    state = {"dropped": 0}

    def lossy(data, src, dst):
        if dst == ("veh", vehicle_port) and state["dropped"] < count:
            for m in parser.parse_buffer(bytes(data)) or []:
                if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_DO_SET_MODE:
                    state["dropped"] += 1
                    return True
        return deliver(data, src, dst)

    net._deliver = lossy
    return state


def fly_injected(h: harness.Harness, inject, t_max_s: float = 90.0) -> Observer:
    """Step vehicles and GCS in turn until the mission ends; inject(mission) once at mission time FAIL_AT_S
    of the flight; the true states are observed from then on."""
    obs = Observer(h)
    done = False
    for _ in range(int(t_max_s * h.swarm.config.control_hz)):
        h.swarm.step()
        h.clock.t = h.swarm.t_s
        m = h.mission
        m.step(h.station.poll())
        if not done and m.phase == Phase.FLY and m.mission_time() >= FAIL_AT_S:
            inject(m)
            done = True
        if done:
            obs()
        if m.finished:
            break
    assert done, "the flight never reached the injection"
    return obs


@pytest.mark.timeout(120)
def test_a_failure_mid_path_lands_every_vehicle_and_waits_for_every_disarm():
    """A failure (any: here injected) on the path of a mixed swarm: every vehicle gets its LAND mode (the first two
    commands to vehicle 2 are lost: re-sent until its HEARTBEAT shows LAND), lands softly and disarms; the
    mission ends FAILED only when every vehicle's own HEARTBEAT says disarmed."""
    h = harness.build(load("paper-s1-d1"), personalities=["ardupilot", "px4", "ardupilot"])
    lost = drop_first_lands(h, 18571, 2)
    try:
        obs = fly_injected(h, lambda m: m.fail("injected failure"))
        m = h.mission
        assert m.phase == Phase.FAILED and m.error == "injected failure", (m.phase, m.error)
        assert lost["dropped"] == 2
        assert not any(v.armed for v in h.swarm.vehicles), [v.armed for v in h.swarm.vehicles]
        assert m.end_state == {1: "disarmed", 2: "disarmed", 3: "disarmed"}
        assert any("vehicle 2: LAND mode" in text for text in (e.text for e in m.events))
        obs.check_landed_softly()
    finally:
        h.close()


@pytest.mark.timeout(120)
def test_the_flight_ending_in_the_air_never_sends_idle_thrust():
    """The flight's end reached while the swarm is on its path (what a forged clock jump did: idle thrust and
    disarm, three vehicles fell from 1 m at 4.1 m/s): each airborne vehicle lands by its LAND mode instead, and
    the mission does not report a clean completion."""
    h = harness.build(load("paper-s1-d1"), personalities=["px4", "ardupilot", "ardupilot"])

    def end_now(m):  # as if mission time had jumped to the end
        m.t_end_s = m.mission_time()

    try:
        obs = fly_injected(h, end_now)
        m = h.mission
        assert m.finished
        obs.check_landed_softly()
        assert not any(v.armed for v in h.swarm.vehicles)
        assert not m.succeeded and any("still in the air" in text for text in (e.text for e in m.events)), m.events[-3:]
    finally:
        h.close()


@pytest.mark.timeout(120)
def test_an_internal_error_in_flight_lands_every_vehicle_before_the_gcs_returns(monkeypatch):
    """A bug of ours raising in the control law mid-path: swarm-gcs's loop (gcs.cli.fly, driven here by the
    harness) turns it into a failure, lands every vehicle and returns 1 only when every one is disarmed."""
    h = harness.build(load("paper-s1-d1"))
    obs = Observer(h)
    m = h.mission
    real = m.commander._command_followers

    def broken(fol):
        if m.mission_time() >= FAIL_AT_S:
            raise ZeroDivisionError("injected bug")
        real(fol)

    monkeypatch.setattr(m.commander, "_command_followers", broken)
    steps = {"n": 0}

    class NoReturn(BaseException):  # not an Exception: fly() must not take it for a bug of its own
        pass

    def step_vehicles(mission):  # one vehicle tick per turn of the GCS's loop
        steps["n"] += 1
        if steps["n"] > 90 * h.swarm.config.control_hz:
            raise NoReturn("the GCS did not return within 90 s of simulated time")
        h.swarm.step()
        h.clock.t = h.swarm.t_s
        if mission.mission_time() >= FAIL_AT_S:
            obs()

    try:
        code = fly(h.station, m, quiet=True, on_step=step_vehicles)
        assert code == 1 and m.phase == Phase.FAILED
        assert "internal error (ZeroDivisionError: injected bug)" in m.error
        assert not any(v.armed for v in h.swarm.vehicles)
        obs.check_landed_softly()
    finally:
        h.close()


# ---- the tlog survives ----------------------------------------------------------------------------------------
def tlog_records(data: bytes) -> list[tuple[float, object]]:
    """(timestamp s, message) of every record, as mavutil reads a .tlog; asserts no record is cut short."""
    parser = mavlink.MAVLink(None)
    out, i = [], 0
    while i < len(data):
        assert len(data) - i >= 8 + 12, f"a record cut short at byte {i} of {len(data)}"
        t = int.from_bytes(data[i:i + 8], "big") * 1e-6
        n = 12 + data[i + 9] if data[i + 8] == mavlink.PROTOCOL_MARKER_V2 else 8 + data[i + 9]
        msgs = parser.parse_buffer(data[i + 8:i + 8 + n])
        assert msgs and len(msgs) == 1, f"no whole frame at byte {i}"
        out.append((t, msgs[0]))
        i += 8 + n
    return out


@pytest.mark.timeout(10)
def test_tlog_holds_whole_records_up_to_25_ms_before_any_instant_and_a_deferred_one_touches_nothing(tmp_path):
    """With an injected clock: at every instant the file holds only whole records (timestamp + frame) and every
    record older than the flush interval (25 ms); poll() flushes a quiet link; a deferred writer never touches
    an existing file until commit()."""
    from gcs.link import TlogWriter

    mono = {"t": 0.0}
    path = tmp_path / "flight.tlog"
    w = TlogWriter(path, wall_clock=lambda: 1.7e9 + mono["t"], monotonic=lambda: mono["t"])
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    for k in range(400):
        mono["t"] = k * 0.003
        w.write(enc.local_position_ned_encode(k, k * 0.01, 0, 0, 0, 0, 0).pack(enc))
        recs = tlog_records(path.read_bytes()) if path.exists() else []
        if mono["t"] >= w.flush_interval_s:
            assert recs and recs[-1][0] >= 1.7e9 + mono["t"] - w.flush_interval_s - 1e-6, (k, len(recs))
    assert w.flush_interval_s <= 0.05
    mono["t"] += 0.06
    w.poll()  # no new frame: the quiet link is flushed too
    recs = tlog_records(path.read_bytes())
    assert len(recs) == 400 and [m.time_boot_ms for _, m in recs] == list(range(400))
    w.close()
    # a deferred writer (swarm-gcs until the mission has its vehicles) leaves an earlier flight alone
    before = path.read_bytes()
    d = TlogWriter(path, monotonic=lambda: mono["t"], deferred=True)
    for k in range(50):
        mono["t"] += 0.1
        d.write(enc.heartbeat_encode(6, 8, 0, 0, 4).pack(enc))
        d.poll()
    assert path.read_bytes() == before and not d.opened
    d.commit()
    assert len(tlog_records(path.read_bytes())) == 50
    d.close()


@pytest.mark.network
@pytest.mark.timeout(30)
def test_a_failed_start_never_touches_an_earlier_flights_files(tmp_path, capsys):
    """A --connect that cannot bind, or a run that finds no vehicle, leaves the output folder as it was."""
    import socket

    from gcs.cli import main

    out = tmp_path / "out"
    out.mkdir()
    earlier = {"flight.tlog": b"\x00" * 64 + b"earlier flight", "metrics.json": b'{"outcome": "COMPLETE"}'}
    for name, data in earlier.items():
        (out / name).write_bytes(data)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        assert main(["run", "paper-s1", "--out", str(out), "--quiet", "--connect", f"udpin:127.0.0.1:{port}"]) == 2
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:
            silent.bind(("127.0.0.1", 0))
            for conn in ("udpin:127.0.0.1:0", f"udpout:127.0.0.1:{silent.getsockname()[1]}"):
                assert main(["run", "paper-s1", "--out", str(out), "--quiet", "--connect", conn,
                             "--wait-timeout", "1"]) == 1
    assert "no vehicle heard" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == earlier


@pytest.mark.timeout(120)
def test_a_follower_lost_and_found_again_in_the_air_is_landed_never_given_idle_thrust():
    """Follower 2's telemetry is lost for 2 s mid-path (declared lost after 1.5 s, dropped from the formation),
    then comes back: out of the formation, in the air, it is landed by its LAND mode (it fell at idle thrust)."""
    h = harness.build(load("paper-s1-d1"))
    net, deliver = h.network, h.network._deliver
    window = {}

    def lossy(data, src, dst):
        if src == ("veh", 18571) and window and window["from"] <= h.swarm.t_s < window["from"] + 2.0:
            return True
        return deliver(data, src, dst)

    net._deliver = lossy
    try:
        obs = fly_injected(h, lambda m: window.update({"from": h.swarm.t_s}))
        m = h.mission
        assert m.lost_ever == [2] and 2 in m.dropped, m.events
        # pairs are not checked: vehicle 2 lands where it drifted while silent, and the formation's own landing
        # does not avoid it (measured 0.32 m from the leader on the ground; collision avoidance is issue 12's)
        obs.check_landed_softly(pairs=False)
        assert any("vehicle 2 is back, out of the formation: landing it" in text for text in (e.text for e in m.events))
        assert m.finished and not any(v.armed for v in h.swarm.vehicles)
    finally:
        h.close()


# ---- the GCS-loss failsafe set during setup ---------------------------------------------------------------------
@pytest.mark.timeout(30)
@pytest.mark.parametrize("keep", [False, True], ids=["set", "keep-failsafes"])
def test_setup_sets_each_vehicles_gcs_loss_failsafe_to_land_unless_kept(keep):
    """ArduPilot FS_GCS_ENABLE = 5, PX4 NAV_DLL_ACT = 3 (checked in the echo) and one event line for the user;
    --keep-failsafes (set_gcs_loss_failsafe=False) leaves them; a refused set stops the setup with one line."""
    from gcs.mission import MissionConfig

    h = harness.build(load("paper-s1-d1"), personalities=["ardupilot", "px4", "ardupilot"],
                      mission_config=MissionConfig(control_hz=50.0, safety_link_delay_s=0.0,
                                                   set_gcs_loss_failsafe=not keep))
    m = h.mission
    try:
        for _ in range(2000):
            h.swarm.step()
            h.clock.t = h.swarm.t_s
            m.step(h.station.poll())
            if m.phase in (Phase.ENGAGE, Phase.FAILED, Phase.LAND):
                break
    finally:
        h.close()
    assert m.phase == Phase.ENGAGE, (m.phase, m.error)
    got = [(v.params.get("FS_GCS_ENABLE"), v.params.get("NAV_DLL_ACT")) for v in h.swarm.vehicles]
    lines = [text for text in (e.text for e in m.events) if "GCS-loss failsafe" in text]
    if keep:
        assert got == [(0.0, None), (None, 0.0), (0.0, None)] and not lines
    else:
        assert got == [(5.0, None), (None, 3.0), (5.0, None)]
        assert lines == ["GCS-loss failsafe set to land: vehicle 1 FS_GCS_ENABLE=5 after 5 s (was 0), vehicle 2 "
                         "NAV_DLL_ACT=3 after 10 s (was 0), vehicle 3 FS_GCS_ENABLE=5 after 5 s (was 0) "
                         "(--keep-failsafes leaves them)"]


@pytest.mark.timeout(30)
def test_a_refused_gcs_loss_failsafe_stops_the_setup_with_one_line():
    """On tests/fake_swarm.py: the real firmware accepts every FS_GCS_ENABLE in range, it cannot script a refusal."""
    from tests.fake_swarm import fake_rig

    st, swarm, clock, m = fake_rig(load("paper-s1-d1"))
    swarm.refuse = {"FS_GCS_ENABLE"}
    for _ in range(2000):
        swarm.step(0.005)
        clock.t = swarm.t_s
        m.step(st.poll())
        if m.finished:
            break
    assert m.phase == Phase.FAILED and m.error == "vehicle 1 refused FS_GCS_ENABLE=5 (echoed 0)", m.error
    st.close()


@pytest.mark.timeout(30)
def test_an_old_value_before_the_echo_is_no_refusal():
    """A PARAM_VALUE with the old value arriving after a PARAM_SET is not always the set's echo: a duplicated or
    reordered answer of an earlier read looks the same (40 % loss, 1 % duplication and 5 % reordering: a setup
    failed on "refused GUID_OPTIONS=8 (echoed 0)").  Refused means the old value echoed to REFUSAL_ECHOES sets in
    a row; one old value, then the new one, is a set done."""
    from tests.fake_swarm import fake_rig

    st, swarm, clock, m = fake_rig(load("paper-s1-d1"))
    swarm.stale_echo = {"FS_GCS_ENABLE", "GUID_OPTIONS"}
    for _ in range(4000):
        swarm.step(0.005)
        clock.t = swarm.t_s
        m.step(st.poll())
        if m.phase in (Phase.ENGAGE, Phase.FAILED, Phase.LAND) or m.finished:
            break
    assert m.phase == Phase.ENGAGE and m.error is None, (m.phase, m.error)
    assert swarm.params[0]["FS_GCS_ENABLE"] == 5.0 and swarm.params[0]["GUID_OPTIONS"] == 8.0
    st.close()
