"""MAVLink 2 message signing: key files, timestamps and the acceptance rules (docs/signing.md).

pymavlink computes the signatures of outgoing frames (`Signing.send` arms a ``MAVLink`` object's ``signing`` for
one message); the acceptance of incoming frames is ours, as the MAVLink signing specification (mavlink.io, guide
message_signing) and the C library's ``mavlink_signature_check`` put it, and not pymavlink's ``check_signature``,
which records a frame's timestamp in its stream *before* it checks the signature (a forged frame with a large
timestamp then makes every genuine frame of that stream "old").  Here, in this order:

1. an unsigned frame is accepted only if its message id is in ``unsigned_ok`` (ArduPilot's RADIO_STATUS and
   RADIO, sent by telemetry radios that cannot sign), or if ``allow_unsigned`` is set and its sysid has never sent
   a correctly signed frame (a mixed swarm); otherwise it is refused (`Verdict.UNSIGNED`);
2. the signature must match: the first 6 bytes of SHA-256(key + the frame up to the signature), which covers
   header, payload, CRC, link id and timestamp (`Verdict.BAD_SIGNATURE`);
3. the stream (sysid, compid, link id) is known: the timestamp must be strictly greater than the stream's last
   one (`Verdict.REPLAYED`); or it is new: its timestamp must not be more than one minute (6,000,000 units)
   behind the local timestamp (`Verdict.OUT_OF_WINDOW`), and the table must have room (`max_streams`,
   `Verdict.TOO_MANY_STREAMS`);
4. only then does the frame update its stream's timestamp and advance the local timestamp to it if larger.

So no frame that fails 1-3 changes any state: whatever its timestamp, a forged or replayed frame cannot make a
genuine frame be refused afterwards, and a flood of forged streams never grows the streams table (a stream is
created only by a correctly signed frame).  The spec bounds a new stream's timestamp only from below: a
correctly signed frame from the future is accepted (it can come only from a holder of the key) and moves the
local timestamp forward, as the C library does.

Timestamps: 48 bits, in 10 us units since 2015-01-01 00:00:00 GMT.  The local timestamp is the largest of: the
injected clock (`clock`, Unix seconds; None for none), the timestamp it was started from (the persisted one,
`resume_timestamp`), one more than the last frame signed, and the largest accepted incoming timestamp.

Keys: 32 bytes.  A key file holds 64 hex digits (the key itself) or anything else: a passphrase, hashed with
SHA-256 as MAVProxy's ``signing setup PASSPHRASE`` does, so the same passphrase gives the same key on both.  An
all-zero key means "signing off" (ArduPilot's convention, and SETUP_SIGNING's).

No sockets and no clock reads here (the clock is injected).  The state files (`load_state`, `save_state`) are
the only I/O besides reading a key file.
"""
from __future__ import annotations

import enum
import hashlib
import hmac
import json
import os
import string
from collections.abc import Callable, Iterable
from pathlib import Path

from link.counts import Counts
from link.framing import CRC_LEN, HEADER_LEN_V2, SIGNATURE_LEN, STX_V2 as MAVLINK2_MAGIC, frame_is_signed, frame_msg_id

KEY_LEN = 32
EPOCH_2015_UNIX_S = 1_420_070_400
"""2015-01-01 00:00:00 GMT as a Unix time."""
UNITS_PER_S = 100_000
"""Signing timestamps count 10 us units."""
TIMESTAMP_MAX = (1 << 48) - 1
NEW_STREAM_WINDOW = 60 * UNITS_PER_S
"""A new stream's first timestamp may be at most one minute behind the local timestamp."""
RESUME_MARGIN = 60 * UNITS_PER_S
"""A timestamp reloaded from storage is advanced by one minute (ArduPilot), past anything sent since the save."""
MSG_ID_RADIO_STATUS = 109
MSG_ID_RADIO = 166
MSG_ID_SETUP_SIGNING = 256
UNSIGNED_OK = frozenset({MSG_ID_RADIO_STATUS, MSG_ID_RADIO})
"""ArduPilot's accept list (GCS_Signing.cpp): what a telemetry radio injects, unsigned."""
OFF_KEY = bytes(KEY_LEN)


