"""The offline scenario runner: the same pieces the SITL and the ground station use (sim, the onboard
attitude LQR, the position LQR, the formation law, the planner), closed in one process at the control
rate, deterministic, with no sockets and no wall clock.

Per control period (flight.fleet_control.FleetController.command_fleet, the ground station's control math):
the leader's reference -> position LQR -> commanded acceleration; every follower's slot -> formation law
(eq. 23) -> commanded acceleration; the safety filter (when the scenario has one); the exact inversion ->
attitude and thrust setpoints; the onboard attitude LQR -> PWM; the fleet steps.  The followers' law gets the leader's measured position,
velocity and heading, and the leader's commanded acceleration (what the centralized ground station knows).
"""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np

from flight.attitude import AttitudeLqr, AttitudeThrustSetpoint
from flight.fleet_control import FleetController, SafetyScene, SlotTransition, promoted_shift, reform_after_promotion
from flight.formation import LeaderState, SlotReference
from flight.position import PositionLqr, acceleration_to_attitude_thrust
from flight.safety import UncontrolledVehicles, nearest_on_obstacles
from flight.shapes import formation_slots
from model import quaternion as quat
from model.airframe import Airframe
from model.geometry import heading_to_ned, ned_to_heading
from scenarios.metrics import MetricsStream, RunOutcome, safety_figures
from scenarios.mission import MissionPlan, build_plan
from scenarios.outputs import write_log_npz, write_metrics_json
from scenarios.spec import ScenarioSpec
from sim.disturbances import BandLimitedWhiteNoise, DrydenGusts, WindDrag
from sim.fleet import Fleet


LOG_MAX_VEHICLE_SAMPLES = 500_000
"""log.npz keeps every control period while (periods x vehicles) stays within this (about 85 MB); beyond, every
d-th period (`log_decimation`).  The metrics always see every period."""

CHUNK_STEPS = 256
"""Control periods buffered before they go to the metrics in one call."""


def log_decimation(k_steps: int, n: int, budget: int = LOG_MAX_VEHICLE_SAMPLES) -> int:
    """The d of 'every d-th control period' for a log of k_steps periods of n vehicles."""
    return max(1, math.ceil(k_steps * n / budget))


@dataclasses.dataclass
class RunLog:
    """Time series of a run, sampled after every `every`-th control step (`log_decimation`); K samples."""

    t_s: np.ndarray  # (K,)
    pos_ned_m: np.ndarray  # (K, N, 3)
    vel_ned_m_s: np.ndarray  # (K, N, 3)
    q_wxyz: np.ndarray  # (K, N, 4)
    pwm_us: np.ndarray  # (K, N, 4) paper motor order
    rotor_thrust_n: np.ndarray  # (K, N, 4)
    armed: np.ndarray  # (K, N) bool
    leader_ref_ned_m: np.ndarray  # (K, 3)
    follower_target_ned_m: np.ndarray  # (K, M, 3) the moving slot the law tracks
    safety_changed: np.ndarray  # (K, N) bool: the safety filter changed this vehicle's command since the last row

    @classmethod
    def empty(cls, k: int, n: int, leader_ref_ned_m: np.ndarray) -> "RunLog":
        return cls(t_s=np.zeros(k), pos_ned_m=np.zeros((k, n, 3)), vel_ned_m_s=np.zeros((k, n, 3)),
                   q_wxyz=np.zeros((k, n, 4)), pwm_us=np.zeros((k, n, 4)), rotor_thrust_n=np.zeros((k, n, 4)),
                   armed=np.zeros((k, n), bool), leader_ref_ned_m=leader_ref_ned_m,
                   follower_target_ned_m=np.zeros((k, n - 1, 3)), safety_changed=np.zeros((k, n), bool))


@dataclasses.dataclass
class RunResult:
    spec: ScenarioSpec
    plan: MissionPlan
    log: RunLog
    metrics: dict
    outcome: RunOutcome
    wall_s: float = 0.0
    """Wall time of the run (plan, flight and metrics)."""


