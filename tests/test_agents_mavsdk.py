"""MAVSDK (PyPI `mavsdk` 4.x: the C++ core through its native Python binding) flies swarm-sitl as it flies PX4
and ArduPilot: one vehicle process per personality (module-scoped), real UDP on 127.0.0.1, as a new user would
(`Mavsdk(Configuration.create_with_component_type(GROUND_STATION))`, `add_any_connection`, `first_autopilot`).

Waits are bounded in simulated time where the vehicle's clock is at hand (time_boot_ms through MAVSDK's
telemetry is not: MAVSDK hides it), so each wait here is a wall-clock bound on a condition that the vehicle
reaches in a known simulated time at the given speedup, with a wide margin; they never sleep to synchronise.
"""
from __future__ import annotations

import math
import subprocess
import sys
import time

import pytest

from link.transport import free_udp_port
from tests.test_agents_support import ROOT

mavsdk = pytest.importorskip("mavsdk")  # a test dependency (pyproject [test]); CI installs it from PyPI

from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.info import Info  # noqa: E402
from mavsdk.plugins.mission import Mission, MissionItem, MissionPlan  # noqa: E402
from mavsdk.plugins.mission_raw import MissionItem as RawItem  # noqa: E402
from mavsdk.plugins.mission_raw import MissionRaw  # noqa: E402
from mavsdk.plugins.offboard import Attitude, Offboard, PositionNedYaw  # noqa: E402
from mavsdk.plugins.param import Param, ParamError  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, Telemetry  # noqa: E402

pytestmark = pytest.mark.network

SPEEDUP = 4.0
HOME = (47.397742, 8.545594, 488.0)
M_PER_DEG = math.radians(1.0) * 6378137.0


class Drone:
    """swarm-sitl -n 1 of one personality and a MAVSDK ground station on a udpin port it sends to."""

    def __init__(self, personality: str, log_path) -> None:
        self.personality = personality
        port = free_udp_port()
        vport = free_udp_port()
        self.mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        assert int(self.mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")) == 0  # SUCCESS
        self.log = open(log_path, "w+")
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "agents.cli", "-n", "1", "--personality", personality, "--bind", "127.0.0.1",
             "--base-port", str(vport), "--gcs", f"127.0.0.1:{port}", "--speedup", str(SPEEDUP), "--quiet"],
            cwd=ROOT, stdout=self.log, stderr=subprocess.STDOUT)
        self.system = self.mavsdk.first_autopilot(15.0)
        self.discovered_s = time.monotonic() - self.t0
        assert self.system is not None, "MAVSDK found no autopilot"
        self.action, self.telemetry, self.param = Action(self.system), Telemetry(self.system), Param(self.system)
        self.info, self.offboard = Info(self.system), Offboard(self.system)
        self.mission, self.mission_raw = Mission(self.system), MissionRaw(self.system)

    @property
    def px4(self) -> bool:
        return self.personality == "px4"

    def wait(self, what: str, cond, sim_s: float):
        """Poll cond() until true; bounded by sim_s of simulated time at SPEEDUP (plus a generous margin)."""
        end = time.monotonic() + 5.0 + 3.0 * sim_s / SPEEDUP
        while True:
            got = cond()
            if got:
                return got
            assert self.proc.poll() is None, f"swarm-sitl exited while waiting for {what}"
            assert time.monotonic() < end, f"timeout waiting for {what}"
            time.sleep(0.02)  # polling MAVSDK's telemetry cache (not a synchronisation: cond() decides)

    def relative_alt(self) -> float:
        return self.telemetry.position().relative_altitude_m

    def ned(self) -> tuple[float, float, float]:
        p = self.telemetry.position()
        return ((p.latitude_deg - HOME[0]) * M_PER_DEG,
                (p.longitude_deg - HOME[1]) * M_PER_DEG * math.cos(math.radians(HOME[0])), -p.relative_altitude_m)

    def close(self) -> int:
        for plugin in (self.action, self.telemetry, self.param, self.info, self.offboard, self.mission,
                       self.mission_raw):
            plugin.destroy()
        self.mavsdk.destroy()
        self.proc.terminate()
        try:
            rc = self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        self.log.close()
        return rc


