"""paper-s1 through bad radio links (link.impair) in the deterministic harness: the real firmware and the real
ground station, every vehicle's link impaired both ways in simulated time, seeded; latency compensation and gap
bridging (gcs.compensation), the loss-aware heartbeat and patience (gcs.quality); a total outage; a vehicle
killed and restarted with its sysid, rejoining the formation.

The formation figures are computed on the simulated truth (`Harness.true_metrics`): the ground station's own
recording holds a vehicle's last sample through each one the uplink lost, and counts the motion meanwhile as
error (its figures are printed beside)."""
from __future__ import annotations

import numpy as np
import pytest

from agents.personality import PERSONALITIES
from agents.swarm import SwarmConfig, SwarmSitl, VehicleSpec
from gcs import report
from link.impair import Impairment, parse_spec
from link.signing import Signing, timestamp_at
from scenarios.metrics import formation_targets
from scenarios.mission import build_plan
from scenarios.spec import load
from tests import harness

REJOIN_KEY = bytes(range(32))

TARGET_1 = "loss=0.2,delay=50ms,jitter=10ms"
TARGET_2 = "loss=0.4,delay=100ms,jitter=20ms,dup=0.01,reorder=0.05"


def fly(spec_text: str, seed: int = 0, t_max_s: float = 120.0, before_step=None, name: str = "paper-s1"):
    imp = parse_spec(spec_text)
    h = harness.build(load(name), link_impair=(imp, imp), impair_seed=seed)
    h.run(t_max_s, record_every=1, before_step=before_step)
    return h


def fly_complete(spec_text: str):
    """A whole flight that must COMPLETE with no vehicle lost; (harness, truth figures, telemetry figures)."""
    h = fly(spec_text)
    truth, telemetry = figures(h)
    m = h.mission
    assert m.succeeded and telemetry["outcome"] == "COMPLETE" and m.lost_ever == [], (m.error, m.events[-4:])
    return h, truth, telemetry


def figures(h) -> tuple[dict, dict]:
    telemetry = report.compute(h.mission, report.build_log(h.mission))
    truth = h.true_metrics()
    cm = {k: round(100 * (truth[k] or np.nan), 2) for k in ("formation_rms_m", "formation_max_m",
                                                          "leader_tracking_rms_m")}
    tcm = {k: round(100 * (telemetry[k] or np.nan), 2) for k in cm}
    fcm = {k: round(100 * (telemetry[k] or np.nan), 2) for k in ("formation_rms_fresh_m", "formation_max_fresh_m")}
    print(f"\ntruth (cm) {cm}; the GCS's telemetry (cm) {tcm}, at fresh samples only {fcm}; outcome "
          f"{telemetry['outcome']}")
    return truth, telemetry


@pytest.mark.timeout(120)
def test_an_impaired_flight_is_bit_exact_across_runs():
    spec = "loss=0.2,delay=50ms,jitter=10ms,dup=0.01,reorder=0.05,burst=0.02:0.5,rate=250kbit"
    # 20 s: under this impairment (seeded: each datagram offered draws its fate) the set-up ended at 5.6 s until
    # the ground station sent TIMESYNC (75b8fcc); its few more datagrams shift every later draw, and this seed's
    # set-up now ends at 9.7 s (with no request but the first: 6.8 s), so the flight begins after 14 s
    a, b = fly(spec, seed=3, t_max_s=20.0), fly(spec, seed=3, t_max_s=20.0)
    assert np.array_equal(np.array(a.positions), np.array(b.positions))
    assert a.mission.events == b.mission.events and a.mission.commands_sent == b.mission.commands_sent
    assert a.mission.phase.value == "fly" and a.swarm.t_s >= 19.9  # it flew (the seed matters: test_link_impair)
    for h in (a, b):
        h.close()


