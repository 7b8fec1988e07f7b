"""A small fake MAVLink swarm for what the real firmware cannot serve: bench/bench_gcs.py, which measures the ground
station alone (hundreds of point masses cheap enough not to be what is measured), and the GCS's tests that need a
behaviour swarm-sitl does not produce (a scripted PARAM_SET refusal, per-vehicle stream defaults, attack floods;
each such test says why in its docstring).  Every other GCS test flies the real firmware (tests/harness.py).
Where the two meet, the fake answers as swarm-sitl does (an early OFFBOARD: TEMPORARILY_REJECTED).

Each fake vehicle is a MAVLink system on its own transport (pymavlink encodes and decodes), with an ArduPilot
or PX4 personality reduced to what a ground station sees: HEARTBEAT with the personality's mode numbers,
SET_MESSAGE_INTERVAL, PARAM_REQUEST_READ / PARAM_SET (GUID_OPTIONS, a refusal list), DO_SET_MODE (PX4's
OFFBOARD only after more than 1 s of setpoints), arming, SET_ATTITUDE_TARGET in GUIDED_NOGPS / OFFBOARD.
Its physics is a point mass whose attitude follows the target with a first-order lag and whose thrust is the
normalised thrust times `max_thrust_n`; the ground holds it up.  Time is simulated: `step(dt_s)` advances
every vehicle together (vectorised) and sends the telemetry that falls due; there is no wall clock.
"""
from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.link import GcsLink
from gcs.mission import Mission, MissionConfig
from gcs.station import Station
from link.transport import Address, DatagramTransport, LastWrite, MemoryNetwork
from model import quaternion as quat
from model.geometry import GRAVITY_M_S2, ned_to_lla
from model.modes import (ARDUPILOT_COPTER_MODES, PX4_MAIN_OFFBOARD, PX4_MAIN_POSCTL, px4_custom_mode,
                         px4_mode_parts)
from scenarios.mission import build_plan
from tests.clock import SimClock

AP_MODES = {ARDUPILOT_COPTER_MODES[name]: name for name in ("STABILIZE", "GUIDED", "LOITER", "LAND", "GUIDED_NOGPS")}
"""The ArduCopter modes the fake knows, number -> name."""
PX4_COM_OF_LOSS_T_S = 1.0


