"""One vehicle's MAVLink link: pymavlink decoding per peer, encoding, peer tracking and bad-input counters.

This is the only place where bytes become MAVLink messages and back; every frame is built by pymavlink's
``MAVLink`` objects of the ardupilotmega dialect (MAVLink 2).  A transport (`link.transport`) carries the
datagrams.

Receiving: each peer address gets its own tolerant parser (``robust_parsing``), so that garbage from one
peer never corrupts another's stream; a datagram is a unit (MAVLink over UDP never splits a frame across
datagrams), so the bytes of a truncated frame left at its end are dropped and counted; on a byte stream
(a transport with ``stream`` set: TCP, a serial port, Zenoh) a frame may span chunks, and the parser keeps it.  Sending: every
message a vehicle emits in one control tick is packed into as few datagrams as possible (at most
`MAX_DATAGRAM_BYTES` each, as ArduPilot's UDP driver does) and sent to the configured ground station address
and to every address that sent a valid frame within `peer_timeout_s` of simulated time.

Signing (`link.signing`, docs/signing.md): each endpoint holds its vehicle's `Signing` (key, timestamp, streams).
With a key set, every frame sent is signed and every frame received must pass the spec's acceptance rules before
the firmware sees it: what fails is counted (`LinkCounters.signing_rejected`, by reason in `signing.counters`),
announced by at most one STATUSTEXT every `SIGNING_TEXT_PERIOD_S` of simulated time, and never makes its sender
a peer.  SETUP_SIGNING is handled here, as ArduPilot's GCS_MAVLINK does: it sets the key (all zero: signing off)
and the timestamp, unless the vehicle is armed; with a key set, only a correctly signed one gets this far.
"""
from __future__ import annotations

import dataclasses

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents.decode import REFUSALS, acted_on
from link.counts import Counts
from link.signing import MSG_ID_SETUP_SIGNING, OFF_KEY, Signing, SigningError, key_id
from link.tables import BoundedTable
from link.transport import Address, DatagramTransport

MAX_DATAGRAM_BYTES = 1400
MAX_RX_DATAGRAM_BYTES = 16384
"""A longer datagram is dropped unparsed (`bad["oversize"]`): parsing 64 KB of garbage byte by byte would stall the
control loop, and no MAVLink sender packs that much into one datagram."""
MAX_PEERS = 32
"""Addresses the vehicle sends to besides its ground station (the least recently heard evicted first)."""
MAX_PARSERS = 128
"""Per-address parsers kept (the least recently used evicted first)."""
SIGNING_TEXT_PERIOD_S = 5.0


FRAME_FAULTS = ("crc", "garbage", "truncated", "unknown_id", "other", "empty", "oversize")
"""Why a candidate frame or a datagram was dropped (`LinkCounters.bad`), named as the ground station's
`DATAGRAM_FAULTS` where they mean the same: `crc`, `garbage` (bytes where a frame must begin), `truncated`,
`unknown_id`, `other` (anything else pymavlink refuses or raises on); `empty` and `oversize` datagrams."""


@dataclasses.dataclass
class LinkCounters:
    """What arrived and what was done with it.  ``bad`` counts dropped frames by `FRAME_FAULTS` reason (a
    datagram may hold several: each candidate frame is counted once; ``empty`` and ``oversize`` are dropped
    datagrams); every valid frame (``rx_messages``) is counted once more: ``signing_rejected``, ``heartbeats``,
    ``ignored`` (a type the firmware does not act on, or nothing to do), ``not_for_us``, ``refused`` as it
    decodes (by reason: nonfinite, bad_quaternion, absurd_rate, bad_mask, bad_frame) or ``dispatched`` to its
    handler, which acts or refuses it (``refused["refused"]``) or raises (``handler_errors``).  (A SETUP_SIGNING
    is handled here and counted in none of them.)"""

    rx_datagrams: int = 0
    rx_bytes: int = 0
    rx_messages: int = 0
    heartbeats: int = 0
    dispatched: int = 0
    ignored: int = 0
    not_for_us: int = 0
    handler_errors: int = 0
    signing_rejected: int = 0
    tx_messages: int = 0
    tx_datagrams: int = 0
    bad: Counts = dataclasses.field(default_factory=lambda: Counts(FRAME_FAULTS))
    refused: Counts = dataclasses.field(default_factory=lambda: Counts(REFUSALS))

    @property
    def rejected(self) -> int:
        """Everything that was dropped or refused (shown in the status line and in SYS_STATUS.errors_comm)."""
        return self.bad.total + self.refused.total + self.handler_errors + self.signing_rejected

    def add(self, other: LinkCounters) -> None:
        """Add `other`'s counts to these (a swarm's totals)."""
        for f in dataclasses.fields(self):
            mine = getattr(self, f.name)
            if isinstance(mine, Counts):
                mine.merge(getattr(other, f.name))
            else:
                setattr(self, f.name, mine + getattr(other, f.name))


