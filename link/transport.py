"""The transport interface: unreliable datagrams between addresses, non-blocking.

A transport never blocks and never raises on a peer's misbehaviour: `send` to an unreachable peer is counted
in `send_errors`, and `receive` returns what has arrived.  Callers poll (one event loop for a whole fleet)
or use `fileno()` with `selectors` to sleep until data arrives.
"""
from __future__ import annotations

import errno
import secrets
import socket
from collections import deque
from typing import Protocol

Address = tuple[str, int]


class TransportError(OSError):
    """A transport could not be set up (bad address, port in use)."""


class DatagramTransport(Protocol):
    local_address: Address

    def send(self, data: bytes, addr: Address) -> bool:
        """Queue one datagram; False (and a counted error) when it could not be sent."""

    def receive(self, max_datagrams: int = 1024) -> list[tuple[bytes, Address]]:
        """Every datagram that has arrived, oldest first (at most max_datagrams)."""

    def fileno(self) -> int | None:
        """A selectable file descriptor, or None when the transport is not backed by one."""

    def close(self) -> None: ...


class CountedTransport:
    """What every transport counts: `sent` and `received` datagrams (on a byte stream: chunks), and
    `send_errors`, the sends that failed (counted, never raised).  A transport's own counts come beside them."""

    def __init__(self) -> None:
        self.sent = 0
        self.received = 0
        self.send_errors = 0


class LastWrite:
    """A file-like object that keeps the last bytes written to it: the 'file' a pymavlink MAVLink object
    packs each frame into, when the caller sends the frame itself."""

    __slots__ = ("buf",)

    def __init__(self) -> None:
        self.buf = b""

    def write(self, data) -> None:
        self.buf = bytes(data)


def parse_host_port(text: str) -> Address:
    """'HOST:PORT' -> (host, port), with a clear error."""
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise TransportError(f"expected HOST:PORT, got {text!r}")
    try:
        p = int(port)
    except ValueError:
        raise TransportError(f"port must be a number in {text!r}") from None
    if not 0 <= p <= 65535:
        raise TransportError(f"port out of range in {text!r}")
    return host, p


