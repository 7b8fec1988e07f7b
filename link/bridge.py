"""``swarm-bridge``: stock MAVLink UDP endpoints on the Zenoh key space, and a Zenoh group as a UDP endpoint.

    swarm-bridge vehicles --udp udpin:127.0.0.1:14550 --zenoh tcp/10.0.0.1:7447 --group alpha
        vehicles on UDP (a flight controller behind mavlink-router, an ArduPilot or PX4 SITL, swarm-sitl over
        UDP) onto Zenoh: each vehicle's frames on quadswarm/alpha/<sysid>/up, a liveliness token
        quadswarm/alpha/<sysid> while it is heard, and what ground stations put on its .../down (or on the
        group's broadcast key) sent to the UDP address it was heard from.
    swarm-bridge gcs --udp udpout:127.0.0.1:14550 --zenoh tcp/10.0.0.1:7447 --group alpha
        a ground station on UDP (MAVProxy, QGroundControl, MAVSDK) sees and commands the group's vehicles that
        live on Zenoh: every .../up out to the UDP peer(s), the peer's frames to their target's .../down
        (target 0: the group's broadcast key).

Frames are forwarded byte for byte: the bridge reads a frame's header, checks its CRC (messages of the dialect)
and, towards Zenoh, its target; it never decodes or re-encodes, so a signed frame stays signed end to end
(`--signing-key` is the two ends' business, docs/signing.md).  The key is the binding: a frame on
`<sysid>/up` whose MAVLink sysid is another is dropped and counted (`wrong_key`).  Zenoh's samples are received
by a callback into a bounded queue (beyond `QUEUE_SAMPLES` they are dropped and counted); the main loop sleeps in
`select` on its UDP sockets and a wake-up pipe (written by that callback and by the signal handlers), so an idle
bridge costs nothing.  SIGINT/SIGTERM: sessions and sockets closed, one summary line of counts, exit 0.  An
unreachable router: one line after the open timeout, exit 1.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import select
import signal
import sys
import time
from collections import deque

from link.counts import Counts
from link.framing import FRAME_FAULTS, FrameSplitter
from link.framing import crc_function as _crc_function, dialect_table as _dialect_table  # the names tests use
from link.tables import BoundedTable
from link.transport import Address, TransportError, UdpTransport, parse_host_port
from link.zenoh_transport import (MAX_SAMPLE_BYTES, ZenohOptions, check_group, down_key, gcs_token, group_prefix,
                                  open_session, parse_endpoints, up_key, vehicle_token)

QUEUE_SAMPLES = 65536
"""Zenoh samples held between two turns of the loop; beyond, dropped and counted (`queue_full`)."""
MAX_DATAGRAM_BYTES = 1472
"""Frames bound for UDP are packed into datagrams of at most this (an Ethernet MTU: no IP fragments)."""
MAX_PEERS = 16
"""UDP peers a `udpin:` side remembers (least recently heard evicted)."""


def pack_datagrams(frames: list[bytes]) -> list[bytes]:
    """Consecutive frames joined into datagrams of at most MAX_DATAGRAM_BYTES (a frame is never split)."""
    out, cur = [], b""
    for f in frames:
        if cur and len(cur) + len(f) > MAX_DATAGRAM_BYTES:
            out.append(cur)
            cur = b""
        cur += f
    if cur:
        out.append(cur)
    return out


# -- the bridge ------------------------------------------------------------------------------------------------

DROPS = ("wrong_key", "not_vehicle", "no_route", "bad_keys", "queue_full", "oversize", "send_errors") + FRAME_FAULTS
"""Why the bridge dropped a frame or a sample:
wrong_key    a frame on `<sysid>/up` whose MAVLink sysid is another (the key is the binding)
not_vehicle  a frame from UDP with a sysid outside 1..250 (vehicles mode), or a target outside 0..250 (gcs mode)
no_route     a frame for a vehicle never heard on UDP (vehicles mode), or with no UDP peer to go to (gcs mode)
bad_keys     a Zenoh sample on a key outside the layout
queue_full   a Zenoh sample past a full queue (QUEUE_SAMPLES)
oversize     a Zenoh sample over MAX_SAMPLE_BYTES
send_errors  a UDP send or a Zenoh put that failed
and the `FrameSplitter`'s FRAME_FAULTS."""


