"""swarm-sitl in one test process on an in-memory network (no sockets, no clocks): firmware semantics."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents import personality as P
from agents.cli import run, spawn_layout
from agents.swarm import SwarmConfig, SwarmSitl, build_specs
from agents.streams import StreamScheduler
from agents.telemetry import SERVO_FROM_MOTOR
from link.transport import MemoryNetwork


class Harness:
    """A swarm on a MemoryNetwork and a pymavlink ground station, stepped in turn."""

    def __init__(self, n=1, personalities=(P.ARDUPILOT,), **config):
        self.net = MemoryNetwork()
        self.gcs = self.net.endpoint(("gcs", 14550))
        cfg = SwarmConfig(gcs_address=("gcs", 14550), **config)
        self.swarm = SwarmSitl(build_specs(n, list(personalities), 1, lambda i: self.net.endpoint(("v", i))),
                               config=cfg, pos0_ned_m=spawn_layout("line", n, 2.0))
        self.enc = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.msgs: list = []

    def send(self, msg, sysid=1):
        self.gcs.send(msg.pack(self.enc), ("v", sysid - 1))

    def step(self, seconds: float, every=None):
        for _ in range(int(round(seconds * self.swarm.config.control_hz))):
            if every is not None:
                every()
            self.swarm.step()
            for data, _ in self.gcs.receive():
                self.msgs.extend(self.parser.parse_buffer(data) or ())

    def command(self, sysid, cmd, *params):
        p = list(params) + [0.0] * (7 - len(params))
        self.msgs.clear()
        self.send(self.enc.command_long_encode(sysid, 1, cmd, 0, *p), sysid)
        self.step(0.01)
        acks = [m for m in self.msgs if m.get_type() == "COMMAND_ACK" and m.command == cmd]
        assert len(acks) == 1
        return acks[0].result

    def guided_takeoff(self, alt_m: float, sysid=1) -> None:
        """ArduPilot: GUIDED, arm, NAV_TAKEOFF to alt_m (each command acknowledged in its own 10 ms)."""
        self.command(sysid, mavlink.MAV_CMD_DO_SET_MODE, 1, 4)
        self.command(sysid, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self.command(sysid, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m)

    def vehicle(self, sysid=1):
        return self.swarm.vehicles[sysid - 1]

    def z(self, sysid=1):
        return float(self.swarm.fleet.state.pos_ned_m[sysid - 1, 2])

    def vz(self, sysid=1):
        return float(self.swarm.fleet.state.vel_ned_m_s[sysid - 1, 2])


@pytest.mark.timeout(10)
def test_scheduler_rates_are_exact_in_simulated_time_and_capped_at_the_control_rate():
    s = StreamScheduler({P.MSG_HEARTBEAT: 1.0}, control_hz=200.0)
    s.set_interval_us(P.MSG_ATTITUDE, 20000)
    s.set_interval_us(P.MSG_SERVO_OUTPUT_RAW, 1000)  # 1 kHz asked: capped at 200 Hz
    s.set_interval_us(P.MSG_LOCAL_POSITION_NED, 1e6 / 30)
    counts: dict[int, int] = {}
    for k in range(200):
        for m in s.due(k * 0.005):
            counts[m] = counts.get(m, 0) + 1
    assert counts[P.MSG_ATTITUDE] == 50 and counts[P.MSG_SERVO_OUTPUT_RAW] == 200
    assert counts[P.MSG_LOCAL_POSITION_NED] == 30 and counts[P.MSG_HEARTBEAT] == 1
    s.set_interval_us(P.MSG_HEARTBEAT, -1)
    s.set_interval_us(P.MSG_ATTITUDE, 0)  # back to its default: none
    assert not [m for k in range(200, 400) for m in s.due(k * 0.005) if m in (P.MSG_HEARTBEAT, P.MSG_ATTITUDE)]
    assert s.interval_us(P.MSG_ATTITUDE) == -1 and s.interval_us(P.MSG_SERVO_OUTPUT_RAW) == 5000


@pytest.mark.timeout(10)
def test_servo_order_is_the_autopilots_quad_x():
    # paper motor order (FL, FR, RR, RL) -> servo1 FR, servo2 RL, servo3 FL, servo4 RR
    motors = ["FL", "FR", "RR", "RL"]
    assert [motors[k] for k in SERVO_FROM_MOTOR] == ["FR", "RL", "FL", "RR"]


@pytest.mark.timeout(10)
def test_px4_custom_mode_packing_matches_pymavlink():
    from pymavlink import mavutil
    for name in ("OFFBOARD", "POSCTL", "TAKEOFF", "LAND", "RTL"):
        base, main, sub = mavutil.px4_map[name]
        assert P.PX4.decode_do_set_mode(base, main, sub) == name
    assert P.PX4.decode_do_set_mode(*mavutil.px4_map["LOITER"]) == "HOLD"
    assert mavutil.interpret_px4_mode(0, P.PX4.custom_mode("HOLD")) == "LOITER"


@pytest.mark.timeout(30)
def test_guid_options_bit_3_switches_climb_rate_to_normalised_thrust():
    h = Harness()
    assert h.command(1, mavlink.MAV_CMD_DO_SET_MODE, 1, 20) == 0  # GUIDED_NOGPS
    assert h.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    level = [1.0, 0.0, 0.0, 0.0]
    sp = lambda thrust: h.send(h.enc.set_attitude_target_encode(0, 1, 1, 0b111, level, 0, 0, 0, thrust))
    h.step(2.0, every=lambda: sp(0.75))  # climb-rate semantics: 0.75 -> 0.5 * WPNAV_SPEED_UP = 1.25 m/s
    assert h.vz() == pytest.approx(-1.25, abs=0.1)
    h.step(1.5, every=lambda: sp(0.5))  # 0.5 holds height
    assert h.vz() == pytest.approx(0.0, abs=0.1)
    h.send(h.enc.param_set_encode(1, 1, b"GUID_OPTIONS", 8, mavlink.MAV_PARAM_TYPE_INT32))
    h.step(0.05, every=lambda: sp(0.5))
    v0 = h.vz()
    h.step(1.0, every=lambda: sp(0.6))  # normalised: 0.6 of 2 W -> 0.2 g upwards
    assert (h.vz() - v0) == pytest.approx(-0.2 * 9.80665, rel=0.15)
    refused = h.vehicle().endpoint.counters.refused.total
    sp(1.5)
    h.step(0.01)
    assert h.vehicle().endpoint.counters.refused.total == refused + 1


@pytest.mark.timeout(30)
def test_gcs_failsafe_lands_after_fs_gcs_timeout():
    h = Harness(param_overrides={"FS_GCS_ENABLE": 5})
    hb = lambda: h.send(h.enc.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
    h.guided_takeoff(2.0)
    h.step(4.0, every=hb)
    assert h.z() == pytest.approx(-2.0, abs=0.05)
    hb()
    t_last = h.swarm.t_s
    while h.vehicle().mode != "LAND":
        h.step(0.005)
        assert h.swarm.t_s < t_last + 10
    assert h.swarm.t_s - t_last == pytest.approx(5.0, abs=0.05)
    assert h.vehicle().system_status == mavlink.MAV_STATE_CRITICAL
    assert any("GCS lost" in e for e in h.vehicle().events)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("personality,value,expect", [
    ("px4", 0, "HOLD"), ("px4", 2, "RTL"), ("px4", 3, "LAND"), ("px4", 6, "disarmed"), ("ardupilot", 1, "RTL")])
def test_gcs_loss_action_follows_the_autopilots_code(personality, value, expect):
    """PX4's NAV_DLL_ACT as its commander's failsafe maps it (0 off, 1 Hold, 2 Return, 3 Land, 5 Terminate,
    6 Disarm; 4 nothing), ArduCopter's FS_GCS_ENABLE as failsafe_gcs_on_event (1 RTL, 7 Brake): after the
    timeout without GCS HEARTBEAT, a vehicle hovering in its hold mode does that (or nothing)."""
    pers = P.PX4 if personality == "px4" else P.ARDUPILOT
    name, timeout = ("NAV_DLL_ACT", "COM_DL_LOSS_T") if personality == "px4" else ("FS_GCS_ENABLE", "FS_GCS_TIMEOUT")
    h = Harness(personalities=(pers,), param_overrides={name: value, timeout: 5.0})
    hb = lambda: h.send(h.enc.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
    if personality == "px4":
        h.command(1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, float("nan"))
    else:
        h.command(1, mavlink.MAV_CMD_DO_SET_MODE, 1, 4)
    h.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    if personality == "ardupilot":
        h.command(1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0)
    h.step(5.0, every=hb)
    hold = h.vehicle().mode
    assert h.vehicle().flying and hold in ("HOLD", "GUIDED")
    hb()
    h.step(5.5)
    v = h.vehicle()
    assert (("disarmed" if not v.armed else v.mode) == (hold if expect == "HOLD" else expect)), (v.mode, v.armed)


@pytest.mark.timeout(30)
def test_px4_takeoff_then_hold_then_land_and_disarm_after_com_disarm_land():
    h = Harness(personalities=(P.PX4,))
    assert h.command(1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, float("nan")) == 0
    assert h.vehicle().mode == "TAKEOFF"
    assert h.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    h.step(4.0)
    assert h.vehicle().mode == "HOLD" and h.z() == pytest.approx(-2.5, abs=0.15)
    assert h.command(1, mavlink.MAV_CMD_NAV_LAND) == 0
    while h.z() < 0.0:
        h.step(0.005)
        assert h.swarm.t_s < 30
    t_touch = h.swarm.t_s
    while h.vehicle().armed:
        h.step(0.005)
        assert h.swarm.t_s < t_touch + 5
    assert h.swarm.t_s - t_touch == pytest.approx(2.0, abs=0.05)  # COM_DISARM_LAND
    ext = [m for m in h.msgs if m.get_type() == "EXTENDED_SYS_STATE"]
    assert ext and ext[-1].landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


@pytest.mark.timeout(30)
def test_only_messages_for_the_vehicle_or_broadcast_are_acted_on_and_bad_commands_denied():
    h = Harness(n=2, personalities=(P.ARDUPILOT, P.PX4))
    hbs = {}
    h.step(0.1)
    for m in h.msgs:
        if m.get_type() == "HEARTBEAT":
            hbs[m.get_srcSystem()] = m.autopilot
    assert hbs == {1: mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 2: mavlink.MAV_AUTOPILOT_PX4}
    h.send(h.enc.command_long_encode(2, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0), 1)
    h.step(0.02)
    assert not h.vehicle(1).armed and h.vehicle(1).endpoint.counters.not_for_us == 1
    # ArduCopter arms on param1 1 and disarms on 0, anything else (NaN too) is UNSUPPORTED; PX4's commander DENIES
    assert h.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, float("nan")) == mavlink.MAV_RESULT_UNSUPPORTED
    assert h.command(2, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, float("nan")) == mavlink.MAV_RESULT_DENIED
    h.send(h.enc.command_long_encode(0, 0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0), 1)
    h.step(0.02)
    assert h.vehicle(1).armed  # broadcast
    # pre-arm: a vehicle cannot arm in LAND (ArduPilot) - FAILED with a PreArm STATUSTEXT
    h.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    h.command(1, mavlink.MAV_CMD_DO_SET_MODE, 1, 5)  # LOITER
    assert h.command(1, mavlink.MAV_CMD_DO_SET_MODE, 1, 9) == mavlink.MAV_RESULT_FAILED  # LAND disarmed: refused
    assert h.command(1, mavlink.MAV_CMD_DO_SET_MODE, 1, 99) == mavlink.MAV_RESULT_FAILED  # unknown mode
    assert h.command(2, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED


@pytest.mark.timeout(30)
def test_attitude_lqr_weights_are_parameters_per_vehicle():
    h = Harness(n=2)
    h.send(h.enc.param_set_encode(1, 1, b"QS_LQR_Q_ATT", 400.0, mavlink.MAV_PARAM_TYPE_REAL32), 1)
    h.step(0.01)
    assert len(h.swarm._groups) == 2  # two weight sets, two vectorised attitude loops
    h.send(h.enc.param_set_encode(1, 1, b"QS_LQR_Q_ATT", 250.0, mavlink.MAV_PARAM_TYPE_REAL32), 1)
    h.step(0.01)
    assert len(h.swarm._groups) == 1


@pytest.mark.timeout(10)
def test_pacing_loop_follows_the_injected_clock():
    h = Harness()
    now = [100.0]

    def sleep(s):
        now[0] += s

    def clock():
        return now[0]

    rtf = run(h.swarm, speedup=2.0, duration_s=3.0, clock=clock, sleep=sleep)
    assert h.swarm.t_s == pytest.approx(3.0)
    assert now[0] - 100.0 == pytest.approx(1.5, abs=0.01)
    assert rtf == pytest.approx(2.0, rel=0.01)
    assert math.isfinite(float(np.sum(h.swarm.fleet.state.pos_ned_m)))


def _px4_in_offboard_then_silent(**config) -> tuple[Harness, float]:
    """A PX4 vehicle flown in OFFBOARD at 1.5 m by a 20 Hz position stream, then the stream stops: the harness and
    the time of the last setpoint, once the vehicle left OFFBOARD."""
    h = Harness(personalities=(P.PX4,), **config)
    h.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    sp = lambda: h.send(h.enc.set_position_target_local_ned_encode(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED,
                                                                   0b110111111000, 0, 0, -1.5, 0, 0, 0, 0, 0, 0, 0, 0))
    k = [0]

    def every():  # 20 Hz of simulated time
        k[0] += 1
        if k[0] % 10 == 0:
            sp()

    h.step(1.2, every=every)
    assert h.command(1, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
    h.step(3.0, every=every)
    assert h.vehicle().mode == "OFFBOARD" and h.z() == pytest.approx(-1.5, abs=0.05)
    h.step(0.05, every=every)
    t_last = h.vehicle().setpoints.any_t_s
    while h.vehicle().mode == "OFFBOARD":
        h.step(0.005)
    return h, t_last


@pytest.mark.timeout(30)
def test_px4_offboard_loss_holds_after_com_of_loss_t_then_lands():
    h, t_last = _px4_in_offboard_then_silent()
    assert h.swarm.t_s - t_last == pytest.approx(1.0, abs=0.02)  # COM_OF_LOSS_T
    assert h.vehicle().mode == "HOLD"
    h.step(4.9)
    assert h.vehicle().mode == "HOLD" and h.z() == pytest.approx(-1.5, abs=0.05)
    h.step(0.2)
    assert h.vehicle().mode == "LAND"  # QS_OFL_LAND_T after the loss


@pytest.mark.timeout(30)
def test_px4_offboard_loss_action_com_obl_rc_act_return():
    h, t_last = _px4_in_offboard_then_silent(param_overrides={"COM_OBL_RC_ACT": 3})
    assert h.swarm.t_s - t_last == pytest.approx(1.0, abs=0.02)  # COM_OF_LOSS_T
    assert h.vehicle().mode == "RTL" and "Failsafe: offboard lost, rtl" in h.vehicle().events[-1]


_FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32), st.sampled_from([0.0, 0.5, 1.0, -1.0]))
_COMMANDS = [400, 176, 22, 21, 20, 511, 510, 512, 520, 410, 246, 192, 224, 300, 0, 65535]
_PARAMS = [b"GUID_TIMEOUT", b"GUID_OPTIONS", b"QS_LQR_R", b"QS_LQR_Q_RATE", b"SR0_POSITION", b"DISARM_DELAY",
           b"WPNAV_SPEED", b"BATT_CAPACITY", b"NOPE"]


def _random_message(draw, enc):
    kind = draw(st.integers(0, 7))
    f = lambda: draw(_FLOATS)
    tgt = draw(st.sampled_from([0, 1, 2]))
    if kind == 0:
        q = [f(), f(), f(), f()] if draw(st.booleans()) else [1.0, 0.0, 0.0, 0.0]
        return enc.set_attitude_target_encode(0, tgt, 1, draw(st.integers(0, 255)), q, f(), f(), f(), f())
    if kind == 1:
        return enc.set_position_target_local_ned_encode(0, tgt, 1, draw(st.sampled_from([1, 7, 8, 9, 3, 0])),
                                                        draw(st.integers(0, 0xFFFF)), *[f() for _ in range(11)])
    if kind == 2:
        return enc.command_long_encode(tgt, 1, draw(st.sampled_from(_COMMANDS)), 0, *[f() for _ in range(7)])
    if kind == 3:
        return enc.param_set_encode(tgt, 1, draw(st.sampled_from(_PARAMS)), f(), draw(st.sampled_from([6, 9])))
    if kind == 4:
        return enc.request_data_stream_encode(tgt, 1, draw(st.integers(0, 12)), draw(st.integers(0, 65535)),
                                              draw(st.integers(0, 1)))
    if kind == 6:  # the mission protocol, out of order and with any values
        which = draw(st.integers(0, 4))
        seq = draw(st.integers(0, 65535))
        if which == 0:
            return enc.mission_count_encode(tgt, 1, draw(st.integers(0, 65535)), draw(st.integers(0, 255)))
        if which == 1:
            return enc.mission_item_int_encode(tgt, 1, draw(st.integers(0, 3)), draw(st.integers(0, 20)),
                                               draw(st.sampled_from([16, 20, 21, 22, 178, 31000])), 0, 1, f(), f(),
                                               f(), f(), draw(st.integers(-2**31, 2**31 - 1)),
                                               draw(st.integers(-2**31, 2**31 - 1)), f())
        if which == 2:
            return enc.mission_request_int_encode(tgt, 1, seq, 0)
        if which == 3:
            return enc.mission_set_current_encode(tgt, 1, seq)
        return enc.mission_clear_all_encode(tgt, 1, 0)
    if kind == 7:
        return enc.command_int_encode(tgt, 1, draw(st.integers(0, 20)), draw(st.sampled_from(_COMMANDS)), 0, 0,
                                      *[f() for _ in range(4)], draw(st.integers(-2**31, 2**31 - 1)),
                                      draw(st.integers(-2**31, 2**31 - 1)), f())
    return enc.set_mode_encode(tgt, draw(st.integers(0, 255)), draw(st.integers(0, 2**32 - 1)))


@pytest.mark.timeout(60)
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_random_valid_messages_never_raise_and_never_poison_the_loops(data):
    h = Harness(n=2, personalities=(P.ARDUPILOT, P.PX4))
    h.guided_takeoff(1.0)
    h.step(0.5)
    for _ in range(30):
        msg = _random_message(data.draw, h.enc)
        h.send(msg, data.draw(st.sampled_from([1, 2])))
        h.step(0.01)
    h.step(0.2)
    assert h.swarm.handler_errors == 0, h.swarm.last_handler_error
    st_ = h.swarm.fleet.state
    assert np.all(np.isfinite(st_.pos_ned_m)) and np.all(np.isfinite(st_.q_wxyz))
    assert np.all(np.isfinite(h.swarm.pwm_us))
    assert np.all(np.isfinite(h.swarm.shaper.ref_pos_ned_m))


@pytest.mark.timeout(20)
def test_global_position_and_home_are_the_world_origin_plus_the_spawn_point():
    h = Harness(n=2)
    for sysid in (1, 2):
        h.command(sysid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1e5)
        h.command(sysid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e5)
        h.command(sysid, mavlink.MAV_CMD_GET_HOME_POSITION)
    h.msgs.clear()
    h.step(0.3)
    for sysid in (1, 2):
        glob = [m for m in h.msgs if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == sysid][-1]
        local = [m for m in h.msgs if m.get_type() == "LOCAL_POSITION_NED" and m.get_srcSystem() == sysid][-1]
        assert (local.x, local.y, local.z) == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)  # about its own home
        east_m = (glob.lon * 1e-7 - 8.545594) * math.radians(1) * 6378137.0 * math.cos(math.radians(47.397742))
        assert east_m == pytest.approx(2.0 * (sysid - 1), abs=0.02)  # the line layout, 2 m apart
        assert glob.relative_alt == 0 and glob.alt == 488000
    homes = [m for m in h.msgs if m.get_type() == "HOME_POSITION"]
    assert len(homes) == 0  # asked before the clear; a new request answers once
    assert h.command(2, mavlink.MAV_CMD_GET_HOME_POSITION) == 0
    h.step(0.02)
    home = [m for m in h.msgs if m.get_type() == "HOME_POSITION"][-1]
    assert home.longitude == glob.lon and home.latitude == glob.lat


@pytest.mark.timeout(20)
def test_ardupilot_limits_attitude_targets_to_angle_max():
    h = Harness(param_overrides={"ANGLE_MAX": 2000})
    h.guided_takeoff(3.0)
    h.step(3.0)
    pitch = math.radians(-40)
    q = [math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0]
    h.step(0.5, every=lambda: h.send(h.enc.set_attitude_target_encode(0, 1, 1, 0b111, q, 0, 0, 0, 0.5)))
    from model.quaternion import to_euler
    _, p, _ = to_euler(h.swarm.fleet.state.q_wxyz[0])
    assert float(p) == pytest.approx(math.radians(-20), abs=math.radians(1.5))


@pytest.mark.timeout(30)
def test_battery_drains_with_rotor_power_and_reports_critical_then_emergency():
    h = Harness()
    h.guided_takeoff(1.0)
    h.step(2.0)
    amps = float(h.swarm.battery.current_a[0])
    assert 1.0 < amps < 10.0  # about 26 W hover on 3S
    h.send(h.enc.param_set_encode(1, 1, b"BATT_CAPACITY", 2, mavlink.MAV_PARAM_TYPE_INT32))
    h.step(0.01)
    t0 = h.swarm.t_s
    while h.vehicle().system_status != mavlink.MAV_STATE_EMERGENCY:
        h.step(0.1)
        assert h.swarm.t_s < t0 + 10
    assert any("Battery low" in e for e in h.vehicle().events)
    assert any("Battery critical" in e for e in h.vehicle().events)
    assert h.swarm.battery.voltage_v[0] < 12.0


@pytest.mark.timeout(30)
def test_rc_override_flies_stabilize_and_alt_hold_by_sticks():
    h = Harness()
    rc = lambda r, p, t, y: h.send(h.enc.rc_channels_override_encode(1, 1, r, p, t, y, 0, 0, 0, 0))
    assert h.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0  # STABILIZE
    h.step(1.0, every=lambda: rc(1500, 1500, 1000, 1500))
    assert h.z() == 0.0  # throttle low: idle on the ground
    h.step(1.0, every=lambda: rc(1500, 1500, 1580, 1500))  # above mid-stick = above hover: climbs
    assert h.z() < -0.3
    h.command(1, mavlink.MAV_CMD_DO_SET_MODE, 1, 2)  # ALT_HOLD: mid-stick holds height
    h.step(2.5, every=lambda: rc(1500, 1500, 1500, 1500))
    assert h.vz() == pytest.approx(0.0, abs=0.1)
    x0 = float(h.swarm.fleet.state.pos_ned_m[0, 0])
    h.step(1.5, every=lambda: rc(1500, 1300, 1500, 1500))  # pitch stick forward (low): nose down, north
    assert float(h.swarm.fleet.state.vel_ned_m_s[0, 0]) > 0.5 and float(h.swarm.fleet.state.pos_ned_m[0, 0]) > x0
    assert h.vz() == pytest.approx(0.0, abs=0.15)


@pytest.mark.timeout(20)
def test_body_rate_only_setpoints_turn_the_vehicle_at_that_rate():
    from model.quaternion import yaw_of
    h = Harness()
    h.guided_takeoff(2.0)
    h.step(3.0)
    mask = 0b1000_0000  # attitude ignored, all three body rates given
    sp = lambda: h.send(h.enc.set_attitude_target_encode(0, 1, 1, mask, [1, 0, 0, 0], 0, 0, 0.5, 0.5))
    h.step(0.5, every=sp)
    y0 = float(yaw_of(h.swarm.fleet.state.q_wxyz[0]))
    h.step(1.0, every=sp)
    y1 = float(yaw_of(h.swarm.fleet.state.q_wxyz[0]))
    assert y1 - y0 == pytest.approx(0.5, abs=0.05)
    assert h.z() == pytest.approx(-2.0, abs=0.1)


@pytest.mark.timeout(20)
def test_mavftp_requests_get_a_nak_and_px4_ignores_request_data_stream():
    h = Harness(n=2, personalities=(P.ARDUPILOT, P.PX4))
    req = bytearray(251)
    req[0:2] = (7).to_bytes(2, "little")
    req[3] = 4  # OpenFileRO
    h.msgs.clear()
    h.send(h.enc.file_transfer_protocol_encode(0, 1, 1, list(req)), 1)
    h.step(0.01)
    nak = [m for m in h.msgs if m.get_type() == "FILE_TRANSFER_PROTOCOL"]
    assert len(nak) == 1 and nak[0].target_system == 255
    payload = bytes(nak[0].payload)
    assert int.from_bytes(payload[0:2], "little") == 8 and payload[3] == 129 and payload[5] == 4
    assert payload[12] == 10  # FileNotFound
    h.send(h.enc.request_data_stream_encode(2, 1, mavlink.MAV_DATA_STREAM_ALL, 10, 1), 2)
    h.step(0.01)
    assert h.vehicle(2).streams.interval_us(P.MSG_SYS_STATUS) == 1_000_000  # PX4's default, unchanged
    assert h.command(1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, P.MSG_SYS_STATUS) == 0
    assert [m.interval_us for m in h.msgs if m.get_type() == "MESSAGE_INTERVAL"] == [-1]  # ArduPilot: off


@pytest.mark.timeout(20)
@pytest.mark.parametrize("pers", [P.ARDUPILOT, P.PX4], ids=["ardupilot", "px4"])
def test_every_streamable_message_encodes(pers):
    h = Harness(personalities=(pers,))
    for msgid in P.STREAMABLE:
        assert h.command(1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, 1e5) == 0
    h.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    h.msgs.clear()
    h.step(0.5)
    seen = {m.get_msgId() for m in h.msgs}
    assert set(P.STREAMABLE) <= seen, set(P.STREAMABLE) - seen
    gps = [m for m in h.msgs if m.get_type() == "GPS_RAW_INT"][-1]
    assert gps.fix_type == mavlink.GPS_FIX_TYPE_3D_FIX and gps.lat == 473977420


@pytest.mark.timeout(30)
def test_pacing_never_bursts_after_a_host_stall():
    """A 0.4 s stall of the host (wall clock jumps) must not make the SITL run a burst of steps to catch up:
    simulated time pauses with the host, and the vehicles keep being paced (at most a few ticks at once)."""
    h = Harness()
    now = [100.0]
    steps_since_sleep = [0]
    worst = [0]
    stalled = [False]

    def sleep(s):
        worst[0] = max(worst[0], steps_since_sleep[0])
        steps_since_sleep[0] = 0
        now[0] += s

    def clock():
        if not stalled[0] and h.swarm.t_s >= 1.0:
            stalled[0] = True
            now[0] += 0.4  # the host froze for 0.4 wall seconds
        return now[0]

    real_step = h.swarm.step

    def counting_step():
        steps_since_sleep[0] += 1
        real_step()

    h.swarm.step = counting_step
    run(h.swarm, speedup=2.0, duration_s=2.0, clock=clock, sleep=sleep)
    assert stalled[0] and h.swarm.t_s == pytest.approx(2.0)
    assert worst[0] <= 10  # 4 ticks of lag at most, never the 160 ticks a catch-up would run
    assert now[0] - 100.0 == pytest.approx(2.0 / 2.0 + 0.4, abs=0.05)  # paced before and after the stall


@pytest.mark.timeout(20)
def test_colocated_layout_puts_vehicles_on_pads_never_on_one_point():
    from agents.cli import COLOCATED_PAD_M, spawn_layout

    for n in range(2, 60):
        p = spawn_layout("colocated", n, 5.0)
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)[np.triu_indices(n, 1)]
        assert d.min() == pytest.approx(COLOCATED_PAD_M) and np.all(p[:, 2] == 0.0)
