"""MAVLink framing: the one module that knows how a MAVLink 1 or 2 frame is laid out on the wire, and the one walk
that finds whole frames in bytes (`split_frames`), used by every reader that does not hand its bytes to pymavlink
whole: the bridge's `FrameSplitter` (here), the ground station's walk over a datagram of hot frames
(`gcs.link.decode_batch`) and the batch decoder's (`link.batch_codec.decode_buffer`).

    MAVLink 2: STX 0xFD, len, incompat_flags, compat_flags, seq, sysid, compid, msgid (3 bytes, little-endian),
               payload (len bytes: trailing zeros truncated, at least one kept), CRC (2), signature (13, when
               incompat_flags has IFLAG_SIGNED: link id, 48-bit timestamp, 48-bit signature)
    MAVLink 1: STX 0xFE, len, seq, sysid, compid, msgid (1 byte), payload, CRC (2)

The CRC (CRC-16/MCRF4XX) runs over the header after STX, the payload and the message's CRC_EXTRA; it does not cover
the signature.  An incompatibility flag other than IFLAG_SIGNED is one nobody defines: a receiver must not parse
such a frame (the walk skips its first byte).  CRC_EXTRA and where a message's target_system lies are read from
pymavlink's generated dialect (`dialect_table`), never restated here.

No sockets, no clocks, no state: `FrameSplitter` keeps only a stream's unfinished frame between calls.
"""
from __future__ import annotations

import dataclasses
import re
import struct
from collections.abc import Callable, Mapping

from link.counts import Counts

STX_V2 = 0xFD
STX_V1 = 0xFE
HEADER_LEN_V2 = 10
HEADER_LEN_V1 = 6
CRC_LEN = 2
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
"""The only incompatibility flag MAVLink 2 defines: a signature follows the CRC."""
MAX_FRAME_LEN = HEADER_LEN_V2 + 255 + CRC_LEN + SIGNATURE_LEN
"""280 bytes: the longest frame (a signed MAVLink 2 frame of a 255-byte payload)."""
# where the header fields lie, from the frame's first byte (STX)
LEN_AT = 1
INCOMPAT_AT_V2, COMPAT_AT_V2, SEQ_AT_V2, SYSID_AT_V2, COMPID_AT_V2, MSGID_AT_V2 = 2, 3, 4, 5, 6, 7
SEQ_AT_V1, SYSID_AT_V1, COMPID_AT_V1, MSGID_AT_V1 = 2, 3, 4, 5


def frame_is_signed(frame: bytes | bytearray) -> bool:
    return len(frame) > INCOMPAT_AT_V2 and frame[0] == STX_V2 and bool(frame[INCOMPAT_AT_V2] & IFLAG_SIGNED)


def frame_msg_id(frame: bytes | bytearray) -> int:
    """The message id of a whole MAVLink 1 or 2 frame (-1 if too short)."""
    if frame and frame[0] == STX_V2:
        if len(frame) < HEADER_LEN_V2:
            return -1
        return frame[MSGID_AT_V2] | frame[MSGID_AT_V2 + 1] << 8 | frame[MSGID_AT_V2 + 2] << 16
    return frame[MSGID_AT_V1] if len(frame) >= HEADER_LEN_V1 else -1


def frame_size_at(buf: bytes | bytearray, i: int) -> int:
    """The length of the frame whose header starts at `buf[i]` (signature included), read from the header alone
    (no CRC, flags or message id checked); 0 when `buf[i]` is no STX or the header's length byte is past the end."""
    n = len(buf)
    if i + LEN_AT >= n:
        return 0
    stx = buf[i]
    if stx == STX_V2:
        signed = i + INCOMPAT_AT_V2 < n and buf[i + INCOMPAT_AT_V2] & IFLAG_SIGNED
        return HEADER_LEN_V2 + buf[i + LEN_AT] + CRC_LEN + (SIGNATURE_LEN if signed else 0)
    if stx == STX_V1:
        return HEADER_LEN_V1 + buf[i + LEN_AT] + CRC_LEN
    return 0


# -- the dialect: CRC_EXTRA and target_system of every message ---------------------------------------------------

@dataclasses.dataclass(frozen=True)
class MessageInfo:
    crc_extra: int
    target_offset: int  # of target_system in the payload, -1 when the message has none