class _Encoder:
    """A pymavlink MAVLink object used only to pack messages; `file` collects the frames."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))


def _reset_parser(mav: mavlink.MAVLink) -> None:
    """Drop the partial frame a parser holds (the end of a datagram ends every frame)."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False


class MavlinkEndpoint:
    """The MAVLink side of one vehicle: ``receive(t_s)`` -> decoded messages, ``send(msg)``, ``flush(t_s)``."""

    def __init__(self, transport: DatagramTransport, sysid: int, compid: int = mavlink.MAV_COMP_ID_AUTOPILOT1,
                 *, gcs_address: Address | None = None, peer_timeout_s: float = 30.0,
                 signing: Signing | None = None) -> None:
        self.transport = transport
        self.counters = LinkCounters()
        self._encoder = _Encoder()
        self.mav = mavlink.MAVLink(self._encoder, srcSystem=sysid, srcComponent=compid)
        self.gcs_address = gcs_address
        self.peer_timeout_s = float(peer_timeout_s)
        self._parsers: BoundedTable[Address, mavlink.MAVLink] = BoundedTable(MAX_PARSERS)
        self.peers: BoundedTable[Address, float] = BoundedTable(MAX_PEERS)
        """Address -> simulated time of its last valid frame (at most MAX_PEERS: a flood of source addresses
        evicts the least recently heard, counted in `peers.evicted`)."""
        self._dests: list[Address] | None = None
        self._dests_until = 0.0
        self.signing = signing if signing is not None else Signing(OFF_KEY)
        self.is_armed = lambda: False
        """Set by the firmware: SETUP_SIGNING is refused while armed (ArduPilot)."""
        self.signing_changed = False
        """Set when SETUP_SIGNING changed the key (the SITL persists it); whoever saves clears it."""
        self._signing_text_t = -SIGNING_TEXT_PERIOD_S
        self._signing_reported = 0
        self.signing_texts = 0
        """STATUSTEXTs sent about refused frames (at most one per SIGNING_TEXT_PERIOD_S)."""
        self._connected = getattr(transport, "connected_peers", None)
        """A stream transport's open connections: telemetry goes to each from its first byte, as ArduPilot's
        TCP and serial ports send to whoever is attached."""

    @property
    def sysid(self) -> int:
        return self.mav.srcSystem

    def add_peer(self, addr: Address, t_s: float) -> None:
        """Send to `addr` from now on (as if it had sent a valid frame at simulated time t_s)."""
        if addr not in self.peers:
            self._dests = None
        self.peers[addr] = t_s

    # ---- receiving ----------------------------------------------------------------------------------
    def _parser(self, addr: Address) -> mavlink.MAVLink:
        p = self._parsers.get(addr)
        if p is None:
            p = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
            p.robust_parsing = True
            self._parsers[addr] = p
        return p

    def receive(self, t_s: float, max_datagrams: int = 256) -> list[tuple[mavlink.MAVLink_message, Address]]:
        """Decode every datagram that has arrived; bad frames are counted and dropped, never raised."""
        out: list[tuple[mavlink.MAVLink_message, Address]] = []
        c = self.counters
        stream = getattr(self.transport, "stream", False)
        signing = self.signing
        for data, addr in self.transport.receive(max_datagrams):
            c.rx_datagrams += 1
            c.rx_bytes += len(data)
            if not data:
                c.bad.add("empty")
                continue
            if len(data) > MAX_RX_DATAGRAM_BYTES and not stream:
                c.bad.add("oversize")
                continue
            parser = self._parser(addr)
            try:
                msgs = parser.parse_buffer(data) or ()
            except Exception:  # noqa: BLE001 - a parser bug must not stop the loop
                c.bad.add("other")
                _reset_parser(parser)
                continue
            if parser.buf_len() > 0 and not stream:  # a datagram ends every frame; a stream's sample need not
                c.bad.add("truncated")
                _reset_parser(parser)
            valid = False
            for m in msgs:
                mid = m.get_msgId()
                if mid == mavlink.MAVLINK_MSG_ID_BAD_DATA:
                    reason = getattr(m, "reason", "")
                    if "CRC" in reason:
                        c.bad.add("crc")
                    elif "prefix" in reason:
                        c.bad.add("garbage")
                    elif "length" in reason or "unpack" in reason.lower():
                        c.bad.add("truncated")
                    else:
                        c.bad.add("other")
                    continue
                if isinstance(m, mavlink.MAVLink_unknown) or m.get_type().startswith("UNKNOWN"):
                    c.bad.add("unknown_id")
                    continue
                c.rx_messages += 1
                if signing.active and not self.admit(m, t_s):
                    continue
                valid = True
                if mid == MSG_ID_SETUP_SIGNING:
                    self._setup_signing(m)
                    continue
                if mid != mavlink.MAVLINK_MSG_ID_HEARTBEAT and not acted_on(m.get_type()):
                    c.ignored += 1  # valid, of a type the firmware does not act on (handed on all the same)
                out.append((m, addr))
            if valid:
                self.add_peer(addr, t_s)  # a new client: sent to from now on
        return out

    def admit(self, m: mavlink.MAVLink_message, t_s: float) -> bool:
        """Whether a decoded message passes the signing rules (a refusal is counted and reported)."""
        if self.signing.check(m.get_msgbuf(), m.get_msgId()).ok:
            return True
        self.counters.signing_rejected += 1
        if t_s - self._signing_text_t >= SIGNING_TEXT_PERIOD_S:
            self._signing_text_t = t_s
            c = self.signing.counters
            top = max(c.rejected_by_reason().items(), key=lambda kv: kv[1])[0]
            self.send(mavlink.MAVLink_statustext_message(
                mavlink.MAV_SEVERITY_WARNING,
                f"Signing: refused {c.rejected - self._signing_reported} ({top})"[:50].encode(), 0, 0))
            self._signing_reported = c.rejected
            self.signing_texts += 1
        return False

    def _setup_signing(self, m) -> None:
        if m.target_system not in (0, self.sysid):
            self.counters.not_for_us += 1
            return
        if self.is_armed():
            self.send(mavlink.MAVLink_statustext_message(
                mavlink.MAV_SEVERITY_WARNING, b"ERROR: Won't setup signing when armed", 0, 0))
            return
        try:
            self.signing.set_key(bytes(m.secret_key), m.initial_timestamp)
        except SigningError:
            self.counters.refused.add("refused")
            return
        self.signing_changed = True
        text = f"Signing key {key_id(self.signing.key)} set" if self.signing.active else "Signing off"
        self.send(mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_INFO, text.encode(), 0, 0))

    # ---- sending ------------------------------------------------------------------------------------
    def send(self, msg: mavlink.MAVLink_message) -> None:
        """Pack one message (sequence numbers advance as pymavlink's ``MAVLink.send`` does; signed when signing is
        on); sent at `flush`."""
        self.signing.send(self.mav, msg)

    def reserve(self, k: int = 1) -> tuple[int, int]:
        """`k` places in this tick's frames for frames packed elsewhere (the swarm's batch encoder), and the
        sequence number of the first (the others follow), taken from pymavlink's counter as k ``MAVLink.send``
        take them: one sequence for every frame this vehicle sends, however it is packed.  Unsigned frames only:
        `place` each frame before `flush`.  Returns (first place, first sequence number)."""
        mav = self.mav
        seq = mav.seq
        mav.seq = (seq + k) % 256
        mav.total_packets_sent += k
        frames = self._encoder.frames
        slot = len(frames)
        frames.extend([b""] * k)
        return slot, seq

    def place(self, slot: int, frame: bytes) -> None:
        """Put the frame of a `reserve`d place."""
        self._encoder.frames[slot] = frame
        self.mav.total_bytes_sent += len(frame)

    def pack_at(self, msg: mavlink.MAVLink_message, seq: int) -> bytes:
        """What ``MAVLink.send`` would have packed for `msg` with sequence number `seq` (unsigned): the frame of a
        `reserve`d place that the batch encoder left to pymavlink."""
        mav = self.mav
        saved = mav.seq
        mav.seq = seq
        try:
            return self.signing.pack(mav, msg)
        finally:
            mav.seq = saved

    def pending(self) -> int:
        return len(self._encoder.frames)

    def destinations(self, t_s: float) -> list[Address]:
        """The GCS address and every peer heard within peer_timeout_s (the list is rebuilt when a peer appears
        and otherwise once per simulated second, dropping the silent ones); on a stream transport, every open
        connection."""
        if self._connected is not None:  # a byte stream: every open connection, heard from or not
            return self._connected()
        return self._destinations(t_s)

    def _destinations(self, t_s: float) -> list[Address]:
        if self._dests is not None and t_s < self._dests_until:
            return self._dests
        stale = [a for a, seen in self.peers.items() if t_s - seen > self.peer_timeout_s]
        for a in stale:
            del self.peers[a]
            self._parsers.pop(a, None)
        dests = list(self.peers)
        if self.gcs_address is not None and self.gcs_address not in self.peers:
            dests.append(self.gcs_address)
        self._dests, self._dests_until = dests, t_s + 1.0
        return dests

    def flush(self, t_s: float) -> int:
        """Send everything packed since the last flush; returns the number of datagrams sent per destination."""
        frames = self._encoder.frames
        if not frames:
            return 0
        self._encoder.frames = []
        self.counters.tx_messages += len(frames)
        if sum(map(len, frames)) <= MAX_DATAGRAM_BYTES:
            datagrams = [b"".join(frames)]
        else:
            datagrams = []
            cur = bytearray()
            for f in frames:
                if cur and len(cur) + len(f) > MAX_DATAGRAM_BYTES:
                    datagrams.append(bytes(cur))
                    cur = bytearray()
                cur += f
            if cur:
                datagrams.append(bytes(cur))
        for addr in self.destinations(t_s):
            for d in datagrams:
                self.transport.send(d, addr)
        self.counters.tx_datagrams += len(datagrams)
        return len(datagrams)

    def close(self) -> None:
        self.transport.close()
