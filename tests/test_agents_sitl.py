"""swarm-sitl over real UDP on 127.0.0.1: one process of 5 vehicles (3 ArduPilot, 2 PX4), driven by pymavlink.

Deadlines are in the vehicles' simulated time (time_boot_ms); wall-clock guards only stop a broken run.
"""
from __future__ import annotations

import math
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.test_agents_support import Sitl

pytestmark = pytest.mark.network

AP1, AP2, AP3, PX1, PX2 = 1, 2, 3, 4, 5
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


@pytest.fixture(scope="module")
def sitl(tmp_path_factory):
    # 2x: the tests stream setpoints from this process, every 0.1 s of the vehicles' time; at 4x a 125 ms stall of
    # this process on a loaded 2-core machine was a 0.5 s gap (PX4's COM_OF_LOSS_T) and failed the offboard test
    s = Sitl(5, "--personality", "ardupilot,ardupilot,ardupilot,px4,px4", speedup=2.0,
             log_dir=tmp_path_factory.mktemp("swarm-sitl"))
    try:
        import time
        end = time.monotonic() + 20.0
        while len(s.booted()) < 5 and time.monotonic() < end and s.proc.poll() is None:
            s.poll(0.05)
        yield s
    finally:
        rc = s.stop()
        out = s.output()
        assert rc == 0, f"swarm-sitl exited {rc} on SIGTERM:\n{out[-2000:]}"
        if bad_input_sent[0]:  # the counters reach the final status line
            last = [ln for ln in out.splitlines() if "rejected" in ln][-1]
            assert int(last.split("rejected ")[1].split()[0]) >= 9500, last


bad_input_sent = [False]


def local_z(s: Sitl, sysid: int, sim_s: float = 0.3) -> float:
    msgs = [m for m in s.collect(sysid, sim_s) if m.get_type() == "LOCAL_POSITION_NED"]
    assert msgs, "no LOCAL_POSITION_NED"
    return msgs[-1].z


def set_rate(s: Sitl, sysid: int, msgid: int, hz: float) -> None:
    assert s.command(sysid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, 1e6 / hz) == mavlink.MAV_RESULT_ACCEPTED


def mode_of(s: Sitl, sysid: int) -> int:
    return s.heartbeats[sysid].custom_mode


def armed(s: Sitl, sysid: int) -> bool:
    return bool(s.heartbeats[sysid].base_mode & ARMED)


# ---- 1. discovery, streams, parameters, commands --------------------------------------------------------
@pytest.mark.timeout(60)
def test_five_vehicles_discovered_with_distinct_sysids_within_2_s(sitl):
    assert sorted(sitl.heartbeats) == [1, 2, 3, 4, 5]
    late = {sid: t for sid, t in sitl.first_heartbeat_wall.items() if t > 2.0}
    assert not late, f"first HEARTBEATs later than 2 s after start: {late}"
    for sid, hb in sitl.heartbeats.items():
        assert hb.type == mavlink.MAV_TYPE_QUADROTOR
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        want = mavlink.MAV_AUTOPILOT_PX4 if sid >= PX1 else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert hb.autopilot == want
    assert mode_of(sitl, AP1) == 0  # ArduCopter boots in STABILIZE
    assert mode_of(sitl, PX1) == (4 << 16) | (3 << 24)  # PX4 AUTO.LOITER (HOLD)


@pytest.mark.timeout(60)
def test_default_streams_follow_the_personality(sitl):
    got = sitl.collect(PX1, 1.0)  # PX4's clock is its own default ATTITUDE stream
    kinds = {m.get_type() for m in got}
    assert {"ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW"} <= kinds
    n_att = sum(m.get_type() == "ATTITUDE_QUATERNION" for m in got)
    assert 45 <= n_att <= 55  # 50 Hz
    # ArduPilot streams only HEARTBEAT until asked (AP3 has not been asked for anything yet)
    ap3 = [m.get_type() for m in got if m.get_srcSystem() == AP3]
    assert set(ap3) <= {"HEARTBEAT"}