def build_disturbances(spec: ScenarioSpec, n: int) -> list:
    out: list = []
    for i, nz in enumerate(spec.noise):
        out.append(BandLimitedWhiteNoise(n, channel=nz.channel, power=nz.power_si(), sample_time_s=nz.sample_time_s,
                                         axis=nz.axis, t_start_s=nz.t_start_s, t_end_s=nz.t_end_s,
                                         vehicles=nz.vehicles, common=nz.common, seed=nz.seed + 1000 * i))
    if spec.wind is not None:
        w = spec.wind
        gusts = (DrydenGusts(n, sigma_m_s=w.gust_sigma_m_s, length_scale_m=w.gust_length_m, seed=w.seed)
                 if w.gust_sigma_m_s is not None else None)
        out.append(WindDrag(n, w.wind_ned_m_s, drag_n_per_m_s=w.drag_n_per_m_s, gusts=gusts))
    return out


class OfflineSwarm:
    """Leader (vehicle 0) and followers closed in one process; `step()` advances one control period.

    The leader's reference and the followers' slots are tabulated once for every control period of the
    mission (`horizon_steps`), so a step costs only the control laws and the physics.
    """

    def __init__(self, spec: ScenarioSpec, airframe: Airframe | None = None, horizon_steps: int | None = None) -> None:
        self.spec = spec
        self.airframe = airframe or Airframe()
        self.plan = build_plan(spec)
        n = spec.n_vehicles
        self.fleet = Fleet(n, self.airframe, physics_hz=spec.physics_hz, control_hz=spec.control_hz,
                           pos0_ned_m=self.plan.spawn_ned_m, disturbances=build_disturbances(spec, n))
        self.attitude = AttitudeLqr(self.airframe)
        self.control = FleetController(self.airframe, safety=spec.safety_filter(self.airframe))
        self.armed = np.ones(n, dtype=bool)
        if horizon_steps is None:
            horizon_steps = int(math.ceil(self.plan.t_end_s * spec.control_hz - 1e-9))
        self.horizon_steps = horizon_steps
        ts = np.arange(horizon_steps + 1) * self.fleet.dt_s
        self.ref = self.plan.leader_trajectory.sample_many(ts)
        self.slot_s, self.slot_ds, self.slot_dds = self.plan.slot_profile_many(ts)
        self.follower_target = np.zeros((n - 1, 3))
        self.safety_changed = np.zeros(n, dtype=bool)
        """Vehicles whose command the filter changed since `safety_changed` was last cleared (by the log)."""
        self.silence: _Silence | None = None
        """A vehicle fallen silent (the spec's [[events]]): from then on the fleet is commanded as the ground
        station commands it after a loss (promotion, re-formation, the silent vehicle an obstacle)."""
        self.promotions: list[tuple[float, int, int]] = []
        """(mission time, vehicle silenced, vehicle promoted), indices from 0."""
        self._failsafe = PositionLqr(self.airframe)

    def _silence_due(self, t_s: float) -> bool:
        ev = next((e for e in self.spec.events if e.kind == "silence" and t_s >= e.t_s), None)
        if ev is None or self.fleet.n < 2:
            return False
        st = self.fleet.state
        j = ev.vehicle
        k = min(self.fleet.steps, self.horizon_steps)
        live = [i for i in range(self.fleet.n) if i != j]
        sil = _Silence(j, t_s, st.pos_ned_m[j].copy(), st.vel_ned_m_s[j].copy(), ev.land_after_s, live[0], live[1:])
        if j == 0:  # the leader: the first follower leads the rest of the trajectory, shifted to where it is
            sil.shift_ned_m = promoted_shift(st.pos_ned_m[sil.leader], self.ref["pos_ned_m"][k])
            self.promotions.append((t_s, j, sil.leader))
            m = len(sil.followers)
            if m:
                shape = formation_slots(self.spec.shape, m, self.spec.spacing_m).offset_frd_m
                yaw = float(self.ref["yaw_rad"][k])
                cur = ned_to_heading(yaw, st.pos_ned_m[sil.followers] - st.pos_ned_m[sil.leader])
                was = self.plan.reshape_reference(t_s)  # the slots flown until now (as `setpoints`)
                if was is None:
                    was = self.plan.slot_reference_at(self.slot_s[k], self.slot_ds[k], self.slot_dds[k])
                row = np.array(sil.followers) - 1  # (follower i flies row i - 1)
                kept = was.offset_frd_m[row] - was.offset_frd_m[sil.leader - 1]
                sil.transition, _ = reform_after_promotion(cur, kept, shape, t_s, self.spec.spread_v_max_m_s,
                                                           self.spec.spread_a_max_m_s2, self.plan.t_land_start_s)
        else:
            sil.leader, sil.followers = 0, [i for i in range(1, self.fleet.n) if i != j]
        self.silence = sil
        return True

    def _after_silence(self, k: int) -> AttitudeThrustSetpoint:
        """One period after a vehicle fell silent: it holds where it was on its own failsafe (then lands); the
        others fly as the ground station flies them, with it an obstacle of growing uncertainty."""
        sil, st, ref, c = self.silence, self.fleet.state, self.ref, self.control
        t = k * self.fleet.dt_s
        n = self.fleet.n
        acc_sp = AttitudeThrustSetpoint(np.zeros((n, 4)), np.zeros(n), None)
        live = np.array([sil.leader] + sil.followers)
        others = UncontrolledVehicles(sil.pos_ned_m[None], sil.vel_ned_m_s[None], np.array([t - sil.t_s]),
                                      land_s=np.array([sil.land_after_s]), ground_z_ned_m=np.zeros(1))
        scene = SafetyScene(st.pos_ned_m[live], st.vel_ned_m_s[live], np.array([0]), others)
        l = sil.leader
        yaw_l = float(quat.yaw_of(st.q_wxyz[l]))
        if sil.vehicle == 0:
            p_ref = ref["pos_ned_m"][k] + sil.shift_ned_m
        else:
            p_ref = ref["pos_ned_m"][k]
        sp = c.track(st.pos_ned_m[l:l + 1], st.vel_ned_m_s[l:l + 1], p_ref[None], ref["vel_ned_m_s"][k:k + 1],
                     ref["acc_ned_m_s2"][k:k + 1], np.array([ref["yaw_rad"][k]]), scene=scene)
        self._put(acc_sp, [l], sp, c.last_changed)
        acc_l = c.position.acceleration(st.pos_ned_m[l:l + 1], st.vel_ned_m_s[l:l + 1], p_ref[None],
                                        ref["vel_ned_m_s"][k:k + 1], ref["acc_ned_m_s2"][k:k + 1])[0]
        if sil.followers:
            f = sil.followers
            if sil.transition is not None:
                slots = sil.transition.reference(t)
            else:
                full = self.plan.slot_reference_at(self.slot_s[k], self.slot_ds[k], self.slot_dds[k])
                rows = np.array(f) - 1
                slots = SlotReference(full.offset_frd_m[rows],
                                      None if full.rate_frd_m_s is None else np.broadcast_to(full.rate_frd_m_s, full.offset_frd_m.shape)[rows],
                                      None if full.acc_frd_m_s2 is None else np.broadcast_to(full.acc_frd_m_s2, full.offset_frd_m.shape)[rows])
            m = len(f)
            leader = LeaderState(st.pos_ned_m[l], st.vel_ned_m_s[l], acc_l, np.full(m, yaw_l),
                                 np.full(m, ref["yaw_rate_rad_s"][k]), np.full(m, ref["yaw_acc_rad_s2"][k]))
            scene_f = dataclasses.replace(scene, rows=np.arange(1, m + 1))
            sp_f, out = c.follow(leader, st.pos_ned_m[f], st.vel_ned_m_s[f], slots, scene=scene_f)
            self._put(acc_sp, f, sp_f, c.last_changed)
        # the silent vehicle on its own failsafe: hold where it fell silent, then descend at 0.5 m/s
        j = sil.vehicle
        hold = sil.pos_ned_m.copy()
        t_land = t - sil.t_s - sil.land_after_s
        vz = 0.0
        if t_land > 0:
            hold[2] = min(hold[2] + 0.5 * t_land, 0.0)
            vz = 0.5 if hold[2] < 0.0 else 0.0
        a = self._failsafe.acceleration(st.pos_ned_m[j:j + 1], st.vel_ned_m_s[j:j + 1], hold[None],
                                        np.array([[0.0, 0.0, vz]]), np.zeros((1, 3)))
        sp_j = acceleration_to_attitude_thrust(a, np.array([quat.yaw_of(st.q_wxyz[j])]), self.airframe,
                                               self._failsafe.limits)
        self._put(acc_sp, [j], sp_j, np.zeros(1, bool))
        return acc_sp

    def _put(self, into: AttitudeThrustSetpoint, idx, sp: AttitudeThrustSetpoint, changed) -> None:
        into.q_wxyz[idx] = sp.q_wxyz
        into.thrust_n[idx] = sp.thrust_n
        if changed is not None and len(changed) == len(idx):
            self.safety_changed[idx] |= changed

    def setpoints(self) -> AttitudeThrustSetpoint:
        k = min(self.fleet.steps, self.horizon_steps)
        if self.silence is not None or self._silence_due(k * self.fleet.dt_s):
            return self._after_silence(k)
        st = self.fleet.state
        ref = self.ref
        q0 = st.q_wxyz[0]
        yaw_l = math.atan2(2.0 * (q0[0] * q0[3] + q0[1] * q0[2]), 1.0 - 2.0 * (q0[2] * q0[2] + q0[3] * q0[3]))
        slots = None
        if self.fleet.n > 1:
            slots = self.plan.reshape_reference(k * self.fleet.dt_s) if self.plan.reshapes else None
            if slots is None:
                slots = self.plan.slot_reference_at(self.slot_s[k], self.slot_ds[k], self.slot_dds[k])
        sp, out = self.control.command_fleet(st.pos_ned_m, st.vel_ned_m_s, ref["pos_ned_m"][k:k + 1],
                                             ref["vel_ned_m_s"][k:k + 1], ref["acc_ned_m_s2"][k:k + 1],
                                             ref["yaw_rad"][k], ref["yaw_rate_rad_s"][k], ref["yaw_acc_rad_s2"][k],
                                             yaw_l, slots)
        if out is not None:
            # p_L + R r_d = p_F + R e, since e = r_d - R^T (p_F - p_L)
            self.follower_target = st.pos_ned_m[1:] + heading_to_ned(yaw_l, out.error_frd_m)
        self.safety_changed |= self.control.last_changed
        return sp

    def step(self) -> None:
        sp = self.setpoints()
        st = self.fleet.state
        pwm = self.attitude.update(st.q_wxyz, st.omega_frd_rad_s, sp)
        if self.fleet.t_s >= self.plan.t_land_end_s:
            self.armed &= ~self.fleet.on_ground  # disarm once landed after the mission
            pwm[~self.armed] = 1000.0
        self.fleet.step(pwm)


