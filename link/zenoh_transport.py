"""MAVLink bytes over Eclipse Zenoh: the swarm across hosts, through the same `DatagramTransport` seam as UDP.

Key layout (one Zenoh key space per swarm; `<group>` is one MAVLink network, `<sysid>` 1..250):

    quadswarm/<group>/<sysid>/up     vehicle -> ground stations: one or more whole MAVLink frames of that vehicle
    quadswarm/<group>/<sysid>/down   ground station -> vehicle; a frame whose target is 0 is put once on
                                     quadswarm/<group>/*/down and reaches every vehicle of the group
    quadswarm/<group>/<sysid>        liveliness token of a vehicle (while its process and session live)
    quadswarm/<group>/gcs/<sysid>    liveliness token of a ground station

A sample is a datagram: whole frames (a tick's worth of a vehicle's telemetry, a ground station's command), each
sample parsed on its own (`stream = False`).  Not a byte stream: anyone who can put on a key shares it, so on a
stream one hostile sample ending inside a frame would eat the next genuine one (a denial of service that signing
does not stop); as a datagram it is counted (`truncated`) and dropped alone.  The key is the binding: the ground
station drops (and counts) a frame on `<sysid>/up` whose MAVLink sysid is another.

Addresses: the seam speaks `(host, port)`; here the host is the group's prefix `quadswarm/<group>` and the
port is the vehicle's sysid (0: the whole group), so the ground station's routing by address is routing by key.

Safe defaults (`build_config`): multicast scouting off, no listener unless asked (and then the ones given),
explicit connect endpoints, a bounded open timeout (one-line `TransportError`, never a hang), a 1 s lease
announced by vehicle sessions (a hung process is declared gone within it).  Every subscriber is a Zenoh ring
buffer drained on the caller's thread: no Python callback runs on Zenoh's threads (a callback per sample waits
for the GIL of a busy process, up to the interpreter's switch interval each time).  Never fork after `open_session`; close every session in `finally` (a session with callbacks keeps a
process alive).
"""
from __future__ import annotations

import dataclasses
import json
import re
from collections import deque

from link.transport import Address, CountedTransport, TransportError

KEY_ROOT = "quadswarm"
DEFAULT_GROUP = "swarm"
MAX_SAMPLE_BYTES = 1 << 16
"""A sample longer than this (a MAVLink 2 frame is at most 280 bytes; a tick's telemetry a few kB) is dropped and
counted.  Queues are Zenoh ring buffers of bounded length (a full one drops its oldest sample)."""
_GROUP_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def check_group(name: str) -> str:
    """A group name is one key chunk of letters, digits, '_', '-', '.' (no wildcards, no '/')."""
    if not _GROUP_RE.match(name or ""):
        raise TransportError(f"bad group name {name!r}: use 1-64 letters, digits, '_', '-' or '.'")
    return name


def group_prefix(group: str) -> str:
    return f"{KEY_ROOT}/{group}"


def up_key(group: str, sysid: int) -> str:
    return f"{KEY_ROOT}/{group}/{sysid}/up"


def down_key(group: str, sysid: int) -> str:
    """The down key of one vehicle; sysid 0 is the whole group (`*`)."""
    return f"{KEY_ROOT}/{group}/{sysid or '*'}/down"


def vehicle_token(group: str, sysid: int) -> str:
    return f"{KEY_ROOT}/{group}/{sysid}"


def gcs_token(group: str, sysid: int) -> str:
    return f"{KEY_ROOT}/{group}/gcs/{sysid}"


def _counted_put(transport, put, data: bytes) -> bool:
    """One sample put by `put` (None: cannot be sent), counted in the transport's `sent` or `send_errors`."""
    if put is None:
        transport.send_errors += 1
        return False
    try:
        put(data)
    except Exception:  # noqa: BLE001 - a session closing under us
        transport.send_errors += 1
        return False
    transport.sent += 1
    return True


@dataclasses.dataclass(frozen=True)
class ZenohOptions:
    """How to open a session.  `mode` None: 'client' when only connecting (to a router or a listening peer),
    'peer' when listening.  `config_file`: a Zenoh JSON5 config (TLS, access control, ...) taken as the base;
    what it sets away from Zenoh's defaults is kept, the options given here are applied over it."""

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    mode: str | None = None
    config_file: str | None = None
    open_timeout_s: float = 5.0
    lease_s: float | None = None


