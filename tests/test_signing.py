"""link.signing: key files, timestamps and the acceptance rules of MAVLink 2 signing, as properties (hypothesis,
derandomized) and exact cases: the spec's rules, not pymavlink's receive path.  Then the vehicle's side without a
ground station: SETUP_SIGNING at the MAVLink endpoint, and swarm-sitl's persisted timestamps."""
from __future__ import annotations

import hashlib
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from link.signing import (EPOCH_2015_UNIX_S, NEW_STREAM_WINDOW, OFF_KEY, RESUME_MARGIN, Signing, SigningError,
                          Verdict, default_state_path, key_file_warning, key_from_text, load_key, load_state,
                          resume_timestamp, save_state, timestamp_at)
from link.transport import LastWrite

KEY = key_from_text("correct horse battery staple")
OTHER = key_from_text("another passphrase")
PROPS = settings(max_examples=60, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])


class Sender:
    """A pymavlink system signing with `key` through link.signing (or unsigned, key None)."""

    def __init__(self, key: bytes | None, timestamp: int, sysid: int = 1, compid: int = 1, link_id: int = 0):
        self.sink = LastWrite()
        self.mav = mavlink.MAVLink(self.sink, srcSystem=sysid, srcComponent=compid)
        self.signing = Signing(key if key is not None else OFF_KEY, timestamp=timestamp, link_id=link_id)

    def frame(self, msg=None) -> bytes:
        msg = msg if msg is not None else self.mav.command_long_encode(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)
        self.signing.send(self.mav, msg)
        return self.sink.buf


def forged_with_timestamp(genuine: bytes, ts: int, key: bytes = OTHER) -> bytes:
    """The genuine frame's header and payload with another timestamp, signed with another key."""
    body = bytearray(genuine[:-12]) + ts.to_bytes(6, "little")
    return bytes(body) + hashlib.sha256(key + bytes(body)).digest()[:6]


T0 = timestamp_at(1.75e9)


# ---- key files and timestamps ------------------------------------------------------------------------
def test_timestamp_units_and_epoch():
    assert timestamp_at(EPOCH_2015_UNIX_S) == 0
    assert timestamp_at(EPOCH_2015_UNIX_S + 1.0) == 100_000
    assert timestamp_at(EPOCH_2015_UNIX_S + 60.0) == NEW_STREAM_WINDOW == 6_000_000
    assert timestamp_at(0.0) == 0  # before 2015: saturated, never negative
    assert timestamp_at(1e12) == (1 << 48) - 1
    assert resume_timestamp(123) == 123 + RESUME_MARGIN == 123 + 6_000_000
    assert resume_timestamp(123, clean=True) == 124  # saved at exit: nothing was signed after it


def test_key_files(tmp_path):
    hexkey = bytes(range(32)).hex()
    (tmp_path / "hex").write_text(hexkey.upper() + "\n")
    assert load_key(tmp_path / "hex") == bytes(range(32))
    (tmp_path / "pass").write_text("  my passphrase\n")
    # MAVProxy's `signing setup PASSPHRASE`: SHA-256 of the passphrase is the key
    assert load_key(tmp_path / "pass") == hashlib.sha256(b"my passphrase").digest()
    (tmp_path / "63").write_text(hexkey[:-1])  # not 64 hex digits: a passphrase
    assert load_key(tmp_path / "63") == hashlib.sha256(hexkey[:-1].encode()).digest()
    (tmp_path / "empty").write_text(" \n")
    with pytest.raises(SigningError, match="is empty"):
        load_key(tmp_path / "empty")
    with pytest.raises(SigningError, match="cannot read signing key file"):
        load_key(tmp_path / "missing")
    (tmp_path / "bin").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(SigningError, match="not text"):
        load_key(tmp_path / "bin")
    (tmp_path / "hex").chmod(0o644)
    assert "chmod 600" in key_file_warning(tmp_path / "hex")
    (tmp_path / "hex").chmod(0o600)
    assert key_file_warning(tmp_path / "hex") is None


