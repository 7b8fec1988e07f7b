"""Byte-stream transports behind the datagram seam: TCP (client and server) and serial ports (radios, USB).

A stream transport is a `link.transport.DatagramTransport` whose "datagrams" are byte chunks: `receive()`
returns whatever bytes each connection delivered (a frame may be split across chunks, or chunks may hold
several frames: receivers parse a byte stream, the class attribute `stream` tells them so, as on Zenoh), and `send(data, addr)` writes one
whole unit to the connection `addr` or drops it whole (never half a frame on the wire).  Writes never block:
what the kernel does not take at once waits in a bounded per-connection buffer; a unit that does not fit is
dropped and counted (`dropped_units`, `send_errors`), so a slow link sheds load instead of queueing latency.

Each transport owns a `selectors` selector over its sockets or device, and `fileno()` is the selector's own
descriptor (an epoll descriptor is readable when any of its members is), so the descriptor stays the same
across accepts and reconnections and one `select`/`poll` over many transports still sleeps until data arrives.

    TcpServerTransport(("127.0.0.1", 5760))   listens; every accepted client is a peer (ArduPilot SITL's TCP)
    TcpClientTransport(("127.0.0.1", 5760))   connects, and reconnects with exponential back-off when the peer
                                              drops or refuses (MAVProxy's tcp: does the same, blocking)
    SerialTransport("/dev/ttyUSB0", 57600)    a raw 8N1 serial port (or a pty), written at most at the line's
                                              byte rate (baud / 10) so its output queue never grows

Only these read a clock (the back-off and the serial pacing), and take it injected.
"""
from __future__ import annotations

import errno
import os
import selectors
import socket
import time
from collections.abc import Callable

from link.transport import Address, CountedTransport, TransportError

Clock = Callable[[], float]

MAX_PENDING_BYTES = 64 << 10
"""Bytes a connection may hold that the kernel has not taken yet (TCP); past this, units are dropped."""


class Pacer:
    """A token bucket: `rate_bytes_s` sustained, bursts up to `burst_bytes`; `take(n)` False = over the rate."""

    def __init__(self, rate_bytes_s: float, burst_bytes: float, clock: Clock = time.monotonic) -> None:
        if not rate_bytes_s > 0:
            raise ValueError(f"rate must be > 0 bytes/s, got {rate_bytes_s!r}")
        self.rate_bytes_s = float(rate_bytes_s)
        self.burst_bytes = max(float(burst_bytes), 1.0)
        self._clock = clock
        self._tokens = self.burst_bytes
        self._t = clock()

    def take(self, n: int) -> bool:
        now = self._clock()
        self._tokens = min(self.burst_bytes, self._tokens + (now - self._t) * self.rate_bytes_s)
        self._t = now
        if n > self._tokens:
            return False
        self._tokens -= n
        return True


class _Conn:
    """One open connection: its socket or descriptor and the bytes the kernel has not taken yet."""

    __slots__ = ("fd", "sock", "addr", "out", "writing")

    def __init__(self, fd: int, sock: socket.socket | None, addr: Address) -> None:
        self.fd = fd
        self.sock = sock
        self.addr = addr
        self.out = bytearray()
        self.writing = False  # registered for EVENT_WRITE (while `out` holds bytes)