def build_config(opts: ZenohOptions):
    import zenoh

    base = zenoh.Config()
    if opts.config_file:
        try:
            cfg = zenoh.Config.from_file(opts.config_file)
        except Exception as exc:  # noqa: BLE001 - zenoh raises ZError / OSError / ValueError
            raise TransportError(f"zenoh config {opts.config_file}: {_one_line(exc)}") from None
    else:
        cfg = zenoh.Config()

    def default(key: str) -> bool:  # the file left this key at Zenoh's default
        return cfg.get_json(key) == base.get_json(key)

    def put(key: str, value) -> None:
        try:
            cfg.insert_json5(key, json.dumps(value))
        except Exception as exc:  # noqa: BLE001
            raise TransportError(f"zenoh option {key}={value!r}: {_one_line(exc)}") from None

    if not (opts.connect or opts.listen) and default("connect/endpoints") and default("listen/endpoints"):
        raise TransportError("zenoh needs an endpoint to connect to or listen on (e.g. tcp/127.0.0.1:7447)")
    if default("scouting/multicast/enabled"):
        put("scouting/multicast/enabled", False)
    mode = opts.mode or (json.loads(cfg.get_json("mode")) if not default("mode") else None)
    if mode is None:
        mode = "peer" if opts.listen or not default("listen/endpoints") else "client"
    if mode not in ("peer", "client", "router"):
        raise TransportError(f"zenoh mode must be peer, client or router, got {mode!r}")
    put("mode", mode)
    if opts.listen:
        put("listen/endpoints", list(opts.listen))
    elif default("listen/endpoints"):
        put("listen/endpoints", [])  # never Zenoh's default of every interface
    if opts.connect:
        put("connect/endpoints", list(opts.connect))
    if opts.connect or not default("connect/endpoints"):
        if default("connect/timeout_ms"):
            put("connect/timeout_ms", int(opts.open_timeout_s * 1000))
        if default("connect/exit_on_failure"):
            put("connect/exit_on_failure", True)
    if opts.lease_s is not None and default("transport/link/tx/lease"):
        put("transport/link/tx/lease", max(100, int(opts.lease_s * 1000)))
    return cfg


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text.split(" at /")[0]  # drop the Rust source location


def open_session(opts: ZenohOptions):
    """A Zenoh session, or a one-line `TransportError` (bad config, unreachable endpoint after the open timeout)."""
    import zenoh

    cfg = build_config(opts)
    try:
        return zenoh.open(cfg)
    except Exception as exc:  # noqa: BLE001 - ZError on an unreachable endpoint, a bad locator, a TLS failure
        where = ", ".join(opts.connect or opts.listen) or "the configured endpoints"
        raise TransportError(f"zenoh: cannot open a session ({where}): {_one_line(exc)}") from None


def _payload(sample) -> bytes | None:
    """The sample's bytes, or None when it is too long to be MAVLink of one vehicle."""
    p = sample.payload
    return p.to_bytes() if len(p) <= MAX_SAMPLE_BYTES else None


class _Shared:
    """A session shared by several transports of one process: closed with the last of them."""

    def __init__(self, session) -> None:
        self.session = session
        self.users = 0

    def release(self) -> None:
        self.users -= 1
        if self.users <= 0 and self.session is not None:
            s, self.session = self.session, None
            try:
                s.close()
            except Exception:  # noqa: BLE001 - closing twice or after a failed open
                pass


class ZenohVehicleLink:
    """One process's vehicles of one group on one session: `transport(sysid)` per vehicle.

    Closing every transport (as `SwarmSitl.close` does) closes the session; `close()` does it at once."""

    def __init__(self, opts: ZenohOptions, group: str) -> None:
        self.group = check_group(group)
        self._shared = _Shared(open_session(opts))
        self.gcs_address: Address = (group_prefix(group), 0)
        """The one destination a vehicle's endpoint sends to: the group's ground stations, whoever they are."""

    def transport(self, sysid: int) -> "ZenohVehicleTransport":
        if not 1 <= sysid <= 250:
            raise TransportError(f"sysid {sysid} out of 1..250")
        if self._shared.session is None:
            raise TransportError("zenoh session already closed")
        return ZenohVehicleTransport(self._shared, self.group, sysid, self.gcs_address)

    def close(self) -> None:
        self._shared.users = 0
        self._shared.release()