@pytest.mark.timeout(120)
def test_20_percent_loss_50_ms_and_10_ms_jitter_both_ways():
    h, truth, telemetry = fly_complete(TARGET_1)
    m = h.mission
    # the latency was measured from the attitude-target echoes: 50 ms each way and a firmware tick
    assert all(0.09 <= e.tau_s <= 0.13 for e in m.commander.comp.latency.values()), {s: e.tau_s for s, e in
                                                                          m.commander.comp.latency.items()}
    assert truth["formation_rms_m"] <= 0.010 and truth["formation_max_m"] <= 0.03
    assert truth["leader_tracking_rms_m"] <= 0.005  # the target (seeds 0..3: bench_impair --targets)
    # the ground station's own figures, at the instants its leader's and follower's samples are fresh (its held
    # samples count the motion since the lost one as error: 0.63 / 4.18 cm here): within the target too, which
    # the real processes' flights can be read against (bench/bench_impair_realtime.py)
    assert telemetry["formation_rms_fresh_m"] <= 0.010 and telemetry["formation_max_fresh_m"] <= 0.03
    assert telemetry["formation_max_fresh_m"] < telemetry["formation_max_m"]
    h.close()


@pytest.mark.timeout(120)
def test_40_percent_loss_100_ms_20_ms_jitter_duplication_and_reordering():
    h, truth, _ = fly_complete(TARGET_2)
    assert truth["formation_rms_m"] <= 0.03
    # not the target but a regression bound: with the leader's lost samples not bridged (the fleet time
    # stood still through them, gcs.fleet.Fleet.now_s) its height swung by 14 cm, leader RMS 10.5 cm on this seed
    # (0.82-2.67 cm over seeds 0-3 since: python -m bench.bench_impair --targets)
    assert truth["leader_tracking_rms_m"] <= 0.02
    assert h.station.link_loss() > 0.3  # the ground station saw the loss, and beat and waited accordingly
    h.close()


@pytest.mark.timeout(60)
def test_300_ms_each_way_the_setup_follows_the_measured_round_trip():
    """0.6 s of round trip, longer than the procedures' 0.5 s resend: a parameter read was answered twice and the
    second answer taken for the PARAM_SET's echo ("refused GUID_OPTIONS=8 (echoed 0)").  Now the resends wait for
    the round trip measured (gcs.quality.RoundTrip) and a late answer is no refusal: set up and armed."""
    h = fly("delay=300ms,jitter=60ms", t_max_s=8.0)
    m = h.mission
    assert m.error is None and m.phase.value in ("arm", "fly"), (m.error, m.events[-3:])
    # measured in fleet time (the newest sample heard, itself late by the uplink's delay less its jitter)
    assert all(0.5 <= rt.srtt_s <= 0.75 and rt.interval_s(0.5) > 0.6 and rt.samples >= 5
               for rt in h.station.round_trips.values()), \
        {s: (rt.srtt_s, rt.samples) for s, rt in h.station.round_trips.items()}
    h.close()


@pytest.mark.timeout(120)
def test_a_half_second_total_outage_mid_path():
    state: dict = {}
    holder: list = []

    def before(k):
        m = holder[0].mission
        if m.plan is not None and "t" not in state and m.phase.value == "fly" \
                and m.mission_time() >= 0.5 * (m.plan.t_path_start_s + m.plan.t_path_end_s):
            state["t"] = m.mission_time()
            for v in holder[0].swarm.vehicles:
                v.endpoint.transport.outage(holder[0].swarm.t_s + 0.5)

    h = harness.build(load("paper-s1"), link_impair=(Impairment(), Impairment()))
    holder.append(h)
    h.run(120.0, record_every=1, before_step=before)
    m = h.mission
    assert "t" in state and m.succeeded and m.lost_ever == []  # no false loss
    log = h.true_log()
    err_f = np.linalg.norm(log.pos_ned_m[:, 1:] - formation_targets(log.pos_ned_m[:, 0], log.leader_yaw_rad,
                                                                     m.plan.slot_end_frd_m), axis=2).max(axis=1)
    err_l = np.linalg.norm(log.pos_ned_m[:, 0] - log.leader_ref_ned_m, axis=1)
    during = (log.t_s >= state["t"]) & (log.t_s < state["t"] + 1.0)
    back = (log.t_s >= state["t"] + 0.5 + 2.0) & (log.t_s < m.plan.t_path_end_s)
    print(f"\noutage: formation error up to {err_f[during].max() * 100:.1f} cm, leader {err_l[during].max() * 100:.1f}"
          f" cm; from 2 s after: {err_f[back].max() * 100:.2f} / {err_l[back].max() * 100:.2f} cm")
    assert err_f[during].max() > 0.01  # the outage was felt
    assert err_f[back].max() < 0.01 and err_l[back].max() < 0.01  # everyone back in its slot within 2 s
    h.close()