class _StreamBase(CountedTransport):
    """Connections by address, the selector, bounded non-blocking writes and counters."""

    stream = True

    def __init__(self, max_pending_bytes: int = MAX_PENDING_BYTES) -> None:
        super().__init__()
        self._sel = selectors.DefaultSelector()
        self._conns: dict[Address, _Conn] = {}
        self.max_pending_bytes = int(max_pending_bytes)
        self.local_address: Address = ("", 0)
        self.dropped_units = 0
        self.tx_bytes = 0
        self.rx_bytes = 0
        self.disconnects = 0
        """Connections that failed (EOF, reset, hang-up); not those closed by `close()`."""

    # -- hooks --
    def _read(self, c: _Conn) -> bytes:
        raise NotImplementedError

    def _write(self, c: _Conn, data: bytes | bytearray) -> int:
        raise NotImplementedError

    def _lost(self, c: _Conn) -> None:
        """The connection failed (EOF, reset, hang-up): forget it."""
        self._drop(c)

    def _service(self) -> None:
        """Accept, connect or reopen (called at every send and receive)."""

    def _admit(self, c: _Conn, n: int) -> bool:
        """Whether `n` more bytes may go to `c` now (the serial port's pacing)."""
        return True

    # -- the transport --
    def connected_peers(self) -> list[Address]:
        """The addresses of the open connections (a vehicle sends its telemetry to every one)."""
        return list(self._conns)

    def _add(self, c: _Conn) -> None:
        self._conns[c.addr] = c
        self._sel.register(c.fd, selectors.EVENT_READ, c)

    def _drop(self, c: _Conn, lost: bool = True) -> None:
        if self._conns.get(c.addr) is c:
            del self._conns[c.addr]
            self.disconnects += lost
        try:
            self._sel.unregister(c.fd)
        except (KeyError, ValueError):
            pass
        if c.sock is not None:
            c.sock.close()
        else:
            try:
                os.close(c.fd)
            except OSError:
                pass

    def _want_write(self, c: _Conn, on: bool) -> None:
        if c.writing == on:
            return
        c.writing = on
        try:
            self._sel.modify(c.fd, selectors.EVENT_READ | (selectors.EVENT_WRITE if on else 0), c)
        except (KeyError, ValueError):
            pass

    def _flush(self, c: _Conn) -> bool:
        while c.out:
            try:
                n = self._write(c, c.out)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._lost(c)
                return False
            if n <= 0:
                break
            del c.out[:n]
            self.tx_bytes += n
        self._want_write(c, bool(c.out))
        return True

    def send(self, data: bytes, addr: Address) -> bool:
        self._service()
        c = self._conns.get(addr)
        if c is None or len(c.out) + len(data) > self.max_pending_bytes or not self._admit(c, len(data)):
            self.send_errors += 1
            self.dropped_units += c is not None
            return False
        had = bool(c.out)
        c.out += data
        if not had and not self._flush(c):
            self.send_errors += 1
            return False
        self.sent += 1
        return True

    def receive(self, max_datagrams: int = 1024) -> list[tuple[bytes, Address]]:
        self._service()
        out: list[tuple[bytes, Address]] = []
        for c in list(self._conns.values()):
            if c.out and not self._flush(c):
                continue
            for _ in range(64):  # bounded per call: one busy connection cannot starve the loop
                if len(out) >= max_datagrams:
                    break
                try:
                    data = self._read(c)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    self._lost(c)
                    break
                if not data:  # EOF
                    self._lost(c)
                    break
                self.rx_bytes += len(data)
                out.append((data, c.addr))
        self.received += len(out)
        return out

    def fileno(self) -> int | None:
        return self._sel.fileno() if hasattr(self._sel, "fileno") else None

    def close(self) -> None:
        for c in list(self._conns.values()):
            self._drop(c, lost=False)
        self._sel.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _SocketStream(_StreamBase):
    def _read(self, c: _Conn) -> bytes:
        return c.sock.recv(65536)

    def _write(self, c: _Conn, data) -> int:
        return c.sock.send(data)


def _tcp_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setblocking(False)
    return s


class TcpServerTransport(_SocketStream):
    """Listens on `bind`; each accepted client is a connection, addressed by its (host, port)."""

    def __init__(self, bind: Address = ("127.0.0.1", 0), *, max_clients: int = 8,
                 max_pending_bytes: int = MAX_PENDING_BYTES) -> None:
        super().__init__(max_pending_bytes)
        self._listen = _tcp_socket()
        try:
            self._listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listen.bind(bind)
            self._listen.listen(max_clients)
        except OSError as exc:
            self._listen.close()
            self._sel.close()
            raise TransportError(f"cannot listen on TCP {bind[0]}:{bind[1]}: {exc.strerror or exc}") from None
        self._sel.register(self._listen.fileno(), selectors.EVENT_READ, None)
        self.local_address = self._listen.getsockname()
        self.max_clients = max_clients
        self.accepted = 0
        self.refused_clients = 0

    def _service(self) -> None:
        for _ in range(4):
            try:
                sock, addr = self._listen.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if len(self._conns) >= self.max_clients:
                sock.close()
                self.refused_clients += 1
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.accepted += 1
            self._add(_Conn(sock.fileno(), sock, addr[:2]))

    def close(self) -> None:
        super().close()
        self._listen.close()


