"""link/framing.py, the one MAVLink frame splitter, against pymavlink's own parser of the same bytes.

Random valid frames of every kind of message of the dialect (random field values, many zeros so MAVLink 2
truncates payloads), MAVLink 1 and 2, signed and unsigned, frames of unknown message ids, interleaved with
garbage (bytes that hold no STX, which pymavlink drops a byte at a time as "Bad prefix"), frames with a bad CRC
or an undefined incompatibility flag (pymavlink drops them whole: their inner bytes hold no STX, so the splitter's
byte-at-a-time resynchronisation finds nothing in them either), a cut frame at the end.  The bridge's
`FrameSplitter` gives exactly pymavlink's messages (sender, target_system, frame bytes) and counts every other byte,
on one datagram and on the same bytes cut anywhere into a stream's samples; the ground station's walk
(`gcs.link._hot_frames`) finds pymavlink's frame boundaries in a datagram of whole unsigned frames and refuses
any other datagram; the batch decoder's walk takes every frame of a known message whole.
"""
from __future__ import annotations

import random

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.link import HOT_MESSAGES, _hot_frames
from link.batch_codec import LAYOUTS
from link.counts import Counts
from link.framing import (FRAME_FAULTS, MAX_FRAME_LEN, FrameSplitter, crc_function, dialect_table, frame_msg_id,
                          frame_size_at, split_frames)

PROPS = settings(max_examples=150, derandomize=True, deadline=None, suppress_health_check=list(HealthCheck))
pytestmark = pytest.mark.timeout(120)

TABLE = dialect_table()
CRC = crc_function()
CLASSES = [mavlink.mavlink_map[k] for k in sorted(mavlink.mavlink_map)]
STX = (0xFD, 0xFE)
KEY = bytes(range(32))
_INT_RANGE = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
              "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1), "uint64_t": (0, 2**64 - 1),
              "int64_t": (-2**63, 2**63 - 1)}


def _value(rng: random.Random, ftype: str, n: int):
    if ftype == "char":
        return bytes(rng.choice((0, rng.randrange(256))) for _ in range(n or 1))
    if ftype in ("float", "double"):
        scalar = lambda: 0.0 if rng.random() < 0.4 else rng.uniform(-1e4, 1e4)  # noqa: E731
    else:
        lo, hi = _INT_RANGE[ftype]
        scalar = lambda: 0 if rng.random() < 0.4 else rng.randint(lo, hi)  # noqa: E731
    return [scalar() for _ in range(n)] if n else scalar()


def _message(rng: random.Random, cls):
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    return cls(*(_value(rng, t, lengths[f]) for f, t in zip(cls.fieldnames, cls.fieldtypes)))


def _frame(rng: random.Random, kind: str) -> bytes:
    """A valid frame packed by pymavlink: kind v2, signed, v1 (a message id below 256) or unknown (an id no dialect
    has, with a random payload and CRC)."""
    if kind == "unknown":
        payload = rng.randbytes(rng.randint(1, 60))
        msgid = rng.randint(0xF0000, 0xFFFFFF)
        return bytes([0xFD, len(payload), 0, 0, rng.randrange(256), rng.randrange(1, 256), rng.randrange(256),
                      msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16]) + payload + rng.randbytes(2)
    mav = mavlink.MAVLink(None, srcSystem=rng.randrange(256), srcComponent=rng.randrange(256))
    mav.seq = rng.randrange(256)
    if kind == "signed":
        mav.signing.secret_key = KEY
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = rng.randint(1, 2**40)
        mav.signing.link_id = rng.randrange(256)
    classes = [c for c in CLASSES if c.id < 256] if kind == "v1" else CLASSES
    msg = _message(rng, rng.choice(classes))
    return bytes(msg.pack(mav, force_mavlink1=kind == "v1"))


