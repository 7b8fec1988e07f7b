"""swarm-bridge (link/bridge.py): stock MAVLink over UDP on the Zenoh key space, and a Zenoh group as a UDP
endpoint.  Frames: every dialect message's target read where pymavlink puts it, signed frames passed unchanged,
bad CRCs and garbage counted.  In one process: the key is the binding (a frame on another vehicle's key is
dropped and counted), the group's broadcast key reaches every vehicle once, an unreachable router is one line
and exit 1.  Real processes, both ways: (a) swarm-sitl on Zenoh, the bridge exposes its group on UDP, a
pymavlink client and MAVProxy see both vehicles and a mode change reaches its one vehicle and is acknowledged;
(b) swarm-sitl on UDP, signing on, bridged onto Zenoh, seen (and commanded) by a Zenoh ground station's
transport, every frame's signature intact, its vehicles lost by liveliness when the SITL stops.

Loopback only, Zenoh scouting off, explicit endpoints; every session closed and every process stopped in
`finally`."""
from __future__ import annotations

import contextlib
import select
import signal
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from link.bridge import FRAME_FAULTS, MAX_DATAGRAM_BYTES, Bridge, FrameSplitter, main, pack_datagrams, parse_udp
from link.bridge import _crc_function, _dialect_table
from link.counts import Counts
from link.signing import Signing, frame_is_signed, load_key
from link.transport import LastWrite, TransportError, UdpTransport, free_udp_port, free_udp_port_block
from link.zenoh_transport import ZenohGroupTransport, ZenohOptions, open_session, up_key
from tests.mavproxy_support import MavproxyShell, needs_mavproxy
from tests.processes import stop
from tests.zenoh_support import ROOT, free_tcp_port, wait_until

pytestmark = pytest.mark.network

GUIDED = 4  # ArduCopter


def _mav(sysid: int, compid: int = 1) -> tuple[mavlink.MAVLink, LastWrite]:
    w = LastWrite()
    return mavlink.MAVLink(w, srcSystem=sysid, srcComponent=compid), w


def _pack(mav, w, msg) -> bytes:
    mav.send(msg)
    return w.buf


def _heartbeat(sysid: int) -> bytes:
    mav, w = _mav(sysid)
    return _pack(mav, w, mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                              0, 0, mavlink.MAV_STATE_STANDBY))


def _set_mode(target: int, custom_mode: int = GUIDED) -> bytes:
    mav, w = _mav(255, 190)
    return _pack(mav, w, mav.command_long_encode(target, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                 mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode,
                                                 0, 0, 0, 0, 0))


def _splitter(stream: bool = False) -> FrameSplitter:
    return FrameSplitter(_dialect_table(), _crc_function(), Counts(FRAME_FAULTS), stream=stream)


# -- frames ----------------------------------------------------------------------------------------------------

@pytest.mark.timeout(30)
def test_every_dialect_target_is_read_where_pymavlink_puts_it():
    """For each message of the dialect with a target_system: a frame packed by pymavlink with a random target
    (other fields random too) gives that target; one whose target is zero (and so truncated away) gives 0."""
    import random

    rng = random.Random(7)
    table, sp = _dialect_table(), _splitter()
    mav, w = _mav(42, 1)
    checked = 0
    for msgid, cls in mavlink.mavlink_map.items():
        if "target_system" not in cls.fieldnames:
            assert table[msgid].target_offset == -1
            continue
        for target in (rng.randint(1, 255), 0):
            msg = cls(*(target if name == "target_system" else _value(ftype, cls, name, rng)
                        for name, ftype in zip(cls.fieldnames, cls.fieldtypes)))
            frame = _pack(mav, w, msg)
            (sysid, got, data), = sp.split(frame)
            assert (sysid, got, data) == (42, target, frame), cls.msgname
        checked += 1
    assert checked > 80 and sp.counts.total == 0


def _value(ftype: str, cls, name: str, rng):
    n = cls.array_lengths[list(cls.ordered_fieldnames).index(name)]
    if ftype == "char":
        return b"ab"[: n or 1]
    scalar = (lambda: rng.uniform(-1e3, 1e3)) if ftype in ("float", "double") else (
        lambda: rng.randint(0, 100) if ftype.startswith("uint") else rng.randint(-100, 100))
    return [scalar() for _ in range(n)] if n else scalar()