class SigningError(Exception):
    """A key or state file cannot be used (one line for users)."""


def timestamp_at(t_unix_s: float) -> int:
    """The signing timestamp of a Unix time (0 before 2015, saturated at 48 bits)."""
    ts = int((t_unix_s - EPOCH_2015_UNIX_S) * UNITS_PER_S)
    return min(max(ts, 0), TIMESTAMP_MAX)


def resume_timestamp(saved: int, clean: bool = False) -> int:
    """The timestamp to start from after a restart: the saved one + one minute (ArduPilot: frames may have been
    signed after the last periodic save), or + 1 if it was saved at a clean exit (nothing was signed after it, and
    restarts in a row then do not push the timestamp minutes ahead of the clock)."""
    return min(int(saved) + (1 if clean else RESUME_MARGIN), TIMESTAMP_MAX)


def key_from_text(text: str) -> bytes:
    """64 hex digits -> those 32 bytes; anything else -> SHA-256 of the text (MAVProxy's passphrase)."""
    t = text.strip()
    if not t:
        raise SigningError("an empty key or passphrase")
    if len(t) == 2 * KEY_LEN and all(c in string.hexdigits for c in t):
        return bytes.fromhex(t)
    return hashlib.sha256(t.encode("utf-8")).digest()


def load_key(path: str | os.PathLike) -> bytes:
    """Read a key file (see `key_from_text`); a clear one-line SigningError if it cannot be used."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise SigningError(f"cannot read signing key file {path}: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise SigningError(f"signing key file {path} is not text (64 hex digits or a passphrase)") from None
    if not text.strip():
        raise SigningError(f"signing key file {path} is empty (64 hex digits or a passphrase)")
    return key_from_text(text)


def key_file_warning(path: str | os.PathLike) -> str | None:
    """One line if a key file can be read by others than its owner (as ssh warns), else None."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None
    if mode & 0o077:
        return f"signing key file {path} can be read by others (mode {mode & 0o777:o}): chmod 600 it"
    return None


def key_id(key: bytes) -> str:
    """A short public name of a key (first 8 hex digits of SHA-256 of it): shown, never the key itself."""
    return hashlib.sha256(key).hexdigest()[:8]


class Verdict(enum.Enum):
    """What the acceptance rules make of one received frame (`Signing.check`); `SigningCounters` counts each."""

    ACCEPTED = "accepted"
    """signed with our key, newer than its stream's last timestamp"""
    UNSIGNED_OK = "unsigned_ok"
    """unsigned, and allowed (the accept list, or a mixed swarm's unsigned vehicle)"""
    UNSIGNED = "unsigned"
    """unsigned, from a sender that must sign"""
    BAD_SIGNATURE = "bad_signature"
    """signed, but not with our key (or altered on the way)"""
    REPLAYED = "replayed"
    """not newer than its stream's last timestamp: old, or a replay"""
    OUT_OF_WINDOW = "out_of_window"
    """a new stream more than one minute behind the local timestamp"""
    TOO_MANY_STREAMS = "too_many_streams"
    """a correctly signed new stream beyond the streams table's bound"""

    @property
    def ok(self) -> bool:
        return self in (Verdict.ACCEPTED, Verdict.UNSIGNED_OK)


REJECTIONS = tuple(v for v in Verdict if not v.ok)
_REJECTION_NAMES = tuple(v.value for v in REJECTIONS)


class SigningCounters(Counts):
    """Received frames by verdict (`Verdict` values: `c["accepted"]`): the two accepted kinds, then each reason
    for a refusal."""

    __slots__ = ()

    def __init__(self) -> None:
        super().__init__(v.value for v in Verdict)

    @property
    def rejected(self) -> int:
        return self.sum(_REJECTION_NAMES)

    def rejected_by_reason(self) -> dict[str, int]:
        return {r: self[r] for r in _REJECTION_NAMES}

    def summary(self) -> str:
        """'unsigned 3, bad_signature 2' (the non-zero rejections), or 'none'."""
        parts = [f"{k} {n}" for k, n in self.rejected_by_reason().items() if n]
        return ", ".join(parts) or "none"