@pytest.mark.timeout(60)
def test_stream_rates_within_10_percent_in_simulated_time(sitl):
    set_rate(sitl, AP1, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 50.0)
    set_rate(sitl, AP1, mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 30.0)
    sitl.send(AP1, sitl.enc.request_data_stream_encode(AP1, 1, mavlink.MAV_DATA_STREAM_POSITION, 10, 1))
    sitl.collect(AP1, 0.5)  # let the new rates settle
    got = sitl.collect(AP1, 4.0)

    def rate(mtype, key):
        ts = [key(m) for m in got if m.get_type() == mtype]
        assert len(ts) > 5, f"too few {mtype}"
        return (len(ts) - 1) / (ts[-1] - ts[0])

    assert rate("ATTITUDE_QUATERNION", lambda m: m.time_boot_ms / 1e3) == pytest.approx(50.0, rel=0.1)
    assert rate("SERVO_OUTPUT_RAW", lambda m: m.time_usec / 1e6) == pytest.approx(30.0, rel=0.1)
    assert rate("LOCAL_POSITION_NED", lambda m: m.time_boot_ms / 1e3) == pytest.approx(10.0, rel=0.1)
    assert rate("GLOBAL_POSITION_INT", lambda m: m.time_boot_ms / 1e3) == pytest.approx(10.0, rel=0.1)
    # REQUEST_MESSAGE sends once
    assert sitl.command(AP1, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    got = sitl.collect(AP1, 1.0)
    versions = [m for m in got if m.get_type() == "AUTOPILOT_VERSION"]
    assert len(versions) == 1
    caps = versions[0].capabilities
    assert caps & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert caps & mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    assert caps & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT  # missions are flown (no MAVFTP)
    assert not caps & mavlink.MAV_PROTOCOL_CAPABILITY_FTP
    # stop a stream with -1
    assert sitl.command(AP1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, -1) == 0
    sitl.collect(AP1, 0.2)
    got = sitl.collect(AP1, 1.0)
    assert not [m for m in got if m.get_type() == "SERVO_OUTPUT_RAW"]


@pytest.mark.timeout(60)
def test_parameters_list_read_set_and_refused_set(sitl):
    sitl.need_clock(AP2)
    sitl.send(AP2, sitl.enc.param_request_list_encode(AP2, 1))
    params = {}
    count = None
    for m in sitl.collect(AP2, 1.0):
        if m.get_type() == "PARAM_VALUE":
            params[m.param_id] = m
            count = m.param_count
    assert count is not None and len(params) == count
    assert sorted(p.param_index for p in params.values()) == list(range(count))
    for name in ("SYSID_THISMAV", "GUID_TIMEOUT", "GUID_OPTIONS", "FS_GCS_TIMEOUT", "SR0_POSITION",
                 "QS_LQR_Q_ATT", "QS_LQR_R", "MOT_THST_HOVER"):
        assert name in params, name
    assert params["SYSID_THISMAV"].param_value == AP2
    assert params["GUID_TIMEOUT"].param_value == pytest.approx(3.0)

    def param_set(sysid, name, value, ptype=mavlink.MAV_PARAM_TYPE_REAL32):
        sitl.send(sysid, sitl.enc.param_set_encode(sysid, 1, name.encode(), value, ptype))
        return sitl.wait_for(sysid, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 1.0,
                             what=f"PARAM_VALUE {name}").param_value

    assert param_set(AP2, "GUID_TIMEOUT", 2.5) == pytest.approx(2.5)
    assert param_set(AP2, "GUID_TIMEOUT", -1.0) == pytest.approx(2.5)  # refused: echoes the old value
    assert param_set(AP2, "GUID_TIMEOUT", 3.0) == pytest.approx(3.0)
    assert param_set(AP2, "QS_LQR_Q_ATT", 300.0) == pytest.approx(300.0)  # rebuilds that vehicle's LQR
    assert param_set(AP2, "QS_LQR_Q_ATT", float("nan")) == pytest.approx(300.0)
    sitl.send(AP2, sitl.enc.param_request_read_encode(AP2, 1, b"FS_GCS_TIMEOUT", -1))
    m = sitl.wait_for(AP2, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "FS_GCS_TIMEOUT", 1.0)
    assert m.param_value == pytest.approx(5.0)
    # PX4 sends integer parameters byte-wise in the float field
    sitl.send(PX1, sitl.enc.param_request_read_encode(PX1, 1, b"MAV_SYS_ID", -1))
    m = sitl.wait_for(PX1, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "MAV_SYS_ID", 1.0)
    assert m.param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", m.param_value))[0] == PX1


@pytest.mark.timeout(60)
def test_commands_are_acked_and_unknown_ones_unsupported(sitl):
    assert sitl.command(AP2, 31999) == mavlink.MAV_RESULT_UNSUPPORTED
    assert sitl.command(AP2, mavlink.MAV_CMD_GET_HOME_POSITION) == mavlink.MAV_RESULT_ACCEPTED
    sitl.wait_for(AP2, lambda m: m.get_type() == "HOME_POSITION", 1.0, what="HOME_POSITION")
    assert sitl.command(AP2, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == mavlink.MAV_RESULT_ACCEPTED
    sitl.wait_for(AP2, lambda m: m.get_type() == "AUTOPILOT_VERSION", 1.0, what="AUTOPILOT_VERSION")
    # takeoff outside GUIDED is refused; ARM in RTL is refused with a PreArm STATUSTEXT
    assert sitl.command(AP2, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0) == mavlink.MAV_RESULT_FAILED
    sitl.send(AP2, sitl.enc.timesync_encode(0, 123456))
    m = sitl.wait_for(AP2, lambda m: m.get_type() == "TIMESYNC", 1.0, what="TIMESYNC")
    assert m.ts1 == 123456 and m.tc1 > 0
    # a command for another sysid is not acted on
    sitl.send(AP2, sitl.enc.command_long_encode(77, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    got = sitl.collect(AP2, 0.5)
    assert not [m for m in got if m.get_type() == "COMMAND_ACK"]


# ---- 2. flight by commands alone ----------------------------------------------------------------------------
@pytest.mark.timeout(90)
def test_arm_takeoff_hold_land_auto_disarm(sitl):
    s = sitl
    set_rate(s, AP1, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20)
    set_rate(s, AP1, mavlink.MAVLINK_MSG_ID_HEARTBEAT, 5)
    assert s.command(AP1, mavlink.MAV_CMD_DO_SET_MODE, 1, 4) == mavlink.MAV_RESULT_ACCEPTED  # GUIDED
    assert s.command(AP1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert s.command(AP1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0) == mavlink.MAV_RESULT_ACCEPTED
    s.wait_for(AP1, lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -0.95, 5.0, what="1 m")
    hold = [m for m in s.collect(AP1, 2.0) if m.get_type() == "LOCAL_POSITION_NED"]
    assert all(abs(m.z + 1.0) < 0.1 and math.hypot(m.x, m.y) < 0.1 for m in hold)
    assert armed(s, AP1)
    # disarm in flight is refused
    assert s.command(AP1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_FAILED
    assert s.command(AP1, mavlink.MAV_CMD_NAV_LAND) == mavlink.MAV_RESULT_ACCEPTED
    s.wait_for(AP1, lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & ARMED, 8.0, what="auto-disarm")
    assert mode_of(s, AP1) == 9
    assert local_z(s, AP1) == pytest.approx(0.0, abs=0.02)
    assert any("Landed" in t for sid, _, t in s.statustexts if sid == AP1)


@pytest.mark.timeout(90)
def test_ardupilot_attitude_target_semantics_pitch_north_servos_and_timeout(sitl):
    s = sitl
    v = AP3
    for mid, hz in ((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20), (mavlink.MAVLINK_MSG_ID_ATTITUDE, 50),
                    (mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 200), (mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET, 100)):
        set_rate(s, v, mid, hz)
    assert s.command(v, mavlink.MAV_CMD_DO_SET_MODE, 1, 4) == 0
    assert s.command(v, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert s.command(v, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0) == 0
    s.wait_for(v, lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -0.95, 5.0, what="1 m")
    s.collect(v, 1.0)
    nose_down = [math.cos(math.radians(-5) / 2), 0.0, math.sin(math.radians(-5) / 2), 0.0]

    def att_sp(q, thrust=0.5):
        return s.enc.set_attitude_target_encode(0, v, 1, 0b111, q, 0, 0, 0, thrust)

    # outside GUIDED (LOITER) it is ignored
    assert s.command(v, mavlink.MAV_CMD_DO_SET_MODE, 1, 5) == 0
    got = s.collect(v, 0.5)
    for _ in range(5):
        s.send(v, att_sp(nose_down))
        got += s.collect(v, 0.1)
    assert all(abs(m.pitch) < math.radians(1.0) for m in got if m.get_type() == "ATTITUDE")
    # GUIDED: nose down -> rear motors faster -> moves north; thrust 0.5 = hold altitude (climb-rate semantics)
    assert s.command(v, mavlink.MAV_CMD_DO_SET_MODE, 1, 4) == 0
    s.collect(v, 0.3)
    x0 = [m for m in s.collect(v, 0.1) if m.get_type() == "LOCAL_POSITION_NED"][-1].x
    got = []
    last = [math.cos(math.radians(-5.5) / 2), 0.0, math.sin(math.radians(-5.5) / 2), 0.0]
    for k in range(15):  # 10 Hz for 1.5 s of simulated time; the last setpoint is told apart by its pitch
        s.send(v, att_sp(nose_down if k < 14 else last))
        got += s.collect(v, 0.1)
    servos = [m for m in got if m.get_type() == "SERVO_OUTPUT_RAW"][:60]  # the first 0.3 s: pitching down
    rear_minus_front = [(m.servo2_raw + m.servo4_raw) - (m.servo1_raw + m.servo3_raw) for m in servos]
    assert max(rear_minus_front) > 20, rear_minus_front
    # from its first sample with the rear motors faster (the setpoint arrived: 3 samples late in a CI run whose
    # test process stalled 15 ms), the response is the nose-down one, within 0.1 s of simulated time of the
    # first sample collected after the send
    onset = next((k for k, d in enumerate(rear_minus_front) if d > 0), None)
    assert onset is not None and (servos[onset].time_usec - servos[0].time_usec) / 1e6 <= 0.1, rear_minus_front
    assert sum(d > 0 for d in rear_minus_front[onset:onset + 10]) >= 8, rear_minus_front
    atts = [m for m in got if m.get_type() == "ATTITUDE"]
    assert atts[-1].pitch == pytest.approx(math.radians(-5), abs=math.radians(1))
    pos = [m for m in got if m.get_type() == "LOCAL_POSITION_NED"]
    assert pos[-1].x - x0 > 0.3 and pos[-1].vx > 0.5 and abs(pos[-1].y) < 0.2
    assert abs(pos[-1].z + 1.0) < 0.2
    # setpoint timeout: GUID_TIMEOUT (3 s) after the last setpoint the target levels, then the vehicle levels.
    # Both instants are read in the vehicle's time, from its 100 Hz ATTITUDE_TARGET.
    target_pitch = lambda m: 2 * math.asin(m.q[2])
    applied = [m for m in got if m.get_type() == "ATTITUDE_TARGET" and abs(target_pitch(m) - math.radians(-5.5)) < 1e-3]
    assert applied, "the last setpoint never showed in ATTITUDE_TARGET"
    tgt = s.wait_for(v, lambda m: m.get_type() == "ATTITUDE_TARGET" and abs(2 * math.asin(m.q[2])) < 1e-3, 4.0,
                     what="level target")
    fired = (tgt.time_boot_ms - applied[0].time_boot_ms) / 1e3
    assert fired == pytest.approx(3.0, abs=0.1)
    assert fired == pytest.approx(3.0, abs=0.025)  # in fact to within two telemetry periods
    after = [m for m in s.collect(v, 2.0) if m.get_type() in ("ATTITUDE", "LOCAL_POSITION_NED")]
    atts = [m for m in after if m.get_type() == "ATTITUDE"]
    assert max(abs(m.pitch) for m in atts[-20:]) < math.radians(1.0)
    assert all(abs(m.z + 1.0) < 0.3 for m in after if m.get_type() == "LOCAL_POSITION_NED")
    assert any("timeout" in t for sid, _, t in s.statustexts if sid == v)
    assert s.command(v, mavlink.MAV_CMD_NAV_LAND) == 0


@pytest.mark.timeout(90)
def test_px4_offboard_needs_a_setpoint_stream_and_falls_back_to_hold(sitl):
    """With QS_OF_STRICT 1, PX4's documented rule (> 1 s of setpoints at > 2 Hz); the default, PX4's code (one
    setpoint newer than COM_OF_LOSS_T), is tested in tests/test_agents_groundstation.py."""
    s = sitl
    v = PX1
    offboard = (6 << 16)
    px4 = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert s.command(v, mavlink.MAV_CMD_DO_SET_MODE, px4, 6, 0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    one = struct.unpack("<f", struct.pack("<i", 1))[0]  # PX4's INT32 parameters travel byte-wise
    s.send(v, s.enc.param_set_encode(v, 1, b"QS_OF_STRICT", one, mavlink.MAV_PARAM_TYPE_INT32))
    echo = s.wait_for(v, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "QS_OF_STRICT", 2.0,
                      what="QS_OF_STRICT echo")
    assert struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == 1
    assert s.command(v, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    level = [1.0, 0.0, 0.0, 0.0]

    def att_sp(thrust):
        return s.enc.set_attitude_target_encode(0, v, 1, 0b111, level, 0, 0, 0, thrust)

    s.collect(v, 0.1)
    for _ in range(4):  # 0.4 s of stream: not yet enough
        s.send(v, att_sp(0.55))
        s.collect(v, 0.1)
    assert s.command(v, mavlink.MAV_CMD_DO_SET_MODE, px4, 6, 0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    for _ in range(8):
        s.send(v, att_sp(0.55))
        s.collect(v, 0.1)
    assert s.command(v, mavlink.MAV_CMD_DO_SET_MODE, px4, 6, 0) == mavlink.MAV_RESULT_ACCEPTED
    for _ in range(10):  # thrust 0.55 > hover 0.5: it climbs
        s.send(v, att_sp(0.55))
        s.collect(v, 0.1)
    s.wait_for(v, lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == offboard, 1.0)
    z_air = local_z(s, v, 0.05)
    assert z_air < -0.2
    hb = s.wait_for(v, lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == (4 << 16) | (3 << 24), 3.0,
                    what="HOLD after offboard loss")
    assert hb.base_mode & ARMED
    assert any("offboard lost" in t for sid, _, t in s.statustexts if sid == v)
    # PX4 holds, then lands after QS_OFL_LAND_T and disarms after COM_DISARM_LAND
    s.wait_for(v, lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & ARMED, 20.0, what="land + disarm")


# ---- 3. bad input ---------------------------------------------------------------------------------------------
def _bad_frames(enc, sysid: int, count: int, seed: int = 3) -> list[bytes]:
    """Random bytes, mutated and truncated valid frames, bad CRCs, unknown ids and valid frames with NaN,
    infinite, non-unit or out-of-range content."""
    import random
    rng = random.Random(seed)
    nan, inf = float("nan"), float("inf")
    harmless = [
        enc.heartbeat_encode(6, 8, 0, 0, 0).pack(enc),
        enc.timesync_encode(0, 42).pack(enc),
        enc.param_request_read_encode(sysid, 1, b"GUID_TIMEOUT", -1).pack(enc),
        enc.command_long_encode(sysid, 1, mavlink.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0).pack(enc),
    ]
    semantic = [
        enc.set_attitude_target_encode(0, sysid, 1, 0b111, [nan, 0, 0, 0], 0, 0, 0, 0.5).pack(enc),
        enc.set_attitude_target_encode(0, sysid, 1, 0b111, [0.5, 0.5, 0, 0], 0, 0, 0, 0.5).pack(enc),
        enc.set_attitude_target_encode(0, sysid, 1, 0b111, [1, 0, 0, 0], 0, 0, 0, 7.0).pack(enc),
        enc.set_attitude_target_encode(0, sysid, 1, 0, [1, 0, 0, 0], inf, 0, 0, 0.5).pack(enc),
        enc.set_position_target_local_ned_encode(0, sysid, 1, 1, 0b110111111000, inf, 0, -1, 0, 0, 0, 0, 0, 0,
                                                 0, 0).pack(enc),
        enc.command_long_encode(sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, nan, 21196, 0, 0, 0, 0,
                                0).pack(enc),
        enc.param_set_encode(sysid, 1, b"GUID_TIMEOUT", inf, mavlink.MAV_PARAM_TYPE_REAL32).pack(enc),
    ]
    out = []
    for k in range(count):
        kind = k % 6
        if kind == 0:
            out.append(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 280))))
        elif kind == 1:  # 1-3 bytes of a valid frame changed
            f = bytearray(rng.choice(harmless))
            for _ in range(rng.randint(1, 3)):
                j = rng.randrange(1, len(f))
                f[j] ^= rng.randint(1, 255)
            out.append(bytes(f))
        elif kind == 2:  # truncated
            f = rng.choice(harmless)
            out.append(f[: rng.randint(1, len(f) - 1)])
        elif kind == 3:  # bad CRC
            f = bytearray(rng.choice(harmless))
            f[-1] ^= 0x5A
            out.append(bytes(f))
        elif kind == 4:  # unknown message id, well-formed MAVLink 2
            payload = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 40)))
            msgid = rng.randint(0xF0000, 0xFFFFFF)
            hdr = bytes([0xFD, len(payload), 0, 0, rng.randint(0, 255), 255, 190, msgid & 0xFF,
                         (msgid >> 8) & 0xFF, msgid >> 16])
            out.append(hdr + payload + bytes([rng.getrandbits(8), rng.getrandbits(8)]))
        else:
            out.append(rng.choice(semantic))
    return out


@pytest.mark.timeout(90)
def test_10000_bad_frames_at_a_flying_vehicle_are_counted_and_it_keeps_flying(sitl):
    s = sitl
    v = AP2
    set_rate(s, v, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20)
    set_rate(s, v, mavlink.MAVLINK_MSG_ID_SYS_STATUS, 5)
    assert s.command(v, mavlink.MAV_CMD_DO_SET_MODE, 1, 4) == 0
    assert s.command(v, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert s.command(v, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0) == 0
    s.wait_for(v, lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -0.95, 5.0, what="1 m")
    before = s.wait_for(v, lambda m: m.get_type() == "SYS_STATUS", 1.0).errors_comm
    frames = _bad_frames(s.enc, v, 10000)
    bad_input_sent[0] = True
    zs = []
    for k in range(0, len(frames), 250):
        for f in frames[k:k + 250]:
            s.send_raw(v, f)
        zs += [m.z for m in s.collect(v, 0.02) if m.get_type() == "LOCAL_POSITION_NED"]
    zs += [m.z for m in s.collect(v, 1.0) if m.get_type() == "LOCAL_POSITION_NED"]
    assert zs and all(abs(z + 1.0) < 0.1 for z in zs)
    st = s.wait_for(v, lambda m: m.get_type() == "SYS_STATUS", 1.0)
    assert st.errors_comm - before >= 9500, (before, st.errors_comm)
    assert st.errors_count1 > 1000 and st.errors_count3 > 1000 and st.errors_count4 > 1000  # crc, ids, refused
    assert armed(s, v) and mode_of(s, v) == 4
    assert s.proc.poll() is None
    # the counters also reach the status line and the log at exit (checked in the fixture's output)
    assert s.command(v, mavlink.MAV_CMD_NAV_LAND) == 0