def test_state_file_round_trip_and_merge(tmp_path):
    path = default_state_path(tmp_path / "key.txt")
    assert path.name == "key.txt.state.json"
    assert load_state(path) == {}
    save_state(path, {1: {"timestamp": 100}, 2: {"timestamp": 200, "key": KEY}})
    save_state(path, {3: {"timestamp": 300, "clean": True}})  # another shard of the swarm: merged, not overwritten
    assert load_state(path) == {1: {"timestamp": 100, "clean": False}, 2: {"timestamp": 200, "clean": False,
                                                                           "key": KEY},
                                3: {"timestamp": 300, "clean": True}}
    assert os.stat(path).st_mode & 0o077 == 0
    path.write_text("{not json")
    with pytest.raises(SigningError, match="malformed"):
        load_state(path)


# ---- the acceptance rules ------------------------------------------------------------------------------
def test_genuine_then_replay_and_tampering():
    tx, rx = Sender(KEY, T0), Signing(KEY, timestamp=T0)
    f1, f2 = tx.frame(), tx.frame()
    assert rx.check(f1) is Verdict.ACCEPTED
    assert rx.check(f1) is Verdict.REPLAYED
    bad = bytearray(f2)
    bad[-1] ^= 0x10
    assert rx.check(bytes(bad)) is Verdict.BAD_SIGNATURE
    payload = bytearray(f2)
    payload[12] ^= 0x01  # inside the payload: the signature covers it
    assert rx.check(bytes(payload)) is Verdict.BAD_SIGNATURE
    assert rx.check(f2) is Verdict.ACCEPTED
    assert rx.check(Sender(None, 0).frame()) is Verdict.UNSIGNED
    assert rx.check(Sender(OTHER, T0 + 10).frame()) is Verdict.BAD_SIGNATURE
    c = rx.counters
    assert (c["accepted"], c["replayed"], c["bad_signature"], c["unsigned"]) == (2, 1, 3, 1)


def test_new_stream_window_is_one_minute_behind_the_local_timestamp():
    rx = Signing(KEY, timestamp=T0)
    at_edge = Sender(KEY, T0 - NEW_STREAM_WINDOW, sysid=2)
    assert rx.check(at_edge.frame()) is Verdict.ACCEPTED
    too_old = Sender(KEY, T0 - NEW_STREAM_WINDOW - 1, sysid=3)
    assert rx.check(too_old.frame()) is Verdict.OUT_OF_WINDOW
    # a known stream has no window: only strictly increasing
    assert rx.check(at_edge.frame()) is Verdict.ACCEPTED
    # the spec bounds a new stream only from below: a genuine frame from the future is taken, and moves the clock
    future = Sender(KEY, T0 + 10 * NEW_STREAM_WINDOW, sysid=4)
    assert rx.check(future.frame()) is Verdict.ACCEPTED
    assert rx.timestamp == T0 + 10 * NEW_STREAM_WINDOW


def test_streams_are_per_sysid_compid_link_id():
    rx = Signing(KEY, timestamp=T0)
    a = Sender(KEY, T0 + 1000, sysid=1, compid=1, link_id=0)
    b = Sender(KEY, T0 + 10, sysid=1, compid=1, link_id=1)  # another link of the same component: its own stream
    c = Sender(KEY, T0 + 10, sysid=1, compid=2)
    assert [rx.check(s.frame()) for s in (a, b, c)] == [Verdict.ACCEPTED] * 3
    assert len(rx.streams) == 3


def test_local_timestamp_follows_the_injected_clock_and_signed_frames_only():
    now = {"t": 1.75e9}
    rx = Signing(KEY, timestamp=0, clock=lambda: now["t"])
    assert rx.timestamp == timestamp_at(1.75e9)
    now["t"] += 2.0
    assert rx.timestamp == timestamp_at(1.75e9 + 2.0)
    before = rx.timestamp
    genuine = Sender(KEY, before).frame()
    for f in (forged_with_timestamp(genuine, before + 10**9), Sender(None, 0).frame()):
        assert not rx.check(f).ok
        assert rx.timestamp == before  # a rejected frame never moves the clock
    assert rx.check(Sender(KEY, before + 10**9, sysid=9).frame()) is Verdict.ACCEPTED
    assert rx.timestamp == before + 10**9 + 0  # the accepted frame's timestamp (pymavlink sent with it)


