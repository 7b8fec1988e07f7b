"""Child processes of the tests (swarm-sitl, routers, MAVProxy): stopping them, and flying a mission
against them so that they are stopped whatever happens."""
from __future__ import annotations

import contextlib
import signal
import subprocess


def stop(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """SIGCONT (a stopped process cannot act on SIGTERM), SIGTERM, then SIGKILL; always reaped."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGCONT)
            proc.terminate()
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=timeout_s)


def fly_then_stop(station, mission, procs: list[subprocess.Popen], *, max_wall_s: float, on_step=None) -> None:
    """`gcs.cli.fly` the mission quietly; then, whatever happened, close the station and stop every process."""
    from gcs.cli import fly

    try:
        fly(station, mission, quiet=True, max_wall_s=max_wall_s, on_step=on_step)
    finally:
        station.close()
        for p in procs:
            stop(p)