RING_SAMPLES = 4096
"""Samples a vehicle's down subscriber holds between two receive() calls (one control tick); past that Zenoh's
ring drops the oldest (it does not say how many)."""


class ZenohVehicleTransport(CountedTransport):
    """A vehicle's end: sends on `<sysid>/up` (whatever the address), receives `<sysid>/down` and the group's
    broadcasts, holds the vehicle's liveliness token.  Each sample is a datagram of whole frames (module docstring).

    Reception goes through Zenoh's own ring buffer, drained by `receive()` on the simulation's thread: no Python
    callback, so a SITL loop that computes flat out never makes Zenoh's threads queue for the GIL (with a
    callback per sample, each waits up to the interpreter's switch interval, and a busy process's setpoints
    fall behind)."""

    stream = False  # a sample is whole frames: never joined to the next (module docstring)

    def __init__(self, shared: _Shared, group: str, sysid: int, gcs_address: Address) -> None:
        s = shared.session
        self._shared = shared
        self._gcs = gcs_address
        self.local_address: Address = (f"{group_prefix(group)}/{sysid}", 0)
        super().__init__()
        self.dropped = 0
        import zenoh

        self._pub = s.declare_publisher(up_key(group, sysid))
        # a put on the group's quadswarm/<group>/*/down intersects this key: broadcasts arrive here too
        self._sub = s.declare_subscriber(down_key(group, sysid), zenoh.handlers.RingChannel(RING_SAMPLES))
        self._token = s.liveliness().declare_token(vehicle_token(group, sysid))
        shared.users += 1
        self._closed = False

    def send(self, data: bytes, addr: Address) -> bool:
        return _counted_put(self, None if self._closed else self._pub.put, data)

    def receive(self, max_datagrams: int = 1024) -> list[tuple[bytes, Address]]:
        out, gcs = [], self._gcs
        if self._closed:
            return out
        try_recv = self._sub.try_recv
        while len(out) < max_datagrams and (sample := try_recv()) is not None:
            data = _payload(sample)
            if data is None:
                self.dropped += 1
                continue
            out.append((data, gcs))
        self.received += len(out)
        return out

    def fileno(self) -> int | None:
        return None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for e in (self._token, self._sub, self._pub):
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001 - the session is already closed
                pass
        self._shared.release()


