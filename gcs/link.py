"""The ground station's MAVLink edge: connection strings, per-peer parsing, routing by sysid, and the tlog.

pymavlink does every encode and decode (``pymavlink.dialects.v20.ardupilotmega``); nothing here builds a frame
by hand.  Datagrams travel through `link.transport` (UDP today, in-memory for tests, Zenoh later), so nothing
above this module knows how bytes move.

Connection strings (as MAVProxy's and mavutil's):

    udpin:HOST:PORT    bind HOST:PORT and talk to every peer that sends a valid frame (fan-in; the default
                       udpin:0.0.0.0:14550, where swarm-sitl and sim_vehicle send)
    udpout:HOST:PORT   an ephemeral local port that sends to a vehicle listening on HOST:PORT
    zenoh:[GROUP@]ENDPOINT[,ENDPOINT...]   the vehicles of one Zenoh group (default group swarm) through a
                       router or a listening peer (link.zenoh_transport): the key is the vehicle's binding,
                       and a vehicle whose liveliness token goes is reported lost at once
    tcp:HOST:PORT      connect to a vehicle listening on TCP (ArduPilot SITL: 5760 + 10 i); reconnects with
                       back-off when it drops
    tcpin:HOST:PORT    listen on TCP; every client that sends a valid frame is a peer
    serial:DEVICE[:BAUD], DEVICE[,BAUD] or DEVICE[:BAUD] with DEVICE under /dev/ (default 57600 baud): a
                       telemetry radio or a USB link to a flight controller

Any but zenoh: may end with ``?budget=BYTES_PER_S``: the bytes per second the link carries (default the line
rate baud / 10 for serial, none otherwise; 0 removes it).  The GCS measures what it sends per second on each
link; over the budget it warns once (`on_warning`), counts (`LinkCounters.not_sent["over_budget"]`,
`Channel.meter.over_budget_windows`) and drops the excess rather than let it queue (latency on a radio).

TCP and serial links are byte streams (`link.stream`): their frames are re-synchronised across reads, and a
false start (garbage that looked like a frame's first byte) is rescanned, so the real frames inside it are kept.

Routing follows the MAVLink routing guide: a message for sysid S goes on the channel (and to the address) where
S was first heard, or where the fleet has bound the vehicle S (`bind`: a frame from elsewhere never moves a
route); broadcasts go to every known peer and every udpout address.

Sequence numbers: each stream (channel, source address, sysid, compid) has its window (`gcs.trust.SeqWindow`);
a frame whose number was delivered in it with the same checksum (a duplicating link, a replayed recent frame) is
counted (`LinkCounters.refused["duplicate"]`) and dropped by `is_duplicate`; `delivered` records a frame the fleet
accepted.

Hostile input (docs/gcs.md, "Hostile input").  On a datagram channel (UDP, in-memory, Zenoh) a datagram is one sender's
unit of whole frames: it is decoded on its own (a frame never spans datagrams), and a datagram with any fault is
dropped whole and counted once, by its first fault, in `LinkCounters.dropped` (`DATAGRAM_FAULTS`): empty,
oversize (over `MAX_DATAGRAM_BYTES`, never parsed), garbage (bytes where a frame must begin, before or
between frames), truncated (it ends inside a frame), crc, bad_length, bad_flags, signature, unknown_id (a
message id this dialect does not know: no CRC_EXTRA to check it by), parse_error.  So every datagram is
counted once: `rx_datagrams` = `clean_datagrams` + `dropped.total`.  On a byte stream, where line noise
between frames is normal, each bad candidate frame is counted under the same names and the good frames around
it are kept.  Every table keyed by where a frame came from is bounded (`link.tables.BoundedTable`: parsers,
learned peers, sequence windows; least recently used evicted and counted, `table_report`), so a flood of
source addresses costs a bounded amount of memory; a learned peer evicted still hears its vehicle's messages
through the routes, and broadcasts go to every routed address too.

Signing (`link.signing`, docs/signing.md): with a `Signing` whose key is set, every frame sent is signed and every
frame received goes through its acceptance rules before anything else sees it (refused frames are counted in
`Signing.counters` and `LinkCounters.refused["signing"]`, never logged, never routed).

A .tlog is the sequence of raw frames each preceded by a 64-bit big-endian count of microseconds since the Unix
epoch (the wall clock: the tlog convention, read by mavlogdump.py); every frame sent and received is logged,
except SETUP_SIGNING, which carries a secret key: the spec asks that it never be logged, so the writer drops it
(`TlogWriter.stripped`).
"""
from __future__ import annotations

import dataclasses
import os
import struct
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.trust import SeqWindow
from link.batch_codec import DECODED as BATCH_DECODED, LAYOUTS as BATCH_LAYOUTS, FleetEncoder, decode_at
from link.counts import Counts
from link.framing import (COMPID_AT_V2, LEN_AT, SEQ_AT_V2, SIGNATURE_LEN, SYSID_AT_V2, frame_msg_id,
                          split_frames)
from link.impair import ImpairedTransport, Impairment, impaired
from link.signing import (MSG_ID_SETUP_SIGNING, Signing, SigningError, key_file_warning,
                          key_id, load_key)
from link.stream import (Pacer, SerialTransport, TcpClientTransport, TcpServerTransport, line_rate_bytes_s,
                         parse_serial_device)
from link.tables import BoundedTable
from link.transport import (Address, DatagramTransport, LastWrite, MemoryNetwork, TransportError, UdpTransport,
                            parse_host_port)