def _refused(rng: random.Random, kind: str) -> bytes:
    """A frame pymavlink drops whole and the splitter a byte at a time: a bad CRC, or (MAVLink 2) an incompat flag
    nobody defines; no STX inside past its first byte (nor a length byte that is one)."""
    while True:
        b = bytearray(_frame(rng, "v2" if kind == "bad_flags" else rng.choice(("v2", "v1"))))
        head = 10 if b[0] == 0xFD else 6
        if not any(x in STX for x in b[1:head]):
            break
    body = head + b[1]
    for k in range(head, body):
        if b[k] in STX:
            b[k] = rng.randrange(0, 253)
    if kind == "bad_flags":
        b[2] = rng.choice((0x02, 0x04, 0x80, 0xFC))
        while b[-1] in STX or b[-2] in STX:
            b[-rng.randint(1, 2)] = rng.randrange(0, 253)
        return bytes(b)
    good = CRC(bytes(b[1:body]) + bytes((TABLE[frame_msg_id(b)].crc_extra,)))
    while True:
        wrong = rng.randrange(65536)
        if wrong != good and wrong & 0xFF not in STX and wrong >> 8 not in STX:
            break
    b[body], b[body + 1] = wrong & 0xFF, wrong >> 8
    return bytes(b)


def _garbage(rng: random.Random) -> bytes:
    return bytes(rng.choice([x for x in range(256) if x not in STX]) for _ in range(rng.randint(1, 40)))


@st.composite
def _stream(draw, kinds=("v2", "v2", "signed", "v1", "unknown", "garbage", "bad_crc", "bad_flags")):
    """(pieces, cut): pieces are (kind, bytes); cut: a frame's first bytes at the end (b"" for none)."""
    rng = random.Random(draw(st.integers(0, 2**32)))
    pieces = []
    for kind in draw(st.lists(st.sampled_from(kinds), min_size=1, max_size=14)):
        if kind == "garbage":
            pieces.append((kind, _garbage(rng)))
        elif kind in ("bad_crc", "bad_flags"):
            pieces.append((kind, _refused(rng, kind)))
        else:
            pieces.append((kind, _frame(rng, kind)))
    cut = b""
    if draw(st.booleans()):
        whole = _frame(rng, rng.choice(("v2", "signed", "v1")))
        cut = whole[:draw(st.integers(1, len(whole) - 1))]
    return pieces, cut