def test_signing_off_and_unsigned_exceptions():
    off = Signing(OFF_KEY)
    assert not off.active
    assert off.check(Sender(None, 0).frame()) is Verdict.ACCEPTED
    assert off.check(Sender(OTHER, T0).frame()) is Verdict.ACCEPTED  # signed frames pass a vehicle without a key
    s = Sender(None, 0)
    assert s.frame()[2] & 1 == 0  # nothing signed with the all-zero key
    rx = Signing(KEY, timestamp=T0)
    radio = s.frame(s.mav.radio_status_encode(200, 190, 100, 50, 40, 0, 0))
    assert rx.check(radio) is Verdict.UNSIGNED_OK
    assert rx.check(s.frame(s.mav.heartbeat_encode(6, 8, 0, 0, 4))) is Verdict.UNSIGNED


def test_allow_unsigned_never_for_a_sysid_that_signs():
    rx = Signing(KEY, timestamp=T0, allow_unsigned=True)
    assert rx.check(Sender(None, 0, sysid=5).frame()) is Verdict.UNSIGNED_OK  # a mixed swarm's unsigned vehicle
    assert rx.check(Sender(KEY, T0, sysid=6).frame()) is Verdict.ACCEPTED
    assert rx.check(Sender(None, 0, sysid=6).frame()) is Verdict.UNSIGNED  # impersonating a signed vehicle
    assert rx.unsigned_sysids == {5} and rx.signed_sysids == {6}


def test_set_key_forgets_the_old_streams():
    rx = Signing(KEY, timestamp=T0)
    old = Sender(KEY, T0 + 5)
    assert rx.check(old.frame()) is Verdict.ACCEPTED
    rx.set_key(OTHER, 0)
    assert rx.timestamp >= T0 + 5  # never back
    assert rx.check(old.frame()) is Verdict.BAD_SIGNATURE  # the old key's frames no longer verify
    assert not rx.streams


def test_pymavlink_receive_rule_differs_a_forged_frame_poisons_its_stream():
    """Why the rules are ours: pymavlink's check_signature records the timestamp before the signature check."""
    tx = Sender(KEY, T0)
    genuine1, genuine2 = tx.frame(), tx.frame()
    forged = forged_with_timestamp(genuine1, T0 + 10**9)
    pm = mavlink.MAVLink(None)
    pm.signing.secret_key = KEY
    pm.signing.timestamp = T0
    pm.robust_parsing = True
    assert pm.parse_buffer(genuine1)[0].get_type() == "COMMAND_LONG"
    assert pm.parse_buffer(forged)[0].get_type() == "BAD_DATA"
    assert pm.signing.stream_timestamps[(0, 1, 1)] == T0 + 10**9  # poisoned by a frame it rejected
    assert pm.parse_buffer(genuine2)[0].get_type() == "BAD_DATA"  # so the next genuine frame is refused
    ours = Signing(KEY, timestamp=T0)
    assert [ours.check(f) for f in (genuine1, forged, genuine2)] == [
        Verdict.ACCEPTED, Verdict.BAD_SIGNATURE, Verdict.ACCEPTED]


# ---- properties -----------------------------------------------------------------------------------------
ATTACKS = st.lists(st.tuples(st.sampled_from(["unsigned", "wrong_key", "bitflip", "replay", "future", "past",
                                              "forged_stream"]),
                             st.integers(0, 2**48 - 1), st.integers(0, 255)), max_size=40)


@PROPS
@given(plan=st.lists(st.tuples(st.integers(1, 5), ATTACKS), min_size=1, max_size=12),
       start=st.integers(0, 2**47), rx_start=st.integers(0, 2**47))
