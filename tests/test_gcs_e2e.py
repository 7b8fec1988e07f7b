"""swarm-gcs against swarm-sitl, separate processes over real UDP on 127.0.0.1 (the issue's acceptance):
a mixed ArduPilot/PX4 swarm flies paper-s1, paper-s1-d1 and paper-s2 (its noise given to the SITL) at 5x (the highest speedups held are measured by
bench/bench_gcs.py; on this shared machine a 40 ms scheduling stall at 10x is 0.4 s without commands); the metrics meet the core issue's thresholds with 2x
slack; the tlog is read by mavlogdump.py and holds every frame sent and received.

The SITL is started as a subprocess (`python -m agents.cli`): the GCS never imports agents."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from gcs.cli import main
from link.transport import free_udp_port, free_udp_port_block
from scenarios.mission import build_plan
from scenarios.spec import load
from tests.processes import stop

pytestmark = pytest.mark.network

ROOT = Path(__file__).resolve().parents[1]


free_port_block = free_udp_port_block  # the name other test modules import


def start_sitl(tmp_path: Path, scenario: str, gcs_port: int, speedup: float, personality: str,
               sitl_args: tuple[str, ...] = ()):
    spec = load(scenario)
    pads = tmp_path / "pads.json"
    pads.write_text(json.dumps(build_plan(spec).spawn_ned_m.tolist()))
    base = free_port_block(spec.n_vehicles)
    cmd = [sys.executable, "-m", "agents.cli", "-n", str(spec.n_vehicles), "--gcs", f"127.0.0.1:{gcs_port}",
           "--bind", "127.0.0.1", "--base-port", str(base), "--layout", str(pads), "--speedup", str(speedup),
           "--personality", personality, "--quiet", "--duration", "400", *sitl_args]
    for nz in spec.noise:  # the scenario's disturbance happens in the SITL's world
        cmd += ["--noise", nz.sitl_arg(), "--seed", str(nz.seed)]
    log = open(tmp_path / "sitl.log", "w")
    return subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))


def starved_s(tlog: Path) -> float:
    """The longest wall-clock gap between two LOCAL_POSITION_NED of one vehicle in the tlog: when the shared
    machine stalls both processes for longer than a few control periods, the SITL catches up without the GCS's
    commands and no ground station could meet millimetre figures; such a run cannot judge the GCS."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega")
    last: dict[int, float] = {}
    worst = 0.0
    while (msg := log.recv_match(type="LOCAL_POSITION_NED", blocking=False)) is not None:
        s = msg.get_srcSystem()
        if s in last:
            worst = max(worst, msg._timestamp - last[s])
        last[s] = msg._timestamp
    return worst


def check_thresholds(m: dict, tlog: Path, checks: dict[str, bool]) -> None:
    failed = [name for name, ok in checks.items() if not ok]
    if failed:
        gap = starved_s(tlog)  # reported, never excused: swarm-sitl pauses with a stalled host, it never bursts
        raise AssertionError(f"missed {', '.join(failed)} (longest telemetry gap {gap * 1e3:.0f} ms wall): "
                             f"{json.dumps(m)}")


def fly_over_udp(tmp_path: Path, capsys, scenario: str, speedup: float, personality: str,
                 gcs_args: tuple[str, ...] = (), expect_exit: int = 0) -> tuple[dict, Path]:
    """swarm-sitl in its own process, `swarm-gcs run SCENARIO [gcs_args]` against it; the run's metrics and
    output dir.  Asserts the ground station exited `expect_exit` (with its stderr, the metrics and the SITL's
    log tail otherwise)."""
    gcs_port = free_udp_port()
    sitl = start_sitl(tmp_path, scenario, gcs_port, speedup, personality)
    out = tmp_path / "run"
    try:
        code = main(["run", scenario, "--out", str(out), "--connect", f"udpin:127.0.0.1:{gcs_port}",
                     "--quiet", "--no-plots", "--wait-timeout", "30", *gcs_args])
    finally:
        stop(sitl)
    text = capsys.readouterr()
    metrics_file = out / "metrics.json"
    m = json.loads(metrics_file.read_text()) if metrics_file.exists() else {}
    assert code == expect_exit, text.err + json.dumps(m) + (tmp_path / "sitl.log").read_text()[-2000:]
    return m, out


