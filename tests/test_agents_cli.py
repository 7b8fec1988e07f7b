"""swarm-sitl as a program, each test with its own process (none shares the module-scoped swarm of
tests/test_agents_sitl.py, whose telemetry would pile up in its socket while these run): bad options and their
exit codes, SIGINT and shards, and the boot (HEARTBEATs and answers before the firmware runs)."""
from __future__ import annotations

import subprocess
import sys

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.test_agents_support import ROOT, Sitl

pytestmark = pytest.mark.network


@pytest.mark.timeout(30)
def test_bad_options_give_one_line_and_non_zero_exit():
    r = subprocess.run([sys.executable, "-m", "agents.cli", "-n", "3", "--personality", "betaflight"], cwd=ROOT,
                       capture_output=True, text=True, timeout=20)
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1 and "personality" in r.stderr
    r = subprocess.run([sys.executable, "-m", "agents.cli", "--speedup", "fast"], cwd=ROOT,
                       capture_output=True, text=True, timeout=20)
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.timeout(60)
def test_every_bad_argument_value_exits_2_and_a_busy_port_exits_1():
    """docs/agents.md: 2 for argument errors (argparse's own and bad values found later), 1 for setup errors."""
    import socket

    bad = [["-n", "300"], ["--personality", "foo"], ["--gcs", "nonsense"], ["--gcs", "127.0.0.1:70000"],
           ["--sysid-base", "0"], ["--layout", "/nonexistent/pads.json"], ["--physics-hz", "333"],
           ["--noise", "wind:x:1:0.1:0"], ["-n", "two"], ["--world-epoch", "1e9", "--speedup", "0"]]
    for args in bad:
        r = subprocess.run([sys.executable, "-m", "agents.cli", *args, "--quiet", "--duration", "0.01",
                            "--bind", "127.0.0.1", "--base-port", "0"], cwd=ROOT, capture_output=True, text=True, timeout=20)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, (args, r.returncode, r.stderr)
        assert r.stderr.startswith("swarm-sitl: error: "), (args, r.stderr)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        r = subprocess.run([sys.executable, "-m", "agents.cli", "--bind", "127.0.0.1", "--base-port",
                            str(busy.getsockname()[1]), "--quiet", "--duration", "0.01"],
                           cwd=ROOT, capture_output=True, text=True, timeout=20)
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1, (r.returncode, r.stderr)


@pytest.mark.timeout(30)
def test_sigint_ends_cleanly_and_shards_run_as_processes_on_one_world_clock(tmp_path):
    """Two shards of a world that began 3 s before they were started (--world-epoch): each joins at the world's
    time (its first stamps are past 3 s, not 0), no stamp is ever ahead of the world's time at its receipt, and
    the two shards' least lag behind the world (their clocks' offsets) agree within one control step."""
    import signal
    import time
    epoch = time.time() - 3.0
    s = Sitl(2, "--processes", "2", "--world-epoch", repr(epoch), speedup=1.0, log_dir=tmp_path)
    try:
        end = time.monotonic() + 15
        while len([h for h in s.heartbeats.values() if h.system_status == mavlink.MAV_STATE_STANDBY]) < 2:
            assert time.monotonic() < end and s.proc.poll() is None, s.output()
            s.poll(0.05)
        for sysid in (1, 2):  # LOCAL_POSITION_NED at 50 Hz
            s.send(sysid, s.enc.command_long_encode(sysid, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 32, 20000,
                                                    0, 0, 0, 0, 0))
        lags: dict[int, list[float]] = {1: [], 2: []}
        syncs: list[tuple[float, float, float]] = []  # TIMESYNC: sent, received (wall), tc1 (vehicle s)
        stop_at = None
        while stop_at is None or time.monotonic() < stop_at:
            assert time.monotonic() < end and s.proc.poll() is None, s.output()
            if stop_at is not None and len(syncs) < 20:
                s.send(1 + len(syncs) % 2, s.enc.timesync_encode(0, time.time_ns()))
            msgs = s.poll(0.05)
            wall = time.time()  # at or after every receipt of this batch
            for m in msgs:
                if m.get_type() == "LOCAL_POSITION_NED":
                    lags[m.get_srcSystem()].append((wall - epoch) - m.time_boot_ms * 1e-3)
                elif m.get_type() == "TIMESYNC" and m.tc1 != 0:
                    syncs.append((m.ts1 * 1e-9, wall, m.tc1 * 1e-9))
            if stop_at is None and all(len(v) >= 5 for v in lags.values()):
                stop_at = time.monotonic() + 1.0
        assert all(min(v) >= 0.0 for v in lags.values()), lags  # never ahead of the world
        least = [min(v) for v in lags.values()]
        assert max(least) < 3.0, least  # joined at the world's time (a clock of its own would lag 3 s + boot)
        assert abs(least[0] - least[1]) < 0.005, least  # within one control step at 200 Hz
        # TIMESYNC answers carry the time they leave at: never ahead of the world at their receipt, and the best
        # estimate (tc1 against the world at the round trip's midpoint) within half the round trip + one tick
        assert syncs and all(tc1 <= t4 - epoch for _t1, t4, tc1 in syncs), syncs
        assert min(abs(tc1 - ((t1 + t4) / 2 - epoch)) - (t4 - t1) / 2 for t1, t4, tc1 in syncs) <= 0.005, syncs
        s.proc.send_signal(signal.SIGINT)
        assert s.proc.wait(15) == 0, s.output()
        out = s.output()
        assert out.count("rejected") >= 2 and out.count(f"world clock: epoch {epoch:.6f} x1") >= 2, out[-2000:]
    finally:
        s.stop()


@pytest.mark.timeout(40)
def test_a_booting_vehicle_heartbeats_at_1_hz_answers_commands_and_keeps_the_rest(tmp_path):
    """A real autopilot heartbeats from the moment it starts (MAVSDK declares a vehicle lost after 3 s of
    silence): a 3 s boot (--boot-delay) shows HEARTBEATs in MAV_STATE_BOOT about 1 s apart, a command answered
    TEMPORARILY_REJECTED at once, and a PARAM_REQUEST_READ sent during boot answered once the firmware runs."""
    import time
    s = Sitl(1, "--personality", "px4", "--boot-delay", "3", speedup=1.0, log_dir=tmp_path)
    try:
        boot_hb: list[float] = []
        sent = ack = value = None
        end = time.monotonic() + 30
        while value is None:
            assert time.monotonic() < end and s.proc.poll() is None, s.output()[-2000:]
            for m in s.poll(0.01):
                now = time.monotonic()
                if m.get_type() == "HEARTBEAT" and m.system_status == mavlink.MAV_STATE_BOOT:
                    boot_hb.append(now)
                elif m.get_type() == "COMMAND_ACK" and ack is None:
                    ack = (m.result, now)
                elif m.get_type() == "PARAM_VALUE":
                    value = m
            if boot_hb and sent is None:
                sent = time.monotonic()
                s.send(1, s.enc.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, *[0.0] * 6))
                s.send(1, s.enc.param_request_read_encode(1, 1, b"MPC_XY_CRUISE", -1))
        assert len(boot_hb) >= 3, boot_hb
        gaps = [b - a for a, b in zip(boot_hb, boot_hb[1:])]
        assert max(gaps) < 1.6, gaps
        assert ack is not None and ack[0] == mavlink.MAV_RESULT_TEMPORARILY_REJECTED and ack[1] - sent < 0.5, ack
        assert value.param_id == "MPC_XY_CRUISE" and value.param_value == pytest.approx(5.0)
        assert value.param_type == mavlink.MAV_PARAM_TYPE_REAL32
    finally:
        s.stop()
