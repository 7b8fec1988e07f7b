"""Test relays that stand in for real links (test infrastructure: they read the wall clock, no test asserts on
their timing).

`Radio`: two pty pairs joined by a thread that forwards bytes each way at most at `rate_bytes_s`, as a telemetry
radio pair does (what arrives faster is read later, never more than the rate; a full receiver drops, counted).
One side's slave is the vehicle's serial device, the other's the ground station's.

`TcpRelay`: listens on a free port and forwards each client to an upstream TCP server; `cut()` resets every
connection and refuses (accepts and resets) new ones until `restore()`: a link that drops mid-flight.

`UdpRelay`: stands between a swarm-sitl process (its `--gcs` is the relay's port) and a ground station's UDP
port: each vehicle's datagrams go on from a socket of their own (the ground station sees one source per vehicle,
as without the relay), the answers go back to the vehicle from the relay's port.  `cut(sysid)` drops everything
from and to that vehicle from then on (silent and deaf to the ground station, it flies on by its own failsafe);
the relay keeps what it said (`kept[sysid]`, the raw datagrams) for a test's oracle."""
from __future__ import annotations

import os
import select
import socket
import struct
import threading
import time
import tty
from collections import defaultdict


def _pty() -> tuple[int, int, str]:
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


class Radio:
    def __init__(self, rate_bytes_s: float, burst_bytes: int = 256) -> None:
        self.rate_bytes_s = rate_bytes_s
        self.burst_bytes = burst_bytes
        self._a_master, self._a_slave, self.vehicle_device = _pty()
        self._b_master, self._b_slave, self.gcs_device = _pty()
        self.forwarded = [0, 0]  # vehicle -> GCS, GCS -> vehicle
        self.dropped = [0, 0]
        self._stop_r, self._stop_w = os.pipe()
        self._thread = threading.Thread(target=self._run, name="radio", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        pairs = [(self._a_master, self._b_master), (self._b_master, self._a_master)]
        tokens = [float(self.burst_bytes)] * 2
        last = time.monotonic()
        while True:
            now = time.monotonic()
            for d in range(2):
                tokens[d] = min(self.burst_bytes, tokens[d] + (now - last) * self.rate_bytes_s)
            last = now
            ready = [pairs[d][0] for d in range(2) if tokens[d] >= 1.0]
            r, _, _ = select.select([self._stop_r, *ready], [], [], 0.002)
            if self._stop_r in r:
                return
            for d, (src, dst) in enumerate(pairs):
                if src not in r:
                    continue
                try:
                    data = os.read(src, int(tokens[d]))
                except (BlockingIOError, OSError):
                    continue
                tokens[d] -= len(data)
                try:
                    n = os.write(dst, data)
                except (BlockingIOError, OSError):
                    n = 0
                self.forwarded[d] += n
                self.dropped[d] += len(data) - n

    def close(self) -> None:
        os.write(self._stop_w, b"x")
        self._thread.join(5)
        for fd in (self._a_master, self._a_slave, self._b_master, self._b_slave, self._stop_r, self._stop_w):
            os.close(fd)


def _reset(s: socket.socket) -> None:
    """Close with a RST (SO_LINGER 0), as a link that dies does, not an orderly FIN."""
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    except OSError:
        pass
    s.close()


class TcpRelay:
    def __init__(self, upstream: tuple[str, int]) -> None:
        self.upstream = upstream
        self._listen = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listen.bind(("127.0.0.1", 0))
        self._listen.listen(4)
        self.port = self._listen.getsockname()[1]
        self._pairs: list[tuple[socket.socket, socket.socket]] = []
        self._cut = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.connections = 0
        self.refused = 0
        self._thread = threading.Thread(target=self._run, name="tcp-relay", daemon=True)
        self._thread.start()

    def cut(self) -> None:
        with self._lock:
            self._cut.set()
            for a, b in self._pairs:
                _reset(a)
                _reset(b)
            self._pairs = []

    def restore(self) -> None:
        self._cut.clear()

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                socks = [self._listen] + [s for p in self._pairs for s in p]
            try:
                r, _, _ = select.select(socks, [], [], 0.01)
            except (OSError, ValueError):  # a socket closed by cut() meanwhile
                continue
            with self._lock:
                for s in r:
                    if s is self._listen:
                        c, _ = self._listen.accept()
                        if self._cut.is_set():
                            _reset(c)
                            self.refused += 1
                            continue
                        try:
                            u = socket.create_connection(self.upstream, timeout=5)
                        except OSError:  # the vehicle is not listening yet: the client retries
                            _reset(c)
                            self.refused += 1
                            continue
                        self._pairs.append((c, u))
                        self.connections += 1
                        continue
                    pair = next((p for p in self._pairs if s in p), None)
                    if pair is None:
                        continue
                    other = pair[1] if s is pair[0] else pair[0]
                    try:
                        data = s.recv(65536)
                        if data:
                            other.sendall(data)
                            continue
                    except OSError:
                        pass
                    _reset(pair[0])
                    _reset(pair[1])
                    self._pairs.remove(pair)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.cut()
        self._listen.close()


def _sysid(datagram: bytes) -> int | None:
    """The sender's sysid of a datagram's first MAVLink frame (v2: byte 5, v1: byte 3)."""
    if len(datagram) >= 6 and datagram[0] == 0xFD:
        return datagram[5]
    if len(datagram) >= 4 and datagram[0] == 0xFE:
        return datagram[3]
    return None


class UdpRelay:
    def __init__(self, gcs: tuple[str, int]) -> None:
        self.gcs = gcs
        self._vehicles = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._vehicles.bind(("127.0.0.1", 0))
        self.port = self._vehicles.getsockname()[1]
        self._up: dict[tuple, socket.socket] = {}  # vehicle address -> its socket towards the ground station
        self._down: dict[socket.socket, tuple] = {}
        self.sysid_of: dict[tuple, int | None] = {}
        self.cut_sysids: set[int] = set()
        self.kept: dict[int, list[bytes]] = defaultdict(list)
        self.dropped = [0, 0]  # vehicle -> GCS, GCS -> vehicle
        self._stop_r, self._stop_w = os.pipe()
        self._thread = threading.Thread(target=self._run, name="udp-relay", daemon=True)
        self._thread.start()

    def cut(self, sysid: int) -> None:
        self.cut_sysids.add(sysid)

    def _run(self) -> None:
        while True:
            r, _, _ = select.select([self._stop_r, self._vehicles, *self._down], [], [], 0.05)
            if self._stop_r in r:
                return
            for s in r:
                try:
                    data, src = s.recvfrom(65536)
                except OSError:
                    continue
                if s is self._vehicles:  # a vehicle's datagram, on to the ground station
                    sysid = self.sysid_of.setdefault(src, _sysid(data))
                    if sysid in self.cut_sysids:
                        self.kept[sysid].append(data)
                        self.dropped[0] += 1
                        continue
                    up = self._up.get(src)
                    if up is None:
                        up = self._up[src] = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                        up.bind(("127.0.0.1", 0))
                        self._down[up] = src
                    up.sendto(data, self.gcs)
                else:  # the ground station's answer, back to the vehicle
                    dst = self._down[s]
                    if self.sysid_of.get(dst) in self.cut_sysids:
                        self.dropped[1] += 1
                        continue
                    try:
                        self._vehicles.sendto(data, dst)
                    except OSError:
                        pass

    def close(self) -> None:
        os.write(self._stop_w, b"x")
        self._thread.join(5)
        for sock in (self._vehicles, *self._down):
            sock.close()
        os.close(self._stop_r)
        os.close(self._stop_w)