@pytest.mark.timeout(10)
def test_frames_pass_unchanged_signed_ones_too_and_bad_bytes_are_counted():
    signing = Signing(bytes(range(32)), timestamp=1)
    mav, w = _mav(3)
    signed = signing.pack(mav, mav.command_long_encode(9, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                       1, 0, 0, 0, 0, 0, 0))
    mav1 = mavlink.MAVLink(LastWrite(), srcSystem=5, srcComponent=1)
    mav1.WIRE_PROTOCOL_VERSION = "1.0"
    v1 = mav1.param_request_list_encode(11, 1).pack(mav1)
    hb = _heartbeat(4)
    bad = bytearray(_heartbeat(6))
    bad[-1] ^= 0xFF
    sp = _splitter()
    out = sp.split(b"junk" + signed + v1 + bytes(bad) + hb)
    assert out == [(3, 9, signed), (5, 11, v1), (4, 0, hb)]
    assert sp.counts["bad_crc"] == 1 and sp.counts["garbage_bytes"] >= 4 + 1
    # a stream may end inside a frame: kept for the next sample (a datagram's unfinished frame is garbage)
    st = _splitter(stream=True)
    assert st.split(hb[:7]) == [] and st.split(hb[7:] + signed[:20]) == [(4, 0, hb)]
    assert st.split(signed[20:]) == [(3, 9, signed)] and st.counts.total == 0
    dg = _splitter()
    assert dg.split(hb[:7]) == [] and dg.counts["garbage_bytes"] == 7
    # datagrams for UDP: whole frames, at most an Ethernet MTU each
    grams = pack_datagrams([hb] * 200)
    assert b"".join(grams) == hb * 200 and max(map(len, grams)) <= MAX_DATAGRAM_BYTES


