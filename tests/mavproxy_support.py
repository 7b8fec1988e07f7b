"""MAVProxy driven without a terminal, for the tests: its shell reads commands from a pipe, and a test sends each
one when MAVProxy's output shows the previous step done (no sleeps as synchronisation)."""
from __future__ import annotations

import os
import select
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

_BESIDE = Path(sys.executable).with_name("mavproxy.py")
MAVPROXY = str(_BESIDE) if _BESIDE.exists() else shutil.which("mavproxy.py")

needs_mavproxy = pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed")


def start_sitl(port: int, *extra: str) -> subprocess.Popen:
    """One swarm-sitl vehicle on 127.0.0.1:`port`, no fixed ground station (MAVProxy connects with udpout)."""
    root = Path(__file__).resolve().parents[1]
    return subprocess.Popen([sys.executable, "-m", "agents.cli", "-n", "1", "--bind", "127.0.0.1", "--base-port",
                             str(port), "--gcs", "none", "--speedup", "1", "--quiet", *extra], cwd=root,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def stop_sitl(sitl: subprocess.Popen) -> int:
    """SIGTERM, then SIGKILL after 10 s; its exit code."""
    sitl.terminate()
    try:
        return sitl.wait(10)
    except subprocess.TimeoutExpired:
        sitl.kill()
        return sitl.wait()


class MavproxyShell:
    """`mavproxy.py --master=MASTER` in `state_dir`; `wait(needle)` reads its output until it shows `needle`."""

    def __init__(self, master: str, state_dir: Path, modules: str = "cmdlong,param,mode,arm,misc,ftp") -> None:
        self.text = ""
        self.proc = subprocess.Popen([sys.executable, MAVPROXY, f"--master={master}",
                                      f"--default-modules={modules}",
                                      f"--state-basedir={state_dir}"],
                                     cwd=state_dir, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))

    def wait(self, needle: str, wall_s: float = 20.0) -> None:
        end = time.monotonic() + wall_s
        while needle not in self.text:
            assert time.monotonic() < end, f"MAVProxy never printed {needle!r}:\n{self.text[-3000:]}"
            assert self.proc.poll() is None, f"MAVProxy exited:\n{self.text[-3000:]}"
            r, _, _ = select.select([self.proc.stdout], [], [], 0.2)
            if r:
                self.text += os.read(self.proc.stdout.fileno(), 65536).decode("utf-8", "replace")

    def send(self, cmd: str) -> None:
        self.proc.stdin.write((cmd + "\n").encode())
        self.proc.stdin.flush()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()  # MAVProxy ignores SIGTERM for seconds; it is only our test client
            self.proc.wait()
        self.proc.stdin.close()
        self.proc.stdout.close()

    def __enter__(self) -> "MavproxyShell":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