def test_no_attack_ever_refuses_a_genuine_frame(plan, start, rx_start):
    """Genuine frames interleaved with any unsigned, forged (wrong key, bit flip, any timestamp) or replayed
    frames: every genuine frame is accepted once, every attacking frame refused, and only genuine frames move
    the local timestamp or create streams."""
    rx = Signing(KEY, timestamp=rx_start)
    tx = Sender(KEY, max(start, rx_start))  # a genuine sender starts within the window (its own clock)
    sent: list[bytes] = []
    for n_genuine, attacks in plan:
        for _ in range(n_genuine):
            f = tx.frame()
            assert rx.check(f) is Verdict.ACCEPTED
            sent.append(f)
        for kind, ts, byte in attacks:
            last = sent[-1]
            if kind == "unsigned":
                f = Sender(None, 0).frame()
            elif kind == "wrong_key":
                f = forged_with_timestamp(last, ts)
            elif kind == "bitflip":
                b = bytearray(last)
                b[len(b) - 1 - byte % 6] ^= 1 << byte % 8
                f = bytes(b)
            elif kind == "replay":
                f = sent[byte % len(sent)]
            elif kind == "future":
                f = forged_with_timestamp(last, min(2**48 - 1, rx.timestamp + 1 + ts % 10**12))
            elif kind == "past":
                f = forged_with_timestamp(last, max(0, rx.timestamp - ts % 10**12))
            else:  # a forged new stream (another sysid/compid/link id)
                b = bytearray(last)
                b[5], b[6] = 1 + byte % 250, byte
                f = forged_with_timestamp(bytes(b), ts)
            streams, ts_before = dict(rx.streams), rx.timestamp
            assert not rx.check(f).ok
            assert rx.streams == streams and rx.timestamp == ts_before
    assert rx.counters["accepted"] == len(sent) and len(rx.streams) == 1


@PROPS
@given(stamps=st.lists(st.integers(0, 2**48 - 1), min_size=1, max_size=30))
def test_a_stream_accepts_exactly_the_strictly_increasing_timestamps(stamps):
    """Correctly signed frames of one stream with arbitrary timestamps: accepted iff greater than every accepted
    one before (the first within the new-stream window)."""
    local = 2**47
    rx = Signing(KEY, timestamp=local)
    tx = Sender(KEY, 0)
    best = None
    for ts in stamps:
        tx.signing._timestamp = ts
        v = rx.check(tx.frame())
        if best is None:
            want = Verdict.OUT_OF_WINDOW if ts + NEW_STREAM_WINDOW < local else Verdict.ACCEPTED
        else:
            want = Verdict.ACCEPTED if ts > best else Verdict.REPLAYED
        assert v is want
        if v is Verdict.ACCEPTED:
            best = ts


