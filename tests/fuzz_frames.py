"""A seeded generator of hostile MAVLink datagrams (issue 11, section 2): random bytes, mutated valid frames
(bit flips, truncation, wrong CRC, wrong length byte), MAVLink 1/2 mixes, unknown message ids, zero-length
and huge datagrams, garbage between frames, and valid frames with hostile content (NaN, inf, huge numbers,
non-unit and zero quaternions, spoofed sysids and compids, bad type masks).

Hypothesis is too slow for 100,000 frames in a flight (its shrinking machinery costs milliseconds an example),
so the flight tests draw from this generator, seeded (`random.Random(seed)`: the same seed, the same
datagrams); tests/test_fuzz_gcs.py also runs the decoders under hypothesis for arbitrary bytes.

Each datagram comes with its kind (`KINDS`), so a test can say which kinds it sent and count them.
"""
from __future__ import annotations

import math
import os
import random
import struct
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

NAN, INF = math.nan, math.inf
HOSTILE_FLOATS = (NAN, INF, -INF, 3.0e38, -3.0e38, 1e-45, 0.0, -0.0, 1e9, -1e9)
KINDS = ("random", "empty", "huge", "bitflip", "truncated", "bad_crc", "bad_length", "v1_v2_mix", "unknown_id",
         "garbage_between", "hostile_values")


def _floaty(rng: random.Random, value: float) -> float:
    """A float field: often its valid value, else a hostile one."""
    return value if rng.random() < 0.3 else rng.choice(HOSTILE_FLOATS)


def _random_bytes(rng: random.Random, n: int) -> bytes:
    return rng.randbytes(n)


class FrameSource:
    """Valid frames of one side's vocabulary, packed by a pymavlink encoder with any sysid/compid."""

    def __init__(self, builders: list[Callable[[random.Random, mavlink.MAVLink], mavlink.MAVLink_message]]) -> None:
        self.builders = builders
        self.enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def frame(self, rng: random.Random, sysid: int, compid: int, *, v1: bool = False) -> bytes:
        self.enc.srcSystem, self.enc.srcComponent = sysid, compid
        self.enc.seq = rng.randrange(256)
        msg = rng.choice(self.builders)(rng, self.enc)
        return bytes(msg.pack(self.enc, force_mavlink1=v1))


def mutate(rng: random.Random, kind: str, valid: bytes, other: bytes) -> bytes:
    """One mutation of a valid frame (`other`: a second valid frame, for mixes)."""
    if kind == "bitflip":
        b = bytearray(valid)
        for _ in range(rng.randint(1, 8)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        return bytes(b)
    if kind == "truncated":
        return valid[: rng.randrange(1, len(valid))]
    if kind == "bad_crc":
        b = bytearray(valid)
        b[-rng.randint(1, 2)] ^= rng.randint(1, 255)
        return bytes(b)
    if kind == "bad_length":
        b = bytearray(valid)
        b[1] = (b[1] + rng.choice((-3, -1, 1, 2, 40, 200))) % 256
        return bytes(b)
    if kind == "garbage_between":
        junk = _random_bytes(rng, rng.randint(1, 40))
        return valid + junk + other
    raise ValueError(kind)


def unknown_id_frame(rng: random.Random) -> bytes:
    """A well-formed MAVLink 2 frame of a message id no dialect defines (its CRC cannot be checked)."""
    payload = _random_bytes(rng, rng.randint(1, 60))
    msgid = rng.randint(0xF0000, 0xFFFFFF)
    hdr = bytes([0xFD, len(payload), 0, 0, rng.randrange(256), rng.randrange(1, 256), rng.randrange(256),
                 msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16])
    return hdr + payload + struct.pack("<H", rng.getrandbits(16))


class HostileStream:
    """`next()` -> (kind, datagram): a seeded mix of every kind in `KINDS` (weights: each mutation about as
    often as the others, hostile-valued frames a quarter of all).  `valid` makes the frames mutations start
    from, `hostile` the valid frames with hostile content; `reject(datagram)` -> True redraws a datagram the
    test must not send (say, one that would decode as a genuine vehicle's HEARTBEAT), asked only of the kinds
    that carry valid frames by construction (`VALID_KINDS`: a mutation passes the CRC with odds of 1 in 65,536
    only, and the seeded run is the same every time)."""

    VALID_KINDS = ("v1_v2_mix", "garbage_between", "hostile_values")

    def __init__(self, seed: int, valid: Callable[[random.Random], bytes], hostile: Callable[[random.Random], bytes],
                 *, reject: Callable[[bytes], bool] | None = None, huge_bytes: int = 65_000) -> None:
        self.rng = random.Random(seed)
        self.valid, self.hostile, self.reject = valid, hostile, reject
        self.huge_bytes = huge_bytes
        self.kinds = ("random",) * 8 + ("empty",) + ("huge",) + ("bitflip",) * 8 + ("truncated",) * 8 + \
            ("bad_crc",) * 8 + ("bad_length",) * 8 + ("v1_v2_mix",) * 4 + ("unknown_id",) * 8 + \
            ("garbage_between",) * 8 + ("hostile_values",) * 23

    def next(self) -> tuple[str, bytes]:
        while True:
            kind, data = self._draw()
            if self.reject is None or kind not in self.VALID_KINDS or not self.reject(data):
                return kind, data

    def next_undecodable(self) -> tuple[str, bytes]:
        """A datagram of a kind that holds no valid frame by construction."""
        while True:
            kind, data = self._draw()
            if kind not in self.VALID_KINDS and kind not in ("bitflip", "bad_length"):
                return kind, data

    def _draw(self) -> tuple[str, bytes]:
        rng = self.rng
        kind = rng.choice(self.kinds)
        if kind == "random":
            return kind, _random_bytes(rng, rng.randint(1, 300))
        if kind == "empty":
            return kind, b""
        if kind == "huge":
            return kind, _random_bytes(rng, self.huge_bytes)
        if kind == "unknown_id":
            return kind, unknown_id_frame(rng)
        if kind == "hostile_values":
            return kind, self.hostile(rng)
        if kind == "v1_v2_mix":  # valid frames of both versions in one datagram
            return kind, self.valid(rng) + self.valid(rng)
        return kind, mutate(rng, kind, self.valid(rng), self.valid(rng))


def decodes_as(data: bytes) -> list[mavlink.MAVLink_message]:
    """What a plain pymavlink parser makes of a datagram (good frames only; short datagrams only)."""
    if len(data) > 600:
        raise ValueError("decodes_as is for frames, not for huge datagrams")
    p = mavlink.MAVLink(None)
    p.robust_parsing = True
    try:
        msgs = p.parse_buffer(data) or []
    except Exception:  # noqa: BLE001 - pymavlink raises on some garbage
        return []
    return [m for m in msgs if m.get_msgId() >= 0 and not isinstance(m, mavlink.MAVLink_unknown)]


def rss_bytes() -> int:
    """This process's resident set size (/proc/self/statm)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