def dialect_table() -> dict[int, MessageInfo]:
    """Every message of pymavlink's ardupilotmega dialect (which includes common): its CRC_EXTRA and the payload
    offset of its target_system field (-1: none)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    table = {}
    for msgid, cls in mavlink.mavlink_map.items():
        fmt = cls.unpacker.format
        fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
        tokens = re.findall(r"(\d*)([a-zA-Z])", fmt.lstrip("<"))
        offset = -1
        if "target_system" in cls.ordered_fieldnames:
            k = list(cls.ordered_fieldnames).index("target_system")
            offset = struct.calcsize("<" + "".join(n + c for n, c in tokens[:k]))
        table[msgid] = MessageInfo(cls.crc_extra, offset)
    return table


def crc_function() -> Callable[[bytes], int]:
    """CRC-16/MCRF4XX of bytes: pymavlink's C one (fastcrc) where installed, else its pure-Python x25crc."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    fast = getattr(mavlink, "mcrf4xx", None)
    if fast is not None:
        return lambda data: fast(data, 0xFFFF)
    return lambda data: mavlink.x25crc(data).crc


_UNDEFINED_FLAGS = 0xFF & ~IFLAG_SIGNED
_BYTES = tuple(bytes((b,)) for b in range(256))

# -- the walk --------------------------------------------------------------------------------------------------

def split_frames(buf: bytes, *, known: Mapping | None = None, crc: Callable[[bytes], int] | None = None,
                 unknown_whole: bool = True, tail_stops: bool = False, hot: Mapping[int, int] | None = None,
                 hot_starts: dict[int, list[int]] | None = None, plain: bool = False,
                 route: bool = False) -> tuple[list[tuple], int, int, int] | None:
    """(frames, stop, skipped, bad_crc): the whole MAVLink 1 and 2 frames of `buf`, walked as pymavlink
    resynchronises (a refused candidate costs one byte and the walk goes on from the next).

    frames   (start, end, msgid) of every frame taken, in order (with `hot`, msgid -1 for a frame not hot);
             with `route`, (sysid, target_system, frame bytes) instead
    stop     where the walk ended: len(buf), or (tail_stops) the start of the unfinished frame at the end
    skipped  bytes stepped over: those before the next STX where a frame must begin, and the first byte of each
             candidate refused (undefined incompatibility flags, a bad CRC, an unknown message, a cut frame)
    bad_crc  candidates of a known message whose CRC is wrong (each also one byte of `skipped`)

    A plain tuple, not a named one: the ground station walks every datagram (bench: bench_codec's walk rows).

    known          msgid -> anything with `crc_extra` (a `dialect_table()`, pymavlink's `mavlink_map`)
    crc            check the CRC of frames whose message is `known` (a bad one: counted, one byte skipped);
                   frames of other messages are taken unchecked
    unknown_whole  a frame of a message not `known` is taken whole (a router's rule); False: refused, one byte
                   skipped (its length is not to be trusted)
    tail_stops     an unfinished frame at the end (header or body cut) stops the walk (`stop`: where it begins);
                   False: refused like any other candidate, one byte skipped
    hot            msgid -> the message's full payload length: a frame is hot (keeps its msgid) when it is a
                   plain frame (unsigned MAVLink 2, no flags) of one of these, no longer than its message; it is
                   taken before `known` and `crc` are asked (its CRC is the caller's)
    hot_starts     (with `hot`: a list for each of its msgids) a hot frame's start is appended to its msgid's list
                   instead of to `frames` (the batch decoder's input, without a pass over the records)
    plain          `buf` must be nothing but whole plain frames back to back: None at anything else (garbage,
                   MAVLink 1, signed or flagged, cut)
    route          (with `known` a `dialect_table()`) each frame as a router needs it: its sender's sysid, its
                   target_system (0: none, broadcast, or cut off by the payload's truncation) and its bytes
    """
    n = len(buf)
    out = []
    append = out.append
    i = skipped = bad = 0
    while i < n:
        stx = buf[i]
        if stx == STX_V2:
            if i + HEADER_LEN_V2 <= n:
                flags = buf[i + INCOMPAT_AT_V2]
                if flags:
                    if plain:
                        return None
                    if flags & _UNDEFINED_FLAGS:  # an incompatibility flag nobody defines: not a frame
                        skipped += 1
                        i += 1
                        continue
                    plen = buf[i + LEN_AT]
                    end = i + HEADER_LEN_V2 + CRC_LEN + SIGNATURE_LEN + plen
                elif plain and buf[i + COMPAT_AT_V2]:
                    return None
                else:
                    plen = buf[i + LEN_AT]
                    end = i + HEADER_LEN_V2 + CRC_LEN + plen
                msgid = buf[i + MSGID_AT_V2] | buf[i + MSGID_AT_V2 + 1] << 8 | buf[i + MSGID_AT_V2 + 2] << 16
            else:
                end = n + 1  # cut inside the header
        elif stx == STX_V1:
            if plain:
                return None
            if i + HEADER_LEN_V1 <= n:
                plen = buf[i + LEN_AT]
                end = i + HEADER_LEN_V1 + CRC_LEN + plen
                msgid = buf[i + MSGID_AT_V1]
            else:
                end = n + 1
        else:
            if plain:
                return None
            j2, j1 = buf.find(b"\xfd", i), buf.find(b"\xfe", i)
            j = min(j2, j1) if j2 >= 0 and j1 >= 0 else max(j2, j1)
            if j < 0:
                j = n
            skipped += j - i
            i = j
            continue
        if end > n:  # an unfinished frame
            if plain:
                return None
            if tail_stops:
                break
            skipped += 1
            i += 1
            continue
        if hot is not None:  # taken before `known`'s checks: its CRC is the caller's
            w = hot.get(msgid)
            if w is not None and plen <= w and (plain or stx == STX_V2 and not buf[i + INCOMPAT_AT_V2]
                                                and not buf[i + COMPAT_AT_V2]):
                if hot_starts is None:
                    append((i, end, msgid))
                else:
                    hot_starts[msgid].append(i)
                i = end
                continue
        if known is not None:
            info = known.get(msgid)
            if info is None:
                if not unknown_whole:
                    skipped += 1
                    i += 1
                    continue
            elif crc is not None:
                body = i + (HEADER_LEN_V2 if stx == STX_V2 else HEADER_LEN_V1) + plen
                if crc(buf[i + 1:body] + _BYTES[info.crc_extra]) != buf[body] | buf[body + 1] << 8:
                    bad += 1
                    skipped += 1
                    i += 1
                    continue
            if route:
                target = info.target_offset if info is not None else -1
                if stx == STX_V2:
                    target = buf[i + HEADER_LEN_V2 + target] if 0 <= target < plen else 0
                    append((buf[i + SYSID_AT_V2], target, buf[i:end]))
                else:
                    target = buf[i + HEADER_LEN_V1 + target] if 0 <= target < plen else 0
                    append((buf[i + SYSID_AT_V1], target, buf[i:end]))
                i = end
                continue
        append((i, end, msgid if hot is None else -1))
        i = end
    return out, i, skipped, bad