@dataclasses.dataclass
class BridgeCounters:
    """Every frame the bridge moved, and what it dropped by reason (the summary line prints them all)."""

    to_zenoh: int = 0
    """Frames put onto Zenoh (in samples: one per vehicle per datagram, one per target)."""
    to_udp: int = 0
    """Frames sent to a UDP peer (counted once per peer)."""
    dropped: Counts = dataclasses.field(default_factory=lambda: Counts(DROPS))

    def line(self) -> str:
        moved = {"to_zenoh": self.to_zenoh, "to_udp": self.to_udp}
        return " ".join(f"{k} {v}" for k, v in {**moved, **self.dropped.as_dict()}.items())


@dataclasses.dataclass(frozen=True)
class UdpSpec:
    kind: str  # "udpin": bind HOST:PORT, talk to whoever sends; "udpout": send to HOST:PORT from an ephemeral port
    address: Address

    def __str__(self) -> str:
        return f"{self.kind}:{self.address[0]}:{self.address[1]}"


def parse_udp(text: str) -> UdpSpec:
    kind, sep, rest = text.partition(":")
    if not sep or kind not in ("udpin", "udpout"):
        raise TransportError(f"bad UDP endpoint {text!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    host, port = parse_host_port(rest)
    if kind == "udpout" and port == 0:
        raise TransportError(f"udpout needs a port in {text!r}")
    return UdpSpec(kind, (host, port))


class _Udp:
    """One UDP side: its socket, its fixed peer (udpout) and the peers heard (udpin and udpout alike)."""

    def __init__(self, spec: UdpSpec) -> None:
        self.spec = spec
        if spec.kind == "udpin":
            bind = spec.address
        else:
            bind = ("127.0.0.1" if spec.address[0].startswith("127.") or spec.address[0] == "localhost"
                    else "0.0.0.0", 0)
        self.transport = UdpTransport(bind)
        self.fixed: Address | None = spec.address if spec.kind == "udpout" else None
        self.heard: BoundedTable[Address, float] = BoundedTable(MAX_PEERS)

    def peers(self) -> list[Address]:
        out = [] if self.fixed is None else [self.fixed]
        return out + [a for a in self.heard if a != self.fixed]


class Bridge:
    """One bridge: `mode` "vehicles" (vehicles on UDP, ground stations on Zenoh) or "gcs" (a ground station on
    UDP, vehicles on Zenoh).  `step(timeout_s)` waits for the UDP sockets or Zenoh and moves what came;
    `close()` undeclares and closes everything.  `clock` is only for the vehicles' silence timeout."""

    def __init__(self, mode: str, udp: list[UdpSpec], zenoh: ZenohOptions, group: str, *,
                 vehicle_timeout_s: float = 3.0, clock=time.monotonic, log=None) -> None:
        if mode not in ("vehicles", "gcs"):
            raise ValueError(f"bridge mode must be 'vehicles' or 'gcs', got {mode!r}")
        self.mode = mode
        self.group = check_group(group)
        self.prefix = group_prefix(group)
        self.counters = BridgeCounters()
        self.vehicle_timeout_s = vehicle_timeout_s
        self._clock = clock
        self._log = log or (lambda line: None)
        self._table = _dialect_table()
        self._crc = _crc_function()
        self._queue: deque[tuple[str, bytes]] = deque()
        self._udp: list[_Udp] = []
        self._session = None
        self._pubs: dict[str, object] = {}
        self._tokens: dict[str, object] = {}
        self._splitters: BoundedTable[str, FrameSplitter] = BoundedTable(256 + MAX_PEERS)
        self._routes: dict[int, tuple[_Udp, Address]] = {}
        self._last_heard: dict[int, float] = {}
        self._seen: set[int] = set()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        try:
            self._udp = [_Udp(s) for s in udp]
            self._session = open_session(zenoh)
            key = f"{self.prefix}/*/down" if mode == "vehicles" else f"{self.prefix}/*/up"
            self._sub = self._session.declare_subscriber(key, self._on_sample)
        except BaseException:
            self.close()
            raise

    @property
    def wake_fd(self) -> int:
        """Written to by Zenoh's callback; `signal.set_wakeup_fd` may share it."""
        return self._wake_w

    @property
    def vehicles(self) -> list[int]:
        """Sysids bridged: vehicles mode, heard on UDP within the timeout (their token declared); gcs mode, every
        sysid whose frames came on its own up key."""
        if self.mode == "gcs":
            return sorted(self._seen)
        return sorted(self._last_heard)

    # Zenoh's thread: no locks, no Zenoh calls, only a bounded append and a wake-up byte.
    def _on_sample(self, sample) -> None:
        p = sample.payload
        if len(p) > MAX_SAMPLE_BYTES:
            self.counters.dropped.add("oversize")
            return
        if len(self._queue) >= QUEUE_SAMPLES:
            self.counters.dropped.add("queue_full")
            return
        self._queue.append((str(sample.key_expr), p.to_bytes()))
        try:
            os.write(self._wake_w, b"z")
        except OSError:  # the pipe is full (the loop will wake anyway) or closed (shutting down)
            pass

    def step(self, timeout_s: float) -> None:
        fds = [u.transport.fileno() for u in self._udp] + [self._wake_r]
        if not self._queue:
            select.select(fds, [], [], max(0.0, timeout_s))
        try:
            while os.read(self._wake_r, 65536):
                pass
        except (BlockingIOError, InterruptedError):
            pass
        now = self._clock()
        for u in self._udp:
            for data, addr in u.transport.receive():
                self._from_udp(u, data, addr, now)
        q = self._queue
        while q:
            key, data = q.popleft()
            self._from_zenoh(key, data)
        if self.mode == "vehicles":
            self._expire(now)

    # -- UDP -> Zenoh
    def _from_udp(self, u: _Udp, data: bytes, addr: Address, now: float) -> None:
        frames = FrameSplitter(self._table, self._crc, self.counters.dropped, stream=False).split(data)
        if not frames:
            return
        u.heard[addr] = now
        c = self.counters
        by_key: dict[str, list[bytes]] = {}
        for sysid, target, frame in frames:
            if self.mode == "vehicles":
                if not 1 <= sysid <= 250:
                    c.dropped.add("not_vehicle")
                    continue
                self._heard_vehicle(sysid, u, addr, now)
                key = up_key(self.group, sysid)
            else:
                if target > 250:
                    c.dropped.add("not_vehicle")
                    continue
                self._heard_gcs(sysid)
                key = down_key(self.group, target)
            by_key.setdefault(key, []).append(frame)
        for key, fs in by_key.items():
            try:
                self._publisher(key).put(b"".join(fs))
            except Exception:  # noqa: BLE001 - a session closing under us
                c.dropped.add("send_errors")
                continue
            c.to_zenoh += len(fs)

    def _publisher(self, key: str):
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self._session.declare_publisher(key)
        return pub

    def _heard_vehicle(self, sysid: int, u: _Udp, addr: Address, now: float) -> None:
        self._routes[sysid] = (u, addr)
        self._last_heard[sysid] = now
        token = vehicle_token(self.group, sysid)
        if token not in self._tokens:
            self._tokens[token] = self._session.liveliness().declare_token(token)
            self._log(f"vehicle {sysid} heard on udp {addr[0]}:{addr[1]}: on {up_key(self.group, sysid)}")

    def _heard_gcs(self, sysid: int) -> None:
        token = gcs_token(self.group, sysid)
        if token not in self._tokens and len(self._tokens) < MAX_PEERS:
            self._tokens[token] = self._session.liveliness().declare_token(token)
            self._log(f"ground station {sysid} heard on udp: token {token}")

    def _expire(self, now: float) -> None:
        for sysid, t in list(self._last_heard.items()):
            if now - t > self.vehicle_timeout_s:
                del self._last_heard[sysid]
                token = self._tokens.pop(vehicle_token(self.group, sysid), None)
                if token is not None:
                    _undeclare(token)
                self._log(f"vehicle {sysid} silent for {self.vehicle_timeout_s:g} s: its token withdrawn")

    # -- Zenoh -> UDP
    def _key_sysid(self, key: str) -> int | None:
        """The <sysid> chunk of quadswarm/<group>/<sysid>/(up|down): 1..250, 0 for '*', None if malformed."""
        if not key.startswith(self.prefix + "/"):
            return None
        chunk, _, tail = key[len(self.prefix) + 1:].partition("/")
        if tail != ("down" if self.mode == "vehicles" else "up"):
            return None
        if chunk == "*" and self.mode == "vehicles":
            return 0
        return int(chunk) if chunk.isdigit() and 1 <= int(chunk) <= 250 else None

    def _from_zenoh(self, key: str, data: bytes) -> None:
        c = self.counters
        sysid = self._key_sysid(key)
        if sysid is None:
            c.dropped.add("bad_keys")
            return
        splitter = self._splitters.get(key)
        if splitter is None:  # a sample is whole frames, never joined to the next (link.zenoh_transport)
            splitter = self._splitters[key] = FrameSplitter(self._table, self._crc, c.dropped, stream=False)
        frames = splitter.split(data)
        if self.mode == "gcs":
            good = [f for s, _t, f in frames if s == sysid]
            c.dropped.add("wrong_key", len(frames) - len(good))
            if good:
                self._seen.add(sysid)
            dests = [(u, a) for u in self._udp for a in u.peers()]
        elif sysid == 0:  # the group's broadcast: once to every address a vehicle was heard from, and every udpout
            good = [f for _s, _t, f in frames]
            every = [*self._routes.values(), *((u, u.fixed) for u in self._udp if u.fixed is not None)]
            dests = list({(id(u), a): (u, a) for u, a in every}.values())
        else:
            good = [f for _s, _t, f in frames]
            route = self._routes.get(sysid)
            dests = [route] if route is not None else [(u, u.fixed) for u in self._udp if u.fixed is not None]
        if not good:
            return
        if not dests:
            c.dropped.add("no_route", len(good))
            return
        grams = pack_datagrams(good)
        for u, addr in dests:
            sent = sum(u.transport.send(g, addr) for g in grams)
            if sent == len(grams):
                c.to_udp += len(good)
            else:
                c.dropped.add("send_errors", len(grams) - sent)

    def close(self) -> None:
        s, self._session = self._session, None
        if s is not None:
            try:
                s.close()  # undeclares the subscriber, the publishers and the tokens
            except Exception:  # noqa: BLE001 - closing after a failed open
                pass
        self._pubs.clear()
        self._tokens.clear()
        for u in self._udp:
            u.transport.close()
        self._udp = []
        fds, self._wake_r, self._wake_w = (self._wake_r, self._wake_w), -1, -1  # a late callback writes to -1
        for fd in fds:
            if fd >= 0:
                os.close(fd)

    def __enter__(self) -> "Bridge":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _undeclare(entity) -> None:
    try:
        entity.undeclare()
    except Exception:  # noqa: BLE001 - the session is closing
        pass


# -- the command -----------------------------------------------------------------------------------------------

class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        self.exit(2, f"swarm-bridge: error: {message}\n")


_DEFAULT_UDP = {"vehicles": "udpin:127.0.0.1:14550", "gcs": "udpout:127.0.0.1:14550"}


def make_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="swarm-bridge",
                description="Stock MAVLink over UDP <-> QuadSwarm's Zenoh key space (docs/links.md, 'swarm-bridge').")
    p.add_argument("mode", choices=("vehicles", "gcs"),
                   help="what is on the UDP side: 'vehicles' (put onto Zenoh) or 'gcs' (a ground station that "
                        "watches and commands a Zenoh group)")
    p.add_argument("--udp", action="append", default=[], metavar="udpin:HOST:PORT|udpout:HOST:PORT",
                   help="the UDP side, repeatable (default udpin:127.0.0.1:14550 for vehicles, "
                        "udpout:127.0.0.1:14550 for gcs)")
    p.add_argument("--group", default="swarm", help="the Zenoh group (default swarm)")
    p.add_argument("--zenoh", action="append", default=[], metavar="ENDPOINT", help="router or peer to connect to")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT", help="listen (peer mode)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="a Zenoh JSON5 config (TLS, ACL, ...)")
    p.add_argument("--zenoh-lease", type=float, default=1.0, metavar="S",
                   help="the lease the bridge's session announces (default 1 s)")
    p.add_argument("--zenoh-open-timeout", type=float, default=5.0, metavar="S",
                   help="give up connecting after this (default 5 s)")
    p.add_argument("--vehicle-timeout", type=float, default=3.0, metavar="S",
                   help="vehicles mode: a vehicle silent this long loses its liveliness token (default 3 s)")
    p.add_argument("--quiet", action="store_true", help="only the start and summary lines")
    return p


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    try:
        udp = [parse_udp(t) for t in (args.udp or [_DEFAULT_UDP[args.mode]])]
        eps = lambda texts: tuple(e for t in texts for e in parse_endpoints(t))  # noqa: E731
        opts = ZenohOptions(connect=eps(args.zenoh), listen=eps(args.zenoh_listen), config_file=args.zenoh_config,
                            open_timeout_s=args.zenoh_open_timeout, lease_s=args.zenoh_lease)
        check_group(args.group)
        for name in ("zenoh_lease", "zenoh_open_timeout", "vehicle_timeout"):
            if not getattr(args, name) > 0:
                raise TransportError(f"--{name.replace('_', '-')} must be > 0")
    except TransportError as exc:
        print(f"swarm-bridge: error: {exc}", file=sys.stderr)
        return 2
    stop: list[int] = []
    old = {s: signal.signal(s, lambda signum, _frame: stop.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    old_wakeup = None
    bridge = None
    try:
        log = (lambda line: None) if args.quiet else (lambda line: print(f"swarm-bridge: {line}", flush=True))
        try:
            bridge = Bridge(args.mode, udp, opts, args.group, vehicle_timeout_s=args.vehicle_timeout, log=log)
        except TransportError as exc:
            print(f"swarm-bridge: error: {exc}", file=sys.stderr)
            return 1
        old_wakeup = signal.set_wakeup_fd(bridge.wake_fd, warn_on_full_buffer=False)
        where = ", ".join(opts.connect + opts.listen) or args.zenoh_config
        sides = ", ".join(f"{u.spec} (local {u.transport.local_address[1]})" for u in bridge._udp)
        print(f"swarm-bridge: {args.mode} on {sides} <-> zenoh group {args.group} ({where})", flush=True)
        while not stop:
            bridge.step(0.25)
        return 0
    finally:
        if old_wakeup is not None:
            signal.set_wakeup_fd(old_wakeup)
        if bridge is not None:
            vehicles = len(bridge.vehicles)
            bridge.close()
            c = bridge.counters
            print(f"swarm-bridge: stopped ({args.mode}, group {args.group}, {vehicles} vehicles bridged): "
                  f"{c.line()}", flush=True)
        for s, h in old.items():
            signal.signal(s, h)


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["DROPS", "FRAME_FAULTS", "Bridge", "BridgeCounters", "FrameSplitter", "UdpSpec", "main", "pack_datagrams",
           "parse_udp"]
