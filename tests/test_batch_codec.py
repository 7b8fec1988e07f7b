"""link.batch_codec against pymavlink 2.4.50, both ways, as properties (hypothesis, derandomized: the same
examples every run) over random field values: extremes, zeros that truncate the payload, NaN bit patterns.

Encode: the batch frames equal, byte for byte, what pymavlink's ``MAVLink.send`` writes for the same sender
(sysid, compid, sequence number, over several rounds).  Decode: the batch-decoded fields of pymavlink-encoded
frames equal pymavlink's own parse of them, bit for bit.  A mixed buffer (hot frames, other messages, signed and
MAVLink 1 frames, a bad CRC, garbage) yields exactly the good hot frames, and hands back every other byte in
order."""
from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from link.batch_codec import DECODED, ENCODED, LAYOUTS, FleetEncoder, crc_rows, crc_rows_numpy, decode_buffer

PROPS = settings(max_examples=200, derandomize=True, deadline=None, suppress_health_check=list(HealthCheck))
pytestmark = pytest.mark.timeout(120)


class _Sink:
    __slots__ = ("frames",)

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, data) -> None:
        self.frames.append(bytes(data))


def _float_value() -> st.SearchStrategy[float]:
    """float32 values as pymavlink's callers hold them (Python floats): any bit pattern (NaNs with payloads,
    infinities, subnormals), zero often (it truncates), or an ordinary number."""
    bits = st.integers(0, 2**32 - 1).map(lambda b: float(np.array([b], dtype="<u4").view("<f4")[0]))
    return st.one_of(st.just(0.0), bits, st.floats(width=32, allow_nan=False))


def _field_value(base: np.dtype) -> st.SearchStrategy:
    if base.kind == "f":
        return _float_value()
    info = np.iinfo(base)
    return st.one_of(st.just(0), st.sampled_from([int(info.min), int(info.max)]), st.integers(int(info.min),
                                                                                              int(info.max)))


def _records(name: str, n: int) -> st.SearchStrategy[list[dict]]:
    """n records of message `name`: {field: value or list of values}."""
    layout = LAYOUTS[name]
    parts = {}
    for f in layout.fields:
        ftype = layout.dtype.fields[f][0]
        v = _field_value(ftype.base)
        parts[f] = st.lists(v, min_size=ftype.shape[0], max_size=ftype.shape[0]) if ftype.shape else v
    return st.lists(st.fixed_dictionaries(parts), min_size=n, max_size=n)


@st.composite
def _fleet(draw, names):
    """Senders (sysid, compid, first seq) and, for each of a few rounds, a message name and its records."""
    n = draw(st.integers(1, 6))
    senders = draw(st.lists(st.tuples(st.integers(0, 255), st.integers(0, 255), st.integers(0, 255)),
                            min_size=n, max_size=n))
    rounds = draw(st.lists(st.sampled_from(names), min_size=1, max_size=3))
    return senders, [(name, draw(_records(name, n))) for name in rounds]


def _pymavlink_msg(name: str, record: dict):
    klass = mavlink.mavlink_map[LAYOUTS[name].msgid]
    return klass(**{f: record[f] for f in klass.fieldnames})


def _columns(name: str, records: list[dict]) -> dict[str, np.ndarray]:
    layout = LAYOUTS[name]
    return {f: np.array([r[f] for r in records], dtype=np.float64 if layout.dtype.fields[f][0].base.kind == "f"
                        else np.int64) for f in layout.fields}


def _bits(x) -> np.ndarray:
    """Float64 bit patterns (NaN payloads included) of a value, list or array."""
    return np.asarray(x, dtype=np.float64).view(np.uint64)


@PROPS
@given(_fleet(ENCODED))
def test_batch_encode_is_byte_identical_to_pymavlink(fleet):
    senders, rounds = fleet
    sinks = [_Sink() for _ in senders]
    mavs = []
    for (sysid, compid, seq), sink in zip(senders, sinks):
        mav = mavlink.MAVLink(sink, srcSystem=sysid, srcComponent=compid)
        mav.seq = seq
        mavs.append(mav)
    enc = FleetEncoder([s[0] for s in senders], [s[1] for s in senders])
    enc.seq[:] = [s[2] for s in senders]
    for name, records in rounds:
        frames = enc.encode(name, **_columns(name, records))
        for mav, record in zip(mavs, records):
            mav.send(_pymavlink_msg(name, record))
        assert frames.split() == [sink.frames[-1] for sink in sinks]
        assert frames.data == b"".join(sink.frames[-1] for sink in sinks)
    assert enc.seq.tolist() == [mav.seq for mav in mavs]