@pytest.fixture(scope="module", params=["px4", "ardupilot"])
def drone(request, tmp_path_factory):
    d = Drone(request.param, tmp_path_factory.mktemp("mavsdk") / f"swarm-sitl-{request.param}.log")
    try:
        # AUTOPILOT_VERSION (MAVSDK asks every 2 s) comes from the running firmware: past the boot, whose
        # HEARTBEATs MAVSDK discovers at once and during which commands are TEMPORARILY_REJECTED
        d.version = d.wait("AUTOPILOT_VERSION", lambda: _version(d), 10.0)
        t = d.telemetry
        for rate in (t.set_rate_position, t.set_rate_attitude_euler, t.set_rate_attitude_quaternion,
                     t.set_rate_in_air, t.set_rate_landed_state, t.set_rate_battery, t.set_rate_health,
                     t.set_rate_home):
            rate(10.0)  # MAV_CMD_SET_MESSAGE_INTERVAL with MAVSDK's NaN (PX4) / 0 (ArduPilot) padding
        yield d
    finally:
        rc = d.close()
        assert rc == 0, f"swarm-sitl exited {rc}"


def _ensure_landed(d: Drone) -> None:
    if d.telemetry.armed():
        d.action.land()
        d.wait("disarmed after landing", lambda: not d.telemetry.armed(), 40.0)


def _arm(d: Drone) -> None:
    if d.telemetry.flight_mode() == FlightMode.LAND:
        d.action.hold()  # neither firmware arms in LAND (PX4: mode_req_prevent_arming; ArduCopter likewise)
    d.action.arm()


def _take_off(d: Drone, alt_m: float = 3.0) -> None:
    d.action.set_takeoff_altitude(alt_m)  # PX4: MIS_TAKEOFF_ALT; ArduPilot: kept by MAVSDK for NAV_TAKEOFF
    _arm(d)
    d.action.takeoff()
    d.wait("in air", d.telemetry.in_air, 5.0)
    d.wait(f"take-off to {alt_m} m", lambda: abs(d.relative_alt() - alt_m) < 0.25, 10.0)


# ---- discovery, info, telemetry, health, parameters ---------------------------------------------------
@pytest.mark.timeout(60)
def test_discovery_info_telemetry_and_health(drone):
    d = drone
    assert d.discovered_s < 5.0
    version = d.version
    assert (version.flight_sw_major, version.flight_sw_minor) == ((1, 15) if d.px4 else (4, 5))
    h = d.wait("health all ok", lambda: (lambda h: h if h.is_armable and h.is_global_position_ok else None)(
        d.telemetry.health()), 5.0)
    assert h.is_gyrometer_calibration_ok and h.is_accelerometer_calibration_ok and h.is_magnetometer_calibration_ok
    assert h.is_local_position_ok and h.is_home_position_ok
    pos = d.telemetry.position()
    assert abs(pos.latitude_deg - HOME[0]) < 1e-6 and abs(pos.longitude_deg - HOME[1]) < 1e-6
    assert abs(pos.absolute_altitude_m - HOME[2]) < 0.05 and abs(pos.relative_altitude_m) < 0.05
    euler = d.telemetry.attitude_euler()
    q = d.telemetry.attitude_quaternion()
    assert abs(euler.roll_deg) < 0.5 and abs(euler.pitch_deg) < 0.5
    assert abs(math.sqrt(q.w ** 2 + q.x ** 2 + q.y ** 2 + q.z ** 2) - 1.0) < 1e-3 and abs(q.w) > 0.99
    bat = d.telemetry.battery()
    assert 11.5 < bat.voltage_v < 12.7 and bat.remaining_percent > 0.95 * (100.0 if bat.remaining_percent > 1 else 1)
    assert d.telemetry.flight_mode() == (FlightMode.HOLD if d.px4 else FlightMode.STABILIZED)
    assert not d.telemetry.armed() and not d.telemetry.in_air()


def _version(d: Drone):
    try:
        return d.info.get_version()
    except Exception:  # noqa: BLE001 - INFORMATION_NOT_RECEIVED_YET until AUTOPILOT_VERSION arrives
        return None


