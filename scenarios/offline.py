"""The offline scenario runner: the same pieces the SITL and the ground station use (sim, the onboard
attitude LQR, the position LQR, the formation law, the planner), closed in one process at the control
rate, deterministic, with no sockets and no wall clock.

Per control period: the leader's reference -> position LQR -> commanded acceleration; every follower's slot
-> formation law (eq. 23) -> commanded acceleration; the exact inversion -> attitude and thrust setpoints;
the onboard attitude LQR -> PWM; the fleet steps.  The followers' law gets the leader's measured position,
velocity and heading, and the leader's commanded acceleration (what the centralized ground station knows).
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Callable

import numpy as np

from flight.attitude import AttitudeLqr, AttitudeThrustSetpoint
from flight.formation import FormationSmc, LeaderState, SlotReference, heading_to_ned
from flight.position import PositionLqr, acceleration_to_attitude_thrust
from model import quaternion as quat
from model.airframe import Airframe
from scenarios.metrics import RunOutcome, compute_metrics
from scenarios.mission import MissionPlan, build_plan
from scenarios.spec import ScenarioSpec
from sim.disturbances import BandLimitedWhiteNoise, DrydenGusts, WindDrag
from sim.fleet import Fleet


@dataclasses.dataclass
class RunLog:
    """Time series of a run, sampled every control period (after each step); K samples."""

    t_s: np.ndarray  # (K,)
    pos_ned_m: np.ndarray  # (K, N, 3)
    vel_ned_m_s: np.ndarray  # (K, N, 3)
    q_wxyz: np.ndarray  # (K, N, 4)
    pwm_us: np.ndarray  # (K, N, 4) paper motor order
    rotor_thrust_n: np.ndarray  # (K, N, 4)
    armed: np.ndarray  # (K, N) bool
    leader_ref_ned_m: np.ndarray  # (K, 3)
    follower_target_ned_m: np.ndarray  # (K, M, 3) the moving slot the law tracks


@dataclasses.dataclass
class RunResult:
    spec: ScenarioSpec
    plan: MissionPlan
    log: RunLog
    metrics: dict
    outcome: RunOutcome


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
        self.position = PositionLqr(self.airframe)
        self.formation = FormationSmc()
        self.armed = np.ones(n, dtype=bool)
        if horizon_steps is None:
            horizon_steps = int(math.ceil(self.plan.t_end_s * spec.control_hz - 1e-9))
        self.horizon_steps = horizon_steps
        ts = np.arange(horizon_steps + 1) * self.fleet.dt_s
        self.ref = self.plan.leader_trajectory.sample_many(ts)
        self.slot_off, self.slot_rate, self.slot_acc = self.plan.slot_reference_many(ts)
        self.follower_target = np.zeros((n - 1, 3))
        self._yaw = np.zeros(n)
        self._acc = np.zeros((n, 3))

    def setpoints(self) -> AttitudeThrustSetpoint:
        k = min(self.fleet.steps, self.horizon_steps)
        st = self.fleet.state
        ref = self.ref
        acc_l = self.position.acceleration(st.pos_ned_m[:1], st.vel_ned_m_s[:1], ref["pos_ned_m"][k:k + 1],
                                           ref["vel_ned_m_s"][k:k + 1], ref["acc_ned_m_s2"][k:k + 1])
        q0 = st.q_wxyz[0]
        yaw_l = math.atan2(2.0 * (q0[0] * q0[3] + q0[1] * q0[2]), 1.0 - 2.0 * (q0[2] * q0[2] + q0[3] * q0[3]))
        acc, yaw = self._acc, self._yaw
        acc[0] = acc_l[0]
        yaw[:] = yaw_l
        yaw[0] = ref["yaw_rad"][k]
        if self.fleet.n > 1:
            leader = LeaderState(st.pos_ned_m[0], st.vel_ned_m_s[0], acc_l[0], yaw_l, ref["yaw_rate_rad_s"][k],
                                 ref["yaw_acc_rad_s2"][k])
            slots = SlotReference(self.slot_off[k], self.slot_rate[k], self.slot_acc[k])
            out = self.formation.update(leader, st.pos_ned_m[1:], st.vel_ned_m_s[1:], slots)
            acc[1:] = out.acc_ned_m_s2
            # p_L + R r_d = p_F + R e, since e = r_d - R^T (p_F - p_L)
            self.follower_target = st.pos_ned_m[1:] + heading_to_ned(yaw_l, out.error_frd_m)
        return acceleration_to_attitude_thrust(acc, yaw, self.airframe, self.position.limits)

    def step(self) -> None:
        sp = self.setpoints()
        st = self.fleet.state
        pwm = self.attitude.update(st.q_wxyz, st.omega_frd_rad_s, sp)
        if self.fleet.t_s >= self.plan.t_land_end_s:
            self.armed &= ~self.fleet.on_ground  # disarm once landed after the mission
            pwm[~self.armed] = 1000.0
        self.fleet.step(pwm)


def run_scenario(spec: ScenarioSpec, *, airframe: Airframe | None = None,
                 progress: Callable[[float, float], None] | None = None) -> RunResult:
    """Fly a scenario offline to its end; returns the log, the metrics and the outcome.

    A KeyboardInterrupt (Ctrl-C) ends the run early with outcome ABORTED and everything flown so far kept."""
    swarm = OfflineSwarm(spec, airframe)
    plan, fleet = swarm.plan, swarm.fleet
    k_steps = swarm.horizon_steps
    n, m = fleet.n, fleet.n - 1
    log = RunLog(t_s=np.zeros(k_steps), pos_ned_m=np.zeros((k_steps, n, 3)), vel_ned_m_s=np.zeros((k_steps, n, 3)),
                 q_wxyz=np.zeros((k_steps, n, 4)), pwm_us=np.zeros((k_steps, n, 4)),
                 rotor_thrust_n=np.zeros((k_steps, n, 4)), armed=np.zeros((k_steps, n), bool),
                 leader_ref_ned_m=swarm.ref["pos_ned_m"][1:k_steps + 1].copy(),
                 follower_target_ned_m=np.zeros((k_steps, m, 3)))
    outcome = None
    last_report = -1.0
    done = 0
    try:
        for k in range(k_steps):
            swarm.step()
            x = fleet.x
            log.t_s[k] = fleet.t_s
            log.pos_ned_m[k] = x[0:3].T
            log.vel_ned_m_s[k] = x[3:6].T
            log.q_wxyz[k] = x[6:10].T
            log.pwm_us[k] = fleet.pwm_us
            log.rotor_thrust_n[k] = fleet.rotor_thrust_n
            log.armed[k] = swarm.armed
            log.follower_target_ned_m[k] = swarm.follower_target
            done = k + 1
            if not np.isfinite(x).all():
                outcome = RunOutcome.NAN_VALUE
                break
            if progress is not None and fleet.t_s - last_report >= 1.0:
                last_report = fleet.t_s
                progress(fleet.t_s, plan.t_end_s)
    except KeyboardInterrupt:  # Ctrl-C: keep what was flown, with the outcome saying so
        outcome = RunOutcome.ABORTED
    if done < k_steps:
        log = _truncate(log, done)
    metrics = metrics_of(spec, plan, log, swarm.airframe, outcome)
    return RunResult(spec, plan, log, metrics, RunOutcome(metrics["outcome"]))


def _truncate(log: RunLog, k: int) -> RunLog:
    return RunLog(**{f.name: getattr(log, f.name)[:k] for f in dataclasses.fields(RunLog)})


def metrics_of(spec: ScenarioSpec, plan: MissionPlan, log: RunLog, airframe: Airframe,
               outcome: RunOutcome | None = None) -> dict:
    yaw_l = quat.yaw_of(log.q_wxyz[:, 0])
    burst = min((nz.t_start_s for nz in spec.noise), default=None) if spec.burst else None
    hover_window = (plan.t_path_end_s + 0.5, plan.t_land_start_s)
    return compute_metrics(t=log.t_s, pos_ned_m=log.pos_ned_m, leader_ref_ned_m=log.leader_ref_ned_m,
                           leader_yaw_rad=yaw_l, slots_frd_m=plan.slot_final_frd_m, pwm_us=log.pwm_us,
                           armed=log.armed, rotor_thrust_n=log.rotor_thrust_n,
                           hover_rotor_thrust_n=airframe.hover_rotor_thrust_n,
                           t_takeoff_end_s=plan.t_takeoff_end_s, t_land_start_s=plan.t_land_start_s,
                           t_land_end_s=plan.t_land_end_s, t_hover_window_s=hover_window, burst_onset_s=burst,
                           outcome=outcome)


def write_outputs(result: RunResult, out_dir: Path, *, plots: bool = True) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    m = dict(result.metrics)
    m["scenario"] = result.spec.name
    m["hover_pwm_predicted_us"] = Airframe().hover_pwm_us
    p = out_dir / "metrics.json"
    p.write_text(json.dumps(m, indent=2) + "\n")
    written.append(p)
    log = result.log
    npz = out_dir / "log.npz"
    np.savez_compressed(npz, **{f.name: getattr(log, f.name) for f in dataclasses.fields(RunLog)})
    written.append(npz)
    if plots:
        from scenarios import plots as plotting

        written += plotting.paper_figures(
            out_dir, t_s=log.t_s, pos_ned_m=log.pos_ned_m, q_wxyz=log.q_wxyz, pwm_us=log.pwm_us,
            leader_ref_ned_m=log.leader_ref_ned_m, follower_target_ned_m=log.follower_target_ned_m,
            title=result.spec.name)
    return written