@PROPS
@given(_fleet(DECODED))
def test_batch_decode_equals_pymavlink_parse(fleet):
    senders, rounds = fleet
    sink = _Sink()
    for name, records in rounds:
        for (sysid, compid, seq), record in zip(senders, records):
            mav = mavlink.MAVLink(sink, srcSystem=sysid, srcComponent=compid)
            mav.seq = seq
            mav.send(_pymavlink_msg(name, record))
    buf = b"".join(sink.frames)
    parsed = mavlink.MAVLink(None).parse_buffer(buf)
    got = decode_buffer(buf)
    assert got.rest == b"" and got.bad_crc == 0
    assert got.count() == len(parsed) == sum(len(r) for _, r in rounds)
    cursor = {name: 0 for name in DECODED}
    offset = 0
    for frame, msg in zip(sink.frames, parsed):
        name = msg.get_type()
        rec = got.messages[name][cursor[name]]
        cursor[name] += 1
        hdr = msg.get_header()
        assert (int(rec["sysid"]), int(rec["compid"]), int(rec["seq"]), int(rec["offset"])) == (
            hdr.srcSystem, hdr.srcComponent, hdr.seq, offset)
        offset += len(frame)
        for f in LAYOUTS[name].fields:
            want = getattr(msg, f)
            if rec[f].dtype.base.kind == "f":
                assert _bits(rec[f]).tolist() == _bits(want).tolist(), f
            else:
                assert np.asarray(rec[f]).tolist() == want, f


_OTHERS = [lambda m: m.param_value_encode(b"ATC_RAT_RLL_P", 0.135, 9, 900, 12),
           lambda m: m.statustext_encode(6, b"\xfd\xfe hidden markers"),
           lambda m: m.command_ack_encode(400, 0),
           lambda m: m.set_position_target_local_ned_encode(5, 1, 1, 1, 0xFF8, 1.0, 2.0, -3.0, 0, 0, 0, 0, 0, 0, 0,
                                                            0)]


@st.composite
def _mixed(draw):
    """A buffer of pieces, each (bytes, decoded-here?)."""
    pieces = []
    for _ in range(draw(st.integers(1, 12))):
        kind = draw(st.sampled_from(["hot", "hot", "other", "signed", "v1", "bad_crc", "garbage"]))
        sysid = draw(st.integers(1, 255))
        sink = _Sink()
        mav = mavlink.MAVLink(sink, srcSystem=sysid, srcComponent=1)
        mav.seq = draw(st.integers(0, 255))
        if kind == "garbage":    # no frame markers: garbage that opens a frame is pymavlink's to resynchronise
            pieces.append((bytes(draw(st.lists(st.integers(0, 252), min_size=1, max_size=40))), False))
            continue
        if kind == "other":
            pieces.append((draw(st.sampled_from(_OTHERS))(mav).pack(mav), False))
            continue
        name = draw(st.sampled_from(DECODED))
        msg = _pymavlink_msg(name, draw(_records(name, 1))[0])
        if kind == "signed":
            mav.signing.secret_key = bytes(range(32))
            mav.signing.sign_outgoing = True
            mav.signing.timestamp = draw(st.integers(1, 2**40))
            mav.send(msg)
            pieces.append((sink.frames[-1], False))
        elif kind == "v1":
            pieces.append((msg.pack(mav, force_mavlink1=True), False))
        elif kind == "bad_crc":
            frame = bytearray(msg.pack(mav))
            frame[-draw(st.integers(1, 2))] ^= draw(st.integers(1, 255))
            pieces.append((bytes(frame), False))
        else:
            pieces.append((msg.pack(mav), True))
    return pieces