class FakeSwarm:
    def __init__(
        self,
        transports: list[DatagramTransport],
        gcs_address: Address | None | list[Address | None],
        *,
        personalities: list[str] | None = None,
        sysid_base: int = 1,
        spawn_ned_m: np.ndarray | None = None,
        mass_kg: float = 0.26,
        max_thrust_n: float = 2.0 * 0.26 * GRAVITY_M_S2,
        attitude_tau_s: float = 0.03,
        refuse_params: tuple[str, ...] = (),
        default_streams_hz: dict[int, float] | None = None,
    ) -> None:
        n = len(transports)
        self.n = n
        self.transports = transports
        self.gcs_addresses = list(gcs_address) if isinstance(gcs_address, list) else [gcs_address] * n
        self.peers: list[dict[Address, None]] = [dict() for _ in range(n)]
        self.personalities = personalities or ["ardupilot"] * n
        self.sysids = [sysid_base + i for i in range(n)]
        self.sinks = [LastWrite() for _ in range(n)]
        self.enc = [mavlink.MAVLink(self.sinks[i], srcSystem=self.sysids[i], srcComponent=1) for i in range(n)]
        self.dec = []
        for _ in range(n):
            p = mavlink.MAVLink(None)
            p.robust_parsing = True
            self.dec.append(p)
        self.t_s = 0.0
        self.pos = np.zeros((n, 3)) if spawn_ned_m is None else np.array(spawn_ned_m, dtype=float)
        self.home = self.pos.copy()  # LOCAL_POSITION_NED is about each vehicle's home, as on real autopilots
        self.origin_lla = (47.397742, 8.545594, 488.0)
        self.vel = np.zeros((n, 3))
        self.q = np.tile(quat.IDENTITY_WXYZ, (n, 1))
        self.q_cmd = self.q.copy()
        self.thrust_norm = np.zeros(n)
        self.mass_kg = mass_kg
        self.max_thrust_n = max_thrust_n
        self.tau = attitude_tau_s
        self.armed = np.zeros(n, dtype=bool)
        self.mode = np.array([0 if p == "ardupilot" else px4_custom_mode(PX4_MAIN_POSCTL) for p in self.personalities], dtype=np.int64)
        self.params = [{"GUID_OPTIONS": 0.0, "SYSID_THISMAV": float(s), "FS_GCS_ENABLE": 0.0, "FS_GCS_TIMEOUT": 5.0,
                        "NAV_DLL_ACT": 0.0, "COM_DL_LOSS_T": 10.0} for s in self.sysids]
        self.refuse = set(refuse_params)
        self.stale_echo: set[str] = set()
        """Parameters whose PARAM_SET is answered by the old value first, then, a step later, the echo: what a
        duplicated or reordered answer of an earlier read looks like to the ground station."""
        self._echo_next: list[tuple[int, str]] = []
        self.silent = np.zeros(n, dtype=bool)
        self.deaf = np.zeros(n, dtype=bool)
        self.last_setpoint_t = np.full(n, -math.inf)
        self.setpoints = np.zeros(n, dtype=np.int64)
        self.rx_frames = np.zeros(n, dtype=np.int64)
        self.rates: list[dict[int, float]] = []
        for p in self.personalities:
            if p == "px4":
                self.rates.append(dict(default_streams_hz or {mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
                                                              mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0}))
            else:
                self.rates.append({})
        self.next_due: list[dict[int, float]] = [dict() for _ in range(n)]
        self.next_hb = np.zeros(n)
        self.command_acks: list[list[tuple[int, int]]] = [[] for _ in range(n)]

    # ---- helpers ---------------------------------------------------------------------------------
    def _send(self, i: int, msg) -> None:
        if self.silent[i]:
            return
        self.enc[i].send(msg)
        buf = self.sinks[i].buf
        gcs = self.gcs_addresses[i]
        if gcs is not None:
            self.transports[i].send(buf, gcs)
        for addr in self.peers[i]:
            if addr != gcs:
                self.transports[i].send(buf, addr)

    def _ack(self, i: int, command: int, result: int) -> None:
        self.command_acks[i].append((command, result))
        self._send(i, self.enc[i].command_ack_encode(command, result))

    def time_boot_ms(self) -> int:
        return int(round(self.t_s * 1000.0))

    def in_control_mode(self, i: int) -> bool:
        if self.personalities[i] == "px4":
            return px4_mode_parts(self.mode[i])[0] == PX4_MAIN_OFFBOARD
        return self.mode[i] in (ARDUPILOT_COPTER_MODES["GUIDED"], ARDUPILOT_COPTER_MODES["GUIDED_NOGPS"])

    # ---- receive ---------------------------------------------------------------------------------
    def _receive(self) -> None:
        for i, tr in enumerate(self.transports):
            for data, addr in tr.receive():
                if self.deaf[i]:
                    continue
                msgs = self.dec[i].parse_buffer(data) or []
                if msgs and addr not in self.peers[i]:
                    self.peers[i][addr] = None  # answer every address that sent a valid frame
                for m in msgs:
                    if isinstance(m, mavlink.MAVLink_bad_data):
                        continue
                    self.rx_frames[i] += 1
                    self._handle(i, m)

    def _handle(self, i: int, m) -> None:
        sysid = self.sysids[i]
        target = getattr(m, "target_system", 0)
        if target not in (0, sysid):
            return
        t = m.get_type()
        if t == "COMMAND_LONG":
            self._command(i, m)
        elif t == "PARAM_REQUEST_READ":
            name = m.param_id
            if name in self.params[i]:
                self._param_value(i, name)
        elif t == "PARAM_SET":
            name = m.param_id
            stale = name in self.stale_echo and name in self.params[i]
            if stale:
                self._param_value(i, name)
            if name in self.params[i] and name not in self.refuse:
                self.params[i][name] = float(m.param_value)
            if stale:
                self._echo_next.append((i, name))
            elif name in self.params[i]:
                self._param_value(i, name)
        elif t == "SET_ATTITUDE_TARGET":
            q = np.array(m.q, dtype=float)
            if not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1.0) > 1e-3:
                return
            if self.personalities[i] == "ardupilot" and not self.in_control_mode(i):
                return
            self.last_setpoint_t[i] = self.t_s
            self.setpoints[i] += 1
            if self.in_control_mode(i):
                self.q_cmd[i] = q
                self.thrust_norm[i] = float(np.clip(m.thrust, 0.0, 1.0))

    def _param_value(self, i: int, name: str) -> None:
        names = sorted(self.params[i])
        self._send(i, self.enc[i].param_value_encode(name.encode(), self.params[i][name],
                                                     mavlink.MAV_PARAM_TYPE_REAL32, len(names), names.index(name)))

    def _command(self, i: int, m) -> None:
        c = m.command
        if c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, interval = int(m.param1), m.param2
            if interval < 0:
                self.rates[i].pop(mid, None)
            elif interval > 0:
                self.rates[i][mid] = 1e6 / interval
            self._ack(i, c, mavlink.MAV_RESULT_ACCEPTED)
        elif c == mavlink.MAV_CMD_REQUEST_MESSAGE:
            if int(m.param1) == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
                self._ack(i, c, mavlink.MAV_RESULT_ACCEPTED)
                self._send(i, self._home(i))
            else:
                self._ack(i, c, mavlink.MAV_RESULT_UNSUPPORTED)
        elif c == mavlink.MAV_CMD_DO_SET_MODE:
            if self.personalities[i] == "px4":
                main, sub = int(m.param2), int(m.param3)
                if main == PX4_MAIN_OFFBOARD and not self.t_s - self.last_setpoint_t[i] <= PX4_COM_OF_LOSS_T_S:
                    # as swarm-sitl's PX4 (and PX4's commander): a setpoint newer than COM_OF_LOSS_T, else
                    # TEMPORARILY_REJECTED (the GCS streams on and asks again)
                    self._ack(i, c, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
                    return
                self.mode[i] = px4_custom_mode(main, sub)
            else:
                number = int(m.param2)
                if number not in AP_MODES:
                    self._ack(i, c, mavlink.MAV_RESULT_UNSUPPORTED)
                    return
                self.mode[i] = number
            self._ack(i, c, mavlink.MAV_RESULT_ACCEPTED)
        elif c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed[i] = m.param1 > 0.5
            if not self.armed[i]:
                self.thrust_norm[i] = 0.0
            self._ack(i, c, mavlink.MAV_RESULT_ACCEPTED)
        else:
            self._ack(i, c, mavlink.MAV_RESULT_UNSUPPORTED)

    # ---- physics and telemetry -------------------------------------------------------------------
    def step(self, dt_s: float) -> None:
        """Handle what has arrived, advance every vehicle by dt_s, send the telemetry that falls due."""
        echoes, self._echo_next = self._echo_next, []
        for i, name in echoes:
            self._param_value(i, name)
        self._receive()
        a = min(1.0, dt_s / self.tau)
        qc = np.where(np.sum(self.q * self.q_cmd, axis=1, keepdims=True) < 0, -self.q_cmd, self.q_cmd)
        self.q = quat.normalize(self.q + a * (qc - self.q))
        thrust = np.where(self.armed, self.thrust_norm * self.max_thrust_n, 0.0)
        f_body = np.zeros((self.n, 3))
        f_body[:, 2] = -thrust
        acc = quat.rotate(self.q, f_body) / self.mass_kg
        acc[:, 2] += GRAVITY_M_S2
        self.vel += acc * dt_s
        self.pos += self.vel * dt_s
        ground = self.pos[:, 2] >= 0.0
        self.pos[ground, 2] = 0.0
        self.vel[ground] = np.where(self.vel[ground, 2:3] > 0, 0.0, self.vel[ground])
        self.t_s += dt_s
        self._telemetry()

    def _telemetry(self) -> None:
        tb = self.time_boot_ms()
        for i in range(self.n):
            if self.silent[i]:
                continue
            if self.t_s >= self.next_hb[i]:
                self.next_hb[i] = self.t_s + 1.0
                base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                    mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed[i] else 0)
                ap = mavlink.MAV_AUTOPILOT_PX4 if self.personalities[i] == "px4" else \
                    mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
                state = mavlink.MAV_STATE_ACTIVE if self.armed[i] else mavlink.MAV_STATE_STANDBY
                self._send(i, self.enc[i].heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, ap, base,
                                                           int(self.mode[i]), state))
            due = self.next_due[i]
            for mid, hz in self.rates[i].items():
                nd = due.get(mid, 0.0)
                if self.t_s + 1e-9 < nd:
                    continue
                due[mid] = max(nd + 1.0 / hz, self.t_s + 0.5 / hz)
                self._send(i, self._encode(i, mid, tb))

    def _home(self, i: int):
        lat, lon, alt = ned_to_lla(self.home[i], self.origin_lla)
        return self.enc[i].home_position_encode(int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                int(round(alt * 1000)), 0.0, 0.0, 0.0,
                                                [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)

    def _encode(self, i: int, mid: int, tb: int):
        e = self.enc[i]
        if mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p, v = self.pos[i] - self.home[i], self.vel[i]
            return e.local_position_ned_encode(tb, p[0], p[1], p[2], v[0], v[1], v[2])
        if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return e.attitude_quaternion_encode(tb, *[float(c) for c in self.q[i]], 0.0, 0.0, 0.0)
        if mid == mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            pwm = int(1000 + 1000 * self.thrust_norm[i]) if self.armed[i] else 1000
            return e.servo_output_raw_encode(tb * 1000, 0, pwm, pwm, pwm, pwm, 0, 0, 0, 0)
        if mid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            return e.sys_status_encode(0, 0, 0, 500, 12600, -1, 90, 0, 0, 0, 0, 0, 0)
        if mid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND if self.pos[i, 2] >= -0.01 else \
                mavlink.MAV_LANDED_STATE_IN_AIR
            return e.extended_sys_state_encode(0, landed)
        return e.system_time_encode(0, tb)


def fake_rig(spec, personalities=None):
    """A ground station (Station + Mission) and a FakeSwarm of the scenario's vehicles on an in-memory network:
    (station, swarm, clock, mission), stepped by the caller (`swarm.step(dt_s)`, `clock.t = swarm.t_s`,
    `mission.step(station.poll())`)."""
    net = MemoryNetwork()
    clock = SimClock()
    st = Station(GcsLink.open(["mem:gcs:14550"], network=net), wall_clock=clock)
    swarm = FakeSwarm([net.endpoint(("veh", 18570 + i)) for i in range(spec.n_vehicles)], ("gcs", 14550),
                      personalities=personalities, spawn_ned_m=build_plan(spec).spawn_ned_m)
    return st, swarm, clock, Mission(st, spec, MissionConfig(control_hz=50.0))