@pytest.mark.timeout(10)
def test_bad_command_lines_and_an_unreachable_router_are_one_line(capsys):
    with pytest.raises(TransportError, match="udpin:HOST:PORT"):
        parse_udp("tcp:127.0.0.1:5760")
    assert main(["gcs", "--udp", "udp:1.2.3.4:5", "--zenoh", "tcp/127.0.0.1:7447"]) == 2
    dead = free_tcp_port()
    t0 = time.monotonic()
    assert main(["gcs", "--udp", f"udpin:127.0.0.1:{free_udp_port()}", "--zenoh", f"tcp/127.0.0.1:{dead}",
                 "--zenoh-open-timeout", "0.5"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(e.startswith("swarm-bridge: error: ") for e in err), err
    assert "cannot open a session" in err[1] and time.monotonic() - t0 < 5.0


# -- in one process: routing by key --------------------------------------------------------------------------

@pytest.mark.timeout(30)
def test_in_one_process_the_key_is_the_binding_and_broadcasts_reach_every_vehicle_once():
    """A gcs bridge and a vehicles bridge meet on one Zenoh listener.  Vehicles 3 and 4 behind one UDP address
    (as behind mavlink-router) and vehicle 5 behind another: each vehicle's frames go up on its own key and its
    token appears; a frame put on vehicle 3's key by someone claiming sysid 7 is dropped and counted by the gcs
    bridge; the ground station's HEARTBEAT (target 0) goes to the broadcast key and reaches each UDP address
    once; a command for 5 reaches only 5's address."""
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    veh_udp = UdpTransport(("127.0.0.1", 0))
    veh5_udp = UdpTransport(("127.0.0.1", 0))
    gcs_udp = UdpTransport(("127.0.0.1", 0))
    vb_port = free_udp_port()
    vb = gb = rogue = None
    try:
        vb = Bridge("vehicles", [parse_udp(f"udpin:127.0.0.1:{vb_port}")], ZenohOptions(listen=(ep,)), "k")
        gb = Bridge("gcs", [parse_udp(f"udpout:127.0.0.1:{gcs_udp.local_address[1]}")],
                    ZenohOptions(connect=(ep,)), "k")
        rogue = open_session(ZenohOptions(connect=(ep,)))
        tokens = rogue.liveliness().declare_subscriber("quadswarm/k/*", history=True)

        def both():
            vb.step(0.005)
            gb.step(0.005)

        # the vehicles speak first (as they do): one datagram with 3's and 4's heartbeats, one from 5
        hb3, hb4, hb5 = _heartbeat(3), _heartbeat(4), _heartbeat(5)
        seen: list[bytes] = []

        def up_seen():
            veh_udp.send(hb3 + hb4, ("127.0.0.1", vb_port))
            veh5_udp.send(hb5, ("127.0.0.1", vb_port))
            both()
            seen.extend(d for d, _a in gcs_udp.receive())
            blob = b"".join(seen)
            return hb3 in blob and hb4 in blob and hb5 in blob

        wait_until(up_seen, "the three vehicles' heartbeats through both bridges", timeout_s=10.0)
        assert vb.vehicles == [3, 4, 5]
        live = set()
        wait_until(lambda: live.update(str(s.key_expr) for s in iter(lambda: tokens.try_recv(), None))
                   or {"quadswarm/k/3", "quadswarm/k/4", "quadswarm/k/5"} <= live, "the vehicles' tokens")
        # the key is the binding: sysid 7's frame on vehicle 3's key
        rogue.put(up_key("k", 3), _heartbeat(7))
        wait_until(lambda: both() or gb.counters.dropped["wrong_key"] == 1, "the wrong-key frame counted")
        both()
        assert _heartbeat(7) not in b"".join(d for d, _a in gcs_udp.receive())
        # the ground station's heartbeat: broadcast, once per vehicle address; a command for 5: only to 5
        gcs_hb = _heartbeat(255)
        gcs_udp.send(gcs_hb, gb._udp[0].transport.local_address)
        gcs_udp.send(_set_mode(5), gb._udp[0].transport.local_address)
        got3: list[bytes] = []
        got5: list[bytes] = []

        def down_seen():
            both()
            got3.extend(d for d, _a in veh_udp.receive())
            got5.extend(d for d, _a in veh5_udp.receive())
            return b"".join(got5).count(gcs_hb) == 1 and _set_mode(5)[10:] in b"".join(got5) \
                and b"".join(got3).count(gcs_hb) == 1

        wait_until(down_seen, "the broadcast at both vehicle addresses and the command at 5's", timeout_s=10.0)
        both()
        assert b"".join(got3).count(gcs_hb) == 1 and _set_mode(5)[10:] not in b"".join(got3)
        for c in (vb.counters.dropped, gb.counters.dropped):
            assert c.sum(("send_errors", "queue_full", "bad_keys", "not_vehicle", "bad_crc")) == 0, c
    finally:
        for b in (vb, gb):
            if b is not None:
                b.close()
        if rogue is not None:
            rogue.close()
        for u in (veh_udp, veh5_udp, gcs_udp):
            u.close()


# -- real processes both ways ----------------------------------------------------------------------------------

@contextlib.contextmanager
def _bridge(*args: str, sig=signal.SIGINT):
    """`swarm-bridge ARGS` running (its first line read); on leaving, `sig`, then its exit code (`rc`, None if it
    did not exit within 5 s), its output (`text`) and its summary line's counts (`counts`)."""
    proc = subprocess.Popen([sys.executable, "-m", "link.bridge", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    res: dict = {}
    try:
        line = proc.stdout.readline()  # bounded by the test's timeout
        assert line.startswith("swarm-bridge: "), line + proc.stdout.read()
        yield res
    finally:
        if proc.poll() is None:
            proc.send_signal(sig)
        try:
            res["rc"] = proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            res["rc"] = None
        stop(proc)
        res["text"] = proc.stdout.read()
        proc.stdout.close()
    summary = [ln for ln in res["text"].splitlines() if ln.startswith("swarm-bridge: stopped")]
    assert res["rc"] == 0 and len(summary) == 1, res
    res["summary"] = summary[0]
    words = summary[0].split(": ")[-1].split()
    res["counts"] = dict(zip(words[::2], map(int, words[1::2])))


def _sitl(*args: str, count: int = 2) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "agents.cli", "-n", str(count), "--speedup", "1", "--quiet",
                             *args], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


class _Client:
    """A pymavlink ground station (sysid 255) on a UDP socket sending to `addr`."""

    def __init__(self, addr) -> None:
        self.udp = UdpTransport(("127.0.0.1", 0))
        self.addr = addr
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.heartbeats: dict[int, object] = {}
        self.acks: list[tuple[int, object]] = []

    def poll(self) -> None:
        select.select([self.udp.fileno()], [], [], 0.05)
        for data, _a in self.udp.receive():
            for m in self.parser.parse_buffer(data) or ():
                if m.get_type() == "HEARTBEAT":
                    self.heartbeats[m.get_srcSystem()] = m
                elif m.get_type() == "COMMAND_ACK":
                    self.acks.append((m.get_srcSystem(), m))

    def send(self, data: bytes) -> None:
        self.udp.send(data, self.addr)


@pytest.mark.timeout(60)
@needs_mavproxy
def test_sitl_on_zenoh_seen_and_commanded_from_udp_by_pymavlink_and_mavproxy(tmp_path):
    """(a) swarm-sitl -n 2 on Zenoh (its session listens); `swarm-bridge gcs` exposes the group on a udpin
    port.  A pymavlink client and MAVProxy both talk to that port: both see vehicles 1 and 2; the client's
    DO_SET_MODE GUIDED for vehicle 2 is acknowledged by 2 (ACCEPTED) and 2's heartbeat says GUIDED while 1's
    does not.  SIGINT: the bridge exits 0 with one summary line and nothing dropped."""
    zport, uport = free_tcp_port(), free_udp_port()
    sitl = _sitl("--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--group", "a")
    mp = client = None
    try:
        with _bridge("gcs", "--udp", f"udpin:127.0.0.1:{uport}", "--zenoh", f"tcp/127.0.0.1:{zport}", "--group",
                     "a", "--quiet") as bridge:
            client = _Client(("127.0.0.1", uport))
            mp = MavproxyShell(f"udpout:127.0.0.1:{uport}", tmp_path)
            _command_vehicle_2(client, mp)
    finally:
        if mp is not None:
            mp.close()
        if client is not None:
            client.udp.close()
        stop(sitl)
    assert "2 vehicles bridged" in bridge["summary"], bridge
    counts = bridge["counts"]
    assert counts["to_udp"] > 0 and counts["to_zenoh"] > 0, counts
    assert all(counts[k] == 0 for k in ("wrong_key", "not_vehicle", "bad_keys", "queue_full", "oversize",
                                         "bad_crc")), counts


def _command_vehicle_2(client: _Client, mp: MavproxyShell) -> None:
    """Both vehicles heard STANDBY by the client and by MAVProxy; GUIDED for vehicle 2 acknowledged by 2 alone."""
    gcs_hb = _heartbeat(255)

    def heard_both():
        client.send(gcs_hb)
        client.poll()
        return {1, 2} <= {s for s, hb in client.heartbeats.items()
                          if hb.system_status == mavlink.MAV_STATE_STANDBY}

    wait_until(heard_both, "both vehicles' STANDBY heartbeats through the bridge", timeout_s=30.0)
    client.send(_set_mode(2))

    def guided():
        client.send(gcs_hb)
        client.poll()
        return (any(s == 2 and a.command == mavlink.MAV_CMD_DO_SET_MODE for s, a in client.acks)
                and client.heartbeats[2].custom_mode == GUIDED)

    wait_until(guided, "vehicle 2's ACK and GUIDED heartbeat", timeout_s=10.0)
    ack = next(a for s, a in client.acks if s == 2 and a.command == mavlink.MAV_CMD_DO_SET_MODE)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and client.heartbeats[1].custom_mode != GUIDED
    assert not any(s == 1 and a.command == mavlink.MAV_CMD_DO_SET_MODE for s, a in client.acks)
    mp.wait("Detected vehicle 1:1")
    mp.wait("Detected vehicle 2:1")


@pytest.mark.timeout(60)
def test_signed_sitl_on_udp_bridged_onto_zenoh_seen_commanded_and_lost_by_liveliness(tmp_path):
    """(b) swarm-sitl -n 2 on UDP, signing on (--signing-key), sends to `swarm-bridge vehicles` (udpin), whose
    session listens; a ground station's Zenoh transport with the same key connects: both vehicles' tokens
    appear and their heartbeats come on their own keys, every frame still signed and its signature good (the
    bridge has no key: it changed nothing); its signed DO_SET_MODE for vehicle 1 (on 1's down key) is accepted
    by 1 alone; its signed heartbeat goes to the group's broadcast key.  The SITL stops: after the bridge's
    vehicle timeout (1.5 s: a vehicle nobody asked for streams heartbeats at 1 Hz) both tokens go and the
    transport reports both lost.  SIGTERM: exit 0, one summary line."""
    key = tmp_path / "swarm.key"
    key.write_text("a passphrase for the bridged swarm\n")
    key.chmod(0o600)
    zport, uport, base = free_tcp_port(), free_udp_port(), free_udp_port_block(2)
    sitl = tr = None
    try:
        with _bridge("vehicles", "--udp", f"udpin:127.0.0.1:{uport}", "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
                     "--group", "b", "--vehicle-timeout", "1.5", sig=signal.SIGTERM) as bridge:
            sitl = _sitl("--bind", "127.0.0.1", "--base-port", str(base), "--gcs", f"127.0.0.1:{uport}",
                         "--signing-key", str(key))
            tr = ZenohGroupTransport(ZenohOptions(connect=(f"tcp/127.0.0.1:{zport}",)), "b")
            _command_vehicle_1_then_lose_both(tr, sitl, Signing(load_key(key), clock=time.time))
    finally:
        if tr is not None:
            tr.close()
        if sitl is not None:
            stop(sitl)
    out = bridge["text"]
    assert out.count("heard on udp") == out.count("its token withdrawn") >= 2, out
    # (no_route counts the ground station's heartbeats put before any vehicle was heard: nowhere to send them)
    assert bridge["counts"]["wrong_key"] == bridge["counts"]["send_errors"] == 0, bridge
    assert bridge["counts"]["to_zenoh"] > 0 and bridge["counts"]["to_udp"] > 0, bridge


def _command_vehicle_1_then_lose_both(tr: ZenohGroupTransport, sitl: subprocess.Popen, sig: Signing) -> None:
    splitters = {s: _splitter(stream=True) for s in (1, 2)}
    parser = mavlink.MAVLink(None)
    hbs: dict[int, object] = {}
    acks: list[int] = []
    mav, _w = _mav(255, 190)
    last_hb = [0.0]

    def poll():
        if time.monotonic() - last_hb[0] > 0.5:  # a ground station's heartbeat, at 2 Hz, to the group
            tr.send(sig.pack(mav, mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                       mavlink.MAV_STATE_ACTIVE)), (tr.prefix, 0))
            last_hb[0] = time.monotonic()
        for data, (_p, sysid) in tr.receive():
            for src, _t, frame in splitters[sysid].split(data):
                assert src == sysid and frame_is_signed(frame) and sig.check(frame).ok, (sysid, frame.hex())
                m = parser.decode(bytearray(frame))
                if m.get_type() == "HEARTBEAT":
                    hbs[sysid] = m
                elif m.get_type() == "COMMAND_ACK" and m.result == mavlink.MAV_RESULT_ACCEPTED:
                    acks.append(sysid)
        return True

    wait_until(lambda: poll() and tr.alive >= {1, 2} and all(
        s in hbs and hbs[s].system_status == mavlink.MAV_STATE_STANDBY for s in (1, 2)),
        "both vehicles' tokens and STANDBY heartbeats on Zenoh", tr, 30.0)
    tr.take_lost()  # a booting swarm-sitl is silent while it loads its kernels (seconds): a real silence
    tr.send(sig.pack(mav, mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                  mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED, 0, 0, 0, 0, 0)),
            (tr.prefix, 1))
    wait_until(lambda: poll() and 1 in acks and hbs[1].custom_mode == GUIDED, "vehicle 1's ACK", tr, 10.0)
    assert 2 not in acks and hbs[2].custom_mode != GUIDED
    assert tr.take_lost() == [] and tr.bad_keys == tr.after_loss == 0  # no false loss while they fly
    assert sig.counters["accepted"] > 0 and sig.counters.rejected == 0
    stop(sitl)
    lost: list = []
    wait_until(lambda: lost.extend(tr.take_lost()) is None and len(lost) >= 2, "both lost by liveliness", tr, 10.0)
    assert sorted(s for _p, s in lost) == [1, 2]