def _free_port(kind: int, host: str) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _ephemeral_floor() -> int:
    """The lowest port the kernel hands out for a bind to port 0 (Linux's ip_local_port_range; 32768 when
    it cannot be read)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


BLOCK_FLOOR_PORT = 20000  # blocks are drawn from here up to just below the kernel's ephemeral range


def _free_port_block(kind: int, n: int, step: int, host: str, attempts: int) -> int:
    """A block is drawn at random *below* the kernel's ephemeral range, so no socket bound to port 0 (a
    ground station's, a test's, another process's) can take one of its ports between this choice and the
    vehicles' binds: a block drawn from the ephemeral range once overlapped the ground station's own
    kernel-chosen port and the SITL could not bind (CI, 2026-12-22).  Where that range leaves no room below
    it, the kernel's choice is the base, as before."""
    name = "UDP" if kind == socket.SOCK_DGRAM else "TCP"
    span = step * (n - 1)
    room = _ephemeral_floor() - span - BLOCK_FLOOR_PORT
    for _ in range(attempts):
        base = BLOCK_FLOOR_PORT + secrets.randbelow(room) if room > 1000 else _free_port(kind, host)
        if base + span > 65535:
            continue
        socks: list[socket.socket] = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, kind)
                socks.append(s)
                s.bind((host, base + step * i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise TransportError(f"no {n} free {name} ports {step} apart on {host}")


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port free on `host` now (the kernel's choice; another process may take it before you bind)."""
    return _free_port(socket.SOCK_DGRAM, host)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on `host` now (the kernel's choice; another process may take it before you listen)."""
    return _free_port(socket.SOCK_STREAM, host)


def free_udp_port_block(n: int, host: str = "127.0.0.1", attempts: int = 50) -> int:
    """A base port such that base .. base + n - 1 are all free on `host` now (best effort, bounded tries)."""
    return _free_port_block(socket.SOCK_DGRAM, n, 1, host, attempts)


def free_tcp_port_block(n: int, step: int = 10, host: str = "127.0.0.1", attempts: int = 50) -> int:
    """A base port such that base + step i (i < n) are all free on `host` now (ArduPilot SITL's 5760 + 10 i
    layout; best effort, bounded tries)."""
    return _free_port_block(socket.SOCK_STREAM, n, step, host, attempts)


class RealtimeGc:
    """Context manager for a soft-real-time loop: collect once, then freeze every object that exists, so the
    cyclic garbage collector never pauses the loop to scan a large heap that was there before it started
    (a full collection of a few million objects takes hundreds of milliseconds: longer than a vehicle's
    setpoint-loss failsafe at a high speedup).  Unfrozen on exit."""

    def __enter__(self) -> "RealtimeGc":
        import gc

        gc.collect()
        gc.freeze()
        return self

    def __exit__(self, *exc) -> None:
        import gc

        gc.unfreeze()


class UdpTransport(CountedTransport):
    """A non-blocking UDP socket bound to `bind` ('0.0.0.0', port) or an ephemeral port (port 0)."""

    def __init__(self, bind: Address = ("127.0.0.1", 0), *, recv_buffer_bytes: int = 4 << 20) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, recv_buffer_bytes)
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, recv_buffer_bytes)
            self._sock.bind(bind)
        except OSError as exc:
            self._sock.close()
            raise TransportError(f"cannot bind UDP {bind[0]}:{bind[1]}: {exc.strerror or exc}") from None
        self._sock.setblocking(False)
        self.local_address: Address = self._sock.getsockname()
        super().__init__()

    def send(self, data: bytes, addr: Address) -> bool:
        try:
            self._sock.sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            self.send_errors += 1
            return False
        except OSError as exc:  # unreachable, refused (ICMP from an earlier send), bad address
            if exc.errno not in (errno.ECONNREFUSED, errno.EHOSTUNREACH, errno.ENETUNREACH, errno.EINVAL,
                                 errno.EADDRNOTAVAIL, errno.EMSGSIZE, None):
                pass
            self.send_errors += 1
            return False
        self.sent += 1
        return True

    def receive(self, max_datagrams: int = 1024) -> list[tuple[bytes, Address]]:
        out: list[tuple[bytes, Address]] = []
        recv = self._sock.recvfrom
        for _ in range(max_datagrams):
            try:
                data, addr = recv(65535)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:  # ICMP port unreachable from an earlier sendto: not data
                continue
            except OSError:
                break
            out.append((data, addr))
        self.received += len(out)
        return out

    def fileno(self) -> int | None:
        return self._sock.fileno()

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> "UdpTransport":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class MemoryNetwork:
    """An in-memory datagram network for deterministic tests: no sockets, no clocks.

    `endpoint(addr)` creates a transport bound to `addr`; datagrams sent to an address with no endpoint are
    dropped and counted.  Delivery is immediate and in order (a test steps the parties in turn).
    """

    def __init__(self) -> None:
        self._queues: dict[Address, deque[tuple[bytes, Address]]] = {}
        self.dropped = 0

    def endpoint(self, addr: Address) -> "MemoryTransport":
        if addr in self._queues:
            raise TransportError(f"address {addr[0]}:{addr[1]} already bound")
        self._queues[addr] = deque()
        return MemoryTransport(self, addr)

    def _deliver(self, data: bytes, src: Address, dst: Address) -> bool:
        q = self._queues.get(dst)
        if q is None:
            self.dropped += 1
            return False
        q.append((bytes(data), src))
        return True

    def _unbind(self, addr: Address) -> None:
        self._queues.pop(addr, None)


class MemoryTransport(CountedTransport):
    def __init__(self, net: MemoryNetwork, addr: Address) -> None:
        self._net = net
        self.local_address = addr
        super().__init__()

    def send(self, data: bytes, addr: Address) -> bool:
        ok = self._net._deliver(data, self.local_address, addr)
        self.sent += ok
        self.send_errors += not ok
        return ok

    def receive(self, max_datagrams: int = 1024) -> list[tuple[bytes, Address]]:
        q = self._net._queues.get(self.local_address)
        out: list[tuple[bytes, Address]] = []
        while q and len(out) < max_datagrams:
            out.append(q.popleft())
        self.received += len(out)
        return out

    def fileno(self) -> int | None:
        return None

    def close(self) -> None:
        self._net._unbind(self.local_address)