@pytest.mark.timeout(120)
def test_paper_s1_mixed_swarm_over_udp_meets_thresholds(tmp_path, capsys):
    m, out = fly_over_udp(tmp_path, capsys, "paper-s1", 5.0, "ardupilot,px4")
    assert m["outcome"] == "COMPLETE"
    # as swarm-sim's: the simulated time flown (the whole plan, from the first stamp) and the wall time it took
    from scenarios.mission import build_plan
    from scenarios.spec import load

    assert m["sim_duration_s"] >= build_plan(load("paper-s1")).t_end_s and 0.0 < m["wall_s"] < 120.0
    assert m["min_pair_distance_after_settle_m"] > 10.0 - 0.15
    assert m["min_pair_distance_m"] > 0.5  # the co-located start (pads) included
    # the tlog: mavlogdump.py reads it, and it holds every frame sent and received
    tlog = out / "flight.tlog"
    dump = subprocess.run([sys.executable, str(Path(sys.executable).parent / "mavlogdump.py"), "--quiet",
                           "--types", "HEARTBEAT", str(tlog)], capture_output=True, text=True, timeout=60)
    assert dump.returncode == 0, dump.stderr
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega")
    n, types = 0, set()
    while (msg := log.recv_match(blocking=False)) is not None:
        n += 1
        types.add((msg.get_type(), msg.get_srcSystem()))
    assert n > 1000 and n == m["tlog_frames"] == m["frames_sent"] + m["frames_received"]
    assert ("SET_ATTITUDE_TARGET", 255) in types and ("LOCAL_POSITION_NED", 2) in types
    check_thresholds(m, out / "flight.tlog", paper_s1_checks(m))


def paper_s1_checks(m: dict) -> dict[str, bool]:
    """The core issue's paper-s1 thresholds, with the acceptance's 2x slack on the error figures."""
    return {
        "leader RMS": m["leader_tracking_rms_m"] < 2 * 0.01, "leader max": m["leader_tracking_max_m"] < 2 * 0.03,
        "settle": m["formation_settle_s"] < 2 * 15.0, "formation RMS": m["formation_rms_m"] < 2 * 0.01,
        "formation max": m["formation_max_m"] < 2 * 0.05, "saturation": m["pwm_saturated_fraction"] < 0.005}


@pytest.mark.timeout(150)
@pytest.mark.parametrize("speedup", [1.0, 5.0], ids=["real-time", "5x"])
def test_paper_s1_d1_over_udp_meets_thresholds(tmp_path, capsys, speedup):
    m, out = fly_over_udp(tmp_path, capsys, "paper-s1-d1", speedup, "px4,ardupilot")
    assert m["min_pair_distance_m"] > 0.5
    check_thresholds(m, out / "flight.tlog", paper_s1_d1_checks(m))


def paper_s1_d1_checks(m: dict) -> dict[str, bool]:
    """paper-s1-d1's thresholds (its 1 m formation), with the acceptance's 2x slack."""
    return {
        "leader RMS": m["leader_tracking_rms_m"] < 2 * 0.01, "leader max": m["leader_tracking_max_m"] < 2 * 0.03,
        "settle": (m["formation_settle_s"] or 99) < 2 * 5.0,
        "formation RMS": (m["formation_rms_m"] or 1) < 2 * 0.01, "formation max": (m["formation_max_m"] or 1) < 2 * 0.05,
        "pairs after settling": (m["min_pair_distance_after_settle_m"] or 0) > 1.0 - 0.15}


def paper_s2_checks(m: dict) -> dict[str, bool]:
    """paper-s2's thresholds (its documented default noise), with the acceptance's 2x slack."""
    return {
        "leader RMS": m["leader_tracking_rms_m"] < 2 * 0.02, "leader max": m["leader_tracking_max_m"] < 2 * 0.05,
        "formation RMS": (m["formation_rms_m"] or 1) < 2 * 0.03,
        "formation max": (m["formation_max_m"] or 1) < 2 * 0.10}


@pytest.mark.timeout(90)
def test_ctrl_c_lands_the_swarm_then_exits_non_zero(tmp_path):
    """SIGINT to a running `swarm-gcs run` (its own process): it lands in formation, disarms, writes its
    outputs and exits 1 with one line on stderr."""
    import signal

    gcs_port = free_udp_port()
    sitl = start_sitl(tmp_path, "paper-s1", gcs_port, 5.0, "ardupilot")
    out = tmp_path / "run"
    gcs = subprocess.Popen([sys.executable, "-m", "gcs.cli", "run", "paper-s1", "--out", str(out), "--connect",
                            f"udpin:127.0.0.1:{gcs_port}", "--no-plots", "--wait-timeout", "30"], cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # interrupt once the flight is on (the progress line says so), bounded by the test's timeout
        for line in gcs.stdout:
            if line.startswith(("spread", "take-off")) and "t=" in line and float(line.split("t=")[1].split("s")[0]) > 3:
                break
        gcs.send_signal(signal.SIGINT)
        _, err = gcs.communicate(timeout=60)
    finally:
        if gcs.poll() is None:
            gcs.kill()
        stop(sitl)
    assert gcs.returncode == 1
    assert "Traceback" not in err and "interrupted: landing the swarm" in err
    m = json.loads((out / "metrics.json").read_text())
    assert m["outcome"] == "ABORTED"
    events = " ".join(m["events"])
    assert "landing requested" in events and "phase done" in events


@pytest.mark.timeout(150)
def test_paper_s2_with_its_noise_over_udp_meets_thresholds(tmp_path, capsys):
    # 2x: the noisiest scenario, flown where a host hiccup costs the least simulated time
    m, out = fly_over_udp(tmp_path, capsys, "paper-s2", 2.0, "ardupilot,px4")
    assert m["min_pair_distance_m"] > 0.5
    check_thresholds(m, out / "flight.tlog", paper_s2_checks(m))