def _pymavlink(buf: bytes) -> list[tuple[int, int, bytes]]:
    """(sysid, target_system or 0, frame) of every message pymavlink's robust parser finds (unknown ids
    included: a router passes them on), in order."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    out = []
    for m in parser.parse_buffer(buf) or []:
        if m.get_type() == "BAD_DATA":
            continue
        frame = bytes(m.get_msgbuf())
        unknown = isinstance(m, mavlink.MAVLink_unknown)  # its header is not decoded: sysid 5th byte (MAVLink 2)
        out.append((frame[5] if unknown else m.get_srcSystem(), getattr(m, "target_system", 0), frame))
    return out


def _splitter(stream: bool) -> FrameSplitter:
    return FrameSplitter(TABLE, CRC, Counts(FRAME_FAULTS), stream=stream)


@PROPS
@given(_stream())
def test_a_datagram_splits_into_pymavlinks_frames_and_every_other_byte_is_counted(case):
    pieces, cut = case
    buf = b"".join(p for _, p in pieces) + cut
    sp = _splitter(stream=False)
    got = sp.split(buf)
    want = _pymavlink(buf)
    assert got == want
    assert len(got) == sum(1 for k, _ in pieces if k in ("v2", "signed", "v1", "unknown"))
    assert sp.counts["bad_crc"] == sum(1 for k, _ in pieces if k == "bad_crc")
    assert sp.counts["garbage_bytes"] == len(buf) - sum(len(f) for _, _, f in got)


@PROPS
@given(_stream(), st.lists(st.integers(0, 4000), max_size=12))
def test_a_stream_cut_anywhere_gives_the_same_frames_and_keeps_its_unfinished_one(case, cuts):
    pieces, cut = case
    buf = b"".join(p for _, p in pieces) + cut
    edges = sorted({0, len(buf), *(c % (len(buf) + 1) for c in cuts)})
    sp = _splitter(stream=True)
    got = [f for a, b in zip(edges[:-1], edges[1:]) for f in sp.split(buf[a:b])]
    assert got == _pymavlink(buf) == _splitter(stream=False).split(buf[:len(buf) - len(cut)])
    assert sp.counts["garbage_bytes"] == len(buf) - len(cut) - sum(len(f) for _, _, f in got)
    assert sp._pending == cut    # the unfinished frame waits for the rest of it


_HOT_IDS = {LAYOUTS[name].msgid for name in HOT_MESSAGES}


@PROPS
@given(st.integers(0, 2**32), st.lists(st.sampled_from(["hot", "other"]), min_size=1, max_size=12),
       st.sampled_from(["", "v1", "signed", "garbage", "cut", "bad_flags"]))
def test_the_ground_stations_walk_finds_pymavlinks_boundaries_and_refuses_any_other_datagram(seed, kinds, spoil):
    rng = random.Random(seed)
    hot_classes = [mavlink.mavlink_map[i] for i in sorted(_HOT_IDS)]
    frames = []
    for kind in kinds:
        mav = mavlink.MAVLink(None, srcSystem=rng.randrange(256), srcComponent=rng.randrange(256))
        cls = rng.choice(hot_classes if kind == "hot" else CLASSES)
        frames.append(bytes(_message(rng, cls).pack(mav)))
    data = b"".join(frames)
    want, at = [], 0
    for m, f in zip(mavlink.MAVLink(None).parse_buffer(data), frames):
        assert bytes(m.get_msgbuf()) == f
        want.append((at, at + len(f), m.get_msgId() if m.get_msgId() in _HOT_IDS else -1))
        at += len(f)
    assert _hot_frames(data) == (want if any(m >= 0 for _, _, m in want) else None)
    if spoil:
        extra = {"v1": lambda: _frame(rng, "v1"), "signed": lambda: _frame(rng, "signed"),
                 "garbage": lambda: _garbage(rng), "cut": lambda: _frame(rng, "v2")[:-1],
                 "bad_flags": lambda: _refused(rng, "bad_flags")}[spoil]()
        at = rng.randint(0, len(frames))
        spoiled = b"".join(frames[:at]) + extra + b"".join(frames[at:]) if spoil != "cut" else data + extra
        assert _hot_frames(spoiled) is None


@PROPS
@given(_stream(kinds=("v2", "signed", "v1", "garbage", "bad_flags")))
def test_the_batch_decoders_walk_takes_every_known_frame_whole(case):
    """A cut frame is refused a byte at a time (as an unknown id is: their length is not trusted); no CRC is
    checked (the batch's and pymavlink's job)."""
    pieces, cut = case
    buf = b"".join(p for _, p in pieces)
    frames, stop, skipped, bad = split_frames(buf, known=mavlink.mavlink_map, unknown_whole=False)
    want, at = [], 0
    for kind, p in pieces:
        if kind in ("v2", "signed", "v1"):
            want.append((at, at + len(p), frame_msg_id(p)))
        at += len(p)
    assert frames == want and stop == len(buf) and bad == 0
    assert skipped == len(buf) - sum(b - a for a, b, _ in frames)
    if cut:
        frames, stop, skipped, _ = split_frames(buf + cut[:1], known=mavlink.mavlink_map, unknown_whole=False)
        assert frames == want and stop == len(buf) + 1 and skipped == len(buf) + 1 - sum(b - a for a, b, _ in want)


def test_header_facts():
    hb = _frame(random.Random(1), "signed")
    assert frame_size_at(hb, 0) == len(hb) and frame_size_at(b"\x00" + hb, 0) == 0 and frame_size_at(b"\xfd", 0) == 0
    assert MAX_FRAME_LEN == 280
    assert frame_msg_id(b"") == -1 and frame_msg_id(b"\xfd\x01") == -1
    # the plain walk of the ground station refuses a frame whose compat flags are set (pymavlink would keep them)
    f = bytearray(_frame(random.Random(2), "v2"))
    f[3] = 1
    assert split_frames(bytes(f), plain=True) is None and split_frames(bytes(f))[0] == [(0, len(f), frame_msg_id(f))]
    # an unknown id: a router's splitter passes it whole, the batch decoder's refuses its first byte
    u = _frame(random.Random(3), "unknown")
    assert split_frames(u, known=TABLE)[0] == [(0, len(u), frame_msg_id(u))]
    assert split_frames(u, known=TABLE, unknown_whole=False)[0] == [] or u.find(b"\xfd", 1) > 0
