"""MAVProxy, a real ground station, flies a swarm-sitl vehicle: it connects to one vehicle's own port
(udpout), sees an ArduCopter, and `mode GUIDED` and `arm throttle` succeed.  MAVProxy runs without a terminal:
its shell reads commands from a pipe, and the test sends each one when MAVProxy's output shows the previous step
done (no sleeps as synchronisation)."""
from __future__ import annotations

import os
import select
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_agents_support import ROOT, free_port_block

pytestmark = pytest.mark.network

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")


@pytest.mark.timeout(60)
@pytest.mark.skipif(not MAVPROXY.exists() and shutil.which("mavproxy.py") is None, reason="MAVProxy not installed")
def test_mavproxy_sees_a_copter_sets_guided_and_arms(tmp_path):
    port = free_port_block(1)
    sitl = subprocess.Popen([sys.executable, "-m", "agents.cli", "-n", "1", "--bind", "127.0.0.1", "--base-port",
                             str(port), "--gcs", "none", "--speedup", "1", "--quiet"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    exe = str(MAVPROXY) if MAVPROXY.exists() else shutil.which("mavproxy.py")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    mp = subprocess.Popen([sys.executable, exe, f"--master=udpout:127.0.0.1:{port}",
                           "--default-modules=cmdlong,param,mode,arm,misc,ftp", f"--state-basedir={tmp_path}"],
                          cwd=tmp_path, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          env=env)
    text = ""

    def wait_output(needle: str, wall_s: float = 20.0) -> None:
        nonlocal text
        end = time.monotonic() + wall_s
        while needle not in text:
            assert time.monotonic() < end, f"MAVProxy never printed {needle!r}:\n{text[-3000:]}"
            assert mp.poll() is None, f"MAVProxy exited:\n{text[-3000:]}"
            r, _, _ = select.select([mp.stdout], [], [], 0.2)
            if r:
                text += os.read(mp.stdout.fileno(), 65536).decode("utf-8", "replace")

    def send(cmd: str) -> None:
        mp.stdin.write((cmd + "\n").encode())
        mp.stdin.flush()

    try:
        wait_output("Detected vehicle 1:1")
        wait_output("STABILIZE>")  # MAVProxy knows it as an ArduCopter (its Copter mode table)
        wait_output("parameters")  # the PARAM_* download after the MAVFTP NAK (the ftp module tries first)
        send("mode GUIDED")
        wait_output("DO_SET_MODE: ACCEPTED")
        wait_output("GUIDED>")
        send("arm throttle")
        wait_output("COMPONENT_ARM_DISARM: ACCEPTED")
        wait_output("ARMED")
        assert "Arming checks disabled" not in text
    finally:
        if mp.poll() is None:
            mp.kill()  # MAVProxy ignores SIGTERM for seconds; it is only our test client
            mp.wait()
        sitl.terminate()
        try:
            rc = sitl.wait(10)
        except subprocess.TimeoutExpired:
            sitl.kill()
            rc = sitl.wait()
    assert rc == 0, sitl.stderr.read().decode()