@pytest.mark.timeout(120)
def test_a_rejoin_whose_slot_move_outlasts_the_flight_lands_level_where_the_slots_are():
    """The leader (vehicle 1) dies at 3 s, a follower is promoted, and vehicle 1's new process rejoins on its pad
    5 s later: its move to a slot of the new assignment (37.9 s from its pad to the formation on its path) would
    end 19 s after the landing begins.  The followers stop where their slots are when the landing begins and land
    there (Formation.hold_slots_at): the rejoined vehicle is never tilted on the ground (before: it touched down
    short of its slot, still commanded the 30 degree tilt limit towards it, and was tipped to 32 degrees)."""
    spec = load("paper-s1")
    h = harness.build(spec, link_impair=(Impairment(), Impairment()))  # (a perfect link that can be cut)
    m = h.mission
    pads = build_plan(spec).spawn_ned_m
    state: dict = {"tilt_deg": 0.0}

    def before(k):
        if m.phase.value == "fly" and "kill" not in state and m.mission_time() >= 3.0:
            state["kill"] = m.mission_time()
            h.swarm.vehicles[0].endpoint.transport.outage(float("inf"))
        if "kill" in state and "new" not in state and m.mission_time() >= state["kill"] + 5.0:
            state["new"] = SwarmSitl([VehicleSpec(sysid=1, personality=PERSONALITIES["ardupilot"],
                                                  transport=h.network.endpoint(("veh0", 18600)))],
                                     config=SwarmConfig(control_hz=spec.control_hz, physics_hz=spec.physics_hz,
                                                        gcs_address=harness.GCS_ADDRESS), pos0_ned_m=pads[0:1])
        if "new" in state:
            new = state["new"]
            new.step()
            q, z = new.fleet.state.q_wxyz[0], new.fleet.state.pos_ned_m[0, 2]
            if m.mission_time() > m.plan.t_land_start_s and z > pads[0, 2] - 0.1:  # landing: touched down
                tilt = np.degrees(np.arccos(np.clip(1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2), -1.0, 1.0)))
                state["tilt_deg"] = max(state["tilt_deg"], float(tilt))

    h.run(150.0, before_step=before)
    assert m.phase.value == "done" and m.rejoined == [1] and m.succeeded and not m.interference, m.error
    held = [e.text for e in m.events if "the landing begins" in e.text]
    assert len(held) == 1 and "before the slot move ends" in held[0], held
    tr = m.transition
    assert tr.t0_s == pytest.approx(m.plan.t_land_start_s, abs=0.05) and tr.duration_s < 0.01  # stopped there
    assert state["tilt_deg"] < 5.0, state  # level on the ground (32 degrees before)
    assert set(m.end_state.values()) == {"disarmed"}