class Signing:
    """One MAVLink system's signing: its key, its local timestamp, the streams it has accepted, its counters.

    `check(frame)` applies the acceptance rules (module docstring) to one whole frame and counts the verdict;
    `send(mav, msg)` packs ``msg`` with the pymavlink ``MAVLink`` object ``mav``, signed when signing is on.
    """

    def __init__(self, key: bytes = OFF_KEY, *, timestamp: int = 0, link_id: int = 0,
                 clock: Callable[[], float] | None = None, unsigned_ok: Iterable[int] = UNSIGNED_OK,
                 allow_unsigned: bool = False, max_streams: int = 1024) -> None:
        if not 0 <= link_id <= 255:
            raise SigningError(f"link id must be 0..255, got {link_id}")
        if max_streams < 1:
            raise SigningError("max_streams must be >= 1")
        self.link_id = link_id
        self.clock = clock
        self.unsigned_ok = frozenset(unsigned_ok)
        self.allow_unsigned = allow_unsigned
        self.max_streams = max_streams
        self.counters = SigningCounters()
        self.streams: dict[tuple[int, int, int], int] = {}
        """(sysid, compid, link id) -> the last accepted timestamp of that stream."""
        self.signed_sysids: set[int] = set()
        self.unsigned_sysids: set[int] = set()
        """Sysids accepted unsigned under allow_unsigned (bounded: at most 256)."""
        self._key = OFF_KEY
        self._timestamp = 0
        self.set_key(key, timestamp)

    # ---- key and time ------------------------------------------------------------------------------
    @property
    def key(self) -> bytes:
        return self._key

    @property
    def active(self) -> bool:
        """Signing is on (the key is not all zero)."""
        return self._key != OFF_KEY

    def set_key(self, key: bytes, timestamp: int = 0) -> None:
        """A new key (all zero: signing off) and the timestamp to continue from (never moves it back).  The
        streams of the old key are forgotten: frames signed with it no longer verify anyway."""
        key = bytes(key)
        if len(key) != KEY_LEN:
            raise SigningError(f"a signing key has {KEY_LEN} bytes, got {len(key)}")
        self._key = key
        self.streams.clear()
        self.signed_sysids.clear()
        self._timestamp = min(max(self._timestamp, int(timestamp)), TIMESTAMP_MAX)

    @property
    def timestamp(self) -> int:
        """The local timestamp now (the clock's, if it is ahead)."""
        if self.clock is not None:
            t = timestamp_at(self.clock())
            if t > self._timestamp:
                self._timestamp = t
        return self._timestamp

    # ---- receiving ---------------------------------------------------------------------------------
    def check(self, frame: bytes | bytearray, msg_id: int | None = None) -> Verdict:
        """The verdict on one whole frame (counted).  With signing off every frame is accepted."""
        v = self._verdict(frame, msg_id)
        self.counters.add(v.value)
        return v

    def _verdict(self, frame: bytes | bytearray, msg_id: int | None) -> Verdict:
        if not self.active:
            return Verdict.ACCEPTED
        signed = frame_is_signed(frame)
        n = len(frame)
        if signed and n < HEADER_LEN_V2 + CRC_LEN + SIGNATURE_LEN:  # flagged signed, too short to hold a signature
            return Verdict.BAD_SIGNATURE
        if not signed:
            if (frame_msg_id(frame) if msg_id is None else msg_id) in self.unsigned_ok:
                return Verdict.UNSIGNED_OK
            sysid = frame[5] if n > 5 and frame[0] == MAVLINK2_MAGIC else (frame[3] if n > 3 else -1)
            if self.allow_unsigned and sysid not in self.signed_sysids and (
                    sysid in self.unsigned_sysids or len(self.unsigned_sysids) < 256):
                self.unsigned_sysids.add(sysid)
                return Verdict.UNSIGNED_OK
            return Verdict.UNSIGNED
        expected = hashlib.sha256(self._key + bytes(frame[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(frame[-6:])):
            return Verdict.BAD_SIGNATURE
        link_id = frame[-13]
        ts = int.from_bytes(frame[-12:-6], "little")
        stream = (frame[5], frame[6], link_id)
        last = self.streams.get(stream)
        if last is not None:
            if ts <= last:
                return Verdict.REPLAYED
        else:
            if ts + NEW_STREAM_WINDOW < self.timestamp:
                return Verdict.OUT_OF_WINDOW
            if len(self.streams) >= self.max_streams:
                return Verdict.TOO_MANY_STREAMS
        self.streams[stream] = ts
        self.signed_sysids.add(frame[5])
        self.unsigned_sysids.discard(frame[5])
        if ts > self._timestamp:
            self._timestamp = ts
        return Verdict.ACCEPTED

    # ---- sending -----------------------------------------------------------------------------------
    def send(self, mav, msg) -> None:
        """``mav.send(msg)`` (a pymavlink MAVLink object), signed with this key and timestamp when signing is on:
        pymavlink computes the signature and advances the timestamp by one."""
        self._signed(mav, mav.send, msg)

    def pack(self, mav, msg) -> bytes:
        """``msg.pack(mav)`` (no sequence number advanced, as pymavlink's pack), signed when signing is on."""
        return self._signed(mav, msg.pack, mav)

    def _signed(self, mav, fn, arg):
        s = mav.signing
        if not self.active:
            s.sign_outgoing = False
            return fn(arg)
        s.secret_key = self._key
        s.link_id = self.link_id
        s.sign_outgoing = True
        s.timestamp = self.timestamp
        try:
            return fn(arg)
        finally:
            self._timestamp = max(self._timestamp, s.timestamp)


# ---- persisted timestamps (and keys set over SETUP_SIGNING) -----------------------------------------------
def default_state_path(key_path: str | os.PathLike) -> Path:
    """The state file next to a key file: KEYFILE.state.json."""
    p = Path(key_path)
    return p.with_name(p.name + ".state.json")


def load_state(path: str | os.PathLike) -> dict[int, dict]:
    """sysid -> {"timestamp": int, "clean": bool (saved at exit), "key": bytes (only if SETUP_SIGNING set one)};
    {} if the file is missing.
    A file that exists but cannot be used is a one-line SigningError."""
    p = Path(path)
    try:
        raw = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        return {}
    except OSError as exc:
        raise SigningError(f"cannot read signing state file {p}: {exc.strerror or exc}") from None
    try:
        doc = json.loads(raw)
        out: dict[int, dict] = {}
        for sysid, entry in doc["vehicles"].items():
            e = {"timestamp": min(max(int(entry["timestamp"]), 0), TIMESTAMP_MAX),
                 "clean": entry.get("clean") is True}
            if entry.get("key") is not None:
                e["key"] = bytes.fromhex(entry["key"])
                if len(e["key"]) != KEY_LEN:
                    raise ValueError("a key of the wrong length")
            out[int(sysid)] = e
        return out
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise SigningError(f"signing state file {p} is malformed ({exc}); delete it to start afresh") from None


def save_state(path: str | os.PathLike, entries: dict[int, dict]) -> None:
    """Merge these sysids' entries into the state file, atomically (a temporary file renamed over it), under an
    exclusive lock so that the processes of one sharded swarm can share the file.  Mode 0600: it may hold keys."""
    import fcntl

    p = Path(path)
    with open(p.with_name(p.name + ".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            current = load_state(p)
        except SigningError:
            current = {}
        current.update(entries)
        doc = {"vehicles": {str(s): {"timestamp": e["timestamp"], "clean": bool(e.get("clean")),
                                     **({"key": e["key"].hex()} if e.get("key") is not None else {})}
                            for s, e in sorted(current.items())}}
        tmp = p.with_name(p.name + f".tmp{os.getpid()}")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(doc, f, indent=1)
            f.write("\n")
        os.replace(tmp, p)