GCS_SYSID_DEFAULT = 255
GCS_COMPID_DEFAULT = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190, as MAVProxy
DEFAULT_CONNECTION = "udpin:0.0.0.0:14550"
MAX_DATAGRAM_BYTES = 16384
"""A longer datagram is dropped unparsed (a MAVLink frame is at most 280 bytes; swarm-sitl and ArduPilot send
up to about 1,400 per datagram)."""
MAX_LEARNED_PEERS = 1024
"""Source addresses a udpin/tcpin channel remembers as peers (broadcasts also reach every routed vehicle)."""
MAX_PARSERS = 1024
"""Byte-stream parsers kept (one per connection); datagram channels (UDP, in-memory, Zenoh) need none per address."""
MAX_SEQ_WINDOWS = 4096
"""Sequence windows kept (one per channel, address, sysid and compid)."""
BATCH_MIN_DATAGRAMS = 24
"""A poll that brings at least this many datagrams on a datagram channel decodes their hot frames in one batch
(`decode_batch`); below it pymavlink decodes each (numpy's per-call overhead costs more: bench/bench_codec.py)."""
POLL_MAX_DATAGRAMS = 4096
"""The most datagrams one `receive` reads, over all channels (`Station.poll` asks for fewer: a bounded turn)."""
DATAGRAM_FAULTS = ("empty", "oversize", "garbage", "truncated", "crc", "bad_length", "bad_flags", "signature",
                   "unknown_id", "parse_error")
FRAME_REFUSALS = ("duplicate", "wrong_key", "signing")
"""Why the link dropped a frame it decoded: `duplicate` (its stream had delivered its sequence number already),
`wrong_key` (on a vehicle's Zenoh key, a sysid that is another's: the key is the binding), `signing` (refused
by the signing rules; by verdict in `GcsLink.signing.counters`)."""
SEND_FAILURES = ("unroutable", "over_budget", "send_error")
"""Why a frame was not sent: `unroutable` (no route to its target sysid; once per frame), `over_budget` (over its
channel's budget) and `send_error` (the transport could not send it), once per destination."""
_MAGIC = (mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2)


class LinkError(Exception):
    """A connection string is malformed or a connection cannot be opened (one-line message for users)."""


STREAM_KINDS = ("tcp", "tcpin", "serial")


@dataclasses.dataclass(frozen=True)
class ConnectionSpec:
    kind: str  # "udpin" | "udpout" | "tcp" | "tcpin" | "serial" | "mem" | "zenoh"
    host: str  # serial: the device; zenoh: "[GROUP@]ENDPOINT[,ENDPOINT...]"
    port: int  # serial: the baud rate
    budget_bytes_s: float | None = None
    """Bytes per second the link carries (None: no budget)."""

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}" if self.kind == "zenoh" else f"{self.kind}:{self.host}:{self.port}"


def _parse_budget(text: str, rest: str) -> tuple[str, float | None, bool]:
    """Split '...?budget=N' -> (rest, budget, given)."""
    rest, sep, query = rest.partition("?")
    if not sep:
        return rest, None, False
    key, eq, value = query.partition("=")
    try:
        budget = float(value)
    except ValueError:
        budget = -1.0
    if key != "budget" or not eq or not budget >= 0 or budget == float("inf"):
        raise LinkError(f"bad connection {text!r}: expected ?budget=BYTES_PER_S (a number >= 0) at the end")
    return rest, (budget or None), True


def parse_connection(text: str) -> ConnectionSpec:
    """A connection string (see the module's docstring) -> spec, or a one-line LinkError."""
    kind, sep, rest = text.partition(":")
    if kind == "zenoh" and sep:  # before the budget: a Zenoh endpoint may hold a '?'
        from link.zenoh_transport import parse_target

        try:
            parse_target(rest)
        except TransportError as exc:
            raise LinkError(f"bad connection {text!r}: {exc}") from None
        return ConnectionSpec("zenoh", rest, 0)
    head, budget, given = _parse_budget(text, text)
    kind, sep, rest = head.partition(":")
    if head.startswith("/dev/"):
        kind, sep, rest = "serial", ":", head
    if kind == "udp":  # mavutil's synonym of udpin
        kind = "udpin"
    if not sep or kind not in ("udpin", "udpout", "mem", "serial", *STREAM_KINDS):
        raise LinkError(f"bad connection {text!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
                        "tcpin:HOST:PORT, serial:DEVICE[:BAUD] or zenoh:ENDPOINT")
    try:
        if kind == "serial":
            device, baud = parse_serial_device(rest)
            return ConnectionSpec("serial", device, baud, budget if given else line_rate_bytes_s(baud))
        host, port = parse_host_port(rest)
    except TransportError as exc:
        raise LinkError(f"bad connection {text!r}: {exc}") from None
    if kind in ("udpout", "tcp") and port == 0:
        raise LinkError(f"bad connection {text!r}: {kind} needs the vehicle's port")
    return ConnectionSpec(kind, host, port, budget)


