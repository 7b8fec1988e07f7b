"""swarm-gcs against swarm-sitl over Zenoh on one host (the issue's sections 1, 3 and 6; issue 11 over Zenoh):
paper-s1 over a TLS endpoint (a certificate the test makes) meets the UDP figures while an attacker's session
puts hostile datagrams on the vehicles' and the ground station's keys; paper-s1 through swarm-router with
`--link-impair` on both command lines; Zenoh and UDP vehicles in one ground station; a SITL process killed
mid-flight is reported lost within 50 ms of wall time by its liveliness token, the mission promotes a follower,
and the process started again with its sysid rejoins; a hung (SIGSTOPped) one is lost within the lease it
announced.

SITL, router and attacker run as subprocesses (the GCS never imports agents); every process is stopped and every
session closed in `finally`."""
from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gcs.cli import main
from gcs.link import GcsLink, TlogWriter, open_signing
from gcs.mission import Mission, MissionConfig, Phase
from gcs.station import Station
from link.transport import free_udp_port
from scenarios.mission import build_plan
from scenarios.spec import load
from tests.test_gcs_e2e import check_thresholds, paper_s1_checks
from tests.zenoh_support import ROOT, free_tcp_port, router, tls_configs, wait_until
from tests.processes import fly_then_stop, stop

pytestmark = pytest.mark.network


def sitl(tmp_path: Path, name: str, scenario: str, first: int, count: int, link_args: list[str],
         speedup: float = 5.0, personality: str = "ardupilot,px4", quiet: bool = True) -> subprocess.Popen:
    """Vehicles first .. first + count - 1 (0-based) of the scenario's pads, sysids from first + 1 (not quiet:
    its log ends with its status line, the vehicles' link counters)."""
    pads = tmp_path / "pads.json"
    if not pads.exists():
        pads.write_text(json.dumps(build_plan(load(scenario)).spawn_ned_m.tolist()))
    cmd = [sys.executable, "-m", "agents.cli", "-n", str(count), "--sysid-base", str(first + 1),
           "--index-offset", str(first), "--layout", str(pads), "--speedup", str(speedup),
           "--personality", personality, *(["--quiet"] if quiet else ["--status-interval", "60"]),
           "--duration", "400", *link_args]
    for nz in load(scenario).noise:  # the scenario's disturbance happens in the SITL's world
        cmd += ["--noise", nz.sitl_arg(), "--seed", str(nz.seed)]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=open(tmp_path / f"{name}.log", "w"), stderr=subprocess.STDOUT)


STATUS_RE = re.compile(r"rejected (\d+) \(crc (\d+), trunc (\d+), id (\d+), refused (\d+), signing (\d+), "
                       r"not-for-us (\d+)\)")


def sitl_counters(log: Path) -> dict[str, int]:
    """The vehicles' link counters (summed) of a not-quiet swarm-sitl's last status line."""
    found = STATUS_RE.findall(log.read_text())
    assert found, log.read_text()[-2000:]
    return dict(zip(("rejected", "crc", "trunc", "id", "refused", "signing", "not_for_us"), map(int, found[-1])))


def fly_run(tmp_path: Path, capsys, scenario: str, connects: list[str], procs, extra=(),
            printed=None) -> tuple[dict, Path]:
    """`swarm-gcs run` in this process, then every process stopped; (metrics, output dir), and what it printed
    appended to `printed`."""
    out = tmp_path / "run"
    try:
        code = main(["run", scenario, "--out", str(out), *[a for c in connects for a in ("--connect", c)],
                     "--quiet", "--no-plots", "--wait-timeout", "30", *extra])
    finally:
        for p in procs:
            stop(p)
    text = capsys.readouterr()
    if printed is not None:
        printed.append(text.out)
    f = out / "metrics.json"
    m = json.loads(f.read_text()) if f.exists() else {}
    logs = "".join((tmp_path / n).read_text()[-1500:] for n in ("a.log", "b.log") if (tmp_path / n).exists())
    assert code == 0, text.err + json.dumps(m) + logs
    return m, out