# -- the bridge's splitter -------------------------------------------------------------------------------------

FRAME_FAULTS = ("bad_crc", "garbage_bytes")
"""What a `FrameSplitter` throws away: candidate frames of a known message whose CRC is wrong (their sysid cannot
be trusted), and bytes that start no frame (skipped to the next magic byte; an unfinished frame at a datagram's
end).  A `Counts` holding these reasons (and maybe more) is the splitter's `counts`."""
MAX_PENDING_BYTES = 300
"""A stream's unfinished frame kept between samples (a MAVLink 2 frame is at most 280 bytes)."""


class FrameSplitter:
    """Whole MAVLink 1 and 2 frames (signed or not) out of datagrams or a byte stream, unchanged.

    `split(data)` -> [(sysid, target_system, frame bytes)]: target 0 for a broadcast or a message without a
    target, and for a target field cut off by MAVLink 2's payload truncation (it was zero).  A frame of a message
    the dialect knows has its CRC checked (a bad one is counted and skipped a byte at a time, as pymavlink
    resynchronises); one of an unknown message is passed on unchecked, as a router does.  `stream=True` keeps an
    unfinished frame for the next call (Zenoh samples may end inside one), `False` counts it as garbage (a UDP
    datagram holds whole frames)."""

    def __init__(self, table: dict[int, MessageInfo], crc, counts: Counts, *, stream: bool) -> None:
        self._table = table
        self._crc = crc
        self.counts = counts
        self._stream = stream
        self._pending = b""

    def split(self, data: bytes) -> list[tuple[int, int, bytes]]:
        buf = self._pending + data if self._pending else data
        self._pending = b""
        out, stop, garbage, bad_crc = split_frames(buf, known=self._table, crc=self._crc, tail_stops=True, route=True)
        if bad_crc:
            self.counts.add("bad_crc", bad_crc)
        if stop < len(buf):
            rest = buf[stop:]
            if self._stream and len(rest) <= MAX_PENDING_BYTES:
                self._pending = rest
            else:
                garbage += len(rest)
        if garbage:
            self.counts.add("garbage_bytes", garbage)
        return out


__all__ = ["CRC_LEN", "FRAME_FAULTS", "HEADER_LEN_V1", "HEADER_LEN_V2", "IFLAG_SIGNED", "MAX_FRAME_LEN",
           "MAX_PENDING_BYTES", "SIGNATURE_LEN", "STX_V1", "STX_V2", "FrameSplitter", "MessageInfo",
           "crc_function", "dialect_table", "frame_is_signed", "frame_msg_id", "frame_size_at", "split_frames"]