@pytest.mark.timeout(60)
def test_parameters_get_and_set_with_the_firmwares_types(drone):
    d = drone
    if d.px4:
        assert d.param.get_param_float("MPC_XY_CRUISE") == pytest.approx(5.0)
        assert d.param.get_param_int("COM_DL_LOSS_T") == 10
        d.action.set_return_to_launch_altitude(5.0)  # RTL_RETURN_ALT, a float
        assert d.action.get_return_to_launch_altitude() == pytest.approx(5.0)
        d.param.set_param_int("NAV_DLL_ACT", 0)
        assert d.param.get_param_int("NAV_DLL_ACT") == 0
    else:
        assert d.param.get_param_float("WPNAV_SPEED") == pytest.approx(500.0)
        d.param.set_param_int("RTL_ALT", 500)  # an integer on ArduCopter (AP_Int32)
        assert d.param.get_param_int("RTL_ALT") == 500
        d.param.set_param_int("LAND_SPEED", 60)  # AP_Int16
        assert d.param.get_param_int("LAND_SPEED") == 60
    with pytest.raises(ParamError):
        d.param.set_param_float("RTL_ALT" if not d.px4 else "COM_DL_LOSS_T", 5.5)  # the wrong type is refused


# ---- flying: take-off, hold, goto, return to launch, land with auto-disarm -----------------------------
@pytest.mark.timeout(120)
def test_arm_take_off_hold_goto_return_to_launch_and_land_with_auto_disarm(drone):
    d = drone
    if not d.px4:
        d.param.set_param_int("RTL_ALT", 500)
    else:
        d.action.set_return_to_launch_altitude(5.0)
    _take_off(d, 3.0)
    d.action.hold()
    d.wait("HOLD", lambda: d.telemetry.flight_mode() == FlightMode.HOLD, 2.0)
    # goto: MAV_CMD_DO_REPOSITION (after HOLD on PX4, GUIDED on ArduPilot), AMSL altitude
    north, east = 8.0, -5.0
    lat = HOME[0] + north / M_PER_DEG
    lon = HOME[1] + east / (M_PER_DEG * math.cos(math.radians(HOME[0])))
    d.action.goto_location(lat, lon, HOME[2] + 4.0, 0.0)
    d.wait("at the goto target", lambda: math.dist(d.ned(), (north, east, -4.0)) < 0.3, 10.0)
    d.action.return_to_launch()
    d.wait("RTL", lambda: d.telemetry.flight_mode() == FlightMode.RETURN_TO_LAUNCH, 2.0)
    d.wait("back at home, landed and disarmed", lambda: not d.telemetry.armed(), 40.0)
    n, e, dn = d.ned()
    assert math.hypot(n, e) < 0.6 and abs(dn) < 0.1
    # a second flight ended by land: the vehicle disarms by itself once down
    _take_off(d, 2.0)
    d.action.land()
    d.wait("landing", lambda: d.telemetry.flight_mode() == FlightMode.LAND, 2.0)
    d.wait("auto-disarm after landing", lambda: not d.telemetry.armed(), 20.0)
    assert not d.telemetry.in_air()


# ---- offboard: position, then attitude (one setpoint, then start) -------------------------------------
@pytest.mark.timeout(120)
def test_offboard_position_then_attitude_one_setpoint_then_start(drone):
    d = drone
    _take_off(d, 2.0)
    d.offboard.set_position_ned(PositionNedYaw(3.0, 2.0, -3.0, 0.0))  # one setpoint (LOCAL_NED from home)
    d.offboard.start()
    assert d.offboard.is_active()
    d.wait("offboard position", lambda: math.dist(d.ned(), (3.0, 2.0, -3.0)) < 0.2, 8.0)
    # attitude: a 10 degree roll at hover thrust (PX4: normalised thrust; ArduPilot GUIDED: 0.5 = hold height)
    d.offboard.set_attitude(Attitude(10.0, 0.0, 0.0, 0.5))
    d.wait("10 degrees of roll", lambda: abs(d.telemetry.attitude_euler().roll_deg - 10.0) < 1.0, 3.0)
    d.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.5))
    d.wait("level again", lambda: abs(d.telemetry.attitude_euler().roll_deg) < 1.0, 3.0)
    d.offboard.stop()
    _ensure_landed(d)


