"""A small pymavlink ground-station client for the swarm-sitl tests (real UDP on 127.0.0.1).

Every wait is bounded in two ways: a deadline in the vehicle's simulated time (time_boot_ms of what it sends)
and a wall-clock guard, so a broken simulator fails a test instead of hanging it.
"""
from __future__ import annotations

import os
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from link.transport import free_udp_port_block

ROOT = Path(__file__).resolve().parents[1]


def free_port_block(n: int) -> int:
    return free_udp_port_block(n)


class Sitl:
    """swarm-sitl in its own process, and a GCS socket it sends to."""

    def __init__(self, n: int, *extra: str, speedup: float = 4.0, gcs: bool = True, log_dir: Path | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.n = n
        self.base_port = free_port_block(n)
        self.enc = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        if log_dir is None:
            import tempfile
            log_dir = Path(tempfile.gettempdir())
        self.log = open(log_dir / f"swarm-sitl-{os.getpid()}-{self.base_port}.log", "w+")
        gcs_arg = f"127.0.0.1:{self.sock.getsockname()[1]}" if gcs else "none"
        cmd = [sys.executable, "-m", "agents.cli", "-n", str(n), "--bind", "127.0.0.1", "--base-port",
               str(self.base_port), "--gcs", gcs_arg, "--speedup", str(speedup), "--status-interval", "5", *extra]
        self.t_start = time.monotonic()
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=self.log, stderr=subprocess.STDOUT)
        self.time_ms: dict[int, int] = {}
        self.heartbeats: dict[int, mavlink.MAVLink_heartbeat_message] = {}
        self.first_heartbeat_wall: dict[int, float] = {}
        self.statustexts: list[tuple[int, int, str]] = []
        self.backlog: list = []

    # ---- io -------------------------------------------------------------------------------------
    def port(self, sysid: int) -> int:
        return self.base_port + sysid - 1

    def send(self, sysid: int, msg) -> None:
        self.sock.sendto(msg.pack(self.enc), ("127.0.0.1", self.port(sysid)))

    def send_raw(self, sysid: int, data: bytes) -> None:
        try:
            self.sock.sendto(data, ("127.0.0.1", self.port(sysid)))
        except BlockingIOError:
            pass

    def poll(self, timeout_s: float = 0.05) -> list:
        """Messages that arrived within timeout_s (wall); updates each vehicle's simulated clock."""
        out, self.backlog = self.backlog, []
        r, _, _ = select.select([self.sock], [], [], 0.0 if out else timeout_s)
        if not r:
            return out
        for _ in range(4096):
            try:
                data, _addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            for m in self.parser.parse_buffer(data) or ():
                if m.get_type() == "BAD_DATA":
                    continue
                sid = m.get_srcSystem()
                tb = getattr(m, "time_boot_ms", None)
                if tb is not None:
                    self.time_ms[sid] = max(self.time_ms.get(sid, 0), tb)
                t = m.get_type()
                if t == "HEARTBEAT":
                    self.heartbeats[sid] = m
                    self.first_heartbeat_wall.setdefault(sid, time.monotonic() - self.t_start)
                elif t == "STATUSTEXT":
                    self.statustexts.append((sid, self.time_ms.get(sid, 0), m.text))
                out.append(m)
        return out

    def booted(self) -> list[int]:
        """The sysids whose last HEARTBEAT is past MAV_STATE_BOOT (their firmware runs)."""
        return [sid for sid, hb in self.heartbeats.items() if hb.system_status != mavlink.MAV_STATE_BOOT]

    def sim_s(self, sysid: int) -> float:
        return self.time_ms.get(sysid, 0) / 1000.0

    def collect(self, sysid: int, sim_duration_s: float, *, wall_guard_s: float = 30.0, on_msg=None) -> list:
        """Everything vehicle `sysid` sends during `sim_duration_s` of its simulated time."""
        self.need_clock(sysid)
        t_end = self.sim_s(sysid) + sim_duration_s
        wall_end = time.monotonic() + wall_guard_s
        got = []
        now = self.sim_s(sysid)
        while now < t_end:
            assert time.monotonic() < wall_end, f"vehicle {sysid} simulated time stalled at {self.sim_s(sysid)}"
            msgs = self.poll()
            for k, m in enumerate(msgs):  # one poll may hold seconds of a backlog: stop at t_end exactly
                tb = getattr(m, "time_boot_ms", None) if m.get_srcSystem() == sysid else None
                if tb is not None:
                    now = max(now, tb / 1000.0)
                    if now >= t_end:
                        self.backlog = msgs[k:] + self.backlog
                        break
                if m.get_srcSystem() == sysid:
                    got.append(m)
                if on_msg is not None:
                    on_msg(m)
        return got

    def wait_for(self, sysid: int, pred, sim_timeout_s: float, *, what: str = "", wall_guard_s: float = 30.0,
                 on_msg=None):
        """The first message of vehicle `sysid` satisfying pred, within sim_timeout_s of its simulated time."""
        self.need_clock(sysid)
        t_end = self.sim_s(sysid) + sim_timeout_s
        wall_end = time.monotonic() + wall_guard_s
        while True:
            for m in self.poll():
                if on_msg is not None:
                    on_msg(m)
                if m.get_srcSystem() == sysid and pred(m):
                    return m
            assert self.sim_s(sysid) <= t_end, f"timeout (sim {sim_timeout_s} s) waiting for {what}"
            assert time.monotonic() < wall_end, f"wall guard waiting for {what} (sim t={self.sim_s(sysid)})"

    def need_clock(self, sysid: int) -> None:
        """Make sure vehicle `sysid` sends something with time_boot_ms (SYSTEM_TIME at 10 Hz)."""
        if sysid in self.time_ms:
            return
        self.command(sysid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 100000)
        wall_end = time.monotonic() + 10.0
        while sysid not in self.time_ms:
            assert time.monotonic() < wall_end, f"no clock from vehicle {sysid}"
            self.poll()

    def command(self, sysid: int, command: int, *params: float, wait_s: float = 10.0) -> int:
        """COMMAND_LONG and its COMMAND_ACK result (wall-bounded: used before the clock is known too)."""
        p = list(params) + [0.0] * (7 - len(params))
        self.send(sysid, self.enc.command_long_encode(sysid, 1, command, 0, *p))
        wall_end = time.monotonic() + wait_s
        kept: list = []  # everything else that arrives meanwhile is kept for the next poll()
        try:
            while time.monotonic() < wall_end:
                msgs = self.poll()
                for k, m in enumerate(msgs):
                    if m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == sysid and m.command == command:
                        kept += msgs[k + 1:]
                        return m.result
                    kept.append(m)
                del kept[:-20000]
        finally:
            self.backlog = kept + self.backlog
        raise AssertionError(f"no COMMAND_ACK for command {command} from {sysid}")

    def gcs_heartbeat(self, sysid: int) -> None:
        self.send(sysid, self.enc.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.sock.close()
        self.log.flush()
        return self.proc.returncode

    def output(self) -> str:
        self.log.flush()
        self.log.seek(0)
        return self.log.read()