@PROPS
@given(_mixed())
def test_mixed_buffer_decodes_the_hot_frames_and_hands_back_the_rest(pieces):
    buf = b"".join(p for p, _ in pieces)
    got = decode_buffer(buf)
    assert got.rest == b"".join(p for p, mine in pieces if not mine)
    offsets, at = [], 0
    for p, mine in pieces:
        if mine:
            offsets.append(at)
        at += len(p)
    assert sorted(int(o) for a in got.messages.values() for o in a["offset"]) == offsets
    assert got.bad_crc == sum(1 for p, mine in pieces if not mine and p[0] == 0xFD and p[2] == 0
                              and p[7] in (LAYOUTS[n].msgid for n in DECODED))
    # pymavlink parses what is handed back: every other frame (signed and MAVLink 1 ones included) comes out
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    back = [m for m in parser.parse_buffer(got.rest) or [] if m.get_type() != "BAD_DATA"]
    assert len(back) == sum(1 for p, mine in pieces if not mine and p[0] in (0xFD, 0xFE)) - got.bad_crc


def test_a_truncated_payload_decodes_zero_extended():
    enc = FleetEncoder([1, 2], 1)
    zeros = {f: np.zeros(2) for f in LAYOUTS["LOCAL_POSITION_NED"].fields}
    zeros["time_boot_ms"] = np.array([0, 7])
    frames = enc.encode("LOCAL_POSITION_NED", **zeros)
    assert [f[1] for f in frames.split()] == [1, 1]       # payload length byte: one byte kept, as pymavlink
    got = decode_buffer(frames.data).messages["LOCAL_POSITION_NED"]
    assert got["time_boot_ms"].tolist() == [0, 7] and not got["x"].any()


def test_out_of_range_integers_are_refused_as_pymavlink_refuses_them():
    enc = FleetEncoder([1], 1)
    fields = {f: np.zeros(1, dtype=int) for f in LAYOUTS["HEARTBEAT"].fields}
    fields["type"] = np.array([256])
    with pytest.raises(ValueError, match="HEARTBEAT.type"):
        enc.encode("HEARTBEAT", **fields)
    with pytest.raises(struct.error):
        mavlink.MAVLink(_Sink()).heartbeat_encode(256, 0, 0, 0, 0).pack(mavlink.MAVLink(_Sink()))


@PROPS
@given(st.lists(st.binary(min_size=1, max_size=60), min_size=1, max_size=8), st.integers(0, 255))
def test_both_crc_paths_equal_pymavlinks_x25crc(rows, crc_extra):
    width = max(len(r) for r in rows)
    arr = np.array([list(r.ljust(width, b"\0")) for r in rows], dtype=np.uint8)
    lengths = np.array([len(r) for r in rows])
    want = [mavlink.x25crc(r + bytes((crc_extra,))).crc for r in rows]
    assert crc_rows(arr, lengths, crc_extra).tolist() == want
    assert crc_rows_numpy(arr, lengths, crc_extra).tolist() == want


def test_without_fastcrc_the_numpy_crc_gives_the_same_frames_and_decode(monkeypatch):
    import link.batch_codec as bc
    rng = np.random.default_rng(5)
    fields = {f: rng.integers(0, 3, size=(40,) + LAYOUTS["SERVO_OUTPUT_RAW"].dtype.fields[f][0].shape)
              for f in LAYOUTS["SERVO_OUTPUT_RAW"].fields}       # many zeros: many truncated lengths
    fast = FleetEncoder(np.arange(40), 1).encode("SERVO_OUTPUT_RAW", **fields)
    bad = bytearray(fast[3])
    bad[-1] ^= 0x5A
    buf = fast.data + bytes(bad) + b"\x01\x02"
    want = decode_buffer(buf)
    monkeypatch.setattr(bc, "_MCRF4XX", None)
    assert FleetEncoder(np.arange(40), 1).encode("SERVO_OUTPUT_RAW", **fields).data == fast.data
    got = decode_buffer(buf)
    assert got.rest == want.rest == bytes(bad) + b"\x01\x02" and got.bad_crc == want.bad_crc == 1
    assert got.messages["SERVO_OUTPUT_RAW"].tobytes() == want.messages["SERVO_OUTPUT_RAW"].tobytes()
    assert len(got.messages["SERVO_OUTPUT_RAW"]) == 40


def test_a_sysid_beyond_a_byte_is_refused():
    with pytest.raises(ValueError, match="sysid must be an integer 0..255"):
        FleetEncoder(np.array([1, 256]), 1)