class TcpClientTransport(_SocketStream):
    """Connects to `remote` and keeps connecting: after a refusal or a drop it waits `backoff_s`, doubling up
    to `max_backoff_s` while attempts fail, and reset once a connection is up.  The one connection is
    addressed by `remote` whether or not it is up (a send while it is down is counted and dropped)."""

    def __init__(self, remote: Address, *, backoff_s: float = 0.05, max_backoff_s: float = 1.0,
                 clock: Clock = time.monotonic, max_pending_bytes: int = MAX_PENDING_BYTES) -> None:
        super().__init__(max_pending_bytes)
        try:
            infos = socket.getaddrinfo(remote[0], remote[1], socket.AF_INET, socket.SOCK_STREAM)
        except OSError:
            self._sel.close()
            raise TransportError(f"cannot resolve host {remote[0]!r}") from None
        self.remote: Address = remote
        self._target = infos[0][4][:2]
        self._clock = clock
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self._delay_s = backoff_s
        self._next_attempt = -float("inf")
        self._pending: socket.socket | None = None  # a connect in progress
        self.connects = 0
        self.attempts = 0
        self.failed_attempts = 0
        self._attempt_t = 0.0
        self._service()

    def connected_peers(self) -> list[Address]:
        return list(self._conns)

    def _lost(self, c: _Conn) -> None:
        self._drop(c)
        self._next_attempt = self._clock() + self._delay_s

    def _service(self) -> None:
        if self._conns:
            return
        now = self._clock()
        if self._pending is not None:
            s = self._pending
            err = s.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
            if err == 0:
                try:
                    s.getpeername()
                except OSError:  # still connecting
                    return
                self._pending = None
                self._sel.unregister(s.fileno())
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self.local_address = s.getsockname()
                self.connects += 1
                self._delay_s = self.backoff_s
                self._add(_Conn(s.fileno(), s, self.remote))
                return
            self._sel.unregister(s.fileno())
            s.close()
            self._pending = None
            self._fail()
            return
        if now < self._next_attempt:
            return
        s = _tcp_socket()
        self.attempts += 1
        self._attempt_t = now
        rc = s.connect_ex(self._target)
        if rc not in (0, errno.EINPROGRESS, errno.EALREADY, errno.EWOULDBLOCK):
            s.close()
            self._fail()
            return
        self._pending = s
        self._sel.register(s.fileno(), selectors.EVENT_WRITE, None)

    def _fail(self) -> None:
        """The attempt failed: the next one `_delay_s` after this one began, the delay doubled."""
        self.failed_attempts += 1
        self._next_attempt = self._attempt_t + self._delay_s
        self._delay_s = min(self._delay_s * 2.0, self.max_backoff_s)

    @property
    def connected(self) -> bool:
        return bool(self._conns)

    def close(self) -> None:
        if self._pending is not None:
            self._sel.unregister(self._pending.fileno())
            self._pending.close()
            self._pending = None
        super().close()


BAUD_RATES = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000, 1500000, 2000000)


SERIAL_BURST_BYTES = 2048


DEFAULT_BAUD = 57600
"""SiK radios' and MAVProxy's default."""


def parse_serial_device(text: str) -> tuple[str, int]:
    """'DEVICE', 'DEVICE:BAUD' or 'DEVICE,BAUD' (mavutil's spelling) -> (device, baud), with a clear error."""
    sep = "," if "," in text else ":"
    device, found, baud = text.rpartition(sep)
    if not found:
        device, baud = text, str(DEFAULT_BAUD)
    if not device:
        raise TransportError(f"expected DEVICE[:BAUD], got {text!r}")
    try:
        b = int(baud)
    except ValueError:
        raise TransportError(f"baud rate must be a number, got {baud!r} in {text!r}") from None
    if b not in BAUD_RATES:
        raise TransportError(f"unsupported baud rate {b} (use one of {', '.join(map(str, BAUD_RATES))})")
    return device, b


