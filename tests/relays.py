"""Test relays that stand in for real links (test infrastructure: they read the wall clock, no test asserts on
their timing).

`Radio`: two pty pairs joined by a thread that forwards bytes each way at most at `rate_bytes_s`, as a telemetry
radio pair does (what arrives faster is read later, never more than the rate; a full receiver drops, counted).
One side's slave is the vehicle's serial device, the other's the ground station's.

`TcpRelay`: listens on a free port and forwards each client to an upstream TCP server; `cut()` resets every
connection and refuses (accepts and resets) new ones until `restore()`: a link that drops mid-flight."""
from __future__ import annotations

import os
import select
import socket
import struct
import threading
import time
import tty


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
