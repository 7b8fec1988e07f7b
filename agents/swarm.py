"""`SwarmSitl`: N simulated quadrotors, each a MAVLink vehicle, advanced together one control tick at a time.

One `step()` is the whole firmware + world of every vehicle for one control period:

    1. receive and dispatch every datagram of every vehicle (bad input counted, never raised)
    2. firmware logic of every vehicle (modes, failsafes, arming) -> its row of the `ControlDemand`
    3. vectorised onboard loops: reference shaping (`flight.onboard`) -> PositionLqr -> (or attitude setpoints,
       the climb-rate loop of `flight.onboard`) -> AttitudeLqr -> ESC pulses (N, 4)
    4. `Fleet.step(pwm)`: the physics of every vehicle for one control period
    5. the batteries (`sim.battery`, drained by rotor power), then the telemetry due at the new simulated time

No wall clock anywhere: time is the fleet's simulated time.  No module state: build as many swarms as you like
in one process, on UDP or on a `link.transport.MemoryNetwork`.
"""
from __future__ import annotations

import dataclasses
import select
import sys
from typing import Callable, Sequence

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents import encode as E
from agents.encode import stream_message
from agents.mavlink_endpoint import LinkCounters, MavlinkEndpoint
from agents.personality import ParamSpec, Personality
from agents.setpoints import ControlDemand, DemandKind
from agents.telemetry import FleetTelemetry, TelemetrySnapshot
from agents.vehicle import PlantView, Vehicle
from flight.attitude import AttitudeLqr, AttitudeLqrWeights, AttitudeThrustSetpoint
from flight.onboard import ClimbRateLoop, ReferenceShaper
from flight.position import PositionLqr
from link.batch_codec import FleetEncoder
from link.signing import Signing
from link.transport import Address, DatagramTransport
from model.airframe import Airframe
from sim.battery import FleetBattery
from sim.fleet import Fleet

SPIN_ARM_PWM_US = 1100.0
"""Armed and idle on the ground: ArduPilot's MOT_SPIN_ARM (0.10 throttle); well below hover."""

LQR_PARAMS = (("QS_LQR_Q_ATT", "q_att"), ("QS_LQR_Q_ATT_YAW", "q_att_yaw"), ("QS_LQR_Q_RATE", "q_rate"),
              ("QS_LQR_Q_RATE_YW", "q_rate_yaw"), ("QS_LQR_R", "r"))
"""Attitude LQR weights (flight.attitude.AttitudeLqrWeights) as parameters."""


@dataclasses.dataclass(frozen=True)
class VehicleSpec:
    """Who vehicle i is on the wire."""

    sysid: int
    personality: Personality
    transport: DatagramTransport
    gcs_address: Address | None = None
    """Where this vehicle sends unasked (None: the swarm's `SwarmConfig.gcs_address`); a swarm whose vehicles
    use different transports (some on Zenoh, some on UDP) gives each its own."""
    signing: Signing | None = None
    """Its MAVLink 2 signing (key and timestamp; None: off until a SETUP_SIGNING sets a key)."""


@dataclasses.dataclass(frozen=True)
class SwarmConfig:
    control_hz: float = 200.0
    physics_hz: float = 400.0
    home_lat_lon_alt: tuple[float, float, float] = (47.397742, 8.545594, 488.0)
    """Geodetic position of the world's NED origin (GLOBAL_POSITION_INT = this + the world position)."""
    gcs_address: Address | None = ("127.0.0.1", 14550)
    peer_timeout_s: float = 30.0
    param_overrides: dict = dataclasses.field(default_factory=dict)