class ZenohGroupTransport(CountedTransport):
    """A ground station's end of one group: every vehicle's `up`, their liveliness, its own token.

    `receive()` yields (bytes, (prefix, sysid)); `send(data, (prefix, sysid))` puts on that vehicle's down key
    (sysid 0: the group's broadcast key).  `take_lost()` returns the addresses whose liveliness token went
    away since the last call; frames of a vehicle after its token went are dropped (`after_loss`) until the
    token comes back, so the loss is not undone by a frame still in flight.

    Both subscribers are Zenoh ring buffers drained on the caller's thread (no Python callback: a busy ground
    station loop would make each callback wait for the GIL, and at 5x a loss took 200 ms to surface).  There
    is no descriptor to select on: `fileno()` is None and `poll_interval_s` tells the event loop how long it
    may sleep between two looks."""

    stream = False
    poll_interval_s = 0.001

    def __init__(self, opts: ZenohOptions, group: str, gcs_sysid: int = 255) -> None:
        import zenoh

        self.group = check_group(group)
        self.prefix = group_prefix(group)
        self.local_address: Address = (self.prefix, 0)
        super().__init__()
        self.dropped = 0
        self.bad_keys = 0
        self.after_loss = 0
        self._lost: deque[Address] = deque()
        self._gone: set[int] = set()
        self._alive: set[int] = set()
        self._pubs: dict[int, object] = {}
        self._kinds = zenoh.SampleKind
        self._session = open_session(opts)
        try:
            s = self._session
            self._data = s.declare_subscriber(f"{self.prefix}/*/up", zenoh.handlers.RingChannel(1 << 14))
            self._tokens = s.liveliness().declare_subscriber(f"{self.prefix}/*", zenoh.handlers.RingChannel(4096),
                                                             history=True)
            self._token = s.liveliness().declare_token(gcs_token(group, gcs_sysid))
        except BaseException:
            self.close()
            raise

    def _sysid(self, key: str) -> int:
        chunk = key[len(self.prefix) + 1:].split("/", 1)[0]
        return int(chunk) if chunk.isdigit() and 1 <= int(chunk) <= 250 else 0

    def _drain_tokens(self) -> None:
        if self._session is None:
            return
        delete = self._kinds.DELETE
        while (sample := self._tokens.try_recv()) is not None:
            sysid = self._sysid(str(sample.key_expr))
            if not sysid:
                continue  # another ground station's token, or a foreign key
            if sample.kind == delete:
                self._alive.discard(sysid)
                self._gone.add(sysid)
                if len(self._lost) < 1024:
                    self._lost.append((self.prefix, sysid))
            else:
                self._alive.add(sysid)
                self._gone.discard(sysid)

    @property
    def alive(self) -> set[int]:
        """Sysids whose liveliness token is present now."""
        self._drain_tokens()
        return set(self._alive)

    def take_lost(self) -> list[Address]:
        self._drain_tokens()
        out = []
        while self._lost:
            out.append(self._lost.popleft())
        return out

    def send(self, data: bytes, addr: Address) -> bool:
        sysid = addr[1] if addr[0] == self.prefix else -1
        if not 0 <= sysid <= 250 or self._session is None:
            return _counted_put(self, None, data)
        return _counted_put(self, lambda d: self._publisher(sysid).put(d), data)

    def _publisher(self, sysid: int):
        pub = self._pubs.get(sysid)
        if pub is None:
            pub = self._pubs[sysid] = self._session.declare_publisher(down_key(self.group, sysid))
        return pub

    def receive(self, max_datagrams: int = 4096) -> list[tuple[bytes, Address]]:
        out: list[tuple[bytes, Address]] = []
        if self._session is None:
            return out
        self._drain_tokens()  # a token gone before its last frames were read: those frames are dropped
        try_recv = self._data.try_recv
        while len(out) < max_datagrams and (sample := try_recv()) is not None:
            sysid = self._sysid(str(sample.key_expr))
            if not sysid:
                self.bad_keys += 1
                continue
            if sysid in self._gone:
                self.after_loss += 1
                continue
            data = _payload(sample)
            if data is None:
                self.dropped += 1
                continue
            out.append((data, (self.prefix, sysid)))
        self.received += len(out)
        return out

    def fileno(self) -> int | None:
        return None

    def close(self) -> None:
        s, self._session = getattr(self, "_session", None), None
        if s is not None:
            try:
                s.close()  # undeclares every subscriber, publisher and token
            except Exception:  # noqa: BLE001
                pass
        self._pubs.clear()


def parse_endpoints(text: str) -> tuple[str, ...]:
    """'tcp/127.0.0.1:7447,tls/host:7448' -> endpoints, each checked to look like PROTO/ADDRESS."""
    eps = tuple(e.strip() for e in text.split(",") if e.strip())
    for e in eps:
        proto, sep, rest = e.partition("/")
        if not sep or not proto.isalnum() or not rest:
            raise TransportError(f"bad zenoh endpoint {e!r}: expected PROTO/ADDRESS, e.g. tcp/127.0.0.1:7447")
    if not eps:
        raise TransportError("expected at least one zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    return eps


def parse_target(text: str) -> tuple[str, tuple[str, ...]]:
    """'[GROUP@]ENDPOINT[,ENDPOINT...]' (a ground station's zenoh: connection) -> (group, endpoints)."""
    group, sep, rest = text.partition("@")
    if not sep:
        group, rest = DEFAULT_GROUP, text
    return check_group(group), parse_endpoints(rest)


__all__ = ["DEFAULT_GROUP", "ZenohGroupTransport", "ZenohOptions", "ZenohVehicleLink", "ZenohVehicleTransport",
           "build_config", "check_group", "down_key", "gcs_token", "open_session", "parse_endpoints",
           "parse_target", "up_key", "vehicle_token"]