class Channel:
    """One transport and the peers it talks to: fixed (udpout) and learned from valid frames (udpin)."""

    def __init__(self, index: int, spec: ConnectionSpec, transport: DatagramTransport,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.index = index
        self.spec = spec
        self.transport = transport
        self.fixed_peers: list[Address] = [] if spec.kind in ("udpin", "tcpin") else [(spec.host, spec.port)]
        self.keyed = spec.kind == "zenoh"
        """One key per vehicle (Zenoh): the address is (group prefix, sysid), fixed_peers the group's broadcast."""
        if self.keyed:
            self.fixed_peers = [transport.local_address]
        self.datagram = spec.kind in ("udpin", "udpout", "mem", "zenoh")
        """Whole frames in every datagram (UDP, in-memory, a Zenoh sample: link.zenoh_transport); other transports
        are byte streams (a frame may span reads), whose parser keeps a partial frame for the next read."""
        self.learned_peers: BoundedTable[Address, None] = BoundedTable(MAX_LEARNED_PEERS)
        self.meter = BandwidthMeter(spec.budget_bytes_s, clock)

    def peers(self) -> list[Address]:
        if self.keyed:  # one put reaches every vehicle of the group
            return self.fixed_peers
        out = list(self.fixed_peers)
        out.extend(a for a in self.learned_peers if a not in out)
        return out


def open_channel(index: int, spec: ConnectionSpec, network: MemoryNetwork | None = None, *,
                 zenoh=None, gcs_sysid: int = GCS_SYSID_DEFAULT) -> Channel:
    """`zenoh`: a link.zenoh_transport.ZenohOptions whose config file and timeouts apply to zenoh: channels."""
    try:
        if spec.kind == "zenoh":
            transport = _open_zenoh(spec, zenoh, gcs_sysid)
        elif spec.kind == "mem":
            if network is None:
                raise LinkError(f"{spec}: an in-memory connection needs a MemoryNetwork")
            transport = network.endpoint((spec.host, spec.port))
        elif network is not None and spec.kind != "udpin":
            raise LinkError(f"{spec}: {spec.kind} is not available on an in-memory network")
        elif spec.kind == "udpin":
            transport = UdpTransport((spec.host, spec.port))
        elif spec.kind == "tcpin":
            transport = TcpServerTransport((spec.host, spec.port))
        elif spec.kind == "tcp":
            transport = TcpClientTransport((spec.host, spec.port))
        elif spec.kind == "serial":
            transport = SerialTransport(spec.host, spec.port)
        else:
            _resolve(spec)
            transport = UdpTransport(("0.0.0.0", 0))
    except TransportError as exc:
        raise LinkError(str(exc)) from None
    return Channel(index, spec, transport)


def _open_zenoh(spec: ConnectionSpec, options, gcs_sysid: int) -> DatagramTransport:
    from link.zenoh_transport import ZenohGroupTransport, ZenohOptions, parse_target

    group, endpoints = parse_target(spec.host)
    opts = dataclasses.replace(options or ZenohOptions(), connect=endpoints)
    return ZenohGroupTransport(opts, group, gcs_sysid)


def _resolve(spec: ConnectionSpec) -> None:
    import socket

    try:
        socket.getaddrinfo(spec.host, spec.port, socket.AF_INET, socket.SOCK_DGRAM)
    except OSError:
        raise LinkError(f"cannot resolve host {spec.host!r} in {spec}") from None


class BandwidthMeter:
    """What a channel sends per second (offered bytes, over windows of `window_s`), against its budget.

    `offer(n)` is False for bytes over the budget (a token bucket at the budget, bursts of `burst_s`): the
    caller drops them.  `rate_bytes_s` is the last full window's offered rate, `peak_bytes_s` the highest,
    `over_budget_windows` the windows whose offered rate exceeded the budget; `take_warning()` returns one
    line, once, the first time that happens."""

    def __init__(self, budget_bytes_s: float | None, clock: Callable[[], float] = time.monotonic, *,
                 window_s: float = 1.0, burst_s: float = 0.25) -> None:
        self.budget_bytes_s = budget_bytes_s
        self._clock = clock
        self.window_s = window_s
        self._pacer = Pacer(budget_bytes_s, budget_bytes_s * burst_s, clock) if budget_bytes_s else None
        self._t0: float | None = None
        self._bytes = 0
        self._frames = 0
        self.rate_bytes_s = 0.0
        self.rate_frames_s = 0.0
        self.peak_bytes_s = 0.0
        self.over_budget_windows = 0
        self.dropped_frames = 0
        self._warning: str | None = None
        self._warned = False

    def offer(self, n: int) -> bool:
        now = self._clock()
        if self._t0 is None:
            self._t0 = now
        elif now - self._t0 >= self.window_s:
            self._close_window(now)
        self._bytes += n
        self._frames += 1
        if self._pacer is not None and not self._pacer.take(n):
            self.dropped_frames += 1
            return False
        return True

    def _close_window(self, now: float) -> None:
        dt = now - self._t0
        self.rate_bytes_s = self._bytes / dt
        self.rate_frames_s = self._frames / dt
        self.peak_bytes_s = max(self.peak_bytes_s, self.rate_bytes_s)
        self._t0, self._bytes, self._frames = now, 0, 0
        b = self.budget_bytes_s
        if b and self.rate_bytes_s > b:
            self.over_budget_windows += 1
            if not self._warned:
                self._warned = True
                self._warning = (f"sends {self.rate_bytes_s / 1e3:.1f} kB/s ({self.rate_frames_s:.0f} frames/s) "
                                 f"but its budget is {b / 1e3:.1f} kB/s: it cannot carry this setpoint rate for "
                                 "its vehicles (lower --rate, or fly fewer vehicles on it); the excess is dropped "
                                 "and counted")

    def take_warning(self) -> str | None:
        w, self._warning = self._warning, None
        return w


def _parse_stream(parser: mavlink.MAVLink, data: bytes) -> list[mavlink.MAVLink_message]:
    """Feed one chunk of a byte stream to `parser` and return what it completes.  A candidate frame that fails
    (bad CRC, bad flags, an id this dialect does not know) was a false start (garbage holding a magic byte, or the tail of a cut frame): its
    bytes after the first are fed back, since a real frame may begin inside it (pymavlink skips them all)."""
    out = []
    m = parser.parse_char(data)
    while m is not None:
        if isinstance(m, mavlink.MAVLink_unknown):  # no CRC_EXTRA to check it by: on a stream, garbage
            m = mavlink.MAVLink_bad_data(m.get_msgbuf(), "unknown message id")
        out.append(m)
        if m.get_msgId() == mavlink.MAVLINK_MSG_ID_BAD_DATA and m.reason != "Bad prefix" and len(m.data) > 1:
            parser.buf = bytearray(m.data[1:]) + parser.buf[parser.buf_index:]
            parser.buf_index = 0
        m = parser.parse_char(b"")
    return out


def _fault_of(m: mavlink.MAVLink_message) -> str | None:
    """The DATAGRAM_FAULTS name of a decoded candidate frame that is no frame, None for a frame."""
    if isinstance(m, mavlink.MAVLink_unknown):
        return "unknown_id"
    if m.get_msgId() != mavlink.MAVLINK_MSG_ID_BAD_DATA:
        return None
    reason = getattr(m, "reason", "")
    if reason == "Bad prefix":
        return "garbage"
    if "CRC" in reason:
        return "crc"
    if "incompat_flags" in reason:
        return "bad_flags"
    if "ignature" in reason:
        return "signature"
    if "length" in reason or "unpack" in reason:
        return "bad_length"
    if "unknown MAVLink message ID" in reason:
        return "unknown_id"
    return "parse_error"


def _reset(parser: mavlink.MAVLink) -> None:
    parser.buf, parser.buf_index = bytearray(), 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False


def decode_datagram(parser: mavlink.MAVLink, data: bytes) -> tuple[list[mavlink.MAVLink_message], str | None]:
    """The frames of one datagram, or ([], fault) at its first fault (DATAGRAM_FAULTS): a datagram is one
    sender's unit of whole frames, so one bad frame in it makes the whole datagram suspect.  Parsing stops at
    the first fault (a flood of long garbage costs no more than its first byte)."""
    if not data:
        return [], "empty"
    if len(data) > MAX_DATAGRAM_BYTES:
        return [], "oversize"
    _reset(parser)
    parser.buf = bytearray(data)
    out: list[mavlink.MAVLink_message] = []
    fault = None
    try:
        while parser.buf_len():
            if parser.buf[parser.buf_index] not in _MAGIC:
                fault = "garbage"
                break
            m = parser.parse_char(b"")
            if m is None:
                fault = "truncated"
                break
            fault = _fault_of(m)
            if fault is not None:
                break
            out.append(m)
    except Exception:  # noqa: BLE001 - pymavlink raises MAVError and, on some garbage, struct/index errors
        fault = "parse_error"
    _reset(parser)
    return ([], fault) if fault is not None else (out, None)


def _hot_entry(name: str) -> tuple:
    """(payload width, pymavlink class, name, the instance attributes pymavlink's decode sets that do not depend
    on the frame) of a batch-decoded message."""
    layout = BATCH_LAYOUTS[name]
    cls = mavlink.mavlink_map[layout.msgid]
    blank = cls(*(([0] * n if n else 0) for n in (layout.dtype.fields[f][0].shape[0] if layout.dtype.fields[f][0].shape
                                                  else 0 for f in cls.fieldnames)))
    fixed = {k: v for k, v in vars(blank).items()
             if k not in cls.fieldnames and k not in ("_header", "_msgbuf", "_payload", "_crc")}
    return layout.width, cls, name, fixed


HOT_MESSAGES = BATCH_DECODED + ("ATTITUDE", "GLOBAL_POSITION_INT", "ATTITUDE_TARGET")
"""The messages `decode_batch` decodes in one batch: the batch codec's own four and the three others every
vehicle streams at 10-50 Hz (swarm-sitl, ArduPilot and PX4 alike: ATTITUDE and GLOBAL_POSITION_INT in their
default streams, ATTITUDE_TARGET the echo the latency estimate reads)."""
_HOT = {BATCH_LAYOUTS[name].msgid: _hot_entry(name) for name in HOT_MESSAGES}
_HOT_WIDTH = {msgid: entry[0] for msgid, entry in _HOT.items()}


def _hot_frames(data: bytes) -> list[tuple[int, int, int]] | None:
    """(start, end, msgid) of every frame of a datagram of whole unsigned MAVLink 2 frames back to back from its
    first byte to its last, at least one of them hot (a `HOT_MESSAGES` frame no longer than its message); msgid
    is -1 for a frame of another message, which pymavlink decodes.  None for any other datagram (empty,
    oversize, garbage, cut, signed, MAVLink 1, nothing hot).  Reads the headers only (`link.framing`): the CRCs
    are the batch's and pymavlink's."""
    if not 0 < len(data) <= MAX_DATAGRAM_BYTES:
        return None
    found = split_frames(data, hot=_HOT_WIDTH, plain=True)
    if found is None:
        return None
    frames = found[0]
    for f in frames:
        if f[2] >= 0:
            return frames
    return None


def decode_batch(datagrams: list[bytes], parser: mavlink.MAVLink | None = None
                 ) -> list[list[mavlink.MAVLink_message] | None]:
    """The frames of each datagram of whole frames with a hot one among them, the hot ones decoded together by
    link.batch_codec into the very pymavlink message objects (class, fields, header, CRC, frame bytes) that
    `decode_datagram` makes of them, the others (with `parser`; without it such a datagram is not taken) by
    `decode_datagram` one frame at a time, in their order; None for every other datagram, and for one with a
    CRC or any other fault in any frame, which the caller decodes whole with `decode_datagram` (so every fault
    is found, named and counted by the one decoder as before: tests/test_fuzz_gcs.py proves the two agree on
    hostile datagrams)."""
    frames = [_hot_frames(d) for d in datagrams]
    if parser is None:
        frames = [None if fr is None or any(msgid < 0 for _, _, msgid in fr) else fr for fr in frames]
    starts: dict[int, list[int]] = {}
    parts = []
    base = 0
    for d, fr in zip(datagrams, frames):
        if fr is None:
            continue
        for a, _, msgid in fr:
            if msgid < 0:
                continue
            lst = starts.get(msgid)
            if lst is None:
                lst = starts[msgid] = []
            lst.append(base + a)
        parts.append(d)
        base += len(d)
    out: list[list[mavlink.MAVLink_message] | None] = [None] * len(datagrams)
    if not parts:
        return out
    dec = decode_at(b"".join(parts), starts, rest=False)
    rows = {}
    good = {}
    for msgid in starts:
        cls = _HOT[msgid][1]
        rec = dec.messages[_HOT[msgid][2]]
        rows[msgid] = iter(zip(*(rec[f].tolist() for f in cls.fieldnames)))
        if dec.bad_crc:
            good[msgid] = set(rec["offset"].tolist())
    # the objects pymavlink's decode makes, built without its per-object __init__ calls (the same attributes)
    new = object.__new__
    header = mavlink.MAVLink_header
    base = 0
    for k, (d, fr) in enumerate(zip(datagrams, frames)):
        if fr is None:
            continue
        msgs = []
        for a, end, msgid in fr:
            if msgid < 0:  # another message: pymavlink's, one frame; a fault sends the datagram whole to it
                if msgs is not None:
                    one, fault = decode_datagram(parser, d[a:end])
                    if fault is None and len(one) == 1:
                        msgs.append(one[0])
                    else:
                        msgs = None
                continue
            if good and base + a not in good[msgid]:
                msgs = None  # a bad CRC: pymavlink decodes it, and counts the fault (its good frames consumed here)
                continue
            values = next(rows[msgid])
            if msgs is None:
                continue
            _, cls, _, fixed = _HOT[msgid]
            buf = bytearray(d) if a == 0 and end == len(d) else bytearray(d[a:end])
            h = new(header)
            h.__dict__ = {"mlen": buf[LEN_AT], "seq": buf[SEQ_AT_V2], "srcSystem": buf[SYSID_AT_V2],
                          "srcComponent": buf[COMPID_AT_V2], "msgId": msgid, "incompat_flags": 0, "compat_flags": 0}
            attrs = dict(fixed)
            attrs.update(zip(cls.fieldnames, values))
            attrs["_header"] = h
            attrs["_msgbuf"] = buf
            attrs["_payload"] = buf[6:-2]
            attrs["_crc"] = buf[-2] | buf[-1] << 8
            m = new(cls)
            m.__dict__ = attrs
            msgs.append(m)
        out[k] = msgs
        base += len(d)
    return out


class TlogWriter:
    """Writes every frame with its 64-bit big-endian wall-clock microsecond timestamp, so that a SIGKILL loses at
    most the last `flush_interval_s` (25 ms) of wall time and never leaves half a record.

    Each record (timestamp + frame) is appended whole to an in-memory buffer; the buffer goes to the file in one
    `os.write` of whole records when a write finds the last flush `flush_interval_s` old, and on
    `poll()` (the station's loop calls it every turn, so a quiet link is flushed too), `flush()` and `close()`.
    What the kernel has is what survives a SIGKILL: every record up to at most 25 ms (plus one loop turn)
    before the kill.  The file is created only at the first flush; `deferred=True` keeps records in memory until
    `commit()` (swarm-gcs commits once the mission has its vehicles, so a start that fails never truncates an
    earlier flight's tlog)."""

    def __init__(self, path: str | Path, wall_clock: Callable[[], float] = time.time, *,
                 monotonic: Callable[[], float] = time.monotonic, flush_interval_s: float = 0.025,
                 deferred: bool = False) -> None:
        self.path = Path(path)
        self._fd: int | None = None
        self._buf = bytearray()
        self.clock = wall_clock
        """The receive and send stamps' clock (Unix seconds; the harness's simulated one in tests)."""
        self._monotonic = monotonic
        self.flush_interval_s = flush_interval_s
        self.deferred = deferred
        self._flushed_s = monotonic()
        self._pack = struct.Struct(">Q").pack
        self._closed = False
        self.frames = 0
        self.stripped = 0
        """SETUP_SIGNING frames not written (they hold a key)."""

    def write(self, frame: bytes | bytearray, t_unix_s: float | None = None) -> None:
        if frame_msg_id(frame) == MSG_ID_SETUP_SIGNING:
            self.stripped += 1
            return
        t = self.clock() if t_unix_s is None else t_unix_s
        self._buf += self._pack(int(t * 1e6)) + frame  # one whole record
        self.frames += 1
        if self._monotonic() - self._flushed_s >= self.flush_interval_s:
            self.flush()

    def poll(self) -> None:
        """Flush if the last flush is `flush_interval_s` old (called every loop turn)."""
        if self._buf and self._monotonic() - self._flushed_s >= self.flush_interval_s:
            self.flush()

    def commit(self) -> None:
        """Open the file from now on (a deferred writer), writing what was kept in memory."""
        self.deferred = False
        self.flush()

    def flush(self) -> None:
        self._flushed_s = self._monotonic()
        if self.deferred or self._closed or not self._buf:
            return
        if self._fd is None:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        view = memoryview(self._buf)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        view.release()
        self._buf.clear()

    @property
    def opened(self) -> bool:
        """Whether the file was created (False for a deferred writer never committed)."""
        return self._fd is not None

    def close(self) -> None:
        if self._closed:
            return
        self.flush()
        self._closed = True
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def open_signing(key_file: str | None, *, allow_unsigned: bool = False,
                 clock: Callable[[], float] = time.time) -> Signing | None:
    """The ground station's signing from --signing-key FILE (None without one); its timestamp follows `clock`
    (Unix seconds).  A key file that cannot be used is a one-line LinkError."""
    if key_file is None:
        if allow_unsigned:
            raise LinkError("--allow-unsigned needs --signing-key (without a key nothing is checked)")
        return None
    try:
        key = load_key(key_file)
    except SigningError as exc:
        raise LinkError(str(exc)) from None
    warning = key_file_warning(key_file)
    if warning:
        _warn_stderr(warning)
    return Signing(key, clock=clock, allow_unsigned=allow_unsigned)


def _warn_stderr(text: str) -> None:
    import sys

    print(f"swarm-gcs: warning: {text}", file=sys.stderr, flush=True)


@dataclasses.dataclass
class LinkCounters:
    frames_received: int = 0
    frames_sent: int = 0
    rx_datagrams: int = 0
    """Datagrams (on a stream: chunks) received, each once: on a datagram channel a clean one or one in
    `dropped`."""
    clean_datagrams: int = 0
    dropped: Counts = dataclasses.field(default_factory=lambda: Counts(DATAGRAM_FAULTS))
    """By DATAGRAM_FAULTS name: datagrams dropped whole (datagram channels), bad candidate frames (streams)."""
    refused: Counts = dataclasses.field(default_factory=lambda: Counts(FRAME_REFUSALS))
    """Frames decoded and dropped, by FRAME_REFUSALS reason."""
    not_sent: Counts = dataclasses.field(default_factory=lambda: Counts(SEND_FAILURES))
    """Frames not sent, by SEND_FAILURES reason."""


class GcsLink:
    """All channels of one ground station, polled from one event loop.

    ``receive()`` returns the decoded messages (pymavlink objects) of every datagram that has arrived, oldest
    first, with the channel and address each came from; ``send(msg, target_sysid)`` encodes with the GCS's own
    sysid/compid/sequence and routes.  ``mav`` is the encoding object: build messages with its
    ``*_encode`` methods.
    """

    def __init__(
        self,
        channels: list[Channel],
        *,
        sysid: int = GCS_SYSID_DEFAULT,
        compid: int = GCS_COMPID_DEFAULT,
        tlog: TlogWriter | None = None,
        on_warning: Callable[[str], None] | None = None,
        signing: Signing | None = None,
    ) -> None:
        if not 1 <= sysid <= 255:
            raise LinkError(f"GCS sysid must be 1..255, got {sysid}")
        self.channels = channels
        self.tlog = tlog
        self._sink = LastWrite()
        self.mav = mavlink.MAVLink(self._sink, srcSystem=sysid, srcComponent=compid)
        self.sysid = sysid
        self.compid = compid
        self._parsers: BoundedTable[tuple[int, Address], mavlink.MAVLink] = BoundedTable(MAX_PARSERS)
        self._datagram_parser = self._new_parser()  # a datagram is parsed on its own: one parser for them all
        self._seqs: BoundedTable[tuple[int, Address, int, int], SeqWindow] = BoundedTable(MAX_SEQ_WINDOWS)
        self.routes: dict[int, tuple[Channel, Address]] = {}
        self.counters = LinkCounters()
        self.on_warning = on_warning if on_warning is not None else _warn_stderr
        self.signing = signing
        """MAVLink 2 signing of this ground station (None or an all-zero key: off)."""
        self.batch_min_datagrams: int | None = BATCH_MIN_DATAGRAMS
        """The batch decode's threshold (`decode_batch`; None: pymavlink for every datagram)."""
        self.backlog = False
        """The last `receive` stopped at its limit: more datagrams may be waiting."""
        self._first_channel = 0  # where the next receive starts (after a channel its limit cut short)

    @classmethod
    def open(cls, connections: list[str], *, network: MemoryNetwork | None = None,
             zenoh_config: str | None = None, zenoh_open_timeout_s: float = 5.0,
             impair: tuple[Impairment | None, Impairment | None] = (None, None), **kw) -> "GcsLink":
        """`zenoh_config` (a Zenoh JSON5 file) and `zenoh_open_timeout_s` apply to every zenoh: connection;
        `impair` (up, down) wraps every channel in a link.impair.ImpairedTransport, in the wall clock's time
        until `impair_clock` gives it another (the Station gives its vehicle time)."""
        specs = [parse_connection(c) for c in connections]
        zenoh = None
        if any(s.kind == "zenoh" for s in specs):
            from link.zenoh_transport import ZenohOptions

            zenoh = ZenohOptions(config_file=zenoh_config, open_timeout_s=zenoh_open_timeout_s)
        channels: list[Channel] = []
        try:
            for i, spec in enumerate(specs):
                channels.append(open_channel(i, spec, network, zenoh=zenoh,
                                             gcs_sysid=kw.get("sysid", GCS_SYSID_DEFAULT)))
        except LinkError:
            for ch in channels:
                ch.transport.close()
            raise
        for ch in channels:
            ch.transport = impaired(ch.transport, *impair, vehicle_side=False, clock=time.monotonic, stream=ch.index)
        return cls(channels, **kw)

    def impair_clock(self, clock) -> None:
        """Count every impaired channel's delays in `clock` (link.impair.RateClock) from now on."""
        for ch in self.channels:
            if isinstance(ch.transport, ImpairedTransport):
                ch.transport.clock = clock

    def poll_interval_s(self) -> float | None:
        """The longest sleep between two receives when a channel has no descriptor to wake a selector (Zenoh's
        ring buffers), else None."""
        waits = [w for ch in self.channels if (w := getattr(ch.transport, "poll_interval_s", None))]
        return min(waits) if waits else None

    def filenos(self) -> list[int]:
        return [fd for ch in self.channels if (fd := ch.transport.fileno()) is not None]

    # ---- receive ---------------------------------------------------------------------------------
    @staticmethod
    def _new_parser() -> mavlink.MAVLink:
        p = mavlink.MAVLink(None)
        p.robust_parsing = True
        return p

    def _parser(self, ch: Channel, addr: Address) -> mavlink.MAVLink:
        key = (ch.index, addr)
        p = self._parsers.get(key)
        if p is None:
            p = self._parsers[key] = self._new_parser()
        return p

    def table_report(self) -> dict[str, dict[str, int]]:
        """Every per-source table: its size, limit and evictions (all bounded, `link.tables`)."""
        tables = {"parsers": self._parsers, "seq_windows": self._seqs}
        tables.update({f"peers_{ch.index}": ch.learned_peers for ch in self.channels})
        return {k: {"size": len(t), "limit": t.limit, "evicted": t.evicted} for k, t in tables.items()}

    def _decode(self, ch: Channel, data: bytes, addr: Address) -> list[mavlink.MAVLink_message]:
        """The frames of one datagram or stream chunk; every fault counted in `counters.dropped`."""
        c = self.counters
        c.rx_datagrams += 1
        if ch.datagram:
            msgs, fault = decode_datagram(self._datagram_parser, data)
            if fault is not None:
                c.dropped.add(fault)
            else:
                c.clean_datagrams += 1
            return msgs
        parser = self._parser(ch, addr)
        try:
            msgs = _parse_stream(parser, data)
        except Exception:  # noqa: BLE001 - pymavlink raises MAVError and, on some garbage, struct/index errors
            c.dropped.add("parse_error")
            _reset(parser)
            return []
        out = []
        for m in msgs:
            fault = _fault_of(m)
            if fault is not None:
                c.dropped.add(fault)
            else:
                out.append(m)
        return out

    def receive(self, max_datagrams: int = POLL_MAX_DATAGRAMS) -> list[tuple[mavlink.MAVLink_message, Channel, Address]]:
        """The frames of at most `max_datagrams` datagrams (or stream chunks) over all channels, in the channels'
        order; when the limit cuts a channel short (`backlog`), the next receive starts at the channel after it,
        so no channel starves another.  A channel's datagrams are decoded in one batch when they are many and
        unsigned (`decode_batch`), else one by one by pymavlink."""
        out: list[tuple[mavlink.MAVLink_message, Channel, Address]] = []
        tlog = self.tlog
        now = tlog.clock() if tlog is not None else 0.0  # one receive stamp per poll, from the tlog's own clock
        if tlog is not None:
            tlog.poll()
        signing = self.signing if self.signing is not None and self.signing.active else None
        batch_min = self.batch_min_datagrams if signing is None else None
        chans = self.channels
        first = self._first_channel % len(chans) if chans else 0
        left = max_datagrams
        self.backlog = False
        c = self.counters
        for j in range(len(chans)):
            ch = chans[(first + j) % len(chans)]
            got = ch.transport.receive(left) if left > 0 else []
            left -= len(got)
            if left <= 0 and not self.backlog:
                self.backlog = True
                self._first_channel = (first + j + 1) % len(chans)
            batch = (decode_batch([d for d, _ in got], self._datagram_parser) if batch_min is not None and ch.datagram
                     and len(got) >= batch_min else None)
            for k, (data, addr) in enumerate(got):
                msgs = batch[k] if batch is not None else None
                if msgs is None:
                    msgs = self._decode(ch, data, addr)
                else:
                    c.rx_datagrams += 1
                    c.clean_datagrams += 1
                for m in msgs:
                    src = m.get_srcSystem()
                    if ch.keyed and src != addr[1]:
                        self.counters.refused.add("wrong_key")
                        continue
                    if signing is not None and not signing.check(m.get_msgbuf(), m.get_msgId()).ok:
                        self.counters.refused.add("signing")
                        continue
                    self.counters.frames_received += 1
                    if tlog is not None:
                        tlog.write(m.get_msgbuf(), now)
                    if not ch.keyed:
                        peers = ch.learned_peers
                        if addr in peers:
                            peers.touch(addr)
                        elif addr not in ch.fixed_peers:
                            peers[addr] = None
                    if src != self.sysid and src not in self.routes:
                        self.routes[src] = (ch, addr)
                    out.append((m, ch, addr))
        return out

    def take_lost(self) -> list[int]:
        """Sysids whose transport reported them gone (a Zenoh liveliness token) since the last call, for the
        vehicles still routed through the channel that reported it."""
        out = []
        for ch in self.channels:
            take = getattr(ch.transport, "take_lost", None)
            if take is None:
                continue
            for addr in take():
                if self.routes.get(addr[1]) == (ch, addr):
                    out.append(addr[1])
        return out

    def _window(self, m: mavlink.MAVLink_message, ch: Channel, addr: Address) -> SeqWindow:
        key = (ch.index, addr, m.get_srcSystem(), m.get_srcComponent())
        w = self._seqs.get(key)
        if w is None:
            w = self._seqs[key] = SeqWindow()
        return w

    def is_duplicate(self, m: mavlink.MAVLink_message, ch: Channel, addr: Address) -> bool:
        """Its stream delivered its sequence number already (counted).  Only `delivered` makes a stream's
        window, so frames the fleet drops take no room in the table."""
        w = self._seqs.get((ch.index, addr, m.get_srcSystem(), m.get_srcComponent()))
        if w is not None and w.seen(m.get_seq(), m.get_crc()):
            self.counters.refused.add("duplicate")
            return True
        return False

    def delivered(self, m: mavlink.MAVLink_message, ch: Channel, addr: Address) -> None:
        self._window(m, ch, addr).mark(m.get_seq(), m.get_crc())

    def forget_streams(self, sysid: int) -> None:
        """A vehicle restarted (rejoin): the sequence windows of its streams are the dead process's."""
        for key in [k for k in self._seqs if k[2] == sysid]:
            del self._seqs[key]

    def bind(self, sysid: int, channel_index: int, addr: Address) -> None:
        """Route sysid to where the fleet bound it (its discovery, or a re-binding)."""
        self.routes[sysid] = (self.channels[channel_index], addr)

    # ---- send ------------------------------------------------------------------------------------
    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        if self.signing is not None:
            self.signing.send(self.mav, msg)
        else:
            self.mav.send(msg)
        return self._sink.buf

    def send(self, msg: mavlink.MAVLink_message, target_sysid: int = 0) -> bool:
        """Encode and send to the vehicle `target_sysid` (0: every peer). False if it could not be sent."""
        if target_sysid:
            route = self.routes.get(target_sysid)
            if route is None:
                self.counters.not_sent.add("unroutable")
                return False
            buf = self.pack(msg)
            return self._transmit(buf, [route])
        buf = self.pack(msg)
        dests = [(ch, a) for ch in self.channels for a in ch.peers()]
        if not all(ch.keyed for ch in self.channels):  # every routed vehicle, also one whose peer was evicted
            seen = set(dests)
            dests += [r for r in dict.fromkeys(self.routes.values()) if not r[0].keyed and r not in seen]
        return self._transmit(buf, dests)

    @property
    def batch_send_ok(self) -> bool:
        """Whether `send_batch` may be used: the batch encoder makes unsigned frames only."""
        return self.signing is None or not self.signing.active

    def send_batch(self, name: str, targets: list[int], **fields) -> None:
        """Message `name` for each vehicle of `targets` (field arrays of shape (len(targets), ...), by pymavlink
        name, MAVLink units) encoded at once by link.batch_codec.FleetEncoder with this GCS's sysid, compid and
        sequence numbers, each frame sent on its vehicle's route: the same bytes, counts and tlog records as
        `send` of each message in turn (an unroutable target is counted and takes no sequence number, as
        there).  Unsigned links only (`batch_send_ok`)."""
        if not self.batch_send_ok:
            raise LinkError("send_batch makes unsigned frames: with signing on, send each message")
        routes = [self.routes.get(t) for t in targets]
        keep = [i for i, r in enumerate(routes) if r is not None]
        for _ in range(len(targets) - len(keep)):
            self.counters.not_sent.add("unroutable")
        k = len(keep)
        if not k:
            return
        if k < len(targets):
            fields = {f: np.asarray(a)[keep] for f, a in fields.items()}
        mav = self.mav
        enc = FleetEncoder(np.full(k, self.sysid), self.compid)
        enc.seq[:] = (mav.seq + np.arange(k)) % 256
        frames = enc.encode(name, **fields).split()
        mav.seq = (mav.seq + k) % 256  # as k calls of mav.send
        mav.total_packets_sent += k
        for i, buf in zip(keep, frames):
            mav.total_bytes_sent += len(buf)
            self._transmit(buf, [routes[i]])

    def _transmit(self, buf: bytes, dests: list[tuple[Channel, Address]]) -> bool:
        if not dests:  # nobody to send to (no peer heard yet): not traffic, not logged
            return False
        if self.tlog is not None:
            self.tlog.write(buf)
        self.counters.frames_sent += 1
        ok = True
        for ch, addr in dests:
            if not ch.meter.offer(len(buf)):
                self.counters.not_sent.add("over_budget")
                self._check_budget(ch)
                ok = False
                continue
            self._check_budget(ch)
            if not ch.transport.send(buf, addr):
                self.counters.not_sent.add("send_error")
                ok = False
        return ok

    def setpoint_budget_warnings(self, sysids: list[int], rate_hz: float) -> list[str]:
        """Before flying: one line per link whose budget cannot carry SET_ATTITUDE_TARGET at `rate_hz` for the
        vehicles of `sysids` routed through it (the setpoints alone; telemetry and commands come on top)."""
        probe = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        frame = len(probe.set_attitude_target_encode(1, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                                     0.5).pack(probe))
        if self.signing is not None and self.signing.active:
            frame += SIGNATURE_LEN
        out = []
        for ch in self.channels:
            budget = ch.meter.budget_bytes_s
            n = sum(1 for s in sysids if (r := self.routes.get(s)) is not None and r[0] is ch)
            need = n * rate_hz * frame
            if budget and need > budget:
                out.append(f"link {ch.spec}: {n} vehicle{'s' if n > 1 else ''} at {rate_hz:g} Hz need "
                           f"{need / 1e3:.1f} kB/s of setpoints alone, over its budget of {budget / 1e3:.1f} kB/s "
                           "(lower --rate, or fly fewer vehicles on it): the excess will be dropped")
        return out

    def link_report(self) -> list[dict]:
        """Per channel: its connection, budget and what it sent (metrics.json's `links`)."""
        out = []
        for ch in self.channels:
            m, t = ch.meter, ch.transport
            out.append({"connection": str(ch.spec), "budget_bytes_s": m.budget_bytes_s,
                        "peak_tx_bytes_s": round(m.peak_bytes_s, 1), "over_budget_windows": m.over_budget_windows,
                        "over_budget_frames": m.dropped_frames, "send_errors": getattr(t, "send_errors", 0),
                        "disconnects": getattr(t, "disconnects", 0)})
        return out

    def signing_report(self) -> dict | None:
        """metrics.json's `signing`: on/off, the key's public id, what was accepted and refused by reason, the
        vehicles accepted unsigned (a mixed swarm); None without signing."""
        s = self.signing
        if s is None:
            return None
        c = s.counters
        return {"active": s.active, "key_id": key_id(s.key) if s.active else None,
                "allow_unsigned": s.allow_unsigned, "accepted": c["accepted"], "unsigned_ok": c["unsigned_ok"],
                "rejected": c.rejected, "rejected_by_reason": c.rejected_by_reason(),
                "signed_vehicles": sorted(s.signed_sysids - {self.sysid}),  # not our own frames heard back
                "unsigned_vehicles": sorted(s.unsigned_sysids - {self.sysid})}

    def signing_status(self) -> str:
        """A short piece of the status line: 'signed (refused 3)', 'signed+unsigned 2,3', '' without signing."""
        s = self.signing
        if s is None or not s.active:
            return ""
        out = "signed"
        if s.unsigned_sysids:
            out += " + UNSIGNED " + ",".join(map(str, sorted(s.unsigned_sysids)))
        if s.counters.rejected:
            out += f" (refused {s.counters.rejected})"
        return out

    def _check_budget(self, ch: Channel) -> None:
        w = ch.meter.take_warning()
        if w is not None:
            self.on_warning(f"link {ch.spec} {w}")

    def close(self) -> None:
        for ch in self.channels:
            ch.transport.close()
        if self.tlog is not None:
            self.tlog.close()