def line_rate_bytes_s(baud: int) -> float:
    """The payload byte rate of an 8N1 serial line: ten bits per byte (57600 baud: 5760 bytes/s)."""
    return baud / 10.0


class SerialTransport(_StreamBase):
    """A serial device in raw 8N1 mode at `baud`, non-blocking (termios directly: no flow control, no echo).

    Writes are paced to the line's byte rate (`line_rate_bytes_s`; bursts of 0.1 s of it, and at least
    `SERIAL_BURST_BYTES`, half a kernel tty buffer, so one tick's telemetry always fits): beyond it a unit is
    dropped and counted rather than left to wait in the kernel's output queue (seconds of latency on a radio).
    If the device goes away (a USB adapter unplugged, the pty's other side closed) it is reopened every
    `reopen_s`.  The one connection is addressed by (device, baud)."""

    def __init__(self, device: str, baud: int = 57600, *, reopen_s: float = 0.5, clock: Clock = time.monotonic,
                 pace: bool = True) -> None:
        super().__init__(max_pending_bytes=4096)
        if baud not in BAUD_RATES:
            self._sel.close()
            raise TransportError(f"unsupported baud rate {baud} (use one of {', '.join(map(str, BAUD_RATES))})")
        self.device = device
        self.baud = baud
        self.local_address = (device, baud)
        self._clock = clock
        self.reopen_s = reopen_s
        self._next_open = -float("inf")
        rate = line_rate_bytes_s(baud)
        self.pacer = Pacer(rate, max(rate * 0.1, SERIAL_BURST_BYTES), clock) if pace else None
        self.reopens = 0
        self._open(first=True)

    def _open(self, first: bool = False) -> None:
        import termios

        try:
            fd = os.open(self.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            if first:
                self._sel.close()
                raise TransportError(f"cannot open serial device {self.device}: {exc.strerror or exc}") from None
            self._next_open = self._clock() + self.reopen_s
            return
        try:
            attrs = termios.tcgetattr(fd)
            speed = getattr(termios, f"B{self.baud}")
            iflag, oflag, cflag, lflag = attrs[:4]
            iflag &= ~(termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP | termios.INLCR
                       | termios.IGNCR | termios.ICRNL | termios.IXON | termios.IXOFF | termios.IXANY)
            oflag &= ~termios.OPOST
            lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
            cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | getattr(termios, "CRTSCTS", 0))
            cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
            attrs[:6] = [iflag, oflag, cflag, lflag, speed, speed]
            attrs[6][termios.VMIN] = 1  # with O_NONBLOCK: EAGAIN when empty (VMIN 0 reads b"", taken for EOF)
            attrs[6][termios.VTIME] = 0
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except (termios.error, OSError) as exc:
            os.close(fd)
            if first:
                self._sel.close()
                raise TransportError(f"{self.device} is not a serial port: {exc}") from None
            self._next_open = self._clock() + self.reopen_s
            return
        if not first:
            self.reopens += 1
        self._add(_Conn(fd, None, self.local_address))

    def _service(self) -> None:
        if not self._conns and self._clock() >= self._next_open:
            self._open()

    def _lost(self, c: _Conn) -> None:
        self._drop(c)
        self._next_open = self._clock() + self.reopen_s

    def _admit(self, c: _Conn, n: int) -> bool:
        return self.pacer is None or self.pacer.take(n)

    def _read(self, c: _Conn) -> bytes:
        try:
            return os.read(c.fd, 65536)
        except OSError as exc:
            if exc.errno == errno.EAGAIN:
                raise BlockingIOError from None
            raise

    def _write(self, c: _Conn, data) -> int:
        return os.write(c.fd, data)
