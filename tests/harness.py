"""The deterministic harness: the real vehicle firmware (agents.SwarmSitl: physics, onboard attitude LQR,
personalities) and the real ground station (gcs Station + Mission) wired by an in-memory MAVLink byte link
(link.MemoryNetwork) and stepped in turn, with no sockets and no wall clock.  Every frame goes through
pymavlink's real encoding and decoding on both sides, so a scenario flown here is an exact regression of what
flies over UDP, minus the network's timing.

It lives in tests/ because it is the one place allowed to import both agents and gcs.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from agents.personality import PERSONALITIES
from agents.swarm import SwarmConfig, SwarmSitl, VehicleSpec
from gcs.link import GcsLink, TlogWriter
from gcs.mission import Mission, MissionConfig
from gcs.station import Station
from link.impair import Impairment, ImpairedTransport
from link.signing import Signing
from link.transport import MemoryNetwork
from scenarios.mission import build_plan
from scenarios.offline import build_disturbances
from scenarios.spec import ScenarioSpec
from tests.clock import SimClock

GCS_ADDRESS = ("gcs", 14550)
SIGNING_EPOCH_UNIX_S = 1.75e9
"""The Unix time of simulated t = 0 for the signing clocks (both sides: the harness has no wall clock)."""
_SAME = object()


@dataclasses.dataclass
class Harness:
    swarm: SwarmSitl
    station: Station
    mission: Mission | None
    """None when built without one (a test that drives the station itself: the console)."""
    clock: SimClock
    network: MemoryNetwork
    positions: list
    times: list = dataclasses.field(default_factory=list)
    """The simulated time of each row of `positions`."""
    cut_sysids: set = dataclasses.field(default_factory=set)
    """The vehicles whose link `cut` has cut."""
    _deliver: object = None

    def run(self, t_max_s: float, *, record_every: int = 4, before_step=None) -> np.ndarray:
        """Step vehicles and ground station in turn until the mission ends or t_max_s of simulated time
        (`before_step(k)`, if given, runs before each step: a test's injections)."""
        steps = int(t_max_s * self.swarm.config.control_hz)
        for k in range(steps):
            if before_step is not None:
                before_step(k)
            self.swarm.step()
            self.clock.t = self.swarm.t_s
            self.mission.step(self.station.poll())
            if k % record_every == 0:
                self.positions.append(self.swarm.fleet.state.pos_ned_m.copy())
                self.times.append(self.swarm.t_s)
            if self.mission.finished:
                break
        return np.array(self.positions)

    def armed(self) -> list[bool]:
        """What each simulated vehicle's own firmware says (not the ground station's view)."""
        return [v.armed for v in self.swarm.vehicles]

    def cut(self, sysid: int, lost: bool = True) -> None:
        """From now on the network drops every frame from and to vehicle `sysid` (a vehicle lost: silent and
        deaf; its own GCS-loss failsafe then lands it); `lost=False` gives its link back."""
        if self._deliver is None:
            self._deliver = deliver = self.network._deliver
            cut = self.cut_sysids

            def lossy(data, src, dst):
                return True if any(("veh", 18570 + s - 1) in (src, dst) for s in cut) else deliver(data, src, dst)

            self.network._deliver = lossy
        (self.cut_sysids.add if lost else self.cut_sysids.discard)(sysid)

    def close(self) -> None:
        self.station.close()
        self.swarm.close()

    def true_metrics(self) -> dict:
        """The mission's metrics (gcs.report) on the simulated truth (`true_log`)."""
        from gcs import report

        return report.compute(self.mission, self.true_log())

    def true_log(self):
        """The ground station's log (gcs.report.build_log) with the simulated truth (`positions`, linearly
        interpolated onto the report's grid) instead of the telemetry the ground station recorded: on a lossy
        uplink the recording holds a vehicle's last sample through each lost one, and counts its motion meanwhile
        as error.  Positions go into the ground station's frame per vehicle (its origin from HOME_POSITION minus
        the vehicle's home), simulated time onto fleet time by the leader's clock offset.

        The leader's reference and heading likewise: the report holds the last one the commander used (one per
        command, at the time the command was made for), so a command the uplink's loss skipped, or one made for
        a time off the grid (a compensated latency, jitter), left the truth compared with a reference one period
        old (a perfect link's figures too: 0.30 cm for the leader instead of 0.26).  Here each grid instant gets
        the reference at that instant, linear between the exact points the commander sampled (20 ms apart: an
        error of a dt^2 / 8, microns)."""
        from gcs import report

        m = self.mission
        log = report.build_log(m)
        fleet = m.st.fleet
        lead = fleet.vehicles[log.sysids[0]]
        t = np.array(self.times) - (lead.clock_offset_s or 0.0) - m.t0_s  # the leader's clock is fleet time's
        rows = [sid - 1 for sid in log.sysids]
        off = np.array([fleet.origin_ned_m[fleet.vehicles[sid].slot] for sid in log.sysids]) \
            - self.swarm.home_ned_m[rows]
        truth = np.array(self.positions)[:, rows]
        pos = np.stack([np.stack([np.interp(log.t_s, t, truth[:, j, c]) for c in range(3)], axis=1)
                        for j in range(len(rows))], axis=1) + off
        ref, yaw = log.leader_ref_ned_m.copy(), log.leader_yaw_rad.copy()
        if m.rec.leader_ref:
            r = np.array([row[:5] for row in m.rec.leader_ref], dtype=float)
            r = r[np.argsort(r[:, 0], kind="stable")]
            inside = (log.t_s >= r[0, 0]) & (log.t_s <= r[-1, 0])  # before the first: the plan's start, as built
            for c in range(3):
                ref[inside, c] = np.interp(log.t_s[inside], r[:, 0], r[:, 1 + c])
            yaw[inside] = np.interp(log.t_s[inside], r[:, 0], np.unwrap(r[:, 4]))
        return dataclasses.replace(log, pos_ned_m=pos, leader_ref_ned_m=ref, leader_yaw_rad=yaw)


def build(spec: ScenarioSpec, *, personalities: list[str] | None = None, tlog_path=None,
          mission_config: MissionConfig | None = None, param_overrides: dict | None = None,
          signing_key: bytes | None = None, gcs_signing_key=_SAME, allow_unsigned: bool = False,
          unsigned_vehicles: tuple[int, ...] = (), with_mission: bool = True,
          link_impair: tuple[Impairment | None, Impairment | None] | None = None, impair_seed: int = 0,
          extra_spawn_ned_m=()) -> Harness:
    """`signing_key`: every vehicle (but the sysids in `unsigned_vehicles`) and the ground station sign with it
    (`gcs_signing_key` gives the ground station another, or None for none); their signing clocks are
    SIGNING_EPOCH_UNIX_S + simulated time.  `link_impair` (up, down): every vehicle's link passes a
    link.impair.ImpairedTransport (in the vehicles' simulated time, one seeded stream per vehicle;
    `transport.outage(until_s)` cuts it), up = vehicle -> ground station.  `extra_spawn_ned_m`: more vehicles
    than the scenario needs (sysids after its own), one per pad given."""
    net = MemoryNetwork()
    clock = SimClock()
    spawn_ned_m = np.vstack([build_plan(spec).spawn_ned_m, *[np.reshape(p, (1, 3)) for p in extra_spawn_ned_m]])
    n = len(spawn_ned_m)
    names = personalities or ["ardupilot"] * n
    swarm_box: list = []

    def vehicle_clock() -> float:
        return SIGNING_EPOCH_UNIX_S + (swarm_box[0].t_s if swarm_box else 0.0)

    def vehicle_signing(sysid: int) -> Signing | None:
        if signing_key is None or sysid in unsigned_vehicles:
            return None
        return Signing(signing_key, clock=vehicle_clock)

    def transport(i: int):
        inner = net.endpoint(("veh", 18570 + i))
        if link_impair is None:
            return inner
        return ImpairedTransport(inner, send=link_impair[0], receive=link_impair[1],
                                 clock=lambda: swarm_box[0].t_s if swarm_box else 0.0, seed=impair_seed, stream=1 + i)

    specs = [VehicleSpec(sysid=1 + i, personality=PERSONALITIES[names[i % len(names)]], transport=transport(i),
                         signing=vehicle_signing(1 + i)) for i in range(n)]
    swarm = SwarmSitl(specs, config=SwarmConfig(control_hz=spec.control_hz, physics_hz=spec.physics_hz,
                                                gcs_address=GCS_ADDRESS, param_overrides=param_overrides or {}),
                      pos0_ned_m=spawn_ned_m, disturbances=build_disturbances(spec, n))
    swarm_box.append(swarm)
    tlog = TlogWriter(tlog_path, wall_clock=clock) if tlog_path is not None else None
    gcs_key = signing_key if gcs_signing_key is _SAME else gcs_signing_key
    gcs_signing = (Signing(gcs_key, clock=lambda: SIGNING_EPOCH_UNIX_S + clock.t, allow_unsigned=allow_unsigned)
                   if gcs_key is not None else None)
    station = Station(GcsLink.open([f"mem:{GCS_ADDRESS[0]}:{GCS_ADDRESS[1]}"], network=net, tlog=tlog,
                                   signing=gcs_signing), wall_clock=clock)
    # the in-memory link delivers within a control period: no link allowance in the safety filter
    mission = (Mission(station, spec, mission_config or MissionConfig(control_hz=50.0, safety_link_delay_s=0.0))
               if with_mission else None)
    return Harness(swarm, station, mission, clock, net, [])
