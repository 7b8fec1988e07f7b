"""A batch MAVLink 2 codec for the hot messages: whole fleets' telemetry encoded, and a ground station's receive
buffer decoded, in numpy array operations instead of one pymavlink call per frame.

No sockets, no clocks.  The message layouts (field order, types, CRC_EXTRA) are read from pymavlink's generated
dialect (``pymavlink.dialects.v20.ardupilotmega``, which includes common), so nothing here restates the
protocol's tables.  The frames are byte-identical to pymavlink 2.4.50's ``MAVLink_message._pack``: MAVLink 2
header (0xFD, incompat_flags 0, compat_flags 0), payload with trailing zero bytes truncated (at least one byte
kept), CRC-16/MCRF4XX over header[1:] + payload + CRC_EXTRA.  tests/test_batch_codec.py proves it both ways.

Encoding (`FleetEncoder`): N senders, each with its own sysid, compid and sequence number (the sequence
number advances once per frame a sender sends, over every message type, as pymavlink's ``MAVLink.seq`` does).
Fields are given by their pymavlink names as arrays of shape (N,) (or (N, k) for array fields), in MAVLink's own
units: the caller converts at its encode edge.  Out comes one `Frames`: the concatenated bytes and the offset
of each sender's frame.  Integer values outside their field's range are refused (ValueError), as pymavlink's
struct.pack refuses them; floats are rounded to float32 as struct.pack rounds them.

Decoding (`decode_buffer`): a byte buffer of concatenated frames.  Only unsigned MAVLink 2 frames of a hot
message (`DECODED`) whose CRC checks are decoded here, into one structured numpy array per message (the
payload fields, zero-extended as pymavlink extends a truncated payload, plus sysid, compid, seq and the frame's
offset in the buffer).  Everything else - signed frames, MAVLink 1, other or unknown messages, bad CRCs,
garbage - is "not mine": handed back, byte for byte and in order, in `Decoded.rest`, for pymavlink's parser,
which stays the parser for every other message.  A well-formed header of any other frame (MAVLink 1 or 2,
signed or not) is skipped whole, so no hot frame is ever read out of the middle of another frame's payload.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from link.framing import (COMPID_AT_V2, CRC_LEN, HEADER_LEN_V2 as HEADER_LEN, LEN_AT, MSGID_AT_V2, SEQ_AT_V2,
                          STX_V2, SYSID_AT_V2, split_frames)

ENCODED = ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "ATTITUDE", "SERVO_OUTPUT_RAW", "HEARTBEAT",
           "GLOBAL_POSITION_INT", "ATTITUDE_TARGET", "SYS_STATUS", "SET_ATTITUDE_TARGET")
DECODED = ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "SERVO_OUTPUT_RAW", "HEARTBEAT")

_STRUCT_TO_NUMPY = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4", "Q": "<u8", "q": "<i8",
                    "f": "<f4", "d": "<f8", "c": "S1"}


def _crc_table() -> np.ndarray:
    """CRC-16/MCRF4XX (MAVLink's X.25 CRC: reflected polynomial 0x8408, init 0xFFFF), one entry per byte."""
    table = np.zeros(256, dtype=np.uint16)
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1
        table[byte] = crc
    return table


_CRC_TABLE = _crc_table()
_MCRF4XX = getattr(mavlink, "mcrf4xx", None)


def crc_rows(rows: np.ndarray, lengths: np.ndarray, crc_extra: int) -> np.ndarray:
    """The MAVLink CRC of each row's first `lengths[i]` bytes followed by `crc_extra`: rows (M, W) uint8.
    pymavlink's own C CRC (``mcrf4xx``, from fastcrc) row by row where it is installed: faster than numpy's
    column loop at every fleet size measured (bench_codec); else the numpy table, column by column."""
    if _MCRF4XX is not None:
        return _crc_rows_c(rows, lengths, crc_extra)
    return crc_rows_numpy(rows, lengths, crc_extra)


def _crc_rows_c(rows: np.ndarray, lengths: np.ndarray, crc_extra: int) -> np.ndarray:
    width = rows.shape[1]
    data = np.ascontiguousarray(rows).tobytes()
    extra = bytes((crc_extra,))
    f = _MCRF4XX
    return np.array([f(data[a:a + n] + extra, 0xFFFF) for a, n in zip(range(0, len(data), width), lengths.tolist())],
                    dtype=np.uint16)


def crc_rows_numpy(rows: np.ndarray, lengths: np.ndarray, crc_extra: int) -> np.ndarray:
    """`crc_rows` in numpy alone (the fallback without fastcrc): a table step per column over all rows."""
    m, width = rows.shape
    crc = np.full(m, 0xFFFF, dtype=np.uint16)
    table = _CRC_TABLE
    shortest = int(lengths.min()) if m else 0
    for c in range(width):
        step = (crc >> 8) ^ table[(crc ^ rows[:, c]) & 0xFF]
        if c < shortest:
            crc = step
        else:
            crc = np.where(c < lengths, step, crc)
    return (crc >> 8) ^ table[(crc ^ crc_extra) & 0xFF]


@dataclass(frozen=True)
class Layout:
    """One message's wire layout, read from pymavlink's generated class."""
    name: str
    msgid: int
    crc_extra: int
    dtype: np.dtype          # the full (untruncated) payload, fields in wire order
    fields: tuple[str, ...]  # pymavlink's field names, in wire order

    @property
    def width(self) -> int:
        return self.dtype.itemsize

    @classmethod
    def of(cls, name: str) -> "Layout":
        klass = mavlink.mavlink_map[getattr(mavlink, f"MAVLINK_MSG_ID_{name}")]
        codes = [c for c in klass.native_format.decode() if c != "<"]
        # native_format lists one code per wire-ordered field (an array field's code once)
        if len(codes) != len(klass.ordered_fieldnames):
            raise ValueError(f"{name}: unexpected pymavlink layout {klass.native_format!r}")
        spec = []
        for fname, code, n in zip(klass.ordered_fieldnames, codes, klass.array_lengths):
            np_code = _STRUCT_TO_NUMPY[code]
            spec.append((fname, np_code, (n,)) if n else (fname, np_code))
        dtype = np.dtype(spec)
        if dtype.itemsize != klass.unpacker.size:
            raise ValueError(f"{name}: payload {dtype.itemsize} bytes, pymavlink says {klass.unpacker.size}")
        return cls(name, klass.id, klass.crc_extra, dtype, tuple(klass.ordered_fieldnames))


LAYOUTS: dict[str, Layout] = {name: Layout.of(name) for name in ENCODED}
_BY_MSGID: dict[int, Layout] = {LAYOUTS[name].msgid: LAYOUTS[name] for name in DECODED}
_WIDTH_BY_MSGID: dict[int, int] = {msgid: layout.width for msgid, layout in _BY_MSGID.items()}
_ANY_BY_MSGID: dict[int, Layout] = {layout.msgid: layout for layout in LAYOUTS.values()}
"""decode_at's layouts: any ENCODED message whose frames the caller found (decode_buffer finds DECODED's)."""


def _truncated_lengths(payload: np.ndarray) -> np.ndarray:
    """pymavlink's zero truncation: the payload up to its last non-zero byte, at least one byte."""
    nonzero = payload != 0
    width = payload.shape[1]
    last = width - np.argmax(nonzero[:, ::-1], axis=1)
    return np.where(nonzero.any(axis=1), last, 1)


@dataclass(frozen=True)
class Frames:
    """Concatenated frames; sender i's frame is ``data[offsets[i]:offsets[i + 1]]``."""
    data: bytes
    offsets: np.ndarray

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def __getitem__(self, i: int) -> bytes:
        return self.data[self.offsets[i]:self.offsets[i + 1]]

    def split(self) -> list[bytes]:
        o = self.offsets.tolist()
        d = self.data
        return [d[a:b] for a, b in zip(o[:-1], o[1:])]


def _payload(layout: Layout, n: int, fields: dict) -> np.ndarray:
    unknown = set(fields) - set(layout.fields)
    missing = set(layout.fields) - set(fields)
    if unknown or missing:
        raise ValueError(f"{layout.name}: unknown fields {sorted(unknown)}, missing fields {sorted(missing)}")
    rec = np.zeros(n, dtype=layout.dtype)
    for fname in layout.fields:
        value = np.asarray(fields[fname])
        ftype = layout.dtype.fields[fname][0]
        base = ftype.base
        if base.kind in "ui" and value.dtype.kind not in "ui" or base.kind in "ui" and value.size and (
                value.min() < np.iinfo(base).min or value.max() > np.iinfo(base).max):
            raise ValueError(f"{layout.name}.{fname}: integer values of {base} required")
        rec[fname] = value
    return rec.view(np.uint8).reshape(n, layout.width)


class FleetEncoder:
    """Encodes one message for N senders at once; holds each sender's sequence number (shared by every message
    type it encodes, as a pymavlink ``MAVLink`` object's ``seq`` is)."""

    def __init__(self, sysid, compid) -> None:
        ids = np.asarray(sysid).reshape(-1)
        comps = np.broadcast_to(np.asarray(compid), ids.shape)
        for what, v in (("sysid", ids), ("compid", comps)):
            if v.dtype.kind not in "ui" or v.size and (v.min() < 0 or v.max() > 255):
                raise ValueError(f"FleetEncoder: every {what} must be an integer 0..255")
        self.sysid = ids.astype(np.uint8)
        self.compid = comps.astype(np.uint8)
        self.seq = np.zeros(self.sysid.shape, dtype=np.uint8)

    def __len__(self) -> int:
        return len(self.sysid)

    def encode(self, name: str, **fields) -> Frames:
        """Every sender's frame of message `name` (fields by pymavlink name, arrays of shape (N,) or (N, k))."""
        layout = LAYOUTS[name]
        n = len(self.sysid)
        payload = _payload(layout, n, fields)
        frames = encode_frames(layout, payload, self.seq, self.sysid, self.compid)
        self.seq += np.uint8(1)     # wraps at 256, as pymavlink's (seq + 1) % 256
        return frames

    def encode_rows(self, name: str, rows, seq, **fields) -> Frames:
        """Message `name` for the senders `rows` only (indices, in the order wanted), with the sequence numbers
        `seq` (one per row) given by the caller, who keeps each sender's counter (a pymavlink ``MAVLink``'s
        ``seq``, shared with the frames it packs itself: one sequence, not two); ``self.seq`` is left as it is.
        Fields as `encode`'s, of shape (len(rows), ...)."""
        layout = LAYOUTS[name]
        rows = np.asarray(rows, dtype=np.int64)
        seq = np.asarray(seq)
        if seq.shape != rows.shape or seq.dtype.kind not in "ui" or seq.size and (seq.min() < 0 or seq.max() > 255):
            raise ValueError("FleetEncoder.encode_rows: one sequence number 0..255 per row")
        payload = _payload(layout, len(rows), fields)
        return encode_frames(layout, payload, seq.astype(np.uint8), self.sysid[rows], self.compid[rows])


def encode_frames(layout: Layout, payload: np.ndarray, seq: np.ndarray, sysid: np.ndarray,
                  compid: np.ndarray) -> Frames:
    """Frames of full payloads (N, width) uint8 with the given header bytes."""
    n, width = payload.shape
    plen = _truncated_lengths(payload) if n else np.zeros(0, dtype=np.int64)
    out = np.zeros((n, HEADER_LEN + width + CRC_LEN), dtype=np.uint8)
    out[:, 0] = STX_V2
    out[:, LEN_AT] = plen
    out[:, SEQ_AT_V2] = seq
    out[:, SYSID_AT_V2] = sysid
    out[:, COMPID_AT_V2] = compid
    out[:, MSGID_AT_V2] = layout.msgid & 0xFF
    out[:, MSGID_AT_V2 + 1] = (layout.msgid >> 8) & 0xFF
    out[:, MSGID_AT_V2 + 2] = layout.msgid >> 16
    out[:, HEADER_LEN:HEADER_LEN + width] = payload      # the bytes past plen are zeros
    crc = crc_rows(out[:, 1:HEADER_LEN + width], plen + (HEADER_LEN - 1), layout.crc_extra)
    rows = np.arange(n)
    out[rows, HEADER_LEN + plen] = crc & 0xFF
    out[rows, HEADER_LEN + plen + 1] = crc >> 8
    total = HEADER_LEN + plen + CRC_LEN
    keep = np.arange(out.shape[1])[None, :] < total[:, None]
    offsets = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(total, out=offsets[1:])
    return Frames(out[keep].tobytes(), offsets)


# ---- decoding ----------------------------------------------------------------------------------------------

_HEADER_FIELDS = [("sysid", "u1"), ("compid", "u1"), ("seq", "u1"), ("offset", "<i8")]


def decoded_dtype(layout: Layout) -> np.dtype:
    return np.dtype(_HEADER_FIELDS + [(f, layout.dtype.fields[f][0]) for f in layout.fields])


@dataclass
class Decoded:
    """The hot frames of a buffer, one structured array per message name (header fields sysid, compid, seq,
    offset, then the payload fields by pymavlink name, in buffer order), and every other byte in `rest`."""
    messages: dict[str, np.ndarray]
    rest: bytes
    bad_crc: int = 0

    def count(self) -> int:
        return sum(len(a) for a in self.messages.values())


def decode_buffer(buf: bytes) -> Decoded:
    """Decode the hot frames of `buf` (concatenated frames, possibly with other bytes); the rest is handed back."""
    starts: dict[int, list[int]] = {msgid: [] for msgid in _BY_MSGID}
    # a frame of an unknown message, or one cut at the end, is refused a byte at a time: its length is not trusted
    split_frames(buf, known=mavlink.mavlink_map, unknown_whole=False, hot=_WIDTH_BY_MSGID, hot_starts=starts)
    return decode_at(buf, starts)


def decode_at(buf: bytes, starts: dict[int, list[int]], *, rest: bool = True) -> Decoded:
    """Decode the hot frames that start at the given offsets of `buf` (by message id, each list ascending; the
    caller has checked each header: unsigned MAVLink 2, an ENCODED message's id, a payload no longer than its,
    the frame inside `buf`).  Frames whose CRC fails are counted in `bad_crc` and left in `rest` (with
    rest=False, `rest` is not computed: empty)."""
    arr = np.frombuffer(buf, dtype=np.uint8)
    messages: dict[str, np.ndarray] = {}
    bad = 0
    spans = []
    for msgid, lst in starts.items():
        layout = _ANY_BY_MSGID[msgid]
        rec, ends, n_bad = _decode_group(buf, arr, np.asarray(lst, dtype=np.int64), layout)
        messages[layout.name] = rec
        bad += n_bad
        if len(rec):
            spans.append((rec["offset"], ends))
    return Decoded(messages, _rest(buf, arr, spans) if rest else b"", bad)


def _frame_crcs(buf: bytes, rows: np.ndarray, starts: np.ndarray, frame_len: np.ndarray, crc_extra: int):
    """The CRC of each frame (header[1:] + payload + crc_extra); rows: the frames, zero past their CRC."""
    if _MCRF4XX is None:
        return crc_rows_numpy(rows[:, 1:], frame_len - 1, crc_extra)
    f = _MCRF4XX
    extra = bytes((crc_extra,))
    return np.array([f(extra, f(buf[s + 1:s + n], 0xFFFF)) for s, n in zip(starts.tolist(), frame_len.tolist())],
                    dtype=np.uint16)


def _decode_group(buf: bytes, arr: np.ndarray, starts: np.ndarray, layout: Layout):
    """The records of one message's candidate frames whose CRC checks, their frames' ends, how many failed."""
    width = layout.width
    if len(starts) == 0:
        return np.zeros(0, dtype=decoded_dtype(layout)), starts, 0
    plen = arr[starts + LEN_AT].astype(np.int64)
    cols = np.arange(HEADER_LEN + width + CRC_LEN)
    rows = arr[np.minimum(starts[:, None] + cols[None, :], len(arr) - 1)]
    frame_len = HEADER_LEN + plen
    rows[cols[None, :] >= (frame_len + CRC_LEN)[:, None]] = 0
    r = np.arange(len(starts))
    wire_crc = rows[r, frame_len].astype(np.uint16) | rows[r, frame_len + 1].astype(np.uint16) << 8
    ok = _frame_crcs(buf, rows, starts, frame_len, layout.crc_extra) == wire_crc
    good = rows[ok]
    payload = good[:, HEADER_LEN:HEADER_LEN + width]
    payload[cols[None, :width] >= plen[ok, None]] = 0          # the CRC bytes of a truncated payload
    fields = np.ascontiguousarray(payload).view(layout.dtype).reshape(-1)
    out = np.zeros(len(fields), dtype=decoded_dtype(layout))
    out["sysid"] = good[:, SYSID_AT_V2]
    out["compid"] = good[:, COMPID_AT_V2]
    out["seq"] = good[:, SEQ_AT_V2]
    out["offset"] = starts[ok]
    for f in layout.fields:
        out[f] = fields[f]
    return out, starts[ok] + frame_len[ok] + CRC_LEN, int((~ok).sum())


def _rest(buf: bytes, arr: np.ndarray, spans: list[tuple[np.ndarray, np.ndarray]]) -> bytes:
    """Every byte of `buf` outside the decoded frames (spans: their starts and ends), in order."""
    if not spans:
        return buf
    edges = np.zeros(len(buf) + 1, dtype=np.int8)
    for starts, ends in spans:
        edges[starts] += 1
        edges[ends] -= 1       # an end may be another frame's start: the frames never overlap, the sum stays 0/1
    inside = np.cumsum(edges[:-1], dtype=np.int8)
    return arr[inside == 0].tobytes()