@pytest.mark.timeout(120)
def test_a_killed_follower_restarted_with_its_sysid_rejoins_with_a_new_slot():
    """Vehicle 3 dies at mission time 5 s (its link cut for good: its ghost flies on, unheard), and a new
    process (a one-vehicle SwarmSitl on another address, its own clock from 0, on its pad) comes up with sysid 3
    two seconds later; the mission flies on, sets it up, arms it and gives it a slot of a new assignment.  The
    swarm and the ground station sign (issue 11: "with signing, the right key"): the new process has the key and
    continues its timestamp as swarm-sitl's signing state does after a crash (the last one saved, + 60 s); the
    unsigned rejoin is flown over UDP (tests/test_link_impair_udp.py)."""
    spec = load("paper-s1")
    h = harness.build(spec, link_impair=(Impairment(), Impairment()), signing_key=REJOIN_KEY)
    m = h.mission
    pads = build_plan(spec).spawn_ned_m
    state: dict = {}

    def before(k):
        if m.phase.value == "fly" and "kill" not in state and m.mission_time() >= 5.0:
            state["kill"] = m.mission_time()
            state["kill_t_s"] = h.swarm.t_s
            h.swarm.vehicles[2].endpoint.transport.outage(float("inf"))
        if "kill" in state and "new" not in state and m.mission_time() >= state["kill"] + 2.0:
            signing = Signing(REJOIN_KEY, clock=lambda: harness.SIGNING_EPOCH_UNIX_S + h.swarm.t_s,
                              timestamp=timestamp_at(harness.SIGNING_EPOCH_UNIX_S + state["kill_t_s"] + 60.0))
            state["new"] = SwarmSitl([VehicleSpec(sysid=3, personality=PERSONALITIES["ardupilot"],
                                                  transport=h.network.endpoint(("veh2", 18600)), signing=signing)],
                                     config=SwarmConfig(control_hz=spec.control_hz, physics_hz=spec.physics_hz,
                                                        gcs_address=harness.GCS_ADDRESS), pos0_ned_m=pads[2:3])
        if "new" in state:
            state["new"].step()
        if 3 in m.rejoining and "reset" not in state:  # the step that began the rejoin has just run
            w, old_w, old_latency, old_clock = m.watch.get(3), *state["dead"]
            state["reset"] = {
                "watch kept": w is not None and w is old_w,
                "commands before": 0 if w is None else int(np.sum(w._t < state["rejoin_t_s"])),
                "latency kept": old_latency is not None and m.commander.comp.latency.get(3) is old_latency,
                "old streams": [k for k in h.station.link._seqs if k[2] == 3 and k[1] == ("veh", 18572)],
                "clock kept": h.station.fleet.vehicles[3].domain is old_clock}
        if "kill" in state and "reset" not in state:
            state["dead"] = (m.watch.get(3), m.commander.comp.latency.get(3),  # what the dead process left
                             h.station.fleet.vehicles[3].domain)
        state["rejoin_t_s"] = h.station.fleet.t_s  # (the fleet time when the step ran)

    h.run(150.0, before_step=before)
    # the rule: what the GCS kept of the dead process (its commands and the samples judged against them, its
    # latency estimate, its streams' sequence windows, its clock mapping) is gone when its rejoin begins
    # (Mission._forget_process)
    assert all(x is not None for x in state["dead"])  # (there was something to forget)
    assert state["reset"] == {"watch kept": False, "commands before": 0, "latency kept": False, "old streams": [],
                              "clock kept": False}, state["reset"]
    assert m.phase.value == "done" and m.lost_ever == [3] and m.rejoined == [3]
    assert [f.sysid for f in m.followers] == [2, 3] and set(m.end_state.values()) == {"disarmed"}
    assert any(e.kind.value == "rejoin" and "vehicle 3 rejoined the formation" in e.text for e in m.events)
    # lost and back: the mission completes (the loss and the rejoin in its events and metrics), exit 0
    log = report.build_log(m)
    assert m.succeeded and m.lost_for_good == [] and report.compute(m, log)["outcome"] == "COMPLETE"
    assert any(e.kind.value == "lost" and e.sysid == 3 for e in m.events)
    err = np.linalg.norm(log.pos_ned_m[:, 1:] - formation_targets(log.pos_ned_m[:, 0], log.leader_yaw_rad,
                                                                   m.plan.slot_end_frd_m), axis=2)
    settled = (log.t_s >= m.transition.t0_s + m.transition.duration_s) & (log.t_s < m.plan.t_land_start_s)
    assert settled.any() and err[settled].max() < 0.02  # both followers in their (new) slots before the landing
    # every frame the ground station took was signed with the key: none refused, the new vehicle's included
    gcs_counts, new_counts = h.station.link.signing.counters, state["new"].vehicles[0].endpoint.signing.counters
    assert gcs_counts["accepted"] > 0 and gcs_counts.rejected == 0, gcs_counts.as_dict()
    assert new_counts["accepted"] > 0 and new_counts.rejected == 0, new_counts.as_dict()
    state["new"].close()
    h.close()