@dataclasses.dataclass
class _Silence:
    vehicle: int
    t_s: float
    pos_ned_m: np.ndarray
    """Its state when it fell silent: the others' obstacle (flight.safety carries it forward)."""
    vel_ned_m_s: np.ndarray
    land_after_s: float
    leader: int
    followers: list[int]
    shift_ned_m: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    transition: SlotTransition | None = None


def run_scenario(spec: ScenarioSpec, *, airframe: Airframe | None = None,
                 progress: Callable[[float, float], None] | None = None,
                 log_max_vehicle_samples: int = LOG_MAX_VEHICLE_SAMPLES) -> RunResult:
    """Fly a scenario offline to its end; returns the log, the metrics and the outcome.

    The metrics see every control period as it is flown (`MetricsStream`); the log keeps every d-th one
    (`log_decimation`), so memory grows as O(N) per period.  A KeyboardInterrupt (Ctrl-C) or running out of
    memory ends the run early with outcome ABORTED (and `metrics["aborted_by"]` saying which), everything
    flown so far kept."""
    wall0 = time.perf_counter()
    swarm = OfflineSwarm(spec, airframe)
    plan, fleet = swarm.plan, swarm.fleet
    k_steps = swarm.horizon_steps
    n = fleet.n
    every = log_decimation(k_steps, n, log_max_vehicle_samples)
    log = RunLog.empty((k_steps + every - 1) // every, n, swarm.ref["pos_ned_m"][1:k_steps + 1:every].copy())
    stream = metrics_stream(spec, plan, swarm.airframe, capacity=k_steps)
    chunk = _Chunk(min(CHUNK_STEPS, max(k_steps, 1)), n)
    cylinders, boxes = spec.static_obstacles()
    min_obstacle_m = math.inf
    outcome = None
    aborted_by = None
    last_report = -1.0
    done = rows = 0
    try:
        for k in range(k_steps):
            swarm.step()
            x = fleet.x
            chunk.put(fleet, swarm.armed)
            if k % every == 0:
                log.t_s[rows] = fleet.t_s
                log.pos_ned_m[rows] = x[0:3].T
                log.vel_ned_m_s[rows] = x[3:6].T
                log.q_wxyz[rows] = x[6:10].T
                log.pwm_us[rows] = fleet.pwm_us
                log.rotor_thrust_n[rows] = fleet.rotor_thrust_n
                log.armed[rows] = swarm.armed
                log.follower_target_ned_m[rows] = swarm.follower_target
                log.safety_changed[rows] = swarm.safety_changed
                swarm.safety_changed[:] = False
                rows += 1
            if cylinders or boxes:
                min_obstacle_m = min(min_obstacle_m, float(nearest_on_obstacles(x[0:3].T, cylinders, boxes)[1].min()))
            done = k + 1
            if chunk.full():
                chunk.flush(stream, swarm.ref["pos_ned_m"])
            if not np.isfinite(x).all():
                outcome = RunOutcome.NAN_VALUE
                break
            if progress is not None and fleet.t_s - last_report >= 1.0:
                last_report = fleet.t_s
                progress(fleet.t_s, plan.t_end_s)
    except KeyboardInterrupt:  # Ctrl-C: keep what was flown, with the outcome saying so
        outcome, aborted_by = RunOutcome.ABORTED, "interrupt"
    except MemoryError:
        outcome, aborted_by = RunOutcome.ABORTED, "out of memory"
    chunk.flush(stream, swarm.ref["pos_ned_m"], upto=done)
    if rows < log.t_s.shape[0]:
        log = _truncate(log, rows)
    metrics = stream.result(outcome)
    stats = swarm.control.stats
    metrics.update(safety_figures(enabled=swarm.control.safety is not None, r_safe_m=spec.r_safe_for(swarm.airframe),
                                  updates=stats.updates, changed=stats.changed, max_change_m_s2=stats.max_change_m_s2,
                                  min_obstacle_distance_m=min_obstacle_m if cylinders or boxes else None))
    metrics["sim_duration_s"] = done * fleet.dt_s
    if spec.events:
        metrics["promotions"] = [{"t_s": t, "lost": a + 1, "promoted": b + 1} for t, a, b in swarm.promotions]
    if aborted_by is not None:
        metrics["aborted_by"] = aborted_by
    return RunResult(spec, plan, log, metrics, metrics["outcome"], time.perf_counter() - wall0)


class _Chunk:
    """The last few control periods, as the metrics need them, until they go to the stream in one call."""

    def __init__(self, size: int, n: int) -> None:
        self.t_s = np.zeros(size)
        self.pos_ned_m = np.zeros((size, n, 3))
        self.leader_q_wxyz = np.zeros((size, 4))
        self.pwm_us = np.zeros((size, n, 4))
        self.rotor_thrust_n = np.zeros((size, n, 4))
        self.armed = np.zeros((size, n), bool)
        self.count = 0
        self.first_step = 0  # the control step of row 0

    def put(self, fleet: Fleet, armed: np.ndarray) -> None:
        i = self.count
        x = fleet.x
        self.t_s[i] = fleet.t_s
        self.pos_ned_m[i] = x[0:3].T
        self.leader_q_wxyz[i] = x[6:10, 0]
        self.pwm_us[i] = fleet.pwm_us
        self.rotor_thrust_n[i] = fleet.rotor_thrust_n
        self.armed[i] = armed
        self.count = i + 1

    def full(self) -> bool:
        return self.count == self.t_s.shape[0]

    def flush(self, stream: MetricsStream, leader_ref_ned_m: np.ndarray, upto: int | None = None) -> None:
        """Hand the buffered periods to the stream; `upto` (periods flown in all) drops a period cut short."""
        b = self.count if upto is None else min(self.count, upto - self.first_step)
        if b > 0:
            k0 = self.first_step
            stream.add(t=self.t_s[:b], pos_ned_m=self.pos_ned_m[:b], leader_ref_ned_m=leader_ref_ned_m[k0 + 1:k0 + 1 + b],
                       leader_yaw_rad=quat.yaw_of(self.leader_q_wxyz[:b]), pwm_us=self.pwm_us[:b],
                       armed=self.armed[:b], rotor_thrust_n=self.rotor_thrust_n[:b])
        self.first_step += self.count
        self.count = 0


def _truncate(log: RunLog, k: int) -> RunLog:
    return RunLog(**{f.name: getattr(log, f.name)[:k] for f in dataclasses.fields(RunLog)})


def metrics_stream(spec: ScenarioSpec, plan: MissionPlan, airframe: Airframe, capacity: int) -> MetricsStream:
    """The metrics of a scenario's run, fed period by period."""
    burst = min((nz.t_start_s for nz in spec.noise), default=None) if spec.burst else None
    hover_window = (plan.t_path_end_s + 0.5, plan.t_land_start_s)
    return MetricsStream(capacity=capacity, n_vehicles=spec.n_vehicles, slots_frd_m=plan.slot_end_frd_m,
                         hover_rotor_thrust_n=airframe.hover_rotor_thrust_n, t_takeoff_end_s=plan.t_takeoff_end_s,
                         t_land_start_s=plan.t_land_start_s, t_land_end_s=plan.t_land_end_s,
                         t_hover_window_s=hover_window, burst_onset_s=burst, t_motion_end_s=plan.t_motion_end_s)


def write_outputs(result: RunResult, out_dir: Path, *, plots: bool = True) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    m = dict(result.metrics)
    m["scenario"] = result.spec.name
    m["hover_pwm_predicted_us"] = Airframe().hover_pwm_us
    m["wall_s"] = result.wall_s
    written.append(write_metrics_json(out_dir, m))
    log = result.log
    written.append(write_log_npz(out_dir, log, compressed=False))
    if plots:
        from scenarios import plots as plotting

        written += plotting.paper_figures(
            out_dir, t_s=log.t_s, pos_ned_m=log.pos_ned_m, q_wxyz=log.q_wxyz, pwm_us=log.pwm_us,
            leader_ref_ned_m=log.leader_ref_ned_m, follower_target_ned_m=log.follower_target_ned_m,
            title=result.spec.name, safety_changed=log.safety_changed, obstacles=sum(result.spec.static_obstacles(), ()))
    return written
