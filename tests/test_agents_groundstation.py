"""What real ground stations (MAVSDK, QGroundControl, MAVProxy) rely on, in memory (no sockets, no clocks):
NaN command parameters, PX4's OFFBOARD entry, SYS_STATUS pre-arm bits, parameter types, boot heartbeats,
DO_REPOSITION and the mission protocol (issue 8)."""
from __future__ import annotations

import math
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents import decode as D
from agents import encode as E
from agents import personality as P
from agents.boot import BootResponder
from agents.mission import check_item
from link.transport import MemoryNetwork
from model import modes as M
from tests.test_agents_unit import Harness

NAN = float("nan")
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
T = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_INT16, \
    mavlink.MAV_PARAM_TYPE_INT32
REAL32, INT8, INT16, INT32 = T


def nan_command(h: Harness, sysid: int, cmd: int, **given) -> int:
    """A COMMAND_LONG as MAVSDK sends it towards PX4: every parameter not given is NaN."""
    p = [NAN] * 7
    for k, v in given.items():
        p[int(k[1:]) - 1] = v
    return h.command(sysid, cmd, *p)


# ---- 1. NaN parameters: refused only where the command reads them ---------------------------------------
@pytest.mark.timeout(30)
def test_nan_in_unused_command_parameters_is_accepted_as_px4_and_ardupilot_do():
    h = Harness(n=2, personalities=(P.PX4, P.ARDUPILOT))
    px4, ap = 1, 2
    cmd = mavlink
    assert nan_command(h, px4, cmd.MAV_CMD_SET_MESSAGE_INTERVAL, p1=cmd.MAVLINK_MSG_ID_SYS_STATUS, p2=2e5) == ACCEPTED
    assert nan_command(h, px4, cmd.MAV_CMD_REQUEST_MESSAGE, p1=cmd.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == ACCEPTED
    assert nan_command(h, px4, cmd.MAV_CMD_COMPONENT_ARM_DISARM, p1=1.0) == ACCEPTED
    assert h.vehicle(px4).armed
    assert nan_command(h, px4, cmd.MAV_CMD_NAV_TAKEOFF) == ACCEPTED  # NaN altitude: MIS_TAKEOFF_ALT
    h.step(2.5)
    assert h.z(px4) < -1.5
    # hold (DO_SET_MODE base, main, sub: the rest NaN), land (NaN yaw), return to launch
    assert nan_command(h, px4, cmd.MAV_CMD_DO_SET_MODE, p1=29, p2=4, p3=3) == ACCEPTED
    assert h.vehicle(px4).mode == "HOLD"
    assert nan_command(h, px4, cmd.MAV_CMD_NAV_RETURN_TO_LAUNCH) == ACCEPTED
    assert h.vehicle(px4).mode == "RTL"
    assert nan_command(h, px4, cmd.MAV_CMD_NAV_LAND) == ACCEPTED
    assert h.vehicle(px4).mode == "LAND"
    # ArduPilot: MAVSDK sends 0 for unused parameters but NaN for LAND's yaw
    assert h.command(ap, cmd.MAV_CMD_DO_SET_MODE, 1, 4) == ACCEPTED
    assert h.command(ap, cmd.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert h.command(ap, cmd.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0) == ACCEPTED
    h.step(2.0)
    assert h.command(ap, cmd.MAV_CMD_NAV_LAND, 0, 0, 0, NAN, 0, 0, 0) == ACCEPTED
    assert h.vehicle(ap).mode == "LAND"


@pytest.mark.timeout(30)
def test_nan_where_the_command_needs_the_value_is_refused_per_firmware():
    h = Harness(n=2, personalities=(P.PX4, P.ARDUPILOT))
    px4, ap = 1, 2
    refused = h.vehicle(px4).endpoint.counters.refused.total
    assert nan_command(h, px4, mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == mavlink.MAV_RESULT_DENIED
    assert h.command(ap, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, NAN) == mavlink.MAV_RESULT_UNSUPPORTED
    assert nan_command(h, px4, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, p2=1e5) == mavlink.MAV_RESULT_DENIED
    assert nan_command(h, px4, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                       p1=mavlink.MAVLINK_MSG_ID_ATTITUDE) == mavlink.MAV_RESULT_DENIED
    assert nan_command(h, px4, mavlink.MAV_CMD_REQUEST_MESSAGE) == mavlink.MAV_RESULT_DENIED
    assert nan_command(h, px4, mavlink.MAV_CMD_DO_SET_MODE, p1=29) == mavlink.MAV_RESULT_DENIED
    # ArduCopter's takeoff needs its altitude; PX4 takes MIS_TAKEOFF_ALT for NaN
    h.command(ap, mavlink.MAV_CMD_DO_SET_MODE, 1, 4)
    h.command(ap, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert h.command(ap, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, NAN) == mavlink.MAV_RESULT_FAILED
    assert not h.vehicle(px4).armed and h.vehicle(px4).mode == "HOLD"
    assert h.vehicle(px4).endpoint.counters.refused.total - refused == 5
    assert h.swarm.handler_errors == 0


# ---- 2. PX4 OFFBOARD entry --------------------------------------------------------------------------------
def _position_sp(h: Harness, z: float):
    h.send(h.enc.set_position_target_local_ned_encode(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                      0, 0, z, 0, 0, 0, 0, 0, 0, 0, 0))


@pytest.mark.timeout(30)
def test_px4_offboard_starts_after_one_setpoint_newer_than_com_of_loss_t_as_px4s_code():
    h = Harness(personalities=(P.PX4,))
    px4_offboard = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, M.PX4_MAIN_OFFBOARD, 0)
    assert h.command(1, mavlink.MAV_CMD_DO_SET_MODE, *px4_offboard) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    _position_sp(h, -1.0)  # one setpoint, then start (MAVSDK's offboard pattern)
    h.step(0.02)
    assert h.command(1, mavlink.MAV_CMD_DO_SET_MODE, *px4_offboard) == ACCEPTED
    assert h.command(1, mavlink.MAV_CMD_DO_SET_MODE, 29, 4, 3) == ACCEPTED  # back to HOLD
    h.step(1.1)  # the setpoint is now older than COM_OF_LOSS_T (1 s)
    assert h.command(1, mavlink.MAV_CMD_DO_SET_MODE, *px4_offboard) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED


@pytest.mark.timeout(30)
def test_px4_offboard_strict_rule_is_a_parameter_and_off_by_default():
    assert dict((s.name, s.default) for s in P.PX4.params)["QS_OF_STRICT"] == 0
    h = Harness(personalities=(P.PX4,), param_overrides={"QS_OF_STRICT": 1})
    px4_offboard = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, M.PX4_MAIN_OFFBOARD, 0)
    k = [0]

    def every():  # 10 Hz of simulated time
        k[0] += 1
        if k[0] % 20 == 0:
            _position_sp(h, -1.0)

    h.step(0.5, every=every)
    assert h.command(1, mavlink.MAV_CMD_DO_SET_MODE, *px4_offboard) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    h.step(0.7, every=every)
    assert h.command(1, mavlink.MAV_CMD_DO_SET_MODE, *px4_offboard) == ACCEPTED


# ---- 6. SYS_STATUS: pre-arm check and sensors -----------------------------------------------------------
def _sys_status(h: Harness, sysid: int):
    h.command(sysid, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_SYS_STATUS)
    h.step(0.02)
    got = [m for m in h.msgs if m.get_type() == "SYS_STATUS" and m.get_srcSystem() == sysid]
    assert got
    return got[-1]


@pytest.mark.timeout(30)
def test_sys_status_reports_prearm_check_present_enabled_and_healthy_as_arming_would_go():
    h = Harness(n=2, personalities=(P.ARDUPILOT, P.PX4))
    pre = mavlink.MAV_SYS_STATUS_PREARM_CHECK
    imu = mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL \
        | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    for sysid in (1, 2):
        s = _sys_status(h, sysid)  # the very first SYS_STATUS: every sensor healthy, armable
        for field in (s.onboard_control_sensors_present, s.onboard_control_sensors_enabled,
                      s.onboard_control_sensors_health):
            assert field & pre and field & imu == imu
    # a mode that does not allow arming: the pre-arm check is unhealthy (PX4 in RTL, disarmed)
    assert h.command(2, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == ACCEPTED
    s = _sys_status(h, 2)
    assert s.onboard_control_sensors_present & pre and not s.onboard_control_sensors_health & pre
    assert h.command(2, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) != ACCEPTED
    h.command(2, mavlink.MAV_CMD_DO_SET_MODE, 29, 4, 3)
    assert _sys_status(h, 2).onboard_control_sensors_health & pre
    assert h.command(2, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED


# ---- 7. parameter types -----------------------------------------------------------------------------------
ARDUCOPTER_TYPES = {
    # ArduCopter 4.5 (Parameters.h, AP_Arming, AP_BattMonitor, AC_WPNav, AP_Motors, RC_Channels, GCS_MAVLink)
    "MOT_THST_HOVER": REAL32, "SYSID_THISMAV": INT16, "MAV_GCS_SYSID": INT16, "ARMING_CHECK": INT32,
    "GUID_TIMEOUT": REAL32, "GUID_OPTIONS": INT32, "WPNAV_SPEED": REAL32, "WPNAV_SPEED_UP": REAL32,
    "WPNAV_SPEED_DN": REAL32, "LAND_SPEED": INT16, "RTL_ALT": INT32, "ANGLE_MAX": INT16, "RC_OVERRIDE_TIME": REAL32,
    "PILOT_Y_RATE": REAL32, "DISARM_DELAY": INT8, "FS_GCS_ENABLE": INT8, "FS_GCS_TIMEOUT": REAL32,
    "SR0_EXT_STAT": INT16, "SR0_POSITION": INT16, "SR0_RC_CHAN": INT16, "SR0_EXTRA1": INT16, "SR0_EXTRA2": INT16,
    "SR0_EXTRA3": INT16, "BATT_CAPACITY": INT32,
}
PX4_TYPES = {
    # PX4 1.15 module.yaml / *_params.c: PX4 has INT32 and FLOAT only
    "MPC_THR_HOVER": REAL32, "MAV_SYS_ID": INT32, "COM_OF_LOSS_T": REAL32, "COM_OBL_RC_ACT": INT32,
    "COM_DISARM_LAND": REAL32, "COM_DISARM_PRFLT": REAL32, "NAV_DLL_ACT": INT32, "COM_DL_LOSS_T": INT32,
    "MIS_TAKEOFF_ALT": REAL32, "MPC_XY_CRUISE": REAL32, "MPC_Z_VEL_MAX_UP": REAL32, "MPC_Z_VEL_MAX_DN": REAL32,
    "MPC_LAND_SPEED": REAL32, "RTL_RETURN_ALT": REAL32, "BAT1_CAPACITY": REAL32,
}
OURS_TYPES = {  # QuadSwarm's own (no firmware counterpart): QS_*
    "QS_HOME_LAT": REAL32, "QS_HOME_LON": REAL32, "QS_HOME_ALT": REAL32, "QS_STREAM_HZ": REAL32,
    "QS_OFL_LAND_T": REAL32, "QS_OF_STRICT": INT32, "QS_LQR_Q_ATT": REAL32, "QS_LQR_Q_ATT_YAW": REAL32,
    "QS_LQR_Q_RATE": REAL32, "QS_LQR_Q_RATE_YW": REAL32, "QS_LQR_R": REAL32,
}


@pytest.mark.timeout(30)
@pytest.mark.parametrize("pers,firmware", [(P.ARDUPILOT, ARDUCOPTER_TYPES), (P.PX4, PX4_TYPES)],
                         ids=["ardupilot", "px4"])
def test_every_advertised_parameter_has_the_imitated_firmwares_type(pers, firmware):
    h = Harness(personalities=(pers,))
    h.send(h.enc.param_request_list_encode(1, 1))
    h.step(0.05)
    got = {m.param_id: m for m in h.msgs if m.get_type() == "PARAM_VALUE"}
    want = dict(firmware)
    want.update({k: v for k, v in OURS_TYPES.items() if k in got})
    if pers is P.PX4:
        want["MAV_GCS_SYSID"] = INT32  # ours on PX4 (the GCS-failsafe sysid filter)
    assert {k: m.param_type for k, m in got.items()} == want
    for name, m in got.items():  # the value decodes per the firmware's encoding
        if m.param_type == REAL32 or not pers.param_bytewise:
            value = m.param_value
        else:
            value = struct.unpack("<i", struct.pack("<f", m.param_value))[0]
        assert value == pytest.approx(h.vehicle().params[name], rel=1e-6), name


@pytest.mark.timeout(30)
def test_integer_parameters_set_as_mavsdk_does_and_refuse_fractions():
    h = Harness()
    h.send(h.enc.param_set_encode(1, 1, b"RTL_ALT", 2500.0, INT32))  # ArduPilot: C-cast into the float
    h.send(h.enc.param_set_encode(1, 1, b"LAND_SPEED", 60.0, INT16))
    h.send(h.enc.param_set_encode(1, 1, b"LAND_SPEED", 60.5, INT16))  # not an integer: refused, old value echoed
    h.step(0.02)
    echoes = [(m.param_id, m.param_value, m.param_type) for m in h.msgs if m.get_type() == "PARAM_VALUE"]
    assert echoes == [("RTL_ALT", 2500.0, INT32), ("LAND_SPEED", 60.0, INT16), ("LAND_SPEED", 60.0, INT16)]


# ---- 4. boot: heartbeats at 1 Hz and commands answered ---------------------------------------------------
@pytest.mark.timeout(10)
def test_boot_responder_heartbeats_and_rejects_commands_and_hands_over_the_rest():
    net = MemoryNetwork()
    gcs, client = net.endpoint(("gcs", 1)), net.endpoint(("client", 2))
    veh = [net.endpoint(("v", 0)), net.endpoint(("v", 1))]
    now = [0.0]
    boot = BootResponder(veh, [mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_AUTOPILOT_PX4], [0, 4 << 16 | 3 << 24],
                         [1, 2], ("gcs", 1), clock=lambda: now[0])
    enc = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    parser = mavlink.MAVLink(None)
    boot.beat()
    hbs = [m for d, _ in gcs.receive() for m in parser.parse_buffer(d) or ()]
    assert [(m.get_srcSystem(), m.system_status) for m in hbs] == [(1, mavlink.MAV_STATE_BOOT),
                                                                   (2, mavlink.MAV_STATE_BOOT)]
    client.send(enc.command_long_encode(2, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, *[NAN] * 6).pack(enc),
                ("v", 1))
    client.send(enc.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, *[0] * 6).pack(enc),
                ("v", 1))  # for vehicle 1, sent to vehicle 2's socket: not answered
    client.send(enc.param_request_list_encode(2, 1).pack(enc), ("v", 1))
    boot.poll()
    acks = [m for d, _ in client.receive() for m in parser.parse_buffer(d) or ()]
    assert [(m.get_srcSystem(), m.command, m.result) for m in acks] == [
        (2, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)]
    assert [m.get_type() for m, _ in boot.held[1]] == ["COMMAND_LONG", "PARAM_REQUEST_LIST"]
    boot.beat()  # the client now hears the HEARTBEATs too
    assert len([m for d, _ in client.receive() for m in parser.parse_buffer(d) or ()]) == 1
    assert list(boot.peers[1]) == [("client", 2)] and boot.rejected_commands == 1


# ---- 3. the mission protocol ------------------------------------------------------------------------------
@pytest.mark.timeout(30)
def test_a_raising_handler_is_counted_logged_once_and_announced(monkeypatch):
    lines: list[str] = []
    h = Harness()
    h.swarm._log = lines.append
    from agents import decode as D
    from agents import vehicle as V

    def boom(self, msg):
        raise RuntimeError("broken")

    monkeypatch.setitem(V._HANDLERS, D.ParamRequestList, boom)
    for _ in range(3):
        h.send(h.enc.param_request_list_encode(1, 1))
        h.step(0.01)
    assert h.swarm.handler_errors == 3 and h.vehicle().endpoint.counters.handler_errors == 3
    assert len(lines) == 1 and "PARAM_REQUEST_LIST: RuntimeError: broken" in lines[0]
    texts = [m.text for m in h.msgs if m.get_type() == "STATUSTEXT"]
    assert texts.count("Internal error: PARAM_REQUEST_LIST RuntimeError") == 1
    assert math.isfinite(h.z())


LAT0, LON0, ALT0 = 47.397742, 8.545594, 488.0
M_PER_DEG_LAT = math.radians(1.0) * 6378137.0


def _latlon(north_m: float, east_m: float) -> tuple[int, int]:
    lat = LAT0 + north_m / M_PER_DEG_LAT
    lon = LON0 + east_m / (M_PER_DEG_LAT * math.cos(math.radians(LAT0)))
    return int(round(lat * 1e7)), int(round(lon * 1e7))


def _item(h, seq, cmd, north=0.0, east=0.0, alt=0.0, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, p1=0.0,
          here=False, sysid=1):
    x, y = (0, 0) if here else _latlon(north, east)
    return h.enc.mission_item_int_encode(sysid, 1, seq, frame, cmd, 0, 1, p1, 0, 0, NAN, x, y, alt)


def _upload(h: Harness, items, sysid=1, drop_first_request=False) -> int:
    """The ground station's side of an upload, driven by the vehicle's MISSION_REQUEST_INTs -> the ACK code."""
    h.msgs.clear()
    h.send(h.enc.mission_count_encode(sysid, 1, len(items), 0), sysid)
    dropped = not drop_first_request
    for _ in range(400):
        h.step(0.01)
        msgs, h.msgs[:] = list(h.msgs), []
        for m in msgs:
            if m.get_type() == "MISSION_ACK":
                return m.type
            if m.get_type() == "MISSION_REQUEST_INT":
                if not dropped:
                    dropped = True  # lost on the way: the vehicle asks again
                    continue
                h.send(items[m.seq], sysid)
    raise AssertionError("no MISSION_ACK")


def _download(h: Harness, sysid=1) -> list:
    h.msgs.clear()
    h.send(h.enc.mission_request_list_encode(sysid, 1, 0), sysid)
    h.step(0.02)
    count = [m for m in h.msgs if m.get_type() == "MISSION_COUNT"][-1].count
    got = []
    for seq in range(count):
        h.msgs.clear()
        h.send(h.enc.mission_request_int_encode(sysid, 1, seq, 0), sysid)
        h.step(0.01)
        got.append([m for m in h.msgs if m.get_type() == "MISSION_ITEM_INT"][-1])
    h.send(h.enc.mission_ack_encode(sysid, 1, 0, 0), sysid)
    return got


@pytest.mark.timeout(10)
def test_a_mission_item_is_stored_in_degrees_and_goes_back_to_the_wire_unchanged():
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    wp, rel = mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    for x, y in ((900_000_000, -1_800_000_000), (-900_000_000, 1_800_000_000), (473_977_419, 85_455_939), (1, -1)):
        it = D.mission_item(mav.mission_item_int_encode(1, 1, 3, rel, wp, 0, 1, 0, 0, 0, NAN, x, y, 10.0))
        assert it.lat_deg == x * 1e-7 and it.has_position and check_item(it) == mavlink.MAV_MISSION_ACCEPTED
        back = E.mission_item(255, 190, 3, it, False, True, 0)
        assert (back.x, back.y, back.seq, back.current) == (x, y, 3, 0)
    for x, y in ((900_000_001, 0), (-900_000_001, 0), (0, 1_800_000_001), (0, -1_800_000_001)):
        it = D.mission_item(mav.mission_item_int_encode(1, 1, 3, rel, wp, 0, 1, 0, 0, 0, NAN, x, y, 10.0))
        assert check_item(it) == mavlink.MAV_MISSION_INVALID_PARAM5_X, (x, y)
    # MISSION_ITEM (float degrees): stored at the wire's 1e-7 degree; a non-finite coordinate as 0 ("here")
    it = D.mission_item(mav.mission_item_encode(1, 1, 2, 3, wp, 0, 1, 0, 0, 0, NAN, 47.39774191, 8.54559394, 5.0))
    assert (it.lat_deg, it.lon_deg) == (473_977_419 * 1e-7, 85_455_939 * 1e-7)
    assert E.mission_item(255, 190, 2, it, True, False, 0).x == it.lat_deg
    assert not D.mission_item(mav.mission_item_encode(1, 1, 2, 3, wp, 0, 1, 0, 0, 0, NAN, NAN, NAN, 5.0)).has_position


@pytest.mark.timeout(30)
def test_mission_upload_download_clear_set_current_and_ack_codes_per_personality():
    h = Harness(n=2, personalities=(P.ARDUPILOT, P.PX4))
    wp = mavlink.MAV_CMD_NAV_WAYPOINT
    for sysid in (1, 2):
        items = [_item(h, 0, mavlink.MAV_CMD_NAV_TAKEOFF, alt=3.0, here=True, sysid=sysid),
                 _item(h, 1, wp, 5.0, 0.0, 3.0, sysid=sysid), _item(h, 2, wp, 5.0, 5.0, 3.0, sysid=sysid),
                 _item(h, 3, mavlink.MAV_CMD_NAV_LAND, here=True, sysid=sysid)]
        assert _upload(h, items, sysid, drop_first_request=True) == mavlink.MAV_MISSION_ACCEPTED
        got = _download(h, sysid)
        k = 1 if sysid == 1 else 0
        assert [(m.seq, m.command, m.x, m.y, m.z) for m in got[k:]] == [
            (it.seq, it.command, it.x, it.y, it.z) for it in items[k:]]
        if sysid == 1:  # ArduPilot: item 0 is home (the uploaded one is its placeholder), the mission starts at 1
            home = got[0]
            assert (home.x, home.y, home.z, home.frame) == (_latlon(0, 0) + (ALT0, mavlink.MAV_FRAME_GLOBAL))
            assert [m.current for m in got] == [0, 1, 0, 0]
        else:
            assert [m.current for m in got] == [1, 0, 0, 0]
        h.msgs.clear()
        h.send(h.enc.mission_set_current_encode(sysid, 1, 2), sysid)
        h.step(0.02)
        cur = [m for m in h.msgs if m.get_type() == "MISSION_CURRENT" and m.get_srcSystem() == sysid][-1]
        assert cur.seq == 2 and cur.total == (3 if sysid == 1 else 4)
        assert cur.mission_state == mavlink.MISSION_STATE_PAUSED
        h.msgs.clear()
        h.send(h.enc.mission_clear_all_encode(sysid, 1, 0), sysid)
        h.step(0.02)
        assert [m.type for m in h.msgs if m.get_type() == "MISSION_ACK"] == [mavlink.MAV_MISSION_ACCEPTED]
        assert len(_download(h, sysid)) == (1 if sysid == 1 else 0)
    # refusals: an unknown command, a local frame, a NaN altitude, too many items, a fence, a stray item
    assert _upload(h, [_item(h, 0, wp, 1, 1, 2, sysid=2), _item(h, 1, 31000, sysid=2)], 2) \
        == mavlink.MAV_MISSION_UNSUPPORTED
    assert _upload(h, [_item(h, 0, wp, 1, 1, 2, frame=mavlink.MAV_FRAME_LOCAL_NED, sysid=2)], 2) \
        == mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    assert _upload(h, [_item(h, 0, wp, 1, 1, NAN, sysid=2)], 2) == mavlink.MAV_MISSION_INVALID_PARAM7
    for msg, code in ((h.enc.mission_count_encode(2, 1, 60000, 0), mavlink.MAV_MISSION_NO_SPACE),
                      (h.enc.mission_count_encode(2, 1, 3, mavlink.MAV_MISSION_TYPE_FENCE),
                       mavlink.MAV_MISSION_UNSUPPORTED),
                      (_item(h, 0, wp, 1, 1, 2, sysid=2), mavlink.MAV_MISSION_ERROR)):
        h.msgs.clear()
        h.send(msg, 2)
        h.step(0.02)
        assert [m.type for m in h.msgs if m.get_type() == "MISSION_ACK"] == [code]
    h.msgs.clear()
    h.send(h.enc.mission_request_int_encode(2, 1, 5, 0), 2)
    h.step(0.02)
    assert [m.type for m in h.msgs if m.get_type() == "MISSION_ACK"] == [mavlink.MAV_MISSION_INVALID_SEQUENCE]
    assert h.swarm.handler_errors == 0


def _fly(h: Harness, seconds: float, sysid=1, track=None):
    reached, states = [], []
    for _ in range(int(seconds / 0.05)):
        h.step(0.05, every=None if track is None else lambda: track.append(
            tuple(h.swarm.fleet.state.pos_ned_m[sysid - 1])))
        for m in h.msgs:
            if m.get_srcSystem() != sysid:
                continue
            if m.get_type() == "MISSION_ITEM_REACHED":
                reached.append((m.seq, h.swarm.t_s, tuple(h.swarm.fleet.state.pos_ned_m[sysid - 1])))
            elif m.get_type() == "MISSION_CURRENT":
                states.append(m.mission_state)
        h.msgs.clear()
        if not h.vehicle(sysid).armed:
            break
    return reached, states


@pytest.mark.timeout(60)
@pytest.mark.parametrize("pers", [P.ARDUPILOT, P.PX4], ids=["ardupilot", "px4"])
def test_a_three_waypoint_mission_is_flown_in_auto_or_mission_mode_then_landed_and_disarmed(pers):
    h = Harness(personalities=(pers,))
    wp = mavlink.MAV_CMD_NAV_WAYPOINT
    pts = [(6.0, 0.0, 3.0), (6.0, 6.0, 4.0), (0.0, 6.0, 3.0)]
    items = ([_item(h, 0, mavlink.MAV_CMD_NAV_WAYPOINT, here=True)] if pers is P.ARDUPILOT else [])  # home slot
    items += [_item(h, len(items), mavlink.MAV_CMD_NAV_TAKEOFF, alt=3.0, here=True)]
    items += [_item(h, len(items) + k, wp, n, e, a, p1=0.5 if k == 1 else 0.0) for k, (n, e, a) in enumerate(pts)]
    items += [_item(h, len(items), mavlink.MAV_CMD_NAV_LAND, 0.0, 6.0, 0.0)]
    assert _upload(h, items) == mavlink.MAV_MISSION_ACCEPTED
    first = 1 if pers is P.ARDUPILOT else 0
    auto = ("AUTO", (1, 3)) if pers is P.ARDUPILOT else ("MISSION", (29, M.PX4_MAIN_AUTO, M.PX4_SUB_AUTO_MISSION))
    if pers is P.ARDUPILOT:  # ArduCopter cannot arm in AUTO: arm in GUIDED, then AUTO starts with the take-off
        assert h.command(1, mavlink.MAV_CMD_DO_SET_MODE, 1, 4) == ACCEPTED
        assert h.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
        assert h.command(1, mavlink.MAV_CMD_DO_SET_MODE, *auto[1]) == ACCEPTED
    else:  # PX4 arms in MISSION
        assert h.command(1, mavlink.MAV_CMD_DO_SET_MODE, *auto[1]) == ACCEPTED
        assert h.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert h.vehicle().mode == auto[0]
    track: list = []
    reached, states = _fly(h, 45.0, track=track)
    assert [r[0] for r in reached] == list(range(first, first + 5))  # take-off, 3 waypoints, land
    for n, e, a in pts:  # each passed within the acceptance radius
        assert min(math.dist(p, (n, e, -a)) for p in track) < 1.0, (n, e, a)
    t_hold = reached[2][1] - reached[1][1]
    assert t_hold > 0.5  # the hold time of the second waypoint (param1)
    land = reached[4][2]
    assert math.hypot(land[0] - 0.0, land[1] - 6.0) < 0.3 and abs(land[2]) < 0.1
    assert not h.vehicle().armed  # landed and disarmed (ArduPilot at once, PX4 after COM_DISARM_LAND)
    assert states[-1] == mavlink.MISSION_STATE_COMPLETE
    assert mavlink.MISSION_STATE_ACTIVE in states


@pytest.mark.timeout(30)
def test_ardupilot_auto_refuses_without_a_takeoff_on_the_ground_and_arming_in_auto():
    h = Harness()
    assert h.command(1, mavlink.MAV_CMD_DO_SET_MODE, 1, 3) == mavlink.MAV_RESULT_FAILED  # no mission
    items = [_item(h, 0, mavlink.MAV_CMD_NAV_WAYPOINT, here=True), _item(h, 1, mavlink.MAV_CMD_NAV_WAYPOINT, 3, 0, 3)]
    assert _upload(h, items) == mavlink.MAV_MISSION_ACCEPTED
    assert h.command(1, mavlink.MAV_CMD_DO_SET_MODE, 1, 3) == ACCEPTED  # disarmed: AUTO may be entered
    assert h.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_FAILED  # not in AUTO
    h.command(1, mavlink.MAV_CMD_DO_SET_MODE, 1, 4)
    assert h.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    h.msgs.clear()
    assert h.command(1, mavlink.MAV_CMD_DO_SET_MODE, 1, 3) == mavlink.MAV_RESULT_FAILED
    assert any("Missing Takeoff Cmd" in m.text for m in h.msgs if m.get_type() == "STATUSTEXT")


@pytest.mark.timeout(60)
def test_mission_return_to_launch_item_per_personality():
    """ArduCopter runs a mission's RTL inside AUTO (and lands, disarms); PX4 hands over to AUTO.RTL."""
    h = Harness(n=2, personalities=(P.ARDUPILOT, P.PX4), param_overrides={"RTL_ALT": 300, "RTL_RETURN_ALT": 3.0})
    for sysid, pers in ((1, P.ARDUPILOT), (2, P.PX4)):
        items = [_item(h, 0, mavlink.MAV_CMD_NAV_WAYPOINT, here=True)] if pers is P.ARDUPILOT else []
        items += [_item(h, len(items), mavlink.MAV_CMD_NAV_TAKEOFF, alt=2.0, here=True, sysid=sysid),
                  _item(h, len(items) + 1, mavlink.MAV_CMD_NAV_WAYPOINT, 4.0, 3.0, 2.0, sysid=sysid),
                  _item(h, len(items) + 2, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, sysid=sysid)]
        assert _upload(h, items, sysid) == mavlink.MAV_MISSION_ACCEPTED
    h.command(1, mavlink.MAV_CMD_DO_SET_MODE, 1, 4)
    h.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert h.command(1, mavlink.MAV_CMD_MISSION_START) == ACCEPTED
    assert h.command(2, mavlink.MAV_CMD_DO_SET_MODE, 29, M.PX4_MAIN_AUTO, M.PX4_SUB_AUTO_MISSION) == ACCEPTED
    h.command(2, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    modes = set()
    for _ in range(40 * 20):
        h.step(0.05)
        modes.add(h.vehicle(2).mode)
        if not h.vehicle(1).armed and not h.vehicle(2).armed:
            break
    assert not h.vehicle(1).armed and not h.vehicle(2).armed
    assert h.vehicle(1).mode == "AUTO" and "RTL" in modes
    homes = h.swarm.home_ned_m
    for i in (0, 1):
        pos = h.swarm.fleet.state.pos_ned_m[i]
        assert math.hypot(*(pos[:2] - homes[i][:2])) < 0.6 and abs(pos[2] - homes[i][2]) < 0.1


# ---- 5. DO_REPOSITION (MAVSDK's goto_location) ----------------------------------------------------------
@pytest.mark.timeout(60)
def test_do_reposition_flies_there_in_guided_on_ardupilot_and_in_hold_on_px4():
    h = Harness(n=2, personalities=(P.ARDUPILOT, P.PX4))
    h.command(1, mavlink.MAV_CMD_DO_SET_MODE, 1, 4)
    h.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    h.command(1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0)
    h.command(2, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    h.command(2, mavlink.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7)
    h.step(4.0)
    homes = h.swarm.home_ned_m
    acks = {}
    for sysid in (1, 2):
        north, east = homes[sysid - 1][0] + 5.0, homes[sysid - 1][1] - 4.0
        x, y = _latlon(north, east)
        alt_amsl = ALT0 + 4.0  # MAVSDK: MAV_FRAME_GLOBAL_INT, AMSL; param2 CHANGE_MODE; param4 yaw (rad)
        h.msgs.clear()
        h.send(h.enc.command_int_encode(sysid, 1, mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_CMD_DO_REPOSITION, 0, 0,
                                        NAN if sysid == 2 else 0.0, 1.0, NAN, math.radians(90.0), x, y, alt_amsl),
               sysid)
        h.step(0.01)
        acks[sysid] = [m.result for m in h.msgs if m.get_type() == "COMMAND_ACK"]
    assert acks == {1: [ACCEPTED], 2: [ACCEPTED]}
    assert (h.vehicle(1).mode, h.vehicle(2).mode) == ("GUIDED", "HOLD")
    h.step(8.0)
    for i in (0, 1):
        pos = h.swarm.fleet.state.pos_ned_m[i]
        assert math.dist(pos, (homes[i][0] + 5.0, homes[i][1] - 4.0, -4.0)) < 0.2
    yaw_px4 = float(h.swarm.demand.yaw_rad[1])
    assert yaw_px4 == pytest.approx(math.radians(90.0), abs=1e-6)  # PX4 turns to param4; ArduCopter ignores it
    # a latitude out of range: DENIED
    h.msgs.clear()
    h.send(h.enc.command_int_encode(2, 1, mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_CMD_DO_REPOSITION, 0, 0,
                                    NAN, 1.0, NAN, NAN, 910_000_000, y, alt_amsl), 2)
    h.step(0.01)
    assert [m.result for m in h.msgs if m.get_type() == "COMMAND_ACK"] == [mavlink.MAV_RESULT_DENIED]
    # ArduCopter outside GUIDED without the change-mode flag: DENIED; PX4 without it: UNSUPPORTED
    h.command(1, mavlink.MAV_CMD_DO_SET_MODE, 1, 5)
    for sysid, want in ((1, mavlink.MAV_RESULT_DENIED), (2, mavlink.MAV_RESULT_UNSUPPORTED)):
        h.msgs.clear()
        h.send(h.enc.command_int_encode(sysid, 1, mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_CMD_DO_REPOSITION, 0, 0,
                                        0, 0, 0, NAN, x, y, alt_amsl), sysid)
        h.step(0.01)
        assert [m.result for m in h.msgs if m.get_type() == "COMMAND_ACK"] == [want]