class SwarmSitl:
    """The vehicles of one process, their fleet, their links."""

    def __init__(self, specs: Sequence[VehicleSpec], *, airframe: Airframe | None = None,
                 config: SwarmConfig = SwarmConfig(), pos0_ned_m=None, yaw0_rad=None, disturbances=(),
                 log: Callable[[str], None] | None = None, batch_telemetry: bool = True) -> None:
        if not specs:
            raise ValueError("a swarm needs at least one vehicle")
        sysids = [s.sysid for s in specs]
        if len(set(sysids)) != len(sysids) or not all(1 <= s <= 250 for s in sysids):
            raise ValueError("sysids must be distinct and in 1..250")
        self.config = config
        self.airframe = airframe or Airframe()
        n = len(specs)
        self.n = n
        self.fleet = Fleet(n, self.airframe, physics_hz=config.physics_hz, control_hz=config.control_hz,
                           pos0_ned_m=pos0_ned_m, yaw0_rad=yaw0_rad, disturbances=disturbances)
        self.home_ned_m = self.fleet.state.pos_ned_m.copy()
        self.demand = ControlDemand(n)
        st = self.fleet.state
        self.shaper = ReferenceShaper(st.pos_ned_m)
        self.climb_loop = ClimbRateLoop(self.airframe)
        self.pwm_us = np.full((n, 4), 1000.0)
        self.att_target_q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        self.att_target_thrust = np.zeros(n)
        self.att_target_rates = np.zeros((n, 3))
        self.battery = FleetBattery(n)
        self.plant = PlantView(st.pos_ned_m, st.vel_ned_m_s, st.q_wxyz, self.fleet.on_ground,
                               self.battery.remaining_pct, self.home_ned_m, self.battery.capacity_mah)
        self.position_lqr = PositionLqr(self.airframe)
        self._lqr_cache: dict[AttitudeLqrWeights, AttitudeLqr] = {}
        self._vehicle_weights: list[AttitudeLqrWeights] = [AttitudeLqrWeights()] * n
        self._groups: list[tuple[AttitudeLqr, np.ndarray | None]] = []
        self._regroup()
        hover = self.airframe.hover_rotor_thrust_n / self.airframe.max_rotor_thrust_n
        lqr_specs = [ParamSpec(name, float(getattr(AttitudeLqrWeights(), field)), min=1e-9, max=1e9,
                               doc=f"attitude LQR weight {field} (flight.attitude.AttitudeLqrWeights)")
                     for name, field in LQR_PARAMS]
        self.vehicles: list[Vehicle] = []
        for i, s in enumerate(specs):
            ep = MavlinkEndpoint(s.transport, s.sysid, gcs_address=s.gcs_address or config.gcs_address,
                                 peer_timeout_s=config.peer_timeout_s, signing=s.signing)
            overrides = {s.personality.hover_thrust_param: hover,
                         "QS_HOME_LAT": config.home_lat_lon_alt[0], "QS_HOME_LON": config.home_lat_lon_alt[1],
                         "QS_HOME_ALT": config.home_lat_lon_alt[2]}
            overrides.update(config.param_overrides)
            v = Vehicle(i, s.sysid, s.personality, ep, self.demand, self.shaper, self.plant,
                        control_hz=config.control_hz, airframe=self.airframe,
                        home_lat_lon_alt=config.home_lat_lon_alt, param_overrides=overrides,
                        weights_changed=self._weights_changed)
            v.add_params(lqr_specs, config.param_overrides)
            ep.is_armed = lambda v=v: v.armed
            self.vehicles.append(v)
            self._vehicle_weights[i] = self._weights_of(v)
        self._regroup()
        self.handler_errors = 0
        self._handler_errors_seen: set[tuple[str, str]] = set()
        self._log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.last_handler_error = ""
        """The last exception a message handler raised (a firmware bug: counted, logged, never fatal)."""
        self.ticks = 0
        self.batch_telemetry = batch_telemetry
        """Streamed telemetry of unsigned vehicles encoded per message type for the fleet (`_telemetry`); False:
        every message by pymavlink, one at a time (the same bytes: for tests/test_agents_batch_telemetry.py and
        bench/bench_sitl.py, which compare the two)."""
        self._batch_encoder = FleetEncoder(np.array(sysids), np.array([v.endpoint.mav.srcComponent
                                                                       for v in self.vehicles]))
        self.signing_persistence = None
        """Set by swarm-sitl when the vehicles' signing state persists (agents.cli.SigningPersistence)."""
        self._boot_backlog: dict[int, list] = {}
        # one poll() per tick tells which sockets have data (instead of one recvfrom per vehicle per tick)
        self._poller = None
        self._fd_vehicle: dict[int, Vehicle] = {}
        fds = [v.endpoint.transport.fileno() for v in self.vehicles]
        if all(fd is not None for fd in fds) and hasattr(select, "poll"):
            self._poller = select.poll()
            for fd, v in zip(fds, self.vehicles):
                self._poller.register(fd, select.POLLIN)
                self._fd_vehicle[fd] = v

    # ---- attitude LQR weights per vehicle (vehicles with the same weights share one vectorised loop) ----
    @staticmethod
    def _weights_of(v: Vehicle) -> AttitudeLqrWeights:
        return AttitudeLqrWeights(**{field: v.params[name] for name, field in LQR_PARAMS})

    def _lqr(self, w: AttitudeLqrWeights) -> AttitudeLqr:
        lqr = self._lqr_cache.get(w)
        if lqr is None:
            lqr = AttitudeLqr(self.airframe, w)
            if not np.all(np.isfinite(lqr.gain)):
                raise ValueError("non-finite LQR gain")
            self._lqr_cache[w] = lqr
        return lqr

    def _regroup(self) -> None:
        groups: dict[AttitudeLqrWeights, list[int]] = {}
        for i, w in enumerate(self._vehicle_weights):
            groups.setdefault(w, []).append(i)
        if len(groups) == 1:
            self._groups = [(self._lqr(next(iter(groups))), None)]
        else:
            self._groups = [(self._lqr(w), np.array(idx)) for w, idx in groups.items()]

    def _weights_changed(self, v: Vehicle) -> bool:
        try:
            w = self._weights_of(v)
            self._lqr(w)
        except Exception:  # noqa: BLE001 - a weight set the Riccati solver rejects is a refused PARAM_SET
            return False
        self._vehicle_weights[v.index] = w
        self._regroup()
        return True

    def _handler_failed(self, v: Vehicle, msg, exc: Exception) -> None:
        """A message handler raised (a firmware bug): counted, and each distinct failure logged once (stderr)
        and announced once to the ground station (STATUSTEXT ERROR), so that it is never silently swallowed."""
        v.endpoint.counters.handler_errors += 1
        self.handler_errors += 1
        self.last_handler_error = f"{msg.get_type()}: {type(exc).__name__}: {exc}"[:200]
        key = (msg.get_type(), type(exc).__name__)
        if key not in self._handler_errors_seen and len(self._handler_errors_seen) < 100:
            self._handler_errors_seen.add(key)
            self._log(f"swarm-sitl: vehicle {v.sysid}: handler error (counted, logged once): "
                      f"{self.last_handler_error}")
            v.statustext(mavlink.MAV_SEVERITY_ERROR, f"Internal error: {msg.get_type()} {type(exc).__name__}")

    def take_over_boot(self, peers, held) -> None:
        """What arrived while the firmware booted (agents.boot): per vehicle, the peers heard (they receive its
        telemetry from now on) and the messages to act on in the first tick."""
        for v, addrs, msgs in zip(self.vehicles, peers, held):
            for addr in addrs:
                v.endpoint.add_peer(addr, self.t_s)
            self._boot_backlog[v.index] = list(msgs)

    # ---- the tick ------------------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self.fleet.t_s

    def warm_up(self) -> None:
        """Load (or compile) the fleet's and the attitude loop's kernels now, on a throwaway one-vehicle fleet,
        so that the first real step is no slower than the others (it would otherwise take the kernels' load:
        about a second on a loaded machine, a backlog for a process that keeps a world clock)."""
        c = self.config
        f = Fleet(1, self.airframe, physics_hz=c.physics_hz, control_hz=c.control_hz)
        st = f.state
        pwm = self._groups[0][0].update(st.q_wxyz, st.omega_frd_rad_s,
                                        AttitudeThrustSetpoint(st.q_wxyz.copy(), np.zeros(1), np.zeros((1, 3))))
        f.step(np.clip(pwm, 1000.0, 1000.0))

    def start_at(self, t_s: float) -> None:
        """Begin at simulated time `t_s` (a multiple of the control period) instead of 0: a process joining a
        world clock that already runs (agents/world_clock.py).  Only before the first step."""
        if self.ticks:
            raise RuntimeError("start_at: the swarm has already stepped")
        self.fleet.steps = round(t_s / self.fleet.dt_s)

    def step(self) -> None:
        t = self.fleet.t_s
        if self._poller is not None:
            ready = [self._fd_vehicle[fd] for fd, _ev in self._poller.poll(0) if fd in self._fd_vehicle]
        else:
            ready = self.vehicles
        if self._boot_backlog:
            ready = self.vehicles
        for v in ready:
            msgs = self._boot_backlog.pop(v.index, []) + v.endpoint.receive(t)
            for msg, addr in msgs:
                try:
                    v.handle(msg, addr)
                except Exception as exc:  # noqa: BLE001 - one bad message must never stop the swarm
                    self._handler_failed(v, msg, exc)
        for v in self.vehicles:
            v.update(t)
        self._control()
        self.fleet.step(self.pwm_us)
        self.battery.step(self.fleet.rotor_thrust_n, self.fleet.dt_s)
        self.ticks += 1
        self._telemetry(self.fleet.t_s)

    def _control(self) -> None:
        d, st, dt, shaper = self.demand, self.fleet.state, self.fleet.dt_s, self.shaper
        pos, vel, q = st.pos_ned_m, st.vel_ned_m_s, st.q_wxyz
        shaper.apply_snaps(pos, vel)
        kind = d.kind
        position = kind == DemandKind.POSITION
        climb = kind == DemandKind.ATTITUDE_CLIMB
        if not (position | climb).any():
            # No vehicle needs the onboard position loop this tick (stopped, idling, or flying its ground
            # station's attitude setpoints): skip the reference shaping and the position LQR.
            shaper.follow(pos)
            att = kind == DemandKind.ATTITUDE
            q_sp = np.where(att[:, None], d.att_q_wxyz, q)
            thrust = np.where(att, d.att_thrust_n, 0.0)
            rates = np.where(att[:, None], d.att_rates_frd_rad_s, 0.0)
        else:
            shaper.step(pos, position, climb, d.att_climb_m_s, dt)
            sp = self.position_lqr.update(pos, vel, shaper.ref_pos_ned_m, shaper.ref_vel_ned_m_s, None, d.yaw_rad)
            q_sp = sp.q_wxyz
            thrust = sp.thrust_n
            rates = np.zeros((self.n, 3))
            att = (kind == DemandKind.ATTITUDE) | climb
            if att.any():
                q_sp = np.where(att[:, None], d.att_q_wxyz, q_sp)
                rates[att] = d.att_rates_frd_rad_s[att]
                thrust = np.where(kind == DemandKind.ATTITUDE, d.att_thrust_n, thrust)
                if climb.any():
                    thrust = thrust.copy()
                    thrust[climb] = self.climb_loop.thrust_n(pos[climb, 2], vel[climb, 2],
                                                             shaper.ref_pos_ned_m[climb, 2],
                                                             d.att_climb_m_s[climb], q[climb])
        setpoint = AttitudeThrustSetpoint(q_sp, thrust, rates)
        pwm = np.empty((self.n, 4))
        for lqr, idx in self._groups:
            if idx is None:
                pwm[:] = lqr.update(q, st.omega_frd_rad_s, setpoint)
            else:
                sub = AttitudeThrustSetpoint(q_sp[idx], thrust[idx], rates[idx])
                pwm[idx] = lqr.update(q[idx], st.omega_frd_rad_s[idx], sub)
        pwm[kind == DemandKind.OFF] = 1000.0
        pwm[kind == DemandKind.IDLE] = SPIN_ARM_PWM_US
        self.pwm_us = pwm
        self.att_target_q = q_sp
        self.att_target_thrust = np.clip(thrust / self.airframe.max_collective_thrust_n, 0.0, 1.0)
        self.att_target_thrust[(kind == DemandKind.OFF) | (kind == DemandKind.IDLE)] = 0.0
        self.att_target_rates = rates

    def _telemetry(self, t: float) -> None:
        """Every vehicle's telemetry due at `t`, in the order its scheduler gives, then each vehicle's flush.  The
        `agents.encode.BATCHED` messages of unsigned vehicles are encoded per message type for all the vehicles
        due, by `link.batch_codec.FleetEncoder` (the frames pymavlink would pack, each with the sequence number
        its place in the vehicle's frames takes from the vehicle's own counter); everything else, and every
        message of a signed vehicle, one at a time by pymavlink (`stream_message`)."""
        snap = None
        batch = self.batch_telemetry
        batched = E.BATCHED
        # the vehicles whose due messages are all batched, by their due list (at a fleet's usual rates, one or two
        # lists): (rows, first sequence number, first place); a message alone under the key (msgid,)
        plan: dict[tuple, tuple[list, list, list]] = {}
        flush = []
        for i, v in enumerate(self.vehicles):
            due = v.streams.due(t)
            if v.once:
                due = due + v.once
                v.once = []
            ep = v.endpoint
            if due:
                fast = batch and not ep.signing.active
                if fast and batched.keys() >= set(due):
                    key = tuple(due)
                    slot, seq = ep.reserve(len(due))
                    p = plan.get(key)
                    if p is None:
                        p = plan[key] = ([], [], [])
                    p[0].append(i)
                    p[1].append(seq)
                    p[2].append(slot)
                else:
                    for msgid in due:
                        if fast and msgid in batched:
                            slot, seq = ep.reserve()
                            p = plan.get((msgid,))
                            if p is None:
                                p = plan[(msgid,)] = ([], [], [])
                            p[0].append(i)
                            p[1].append(seq)
                            p[2].append(slot)
                            continue
                        if snap is None:
                            snap = self.snapshot(t)
                        msg = stream_message(msgid, snap, i, v)
                        if msg is not None:
                            ep.send(msg)
            if ep.pending():
                flush.append(ep)
        if plan:
            tel = self.fleet_telemetry(t)
            per_msg: dict[int, list] = {}
            for key, (rows, seq0, slot0) in plan.items():
                rows, seq0, slot0 = (np.asarray(a, dtype=np.int64) for a in (rows, seq0, slot0))
                for j, msgid in enumerate(key):
                    per_msg.setdefault(msgid, []).append((rows, (seq0 + j) % 256, slot0 + j))
            for msgid, parts in per_msg.items():
                rows, seqs, slots = (np.concatenate(a) if len(parts) > 1 else a[0] for a in zip(*parts))
                snap = self._encode_batch(msgid, tel, snap, rows, seqs, slots)
        for ep in flush:
            ep.flush(t)

    def _encode_batch(self, msgid: int, tel: FleetTelemetry, snap, rows: np.ndarray, seqs: np.ndarray,
                      slots: np.ndarray):
        """One message type for the vehicles of `rows` at once, each frame put in its vehicle's reserved place
        (`slots`) with its sequence number (`seqs`); a row the batch encoder may not take (E.stream_columns says
        which) is packed by pymavlink in the same place with the same sequence number.  Returns the snapshot
        (built if a row needed it)."""
        vehicles = self.vehicles
        row_list = rows.tolist()
        fields, ok = E.stream_columns(msgid, tel, rows, [vehicles[i] for i in row_list])
        keep = None if ok.all() else np.flatnonzero(ok)
        if keep is None or len(keep):
            sub = fields if keep is None else {f: a[keep] for f, a in fields.items()}
            frames = self._batch_encoder.encode_rows(E.BATCHED[msgid], rows if keep is None else rows[keep],
                                                     seqs if keep is None else seqs[keep], **sub).split()
            idx = range(len(row_list)) if keep is None else keep.tolist()
            slot_list = slots.tolist()
            for j, frame in zip(idx, frames):
                vehicles[row_list[j]].endpoint.place(slot_list[j], frame)
        if keep is not None:
            snap = snap or self.snapshot(tel.t_s)
            for j in np.flatnonzero(~ok).tolist():
                v = vehicles[row_list[j]]
                v.endpoint.place(int(slots[j]), v.endpoint.pack_at(stream_message(msgid, snap, row_list[j], v),
                                                                   int(seqs[j])))
        return snap

    def fleet_telemetry(self, t: float | None = None) -> FleetTelemetry:
        st = self.fleet.state
        return FleetTelemetry.build(
            self.fleet.t_s if t is None else t, st.pos_ned_m, self.home_ned_m, st.vel_ned_m_s,
            self.fleet.acc_ned_m_s2, st.q_wxyz, st.omega_frd_rad_s, self.fleet.pwm_us,
            self.config.home_lat_lon_alt, self.att_target_q, self.att_target_thrust, self.att_target_rates,
            self.battery.voltage_v, self.battery.current_a, self.battery.used_mah, self.battery.remaining_pct,
            self.battery.energy_j)

    def snapshot(self, t: float | None = None) -> TelemetrySnapshot:
        return self.fleet_telemetry(t).snapshot()

    # ---- reporting -------------------------------------------------------------------------------------
    def link_totals(self) -> LinkCounters:
        """Every vehicle's link counters added up."""
        out = LinkCounters()
        for v in self.vehicles:
            out.add(v.endpoint.counters)
        return out

    def close(self) -> None:
        self._poller = None
        for v in self.vehicles:
            try:
                v.endpoint.close()
            except OSError:
                pass


def build_specs(n: int, personalities: Sequence[Personality], sysid_base: int,
                make_transport: Callable[[int], DatagramTransport]) -> list[VehicleSpec]:
    """Vehicle i: sysid `sysid_base` + i, personality i mod len(personalities), its own transport."""
    return [VehicleSpec(sysid_base + i, personalities[i % len(personalities)], make_transport(i)) for i in range(n)]


__all__ = ["SwarmSitl", "SwarmConfig", "VehicleSpec", "build_specs"]