@pytest.mark.timeout(60)
def test_a_flood_of_forged_streams_does_not_grow_the_table():
    rx = Signing(KEY, timestamp=T0, max_streams=8)
    genuine = Sender(KEY, T0)
    assert rx.check(genuine.frame()) is Verdict.ACCEPTED
    base = bytearray(genuine.frame())
    for i in range(100_000):
        base[5], base[6], base[-13] = 1 + i % 250, (i // 250) % 256, (i // 64000) % 256
        assert rx.check(forged_with_timestamp(bytes(base), T0 + i)) is Verdict.BAD_SIGNATURE
    assert len(rx.streams) == 1 and rx.counters["bad_signature"] == 100_000
    assert rx.check(genuine.frame()) is Verdict.ACCEPTED
    # genuine streams are bounded too: past max_streams a new one is refused, the known ones keep flowing
    for sysid in range(2, 20):
        rx.check(Sender(KEY, T0, sysid=sysid).frame())
    assert len(rx.streams) == 8 and rx.counters["too_many_streams"] == 11
    assert rx.check(genuine.frame()) is Verdict.ACCEPTED


def test_sitl_persists_timestamps_every_30_s_on_a_key_change_and_reloads_them_plus_60_s(tmp_path):
    """agents.cli's SigningPersistence with an injected wall clock, and vehicle_signings at the next start."""
    import argparse
    from types import SimpleNamespace

    from agents.cli import SigningPersistence, vehicle_signings

    key_file = tmp_path / "swarm.key"
    key_file.write_text("passphrase\n")
    args = argparse.Namespace(signing_key=str(key_file), signing_state=None)
    signings, path, file_key = vehicle_signings(args, [1, 2], clock=lambda: 1.75e9)
    assert path == default_state_path(key_file) and file_key == key_from_text("passphrase")
    assert [s.timestamp for s in signings] == [timestamp_at(1.75e9)] * 2  # nothing saved yet: the clock
    eps = [SimpleNamespace(signing=s, signing_changed=False) for s in signings]
    swarm = SimpleNamespace(vehicles=[SimpleNamespace(sysid=i + 1, endpoint=ep) for i, ep in enumerate(eps)])
    wall = {"t": 0.0}
    p = SigningPersistence(path, swarm, file_key, clock=lambda: wall["t"])
    for t in (1.0, 15.0, 29.9):
        wall["t"] = t
        p.poll()
    assert p.saves == 0 and not path.exists()
    wall["t"] = 30.0
    p.poll()
    assert p.saves == 1 and load_state(path) == {1: {"timestamp": timestamp_at(1.75e9), "clean": False},
                                                 2: {"timestamp": timestamp_at(1.75e9), "clean": False}}
    eps[1].signing.set_key(OTHER, timestamp_at(1.75e9) + 500)  # as a SETUP_SIGNING does
    eps[1].signing_changed = True
    wall["t"] = 31.0
    p.poll()  # at once, not 30 s later
    assert p.saves == 2 and load_state(path)[2] == {"timestamp": timestamp_at(1.75e9) + 500, "clean": False,
                                                    "key": OTHER}
    assert not eps[1].signing_changed
    again, _, _ = vehicle_signings(args, [1, 2], clock=lambda: 1.0)  # a clock before 2015: the saved value rules
    assert [s.timestamp for s in again] == [timestamp_at(1.75e9) + RESUME_MARGIN,
                                            timestamp_at(1.75e9) + 500 + RESUME_MARGIN]
    assert again[0].key == file_key and again[1].key == OTHER  # the key SETUP_SIGNING set wins over the file's
    p.save(clean=True)  # at exit: the next start resumes + 1, so restarts in a row do not run minutes ahead
    third, _, _ = vehicle_signings(args, [1, 2], clock=lambda: 1.0)
    assert [s.timestamp for s in third] == [timestamp_at(1.75e9) + 1, timestamp_at(1.75e9) + 501]


def test_setup_signing_refused_while_armed_and_the_off_key():
    from agents.mavlink_endpoint import MavlinkEndpoint
    from link.transport import MemoryNetwork

    net = MemoryNetwork()
    ep = MavlinkEndpoint(net.endpoint(("veh", 1)), 1, gcs_address=("gcs", 2))
    gcs = net.endpoint(("gcs", 2))
    mav = mavlink.MAVLink(LastWrite(), 255, 190)
    armed = {"v": True}
    ep.is_armed = lambda: armed["v"]
    mav.send(mav.setup_signing_encode(1, 1, KEY, 123))
    gcs.send(mav.file.buf, ("veh", 1))
    ep.receive(0.0)
    assert not ep.signing.active  # armed: refused
    armed["v"] = False
    mav.send(mav.setup_signing_encode(2, 1, KEY, 123))  # another vehicle's
    gcs.send(mav.file.buf, ("veh", 1))
    ep.receive(0.0)
    assert not ep.signing.active and ep.counters.not_for_us == 1
    mav.send(mav.setup_signing_encode(1, 1, KEY, 10**12))
    gcs.send(mav.file.buf, ("veh", 1))
    ep.receive(0.0)
    assert ep.signing.active and ep.signing.timestamp >= 10**12
    Signing(KEY, timestamp=10**12 + 5).send(mav, mav.setup_signing_encode(1, 1, OFF_KEY, 0))
    gcs.send(mav.file.buf, ("veh", 1))
    assert ep.receive(0.0) == []  # SETUP_SIGNING never reaches the firmware's handlers
    assert not ep.signing.active
    ep.flush(0.0)
    texts = [m.text for d, _ in gcs.receive() for m in mavlink.MAVLink(None).parse_buffer(d) or ()
             if m.get_type() == "STATUSTEXT"]
    assert texts[0].startswith("ERROR: Won't setup signing when armed") and texts[-1] == "Signing off"
    assert Signing(KEY).check(b"") is Verdict.UNSIGNED
    assert Signing(KEY).check(bytes([0xFD, 0, 1, 0, 0, 1, 1, 109, 0, 0, 0, 0])) is Verdict.BAD_SIGNATURE  # no room