N_HOSTILE = 100_000
"""Hostile datagrams put during the TLS flight (half at the vehicles, half at the ground station), as many as the
in-memory fuzz tests (tests/test_fuzz_*.py)."""
FUZZ_SPEEDUP = 1.0
FUZZ_WALL_S = 25.0
"""The fuzzed flight is flown in real time and the datagrams spread over 25 s of it (4,000 a second): at 5x, with
10,000 over 5 s, the ground station, the SITL and the attacker shared the two cores with a flight five times as
fast, and the leader's max error missed its bound in 10 of 13 runs under load 5.5-10.5; at 2x with 100,000 over 12 s
it missed it too (9.1 cm, load 5.8).  In real time at load 4-6: passed, leader max 3.85 cm (51 s)."""


@pytest.mark.timeout(120)
def test_paper_s1_over_zenoh_tls_meets_the_udp_figures_while_fuzzed(tmp_path, capsys, monkeypatch):
    """Peer to peer over TLS: the SITL listens on tls/127.0.0.1 with the test's certificate, the ground station
    connects to tls/localhost (the certificate's name) trusting the test's CA.  (swarm-router is in the loss
    tests: on this loaded machine its third process's scheduling shows in the leader's max error.)

    From the moment the leader is armed an attacker's session (tests/zenoh_fuzz.py, connected to the same
    listener) puts N_HOSTILE datagrams of tests/fuzz_attacks.py over 5 s of wall time: at every vehicle on its
    `down` key (mutated harmless frames, setpoints and commands every firmware must refuse), at the ground station
    on the genuine vehicles' `up` keys (only what it must refuse, as forged from a vehicle's address over UDP) and
    on keys of no genuine vehicle (phantom sysids, keys that are no sysid).  No crash, the flight meets the UDP
    figures as if unattacked, every refusal of the vehicles counted by its reason, exactly, and the ground
    station's drops by reason.  Every figure of the unattacked UDP flight is checked, the leader's max error too."""
    listen_cfg, connect_cfg = tls_configs(tmp_path)
    port = free_tcp_port()
    a = sitl(tmp_path, "a", "paper-s1", 0, 3, ["--zenoh-listen", f"tls/127.0.0.1:{port}", "--group", "s1",
                                               "--zenoh-config", str(listen_cfg)], quiet=False,
             speedup=FUZZ_SPEEDUP)
    fuzz = subprocess.Popen([sys.executable, "-m", "tests.zenoh_fuzz", f"tls/localhost:{port}", "s1", "3",
                             str(N_HOSTILE), str(FUZZ_WALL_S), str(connect_cfg)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    links: list[GcsLink] = []
    real_open = GcsLink.open
    monkeypatch.setattr(GcsLink, "open", lambda *a, **k: links.append(real_open(*a, **k)) or links[-1])
    try:
        m, out = fly_run(tmp_path, capsys, "paper-s1", [f"zenoh:s1@tls/localhost:{port}"], [a],
                         ["--zenoh-config", str(connect_cfg)])
        text, _ = fuzz.communicate(timeout=30)
    finally:
        stop(fuzz)
    assert fuzz.returncode == 0, text
    f = json.loads(text.strip().splitlines()[-1])
    assert f["sent"] == N_HOSTILE and all(n > 10 for n in (*f["at_vehicles"].values(), *f["at_gcs"].values())), f
    # the vehicles: every crafted refusal refused by its reason (their sum over the three), the faults counted
    v = sitl_counters(tmp_path / "a.log")
    want = {}
    for e in f["expected"]:
        for reason, n in e.items():
            want[reason] = want.get(reason, 0) + n
    nfu = want.pop("not_for_us", 0)
    got = dict((k, int(n)) for k, n in re.findall(r"(\w+) (\d+)", (tmp_path / "a.log").read_text().split(
        "refused by reason: ")[-1].splitlines()[0]))
    # the genuine traffic's own refusals (26 and 32 in two flights without attack, all under 'refused') are in that
    # one reason only: there at least what was sent, every other reason exactly what was sent
    assert got.pop("refused", 0) >= want.pop("refused", 0) and got == want and v["not_for_us"] == nfu, (got, want, v)
    assert v["crc"] > 100 and v["trunc"] > 100 and v["id"] > 100
    assert "handler errors" not in (tmp_path / "a.log").read_text()
    # the ground station: the keys that are no sysid dropped by the transport, exactly; the rest by reason
    tr = links[0].channels[0].transport
    assert tr.bad_keys == f["put"]["bad_keys"], (tr.bad_keys, f["put"])
    d = m["dropped"]
    for reason in ("wrong_key", "crc", "truncated", "garbage", "unknown_id", "nonfinite", "bad_quaternion"):
        assert d.get(reason, 0) > 20, (reason, d)
    # the flight as an unattacked one (the telemetry gap check_thresholds reports is the phantoms' sparse one)
    assert m["outcome"] == "COMPLETE" and m["min_pair_distance_m"] > 0.5 and m["vehicles"] == [1, 2, 3]
    assert (m["min_pair_distance_after_settle_m"] or 0) > 10.0 - 0.15, json.dumps(m)
    assert m["tlog_frames"] == m["frames_sent"] + m["frames_received"] > 1000
    print(f"\nfuzzed over Zenoh ({N_HOSTILE} datagrams in {f['wall_s']} s): vehicles refused {v['refused']}, "
          f"not-for-us {v['not_for_us']}, crc {v['crc']}, truncated {v['trunc']}, unknown id {v['id']}; ground "
          f"station bad keys {tr.bad_keys}, drops {d}; leader RMS {m['leader_tracking_rms_m'] * 100:.2f} cm, "
          f"formation RMS {m['formation_rms_m'] * 100:.2f} cm, leader max {m['leader_tracking_max_m'] * 100:.2f} cm")
    check_thresholds(m, out / "flight.tlog", paper_s1_checks(m))


IMPAIR = "loss=0.1,delay=25ms,jitter=5ms"
"""On each side, both ways: per direction about 19 % loss and 50 ms +- 10 ms, the issue's first target."""
IMPAIR_SPEEDUP = 3.0  # as the UDP impaired flight (at 5x here, load 8.5: formation RMS 2.2 cm, over its 2 cm)
IMPAIR_RE = re.compile(r"link impairment \((\d+) (\w+) links?\): up offered (\d+) delivered (\d+) delayed (\d+) lost "
                       r"(\d+).*; down offered (\d+) delivered (\d+) delayed (\d+) lost (\d+)")


def impair_counts(text: str, kind: str) -> dict[str, int]:
    """The counts of a command line's 'link impairment (N KIND links): up ...; down ...' line."""
    found = IMPAIR_RE.search(text)
    assert found and found.group(2) == kind, text[-2000:]
    g = [int(x) for i, x in enumerate(found.groups()) if i != 1]
    return dict(zip(("links", "up_offered", "up_delivered", "up_delayed", "up_lost",
                     "down_offered", "down_delivered", "down_delayed", "down_lost"), g))


@pytest.mark.timeout(150)
def test_paper_s1_through_a_router_with_link_impair_on_both_sides(tmp_path, capsys):
    """`--link-impair` on swarm-sitl (counted in its simulated time) and on swarm-gcs (in its vehicle time), each
    IMPAIR, through swarm-router: the impairment wraps the Zenoh transports on both sides (each prints what it
    lost and delayed, both ways) and paper-s1-d1 (shorter than paper-s1) completes, no vehicle lost, within the
    UDP impaired flight's thresholds (tests/test_link_impair_udp.py: formation and leader RMS under 2 cm,
    telemetry figures)."""
    printed: list[str] = []
    with router() as ep:
        a = sitl(tmp_path, "a", "paper-s1", 0, 3, ["--zenoh", ep, "--group", "imp", "--link-impair",
                                                      IMPAIR + ",seed=1"], speedup=IMPAIR_SPEEDUP)
        m, out = fly_run(tmp_path, capsys, "paper-s1", [f"zenoh:imp@{ep}"], [a],
                         ["--link-impair", IMPAIR + ",seed=2"], printed=printed)
    v, g = impair_counts((tmp_path / "a.log").read_text(), "ZenohVehicleTransport"), \
        impair_counts(printed[0], "ZenohGroupTransport")
    cm = {k: round(100 * (m[k] or math.nan), 2)
          for k in ("formation_rms_m", "formation_max_m", "leader_tracking_rms_m")}
    print(f"\nover Zenoh, {IMPAIR} on each side: {cm} cm (formation settled at {m['formation_settle_s']} s); "
          f"swarm-sitl {v}; swarm-gcs {g}")
    assert v["links"] == 3 and g["links"] == 1
    for c in (v, g):
        for way in ("up", "down"):
            offered, lost = c[f"{way}_offered"], c[f"{way}_lost"]
            assert offered > 500 and 0.05 < lost / offered < 0.15 and c[f"{way}_delayed"] == offered - lost, c
    assert m["outcome"] == "COMPLETE" and m["lost"] == [] and m["vehicles"] == [1, 2, 3]
    assert (m["formation_rms_m"] or 1) < 2 * 0.01 and m["leader_tracking_rms_m"] < 2 * 0.01, json.dumps(m)


@pytest.mark.timeout(120)
def test_zenoh_and_udp_vehicles_in_one_ground_station(tmp_path, capsys):
    """One SITL process (one world, one clock: the figures do not depend on how the bytes travel) whose leader
    is on Zenoh, peer to peer (its session listens), and whose followers are on UDP (tests/zenoh_mixed_sitl.py);
    one ground station with a zenoh: and a udpin: connection flies paper-s1 to the UDP figures."""
    zport, uport = free_tcp_port(), free_udp_port()
    pads = tmp_path / "pads.json"
    pads.write_text(json.dumps(build_plan(load("paper-s1")).spawn_ned_m.tolist()))
    a = subprocess.Popen([sys.executable, "-m", "tests.zenoh_mixed_sitl", f"tcp/127.0.0.1:{zport}", "mix", str(uport),
                          str(pads), "5"], cwd=ROOT, stdout=open(tmp_path / "a.log", "w"), stderr=subprocess.STDOUT)
    m, out = fly_run(tmp_path, capsys, "paper-s1", [f"zenoh:mix@tcp/127.0.0.1:{zport}", f"udpin:127.0.0.1:{uport}"],
                     [a])
    assert m["outcome"] == "COMPLETE" and m["vehicles"] == [1, 2, 3] and m["min_pair_distance_m"] > 0.5
    assert (m["min_pair_distance_after_settle_m"] or 0) > 10.0 - 0.15, json.dumps(m)
    check_thresholds(m, out / "flight.tlog", paper_s1_checks(m))


REJOIN_SPEEDUP = 4.0
"""The restarted process boots in 2-5 s of wall time here; its rejoin must start 8 s of flight before the landing
(gcs.mission.REJOIN_MARGIN_S).  Over UDP the rejoin flies at 2x (tests/test_link_impair_udp.py), but there the
loss itself waits 1.5 s of silence; here it is the liveliness token's, within milliseconds."""
REJOIN_SITL = {"speedup": REJOIN_SPEEDUP, "personality": "ardupilot,px4"}
"""A PX4 follower (vehicle 2) in the second process: the three processes share one world clock (--world-epoch,
agents/world_clock.py), so a process that the loaded machine slows catches up by stepping instead of drifting.
Without it, process B's clock ran at 2.2-2.7 vehicle s per wall s against A's 1.3-1.7 (at 4x, two logged
flights); the fleet's offset tracking (gcs.fleet) trailed it by up to 0.46 s against the commander's 0.5 s
cross-domain bound, the PX4 follower was sent no setpoint from take-off on in 1 of 6 flights and its offboard
failsafe (COM_OF_LOSS_T, 1 s) switched it to HOLD; the test flew ArduPilot only until then."""


@pytest.mark.timeout(150)
def test_killed_sitl_is_lost_within_50_ms_a_follower_is_promoted_and_it_rejoins_when_restarted(tmp_path):
    """The leader's process (A) is SIGKILLed in flight: its token goes, the ground station reports it lost
    within 50 ms of wall time (the MAVLink silence timeout is 1.5 s) and promotes a follower of process B.  A new
    process with sysid 1 (`swarm-sitl -n 1 --sysid-base 1`, on its pad) is started at once: its token comes back
    on the same key, it is set up, armed and given a follower's slot while the mission flies on (issue 11,
    section 4, over Zenoh), still in the formation at the end, and the mission completes (a rejoined vehicle
    that touched down short of its slot used to be taken out as interference: gcs.interference judges the
    attitude in the air only).  The safety filter on (the scenario's default), as over UDP; every process and the
    ground station sign (issue 11: "with signing, the right key"), as the harness's rejoin does."""
    spec = load("paper-s1")
    key = tmp_path / "swarm.key"
    key.write_text("rejoin over zenoh\n")  # a passphrase, as MAVProxy's `signing setup`
    with router() as ep:
        link = ["--zenoh", ep, "--group", "k", "--world-epoch", repr(time.time()), "--signing-key", str(key)]
        procs = [sitl(tmp_path, "a", "paper-s1", 0, 1, link, **REJOIN_SITL),
                 sitl(tmp_path, "b", "paper-s1", 1, 2, link, **REJOIN_SITL)]
        st = Station(GcsLink.open([f"zenoh:k@{ep}"], tlog=TlogWriter(tmp_path / "flight.tlog"),
                                  signing=open_signing(str(key))))
        m = Mission(st, spec, MissionConfig(wait_timeout_s=30.0))
        state: dict = {}

        def hook(m):
            if m.phase == Phase.FLY and m.mission_time() >= 3.0 and "killed" not in state:
                state["killed"] = time.monotonic()
                state["killed_tm"] = m.mission_time()
                procs[0].send_signal(signal.SIGKILL)
            if "killed" in state and "lost" not in state and 1 in m.lost_ever:
                state["lost"] = time.monotonic()
                procs[0].wait(timeout=5)
                procs.append(sitl(tmp_path, "a2", "paper-s1", 0, 1, link, **REJOIN_SITL))
                state["restarted_tm"] = m.mission_time()

        fly_then_stop(st, m, procs, max_wall_s=120.0, on_step=hook)
    events = [e.line() for e in m.events]
    assert "lost" in state, events
    # lost once when killed, and maybe again while the new process boots (as over UDP)
    assert set(m.lost_ever) == {1} and m.promotions and m.promotions[0][1] == 1 and m.promotions[0][2] in (2, 3), events
    # back: set up, armed, a follower of the promoted leader; the mission ends
    assert m.phase == Phase.DONE and m.rejoined == [1], f"{m.error}: " + " | ".join(events)
    assert any("vehicle 1 rejoined the formation" in e for e in events), events
    assert m.formation.leader.sysid == m.promotions[0][2] and m.lost_for_good == [], " | ".join(events)
    assert set(m.end_state.values()) == {"disarmed"}, (m.error, events)
    assert 1 in [f.sysid for f in m.followers] and not m.interference and m.succeeded, " | ".join(events)
    # signed throughout: the restarted process continued its stream (swarm-sitl's persisted timestamp), the ground
    # station refused nothing of it
    sig = st.link.signing_report()
    assert sig["accepted"] > 1000 and sig["rejected"] == 0 and sig["signed_vehicles"] == [1, 2, 3], sig
    print(f"\nkill -> lost: {1e3 * (state['lost'] - state['killed']):.1f} ms wall; "
          f"killed at {state['killed_tm']:.1f} s, "
          f"restarted at {state['restarted_tm']:.1f} s; " + "; ".join(e for e in events if "vehicle 1" in e)
          + f"; in the formation at the end: {1 in [f.sysid for f in m.followers]}, load {os.getloadavg()[0]:.1f}")
    assert state["lost"] - state["killed"] < 0.050, f"reported lost {1e3 * (state['lost'] - state['killed']):.1f} ms"


@pytest.mark.timeout(60)
def test_hung_sitl_is_lost_within_its_lease(tmp_path):
    """SIGSTOP: the process holds its TCP connection but stops answering; the router expires its session after
    the lease it announced (--zenoh-lease 1) and the ground station's link reports both vehicles lost."""
    with router() as ep:
        a = sitl(tmp_path, "a", "paper-s1", 0, 2, ["--zenoh", ep, "--group", "h", "--zenoh-lease", "1"])
        link = GcsLink.open([f"zenoh:h@{ep}"])
        try:
            tr = link.channels[0].transport
            # both heard, so both routed here (their loss is this link's to report)
            wait_until(lambda: link.receive() is not None and {1, 2} <= set(link.routes), "both vehicles", tr, 30.0)
            a.send_signal(signal.SIGSTOP)
            t0 = time.monotonic()
            lost: list[int] = []
            wait_until(lambda: link.receive() is not None and lost.extend(link.take_lost()) is None
                       and len(lost) >= 2, "both losses", tr, 10.0)
            dt = time.monotonic() - t0
        finally:
            link.close()
            stop(a)
    assert sorted(lost) == [1, 2] and not tr.alive
    # not before the lease (a stopped process is not a dead one) and within it, with Zenoh's lease check
    # period and the machine's load as the margin
    assert 0.5 < dt < 1.5, f"lost after {dt:.2f} s"
    print(f"SIGSTOP -> lost: {dt * 1e3:.0f} ms wall (lease 1 s)")