# ---- missions: upload, download, a flown 3-waypoint mission ---------------------------------------------
def _latlon_e7(north: float, east: float) -> tuple[int, int]:
    return (int(round((HOME[0] + north / M_PER_DEG) * 1e7)),
            int(round((HOME[1] + east / (M_PER_DEG * math.cos(math.radians(HOME[0])))) * 1e7)))


WAYPOINTS = [(6.0, 0.0, 3.0), (6.0, 6.0, 3.0), (0.0, 6.0, 3.0)]


@pytest.mark.timeout(120)
def test_mission_upload_download_and_a_flown_three_waypoint_mission(drone):
    d = drone
    if d.px4:  # MAVSDK's Mission plugin (PX4 flies from item 0)
        items = [MissionItem(latitude_deg=HOME[0] + n / M_PER_DEG,
                             longitude_deg=HOME[1] + e / (M_PER_DEG * math.cos(math.radians(HOME[0]))),
                             relative_altitude_m=a, speed_m_s=5.0, is_fly_through=True, acceptance_radius_m=1.0,
                             camera_action=MissionItem.CameraAction.NONE,
                             vehicle_action=MissionItem.VehicleAction.NONE)
                 for n, e, a in WAYPOINTS]
        d.mission.upload_mission(MissionPlan(items))
        back = d.mission.download_mission().mission_items
        assert [(round(i.latitude_deg, 7), round(i.longitude_deg, 7), i.relative_altitude_m) for i in back] == [
            (round(i.latitude_deg, 7), round(i.longitude_deg, 7), i.relative_altitude_m) for i in items]
        _arm(d)
        d.mission.start_mission()  # PX4 takes off to the first waypoint's height, then flies the mission
        d.wait("mission finished", d.mission.is_mission_finished, 60.0)
        assert math.dist(d.ned(), (0.0, 6.0, -3.0)) < 1.5  # within the acceptance radius, still moving
        d.wait("holding at the last waypoint", lambda: math.dist(d.ned(), (0.0, 6.0, -3.0)) < 0.2, 4.0)
        d.action.land()
    else:  # MissionRaw, as ArduPilot's users do: item 0 is home, then take-off, waypoints, land
        rel = 6  # MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        raw = [RawItem(0, 0, 16, 0, 1, 0, 0, 0, 0, *_latlon_e7(0, 0), 0.0, 0),
               RawItem(1, rel, 22, 1, 1, 0, 0, 0, float("nan"), 0, 0, 3.0, 0)]
        raw += [RawItem(2 + k, rel, 16, 0, 1, 0, 1.0, 0, float("nan"), *_latlon_e7(n, e), a, 0)
                for k, (n, e, a) in enumerate(WAYPOINTS)]
        raw += [RawItem(5, rel, 21, 0, 1, 0, 0, 0, float("nan"), 0, 0, 0.0, 0)]
        d.mission_raw.upload_mission(raw)
        back = d.mission_raw.download_mission()
        assert [(i.seq, i.command, i.x, i.y, i.z) for i in back[1:]] == [(i.seq, i.command, i.x, i.y, i.z)
                                                                         for i in raw[1:]]
        assert back[0].command == 16 and back[0].x == raw[0].x  # home
        _arm(d)  # not in AUTO: ArduCopter does not arm in AUTO
        d.mission_raw.start_mission()  # AUTO: the take-off item, the waypoints, land and disarm
        d.wait("AUTO", lambda: d.telemetry.flight_mode() == FlightMode.MISSION, 2.0)
        d.wait("in air", d.telemetry.in_air, 5.0)
        d.wait("mission flown, landed and disarmed", lambda: not d.telemetry.armed(), 60.0)
        n, e, dn = d.ned()
        assert math.hypot(n - 0.0, e - 6.0) < 0.3 and abs(dn) < 0.1
    _ensure_landed(d)
